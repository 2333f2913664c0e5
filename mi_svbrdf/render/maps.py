"""SVBRDF maps on the object pixels of a G-buffer, as Dr.Jit arrays.

The five maps of the model (``diffuse`` k_d, ``specular`` k_s, ``roughness`` α, ``detail_normal``
n_d in C(p), ``base_normal`` n_b in world space) live in the capture camera's image space. For the
optimisation loop they are compacted to the ``P`` object pixels of a :class:`GBuffer`.
"""
from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from .gbuffer import GBuffer

MAP_NAMES = ("diffuse", "specular", "roughness", "detail_normal", "base_normal")


class MapError(ValueError):
    """A map of the wrong size, with NaN, or out of range; the message names the map."""


def check_map(name: str, arr, shape_hw=None, channels=(3,), lo=None, hi=None) -> np.ndarray:
    """Validate an image-space map and return it as float32 ``(H, W, C)``."""
    a = np.asarray(arr, dtype=np.float32)
    if a.ndim == 2:
        a = a[..., None]
    if a.ndim != 3 or a.shape[-1] not in channels:
        raise MapError(f"{name}: expected an (H, W, {'|'.join(map(str, channels))}) map, got shape {a.shape}")
    if shape_hw is not None and a.shape[:2] != tuple(shape_hw):
        raise MapError(f"{name}: size {a.shape[1]}x{a.shape[0]} does not match {shape_hw[1]}x{shape_hw[0]}")
    if not np.isfinite(a).all():
        raise MapError(f"{name}: contains NaN or inf")
    if lo is not None and a.min() < lo:
        raise MapError(f"{name}: has values below {lo} (min {a.min():.4g})")
    if hi is not None and a.max() > hi:
        raise MapError(f"{name}: has values above {hi} (max {a.max():.4g})")
    return a


@dataclass
class SVBRDFMaps:
    """Per-object-pixel SVBRDF (all arrays of width P, the G-buffer's pixel count)."""

    diffuse: object
    """``mi.Color3f``: diffuse albedo k_d, linear RGB in [0, 1]."""
    specular: object
    """``mi.Color3f``: specular albedo k_s, linear RGB in [0, 1]."""
    roughness: object
    """``mi.Float``: GGX α (the renderer clamps it to [0.02, 1])."""
    detail_normal: object
    """``mi.Vector3f``: detail normal n_d in the frame C(p), unit, z > 0."""
    base_normal: object
    """``mi.Vector3f``: base normal n_b in world space, unit."""

    @classmethod
    def from_images(cls, gb: GBuffer, diffuse, specular, roughness, detail_normal=None,
                    base_normal=None) -> "SVBRDFMaps":
        """Compact image-space maps ``(H, W, C)`` to the object pixels of ``gb``.

        ``roughness`` may be (H, W) or (H, W, 1|3) (the first channel is used); ``detail_normal``
        defaults to (0, 0, 1) and ``base_normal`` to the G-buffer's geometric normal.
        """
        import mitsuba as mi
        hw = (gb.camera.height, gb.camera.width)
        kd = check_map("diffuse", diffuse, hw, lo=0.0)
        ks = check_map("specular", specular, hw, lo=0.0)
        a = check_map("roughness", roughness, hw, channels=(1, 3), lo=0.0)[..., 0]
        if detail_normal is None:
            nd = np.broadcast_to(np.float32([0, 0, 1]), (gb.count, 3))
        else:
            nd = gb.gather(check_map("detail_normal", detail_normal, hw), "detail_normal")
        if base_normal is None:
            nb = gb.normals_np()
        else:
            nb = gb.gather(check_map("base_normal", base_normal, hw), "base_normal")
        for name, n in (("detail_normal", nd), ("base_normal", nb)):
            ln = np.linalg.norm(n, axis=-1)
            if (ln < 1e-6).any():
                raise MapError(f"{name}: has zero-length vectors on object pixels")
        nd = nd / np.linalg.norm(nd, axis=-1, keepdims=True)
        nb = nb / np.linalg.norm(nb, axis=-1, keepdims=True)

        def c3(x):
            return np.ascontiguousarray(np.asarray(x, dtype=np.float32).T)
        return cls(diffuse=mi.Color3f(c3(gb.gather(kd, "diffuse"))),
                   specular=mi.Color3f(c3(gb.gather(ks, "specular"))),
                   roughness=mi.Float(np.ascontiguousarray(gb.gather(a, "roughness"))),
                   detail_normal=mi.Vector3f(c3(nd)), base_normal=mi.Vector3f(c3(nb)))

    @classmethod
    def constant(cls, gb: GBuffer, diffuse=(0.5, 0.5, 0.5), specular=(0.04, 0.04, 0.04),
                 roughness=0.3) -> "SVBRDFMaps":
        """Constant material over the object, detail normal flat, base normal geometric."""
        H, W = gb.camera.height, gb.camera.width
        full = lambda c: np.broadcast_to(np.float32(c), (H, W, 3))
        return cls.from_images(gb, full(diffuse), full(specular), np.full((H, W), roughness, np.float32))

    def to_images(self, gb: GBuffer) -> dict:
        """Image-space numpy maps ``(H, W, 3)`` (roughness replicated), zero off the object."""
        out = {}
        for f in fields(self):
            a = np.asarray(getattr(self, f.name), dtype=np.float32)
            a = a[:, None] if a.ndim == 1 else a.T
            if a.shape[1] == 1:
                a = np.repeat(a, 3, axis=1)
            out[f.name] = gb.scatter(a)
        return out

    def items(self):
        return [(f.name, getattr(self, f.name)) for f in fields(self)]

    def to_arrays(self) -> dict:
        """numpy copies of every field (``(3, P)`` or ``(P,)``), for saving; :meth:`from_arrays`
        restores the same bits."""
        return {name: np.asarray(v) for name, v in self.items()}

    @classmethod
    def from_arrays(cls, arrays: dict) -> "SVBRDFMaps":
        """The maps saved by :meth:`to_arrays` (a ``KeyError`` names a missing field)."""
        import mitsuba as mi
        T = {"diffuse": mi.Color3f, "specular": mi.Color3f, "roughness": mi.Float,
             "detail_normal": mi.Vector3f, "base_normal": mi.Vector3f}
        return cls(**{f.name: T[f.name](arrays[f.name]) for f in fields(cls)})
