"""The deferred multi-light renderer: the optimisation loop's renderer.

Camera rays are traced once into a :class:`GBuffer`. Each iteration then shades all ``N`` lights
for all ``P`` object pixels in one vectorised Dr.Jit computation of width ``N·P`` (light-major:
lane ``i`` is light ``i // P``, pixel ``i % P``) with the model of :mod:`mi_svbrdf.model` — the
same functions the ``svbrdf`` BSDF evaluates. Light positions and intensity are ordinary
differentiable Dr.Jit arrays here (Mitsuba's ``point`` emitter does not differentiate its
position). Shadow visibility comes from shadow rays against the geometry; it is detached from AD
and refreshed by the caller on a schedule.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..model import compose_normal, shade_point_light
from .gbuffer import GBuffer
from .maps import SVBRDFMaps

#: Offset of shadow-ray origins along the geometric normal, relative to the scene's extent.
SHADOW_EPS = 1e-4
#: Target pixels with any channel at or above this value are treated as saturated.
SATURATION = 0.99
#: The ε of the log-L1 loss |log(x + ε) − log(y + ε)|.
LOG_EPS = 0.01


def as_points(lights):
    """``(N, 3)`` numpy/list or ``mi.Point3f`` → ``mi.Point3f`` of width N."""
    import mitsuba as mi
    if isinstance(lights, mi.Point3f):
        return lights
    a = np.asarray(lights, dtype=np.float32).reshape(-1, 3)
    if not np.isfinite(a).all():
        raise ValueError("lights: positions contain NaN or inf")
    return mi.Point3f(np.ascontiguousarray(a.T))


@dataclass
class Target:
    """Observed images compacted to the renderer's lanes (light-major, width N·P)."""

    images: object
    """``mi.Color3f`` of width N·P: observed linear values."""
    log_images: object
    """``mi.Color3f`` of width N·P: log(images + 0.01), precomputed for the loss."""
    weight: object
    """``mi.Float`` of width N·P: 1 for unsaturated object pixels, 0 otherwise."""
    norm: object
    """``mi.Float`` (width 1, opaque): 1 / (3 · number of unsaturated lanes)."""
    count: int
    """Number of lights N."""


class DeferredRenderer:
    """Shade N point lights over the object pixels of a G-buffer in one Dr.Jit computation.

    Args:
        scene: the ``mi.Scene`` the G-buffer was traced in (used for shadow rays).
        gbuffer: the traced :class:`GBuffer`.
    """

    def __init__(self, scene, gbuffer: GBuffer):
        import drjit as dr
        import mitsuba as mi
        self.scene = scene
        self.gb = gbuffer
        self.P = gbuffer.count
        o = gbuffer.camera.origin
        self.camera_origin = mi.Point3f(*[dr.opaque(mi.Float, float(x)) for x in o])
        bbox = scene.bbox()
        self._eps = SHADOW_EPS * (1.0 + float(dr.max(dr.abs(mi.ScalarVector3f(bbox.max)))) +
                                  float(dr.max(dr.abs(mi.ScalarVector3f(bbox.min)))))
        self._lanes = {}

    # ------------------------------------------------------------------ lanes
    def lanes(self, n: int):
        """(pixel index, light index) ``mi.UInt32`` arrays of width n·P (cached per n)."""
        import drjit as dr
        import mitsuba as mi
        if n not in self._lanes:
            idx = dr.arange(mi.UInt32, n * self.P)
            light = idx // self.P
            pix = idx - light * self.P
            dr.eval(pix, light)
            self._lanes[n] = (pix, light)
        return self._lanes[n]

    def expand(self, arr, n: int):
        """Broadcast a per-pixel array (width P) to the n·P lanes."""
        import drjit as dr
        pix, _ = self.lanes(n)
        return dr.gather(type(arr), arr, pix)

    # ------------------------------------------------------------------ shading
    def shade(self, maps: SVBRDFMaps, lights, intensity, visibility=None):
        """Pixel values of every (light, pixel) lane, an ``mi.Color3f`` of width N·P.

        Args:
            maps: the SVBRDF on the object pixels.
            lights: ``mi.Point3f`` of width N (or (N, 3) array).
            intensity: ``mi.Float`` (width 1) or float: the flashlight's radiant intensity.
            visibility: optional ``mi.Float`` of width N·P from :meth:`visibility`.
        """
        import drjit as dr
        import mitsuba as mi
        lights = as_points(lights)
        n = dr.width(lights)
        pix, li = self.lanes(n)
        n_world = compose_normal(maps.base_normal, maps.detail_normal)
        # Reverse mode turns these gathers into scatter-adds, expanded per thread on LLVM (no
        # atomics). Measured on 2 cores at 256², 25 lights: maps + lights 67.8 ms per iteration
        # with Expand for the lights, 75.8 ms with Local, 86.3 ms with Direct.
        g = lambda T, a: dr.gather(T, a, pix, mode=dr.ReduceMode.Expand)
        value = shade_point_light(
            g(mi.Point3f, self.gb.positions), self.camera_origin,
            dr.gather(mi.Point3f, lights, li, mode=dr.ReduceMode.Expand), g(mi.Vector3f, n_world),
            g(mi.Color3f, maps.diffuse), g(mi.Color3f, maps.specular),
            g(mi.Float, maps.roughness), intensity)
        if visibility is not None:
            value = value * visibility
        return value

    def visibility(self, lights):
        """Shadow-ray visibility (1 lit, 0 shadowed) of every lane, detached, width N·P."""
        import drjit as dr
        import mitsuba as mi
        with dr.suspend_grad():
            lights = mi.Point3f(dr.detach(as_points(lights)))
            n = dr.width(lights)
            pix, li = self.lanes(n)
            p = dr.gather(mi.Point3f, self.gb.positions, pix)
            ng = dr.gather(mi.Vector3f, self.gb.normals, pix)
            l = dr.gather(mi.Point3f, lights, li)
            d = l - p
            dist = dr.norm(d)
            d = d / dist
            # offset the origin to the side of the surface the light is on
            side = dr.select(dr.dot(ng, d) >= 0, 1.0, -1.0)
            o = p + ng * (side * self._eps)
            ray = mi.Ray3f(o, d, dist * (1.0 - 1e-4) - self._eps, mi.Float(0.0), mi.Color0f())
            occluded = self.scene.ray_test(ray)
            vis = dr.select(occluded, 0.0, 1.0)
            dr.eval(vis)
        return vis

    # ------------------------------------------------------------------ targets and loss
    def make_target(self, images, saturation: float = SATURATION) -> Target:
        """Compact observed images ``(N, H, W, 3)`` to lanes, with the saturation weights."""
        import drjit as dr
        import mitsuba as mi
        imgs = np.asarray(images, dtype=np.float32)
        if imgs.ndim != 4 or imgs.shape[1:3] != self.gb.mask.shape or imgs.shape[-1] != 3:
            raise ValueError(f"images: expected (N, {self.gb.mask.shape[0]}, {self.gb.mask.shape[1]}, 3), "
                             f"got {imgs.shape}")
        if not np.isfinite(imgs).all():
            raise ValueError("images: contain NaN or inf")
        n = imgs.shape[0]
        flat = imgs.reshape(n, -1, 3)[:, self.gb.index, :].reshape(-1, 3)
        w = (flat.max(axis=1) < saturation).astype(np.float32)
        count = float(w.sum())
        if count == 0:
            raise ValueError("images: every object pixel is saturated (>= %.2f)" % saturation)
        norm = dr.opaque(mi.Float, 1.0 / (3.0 * count))
        images = mi.Color3f(np.ascontiguousarray(flat.T))
        log_images = dr.log(images + LOG_EPS)
        dr.eval(log_images)
        return Target(images=images, log_images=log_images, weight=mi.Float(w), norm=norm, count=n)

    def loss(self, value, target: Target):
        """Masked log-L1: mean |log(x + 0.01) − log(y + 0.01)| over unsaturated lanes (a width-1
        ``mi.Float``)."""
        import drjit as dr
        diff = dr.abs(dr.log(value + LOG_EPS) - target.log_images)
        per_lane = (diff[0] + diff[1] + diff[2]) * target.weight
        return dr.sum(per_lane) * target.norm

    # ------------------------------------------------------------------ images
    def to_images(self, value, n: int) -> np.ndarray:
        """Lane values (width n·P) → numpy images ``(n, H, W, 3)``, zero off the object."""
        H, W = self.gb.mask.shape
        a = np.asarray(value, dtype=np.float32).T.reshape(n, self.P, 3)
        out = np.zeros((n, H * W, 3), dtype=np.float32)
        out[:, self.gb.index, :] = a
        return out.reshape(n, H, W, 3)

    def render_images(self, maps: SVBRDFMaps, lights, intensity, shadows: bool = True) -> np.ndarray:
        """Render ``(N, H, W, 3)`` linear, unclipped numpy images (no AD)."""
        import drjit as dr
        lights = as_points(lights)
        with dr.suspend_grad():
            vis = self.visibility(lights) if shadows else None
            val = self.shade(maps, lights, float(intensity), vis)
        return self.to_images(val, dr.width(lights))


def render_images(scene, gbuffer: GBuffer, maps: SVBRDFMaps, lights, intensity: float,
                  shadows: bool = True) -> np.ndarray:
    """Render the object under point lights ``(N, 3)``: numpy ``(N, H, W, 3)``, linear, unclipped."""
    return DeferredRenderer(scene, gbuffer).render_images(maps, lights, intensity, shadows)
