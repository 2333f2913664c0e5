"""Training of the learned initializer (:class:`~mi_svbrdf.initializers.learned.model.InitNet`).

The data is the cached pool of :mod:`mi_svbrdf.initializers.learned.data` (``pool_seed`` 1000 for the shipped
weights, disjoint from the benchmark's seeds), held in memory as float16. Each step draws a batch,
exposes every linear render anew (random exposure, clipping, noise, 8-bit sRGB round trip on half
of them, :func:`~mi_svbrdf.initializers.learned.data.expose`) and flips it left-right / up-down at random (the
camera-frame normals' x / y flip with it). Early steps run at half resolution (every second pixel
of the maps, 2×2 means of the image), which is 4× cheaper; the last ``full_res_fraction`` of the
time budget runs at the cache's resolution.

The pool may still be growing when training starts (the cache is filled by a separate process):
every validation pass takes the shards written since.

Loss (masked means over object pixels): ``w_normal · (1 − cos + acos)`` of the base normal,
``w_depth · L1`` of the relative depth, and ``L1 + MSE`` of k_d, α and k_s. Training is
time-budgeted: the learning rate follows a cosine over the wall-clock budget. The checkpoint, a
loss curve and a sheet of held-out inputs against predictions are written to ``log_dir``.
"""
from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from mi_svbrdf.initializers.learned.data import (TRAIN_POOL_SEED, VAL_POOL_SEED, AugmentConfig, SampleConfig,
                                 expose, load_pool, pool_files, read_shard, write_shard)
from mi_svbrdf.initializers.learned.model import (DEFAULT_WEIGHTS, InitNet, InitNetConfig, normalise_image,
                                  ray_slopes, save_weights)
from mi_svbrdf.io.atomic import atomic_write, json_text
from mi_svbrdf.training import LRSchedule


@dataclass
class InitTrainConfig(LRSchedule):
    """Hyper-parameters of :func:`train_init`."""

    minutes: float = 55.0
    """Wall-clock training budget (the LR schedule spans it); data generation is not counted."""
    seed: int = 0
    """Seeds torch and the batch sampler."""
    cache: str = "logs/init_cache"
    """Folder of the cached sample shards."""
    samples: int = 2000
    """Training samples wanted in the cache (missing shards are rendered first)."""
    val_samples: int = 20
    """Held-out samples (pool ``VAL_POOL_SEED``) for the sheet and the validation figures."""
    shard_size: int = 50
    """Samples per cache shard."""
    res: int = 128
    """Resolution of the cached samples."""
    out: str = str(DEFAULT_WEIGHTS)
    """Checkpoint path."""
    log_dir: str = "logs/train_init"
    """Folder of the loss curve, the sheet and history.json."""
    net: InitNetConfig = field(default_factory=InitNetConfig)
    """Architecture."""
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    """Exposure / quantisation augmentation."""
    batch: int = 8
    """Samples per step at full resolution."""
    batch_half: int = 16
    """Samples per step at half resolution."""
    full_res_fraction: float = 0.35
    """Final fraction of the time budget trained at full resolution."""
    w_normal: float = 2.0
    """Weight of the normal loss."""
    w_depth: float = 2.0
    """Weight of the relative-depth L1."""
    w_diffuse: float = 1.0
    """Weight of the k_d loss."""
    w_roughness: float = 0.5
    """Weight of the α loss."""
    w_specular: float = 1.0
    """Weight of the k_s loss."""
    val_every_s: float = 300.0
    """Seconds between validation passes (and checkpoints)."""
    threads: int = 1
    """torch intra-op threads while training (the caller's count is restored afterwards)."""
    progress: bool = True
    """Show a tqdm progress bar."""

    def __post_init__(self):
        if not self.minutes > 0:
            raise ValueError(f"InitTrainConfig.minutes must be > 0, got {self.minutes}")
        if self.res % (2 * self.net.stride):
            raise ValueError(f"InitTrainConfig.res {self.res} must be a multiple of "
                             f"{2 * self.net.stride} (twice the network stride)")
        if self.samples < 1 or self.val_samples < 1:
            raise ValueError("InitTrainConfig.samples and val_samples must be >= 1")


# ----------------------------------------------------------------------------------- batches
def make_batch(pool: dict, idx, rng: np.random.Generator, aug: AugmentConfig, half: bool = False,
               flip: bool = True) -> tuple:
    """``(input (B,6,H,W), targets dict of (B,C,H,W))`` torch tensors for pool entries ``idx``."""
    xs, tg = [], {k: [] for k in ("mask", "normal", "depth", "diffuse", "roughness", "specular")}
    for i in idx:
        img = pool["image"][i].astype(np.float32) * float(pool["scale"][i])
        mask = pool["mask"][i] > 0
        maps = {"normal": pool["normal"][i].astype(np.float32),
                "depth": pool["depth"][i].astype(np.float32)[..., None],
                "diffuse": pool["diffuse"][i].astype(np.float32),
                "roughness": pool["roughness"][i].astype(np.float32)[..., None],
                "specular": pool["specular"][i].astype(np.float32)}
        if half:
            h, w = img.shape[:2]
            img = img.reshape(h // 2, 2, w // 2, 2, 3).mean((1, 3))
            mask = mask[::2, ::2]
            maps = {k: v[::2, ::2] for k, v in maps.items()}
        if flip and rng.random() < 0.5:
            img, mask = img[:, ::-1], mask[:, ::-1]
            maps = {k: v[:, ::-1] for k, v in maps.items()}
            maps["normal"] = maps["normal"] * np.array([-1, 1, 1], np.float32)
        if flip and rng.random() < 0.5:
            img, mask = img[::-1], mask[::-1]
            maps = {k: v[::-1] for k, v in maps.items()}
            maps["normal"] = maps["normal"] * np.array([1, -1, 1], np.float32)
        x = expose(np.ascontiguousarray(img), mask.astype(np.float32), rng, aug)
        hh, ww = x.shape[:2]
        xs.append(np.concatenate([normalise_image(x, mask), mask[None].astype(np.float32),
                                  ray_slopes(float(pool["fov"][i]), ww, hh)], 0))
        tg["mask"].append(mask[None].astype(np.float32))
        for k, v in maps.items():
            tg[k].append(np.ascontiguousarray(v.transpose(2, 0, 1)))
    cl = torch.channels_last
    x = torch.from_numpy(np.stack(xs)).contiguous(memory_format=cl)
    return x, {k: torch.from_numpy(np.stack(v)) for k, v in tg.items()}


def _masked_mean(v: torch.Tensor, m: torch.Tensor) -> torch.Tensor:
    return (v * m).sum() / (m.sum() * (v.shape[1] if v.ndim == 4 else 1)).clamp_min(1.0)


def losses(pred: dict, tg: dict, cfg: InitTrainConfig) -> dict:
    """The loss terms (scalars) of a batch and their weighted ``total``."""
    m = tg["mask"]
    cos = (pred["normal"] * tg["normal"]).sum(1, keepdim=True).clamp(-1.0, 1.0)
    ang = torch.acos(cos.clamp(-0.9999, 0.9999))
    out = {"normal": _masked_mean(1.0 - cos + ang, m),
           "depth": _masked_mean((pred["depth"] - tg["depth"]).abs(), m)}
    for k in ("diffuse", "roughness", "specular"):
        d = pred[k] - tg[k]
        out[k] = _masked_mean(d.abs() + d * d, m)
    out["total"] = (cfg.w_normal * out["normal"] + cfg.w_depth * out["depth"] +
                    cfg.w_diffuse * out["diffuse"] + cfg.w_roughness * out["roughness"] +
                    cfg.w_specular * out["specular"])
    return out


@torch.no_grad()
def evaluate_pool(model: InitNet, pool: dict, aug: AugmentConfig, seed: int = 0,
                  batch: int = 8) -> dict:
    """Mean held-out figures: normal error (deg) against n_b and n_b ∘ n_d, relative-depth L1 and
    the raw (uncalibrated) RMSE of k_d, α, k_s, plus the flat (facing the camera) normal map's
    error against n_b ∘ n_d."""
    rng = np.random.default_rng(seed)
    model.eval()
    acc = {k: [] for k in ("normal_base_deg", "normal_deg", "flat_normal_deg", "depth_l1",
                           "diffuse_rmse", "roughness_rmse", "specular_rmse")}
    n = len(pool["image"])
    for s in range(0, n, batch):
        idx = list(range(s, min(n, s + batch)))
        x, tg = make_batch(pool, idx, rng, aug, flip=False)
        p = model(x)
        full = torch.from_numpy(pool["normal_full"][idx].astype(np.float32)).permute(0, 3, 1, 2)
        for j in range(len(idx)):
            m = tg["mask"][j, 0] > 0.5
            deg = lambda a, b: float(torch.rad2deg(torch.acos(
                (a * b).sum(0).clamp(-1, 1)))[m].mean())
            acc["normal_base_deg"].append(deg(p["normal"][j], tg["normal"][j]))
            acc["normal_deg"].append(deg(p["normal"][j], full[j]))
            flat = torch.zeros_like(full[j])
            flat[2] = 1.0
            acc["flat_normal_deg"].append(deg(flat, full[j]))
            acc["depth_l1"].append(float((p["depth"][j, 0] - tg["depth"][j, 0]).abs()[m].mean()))
            for k in ("diffuse", "roughness", "specular"):
                d = (p[k][j] - tg[k][j])[:, m]
                acc[f"{k}_rmse"].append(float(torch.sqrt((d * d).mean())))
    return {k: float(np.mean(v)) for k, v in acc.items()}


# ----------------------------------------------------------------------------------- plots
def _to_rgb(a: np.ndarray) -> np.ndarray:
    from mi_svbrdf.io.exr import linear_to_srgb
    return np.clip(linear_to_srgb(np.clip(a, 0, 1).astype(np.float32)), 0, 1)


def prediction_sheet(model: InitNet, pool: dict, path, count: int = 6, seed: int = 0) -> Path:
    """A PNG: per held-out sample, the input and ground truth against the predictions."""
    from matplotlib.figure import Figure      # no pyplot: no global backend or figure state
    rng = np.random.default_rng(seed)
    count = min(count, len(pool["image"]))
    x, tg = make_batch(pool, list(range(count)), rng, AugmentConfig(), flip=False)
    with torch.no_grad():
        model.eval()
        p = model(x)
    cols = ["input", "n_b gt", "n_b pred", "depth gt", "depth pred", "k_d gt", "k_d pred",
            "α gt", "α pred", "k_s gt", "k_s pred"]
    fig = Figure(figsize=(1.6 * len(cols), 1.6 * count))
    axes = fig.subplots(count, len(cols))
    axes = np.atleast_2d(axes)
    for j in range(count):
        m = tg["mask"][j, 0].numpy() > 0.5
        inp = np.exp(x[j, :3].permute(1, 2, 0).numpy()) - 0.02
        inp = inp / max(np.percentile(inp[m], 99), 1e-6)
        dg, dp = tg["depth"][j, 0].numpy(), p["depth"][j, 0].numpy()
        lo, hi = np.percentile(dg[m], 1), np.percentile(dg[m], 99) + 1e-6
        dimg = lambda d: np.where(m, np.clip((hi - d) / (hi - lo), 0, 1), 0)
        nimg = lambda n: np.where(m[..., None], 0.5 + 0.5 * n.permute(1, 2, 0).numpy(), 0)
        mp = lambda t: np.where(m[..., None], t.permute(1, 2, 0).numpy(), 0)
        ims = [_to_rgb(inp), nimg(tg["normal"][j]), nimg(p["normal"][j]), dimg(dg), dimg(dp),
               _to_rgb(mp(tg["diffuse"][j])), _to_rgb(mp(p["diffuse"][j])),
               mp(tg["roughness"][j])[..., 0], mp(p["roughness"][j])[..., 0],
               _to_rgb(mp(tg["specular"][j])), _to_rgb(mp(p["specular"][j]))]
        for c, im in enumerate(ims):
            ax = axes[j, c]
            ax.imshow(np.clip(im, 0, 1), cmap="gray" if im.ndim == 2 else None, vmin=0, vmax=1)
            ax.set_xticks([])
            ax.set_yticks([])
            if j == 0:
                ax.set_title(cols[c], fontsize=8)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=90))
    return path


def loss_curve(history: dict, path) -> Path:
    """A PNG of the training loss (and its terms) against steps, with validation points."""
    from matplotlib.figure import Figure      # no pyplot: no global backend or figure state
    fig = Figure(figsize=(10, 3.5))
    ax = fig.subplots(1, 2)
    steps = np.asarray(history["step"])
    for k in ("total", "normal", "depth", "diffuse", "roughness", "specular"):
        v = np.asarray(history[k])
        if len(v) > 20:   # running mean over 20 steps
            v = np.convolve(v, np.ones(20) / 20, mode="valid")
            ax[0].plot(steps[19:], v, label=k)
        else:
            ax[0].plot(steps, v, label=k)
    ax[0].set_yscale("log")
    ax[0].set_xlabel("step")
    ax[0].legend(fontsize=7)
    ax[0].set_title("training loss (20-step mean)")
    val = history.get("val", [])
    if val:
        vs = [v["step"] for v in val]
        ax[1].plot(vs, [v["normal_deg"] for v in val], "o-", label="normal err (deg)")
        ax[1].plot(vs, [v["flat_normal_deg"] for v in val], "--", label="flat normal (deg)")
        ax1 = ax[1].twinx()
        for k, s in (("diffuse_rmse", "s-"), ("specular_rmse", "^-"), ("roughness_rmse", "v-")):
            ax1.plot(vs, [v[k] for v in val], s, label=k, alpha=0.6)
        ax1.legend(fontsize=7, loc="upper right")
        ax[1].legend(fontsize=7, loc="upper left")
        ax[1].set_xlabel("step")
        ax[1].set_title("held-out")
    fig.tight_layout()
    path = Path(path)
    atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=90))
    return path


# ----------------------------------------------------------------------------------- train
def ensure_cache(cfg: InitTrainConfig, progress: bool = True):
    """Render the missing shards of the training and validation pools (needs a variant)."""
    from tqdm import tqdm
    sc = SampleConfig(res=cfg.res)
    n_train = math.ceil(cfg.samples / cfg.shard_size)
    n_val = math.ceil(cfg.val_samples / 10)
    jobs = [(TRAIN_POOL_SEED, s, cfg.shard_size) for s in range(n_train)] + \
           [(VAL_POOL_SEED, s, 10) for s in range(n_val)]
    for seed, s, size in tqdm(jobs, desc="init cache", unit="shard", disable=not progress):
        write_shard(cfg.cache, seed, s, size, sc)


#: The files a run writes in ``log_dir``.
LOG_FILES = ("history.json", "loss.png", "sheet.png", "summary.json")


def check_train_paths(cfg: InitTrainConfig, generate: bool = True):
    """Refuse, before anything is written, an ``out`` that is ``log_dir``, ``cache`` or a file
    the run writes in ``log_dir`` (:data:`LOG_FILES`), a cached shard that cannot be read
    (:class:`~mi_svbrdf.initializers.learned.data.CacheError`: rendering skips a shard already
    there), and without ``generate`` (train on the cache as it is) a cache without the shards of
    the training or the validation pool."""
    from mi_svbrdf.io.guard import check_apart
    check_apart(cfg.out, cfg.log_dir, LOG_FILES, command="train-init")
    check_apart(cfg.out, cfg.cache, folder_flag="--cache", command="train-init")
    for seed in (TRAIN_POOL_SEED, VAL_POOL_SEED):
        for f in pool_files(cfg.cache, seed, check=not generate):
            read_shard(f, arrays=False)          # a broken shard: named now, not after the rendering


def train_init(cfg: InitTrainConfig) -> dict:
    """Train the network on the cached pool; returns a summary (also in ``history.json``).

    Runs with ``cfg.threads`` torch threads; the caller's count is restored afterwards."""
    from mi_svbrdf.threads import torch_threads
    with torch_threads(int(cfg.threads)):
        return _train_init(cfg)


def _train_init(cfg: InitTrainConfig) -> dict:
    from tqdm import tqdm
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    pool = load_pool(cfg.cache, TRAIN_POOL_SEED, cfg.samples)
    val = load_pool(cfg.cache, VAL_POOL_SEED, cfg.val_samples)
    n = len(pool["image"])
    log_dir = Path(cfg.log_dir)
    log_dir.mkdir(parents=True, exist_ok=True)
    model = InitNet(cfg.net).to(memory_format=torch.channels_last)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    budget = cfg.minutes * 60.0
    keys = ("total", "normal", "depth", "diffuse", "roughness", "specular")
    hist = {"step": [], "time": [], "res": [], **{k: [] for k in keys}, "val": []}
    t0 = time.time()
    last_val = t0
    step = 0
    bar = tqdm(total=int(budget), unit="s", desc="train-init", disable=not cfg.progress)

    def checkpoint(final=False):
        nonlocal pool, n
        if not final and n < cfg.samples:   # shards still being rendered: take the new ones
            pool = load_pool(cfg.cache, TRAIN_POOL_SEED, cfg.samples)
            n = len(pool["image"])
        hist.setdefault("pool_size", []).append((step, n))
        v = evaluate_pool(model, val, cfg.augment)
        v["step"], v["time"] = step, time.time() - t0
        hist["val"].append(v)
        extra = {"train_seconds": time.time() - t0, "steps": step, "samples": n,
                 "max_index": int(pool["index"].max()),
                 "pool_seed": TRAIN_POOL_SEED, "val": v, "config": _jsonable(asdict(cfg)),
                 "final": final}
        save_weights(model, cfg.out, extra)
        (log_dir / "history.json").write_text(json_text(_jsonable(hist)) + "\n")
        loss_curve(hist, log_dir / "loss.png")
        model.train()
        return v

    model.train()
    while True:
        el = time.time() - t0
        if el >= budget:
            break
        frac = el / budget
        lr = cfg.lr_at(step, frac)
        for g in opt.param_groups:
            g["lr"] = lr
        half = frac < 1.0 - cfg.full_res_fraction
        size = cfg.batch_half if half else cfg.batch
        idx = rng.choice(n, size=size, replace=n < size)     # a pool smaller than a batch: repeats
        x, tg = make_batch(pool, idx, rng, cfg.augment, half=half)
        out = losses(model(x), tg, cfg)
        opt.zero_grad(set_to_none=True)
        out["total"].backward()
        opt.step()
        step += 1
        hist["step"].append(step)
        hist["time"].append(time.time() - t0)
        hist["res"].append(cfg.res // 2 if half else cfg.res)
        for k in keys:
            hist[k].append(float(out[k].detach()))
        bar.n = min(int(time.time() - t0), int(budget))
        bar.set_postfix(loss=f"{float(out['total']):.3f}", res=hist["res"][-1], step=step)
        if time.time() - last_val >= cfg.val_every_s:
            v = checkpoint()
            last_val = time.time()
            bar.write(f"step {step}: val normal {v['normal_deg']:.2f} deg (flat "
                      f"{v['flat_normal_deg']:.2f}) kd {v['diffuse_rmse']:.4f} "
                      f"ks {v['specular_rmse']:.4f} alpha {v['roughness_rmse']:.4f}")
    bar.close()
    v = checkpoint(final=True)
    prediction_sheet(model, val, log_dir / "sheet.png")
    summary = {"steps": step, "train_seconds": time.time() - t0, "samples": n, "out": cfg.out,
               "final_val": v}
    (log_dir / "summary.json").write_text(json_text(_jsonable(summary), indent=2) + "\n")
    return summary


def _jsonable(o):
    if isinstance(o, dict):
        return {k: _jsonable(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_jsonable(v) for v in o]
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    return o
