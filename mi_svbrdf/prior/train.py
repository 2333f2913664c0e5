"""Training of the SVBRDF auto-encoder on procedural materials (:mod:`mi_svbrdf.synth.materials`).

The data is a pool of materials that is refreshed as training runs (new materials every step,
generated in numpy by :func:`training_material`: the compositional generator of
:mod:`mi_svbrdf.synth.composed` mixed with the original families), cropped at random at several
scales (a crop of ``crop * s`` pixels average-pooled ``s`` times, so that features appear at the
sizes that 256², 128² and 64² fits see them), flipped and rotated by multiples of 90 degrees with
the normals transformed to match (:func:`augment`). Training is time-budgeted: the learning rate
follows a cosine over the wall-clock budget, and a checkpoint (usable by
:func:`mi_svbrdf.prior.autoencoder.load_prior`) is written periodically, together with the
training state (``<log_dir>/train_state.pt``: optimiser, step, elapsed time, history, the pool's
material ids and the random states) from which ``resume=True`` continues.

Seeds: training material ``i`` uses seed ``TRAIN_SEED_BASE + 10_000_000 * seed + i``; the
validation materials shown in the sheet use ``VAL_SEED_BASE + i``. Evaluate on seeds below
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

from mi_svbrdf.io.atomic import atomic_write, json_text
from mi_svbrdf.training import LRSchedule
from mi_svbrdf.prior.autoencoder import (V2_CONFIG, AEConfig, SVBRDFAutoencoder, inverse_activate,
                                         material_to_tensor, save_prior, tensor_to_maps)
from mi_svbrdf.prior.evaluate import PCABaseline, aggregate, reconstruction_metrics

TRAIN_SEED_BASE = 1_000_000_000
VAL_SEED_BASE = 900_000_000


@dataclass
class TrainConfig(LRSchedule):
    """Hyper-parameters of :func:`train_prior`."""

    minutes: float = 40.0
    """Wall-clock training budget (the LR schedule spans it)."""
    steps: int = 0
    """Step budget (0: none). When set, the LR schedule spans the steps instead of the minutes
    and training stops at this many steps (``minutes`` still caps the wall time), so runs on a
    machine with changing load see the same schedule: the leave-one-out runs use it."""
    seed: int = 0
    """Seeds torch and the material stream."""
    out: str = "mi_svbrdf/prior/weights/prior.pt"
    """Checkpoint path (written every ``checkpoint_every_s`` and at the end)."""
    log_dir: str = "logs/prior"
    """Folder for the loss curve PNG, the held-out sheet and the JSON history."""
    ae: AEConfig = field(default_factory=lambda: AEConfig(**V2_CONFIG))
    """Architecture (default: the fast v2 decoder)."""
    generator: str = "mix"
    """Training materials: ``"families"`` (the 8 original families), ``"composed"`` (the
    compositional generator) or ``"mix"`` (composed with probability ``composed_fraction``)."""
    composed_fraction: float = 0.75
    """Share of composed materials when ``generator`` is ``"mix"``."""
    families: tuple[str, ...] = ()
    """Families the family part draws from; empty means all of FAMILIES."""
    exclude_components: tuple[str, ...] = ()
    """Components of the compositional generator never used (leave-one-out training)."""
    batch: int = 16
    """Crops per step."""
    crop: int = 64
    """Crop side in pixels (multiple of 8)."""
    pool_size: int = 256
    """Materials held in memory."""
    pool_res: tuple[int, ...] = (256,)
    """Resolutions the pool's materials are generated at (drawn uniformly)."""
    refresh_per_step: float = 1.0
    """Pool entries replaced by new materials per step (a fraction: on average)."""
    scales: tuple[int, ...] = (1, 2, 4)
    """Crop scales: a crop at scale s covers ``crop * s`` pixels and is average-pooled s times."""
    scale_weights: tuple[float, ...] = (0.45, 0.35, 0.2)
    """Probabilities of ``scales``."""
    resume: bool = False
    """Continue from ``<log_dir>/train_state.pt`` (same settings, except ``minutes``)."""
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
        self.scales = tuple(int(v) for v in self.scales)
        self.scale_weights = tuple(float(v) for v in self.scale_weights)
        self.exclude_components = tuple(self.exclude_components)
        if len(self.scales) != len(self.scale_weights) or min(self.scales) < 1 or min(self.scale_weights) < 0 \
                or sum(self.scale_weights) <= 0:
            raise ValueError(f"TrainConfig.scales {self.scales} / scale_weights {self.scale_weights}: "
                             f"positive scales and one non-negative weight each needed")
        if min(self.pool_res) < self.crop * max(self.scales):
            raise ValueError(f"TrainConfig.pool_res {self.pool_res} too small for crop {self.crop} at "
                             f"scale {max(self.scales)}")
        if self.minutes <= 0:
            raise ValueError(f"TrainConfig.minutes must be > 0, got {self.minutes}")
        if self.steps < 0:
            raise ValueError(f"TrainConfig.steps must be >= 0, got {self.steps}")
        if self.generator not in ("families", "composed", "mix"):
            raise ValueError(f"TrainConfig.generator must be families, composed or mix, got {self.generator!r}")
        if not 0 <= self.composed_fraction <= 1:
            raise ValueError(f"TrainConfig.composed_fraction must be in [0, 1], got {self.composed_fraction}")
        if self.families and self.generator != "families":
            raise ValueError("TrainConfig.families restricts the 8 original families: it needs "
                             "generator='families'")
        if self.refresh_per_step < 0:
            raise ValueError(f"TrainConfig.refresh_per_step must be >= 0, got {self.refresh_per_step}")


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


def downscale2(maps: torch.Tensor, factor: int = 2) -> torch.Tensor:
    """``factor``-times average pooling of a maps tensor (B, 10, H, W), re-normalising n_d (stays
    valid)."""
    y = F.avg_pool2d(maps, factor)
    n = y[:, 0:3] / torch.linalg.vector_norm(y[:, 0:3], dim=1, keepdim=True)
    return torch.cat([n, y[:, 3:]], 1)


def training_material(cfg: TrainConfig, index: int, res: int):
    """Training material ``index`` of ``cfg``'s stream (seed ``TRAIN_SEED_BASE + 10_000_000 *
    cfg.seed + index``)."""
    return stream_material(cfg, TRAIN_SEED_BASE + 10_000_000 * cfg.seed + index, res)


def stream_material(cfg: TrainConfig, seed: int, res: int):
    """The material of ``seed`` from the generator ``cfg.generator`` (with its exclusions)."""
    from mi_svbrdf.synth.materials import FAMILIES, generate_material
    fams = tuple(cfg.families) or FAMILIES
    if cfg.generator == "families":
        return generate_material(seed, res, families=fams)
    from mi_svbrdf.synth.composed import generate_composed, generate_training_material
    if cfg.generator == "composed":
        return generate_composed(seed, res, exclude=cfg.exclude_components)
    return generate_training_material(seed, res, composed_fraction=cfg.composed_fraction,
                                      exclude=cfg.exclude_components)


class MaterialPool:
    """A refreshed in-memory pool of procedural materials, from which crops are drawn.

    Each entry is identified by its stream index and resolution (``ids``), so a resumed run
    rebuilds exactly the pool it stopped with."""

    def __init__(self, cfg: TrainConfig, ids: list | None = None, next_index: int = 0,
                 rng_state: dict | None = None, refresh_debt: float = 0.0, progress: bool = False):
        from tqdm import tqdm
        self.cfg = cfg
        self.rng = np.random.default_rng([cfg.seed, 77])
        if rng_state is not None:
            self.rng.bit_generator.state = rng_state
        self.next_index = next_index
        self.ids: list[tuple[int, int]] = []
        self.items: list[torch.Tensor] = []
        self._refresh_debt = float(refresh_debt)
        todo = ids if ids is not None else [None] * cfg.pool_size
        for spec in tqdm(todo, desc="material pool", disable=not progress, mininterval=5.0):
            if spec is None:
                spec = self._next_id()
            self.ids.append(tuple(spec))
            self.items.append(self._make(*spec))
        self._p = np.asarray(cfg.scale_weights) / sum(cfg.scale_weights)

    def _next_id(self) -> tuple[int, int]:
        spec = (self.next_index, int(self.rng.choice(self.cfg.pool_res)))
        self.next_index += 1
        return spec

    def _make(self, index: int, res: int) -> torch.Tensor:
        return material_to_tensor(training_material(self.cfg, index, res))[0]

    def refresh(self, n: float):
        self._refresh_debt += n
        while self._refresh_debt >= 1:
            self._refresh_debt -= 1
            k = int(self.rng.integers(len(self.items)))
            self.ids[k] = self._next_id()
            self.items[k] = self._make(*self.ids[k])

    def state(self) -> dict:
        return {"ids": [list(i) for i in self.ids], "next_index": self.next_index,
                "rng": self.rng.bit_generator.state, "refresh_debt": self._refresh_debt}

    def batch(self, size: int, crop: int) -> torch.Tensor:
        out = []
        for _ in range(size):
            m = self.items[int(self.rng.integers(len(self.items)))]
            s = int(self.cfg.scales[int(self.rng.choice(len(self._p), p=self._p))])
            c = crop * s
            h, w = m.shape[1:]
            r0, c0 = int(self.rng.integers(h - c + 1)), int(self.rng.integers(w - c + 1))
            x = m[:, r0:r0 + c, c0:c0 + c][None]
            if s > 1:
                x = downscale2(x, s)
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


class TrainInterrupted(KeyboardInterrupt):
    """Ctrl-C during a training; the message says whether a training state was kept and how to go on."""


def train_prior(cfg: TrainConfig) -> dict:
    """Train an auto-encoder per ``cfg``; returns a summary dict (also written as JSON).

    Runs with ``cfg.threads`` torch threads; the caller's count is restored afterwards.

    Raises:
        TrainInterrupted: Ctrl-C; the message names the training state kept in ``log_dir`` and
            ``--resume``, or says that nothing was kept (interrupted before the first checkpoint).
    """
    from mi_svbrdf import interrupts
    from mi_svbrdf.threads import torch_threads
    with torch_threads(cfg.threads):
        try:
            return _train_prior(cfg)
        except BaseException as e:
            if interrupts.caused(e):
                state = _state_path(cfg)
                if not state.is_file():
                    raise TrainInterrupted("interrupted before the first checkpoint; nothing was kept") from None
                weights = (f", and the weights of its last checkpoint (not the finished training) in {cfg.out}"
                           if Path(cfg.out).is_file() else "")
                raise TrainInterrupted(f"interrupted: the training state is kept in {state}{weights}; rerun the "
                                       "same command with --resume to continue") from None
            raise


#: TrainConfig fields a resumed run may change.
RESUMABLE_CHANGES = ("minutes", "steps", "resume", "progress", "threads", "checkpoint_every_s", "val_every_s")


#: The files a run writes in ``log_dir``.
LOG_FILES = ("train_state.pt", "loss_curve.png", "heldout_sheet.png", "history.json")


def _state_path(cfg: TrainConfig) -> Path:
    return Path(cfg.log_dir) / "train_state.pt"


def check_train_paths(cfg: TrainConfig):
    """Refuse, before anything is written, an ``out`` that is ``log_dir`` or a file the run
    writes there (:data:`LOG_FILES`: the weights would be lost), ``resume`` without a training
    state in ``log_dir``, and a state there without ``resume``."""
    from mi_svbrdf.io.guard import check_apart
    check_apart(cfg.out, cfg.log_dir, LOG_FILES, command="train-prior")
    state_path = _state_path(cfg)
    if cfg.resume and not state_path.is_file():
        raise FileNotFoundError(f"resume: no training state at {state_path} (train without --resume "
                                f"first, with the same --log-dir)")
    if not cfg.resume and state_path.is_file():
        raise FileExistsError(f"{state_path} exists: pass --resume to continue that run, or choose "
                              f"another --log-dir (nothing was overwritten)")


def _check_resume(cfg_dict: dict, saved: dict, path: Path):
    for k, v in cfg_dict.items():
        if k in RESUMABLE_CHANGES:
            continue
        old = saved.get(k)
        if json.loads(json.dumps(old, default=list)) != json.loads(json.dumps(v, default=list)):
            raise ValueError(f"{path}: written with {k}={old!r}, this run has {k}={v!r}; resume with "
                             f"the same settings (only {', '.join(RESUMABLE_CHANGES)} may change)")


def _train_prior(cfg: TrainConfig) -> dict:
    from tqdm import tqdm
    from mi_svbrdf.synth.materials import FAMILIES

    out, log_dir = Path(cfg.out), Path(cfg.log_dir)
    families = tuple(cfg.families) or FAMILIES
    for f in families:
        if f not in FAMILIES:
            raise ValueError(f"TrainConfig.families: unknown family {f!r} (have: {', '.join(FAMILIES)})")
    if cfg.generator != "families":
        from mi_svbrdf.synth.composed import COMPONENTS
        for c in cfg.exclude_components:
            if c not in COMPONENTS:
                raise ValueError(f"TrainConfig.exclude_components: unknown component {c!r} "
                                 f"(have: {', '.join(COMPONENTS)})")
    cfg_dict = json.loads(json.dumps(asdict(cfg), default=list))
    check_train_paths(cfg)
    state_path = _state_path(cfg)
    saved = None
    if cfg.resume:
        try:
            import warnings
            with warnings.catch_warnings():     # a foreign file: our one line, not torch's warnings
                warnings.simplefilter("ignore")
                saved = torch.load(state_path, map_location="cpu", weights_only=True)
            if not isinstance(saved, dict) or "config" not in saved:
                raise KeyError("config")
        except Exception as e:  # noqa: BLE001 - truncated or foreign: name the file and the fix
            raise ValueError(f"{state_path}: not a readable mi_svbrdf training state ({type(e).__name__}); "
                             "delete it to train from the start, or name another --log-dir") from None
        _check_resume(cfg_dict, saved["config"], state_path)
    log_dir.mkdir(parents=True, exist_ok=True)

    torch.manual_seed(cfg.seed)
    t_setup = time.time()
    vmats = [stream_material(cfg, VAL_SEED_BASE + i, 128) for i in range(cfg.val_count)]
    val = torch.cat([material_to_tensor(m) for m in vmats])
    val_fams = [m.family for m in vmats]
    # PCA baseline on training materials (the start of the training stream: seeds are shared).
    pca_maps = torch.cat([material_to_tensor(training_material(cfg, i, 128)) for i in range(cfg.pca_materials)])
    pca = PCABaseline.fit(pca_maps, cfg.ae.latent_channels, seed=cfg.seed)
    if saved is None:
        pool = MaterialPool(cfg, progress=cfg.progress)
    else:
        pool = MaterialPool(cfg, ids=saved["pool"]["ids"], next_index=saved["pool"]["next_index"],
                            rng_state=saved["pool"]["rng"], refresh_debt=saved["pool"].get("refresh_debt", 0.0),
                            progress=cfg.progress)
    setup_s = time.time() - t_setup

    model = SVBRDFAutoencoder(cfg.ae)
    # Start from the PCA code of raw-space patches (see SVBRDFAutoencoder); the baseline above
    # is the PCA of the maps themselves.
    raw_pca = PCABaseline.fit(inverse_activate(pca_maps), cfg.ae.latent_channels, seed=cfg.seed)
    del pca_maps
    model.init_linear_from_pca(raw_pca.mean, raw_pca.basis)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    history = {"train": [], "val": []}
    step, elapsed0, ema = 0, 0.0, None
    if saved is not None:
        model.load_state_dict(saved["model"])
        opt.load_state_dict(saved["opt"])
        history, step, elapsed0, ema = saved["history"], saved["step"], saved["elapsed"], saved["ema"]
        torch.set_rng_state(saved["torch_rng"])
    model.train()
    budget = cfg.minutes * 60.0

    def extra(step, elapsed, final):
        return {"train_config": cfg_dict, "step": step, "train_seconds": elapsed, "final": final,
                "pca": pca.to_dict(), "families": list(families), "materials_seen": pool.next_index}

    def checkpoint(step, elapsed, final):
        save_prior(model, out, extra(step, elapsed, final))
        state = {"config": cfg_dict, "model": model.state_dict(), "opt": opt.state_dict(), "step": step,
                 "elapsed": elapsed, "ema": ema, "history": history, "pool": pool.state(),
                 "torch_rng": torch.get_rng_state()}
        atomic_write(state_path, lambda tmp: torch.save(state, tmp))
        _loss_curve(history, log_dir / "loss_curve.png")

    t0 = time.time() - elapsed0
    last_ck = last_val = time.time()
    bar = tqdm(total=int(budget), initial=int(min(elapsed0, budget)), unit="s", disable=not cfg.progress,
               mininterval=5.0, bar_format="{l_bar}{bar}| {n_fmt}/{total_fmt}s [{elapsed}<{remaining}] {postfix}")
    while True:
        now = time.time()
        elapsed = now - t0
        if elapsed >= budget or (cfg.steps and step >= cfg.steps):
            break
        frac = step / cfg.steps if cfg.steps else elapsed / budget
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
            checkpoint(step, elapsed, False)
            last_ck = now
    bar.close()
    elapsed = max(time.time() - t0, elapsed0)
    model.eval()
    v = _validate(model, val)
    v["step"], v["seconds"] = step, elapsed
    history["val"].append(v)
    checkpoint(step, elapsed, True)
    _recon_sheet(model, val, val_fams, log_dir / "heldout_sheet.png")
    summary = {"steps": step, "train_seconds": elapsed, "setup_seconds": setup_s,
               "materials_seen": pool.next_index, "final_val": v, "out": str(out),
               "params": sum(p.numel() for p in model.parameters()), "config": cfg_dict,
               "resumed": saved is not None}
    atomic_write(log_dir / "history.json", lambda tmp: Path(tmp).write_text(
        json_text({"summary": summary, "history": history}, indent=1, default=list)))
    return summary
