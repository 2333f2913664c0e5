"""G-buffer: camera rays through pixel centres, traced once, compacted to object pixels."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .camera import Camera


@dataclass
class GBuffer:
    """Positions and geometric normals of the object pixels of the capture view.

    ``P`` is the number of object pixels; arrays of length ``P`` follow ``index`` (row-major pixel
    indices ``row * W + col``). Normals face the camera.
    """

    camera: Camera
    """The capture camera."""
    mask: np.ndarray
    """(H, W) bool: pixels whose centre ray hits the object."""
    index: np.ndarray
    """(P,) int64 row-major pixel index of every object pixel."""
    positions: object
    """``mi.Point3f`` of width P: hit points."""
    normals: object
    """``mi.Vector3f`` of width P: unit geometric normals, oriented towards the camera."""

    @property
    def count(self) -> int:
        return int(self.index.size)

    def positions_np(self) -> np.ndarray:
        return np.asarray(self.positions, dtype=np.float32).T.copy()

    def normals_np(self) -> np.ndarray:
        return np.asarray(self.normals, dtype=np.float32).T.copy()

    def depth_np(self) -> np.ndarray:
        """(H, W) distance along the view axis (0 off the object)."""
        _, _, fwd = self.camera.axes()
        d = (self.positions_np() - np.asarray(self.camera.origin)) @ fwd
        return self.scatter(d.astype(np.float32))

    def scatter(self, values: np.ndarray, fill: float = 0.0) -> np.ndarray:
        """Put per-object-pixel values ``(P, ...)`` back into an image ``(H, W, ...)``."""
        values = np.asarray(values)
        H, W = self.camera.height, self.camera.width
        out = np.full((H * W,) + values.shape[1:], fill, dtype=values.dtype)
        out[self.index] = values
        return out.reshape((H, W) + values.shape[1:])

    def gather(self, image: np.ndarray, name: str = "image") -> np.ndarray:
        """Object-pixel values ``(P, ...)`` of an image ``(H, W, ...)``."""
        image = np.asarray(image)
        H, W = self.camera.height, self.camera.width
        if image.shape[:2] != (H, W):
            raise ValueError(f"{name}: shape {image.shape[:2]} does not match the camera ({H}, {W})")
        return image.reshape((H * W,) + image.shape[2:])[self.index]


def trace_gbuffer(scene, camera: Camera) -> GBuffer:
    """Trace one ray through every pixel centre of ``camera`` and keep the object hits."""
    import drjit as dr
    import mitsuba as mi
    H, W = camera.height, camera.width
    d = camera.pixel_directions().reshape(-1, 3).astype(np.float32)
    o = np.asarray(camera.origin, dtype=np.float32)
    ray = mi.Ray3f(mi.Point3f(*[dr.full(mi.Float, float(x), H * W) for x in o]),
                   mi.Vector3f(np.ascontiguousarray(d.T)))
    si = scene.ray_intersect(ray)
    valid = np.asarray(si.is_valid(), dtype=bool)
    if not valid.any():
        raise ValueError("camera sees no geometry: no pixel-centre ray hits the object "
                         f"(camera at {camera.origin} looking at {camera.target}, fov {camera.fov_deg})")
    index = np.nonzero(valid)[0].astype(np.int64)
    p = np.asarray(si.p, dtype=np.float32).T[index]
    n = np.asarray(si.n, dtype=np.float32).T[index]
    view = o[None, :] - p
    flip = np.sum(n * view, axis=1) < 0
    n[flip] *= -1.0
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    return GBuffer(camera=camera, mask=valid.reshape(H, W), index=index,
                   positions=mi.Point3f(np.ascontiguousarray(p.T)),
                   normals=mi.Vector3f(np.ascontiguousarray(n.T)))
