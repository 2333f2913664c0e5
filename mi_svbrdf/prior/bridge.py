"""The torch ↔ Dr.Jit bridge: decoded maps (torch) into the deferred renderer (Dr.Jit).

:func:`make_render_loss` returns a torch-callable function (a ``torch.autograd.Function``) that
takes torch tensors of the object pixels (the decoded maps pixel-major, as rows of the decoder's
channels-last output) and returns the masked log-L1
loss computed inside Dr.Jit by :meth:`DeferredRenderer.loss_grad`. That call produces the loss
and the gradients of every input torch asks for in one fused, frozen Dr.Jit step; torch's
backward then only scales them by the incoming gradient. Gradients flow back to every torch
input (maps, base normals, lights, intensity).
"""
from __future__ import annotations

import numpy as np

from ..render import DeferredRenderer, SVBRDFMaps, Target

#: Columns of the ``(P, 10)`` decoded-maps tensor the bridge takes.
ROWS = {"detail_normal": slice(0, 3), "diffuse": slice(3, 6), "roughness": slice(6, 7),
        "specular": slice(7, 10)}


class VisibilityHolder:
    """The shadow visibility the bridge multiplies in (refreshed by the caller, detached):
    N per-light arrays (``renderer.visibility(lights, per_light=True)``), or one of width N·P."""

    def __init__(self, vis=None):
        self.vis = vis


def make_render_loss(renderer: DeferredRenderer, target: Target, visibility: VisibilityHolder):
    """Build ``loss(maps, base_normal, lights, intensity) -> torch scalar (1,)``.

    Args (of the returned function, torch float32 tensors):
        maps: ``(P, 10)`` pixel-major (:data:`ROWS` columns: n_d xyz, k_d rgb, α, k_s rgb), e.g.
            ``decoded.permute(0, 2, 3, 1).reshape(-1, 10).index_select(0, pixels)``.
        base_normal: ``(3, P)`` unit world-space base normals.
        lights: ``(N, 3)`` light positions.
        intensity: ``(1,)`` flash intensity.
    """
    import torch

    def to_dr(a, T):
        import mitsuba as mi
        a = np.ascontiguousarray(a, dtype=np.float32)
        return mi.Float(a.reshape(-1)) if T is None else T(a)

    class _RenderLoss(torch.autograd.Function):
        @staticmethod
        def forward(ctx, maps, base_normal, lights, intensity):
            import mitsuba as mi
            if maps.shape != (renderer.P, 10) or base_normal.shape != (3, renderer.P):
                raise ValueError(f"maps/base_normal: expected ({renderer.P}, 10) and (3, {renderer.P}), "
                                 f"got {tuple(maps.shape)} and {tuple(base_normal.shape)}")
            cols = maps.detach().cpu().numpy().T          # (10, P) view
            m = SVBRDFMaps(diffuse=to_dr(cols[ROWS["diffuse"]], mi.Color3f),
                           specular=to_dr(cols[ROWS["specular"]], mi.Color3f),
                           roughness=to_dr(cols[6], None),
                           detail_normal=to_dr(cols[ROWS["detail_normal"]], mi.Vector3f),
                           base_normal=to_dr(base_normal.detach().cpu().numpy(), mi.Vector3f))
            L = to_dr(lights.detach().cpu().numpy().T, mi.Point3f)
            vis = visibility.vis
            if vis is not None and not isinstance(vis, (list, tuple)):
                vis = renderer.split_lanes(vis, lights.shape[0])
            need_maps, need_nb, need_l, need_i = ctx.needs_input_grad
            wrt = ((tuple(ROWS) if need_maps else ()) + (("base_normal",) if need_nb else ()) +
                   (("lights",) if need_l else ()) + (("intensity",) if need_i else ()))
            loss, g = renderer.loss_grad(m, L, to_dr(intensity.detach().cpu().numpy(), None), target, vis,
                                         wrt=wrt)
            grads = [None] * 4
            if need_maps:
                gm = np.empty((renderer.P, 10), np.float32)
                for k, rows in ROWS.items():
                    gm[:, rows] = np.asarray(g[k], np.float32).reshape(rows.stop - rows.start, -1).T
                grads[0] = torch.from_numpy(gm)
            if need_nb:
                grads[1] = torch.from_numpy(np.asarray(g["base_normal"], np.float32))
            if need_l:
                grads[2] = torch.from_numpy(np.ascontiguousarray(np.asarray(g["lights"], np.float32).T))
            if need_i:
                grads[3] = torch.from_numpy(np.asarray(g["intensity"], np.float32).reshape(1))
            ctx.grads = grads
            return torch.tensor([float(loss[0])], dtype=torch.float32)

        @staticmethod
        def backward(ctx, grad_out):
            s = grad_out.reshape(())
            return tuple(None if g is None else g * s for g in ctx.grads)

    return _RenderLoss.apply
