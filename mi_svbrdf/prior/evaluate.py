"""Held-out evaluation of the prior (encode -> decode) and the same-size linear baseline.

Metrics, per material, then averaged over materials (:func:`reconstruction_metrics`):

* ``diffuse_rmse``, ``specular_rmse``, ``roughness_rmse``: RMSE over pixels and channels;
* ``normal_deg``: mean angle in degrees between reconstructed and true n_d;
* ``chroma_ratio``: (mean over materials of the reconstructed k_d chroma std) / (mean over
  materials of the true k_d chroma std), where chroma is ``k_d - mean_rgb(k_d)`` and its std is
  taken over pixels and the 3 channels. 1 means colour variation is preserved; the ratio of
  means avoids dividing by ~0 for grey materials.

The baseline (:class:`PCABaseline`) is a linear code of the same size: PCA over non-overlapping
8x8 patches of the 10 map channels with as many components as the latent has channels, fitted
on training materials; its reconstructions are projected to valid ranges.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from mi_svbrdf.model import ALPHA_MAX, ALPHA_MIN
from mi_svbrdf.prior.autoencoder import N_MAP_CHANNELS, maps_to_tensor

METRIC_KEYS = ("diffuse_rmse", "specular_rmse", "roughness_rmse", "normal_deg", "chroma_ratio")


def _chroma_std(kd: torch.Tensor) -> torch.Tensor:
    """Per-item std of k_d - mean_rgb(k_d) over pixels and channels; kd (B, 3, H, W) -> (B,)."""
    c = kd - kd.mean(1, keepdim=True)
    return c.flatten(1).std(1)


def reconstruction_metrics(pred: torch.Tensor, target: torch.Tensor) -> dict[str, torch.Tensor]:
    """Per-item metrics for maps tensors ``(B, 10, H, W)``; every value is a ``(B,)`` tensor.

    Returns the RMSEs, ``normal_deg`` and the two chroma stds (``chroma_pred``,
    ``chroma_true``) that :func:`aggregate` turns into ``chroma_ratio``.
    """
    if pred.shape != target.shape or pred.ndim != 4 or pred.shape[1] != N_MAP_CHANNELS:
        raise ValueError(f"reconstruction_metrics: shapes {tuple(pred.shape)} vs {tuple(target.shape)}")
    p, t = pred.double(), target.double()

    def rmse(sl):
        return ((p[:, sl] - t[:, sl]) ** 2).flatten(1).mean(1).sqrt()

    n_p = p[:, 0:3] / torch.linalg.vector_norm(p[:, 0:3], dim=1, keepdim=True)
    n_t = t[:, 0:3] / torch.linalg.vector_norm(t[:, 0:3], dim=1, keepdim=True)
    # angle = 2 asin(|a - b| / 2): accurate for small angles, unlike acos(dot)
    ang = 2 * torch.asin((torch.linalg.vector_norm(n_p - n_t, dim=1) / 2).clamp(max=1.0))
    return {"diffuse_rmse": rmse(slice(3, 6)), "specular_rmse": rmse(slice(7, 10)),
            "roughness_rmse": rmse(slice(6, 7)), "normal_deg": torch.rad2deg(ang).flatten(1).mean(1),
            "chroma_pred": _chroma_std(p[:, 3:6]), "chroma_true": _chroma_std(t[:, 3:6])}


def aggregate(per_item: list[dict[str, torch.Tensor]]) -> dict[str, float]:
    """Average per-item metrics (lists of :func:`reconstruction_metrics` outputs) over items."""
    cat = {k: torch.cat([d[k].reshape(-1) for d in per_item]) for k in per_item[0]}
    out = {k: float(cat[k].mean()) for k in METRIC_KEYS if k in cat}
    out["chroma_ratio"] = float(cat["chroma_pred"].mean() / cat["chroma_true"].mean().clamp_min(1e-12))
    out["count"] = int(cat["diffuse_rmse"].numel())
    return out


def project_valid(maps: torch.Tensor) -> torch.Tensor:
    """Clamp an arbitrary maps tensor to valid ranges (n_d unit with z > 0, k_d + k_s <= 1, ...)."""
    n = maps[:, 0:3].clone()
    n[:, 2:3] = n[:, 2:3].clamp_min(1e-3)
    n = n / torch.linalg.vector_norm(n, dim=1, keepdim=True)
    ks = maps[:, 7:10].clamp(0, 1)
    kd = torch.minimum(maps[:, 3:6].clamp(0, 1), 1 - ks)
    a = maps[:, 6:7].clamp(ALPHA_MIN, ALPHA_MAX)
    return torch.cat([n, kd, a, ks], 1)


def _patches(maps: torch.Tensor, p: int = 8) -> torch.Tensor:
    """(B, 10, H, W) -> (B * H/p * W/p, 10 * p * p) non-overlapping patches."""
    b, c, h, w = maps.shape
    x = maps.reshape(b, c, h // p, p, w // p, p).permute(0, 2, 4, 1, 3, 5)
    return x.reshape(-1, c * p * p)


def _unpatches(x: torch.Tensor, shape, p: int = 8) -> torch.Tensor:
    b, c, h, w = shape
    x = x.reshape(b, h // p, w // p, c, p, p).permute(0, 3, 1, 4, 2, 5)
    return x.reshape(b, c, h, w)


@dataclass
class PCABaseline:
    """PCA over 8x8 patches of the maps: ``mean`` (640,), ``basis`` (K, 640) orthonormal rows."""

    mean: torch.Tensor
    """Mean patch, (10 * 8 * 8,) float32."""
    basis: torch.Tensor
    """Principal directions, (K, 10 * 8 * 8) float32, orthonormal rows."""

    @classmethod
    def fit(cls, maps: torch.Tensor, components: int, max_patches: int = 60000,
            seed: int = 0) -> "PCABaseline":
        """Fit on a maps tensor ``(B, 10, H, W)`` (H, W multiples of 8)."""
        x = _patches(maps.float().contiguous())
        if x.shape[0] > max_patches:
            g = torch.Generator().manual_seed(seed)
            x = x[torch.randperm(x.shape[0], generator=g)[:max_patches]]
        mean = x.mean(0)
        _, _, vh = torch.linalg.svd((x - mean).double(), full_matrices=False)
        return cls(mean.float(), vh[:components].float().contiguous())

    def reconstruct(self, maps: torch.Tensor) -> torch.Tensor:
        """Encode and decode ``maps`` (B, 10, H, W); the output is projected to valid ranges."""
        x = _patches(maps.float().contiguous()) - self.mean
        y = (x @ self.basis.T) @ self.basis + self.mean
        return project_valid(_unpatches(y, maps.shape))

    def to_dict(self) -> dict:
        return {"mean": self.mean, "basis": self.basis}

    @classmethod
    def from_dict(cls, d: dict) -> "PCABaseline":
        return cls(d["mean"].float(), d["basis"].float())


# --------------------------------------------------------------------------------------------
# Map folders
# --------------------------------------------------------------------------------------------

MAP_FILES = ("diffuse.exr", "specular.exr", "roughness.exr", "detail_normal.exr")


def read_material_folder(folder) -> torch.Tensor:
    """Read one material folder (the four EXRs of ``materials --maps-out``) as ``(1, 10, H, W)``."""
    from mi_svbrdf.io.exr import read_exr
    folder = Path(folder)
    arrs = {}
    for name in MAP_FILES:
        f = folder / name
        if not f.is_file():
            raise FileNotFoundError(f"material folder {folder}: missing {name}")
        arrs[name[:-4]] = read_exr(f, channels=3)
    h, w = arrs["diffuse"].shape[:2]
    for k, a in arrs.items():
        if a.shape[:2] != (h, w):
            raise ValueError(f"{folder / (k + '.exr')}: size {a.shape[:2]} differs from diffuse.exr {(h, w)}")
    if h % 8 or w % 8:
        raise ValueError(f"material folder {folder}: size {h}x{w} is not a multiple of 8")
    n = arrs["detail_normal"]
    if (n[..., 2] <= 0).any():
        raise ValueError(f"{folder / 'detail_normal.exr'}: normals need z > 0 (local frame)")
    n = n / np.linalg.norm(n, axis=-1, keepdims=True)
    return maps_to_tensor(arrs["diffuse"], arrs["specular"], arrs["roughness"], n)


def material_folders(root) -> list[Path]:
    """The sub-folders of ``root`` that hold any of :data:`MAP_FILES`, sorted by name; one that
    lacks some of them is refused (naming it and the missing files), never skipped."""
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"prior-eval: not a folder: {root}")
    subs = sorted(p for p in root.iterdir() if any((p / f).is_file() for f in MAP_FILES))
    for p in subs:
        missing = [f for f in MAP_FILES if not (p / f).is_file()]
        if missing:
            raise FileNotFoundError(f"material folder {p}: missing {', '.join(missing)}")
    if not subs:
        raise ValueError(f"prior-eval: no material sub-folders (with diffuse.exr) in {root}")
    return subs


def trivial_baseline(maps: torch.Tensor) -> torch.Tensor:
    """The trivial reconstruction of maps ``(B, 10, H, W)``: each material's mean k_d, alpha
    and k_s everywhere, and a flat normal (0, 0, 1). A prior that does not beat it has learned
    nothing about the spatial structure of materials."""
    out = maps.mean((2, 3), keepdim=True).expand_as(maps).clone()
    out[:, 0:2] = 0.0
    out[:, 2] = 1.0
    return out


@torch.no_grad()
def evaluate_tensors(tensors, model, pca: PCABaseline | None = None) -> dict:
    """Encode -> decode every maps tensor ``(1, 10, H, W)`` of ``tensors``; returns the averaged
    metrics, with the PCA baseline's under ``"pca"`` when ``pca`` is given and the
    :func:`trivial_baseline`'s under ``"trivial"``."""
    ae, lin, triv = [], [], []
    for t in tensors:
        ae.append(reconstruction_metrics(model.decode(model.encode(t)), t))
        triv.append(reconstruction_metrics(trivial_baseline(t), t))
        if pca is not None:
            lin.append(reconstruction_metrics(pca.reconstruct(t), t))
    if not ae:
        raise ValueError("evaluate_tensors: no materials")
    out = aggregate(ae)
    out["trivial"] = aggregate(triv)
    if pca is not None:
        out["pca"] = aggregate(lin)
    return out


def evaluate_folder(root, model, pca: PCABaseline | None = None) -> dict:
    """:func:`evaluate_tensors` over every material folder under ``root``."""
    return evaluate_tensors((read_material_folder(f) for f in material_folders(root)), model, pca)
