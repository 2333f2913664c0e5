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


def maps_to_dr(maps, base_normal) -> SVBRDFMaps:
    """``(P, 10)`` maps (:data:`ROWS` columns) and ``(3, P)`` base normals (numpy or torch, on
    the CPU) → :class:`SVBRDFMaps`.

    The maps are transposed once into a contiguous ``(10, P)`` float32 buffer whose rows Dr.Jit
    takes without a further copy (the arrays keep the buffer alive); the values are the inputs'
    float32 values unchanged."""
    import mitsuba as mi
    cols = np.ascontiguousarray(np.asarray(maps).T, dtype=np.float32)
    nb = np.ascontiguousarray(base_normal, dtype=np.float32)
    F = mi.Float

    def vec(T, rows):
        return T(*(F(cols[i]) for i in range(rows.start, rows.stop)))
    return SVBRDFMaps(diffuse=vec(mi.Color3f, ROWS["diffuse"]), specular=vec(mi.Color3f, ROWS["specular"]),
                      roughness=F(cols[ROWS["roughness"].start]),
                      detail_normal=vec(mi.Vector3f, ROWS["detail_normal"]),
                      base_normal=mi.Vector3f(F(nb[0]), F(nb[1]), F(nb[2])))


def map_grads_to_rows(grads: dict, P: int) -> np.ndarray:
    """The map gradients of :meth:`DeferredRenderer.loss_grad` (``diffuse``, ``specular``,
    ``roughness``, ``detail_normal``) → one new ``(10, P)`` float32 array in :data:`ROWS` order,
    filled row by row from Dr.Jit's evaluated components (no transposing copy)."""
    out = np.empty((10, P), np.float32)
    for k, rows in ROWS.items():
        g = grads[k]
        comps = (g,) if rows.stop - rows.start == 1 else tuple(g[c] for c in range(rows.stop - rows.start))
        for i, c in zip(range(rows.start, rows.stop), comps):
            out[i] = np.asarray(c)
    return out


def make_render_loss(renderer: DeferredRenderer, target: Target, visibility: VisibilityHolder):
    """Build ``loss(maps, base_normal, lights, intensity) -> torch scalar (1,)``.

    Args (of the returned function, torch float32 tensors):
        maps: ``(P, 10)`` pixel-major (:data:`ROWS` columns: n_d xyz, k_d rgb, α, k_s rgb), e.g.
            ``decoded.permute(0, 2, 3, 1).reshape(-1, 10).index_select(0, pixels)``.
        base_normal: ``(3, P)`` unit world-space base normals.
        lights: ``(N, 3)`` light positions.
        intensity: ``(1,)`` flash intensity.

    Per call the maps cross into Dr.Jit with one transposing copy (:func:`maps_to_dr`) and their
    gradient comes back as the transpose of a ``(10, P)`` array (:func:`map_grads_to_rows`): a
    ``(P, 10)`` view with strides ``(1, P)``, which torch's backward through the pixel gather
    (``index_add_``) takes as it is, without a transposing copy. A visibility of width N·P is
    split into per-light arrays once per array, not once per call. Loss and gradients are the
    values :meth:`DeferredRenderer.loss_grad` returns, bit for bit (``tests/test_31_bridge.py::test05``).
    """
    import torch
    split = {}                        # the last width-N·P visibility and its per-light split

    def per_light(vis, n):
        if vis is None or isinstance(vis, (list, tuple)):
            return vis
        key = (vis.index, n)          # changes when the array is written, even in place
        if split.get("key") != key:
            split.clear()
            split.update(key=key, source=vis, lanes=renderer.split_lanes(vis, n))
        return split["lanes"]

    class _RenderLoss(torch.autograd.Function):
        @staticmethod
        def forward(ctx, maps, base_normal, lights, intensity):
            import mitsuba as mi
            if maps.shape != (renderer.P, 10) or base_normal.shape != (3, renderer.P):
                raise ValueError(f"maps/base_normal: expected ({renderer.P}, 10) and (3, {renderer.P}), "
                                 f"got {tuple(maps.shape)} and {tuple(base_normal.shape)}")
            m = maps_to_dr(maps.detach().cpu().numpy(), base_normal.detach().cpu().numpy())
            L = mi.Point3f(np.ascontiguousarray(lights.detach().cpu().numpy().T, dtype=np.float32))
            I = mi.Float(np.ascontiguousarray(intensity.detach().cpu().numpy(), dtype=np.float32).reshape(-1))
            vis = per_light(visibility.vis, lights.shape[0])
            need_maps, need_nb, need_l, need_i = ctx.needs_input_grad
            wrt = ((tuple(ROWS) if need_maps else ()) + (("base_normal",) if need_nb else ()) +
                   (("lights",) if need_l else ()) + (("intensity",) if need_i else ()))
            loss, g = renderer.loss_grad(m, L, I, target, vis, wrt=wrt)
            grads = [None] * 4
            if need_maps:
                grads[0] = torch.from_numpy(map_grads_to_rows(g, renderer.P)).t()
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
            if not s.requires_grad and bool(s == 1.0):
                # loss.backward(): g·1 = g, so no copy (ctx keeps a reference to each, so torch
                # copies rather than writes into them)
                return tuple(ctx.grads)
            return tuple(None if g is None else g * s for g in ctx.grads)

    return _RenderLoss.apply
