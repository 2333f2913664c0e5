"""The fitting problem: geometry traced once, the frames compacted to object pixels, and the
renderer every stage shares. Built once per fit; every stage takes it explicitly."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..imaging import SaturationRule
from ..render import Camera, DeferredRenderer, GBuffer, SVBRDFMaps, as_points, trace_gbuffer


@dataclass
class FitProblem:
    """Inputs of the optimisation stages, at the fitting resolution."""

    camera: Camera
    """The capture camera at the fitting resolution."""
    scene: object
    """``mi.Scene`` with the object geometry (mesh, or the triangulated initial depth)."""
    gbuffer: GBuffer
    """Object pixels of the capture view."""
    renderer: DeferredRenderer
    """The deferred multi-light renderer over :attr:`gbuffer`."""
    images: np.ndarray
    """``(N, H, W, 3)`` linear input frames."""
    target: object
    """The frames compacted to lanes (:class:`mi_svbrdf.render.Target`)."""
    intensity: float
    """Flash intensity (known from the scan, or estimated by the initialiser)."""
    intensity_known: bool
    """Whether :attr:`intensity` came from the scan (then it is not optimised)."""
    fixed_lights: np.ndarray | None = None
    """``(N,)`` bool: lights every stage keeps where they are, even when it optimises the others
    (the collocated frame's flash, which sits at the camera); None: none."""
    saturation: SaturationRule = field(default_factory=SaturationRule)
    """The saturation rule :attr:`target` was built with (stages that build more targets or
    search lights take it from here)."""
    cast_shadows: bool = True
    """Whether :attr:`scene` casts shadows. False for geometry an initializer estimated (see
    :attr:`FitConfig.shadows`): every light is then visible wherever the surface faces it."""

    def light_grad_mask(self):
        """``mi.Float`` of width N, 0 for the fixed lights and 1 for the others (None: no fixed
        lights); light gradients are multiplied by it."""
        if self.fixed_lights is None or not np.any(self.fixed_lights):
            return None
        import mitsuba as mi
        return mi.Float((~np.asarray(self.fixed_lights, bool)).astype(np.float32))

    @property
    def count(self) -> int:
        return int(self.images.shape[0])

    def visibility(self, lights, per_light: bool = True):
        """Detached shadow visibility under ``lights`` (N, 3): N width-P arrays (the form
        :meth:`DeferredRenderer.loss_grad` takes), or one of width N·P; None (every light
        visible) without :attr:`cast_shadows`."""
        if not self.cast_shadows:
            return None
        return self.renderer.visibility(as_points(lights), per_light=per_light)

    def maps_from_images(self, maps: dict) -> SVBRDFMaps:
        return SVBRDFMaps.from_images(self.gbuffer, maps["diffuse"], maps["specular"],
                                      np.asarray(maps["roughness"])[..., 0] if np.ndim(maps["roughness"]) == 3
                                      else maps["roughness"], maps.get("detail_normal"),
                                      maps.get("base_normal"))


def build_problem(scene, camera: Camera, images: np.ndarray, intensity: float,
                  intensity_known: bool, fixed_lights=None, saturation: SaturationRule | None = None,
                  cast_shadows: bool = True) -> FitProblem:
    """Trace the G-buffer of ``scene`` and compact ``images`` ((N, H, W, 3) linear);
    ``fixed_lights`` is an optional (N,) bool mask (:attr:`FitProblem.fixed_lights`);
    ``saturation`` (the rule; default :class:`SaturationRule`'s defaults) goes to
    :meth:`DeferredRenderer.make_target`;
    ``cast_shadows``: :attr:`FitProblem.cast_shadows`."""
    rule = SaturationRule() if saturation is None else saturation
    gb = trace_gbuffer(scene, camera)
    r = DeferredRenderer(scene, gb)
    if fixed_lights is not None:
        fixed_lights = np.asarray(fixed_lights, bool)
        if fixed_lights.shape != (len(images),):
            raise ValueError(f"fixed_lights: expected ({len(images)},) bools, got shape {fixed_lights.shape}")
    return FitProblem(camera=camera, scene=scene, gbuffer=gb, renderer=r,
                      images=np.asarray(images, np.float32),
                      target=r.make_target(images, rule), saturation=rule,
                      intensity=float(intensity), intensity_known=bool(intensity_known),
                      fixed_lights=fixed_lights, cast_shadows=bool(cast_shadows))
