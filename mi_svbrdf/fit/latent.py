"""Latent-space inverse rendering (paper eq. 3): optimise the latent code z of the SVBRDF
auto-encoder, the per-pixel base normal n_b and the light positions jointly.

The decoder runs in torch; the decoded maps of the object pixels cross into the Dr.Jit deferred
renderer through :func:`mi_svbrdf.prior.bridge.make_render_loss`, which returns the masked log-L1
loss. torch's Adam (lr 1e-3, β1 0.5, as in the paper) updates every parameter.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..render import SVBRDFMaps
from .common import Checkpoint, StageConfig, StageRecord, StageResult, cosine_factor, loss_stalled, run_loop
from .problem import FitProblem


@dataclass
class LatentConfig(StageConfig):
    """Settings of the latent stage (see :class:`StageConfig` for the shared fields)."""

    iterations: int = 6000
    """Adam iterations (the paper: 6000)."""
    z_lr_scale: float = 5.0
    """Factor on ``lr`` for z, so that ``lr`` acts on a latent of about unit scale as in the
    paper: the shipped auto-encoder's codes are wider than that (docs/defaults.md)."""
    threads: int = 0
    """torch intra-op threads during the stage (0: leave torch's setting); restored afterwards."""
    lr_final: float = 1.0
    """Learning rate of the last iteration as a fraction of the first, reached by a cosine decay
    over ``iterations`` (every parameter group alike). 1: constant, the paper's Adam."""
    patience: int = 0
    """Stop before ``iterations`` when the loss has stopped improving: when the mean loss of the
    last ``patience`` iterations improved by less than ``min_improvement`` (relative) over the
    window before (:func:`~mi_svbrdf.fit.common.loss_stalled`, the baseline's rule). 0: run every
    iteration."""
    min_improvement: float = 1e-3
    """Relative improvement below which the loss counts as stalled (with ``patience``)."""
    decode_crop: bool = True
    """Optimise and decode only the cells of z within the decoder's reach
    (:meth:`SVBRDFAutoencoder.decoder_reach`) of the object's bounding box. Object pixels decode
    exactly as from the whole z (the other cells cannot influence them), and the decoder, most of
    an iteration's cost, runs on less area."""
    decode_bands: int = 1
    """The most bands the decoder's region is cut into, side by side
    (:class:`mi_svbrdf.prior.banded.BandedDecoder`, which decodes, stage by stage, only the region
    of the object's bounding box the next stage reads, in one band or more): each band runs on one
    torch thread, so the maps are the same bytes whatever the thread count while two cores share
    the decoder, the largest cost of a latent iteration. A box is split only where its bands stay
    tall next to the decoder's reach (:func:`~mi_svbrdf.prior.banded.plan_bands`: at 256², not at
    128²). The bands' margins are extra work: at 256², against the whole z on one thread, one band
    of the box makes a latent iteration 7% faster at 1 and 2 threads, and 2 bands 10% faster at 2
    threads but 3% slower at 1 (``benchmarks/bench_latent.py --compare-bands``,
    docs/performance.md), so 1, the default, decodes the box in one band on one thread."""
    decode_workers: int = 0
    """How many bands run at once (0: as many as Dr.Jit's threads). It changes the time, never
    the result."""
    coarse_iterations: int = 0
    """Latent iterations of a coarse fit at 1/``coarse_factor`` of the fitting resolution, run
    before this stage (with the light search and the specular start search, at that resolution);
    this stage then starts from its maps, upsampled, and its lights
    (:mod:`mi_svbrdf.fit.coarse`), and runs ``iterations`` more at full resolution. A coarse
    iteration decodes and renders 1/``coarse_factor``² of the pixels. 0: off (the paper's
    schedule)."""
    coarse_factor: int = 2
    """Downsampling factor of the coarse fit (an integer ≥ 2 whose quotient divides the scan's
    width)."""


def _pad8(x):
    return (-x) % 8


def encode_maps(model, maps_img: dict, mask: np.ndarray):
    """z of the image-space SVBRDF (background filled with the object's mean material), and the
    padding applied to reach multiples of 8."""
    import torch
    from ..prior.autoencoder import maps_to_tensor
    H, W = mask.shape
    ph, pw = _pad8(H), _pad8(W)
    filled = {}
    for k in ("diffuse", "specular", "roughness", "detail_normal"):
        a = np.asarray(maps_img[k], np.float32)
        a = a[..., :1] if k == "roughness" and a.ndim == 3 else (a[..., None] if a.ndim == 2 else a)
        mean = a[mask].mean(0)
        a = np.where(mask[..., None], a, mean)
        filled[k] = np.pad(a, ((0, ph), (0, pw), (0, 0)), mode="edge")
    x = maps_to_tensor(filled["diffuse"], filled["specular"], filled["roughness"], filled["detail_normal"])
    with torch.no_grad():
        return model.encode(x), (ph, pw)


def latent_crop(model, mask: np.ndarray, cells: tuple, crop: bool = True) -> tuple:
    """Latent cells ``(r0, r1, c0, c1)`` to optimise: the object's bounding box in cells of 8
    pixels plus the decoder's reach, clipped to the latent of ``cells`` (h, w); everything when
    ``crop`` is False."""
    h, w = int(cells[0]), int(cells[1])
    rr, cc = np.nonzero(mask)
    if not crop or rr.size == 0:
        return 0, h, 0, w
    m = math.ceil(model.decoder_reach())
    return (max(int(rr.min()) // 8 - m, 0), min(int(rr.max()) // 8 + 1 + m, h),
            max(int(cc.min()) // 8 - m, 0), min(int(cc.max()) // 8 + 1 + m, w))


def latent_stage(problem: FitProblem, model, maps_img: dict, lights: np.ndarray,
                 config: LatentConfig | None = None, progress: bool = True,
                 checkpoint: Checkpoint | None = None):
    """Run the latent stage from image-space initial maps.

    Returns a :class:`~mi_svbrdf.fit.common.StageResult` with the code z in ``latent``.
    """
    from ..threads import torch_threads
    cfg = config or LatentConfig()
    with torch_threads(cfg.threads):
        return _latent_stage(problem, model, maps_img, lights, cfg, progress, checkpoint)


def _latent_stage(problem, model, maps_img, lights, cfg: LatentConfig, progress, checkpoint):
    import torch
    from ..prior.banded import BandedDecoder
    from ..prior.bridge import VisibilityHolder, make_render_loss
    gb = problem.gbuffer
    H, W = gb.mask.shape
    z0, (ph, pw) = encode_maps(model, maps_img, gb.mask)
    r0, r1, c0, c1 = latent_crop(model, gb.mask, z0.shape[2:], cfg.decode_crop)
    # object-pixel indices into the decoder output of the crop (8 pixels per cell)
    rows, cols = np.divmod(gb.index, W)
    index = ((rows - 8 * r0) * 8 * (c1 - c0) + (cols - 8 * c0)).astype(np.int64)
    z = z0[:, :, r0:r1, c0:c1].clone().requires_grad_(True)
    nb0 = np.asarray(maps_img["base_normal"], np.float32).reshape(-1, 3)[gb.index]
    nb = torch.tensor(np.ascontiguousarray(nb0.T), requires_grad=True)
    L = torch.tensor(np.asarray(lights, np.float32), requires_grad=cfg.optimize_lights)
    I = torch.tensor([problem.intensity], dtype=torch.float32, requires_grad=cfg.optimize_intensity)
    groups = [{"params": [z], "lr": cfg.lr * cfg.z_lr_scale}, {"params": [nb], "lr": cfg.lr}]
    if cfg.optimize_lights:
        groups.append({"params": [L], "lr": cfg.lr * cfg.light_lr_scale})
    if cfg.optimize_intensity:
        groups.append({"params": [I], "lr": cfg.lr})
    base_lr = [g["lr"] for g in groups]           # (before a checkpoint's state replaces them)
    opt = torch.optim.Adam(groups, betas=(cfg.beta1, 0.999))
    rec = StageRecord("latent")
    start, vis_lights = 0, None
    if checkpoint is not None and (ck := checkpoint.load()) is not None:
        start, arrays, rec.losses = ck
        vis_lights = arrays.get("vis_lights")     # the lights of the visibility in use (older files: none)
        if tuple(arrays["z"].shape) != tuple(z.shape):
            raise ValueError(f"{checkpoint.path}: latent of shape {tuple(arrays['z'].shape)}, this fit "
                             f"needs {tuple(z.shape)} (written with another decode_crop or resolution?)")
        with torch.no_grad():
            z.copy_(torch.from_numpy(arrays["z"]))
            nb.copy_(torch.from_numpy(arrays["nb"]))
            L.copy_(torch.from_numpy(arrays["lights"]))
            I.copy_(torch.from_numpy(arrays["intensity"]))
        import io
        try:
            opt.load_state_dict(torch.load(io.BytesIO(arrays["opt"].tobytes()), weights_only=True))
        except Exception as e:  # noqa: BLE001 - a foreign or corrupt optimiser state: name the file
            raise ValueError(f"{checkpoint.path}: not a mi_svbrdf checkpoint (its optimiser state: "
                             f"{type(e).__name__}); pass --restart to start over") from None
    fixed = None if problem.fixed_lights is None else torch.from_numpy(np.asarray(problem.fixed_lights, bool))
    # shadows of the lights they were last computed for, so that a resumed stage goes on exactly
    vis_at = [L.detach().numpy().copy() if vis_lights is None else np.array(vis_lights, np.float32)]
    vis = VisibilityHolder(problem.visibility(vis_at[0]))
    render_loss = make_render_loss(problem.renderer, problem.target, vis)
    import drjit as dr
    workers = cfg.decode_workers if cfg.decode_workers > 0 else max(int(dr.thread_count()), 1)
    decoder = BandedDecoder(model, z.shape[2:], index, cfg.decode_bands, workers)

    def decode():
        # the object pixels only, as (P, 10) rows (the v2 decoder never forms the full maps)
        m = decoder.decode_rows(z)
        # (not F.normalize: its reduction over dim 0 costs 6 ms here, this 0.2 ms)
        return m, nb * torch.rsqrt((nb * nb).sum(0, keepdim=True).clamp_min(1e-12))

    done = [start]                          # the iteration the next step() runs

    def step():
        if cfg.lr_final != 1.0:
            f = cosine_factor(done[0], cfg.iterations, cfg.lr_final)
            for g, lr in zip(opt.param_groups, base_lr):
                g["lr"] = lr * f
        done[0] += 1
        opt.zero_grad(set_to_none=True)
        m, n = decode()
        loss = render_loss(m, n, L, I)
        loss.backward()
        if fixed is not None and L.grad is not None:
            L.grad[fixed] = 0.0                          # fixed lights get no step
        opt.step()
        return float(loss.detach()[0])

    def refresh_shadows():
        vis_at[0] = L.detach().numpy().copy()
        vis.vis = problem.visibility(vis_at[0])

    def state():
        import io
        buf = io.BytesIO()
        torch.save(opt.state_dict(), buf)
        return {"z": z.detach().numpy(), "nb": nb.detach().numpy(), "lights": L.detach().numpy(),
                "intensity": I.detach().numpy(), "opt": np.frombuffer(buf.getvalue(), np.uint8),
                "vis_lights": vis_at[0]}

    with decoder:
        run_loop(rec, cfg, start, step, lambda: L.detach().numpy().copy(),
                 refresh_shadows if cfg.optimize_lights else None, checkpoint, state, progress,
                 stop=lambda losses: loss_stalled(losses, cfg.patience, cfg.min_improvement))
        with torch.no_grad():
            m, n = decode()
    import mitsuba as mi
    m, n = np.ascontiguousarray(m.numpy().T), n.numpy()
    maps = SVBRDFMaps(diffuse=mi.Color3f(m[3:6]), specular=mi.Color3f(m[7:10]), roughness=mi.Float(m[6]),
                      detail_normal=mi.Vector3f(m[0:3]), base_normal=mi.Vector3f(n))
    z_full = z0.clone()
    z_full[:, :, r0:r1, c0:c1] = z.detach()
    return StageResult(maps, L.detach().numpy().astype(np.float64), float(I.detach()[0]), rec, latent=z_full)
