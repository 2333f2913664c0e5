"""The ``learned`` initializer: the trained :class:`~mi_svbrdf.initializers.learned.model.InitNet` on I_col.

Steps (all in the capture camera's image space):

1. The mask is the given one, or derived from I_col like the ``image`` initializer does.
2. The network runs at a working resolution (:attr:`LearnedInitConfig.work_res`, the training
   resolution by default; the image is area-resized and zero-padded to a multiple of the
   network's stride) and its outputs are resized back bilinearly.
3. Base normals go from the camera frame to world space (unit, facing the camera by
   construction); depth is the relative depth times the camera distance (or
   :attr:`~mi_svbrdf.initializers.builtin.InitInputs.distance`); positions follow through the camera.
4. k_d takes its colour from I_col (:attr:`LearnedInitConfig.diffuse_source`): the network's
   k_d luminance times the image's smoothed chromaticity. Optionally
   (:attr:`LearnedInitConfig.detail_transfer`, off by default) k_d gets the image's
   own high frequencies back, ``k_d · I_col / blur(I_col)`` clamped, when the working resolution
   is below the image's.
5. Intensity / scale. The network sees an exposure-normalised image, so k_d and k_s are right
   up to one factor (it predicts the training materials' typical level). The collocated render
   of the predicted maps at unit intensity,
   ``R₁ = (k_d/π (n·v) + D F G/(4 n·v)) / d²`` (``F = k_s`` at ``h = v``), is compared with
   I_col over unsaturated, well-lit mask pixels: with the flash intensity ``I`` unknown,
   ``I = median(lum I_col / lum R₁)`` is estimated with the network's k_d level. With ``I``
   known, :attr:`LearnedInitConfig.calibrate` multiplies k_d by the factor that makes the
   collocated render match I_col (median over those pixels, k_s kept; by default), or k_d and
   k_s by ``s = median(lum I_col / (I · lum R₁))``, or keeps the maps as predicted.

Registered as ``learned`` in :data:`mi_svbrdf.initializers.builtin.INITIALIZERS` when :mod:`mi_svbrdf.fit`
is imported (no torch import until it runs). The weights load from the package with no network.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mi_svbrdf.imaging import SaturationRule, luminance
from mi_svbrdf.model import ALPHA_MAX, ALPHA_MIN
from mi_svbrdf.model.numpy_ref import collocated_shading
from mi_svbrdf.initializers.builtin import (InitInputs, InitResult, check_collocated, depth_to_positions,
                                            object_mask, register_initializer)


@dataclass
class LearnedInitConfig:
    """Settings of the ``learned`` initializer."""

    weights: str | None = None
    """Checkpoint path; None loads the shipped ``mi_svbrdf/init/weights/init_net.pt``."""
    work_res: int | None = 128
    """Longest image side the network runs at (rounded to its stride); None: the image's own
    size (padded to the stride)."""
    depth_scale: str = "auto"
    """Where the depth's relief gets its size: ``network`` (as predicted), ``silhouette`` (the
    network's relief scaled to the silhouette inflation's, which is in world units for the
    camera's fov and distance; see :func:`lens_scaled_depth`), or ``auto``: the network's
    inside ``trained_fov``, the silhouette's outside it, where the network extrapolates."""
    trained_fov: tuple = (40.0, 70.0)
    """Horizontal fov range (degrees) of the network's training captures
    (:attr:`mi_svbrdf.initializers.learned.data.SampleConfig.fov_range`)."""
    tta: bool = True
    """Average the outputs over the four mirror flips of the input (4x the network time)."""
    detail_transfer: bool = False
    """Restore the image's high frequencies in k_d when ``work_res`` is below the image size
    (off by default: docs/defaults.md)."""
    detail_clamp: tuple = (0.5, 2.0)
    """Range of the detail ratio ``I_col / blur(I_col)``."""
    calibrate: str = "diffuse"
    """With the flash intensity known: ``both`` scales k_d and k_s by one factor so that the
    collocated render of the predicted maps matches I_col; ``diffuse`` fits the factor to k_d
    alone (k_s kept; the default, best on the held-out validation pool, see MODEL_CARD.md);
    ``none`` keeps the network's maps. With the intensity unknown it is always estimated from
    that render."""
    diffuse_source: str = "chroma"
    """Where k_d comes from: ``network`` (its output as is), ``chroma`` (the network's k_d
    luminance times I_col's per-pixel chromaticity, smoothed; the network's own colours are
    weak after a short training), or ``shading`` (I_col minus the predicted specular, divided by
    the predicted diffuse shading, like the ``image`` initializer but with the learned geometry;
    the network's k_d at saturated or grazing pixels)."""
    chroma_sigma: float = 1.0
    """Gaussian blur (pixels) of the chromaticity used by ``diffuse_source="chroma"``."""
    min_cos: float = 0.2
    """Floor of ``n·v`` in the ``shading`` division; below it the network's k_d is kept."""
    calib_min_cos: float = 0.4
    """Only mask pixels with ``n·v`` at least this take part in the calibration."""
    saturation_level: float = SaturationRule().collocated_linear
    """As :attr:`mi_svbrdf.initializers.builtin.MaterialInitConfig.saturation_level`."""
    mask_threshold: float | None = None
    """Mask from I_col (no mask given): linear luminance threshold, None for Otsu."""
    mask_method: str = "otsu_log"
    """Mask from I_col: ``otsu_log`` or ``otsu_srgb`` (see ``mask_from_collocated``)."""
    fill_holes: bool = True
    """Mask from I_col: fill its holes."""

    def __post_init__(self):
        if self.calibrate not in ("both", "diffuse", "none"):
            raise ValueError(f"LearnedInitConfig.calibrate must be 'both', 'diffuse' or 'none', "
                             f"got {self.calibrate!r}")
        if self.depth_scale not in ("auto", "silhouette", "network"):
            raise ValueError(f"LearnedInitConfig.depth_scale must be 'auto', 'silhouette' or 'network', "
                             f"got {self.depth_scale!r}")
        if self.diffuse_source not in ("network", "chroma", "shading"):
            raise ValueError(f"LearnedInitConfig.diffuse_source must be 'network', 'chroma' or "
                             f"'shading', got {self.diffuse_source!r}")
        if self.work_res is not None and int(self.work_res) < 16:
            raise ValueError(f"LearnedInitConfig.work_res must be >= 16 or None, "
                             f"got {self.work_res}")
        lo, hi = self.detail_clamp
        if not 0 < lo <= 1 <= hi:
            raise ValueError(f"LearnedInitConfig.detail_clamp must satisfy 0 < lo <= 1 <= hi, "
                             f"got {self.detail_clamp}")


_MODELS: dict = {}


def get_model(weights=None):
    """The network of ``weights`` (default: shipped), loaded once per path."""
    from mi_svbrdf.initializers.learned.model import DEFAULT_WEIGHTS, load_model
    key = str(weights or DEFAULT_WEIGHTS)
    if key not in _MODELS:
        _MODELS[key] = load_model(key)
    return _MODELS[key]


def _resize(a: np.ndarray, w: int, h: int, area: bool) -> np.ndarray:
    import cv2
    interp = cv2.INTER_AREA if area else cv2.INTER_LINEAR
    out = cv2.resize(np.ascontiguousarray(a, dtype=np.float32), (w, h), interpolation=interp)
    return out.reshape((h, w) + a.shape[2:])


def run_network(model, image: np.ndarray, mask: np.ndarray, fov_deg: float,
                work_res: int | None, tta: bool = False) -> dict:
    """Network outputs resized to the image, ``(H, W, C)`` numpy float64 (normal: camera frame).

    The image is area-resized so that its longest side is ``work_res`` (a multiple of the stride)
    and zero-padded right/bottom to the stride; the pad is cropped away again. With ``tta`` the
    outputs are the mean over the four left-right / up-down flips of the input (the flipped
    input's ray slopes are the mirrored grid's, and normals are flipped back).
    """
    import torch
    from mi_svbrdf.initializers.learned.model import prepare_input
    H, W = mask.shape
    s = model.stride
    if work_res is None:
        w, h = W, H
    else:
        k = int(work_res) / max(H, W)
        w, h = max(s, round(W * k)), max(s, round(H * k))
    img = image if (w, h) == (W, H) else _resize(image, w, h, True)
    m = mask if (w, h) == (W, H) else _resize(mask.astype(np.float32), w, h, True) > 0.5
    if not m.any():
        m = _resize(mask.astype(np.float32), w, h, True) > 0
    x = prepare_input(img, m, fov_deg)
    # The fov is horizontal over the (unpadded) width: rays keep their slopes when padding.
    pw, ph = -(-w // s) * s, -(-h // s) * s
    if (pw, ph) != (w, h):
        xp = np.zeros((6, ph, pw), np.float32)
        xp[:3] = np.log(0.02)                      # the network's "background" value
        xp[:, :h, :w] = x
        # slopes of the padded grid, continued beyond the image with the same pixel pitch
        t = np.tan(np.radians(fov_deg) / 2)
        col = (2 * (np.arange(pw) + 0.5) / w - 1) * t
        row = (1 - 2 * (np.arange(ph) + 0.5) / h) * t * h / w
        xp[4] = np.broadcast_to(col[None, :], (ph, pw))
        xp[5] = np.broadcast_to(row[:, None], (ph, pw))
        x = xp
    xt = torch.from_numpy(x[None])
    flips = [(False, False), (True, False), (False, True), (True, True)]
    flips = flips if tta else flips[:1]
    acc = {}
    with torch.no_grad():
        for fx, fy in flips:      # test-time flips: the collocated image is mirror-symmetric
            dims = [d for d, f in ((3, fx), (2, fy)) if f]
            xi = xt.flip(dims) if dims else xt
            if fx:
                xi = xi.clone()
                xi[:, 4] = -xi[:, 4]
            if fy:
                xi = xi.clone() if not fx else xi
                xi[:, 5] = -xi[:, 5]
            o = model(xi.contiguous(memory_format=torch.channels_last))
            for k, v in o.items():
                v = v.flip(dims) if dims else v
                if k == "normal":
                    v = v * torch.tensor([-1.0 if fx else 1.0, -1.0 if fy else 1.0, 1.0]
                                         ).view(1, 3, 1, 1)
                acc[k] = acc.get(k, 0) + v / len(flips)
    out = acc
    res = {}
    for k, v in out.items():
        a = v[0].permute(1, 2, 0).numpy()[:h, :w].astype(np.float32)
        if (w, h) != (W, H):
            a = _resize(a, W, H, False)
            if a.ndim == 2:
                a = a[..., None]
        res[k] = a.astype(np.float64)
    n = res["normal"]
    res["normal"] = n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
    res["work_size"] = (w, h)
    return res


def _chroma_diffuse(c, kd, mask, sat, sigma) -> np.ndarray:
    """The network's k_d luminance times I_col's chromaticity (``rgb / lum``, blurred over the
    unsaturated mask pixels; the network's own chromaticity where there are none)."""
    import cv2
    lum = luminance(c)
    ok = mask & ~sat & (lum > 1e-4)
    w = ok.astype(np.float64)
    chroma = np.where(ok[..., None], c / np.maximum(lum, 1e-12)[..., None], 0.0)
    if sigma > 0:
        num = np.stack([cv2.GaussianBlur(chroma[..., i], (0, 0), sigma) for i in range(3)], -1)
        den = cv2.GaussianBlur(w, (0, 0), sigma)
    else:
        num, den = chroma, w
    have = den > 1e-3
    chroma = num / np.maximum(den, 1e-12)[..., None]
    lk = luminance(kd)
    own = kd / np.maximum(lk, 1e-6)[..., None]
    chroma = np.where(have[..., None], chroma, own)
    return np.clip(lk[..., None] * chroma, 0.0, 1.0)


def lens_scaled_depth(depth: np.ndarray, mask: np.ndarray, camera, distance=None) -> tuple:
    """The network's depth with its relief put into world units by the silhouette and the lens.

    The network was trained at one field of view, and predicts a relief (depth below the
    object's silhouette) of the size objects had there, whatever the lens: under a long lens it
    is several times too deep (a sphere at fov 10° came out 5.7× deeper than wide). The
    silhouette inflation (:func:`~mi_svbrdf.initializers.builtin.depth_from_silhouette`)
    measures relief in world units from the fov and distance, so it fixes the scale: the
    network's relief ``r`` (its silhouette depth, the median over the mask's border pixels, minus
    its depth, at least 0) is scaled by ``mean(r_inflated) / mean(r)`` and hung from the
    inflation's silhouette depth. The network keeps the shape, the camera the size. Returns
    ``(depth, scale)``."""
    import cv2
    from mi_svbrdf.initializers.builtin import depth_from_silhouette
    inflated, dinfo = depth_from_silhouette(mask, camera, distance)
    base = dinfo["base_depth"]
    border = mask & ~(cv2.erode(mask.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0)
    rim = float(np.median(depth[border])) if border.any() else float(depth[mask].max())
    relief = np.maximum(rim - depth, 0.0)
    r_net, r_inf = float(relief[mask].mean()), float((base - inflated)[mask].mean())
    scale = r_inf / r_net if r_net > 0 else 0.0
    return np.where(mask, base - scale * relief, 0.0), scale


def init_learned(inputs: InitInputs, config: LearnedInitConfig | None = None) -> InitResult:
    """The ``learned`` initializer (see the module docstring)."""
    import cv2
    from mi_svbrdf.initializers.learned.data import camera_frame
    cfg = config or LearnedInitConfig()
    cam = inputs.camera
    c = check_collocated(inputs.collocated, cam)
    mask, info = object_mask(inputs, c, cfg)
    model = get_model(cfg.weights)
    out = run_network(model, c, mask, cam.fov_deg, cfg.work_res, cfg.tta)
    info["work_size"] = out.pop("work_size")
    H, W = mask.shape
    dist = float(cam.distance if inputs.distance is None else inputs.distance)
    if not dist > 0:
        raise ValueError(f"distance must be positive, got {inputs.distance}")
    # ---- geometry: camera frame -> world; the view-frame construction keeps n·v > 0, and the
    # bilinear resize of unit vectors towards the camera stays towards the camera.
    R = camera_frame(cam)
    nb = out["normal"] @ R
    _, _, fwd = cam.axes()
    depth = np.where(mask, out["depth"][..., 0] * dist, 0.0)
    lo, hi = cfg.trained_fov
    if cfg.depth_scale == "silhouette" or (cfg.depth_scale == "auto" and not lo <= cam.fov_deg <= hi):
        depth, info["depth_relief_scale"] = lens_scaled_depth(depth, mask, cam, inputs.distance)
    positions = depth_to_positions(depth, cam)
    v = np.asarray(cam.origin) - positions
    v /= np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-12)
    back = (nb * v).sum(-1) < 1e-3          # can only come from resizing across a fold
    if (back & mask).any():
        nb = np.where(back[..., None], nb + (1e-3 - (nb * v).sum(-1, keepdims=True)) * v, nb)
        nb /= np.linalg.norm(nb, axis=-1, keepdims=True)
    info["refaced_normals"] = int((back & mask).sum())
    # ---- materials
    kd = np.clip(out["diffuse"], 0.0, 1.0)
    ks = np.clip(out["specular"], 0.0, 1.0)
    alpha = np.clip(out["roughness"][..., 0], ALPHA_MIN, ALPHA_MAX)
    if cfg.detail_transfer and max(info["work_size"]) < max(H, W):
        k = max(H, W) / max(info["work_size"])
        sigma = 0.5 * k
        lum = luminance(c)
        wgt = mask.astype(np.float64)
        blur = cv2.GaussianBlur(lum * wgt, (0, 0), sigma) / np.maximum(
            cv2.GaussianBlur(wgt, (0, 0), sigma), 1e-6)
        ratio = np.clip(lum / np.maximum(blur, 1e-6), *cfg.detail_clamp)
        kd = np.clip(kd * np.where(mask, ratio, 1.0)[..., None], 0.0, 1.0)
    sat = (c >= cfg.saturation_level).any(-1) if inputs.saturated is None else \
        np.asarray(inputs.saturated, dtype=bool)
    if cfg.diffuse_source in ("chroma", "shading"):
        kd = _chroma_diffuse(c, kd, mask, sat, cfg.chroma_sigma)
    r1 = collocated_shading(nb, positions, cam.origin, kd, ks, alpha)
    cos = (nb * v).sum(-1)
    good = mask & ~sat & (cos >= cfg.calib_min_cos) & (luminance(r1) > 0) & (luminance(c) > 0)
    if good.sum() < 10:
        good = mask & ~sat & (luminance(r1) > 0) & (luminance(c) > 0)
    lc, l1 = luminance(c), luminance(r1)
    ratio = lc[good] / l1[good] if good.any() else np.array([1.0])
    est = inputs.intensity is None
    if est:
        intensity = float(np.median(ratio))
        scale = 1.0
    elif cfg.calibrate == "none":
        intensity = float(inputs.intensity)
        scale = 1.0
    else:
        intensity = float(inputs.intensity)
        if cfg.calibrate == "both":
            scale = float(np.median(ratio)) / intensity
        else:   # I_col / I = s · diffuse part + specular part, solved for s per pixel
            rd = luminance(collocated_shading(nb, positions, cam.origin, kd, 0 * ks, alpha))
            spec = l1 - rd
            okd = good & (rd > 1e-12)
            scale = float(np.median((lc[okd] / intensity - spec[okd]) / rd[okd])) \
                if okd.any() else 1.0
    if not (np.isfinite(intensity) and intensity > 0):
        raise ValueError(f"learned initializer: flash intensity must be positive and finite, "
                         f"got {intensity}")
    if not (np.isfinite(scale) and scale > 0):
        scale = 1.0
    kd = np.clip(kd * scale, 0.0, 1.0)
    if cfg.diffuse_source == "shading":
        spec = collocated_shading(nb, positions, cam.origin, 0 * kd, ks, alpha)
        d2 = np.maximum(((np.asarray(cam.origin) - positions) ** 2).sum(-1), 1e-12)
        kd_s = (c / intensity - spec) * (np.pi * d2 / np.maximum(cos, cfg.min_cos))[..., None]
        use = mask & ~sat & (cos >= cfg.min_cos)
        kd = np.where(use[..., None], np.clip(kd_s, 0.0, 1.0), kd)
    if cfg.calibrate == "both":
        ks = np.clip(ks * scale, 0.0, 1.0)
    info.update({"albedo_scale": scale, "calibration_pixels": int(good.sum()), "distance": dist})
    # ---- outside the mask: what InitResult promises
    m3 = mask[..., None]
    ks_fill = np.median(ks[mask], axis=0)
    a_fill = float(np.median(alpha[mask]))
    nd = np.zeros((H, W, 3), np.float32)
    nd[..., 2] = 1.0
    return InitResult(
        mask=mask, depth=depth.astype(np.float32),
        positions=np.where(m3, positions, 0.0).astype(np.float32),
        base_normal=np.where(m3, nb, -fwd).astype(np.float32),
        diffuse=np.where(m3, kd, 0.0).astype(np.float32),
        specular=np.where(m3, ks, ks_fill).astype(np.float32),
        roughness=np.where(mask, alpha, a_fill).astype(np.float32), detail_normal=nd,
        intensity=intensity, intensity_estimated=est, initializer="learned", info=info)


def register() -> None:
    """Register ``learned`` in :data:`mi_svbrdf.initializers.builtin.INITIALIZERS` (idempotent)."""
    register_initializer("learned", init_learned, LearnedInitConfig, False,
                         "U-Net trained on synthetic collocated scans: depth, base normal, "
                         "k_d, alpha, k_s from the collocated image")


register()
