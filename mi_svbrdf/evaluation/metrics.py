"""Evaluation metrics of the paper (Sect. 4.1, Table 1), computed over the object's mask pixels.

All functions take numpy arrays in image space, with a bool mask ``(H, W)``:

- :func:`map_rmse`: RMSE of a k_d, k_s or α map, both maps clipped to [0, 1] first;
- :func:`normal_error_deg`: mean angle between normal maps, in degrees;
- :func:`render_rmse`: RMSE of images under the test lights, clipped to [0, 1];
- :func:`light_error`: mean Euclidean distance between light positions (scene units);
- :func:`pearson`: the correlation of a fitted map with the truth (``rou_corr`` for α);
- :func:`svbrdf_metrics`: the table row for one object from dicts of maps.

The RMSE pools every masked pixel and channel (and every image for :func:`render_rmse`).
"""
from __future__ import annotations

import numpy as np

#: Keys of the dict returned by :func:`svbrdf_metrics`, in Table 1's order.
METRIC_KEYS = ("diffuse_rmse", "roughness_rmse", "specular_rmse", "normal_deg", "render_rmse",
               "light_dist")


def _mask(mask, shape, name) -> np.ndarray:
    m = np.asarray(mask, dtype=bool)
    if m.shape != tuple(shape):
        raise ValueError(f"{name}: mask has shape {m.shape}, the maps are {tuple(shape)}")
    if not m.any():
        raise ValueError(f"{name}: the mask selects no pixel")
    return m


def _pair(est, gt, name):
    a = np.asarray(est, dtype=np.float64)
    b = np.asarray(gt, dtype=np.float64)
    if a.shape != b.shape:
        raise ValueError(f"{name}: estimate has shape {a.shape}, ground truth {b.shape}")
    return a, b


def map_rmse(est, gt, mask, name: str = "map") -> float:
    """RMSE over mask pixels of two maps ``(H, W)`` or ``(H, W, C)``, clipped to [0, 1]."""
    a, b = _pair(est, gt, name)
    m = _mask(mask, a.shape[:2], name)
    d = np.clip(a[m], 0.0, 1.0) - np.clip(b[m], 0.0, 1.0)
    return float(np.sqrt(np.mean(d * d)))


def normal_error_deg(est, gt, mask, name: str = "normal") -> float:
    """Mean angle in degrees over mask pixels between normal maps ``(H, W, 3)``.

    Both maps are normalised first; a zero vector in either map is an error.
    """
    a, b = _pair(est, gt, name)
    if a.ndim != 3 or a.shape[-1] != 3:
        raise ValueError(f"{name}: normal maps must be (H, W, 3), got {a.shape}")
    m = _mask(mask, a.shape[:2], name)
    a, b = a[m], b[m]
    na, nb = np.linalg.norm(a, axis=-1), np.linalg.norm(b, axis=-1)
    if (na == 0).any() or (nb == 0).any():
        raise ValueError(f"{name}: zero-length normal inside the mask")
    cos = np.clip(np.sum(a * b, axis=-1) / (na * nb), -1.0, 1.0)
    return float(np.degrees(np.arccos(cos)).mean())


def render_rmse(est, gt, mask, name: str = "render") -> float:
    """RMSE over mask pixels of images ``(N, H, W, 3)`` (or one ``(H, W, 3)``), clipped to [0, 1]."""
    a, b = _pair(est, gt, name)
    if a.ndim == 3:
        a, b = a[None], b[None]
    if a.ndim != 4:
        raise ValueError(f"{name}: images must be (N, H, W, C), got {a.shape}")
    m = _mask(mask, a.shape[1:3], name)
    d = np.clip(a[:, m], 0.0, 1.0) - np.clip(b[:, m], 0.0, 1.0)
    return float(np.sqrt(np.mean(d * d)))


def pearson(est, gt, mask, name: str = "map") -> float | None:
    """Pearson correlation over mask pixels of two single-channel maps ``(H, W)`` (or the first
    channel of ``(H, W, C)``); None when either map is constant there (no correlation defined)."""
    a, b = _pair(est, gt, name)
    a = a[..., 0] if a.ndim == 3 else a
    b = b[..., 0] if b.ndim == 3 else b
    m = _mask(mask, a.shape[:2], name)
    x, y = a[m] - a[m].mean(), b[m] - b[m].mean()
    den = float(np.sqrt((x * x).sum() * (y * y).sum()))
    if den <= 1e-12 * max(len(x), 1):
        return None
    return float((x * y).sum() / den)


def light_error(est, gt, name: str = "lights") -> float:
    """Mean Euclidean distance between light positions ``(N, 3)`` (scene units)."""
    a, b = _pair(est, gt, name)
    if a.ndim != 2 or a.shape[-1] != 3 or len(a) == 0:
        raise ValueError(f"{name}: light positions must be (N, 3) with N > 0, got {a.shape}")
    return float(np.linalg.norm(a - b, axis=-1).mean())


def svbrdf_metrics(est: dict, gt: dict, mask, renders_est=None, renders_gt=None,
                   lights_est=None, lights_gt=None) -> dict:
    """One row of Table 1 for an object.

    Args:
        est, gt: maps by name: ``diffuse`` (H, W, 3), ``specular`` (H, W, 3), ``roughness``
            (H, W) or (H, W, 3), ``normal`` (H, W, 3) in world space. A map missing from either
            dict gives no entry.
        mask: bool (H, W), the pixels to evaluate.
        renders_est, renders_gt: (N, H, W, 3) images under the test lights (optional).
        lights_est, lights_gt: (N, 3) light positions (optional).

    Returns:
        A dict with the keys of :data:`METRIC_KEYS` that could be computed.
    """
    out = {}
    for key in ("diffuse", "roughness", "specular"):
        if key in est and key in gt:
            e, g = np.asarray(est[key]), np.asarray(gt[key])
            if key == "roughness":  # accept (H, W) or channel-replicated (H, W, 3)
                e = e[..., 0] if e.ndim == 3 else e
                g = g[..., 0] if g.ndim == 3 else g
            out[f"{key}_rmse"] = map_rmse(e, g, mask, key)
    if "normal" in est and "normal" in gt:
        out["normal_deg"] = normal_error_deg(est["normal"], gt["normal"], mask)
    if renders_est is not None and renders_gt is not None:
        out["render_rmse"] = render_rmse(renders_est, renders_gt, mask)
    if lights_est is not None and lights_gt is not None:
        out["light_dist"] = light_error(lights_est, lights_gt)
    return out
