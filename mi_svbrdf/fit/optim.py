"""A fused Adam over a dict of Dr.Jit arrays, for the fitting loops.

It follows ``mi.ad.Adam``'s mapping interface (``opt[key]``) but updates every parameter in one
scheduled kernel, with the step count and learning rate as opaque scalars so that the kernel is
compiled once and replayed on every iteration. Its state round-trips through numpy for
checkpoints.
"""
from __future__ import annotations

from typing import Callable

import numpy as np

from ..render.frozen import call_frozen


class Adam:
    """Adam (Kingma & Ba) over named Dr.Jit arrays.

    Args:
        params: name → Dr.Jit array (any Dr.Jit type); copied, then grad-enabled.
        lr: learning rate (the paper: 1e-3).
        beta1: first-moment decay (the paper: 0.5).
        beta2: second-moment decay.
        eps: denominator guard.
        lr_scale: optional name → factor on ``lr`` for that parameter.
        project: optional name → function applied to the parameter after each step (constraints
            such as clamping albedos or normalising normals).
    """

    def __init__(self, params: dict, *, lr: float = 1e-3, beta1: float = 0.5, beta2: float = 0.999,
                 eps: float = 1e-8, lr_scale: dict | None = None,
                 project: dict[str, Callable] | None = None):
        import drjit as dr
        self.lr, self.beta1, self.beta2, self.eps = float(lr), float(beta1), float(beta2), float(eps)
        self.lr_scale = dict(lr_scale or {})
        self.project = dict(project or {})
        self.t = 0
        self.params, self.m, self.v = {}, {}, {}
        for k, x in params.items():
            x = type(x)(dr.detach(x))
            self.params[k] = x
            self.m[k] = dr.zeros(type(x), dr.width(x))
            self.v[k] = dr.zeros(type(x), dr.width(x))
        dr.eval(self.params, self.m, self.v)
        for x in self.params.values():
            dr.enable_grad(x)
        self._update = self._make_update()

    def keys(self):
        return self.params.keys()

    def __getitem__(self, key):
        return self.params[key]

    def __setitem__(self, key, value):
        import drjit as dr
        value = type(self.params[key])(dr.detach(value))
        dr.enable_grad(value)
        self.params[key] = value

    def step(self, keys=None, grads: dict | None = None, masks: dict | None = None):
        """One Adam step on ``keys`` (default: all, or the keys of ``grads``).

        The gradients are those accumulated by ``dr.backward``, or given explicitly as ``grads``
        (name → array, e.g. from :meth:`DeferredRenderer.loss_grad`). ``masks`` (name → array
        of the parameter's width) multiplies that parameter's step lane by lane (the moments
        still update): a lane whose mask is 0 does not move."""
        import drjit as dr
        import mitsuba as mi
        self.t += 1
        b1, b2 = self.beta1, self.beta2
        # bias-corrected step size, opaque so the kernel does not change between iterations
        scale = dr.opaque(mi.Float, self.lr * np.sqrt(1 - b2 ** self.t) / (1 - b1 ** self.t))
        if keys is None:
            keys = list(self.params.keys() if grads is None else grads.keys())
        keys = tuple(keys)
        g = {k: (dr.grad(self.params[k]) if grads is None else grads[k]) for k in keys}
        sub = lambda d: {k: d[k] for k in keys}
        det = {k: type(self.params[k])(dr.detach(self.params[k])) for k in keys}
        masks = {k: masks[k] for k in keys if k in masks} if masks else {}
        new, m, v = call_frozen(self._update, det, sub(self.m), sub(self.v), g, scale, masks)
        self.params.update(new)
        self.m.update(m)
        self.v.update(v)
        if grads is None:
            for k in keys:
                dr.enable_grad(self.params[k])

    def _make_update(self):
        """The update of every parameter in one kernel, as a ``dr.freeze`` recording (replayed
        without Python tracing; re-recorded per set of keys). Pure: all arrays are arguments."""
        import drjit as dr
        b1, b2, eps = self.beta1, self.beta2, self.eps
        lr_scale, project = dict(self.lr_scale), dict(self.project)

        def update(x, m, v, g, scale, masks):
            out_x, out_m, out_v = {}, {}, {}
            for k in x:
                mk = b1 * m[k] + (1 - b1) * g[k]
                vk = b2 * v[k] + (1 - b2) * dr.square(g[k])
                delta = (scale * lr_scale.get(k, 1.0)) * mk / (dr.sqrt(vk) + eps)
                nk = x[k] - (delta * masks[k] if k in masks else delta)
                if k in project:
                    nk = project[k](nk)
                out_x[k], out_m[k], out_v[k] = type(x[k])(nk), mk, vk
            dr.eval(out_x, out_m, out_v)
            return out_x, out_m, out_v
        return dr.freeze(update)

    def zero_grad(self):
        import drjit as dr
        for x in self.params.values():
            dr.clear_grad(x)

    def state_dict(self) -> dict:
        """Parameters and moments as numpy arrays (for checkpoints)."""
        return {"t": self.t,
                "params": {k: np.asarray(v) for k, v in self.params.items()},
                "m": {k: np.asarray(v) for k, v in self.m.items()},
                "v": {k: np.asarray(v) for k, v in self.v.items()}}

    def load_state_dict(self, state: dict):
        import drjit as dr
        self.t = int(state["t"])
        for k in self.params:
            T = type(self.params[k])
            self.params[k] = T(state["params"][k])
            self.m[k] = T(state["m"][k])
            self.v[k] = T(state["v"][k])
        dr.eval(self.params, self.m, self.v)
        for x in self.params.values():
            dr.enable_grad(x)
