"""The torch ↔ Dr.Jit bridge: decoded maps (torch) into the deferred renderer (Dr.Jit).

:func:`make_render_loss` returns a torch-callable function, wrapped with
``@dr.wrap(source="torch", target="drjit")``, that takes channel-major, contiguous torch tensors
of the object pixels and returns the masked log-L1 loss as a scalar computed inside Dr.Jit.
Gradients flow back to every torch input (maps, base normals, lights, intensity).
"""
from __future__ import annotations

from ..render import DeferredRenderer, SVBRDFMaps, Target


class VisibilityHolder:
    """The shadow visibility the bridge multiplies in (refreshed by the caller, detached)."""

    def __init__(self, vis=None):
        self.vis = vis


def make_render_loss(renderer: DeferredRenderer, target: Target, visibility: VisibilityHolder):
    """Build ``loss(maps, base_normal, lights, intensity) -> torch scalar (1,)``.

    Args (of the returned function, torch float32 tensors):
        maps: ``(10, P)`` channel-major, contiguous: n_d xyz, k_d rgb, α, k_s rgb.
        base_normal: ``(3, P)`` unit world-space base normals.
        lights: ``(N, 3)`` light positions.
        intensity: ``(1,)`` flash intensity.
    """
    import drjit as dr
    import mitsuba as mi
    P = renderer.P

    @dr.wrap(source="torch", target="drjit")
    def render_loss(maps, base_normal, lights, intensity):
        flat = maps.array
        idx = dr.arange(mi.UInt32, P)
        ch = lambda c: dr.gather(mi.Float, flat, idx + c * P)
        nb = base_normal.array
        nbc = lambda c: dr.gather(mi.Float, nb, idx + c * P)
        m = SVBRDFMaps(diffuse=mi.Color3f(ch(3), ch(4), ch(5)),
                       specular=mi.Color3f(ch(7), ch(8), ch(9)),
                       roughness=ch(6),
                       detail_normal=mi.Vector3f(ch(0), ch(1), ch(2)),
                       base_normal=mi.Vector3f(nbc(0), nbc(1), nbc(2)))
        L = dr.unravel(mi.Point3f, lights.array)
        value = renderer.shade(m, L, intensity.array, visibility.vis)
        return renderer.loss(value, target)

    return render_loss
