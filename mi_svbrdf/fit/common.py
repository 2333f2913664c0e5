"""Pieces the optimisation stages share: parameter constraints, shadow refresh, progress bars,
checkpoints, the per-stage record and the iteration loop itself."""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from ..render import SVBRDFMaps


@dataclass
class StageConfig:
    """Settings every optimisation stage shares (Adam as in the paper, lights, shadows,
    checkpoints). The stage configs derive from it."""

    iterations: int = 1000
    """Adam iterations."""
    lr: float = 1e-3
    """Learning rate (the paper: 1e-3)."""
    beta1: float = 0.5
    """Adam β1 (the paper: 0.5)."""
    light_lr_scale: float = 10.0
    """Factor on ``lr`` for the light positions (docs/defaults.md)."""
    optimize_lights: bool = True
    """Optimise the light positions (False: known lights, Opt_1)."""
    optimize_intensity: bool = False
    """Optimise the flash intensity (only sensible when it is unknown)."""
    shadow_every: int = 100
    """Recompute shadow visibility every this many iterations while the lights move."""
    checkpoint_every: int = 200
    """Write a checkpoint every this many iterations (when a checkpoint path is given)."""
    light_samples: int = 20
    """Light positions are recorded this many times over the stage (for Fig. 6)."""


@dataclass
class StageRecord:
    """What a stage leaves behind for ``summary.json`` and the plots."""

    name: str
    """Stage name (``latent``, ``refine``, ``classic``)."""
    losses: list = field(default_factory=list)
    """Loss per iteration."""
    lights: list = field(default_factory=list)
    """Light positions ``(N, 3)`` sampled during the stage (first and last at least)."""
    seconds: float = 0.0
    """Wall time of the stage."""
    iterations: int = 0
    """Iterations run."""
    sharing: dict | None = None
    """The shared specular basis at the end of the stage (:meth:`SharedSpecular.summary`)."""
    blend: np.ndarray | None = None
    """``(K, P)`` blending weights of the shared basis at the end of the stage (or None)."""
    light_decision: dict | None = None
    """The held-back decision whether the stage moved the unknown lights
    (:func:`mi_svbrdf.fit.refine.decide_light_motion`), or None when none was made."""


@dataclass(frozen=True)
class StageResult:
    """What an optimisation stage (latent, refine, classic) returns."""

    maps: SVBRDFMaps
    """The fitted maps of the object pixels."""
    lights: np.ndarray
    """``(N, 3)`` light positions at the end of the stage."""
    intensity: float
    """Flash intensity at the end of the stage."""
    record: StageRecord | None
    """Losses, sampled lights and time of the stage (None for a saved light search)."""
    latent: object = None
    """The latent stage's final code z at full size (a torch tensor); None for the others."""


def unit(v):
    """Normalise a Dr.Jit vector array."""
    import drjit as dr
    return dr.normalize(v)


def unit_up(v, min_z: float = 0.05):
    """Normalise a detail normal and keep it in the upper hemisphere (z ≥ ``min_z``)."""
    import drjit as dr
    import mitsuba as mi
    v = mi.Vector3f(v)
    v.z = dr.maximum(v.z, min_z)
    return dr.normalize(v)


def clamp01(x):
    import drjit as dr
    return dr.clip(x, 0.0, 1.0)


def clamp_positive(x):
    import drjit as dr
    return dr.maximum(x, 1e-4)


def progress_bar(total: int, desc: str, enabled: bool = True, initial: int = 0):
    """A tqdm bar (disabled cleanly when ``enabled`` is False) over an optimisation loop.

    While it is open a Ctrl-C is deferred (:mod:`mi_svbrdf.interrupts`) and raised by
    ``update()``, between iterations, never inside a Dr.Jit kernel."""
    from tqdm.auto import tqdm
    from .. import interrupts

    class _LoopBar(tqdm):
        def __init__(self, *args, **kw):
            interrupts.check()               # one that arrived (or was swallowed) before the loop
            super().__init__(*args, **kw)
            interrupts.defer_begin()
            self._deferring = True

        def update(self, n=1):
            out = super().update(n)
            interrupts.check()
            return out

        def close(self):
            super().close()
            if getattr(self, "_deferring", False):
                self._deferring = False
                interrupts.defer_end()

    return _LoopBar(total=total, desc=desc, disable=not enabled, initial=initial, dynamic_ncols=True,
                    leave=True, mininterval=0.5)


class CheckpointError(ValueError):
    """A checkpoint that cannot be used (truncated, foreign, or of another fit); the message names
    the file and the fix."""


def _owner(folder: Path) -> str:
    """Digest of the fingerprint (:mod:`mi_svbrdf.io.fingerprint`) in ``folder``: which scan and
    settings its checkpoints belong to ("" when there is none)."""
    import hashlib
    import json
    from ..io import fingerprint
    fp = fingerprint.load(folder)
    if fp is None:
        return ""
    return hashlib.sha256(json.dumps(fp, sort_keys=True).encode()).hexdigest()[:32]


class Checkpoint:
    """Atomic ``.npz`` checkpoints of a stage: arrays plus the iteration reached.

    Each file records its owner, the digest of the fingerprint (scan files and settings) beside
    it, and :meth:`load` refuses a file of another owner: a checkpoint of another scan or config
    is never reused, whatever the timing. A truncated or foreign file, or one holding a NaN or
    Inf value, is refused with its path and the fix (:class:`CheckpointError`)."""

    def __init__(self, path: Path | None):
        self.path = Path(path) if path is not None else None

    def save(self, iteration: int, arrays: dict, losses: list):
        if self.path is None:
            return
        from ..io.atomic import atomic_write
        owner = _owner(self.path.parent)
        atomic_write(self.path, lambda tmp: np.savez(
            tmp, __iteration__=np.int64(iteration), __losses__=np.asarray(losses, np.float64),
            __owner__=np.asarray(owner), **{k: np.asarray(v) for k, v in arrays.items()}))

    def load(self):
        """(iteration, arrays, losses) or None when there is no checkpoint."""
        if self.path is None or not self.path.is_file():
            return None
        fix = "pass --restart to start over (or delete the file)"
        try:
            with np.load(self.path, allow_pickle=False) as f:
                arrays = {k: f[k] for k in f.files if not k.startswith("__")}
                out = int(f["__iteration__"]), arrays, list(f["__losses__"])
                owner = str(f["__owner__"]) if "__owner__" in f.files else None
        except (OSError, ValueError, KeyError, EOFError, TypeError) as e:
            raise CheckpointError(f"{self.path}: not a readable mi_svbrdf checkpoint (truncated or foreign: "
                                  f"{type(e).__name__}); {fix}") from None
        except Exception as e:  # noqa: BLE001 - zipfile.BadZipFile and the like: name the file
            raise CheckpointError(f"{self.path}: not a mi_svbrdf checkpoint ({type(e).__name__}); {fix}") from None
        mine = _owner(self.path.parent)
        if owner is not None and mine and owner != mine:
            raise CheckpointError(f"{self.path}: a checkpoint of another fit (another scan or other settings "
                                  f"than the fingerprint beside it); {fix}")
        for k, v in arrays.items():
            if v.dtype.kind in "fc" and not np.isfinite(v).all():
                raise CheckpointError(f"{self.path}: {int((~np.isfinite(v)).sum())} values of {k!r} are NaN "
                                      f"or Inf (a checkpoint of a failed run); {fix}")
        return out


def cosine_factor(iteration: int, iterations: int, final: float) -> float:
    """The learning-rate factor of ``iteration`` (0-based) in a cosine decay from 1 at the first
    iteration to ``final`` after ``iterations`` (``final`` = 1: constant)."""
    return final + (1.0 - final) * 0.5 * (1.0 + math.cos(math.pi * iteration / max(iterations, 1)))


def loss_stalled(losses, window: int, min_improvement: float) -> bool:
    """The stopping rule of a stage that runs until its loss stops improving: True when the mean
    loss of the last ``window`` iterations improved by less than ``min_improvement`` (relative)
    over the mean of the ``window`` before (False while there are fewer than ``2 window`` losses,
    and always for ``window`` 0)."""
    if window <= 0 or len(losses) < 2 * window:
        return False
    a, b = float(np.mean(losses[-2 * window:-window])), float(np.mean(losses[-window:]))
    return (a - b) < min_improvement * a


def run_loop(rec: StageRecord, cfg: StageConfig, start: int, step, lights, refresh_shadows=None,
             checkpoint: "Checkpoint | None" = None, state=None, progress: bool = True, stop=None) -> StageRecord:
    """The iteration loop every stage runs, from iteration ``start`` to ``cfg.iterations``.

    ``step()`` does one optimiser step and returns the loss (a float); ``lights()`` gives the
    current ``(N, 3)`` light positions (recorded :attr:`StageConfig.light_samples` times);
    ``refresh_shadows()`` recomputes the visibility every :attr:`StageConfig.shadow_every`
    iterations after the first, counted from iteration 0 also when resumed (pass it only while
    the lights move); ``state()`` gives the arrays
    a checkpoint saves every :attr:`StageConfig.checkpoint_every` iterations; ``stop(losses)``
    ends the loop early. Fills and returns ``rec`` (losses, sampled lights, seconds, iterations).
    """
    t0 = time.time()
    sample_every = max(1, cfg.iterations // max(cfg.light_samples, 1))
    rec.lights.append(lights())
    bar = progress_bar(cfg.iterations, rec.name, progress, initial=start)
    try:
        for it in range(start, cfg.iterations):
            # (also at a resumed start on the schedule: the uninterrupted stage refreshed there)
            if refresh_shadows is not None and it % cfg.shadow_every == 0 and it > 0:
                refresh_shadows()
            lv = step()
            if not np.isfinite(lv):
                raise FloatingPointError(f"{rec.name}: the loss became {lv} at iteration {it}")
            rec.losses.append(lv)
            if (it + 1) % sample_every == 0:
                rec.lights.append(lights())
            bar.update(1)
            if it % 10 == 0:
                bar.set_postfix(loss=f"{lv:.4f}")
            if checkpoint is not None and (it + 1) % cfg.checkpoint_every == 0:
                checkpoint.save(it + 1, state(), rec.losses)
            if stop is not None and stop(rec.losses):
                break
    finally:
        bar.close()
    rec.iterations = len(rec.losses)
    rec.seconds = time.time() - t0
    rec.lights.append(lights())
    return rec
