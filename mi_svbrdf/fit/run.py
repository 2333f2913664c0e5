"""A whole fit of a scan folder into a result folder: the checks before any long work, the
checkpoint folder ``.<RESULT>.partial/`` that ``resume`` continues from, the fit itself
(:func:`mi_svbrdf.fit.pipeline.fit_scan`) and the atomic write of the result.

``mi-svbrdf fit`` and ``demo`` call :func:`run_fit`; so do the benchmarks and the tests. Nothing
here picks the Mitsuba variant: the caller has set it before :func:`run_fit`.
"""
from __future__ import annotations

import shutil
import sys
from pathlib import Path

#: Upper bound of each iteration count of :func:`parse_iters` (a typo guard: 10^6 iterations are
#: days of fitting).
MAX_ITERS = 1_000_000

#: Settings of a fit named by their flag in ``--resume`` messages.
RESUME_FLAGS = {"frames": "--frames", "resolution": "--res", "init": "--init",
                "known_lights": "--known-lights", "prior": "--prior", "distance": "--distance",
                "latent.iterations": "--iters (latent)", "refine.iterations": "--iters (refine)",
                "shadows": "--shadows"}


def parse_iters(text) -> tuple[int, int]:
    """``"6000,1000"`` → (latent, refine) iterations, each in [0, :data:`MAX_ITERS`]; a tuple is
    returned as it is."""
    if isinstance(text, tuple):
        return text
    try:
        parts = [int(x) for x in str(text).split(",")]
    except ValueError:
        raise ValueError(f"--iters {text!r}: expected two integers 'LATENT,REFINE'") from None
    if len(parts) != 2 or min(parts) < 0 or max(parts) > MAX_ITERS:
        raise ValueError(f"--iters {text!r}: expected two integers 'LATENT,REFINE' in [0, {MAX_ITERS}]")
    return parts[0], parts[1]


def check_resume_flags(resume: bool, restart: bool):
    """Refuse ``resume`` and ``restart`` together: one continues the checkpoints, the other
    discards them."""
    if resume and restart:
        raise ValueError("--resume and --restart: give one (--resume continues the interrupted fit, "
                         "--restart discards its checkpoints)")


def check_checkpoints(scan, config, out, resume=False, restart=False, overwrite=False) -> dict:
    """Refuse to reuse or silently drop the checkpoints ``.OUT.partial`` of an interrupted fit:
    ``resume`` needs their fingerprint to match (the message names what differs) and every
    checkpoint file there to be readable and of this fit, and without ``resume``, ``restart`` or
    ``overwrite`` they are kept and the run refused. Returns the current fingerprint."""
    from ..io import fingerprint, guard
    from .common import Checkpoint
    check_resume_flags(resume, restart)
    state = guard.partial_dir(out)
    if (state.exists() or state.is_symlink()) and not guard.is_checkpoint_folder(state):
        raise guard.OutputError(f"{state}: has the name of the checkpoint folder of a fit into {out}, but "
                                "mi-svbrdf did not make it (no fingerprint.json, or another output); move it "
                                "out of the way, then rerun")
    fp = fingerprint.of_scan(scan, settings=config.to_dict())
    has_ckpt = state.is_dir() and any(p.name != fingerprint.FILENAME for p in state.iterdir())
    if has_ckpt and resume:
        fingerprint.check(state, fp, flags=RESUME_FLAGS)
        for p in sorted(state.rglob("*.npz")):     # (the coarse fit's too, in coarse/)
            if not p.name.startswith("."):   # a dead write's temporary file is never read
                Checkpoint(p).load()         # a truncated, foreign or other fit's file is refused
    elif has_ckpt and not (restart or overwrite):
        raise FileExistsError(f"{state}: checkpoints of an interrupted fit into {out}; pass --resume to "
                              "continue it or --restart to start over")
    return fp


def prepare_state(scan, out, config, resume=False, restart=False, overwrite=False) -> Path:
    """The checkpoint folder ``.OUT.partial`` of a fit into ``out``, checked for ``--resume``.

    Leftovers of dead runs (``.OUT.tmp-*``) are removed. Existing checkpoints are reused only
    with ``resume`` and when their fingerprint (scan files, settings) matches; ``restart`` or
    ``overwrite`` start over; without any of the three, checkpoints are kept and the run refused.
    """
    from ..io import fingerprint, guard
    state = guard.partial_dir(out)
    fp = check_checkpoints(scan, config, out, resume, restart, overwrite)
    if overwrite and not (resume or restart) and state.is_dir() and \
            any(p.name != fingerprint.FILENAME for p in state.iterdir()):
        print(f"note: --overwrite: discarding the checkpoints of an interrupted fit in {state} (--resume "
              "continues them instead)", file=sys.stderr)
    guard.clean_leftovers(out, keep_partial=resume and not restart)
    state.mkdir(parents=True, exist_ok=True)
    fingerprint.save(state, fp)
    return state


def check_output(scan, config, out, overwrite=False, resume=False, restart=False, command="fit"):
    """The checks of a fit into ``out`` that need no pixel: the output guard (never an input, a
    result replaced only with ``overwrite``), the fitting resolution against the scan's, and the
    checkpoints ``resume`` would use (:func:`check_checkpoints`)."""
    from ..io import guard
    from ..io.result import is_legacy_result
    from ..io.scan import check_resolution, scan_inputs
    guard.check_output(out, inputs=scan_inputs(scan) + ([config.prior] if config.prior else []),
                       overwrite=overwrite, resume=resume, command=command, recognise=is_legacy_result,
                       nest=command != "fit")
    check_resolution(scan, config.resolution)
    check_checkpoints(scan, config, out, resume, restart, overwrite)


def check_fit_inputs(scan, config, out, resume=False, restart=False, overwrite=False):
    """Every check a fit makes before its long work, without fitting or writing anything, in
    the fit's order (:func:`mi_svbrdf.fit.pipeline.preflight`: the frames, the collocated image,
    mask, depth and mesh, ``--known-lights``, ``--init``, the prior and initializer weights), then
    the checkpoints ``--resume`` would use. Returns the prepared
    :class:`~mi_svbrdf.fit.pipeline.FitInputs`."""
    from .pipeline import preflight
    inputs, _ = preflight(scan, config)
    check_checkpoints(scan, config, out, resume, restart, overwrite)
    return inputs


class FitInterrupted(KeyboardInterrupt):
    """Ctrl-C during a fit; the message says where the checkpoints are."""


def run_fit(scan_path, out, config, overwrite=False, resume=False, progress=True, quiet=False,
            restart=False, command="fit"):
    """Fit ``scan_path`` into the result folder ``out``; returns (FitResult, out).

    Every check (output guard, ``--res``, ``--resume`` fingerprint) runs before any long work.
    Once the fit is done, its result is written whatever happens to the optional extras (the
    errors against ground truth are skipped with a warning if they fail).
    """
    from ..io import lock
    out = Path(out)
    with lock.hold(out, command=command):      # one writer per output and checkpoint folder
        return _run_fit(scan_path, out, config, overwrite, resume, progress, quiet, restart, command)


def _run_fit(scan_path, out, config, overwrite, resume, progress, quiet, restart, command):
    from .. import interrupts
    from ..evaluation.errors import gt_at_fit_resolution, result_errors
    from ..io.result import write_result
    from ..io.scan import load_scan
    from .pipeline import fit_scan
    scan = load_scan(scan_path)
    check_output(scan, config, out, overwrite=overwrite, resume=resume, restart=restart, command=command)
    state = prepare_state(scan, out, config, resume=resume, restart=restart, overwrite=overwrite)
    try:
        res = fit_scan(scan, config, progress=progress, state_dir=state)
    except BaseException as e:
        kept = not _drop_if_empty(state)
        if interrupts.caused(e):
            if not kept:
                raise FitInterrupted("interrupted before the first checkpoint; nothing was kept") from None
            raise FitInterrupted(f"interrupted: checkpoints kept in {state}; rerun the same command "
                                 "with --resume to continue") from None
        raise
    check_scan_unchanged(scan, state)
    extra, gt = {}, None
    if scan.gt:
        try:
            extra["errors"] = result_errors(res, scan)
            gt = gt_at_fit_resolution(res, scan)
        except (KeyboardInterrupt, SystemExit):
            raise
        except Exception as e:
            print(f"warning: errors against the ground truth skipped ({type(e).__name__}: {e})",
                  file=sys.stderr)
    try:
        write_result(res, out, overwrite=overwrite, extra_summary=extra, command=command,
                     marker_info={"scan": str(Path(scan.root).resolve())}, gt=gt)
    except KeyboardInterrupt:
        raise FitInterrupted(f"interrupted while writing {out}: the fit is saved in {state}; rerun the "
                             "same command with --resume to write it") from None
    except Exception:
        print(f"note: the fit is saved in {state}; rerun the same command with --resume to write "
              "the result", file=sys.stderr)
        raise
    shutil.rmtree(state, ignore_errors=True)
    if not quiet:
        total = sum(res.seconds.values())
        print(f"wrote {out} ({total:.1f} s: " + ", ".join(f"{k} {v:.1f} s" for k, v in res.seconds.items()) + ")")
        if res.confidence is not None and res.mask.any():
            b = float((res.confidence[..., 2][res.mask] > 0.5).mean())
            line = f"k_s and α measured or inferred on {100 * b:.0f}% of the object (confidence.exr, B)"
            if res.alpha_check is not None:
                line += (f"; the frames do not support the fitted α on {100 * res.alpha_check['unsupported']:.0f}% "
                         "(a lobe of quite another width explains them as well)")
            print(line)
        if extra.get("errors"):
            from ..io.atomic import json_text
            print("errors vs ground truth: " + json_text({k: (round(v, 4) if v is not None else None)
                                                         for k, v in extra["errors"].items()}))
    return res, out


def check_scan_unchanged(scan, state: Path):
    """Refuse to write a result when the scan's files changed while it was fitted (another
    command replaced or edited the scan): the fit's frames and the scan on disk no longer agree.
    Compares the scan files' fingerprint saved in ``state`` when the fit began with the files now
    (:mod:`mi_svbrdf.io.fingerprint`); the checkpoints are left as they are."""
    from ..io import fingerprint
    from ..io.scan import ScanError, load_scan
    saved = fingerprint.load(state)
    if saved is None:
        return
    try:
        now = fingerprint.of_scan(load_scan(scan.root), {})["inputs"]
    except (OSError, ValueError):
        now = {}
    diff = fingerprint.differences({"inputs": saved.get("inputs", {})}, {"inputs": now})
    if diff:
        raise ScanError(f"{scan.json_path}: the scan changed while it was being fitted ({'; '.join(diff[:3])}); "
                        "the result is not written: fit it again with --restart")


def _drop_if_empty(state: Path) -> bool:
    """Remove a checkpoint folder that holds nothing but its fingerprint; True if removed."""
    from ..io import fingerprint
    try:
        if state.is_dir() and all(p.name == fingerprint.FILENAME for p in state.iterdir()):
            shutil.rmtree(state, ignore_errors=True)
            return True
    except OSError:
        pass
    return not state.exists()
