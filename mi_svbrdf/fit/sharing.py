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
per-pixel k_s and α); this module applies the chain rule to the basis in vectorised numpy over
``K × P`` arrays (``benchmarks/bench_refine.py`` measures what it costs per iteration).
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
    its spatial structure). See :class:`SharedSpecular`; docs/accuracy.md compares the two
    (``replace`` was better on 3 of the 4 objects where both were measured)."""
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


def _mix(w: np.ndarray, x: np.ndarray) -> np.ndarray:
    """``w.T @ x`` for weights ``(K, P)`` and per-basis values ``(K,)`` or ``(K, C)``, without
    BLAS: its thread pool makes these thin products 100× slower on a loaded 2-core machine
    (measured: 107 ms per step at 256² with ``@``)."""
    return np.einsum("kp,k...->p...", w, x)


def _pool(w: np.ndarray, x: np.ndarray) -> np.ndarray:
    """``w @ x`` for weights ``(K, P)`` and per-pixel values ``(P,)`` or ``(P, C)``, without BLAS."""
    return np.einsum("kp,p...->k...", w, x)


def softmax(logits: np.ndarray) -> np.ndarray:
    """Softmax over axis 0 of ``(K, P)`` logits."""
    e = np.exp(logits - logits.max(0, keepdims=True))
    return e / e.sum(0, keepdims=True)


class SharedSpecular:
    """The shared basis and blending logits of one refinement, with their own Adam.

    Per pixel, in log space, ``k_s = B_s · exp(Σ_k w_k s_k + r_s)`` and
    ``α = B_α · exp(Σ_k w_k a_k + r_α)`` with the blending weights ``w = softmax(b)``, the
    basis' log factors ``s_k`` (3 channels) and ``a_k``, and gated per-pixel residuals ``r``:

    - mode ``correct``: ``B`` is the starting map (the latent stage's) and the basis
      starts at 0: each material gets one correction of k_s and α on top of the prior's spatial
      structure, found from the highlights anywhere on it;
    - mode ``replace`` (the default): ``B = 1`` and the basis starts at the materials' mean log k_s and log α:
      the basis replaces the starting maps.

    Args:
        diffuse, specular, roughness: the starting per-pixel maps (``(P, 3)``, ``(P, 3)``,
            ``(P,)`` numpy) the clustering and the basis start from.
        config: :class:`SharingConfig`.
        lr, beta1: the stage's Adam settings.
        alpha_range: (min, max) of α.
    """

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
        if config.mode == "replace":
            wsum = w.sum(1, keepdims=True) + 1e-12
            logS, logA = _pool(w, np.log(ks)) / wsum, _pool(w, np.log(al)) / wsum[:, 0]
            self.base = (np.ones((P, 3)), np.ones(P))
        else:
            logS, logA = np.zeros((K, 3)), np.zeros(K)
            self.base = (ks, al)
        self.params = {"log_specular": logS, "log_roughness": logA, "blend": logits,
                       "res_specular": np.zeros((P, 3)), "res_roughness": np.zeros(P)}
        self.gate = np.zeros(P)
        self.m = {k: np.zeros_like(v) for k, v in self.params.items()}
        self.v = {k: np.zeros_like(v) for k, v in self.params.items()}
        self.t = 0
        self.lr, self.beta1, self.beta2 = float(lr), float(beta1), 0.999
        self.scale = {"log_specular": config.lr_scale, "log_roughness": config.lr_scale,
                      "blend": config.blend_lr_scale, "res_specular": config.residual_lr_scale,
                      "res_roughness": config.residual_lr_scale}
        #: parameters whose per-pixel steps are multiplied by the gate, and the gate's layout
        self._gated = {"blend": lambda g: g[None, :], "res_specular": lambda g: g[:, None],
                       "res_roughness": lambda g: g}

    def set_gate(self, coverage: np.ndarray):
        """Per-pixel gate from the number of frames covering each pixel's own lobe ``(P,)``."""
        self.gate = np.clip(np.asarray(coverage, np.float64).reshape(-1) / max(self.cfg.gate_frames, 1e-9), 0, 1)

    @property
    def K(self) -> int:
        return int(self.params["blend"].shape[0])

    def weights(self) -> np.ndarray:
        """``(K, P)`` blending weights."""
        return softmax(self.params["blend"])

    def basis(self) -> tuple:
        """(s (K, 3), a (K,)): the basis' log factors of k_s and α (mode ``replace``: log k_s
        and log α themselves)."""
        return self.params["log_specular"], self.params["log_roughness"]

    def _raw(self, w=None) -> tuple:
        w = self.weights() if w is None else w
        s, a = self.basis()
        ks = self.base[0] * np.exp(_mix(w, s) + self.params["res_specular"])
        al = self.base[1] * np.exp(_mix(w, a) + self.params["res_roughness"])
        return ks, al

    def maps(self, dtype=np.float32) -> tuple:
        """(k_s (P, 3), α (P,)) of every pixel."""
        ks, al = self._raw()
        return np.clip(ks, 0.0, 1.0).astype(dtype), np.clip(al, *self.alpha_range).astype(dtype)

    def step(self, g_specular: np.ndarray, g_roughness: np.ndarray):
        """One Adam step from the loss gradients of the per-pixel k_s ``(P, 3)`` and α ``(P,)``.

        The basis steps on the gradients of every pixel; the steps of the per-pixel logits and
        residuals are multiplied by the gate. Where a map sits clipped at a bound and its
        gradient pushes further out, the gradient is dropped, so that no parameter runs away
        behind the clip."""
        w = self.weights()
        s, a = self.basis()
        ks, al = self._raw(w)
        gs = np.asarray(g_specular, np.float64)
        ga = np.asarray(g_roughness, np.float64)
        lo, hi = self.alpha_range
        gs = np.where((ks > 1.0) & (gs < 0), 0.0, gs)
        ga = np.where(((al > hi) & (ga < 0)) | ((al < lo) & (ga > 0)), 0.0, ga)
        qs, qa = gs * np.minimum(ks, 1.0), ga * np.clip(al, lo, hi)      # ∂L/∂(log-space sums)
        grads = {"log_specular": _pool(w, qs), "log_roughness": _pool(w, qa)}
        if self.scale["blend"] > 0:
            c = np.einsum("pc,kc->pk", qs, s) + qa[:, None] * a[None]    # (P, K): ∂L/∂w_k
            cbar = (c * w.T).sum(1, keepdims=True)
            grads["blend"] = (w.T * (c - cbar)).T
        if self.scale["res_specular"] > 0:
            grads["res_specular"], grads["res_roughness"] = qs, qa
        self.t += 1
        b1, b2 = self.beta1, self.beta2
        step = self.lr * np.sqrt(1 - b2 ** self.t) / (1 - b1 ** self.t)
        for k, g in grads.items():
            self.m[k] = b1 * self.m[k] + (1 - b1) * g
            self.v[k] = b2 * self.v[k] + (1 - b2) * g * g
            delta = step * self.scale[k] * self.m[k] / (np.sqrt(self.v[k]) + 1e-8)
            if k in self._gated:
                delta = delta * self._gated[k](self.gate)
            self.params[k] = self.params[k] - delta

    def state_dict(self) -> dict:
        """Flat numpy arrays for a checkpoint (prefix ``s_``)."""
        out = {"s_t": np.int64(self.t), "s_gate": self.gate}
        for k in self.params:
            out[f"s_p_{k}"], out[f"s_m_{k}"], out[f"s_v_{k}"] = self.params[k], self.m[k], self.v[k]
        return out

    def load_state_dict(self, arrays: dict):
        for k in self.params:
            if arrays[f"s_p_{k}"].shape != self.params[k].shape:
                raise ValueError(f"checkpoint: shared basis {k} has shape {arrays[f's_p_{k}'].shape}, "
                                 f"this fit needs {self.params[k].shape}")
            self.params[k], self.m[k], self.v[k] = (np.array(arrays[f"s_{x}_{k}"]) for x in "pmv")
        self.t = int(arrays["s_t"])
        self.gate = np.array(arrays["s_gate"])

    def summary(self) -> dict:
        """Each basis material's mean k_s and α over its pixels, and its share of the pixels
        (for summary.json)."""
        w = self.weights()
        ks, al = self.maps(np.float64)
        wsum = w.sum(1) + 1e-12
        S, A = _pool(w, ks) / wsum[:, None], _pool(w, al) / wsum
        share = w.sum(1) / w.shape[1]
        return {"mode": self.cfg.mode, "specular": S.round(5).tolist(), "roughness": A.round(5).tolist(),
                "share": share.round(4).tolist(), "gated_share": round(float((self.gate > 0).mean()), 4)}
