"""Specular parameters shared between the pixels of one material (basis BRDFs).

With a flashlight near the camera most pixels never catch their highlight: their half vector
stays outside the GGX lobe in every frame, so their own k_s and α are not observable
(docs/accuracy.md measures 25–70% of the pixels of the quick benchmark objects, whatever the
number of frames). Following the basis-BRDF idea of object capture from flash photos (Lensch et
al. 2003, Nam et al. 2018), the refinement therefore writes, in log space,

    k_s(p) = B_s(p) · exp(Σ_k w_k(p) s_k + r_s(p)),    α(p) = B_α(p) · exp(Σ_k w_k(p) a_k + r_α(p)),
    w(p) = softmax_k(b_k(p)),

with K basis materials (s_k, a_k), per-pixel blending logits b(p) and residuals r(p) (see
:class:`SharedSpecular` for B and the two modes). The basis is optimised from the gradients of
every pixel at once, so a highlight caught anywhere on a material informs all of its pixels. The
logits start from a soft k-means clustering of the starting maps (k_d, k_s, α); the logits and
the residuals move only where a pixel covers its own lobe (the gate), which lets a pixel with
evidence of its own depart from its material.

The map gradients come from the fused renderer (:meth:`DeferredRenderer.loss_grad` w.r.t. the
per-pixel k_s and α); this module applies the chain rule to the basis in Dr.Jit, on the same
arrays, and steps with one fused Adam kernel (``benchmarks/bench_refine.py`` measures what it
costs per iteration).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Offset inside the log of k_d features (keeps dark albedos apart without exploding).
_KD_EPS = 0.02


@dataclass
class SharingConfig:
    """Settings of the shared specular basis in the refinement."""

    materials: int = 6
    """Number K of basis materials (0: no sharing, per-pixel k_s and α)."""
    lr_scale: float = 10.0
    """Factor on the stage's ``lr`` for the basis, which is optimised in log space (a step
    of 0.01 changes k_s or α by 1%)."""
    blend_lr_scale: float = 1.0
    """Factor on ``lr`` for the per-pixel blending logits (0: the clustering's weights stay).
    Each pixel's step is further multiplied by its gate (see ``gate_frames``)."""
    residual_lr_scale: float = 1.0
    """Factor on ``lr`` for per-pixel log-space residuals of k_s and α on top of the basis
    (0: none), gated like the logits: only pixels that observe their own lobe move them."""
    gate_level: float = 0.5
    """The lobe level (fraction of D_max) a frame's half vector must reach for the frame to
    count towards a pixel's gate (0.5: the half maximum, as in ``confidence.exr``)."""
    gate_frames: float = 2.0
    """A pixel's gate is min(1, c / gate_frames), with c the number of frames covering its own
    fitted lobe (:func:`mi_svbrdf.fit.confidence.lobe_coverage`). Adam moves every parameter at
    about ``lr`` whatever the strength of its gradient, so without the gate the pixels that never
    saw a highlight would drift on the noise of the lobe's tail."""
    feature_weights: tuple = (1.0, 0.5, 0.5)
    """Weights of the k_d, α and k_s features in the clustering (after standardising each)."""
    softness: float = 1.0
    """Temperature of the initial soft assignment, in units of the mean within-cluster
    distance: larger values blend neighbouring materials more."""
    warmup: float = 0.0
    """Fraction of the refinement's iterations at the start in which only the basis and k_d
    move (normals and lights held), so that the shared k_s and α settle before the geometry
    can absorb what they do not yet explain."""
    mode: str = "replace"
    """``replace``: the basis replaces the starting k_s and α; ``correct``: one log-space
    correction of k_s and α per material on top of the starting maps (the latent stage keeps
    its spatial structure). See :class:`SharedSpecular`; docs/accuracy.md compares the two."""
    seed: int = 0
    """Seed of the k-means++ initialisation (fits stay bit-reproducible)."""
    kmeans_iterations: int = 30
    """Lloyd iterations of the clustering."""


def material_features(diffuse, specular, roughness, weights=(1.0, 0.5, 0.5)) -> np.ndarray:
    """``(P, 5)`` clustering features of pixels: log k_d (3), log α and log of k_s's mean,
    each standardised over the pixels and weighted."""
    kd = np.log(np.clip(np.asarray(diffuse, np.float64).reshape(-1, 3), 0, None) + _KD_EPS)
    a = np.log(np.clip(np.asarray(roughness, np.float64).reshape(-1), 1e-3, None))[:, None]
    ks = np.log(np.clip(np.asarray(specular, np.float64).reshape(-1, 3).mean(1), 0, None) + 1e-3)[:, None]
    cols = [kd, a, ks]
    out = []
    for c, w in zip(cols, weights):
        sd = float(np.sqrt(((c - c.mean(0)) ** 2).sum(1).mean()))
        out.append((c - c.mean(0)) * (float(w) / max(sd, 1e-3)))
    return np.concatenate(out, 1)


def kmeans(x: np.ndarray, k: int, seed: int = 0, iterations: int = 30) -> tuple:
    """Deterministic k-means (k-means++ start) of rows ``x`` ``(P, D)``: (centres (k', D),
    labels (P,)); k' ≤ k when there are fewer distinct rows."""
    rng = np.random.default_rng(seed)
    P = len(x)
    k = max(1, min(int(k), P))
    centres = [x[int(rng.integers(P))]]
    d2 = ((x - centres[0]) ** 2).sum(1)
    for _ in range(1, k):
        s = d2.sum()
        if s <= 1e-12:
            break
        i = int(np.searchsorted(np.cumsum(d2), rng.uniform(0, s)))
        centres.append(x[min(i, P - 1)])
        d2 = np.minimum(d2, ((x - centres[-1]) ** 2).sum(1))
    c = np.asarray(centres)
    labels = np.zeros(P, np.int64)
    for _ in range(int(iterations)):
        dist = ((x[:, None, :] - c[None]) ** 2).sum(-1)
        labels = dist.argmin(1)
        new = np.stack([x[labels == j].mean(0) if np.any(labels == j) else c[j] for j in range(len(c))])
        if np.allclose(new, c):
            break
        c = new
    keep = np.unique(labels)
    c = c[keep]
    labels = np.searchsorted(keep, labels)
    return c, labels


def _pool(w: np.ndarray, x: np.ndarray) -> np.ndarray:
    """``w @ x`` for weights ``(K, P)`` and per-pixel values ``(P,)`` or ``(P, C)``, without BLAS."""
    return np.einsum("kp,p...->k...", w, x)


def _group(key: str) -> str:
    """The parameter group of an optimiser key (``blend_k`` → ``blend``)."""
    return "blend" if key.startswith("blend_") else key


def softmax(logits: np.ndarray) -> np.ndarray:
    """Softmax over axis 0 of ``(K, P)`` logits."""
    e = np.exp(logits - logits.max(0, keepdims=True))
    return e / e.sum(0, keepdims=True)


class SharedSpecular:
    """The shared basis and blending logits of one refinement, as Dr.Jit arrays with their own
    fused Adam (:class:`mi_svbrdf.fit.optim.Adam`).

    Per pixel, in log space, ``k_s = B_s · exp(Σ_k w_k s_k + r_s)`` and
    ``α = B_α · exp(Σ_k w_k a_k + r_α)`` with the blending weights ``w = softmax(b)``, the
    basis' log factors ``s_k`` (3 channels) and ``a_k``, and gated per-pixel residuals ``r``:

    - mode ``correct``: ``B`` is the starting map (the latent stage's) and the basis
      starts at 0: each material gets one correction of k_s and α on top of the prior's spatial
      structure, found from the highlights anywhere on it;
    - mode ``replace`` (the default): ``B = 1`` and the basis starts at the materials' mean log k_s and log α:
      the basis replaces the starting maps.

    The clustering that starts the logits runs once, in numpy. Every iteration then stays in
    Dr.Jit: the maps, the chain rule from the renderer's per-pixel gradients to the basis (its
    4K sums over the pixels are ``dr.sum`` reductions) and one Adam kernel, with
    the gate as a per-pixel factor on the steps of the logits and residuals.

    Args:
        diffuse, specular, roughness: the starting per-pixel maps (``(P, 3)``, ``(P, 3)``,
            ``(P,)`` numpy) the clustering and the basis start from.
        config: :class:`SharingConfig`.
        lr, beta1: the stage's Adam settings.
        alpha_range: (min, max) of α.
    """

    #: the per-pixel parameters whose steps the gate multiplies
    GATED = ("blend", "res_specular", "res_roughness")

    def __init__(self, diffuse, specular, roughness, config: SharingConfig, lr: float, beta1: float,
                 alpha_range: tuple):
        if config.mode not in ("correct", "replace"):
            raise ValueError(f"SharingConfig.mode: expected 'correct' or 'replace', got {config.mode!r}")
        self.cfg = config
        self.alpha_range = (float(alpha_range[0]), float(alpha_range[1]))
        ks = np.clip(np.asarray(specular, np.float64).reshape(-1, 3), 1e-4, 1.0)
        al = np.clip(np.asarray(roughness, np.float64).reshape(-1), *self.alpha_range)
        x = material_features(diffuse, ks, al, config.feature_weights)
        centres, labels = kmeans(x, config.materials, config.seed, config.kmeans_iterations)
        dist = ((x[:, None, :] - centres[None]) ** 2).sum(-1)           # (P, K)
        within = float(np.mean(dist[np.arange(len(x)), labels])) + 1e-6
        logits = (-dist / (2.0 * config.softness * within)).T            # (K, P)
        w = softmax(logits)
        P, K = len(x), len(centres)
        self._K = K
        if config.mode == "replace":
            wsum = w.sum(1, keepdims=True) + 1e-12
            logS, logA = _pool(w, np.log(ks)) / wsum, _pool(w, np.log(al)) / wsum[:, 0]
            self.base = None
        else:
            logS, logA = np.zeros((K, 3)), np.zeros(K)
            self.base = (ks, al)
        self.lr, self.beta1 = float(lr), float(beta1)
        self.scale = {"log_specular": config.lr_scale, "log_roughness": config.lr_scale,
                      "blend": config.blend_lr_scale, "res_specular": config.residual_lr_scale,
                      "res_roughness": config.residual_lr_scale}
        self._opt = None
        self._gate = np.zeros(P)
        self.load_arrays({"log_specular": logS, "log_roughness": logA, "blend": logits,
                          "res_specular": np.zeros((P, 3)), "res_roughness": np.zeros(P)})

    # -- layout: numpy (K, 3), (K,), (K, P), (P, 3), (P,) <-> Dr.Jit Color3f/Float -------------
    def _to_dr(self, arrays: dict) -> dict:
        import mitsuba as mi
        c3 = lambda a: mi.Color3f(np.ascontiguousarray(np.asarray(a, np.float32).T))
        f1 = lambda a: mi.Float(np.ascontiguousarray(np.asarray(a, np.float32)))
        out = {"log_specular": c3(arrays["log_specular"]), "log_roughness": f1(arrays["log_roughness"]),
               "res_specular": c3(arrays["res_specular"]), "res_roughness": f1(arrays["res_roughness"])}
        blend = np.asarray(arrays["blend"])
        out.update({f"blend_{k}": f1(blend[k]) for k in range(len(blend))})
        return out

    def as_arrays(self, d: dict) -> dict:
        """Numpy float64 arrays in the layout of :meth:`arrays` from Dr.Jit arrays keyed like the
        optimiser (its parameters, moments, or :meth:`gradients`)."""
        c3 = lambda a: np.asarray(a, np.float64).T.copy()
        f1 = lambda a: np.asarray(a, np.float64).copy()
        return {"log_specular": c3(d["log_specular"]), "log_roughness": f1(d["log_roughness"]),
                "res_specular": c3(d["res_specular"]), "res_roughness": f1(d["res_roughness"]),
                "blend": np.stack([f1(d[f"blend_{k}"]) for k in range(self._K)])}

    def _make_opt(self, params: dict):
        from .optim import Adam
        scale = {k: self.scale[_group(k)] for k in params}
        return Adam(params, lr=self.lr, beta1=self.beta1, lr_scale=scale)

    def load_arrays(self, arrays: dict, moments: tuple | None = None, t: int = 0):
        """Set the parameters from numpy arrays in the layout of :meth:`arrays` (and, for a
        checkpoint, Adam's moments and step count)."""
        import mitsuba as mi
        params = self._to_dr(arrays)
        self._opt = self._make_opt(params)
        if moments is not None:
            m, v = (self._to_dr(x) for x in moments)
            self._opt.load_state_dict({"t": t, "params": params, "m": m, "v": v})
        self._base_dr = None
        if self.base is not None:
            self._base_dr = (mi.Color3f(np.ascontiguousarray(self.base[0].T.astype(np.float32))),
                             mi.Float(self.base[1].astype(np.float32)))
        self._set_gate_dr()

    def arrays(self) -> dict:
        """The parameters as float64 numpy arrays: log_specular (K, 3), log_roughness (K,),
        blend (K, P), res_specular (P, 3), res_roughness (P,)."""
        return self.as_arrays(self._opt.params)

    @property
    def t(self) -> int:
        return self._opt.t

    @property
    def gate(self) -> np.ndarray:
        return self._gate

    def _set_gate_dr(self):
        import drjit as dr
        import mitsuba as mi
        g = mi.Float(self._gate.astype(np.float32))
        self._masks = {k: g for k in self._opt.params if _group(k) in self.GATED}
        dr.eval(self._masks)

    def set_gate(self, coverage: np.ndarray):
        """Per-pixel gate from the number of frames covering each pixel's own lobe ``(P,)``."""
        self._gate = np.clip(np.asarray(coverage, np.float64).reshape(-1) / max(self.cfg.gate_frames, 1e-9), 0, 1)
        self._set_gate_dr()

    @property
    def K(self) -> int:
        return self._K

    def _weights_dr(self, p: dict) -> list:
        import drjit as dr
        b = [p[f"blend_{k}"] for k in range(self._K)]
        top = b[0]
        for x in b[1:]:
            top = dr.maximum(top, x)
        e = [dr.exp(x - top) for x in b]
        inv = dr.rcp(sum(e[1:], e[0]))
        return [x * inv for x in e]

    def _raw_dr(self, p: dict, w: list, base) -> tuple:
        import drjit as dr
        import mitsuba as mi
        s, a = p["log_specular"], p["log_roughness"]
        ls, la = p["res_specular"], p["res_roughness"]
        for k in range(self._K):
            ls = ls + w[k] * dr.gather(mi.Color3f, s, k)
            la = la + w[k] * dr.gather(mi.Float, a, k)
        ks, al = dr.exp(ls), dr.exp(la)
        if base is not None:
            ks, al = ks * base[0], al * base[1]
        return ks, al

    def maps_dr(self) -> tuple:
        """(k_s ``mi.Color3f``, α ``mi.Float``) of every pixel, clipped to their ranges."""
        import drjit as dr
        p = {k: dr.detach(v) for k, v in self._opt.params.items()}
        ks, al = self._raw_dr(p, self._weights_dr(p), self._base_dr)
        ks, al = dr.clip(ks, 0.0, 1.0), dr.clip(al, *self.alpha_range)
        dr.eval(ks, al)
        return ks, al

    def weights(self) -> np.ndarray:
        """``(K, P)`` blending weights."""
        import drjit as dr
        p = {k: dr.detach(v) for k, v in self._opt.params.items()}
        return np.stack([np.asarray(x, np.float64) for x in self._weights_dr(p)])

    def basis(self) -> tuple:
        """(s (K, 3), a (K,)): the basis' log factors of k_s and α (mode ``replace``: log k_s
        and log α themselves)."""
        a = self.arrays()
        return a["log_specular"], a["log_roughness"]

    def maps(self, dtype=np.float32) -> tuple:
        """(k_s (P, 3), α (P,)) of every pixel, as numpy."""
        ks, al = self.maps_dr()
        return np.asarray(ks).T.astype(dtype), np.asarray(al).astype(dtype)

    def gradients(self, g_specular, g_roughness) -> dict:
        """The loss gradients of the parameters (Dr.Jit, keyed like the optimiser: ``blend_k``
        per material) from those of the per-pixel k_s (``mi.Color3f``) and α (``mi.Float``).
        Where a map sits clipped at a bound and its gradient pushes further out, the gradient
        is dropped, so that no parameter runs away behind the clip. (Not a ``dr.freeze``
        recording: replaying one was no faster here, 1.0 against 0.93 ms, and a frozen bound
        method ties the instance into a reference cycle whose collection during another
        recording aborted the process.)"""
        import drjit as dr
        p = {k: type(v)(dr.detach(v)) for k, v in self._opt.params.items()}
        return self._gradients(p, self._base_dr, g_specular, g_roughness)

    def _gradients(self, p, base, g_specular, g_roughness) -> dict:
        import drjit as dr
        import mitsuba as mi
        w = self._weights_dr(p)
        ks, al = self._raw_dr(p, w, base)
        lo, hi = self.alpha_range
        gs = dr.select((ks > 1.0) & (g_specular < 0), 0.0, g_specular)
        ga = dr.select(((al > hi) & (g_roughness < 0)) | ((al < lo) & (g_roughness > 0)), 0.0, g_roughness)
        qs, qa = gs * dr.minimum(ks, 1.0), ga * dr.clip(al, lo, hi)        # ∂L/∂(log-space sums)
        K = self._K
        # Σ_p w_k (qs, qa) for every k: dr.sum's reductions (atomic scatter-adds would sum in a
        # different order on every run, and fits are meant to be bit-reproducible)
        idx = dr.arange(mi.UInt32, K)
        dr.eval(w, qs, qa)                    # once, not inside each of the 4K reductions
        pooled = [dr.zeros(mi.Float, K) for _ in range(4)]
        for k in range(K):
            for c, q in enumerate((qs.x, qs.y, qs.z, qa)):
                pooled[c] = dr.select(idx == k, dr.sum(w[k] * q), pooled[c])
        grads = {"log_specular": mi.Color3f(pooled[0], pooled[1], pooled[2]), "log_roughness": pooled[3]}
        if self.scale["blend"] > 0:
            s, a = p["log_specular"], p["log_roughness"]
            c = [dr.dot(qs, dr.gather(mi.Color3f, s, k)) + qa * dr.gather(mi.Float, a, k) for k in range(K)]
            cbar = w[0] * c[0]
            for k in range(1, K):
                cbar = cbar + w[k] * c[k]
            grads.update({f"blend_{k}": w[k] * (c[k] - cbar) for k in range(K)})
        if self.scale["res_specular"] > 0:
            grads["res_specular"], grads["res_roughness"] = qs, qa
        dr.eval(grads)
        return grads

    def set_lr(self, lr: float):
        """The learning rate of the next steps (the stage's schedule; the factors stay)."""
        self.lr = float(lr)
        self._opt.lr = self.lr

    def step(self, g_specular, g_roughness):
        """One Adam step from the loss gradients of the per-pixel k_s and α (Dr.Jit
        ``Color3f``/``Float``, or numpy ``(P, 3)``/``(P,)``). The basis steps on the gradients of
        every pixel; the steps of the per-pixel logits and residuals are multiplied by the gate."""
        import mitsuba as mi
        if isinstance(g_specular, np.ndarray):
            g_specular = mi.Color3f(np.ascontiguousarray(g_specular.T.astype(np.float32)))
        if isinstance(g_roughness, np.ndarray):
            g_roughness = mi.Float(g_roughness.astype(np.float32))
        grads = self.gradients(g_specular, g_roughness)
        self._opt.step(grads=grads, masks={k: self._masks[k] for k in grads if k in self._masks})

    def state_dict(self) -> dict:
        """Flat numpy arrays for a checkpoint (prefix ``s_``)."""
        st = self._opt.state_dict()
        out = {"s_t": np.int64(st["t"]), "s_gate": self._gate}
        for x, d in (("p", st["params"]), ("m", st["m"]), ("v", st["v"])):
            for k, v in self.as_arrays(d).items():
                out[f"s_{x}_{k}"] = v
        return out

    def load_state_dict(self, arrays: dict):
        now = self.arrays()
        for k in now:
            if arrays[f"s_p_{k}"].shape != now[k].shape:
                raise ValueError(f"checkpoint: shared basis {k} has shape {arrays[f's_p_{k}'].shape}, "
                                 f"this fit needs {now[k].shape}")
        get = lambda x: {k: np.array(arrays[f"s_{x}_{k}"]) for k in now}
        self._gate = np.array(arrays["s_gate"])
        self.load_arrays(get("p"), (get("m"), get("v")), int(arrays["s_t"]))

    def summary(self) -> dict:
        """Each basis material's mean k_s and α over its pixels, and its share of the pixels
        (for summary.json)."""
        w = self.weights()
        ks, al = self.maps(np.float64)
        wsum = w.sum(1) + 1e-12
        S, A = _pool(w, ks) / wsum[:, None], _pool(w, al) / wsum
        share = w.sum(1) / w.shape[1]
        return {"mode": self.cfg.mode, "specular": S.round(5).tolist(), "roughness": A.round(5).tolist(),
                "share": share.round(4).tolist(), "gated_share": round(float((self._gate > 0).mean()), 4)}
