"""The fixed capture camera: a pinhole with a horizontal field of view.

Pixel ``(i, j)`` (column ``i``, row ``j``) has its centre at film coordinates
``((i + 0.5) / W, (j + 0.5) / H)``, exactly as Mitsuba's ``perspective`` sensor with
``fov_axis="x"``. Maps of the ``svbrdf`` BSDF are indexed by these pixels, and a world point is
projected back into them with :meth:`Camera.project`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


#: The widest horizontal field of view (degrees) of a :class:`Camera`. Rectilinear lenses end
#: near 130°; beyond, the pinhole model's frame edge runs off to infinity (a scan at 178° made
#: the latent stage's loss NaN at its first iteration, 170° still fitted; 2026-12-21).
FOV_MAX_DEG = 160.0

@dataclass
class Camera:
    """Capture camera of a scan (the ``camera`` block of ``scan.json``)."""

    fov_deg: float = 60.0
    """Horizontal field of view in degrees."""
    width: int = 256
    """Image width in pixels."""
    height: int = 256
    """Image height in pixels."""
    origin: tuple = (0.0, 0.0, 2.0)
    """Camera centre in world space."""
    target: tuple = (0.0, 0.0, 0.0)
    """Point the camera looks at."""
    up: tuple = (0.0, 1.0, 0.0)
    """Up direction."""

    def __post_init__(self):
        self.origin = tuple(float(x) for x in self.origin)
        self.target = tuple(float(x) for x in self.target)
        self.up = tuple(float(x) for x in self.up)
        if not (0.0 < float(self.fov_deg) <= FOV_MAX_DEG):
            raise ValueError(f"camera.fov_deg must be in (0, {FOV_MAX_DEG:g}], got {self.fov_deg} (a pinhole "
                             "camera; wider lenses are fisheyes, which it does not describe)")
        if int(self.width) <= 0 or int(self.height) <= 0:
            raise ValueError(f"camera width/height must be positive, got {self.width}x{self.height}")
        self.width, self.height, self.fov_deg = int(self.width), int(self.height), float(self.fov_deg)
        if np.linalg.norm(np.subtract(self.target, self.origin)) == 0:
            raise ValueError("camera.origin and camera.target coincide")

    # ------------------------------------------------------------------ frame
    def axes(self):
        """The camera's (left, up, forward) axes as numpy unit vectors (Mitsuba's ``look_at``)."""
        o, t, u = (np.asarray(x, dtype=np.float64) for x in (self.origin, self.target, self.up))
        fwd = t - o
        fwd /= np.linalg.norm(fwd)
        left = np.cross(u, fwd)
        if np.linalg.norm(left) < 1e-12:
            raise ValueError("camera.up is parallel to the viewing direction")
        left /= np.linalg.norm(left)
        new_up = np.cross(fwd, left)
        return left, new_up, fwd

    @property
    def distance(self) -> float:
        """Distance from the camera centre to its target."""
        return float(np.linalg.norm(np.subtract(self.target, self.origin)))

    @property
    def tan_half_fov(self) -> float:
        return math.tan(math.radians(self.fov_deg) * 0.5)

    @property
    def aspect(self) -> float:
        return self.width / self.height

    def to_dict(self) -> dict:
        return {"fov_deg": self.fov_deg, "width": self.width, "height": self.height,
                "origin": list(self.origin), "target": list(self.target), "up": list(self.up)}

    def scaled(self, width: int, height: int | None = None) -> "Camera":
        """The same camera with another resolution (same fov)."""
        height = height if height is not None else round(width * self.height / self.width)
        return Camera(self.fov_deg, width, height, self.origin, self.target, self.up)

    # ------------------------------------------------------------------ Mitsuba
    def to_sensor_dict(self, spp: int = 16, rfilter: str = "box") -> dict:
        """A Mitsuba ``perspective`` sensor dict for this camera (needs an active variant)."""
        import mitsuba as mi
        return {
            "type": "perspective",
            "fov": self.fov_deg,
            "fov_axis": "x",
            "near_clip": 1e-3,
            "far_clip": 1e4,
            "to_world": mi.ScalarTransform4f().look_at(origin=list(self.origin),
                                                       target=list(self.target), up=list(self.up)),
            "film": {"type": "hdrfilm", "width": self.width, "height": self.height,
                     "rfilter": {"type": rfilter}, "pixel_format": "rgb"},
            "sampler": {"type": "independent", "sample_count": spp},
        }

    # ------------------------------------------------------------------ numpy geometry
    def film_directions(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Unit ray directions through film coordinates ``u`` (columns) × ``v`` (rows) in
        [0, 1]: an array ``(len(v), len(u), 3)`` float64."""
        left, up, fwd = self.axes()
        x = (1.0 - 2.0 * np.asarray(u, dtype=np.float64)) * self.tan_half_fov          # along +left
        y = (1.0 - 2.0 * np.asarray(v, dtype=np.float64)) * self.tan_half_fov / self.aspect
        d = x[None, :, None] * left + y[:, None, None] * up + fwd
        return d / np.linalg.norm(d, axis=-1, keepdims=True)

    def pixel_directions(self) -> np.ndarray:
        """Unit ray directions through every pixel centre, ``(H, W, 3)`` float64."""
        return self.film_directions((np.arange(self.width) + 0.5) / self.width,
                                    (np.arange(self.height) + 0.5) / self.height)

    def project_np(self, points: np.ndarray) -> np.ndarray:
        """Film coordinates ``(u, v)`` in [0, 1]² of world points ``(..., 3)`` (numpy)."""
        left, up, fwd = self.axes()
        q = np.asarray(points, dtype=np.float64) - np.asarray(self.origin)
        z = q @ fwd
        u = 0.5 - 0.5 * (q @ left) / (z * self.tan_half_fov)
        v = 0.5 - 0.5 * self.aspect * (q @ up) / (z * self.tan_half_fov)
        return np.stack([u, v], axis=-1)

    def project(self, p):
        """Film coordinates ``mi.Point2f`` in [0, 1]² of Dr.Jit points ``p`` (``mi.Point3f``)."""
        import drjit as dr
        import mitsuba as mi
        left, up, fwd = (mi.ScalarVector3f(*map(float, a)) for a in self.axes())
        q = p - mi.ScalarPoint3f(*self.origin)
        z = dr.dot(q, fwd)
        s = 0.5 / (z * self.tan_half_fov)
        return mi.Point2f(0.5 - dr.dot(q, left) * s, 0.5 - self.aspect * dr.dot(q, up) * s)
