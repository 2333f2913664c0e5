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


def coarse_resolution(width: int, height: int, factor: int) -> int:
    """The coarse fit's width, ``width // factor``, for a fit at ``width`` x ``height`` (itself an
    integer fraction of the scan, so the coarse fit is one too); refused, naming the setting,
    unless ``factor`` divides both sides and leaves at least 8 pixels across (the maps then
    upsample back by exactly ``factor``)."""
    w, h, f = int(width), int(height), int(factor)
    if width % f or height % f or w // f < 8:
        raise ValueError(f"latent.coarse_factor (--coarse-factor) {f}: the fit's {w}x{h} must be a multiple of it "
                         f"on both sides, with at least 8 pixels left across ({w} // {f} = {w // f}); choose another "
                         "factor or --res")
    return w // f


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
        # source position of each output pixel centre; past either edge, the edge pixel alone
        # (weight exactly 0 or 1, so the edge value is copied, not re-rounded)
        x = (np.arange(n_out, dtype=np.float64) + 0.5) / f - 0.5
        i = np.floor(x)
        t = np.where(x < 0, 0.0, np.where(x > n_in - 1, 1.0, x - i))
        return (np.clip(i, 0, n_in - 1).astype(np.int64), np.clip(i + 1, 0, n_in - 1).astype(np.int64),
                t.astype(np.float32))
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
    for k in UPSAMPLED:                 # (H, W, 3) each, roughness replicated, as to_images gives them
        up = upsample(fill_background(np.asarray(coarse_maps[k], np.float32), coarse_mask), shape)
        out[k] = np.where(inside, _unit(up) if k == "detail_normal" else up,
                          np.asarray(fine_init[k], np.float32)).astype(np.float32)
    delta = np.asarray(coarse_maps["base_normal"], np.float32) - np.asarray(coarse_init["base_normal"], np.float32)
    delta = upsample(fill_background(delta, coarse_mask), shape)
    nb = np.asarray(fine_init["base_normal"], np.float32)
    out["base_normal"] = np.where(inside, _unit(nb + delta), nb).astype(np.float32)
    return out
