"""Coarse-to-fine latent schedule (issue 25): the first latent iterations at a lower resolution.

A latent iteration at 1/2 of the fitting resolution decodes and renders a quarter of the pixels.
With :attr:`LatentConfig.coarse_iterations` the pipeline first fits the scan at
``resolution / coarse_factor`` (light search, specular start search and that many latent
iterations, no refinement), then starts the full-resolution latent stage from that fit:

* the lights and the flash intensity are the coarse fit's, unchanged (world space);
* k_d, k_s, α and the detail normal are the coarse maps, upsampled (:func:`upsample_maps`);
* the base normal keeps the full-resolution geometry's detail and takes over the coarse fit's
  correction of it: ``normalize(n_init + up(n_coarse - n_coarse_init))``.

This module holds the two pure pieces (the coarse config and the upsampling); the pipeline
runs the coarse fit.
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np

#: Maps the coarse fit hands on, upsampled as they are.
UPSAMPLED = ("diffuse", "specular", "roughness", "detail_normal")


def coarse_resolution(fine_width: int, scan_width: int, factor: int) -> int:
    """The coarse fit's width, ``fine_width // factor``; refused (naming the setting) when the
    scan's width is not an integer multiple of it."""
    w = int(fine_width) // int(factor)
    if w < 8 or scan_width % w or (scan_width // w) * w != scan_width:
        raise ValueError(f"latent.coarse_factor (--coarse-factor) {factor}: the coarse width {fine_width} // {factor} "
                         f"= {w} must be at least 8 and divide the scan's width {scan_width}; choose another factor "
                         "or --res")
    return w


def coarse_config(cfg, width: int):
    """The :class:`~mi_svbrdf.fit.pipeline.FitConfig` of the coarse fit of ``cfg``: at ``width``,
    ``cfg.latent.coarse_iterations`` latent iterations, no refinement, no coarse fit of its own."""
    lat = replace(cfg.latent, iterations=cfg.latent.coarse_iterations, coarse_iterations=0)
    return replace(cfg, resolution=int(width), latent=lat, refine=replace(cfg.refine, iterations=0, light_trial=0))


def fill_background(img: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """``img`` (H, W, C) with every pixel off ``mask`` set to its nearest object pixel's value
    (city-block distance, ties broken by scan order): a fixed rule, so the result is the same on
    every run. An empty mask is returned unchanged."""
    mask = np.asarray(mask, bool)
    if not mask.any() or mask.all():
        return np.array(img, copy=True)
    H, W = mask.shape
    src = np.where(mask.reshape(-1), np.arange(H * W), -1).reshape(H, W)
    # grow the nearest-source index outwards one pixel per pass (4-neighbourhood, fixed order)
    while (src < 0).any():
        grown = src.copy()
        for sl_to, sl_from in (((slice(1, None), slice(None)), (slice(None, -1), slice(None))),
                               ((slice(None, -1), slice(None)), (slice(1, None), slice(None))),
                               ((slice(None), slice(1, None)), (slice(None), slice(None, -1))),
                               ((slice(None), slice(None, -1)), (slice(None), slice(1, None)))):
            t, f = grown[sl_to], src[sl_from]
            take = (t < 0) & (f >= 0)
            t[take] = f[take]
        src = grown
    flat = np.asarray(img).reshape(H * W, -1)
    return flat[src.reshape(-1)].reshape(np.asarray(img).shape)


def upsample(img: np.ndarray, shape: tuple) -> np.ndarray:
    """Bilinear upsampling of ``img`` (h, w, C) by an integer factor to ``shape`` (H, W), pixel
    centres aligned (the inverse of an area downsampling), edges clamped."""
    h, w = img.shape[:2]
    H, W = int(shape[0]), int(shape[1])
    if H % h or W % w or H // h != W // w:
        raise ValueError(f"upsample: {h}x{w} does not scale to {H}x{W} by one integer factor")
    f = H // h

    def axis(n_out, n_in):
        x = (np.arange(n_out, dtype=np.float64) + 0.5) / f - 0.5
        i0 = np.clip(np.floor(x).astype(np.int64), 0, n_in - 1)
        i1 = np.clip(i0 + 1, 0, n_in - 1)
        t = np.clip(x - np.floor(x), 0.0, 1.0)
        t = np.where(x < 0, 0.0, np.where(x > n_in - 1, 1.0, t))
        return i0, i1, t.astype(np.float32)
    r0, r1, tr = axis(H, h)
    c0, c1, tc = axis(W, w)
    a = np.asarray(img, np.float32)
    top = a[r0] * (1 - tr)[:, None, None] + a[r1] * tr[:, None, None]
    return (top[:, c0] * (1 - tc)[None, :, None] + top[:, c1] * tc[None, :, None]).astype(np.float32)


def _unit(n: np.ndarray) -> np.ndarray:
    return (n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)).astype(np.float32)


def upsample_maps(coarse_maps: dict, coarse_init: dict, coarse_mask: np.ndarray,
                  fine_init: dict, fine_mask: np.ndarray) -> dict:
    """The full-resolution start maps from a coarse fit (module docstring): ``fine_init`` with
    k_d, k_s, α and the detail normal replaced by the coarse maps upsampled, and the base normal
    corrected as the coarse fit corrected its own. Image-space dicts as
    :func:`~mi_svbrdf.fit.pipeline.initial_maps` makes them; off ``fine_mask`` the start is
    ``fine_init``'s."""
    shape = np.asarray(fine_mask).shape
    inside = np.asarray(fine_mask, bool)[..., None]
    out = dict(fine_init)
    for k in UPSAMPLED:
        a = np.asarray(coarse_maps[k], np.float32)
        a = a[..., None] if a.ndim == 2 else a
        up = upsample(fill_background(a, coarse_mask), shape)
        if k == "detail_normal":
            up = _unit(up)
        init = np.asarray(fine_init[k], np.float32)
        up = np.broadcast_to(up, init.shape) if init.ndim == 3 and up.shape[-1] == 1 else up
        out[k] = np.where(inside, up, init).astype(np.float32) if init.ndim == 3 else \
            np.where(inside[..., 0], up[..., 0], init).astype(np.float32)
    delta = np.asarray(coarse_maps["base_normal"], np.float32) - np.asarray(coarse_init["base_normal"], np.float32)
    delta = upsample(fill_background(delta, coarse_mask), shape)
    nb = np.asarray(fine_init["base_normal"], np.float32)
    out["base_normal"] = np.where(inside, _unit(nb + delta), nb).astype(np.float32)
    return out
