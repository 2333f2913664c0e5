"""Training of the SVBRDF auto-encoder on procedural materials (:mod:`mi_svbrdf.synth.materials`).

The data is a pool of materials that is refreshed as training runs (a few new materials per
step, generated in numpy), cropped at random, optionally downscaled 2x, flipped and rotated by
multiples of 90 degrees with the normals transformed to match (:func:`augment`). Training is
time-budgeted: the learning rate follows a cosine over the wall-clock budget, and a checkpoint
(usable by :func:`mi_svbrdf.prior.autoencoder.load_prior`) is written periodically.

Seeds: training material ``i`` uses ``generate_material(TRAIN_SEED_BASE + 10_000_000 * seed + i)``;
the validation materials shown in the sheet use ``VAL_SEED_BASE + i``. Evaluate on seeds below
``VAL_SEED_BASE`` (e.g. ``materials --seed 777000``) to stay disjoint from both.
"""
from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from mi_svbrdf.io.atomic import atomic_write
from mi_svbrdf.training import LRSchedule
from mi_svbrdf.prior.autoencoder import (AEConfig, SVBRDFAutoencoder, inverse_activate,
                                         material_to_tensor, save_prior, tensor_to_maps)
from mi_svbrdf.prior.evaluate import PCABaseline, aggregate, reconstruction_metrics

TRAIN_SEED_BASE = 1_000_000_000
VAL_SEED_BASE = 900_000_000


@dataclass
class TrainConfig(LRSchedule):
    """Hyper-parameters of :func:`train_prior`."""

    minutes: float = 40.0
    """Wall-clock training budget (the LR schedule spans it)."""
    seed: int = 0
    """Seeds torch and the material stream."""
    out: str = "mi_svbrdf/prior/weights/prior.pt"
    """Checkpoint path (written every ``checkpoint_every_s`` and at the end)."""
    log_dir: str = "logs/prior"
    """Folder for the loss curve PNG, the held-out sheet and the JSON history."""
    ae: AEConfig = field(default_factory=AEConfig)
    """Architecture."""
    families: tuple[str, ...] = ()
    """Families to draw training materials from; empty means all of FAMILIES."""
    batch: int = 16
    """Crops per step."""
    crop: int = 64
    """Crop side in pixels (multiple of 8)."""
    pool_size: int = 384
    """Materials held in memory."""
    pool_res: tuple[int, ...] = (128, 256)
    """Resolutions the pool's materials are generated at (drawn uniformly)."""
    refresh_per_step: int = 2
    """Pool entries replaced by new materials each step."""
    downscale_prob: float = 0.25
    """Probability that a crop is taken at twice the size and average-pooled 2x."""
    warmup_steps: int = 150
    """Linear warm-up steps."""
    w_diffuse: float = 1.0
    """Weight of the k_d L1 loss."""
    w_specular: float = 1.5
    """Weight of the k_s L1 loss."""
    w_roughness: float = 1.0
    """Weight of the alpha L1 loss."""
    w_chroma: float = 2.0
    """Extra weight of the L1 loss on chroma (rgb - mean rgb) of k_d and k_s."""
    w_normal: float = 1.0
    """Weight of the mean angular n_d error (radians)."""
    w_mse: float = 4.0
    """Weight of an MSE term over all albedo/alpha channels (the metrics are RMSEs)."""
    threads: int = 2
    """torch intra-op threads while training (the caller's count is restored afterwards)."""
    checkpoint_every_s: float = 120.0
    """Seconds between checkpoints."""
    val_count: int = 24
    """Validation materials (128^2) for the periodic metrics and the sheet."""
    val_every_s: float = 60.0
    """Seconds between validation passes."""
    pca_materials: int = 96
    """Training materials (128^2) the PCA baseline stored in the checkpoint is fitted on."""
    progress: bool = True
    """Show a tqdm progress bar."""

    def __post_init__(self):
        if isinstance(self.ae, dict):
            self.ae = AEConfig(**self.ae)
        if self.crop % 8 or self.crop < 8:
            raise ValueError(f"TrainConfig.crop must be a positive multiple of 8, got {self.crop}")
        if min(self.pool_res) < self.crop * (2 if self.downscale_prob > 0 else 1):
            raise ValueError(f"TrainConfig.pool_res {self.pool_res} too small for crop {self.crop}")
        if self.minutes <= 0:
            raise ValueError(f"TrainConfig.minutes must be > 0, got {self.minutes}")


# --------------------------------------------------------------------------------------------
# Augmentation
# --------------------------------------------------------------------------------------------

def augment(maps: torch.Tensor, rot: int, flip_cols: bool, flip_rows: bool) -> torch.Tensor:
    """Flip / rotate a maps tensor ``(..., 10, H, W)`` and transform n_d consistently.

    The frame has x along +column and y along -row (up). ``flip_cols`` mirrors left-right
    (n_x -> -n_x), ``flip_rows`` mirrors up-down (n_y -> -n_y), then ``rot`` quarter turns
    counter-clockwise as displayed (``torch.rot90`` over (H, W)), which maps (x, y) -> (-y, x)
    per turn.
    """
    x = maps
    if flip_cols:
        x = x.flip(-1)
        x = torch.cat([-x[..., 0:1, :, :], x[..., 1:, :, :]], -3)
    if flip_rows:
        x = x.flip(-2)
        x = torch.cat([x[..., 0:1, :, :], -x[..., 1:2, :, :], x[..., 2:, :, :]], -3)
    rot %= 4
    if rot:
        x = torch.rot90(x, rot, dims=(-2, -1))
        nx, ny = x[..., 0:1, :, :], x[..., 1:2, :, :]
        for _ in range(rot):
            nx, ny = -ny, nx
        x = torch.cat([nx, ny, x[..., 2:, :, :]], -3)
    return x


def downscale2(maps: torch.Tensor) -> torch.Tensor:
    """2x average pooling of a maps tensor (B, 10, H, W), re-normalising n_d (stays valid)."""
    y = F.avg_pool2d(maps, 2)
    n = y[:, 0:3] / torch.linalg.vector_norm(y[:, 0:3], dim=1, keepdim=True)
    return torch.cat([n, y[:, 3:]], 1)


class MaterialPool:
    """A refreshed in-memory pool of procedural materials, from which crops are drawn."""

    def __init__(self, cfg: TrainConfig):
        from mi_svbrdf.synth.materials import FAMILIES, generate_material
        self._gen = generate_material
        self.families = tuple(cfg.families) or FAMILIES
        self.cfg = cfg
        self.rng = np.random.default_rng([cfg.seed, 77])
        self.next_index = 0
        self.items: list[torch.Tensor] = []
        for _ in range(cfg.pool_size):
            self.items.append(self._new())

    def _new(self) -> torch.Tensor:
        seed = TRAIN_SEED_BASE + 10_000_000 * self.cfg.seed + self.next_index
        self.next_index += 1
        res = int(self.rng.choice(self.cfg.pool_res))
        return material_to_tensor(self._gen(seed, res, families=self.families))[0]

    def refresh(self, n: int):
        for _ in range(n):
            self.items[int(self.rng.integers(len(self.items)))] = self._new()

    def batch(self, size: int, crop: int) -> torch.Tensor:
        out = []
        for _ in range(size):
            m = self.items[int(self.rng.integers(len(self.items)))]
            down = self.rng.random() < self.cfg.downscale_prob
            c = crop * 2 if down else crop
            h, w = m.shape[1:]
            r0, c0 = int(self.rng.integers(h - c + 1)), int(self.rng.integers(w - c + 1))
            x = m[:, r0:r0 + c, c0:c0 + c][None]
            if down:
                x = downscale2(x)
            x = augment(x, int(self.rng.integers(4)), bool(self.rng.integers(2)), bool(self.rng.integers(2)))
            out.append(x)
        return torch.cat(out, 0).contiguous(memory_format=torch.channels_last)


# --------------------------------------------------------------------------------------------
# Loss
# --------------------------------------------------------------------------------------------

def prior_loss(pred: torch.Tensor, target: torch.Tensor, cfg: TrainConfig) -> tuple[torch.Tensor, dict]:
    """The training loss for maps tensors ``(B, 10, H, W)``; returns (loss, parts as floats).

    L1 on k_d, k_s and alpha; an extra chroma L1 on k_d and k_s (rgb minus its mean, so that
    colour is not traded for grey); an MSE term; the mean angle between the normals.
    """
    def chroma(x):
        return x - x.mean(1, keepdim=True)

    kd_p, kd_t = pred[:, 3:6], target[:, 3:6]
    ks_p, ks_t = pred[:, 7:10], target[:, 7:10]
    l_kd = (kd_p - kd_t).abs().mean() + cfg.w_chroma * (chroma(kd_p) - chroma(kd_t)).abs().mean()
    l_ks = (ks_p - ks_t).abs().mean() + cfg.w_chroma * (chroma(ks_p) - chroma(ks_t)).abs().mean()
    l_a = (pred[:, 6] - target[:, 6]).abs().mean()
    l_mse = ((pred[:, 3:] - target[:, 3:]) ** 2).mean()
    d = torch.linalg.vector_norm(pred[:, 0:3] - target[:, 0:3] + 1e-12, dim=1)
    l_n = (2 * torch.asin((d / 2).clamp(max=1 - 1e-6))).mean()
    loss = (cfg.w_diffuse * l_kd + cfg.w_specular * l_ks + cfg.w_roughness * l_a
            + cfg.w_mse * l_mse + cfg.w_normal * l_n)
    return loss, {"kd": float(l_kd.detach()), "ks": float(l_ks.detach()), "alpha": float(l_a.detach()),
                  "normal_rad": float(l_n.detach())}


# --------------------------------------------------------------------------------------------
# Outputs
# --------------------------------------------------------------------------------------------

def _loss_curve(history: dict, path: Path):
    from matplotlib.figure import Figure      # no pyplot: no global backend or figure state
    fig = Figure(figsize=(11, 4))
    axes = fig.subplots(1, 2)
    if history["train"]:
        s, l = zip(*history["train"])
        axes[0].plot(s, l, lw=0.8)
    axes[0].set_xlabel("step")
    axes[0].set_ylabel("training loss (EMA)")
    axes[0].set_yscale("log")
    if history["val"]:
        steps = [v["step"] for v in history["val"]]
        for k in ("diffuse_rmse", "specular_rmse", "roughness_rmse"):
            axes[1].plot(steps, [v[k] for v in history["val"]], label=k)
        ax2 = axes[1].twinx()
        ax2.plot(steps, [v["normal_deg"] for v in history["val"]], "k--", label="normal_deg")
        ax2.set_ylabel("n_d error (deg)")
        axes[1].legend(loc="upper right", fontsize=8)
    axes[1].set_xlabel("step")
    axes[1].set_ylabel("held-out RMSE")
    fig.tight_layout()
    atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=100))


def _recon_sheet(model, val: torch.Tensor, families: list[str], path: Path, count: int = 8):
    from mi_svbrdf.synth.materials import Material, material_sheet
    with torch.no_grad():
        rec = model.decode(model.encode(val[:count]))
    mats, labels = [], []
    for i in range(min(count, val.shape[0])):
        for t, tag in ((val[i:i + 1], "input"), (rec[i:i + 1], "recon")):
            d = tensor_to_maps(t)
            mats.append(Material(d["diffuse"], d["specular"], d["roughness"], d["detail_normal"],
                                 np.zeros_like(d["roughness"]), families[i]))
            labels.append(f"{families[i]} {tag}")
    material_sheet(mats, path, labels=labels, tile=96)


def _validate(model, val: torch.Tensor) -> dict:
    model.eval()
    with torch.no_grad():
        parts = [reconstruction_metrics(model.decode(model.encode(val[i:i + 8])), val[i:i + 8])
                 for i in range(0, val.shape[0], 8)]
    model.train()
    return aggregate(parts)


def train_prior(cfg: TrainConfig) -> dict:
    """Train an auto-encoder per ``cfg``; returns a summary dict (also written as JSON).

    Runs with ``cfg.threads`` torch threads; the caller's count is restored afterwards."""
    from mi_svbrdf.threads import torch_threads
    with torch_threads(cfg.threads):
        return _train_prior(cfg)


def _train_prior(cfg: TrainConfig) -> dict:
    from tqdm import tqdm
    from mi_svbrdf.synth.materials import FAMILIES, generate_material

    torch.manual_seed(cfg.seed)
    out, log_dir = Path(cfg.out), Path(cfg.log_dir)
    log_dir.mkdir(parents=True, exist_ok=True)
    families = tuple(cfg.families) or FAMILIES
    for f in families:
        if f not in FAMILIES:
            raise ValueError(f"TrainConfig.families: unknown family {f!r} (have: {', '.join(FAMILIES)})")

    t_setup = time.time()
    vmats = [generate_material(VAL_SEED_BASE + i, 128, families=families) for i in range(cfg.val_count)]
    val = torch.cat([material_to_tensor(m) for m in vmats])
    val_fams = [m.family for m in vmats]
    # PCA baseline on training materials (the start of the training stream: seeds are shared).
    pca_maps = torch.cat([material_to_tensor(generate_material(
        TRAIN_SEED_BASE + 10_000_000 * cfg.seed + i, 128, families=families)) for i in range(cfg.pca_materials)])
    pca = PCABaseline.fit(pca_maps, cfg.ae.latent_channels, seed=cfg.seed)
    pool = MaterialPool(cfg)
    setup_s = time.time() - t_setup

    model = SVBRDFAutoencoder(cfg.ae)
    # Start from the PCA code of raw-space patches (see SVBRDFAutoencoder); the baseline above
    # is the PCA of the maps themselves.
    raw_pca = PCABaseline.fit(inverse_activate(pca_maps), cfg.ae.latent_channels, seed=cfg.seed)
    del pca_maps
    model.init_linear_from_pca(raw_pca.mean, raw_pca.basis)
    model.train()
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    budget = cfg.minutes * 60.0
    history = {"train": [], "val": []}
    cfg_dict = asdict(cfg)

    def extra(step, elapsed, final):
        return {"train_config": json.loads(json.dumps(cfg_dict, default=list)), "step": step,
                "train_seconds": elapsed, "final": final, "pca": pca.to_dict(),
                "families": list(families), "materials_seen": pool.next_index}

    t0 = time.time()
    last_ck = last_val = t0
    ema, step = None, 0
    bar = tqdm(total=int(budget), unit="s", disable=not cfg.progress, mininterval=5.0,
               bar_format="{l_bar}{bar}| {n_fmt}/{total_fmt}s [{elapsed}<{remaining}] {postfix}")
    while True:
        now = time.time()
        elapsed = now - t0
        if elapsed >= budget:
            break
        frac = elapsed / budget
        lr = cfg.lr_at(step, frac)
        for g in opt.param_groups:
            g["lr"] = lr
        x = pool.batch(cfg.batch, cfg.crop)
        loss, parts = prior_loss(model(x), x, cfg)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        pool.refresh(cfg.refresh_per_step)
        step += 1
        lv = float(loss.detach())
        ema = lv if ema is None else 0.98 * ema + 0.02 * lv
        if step % 10 == 0:
            history["train"].append((step, ema))
        bar.n = int(min(elapsed, budget))
        bar.set_postfix_str(f"step {step} loss {ema:.4f} lr {lr:.1e}", refresh=False)
        bar.update(0)
        if now - last_val >= cfg.val_every_s:
            v = _validate(model, val)
            v["step"], v["seconds"] = step, elapsed
            history["val"].append(v)
            last_val = now
            tqdm.write(f"[{elapsed / 60:5.1f} min] step {step} val kd {v['diffuse_rmse']:.4f} "
                       f"ks {v['specular_rmse']:.4f} a {v['roughness_rmse']:.4f} "
                       f"n {v['normal_deg']:.2f} deg chroma {v['chroma_ratio']:.3f}")
        if now - last_ck >= cfg.checkpoint_every_s:
            save_prior(model, out, extra(step, elapsed, False))
            _loss_curve(history, log_dir / "loss_curve.png")
            last_ck = now
    bar.close()
    elapsed = time.time() - t0
    model.eval()
    v = _validate(model, val)
    v["step"], v["seconds"] = step, elapsed
    history["val"].append(v)
    save_prior(model, out, extra(step, elapsed, True))
    _loss_curve(history, log_dir / "loss_curve.png")
    _recon_sheet(model, val, val_fams, log_dir / "heldout_sheet.png")
    summary = {"steps": step, "train_seconds": elapsed, "setup_seconds": setup_s,
               "materials_seen": pool.next_index, "final_val": v, "out": str(out),
               "params": sum(p.numel() for p in model.parameters()), "config": cfg_dict}
    (log_dir / "history.json").write_text(json.dumps({"summary": summary, "history": history},
                                                     indent=1, default=list))
    return summary
