"""``fit-batch``: fit many scans, one unit of work per scan, in-process or on Ray.

:func:`fit_unit` is the unit: a pure function of a scan and a :class:`~mi_svbrdf.fit.pipeline.FitConfig`
that returns the result folder's contents (``{relative path: bytes}``, written by the usual
:func:`~mi_svbrdf.io.result.write_result` into a scratch folder of the worker). :func:`fit_batch`
is the driver: it checks every input and output first (the output guard of
:mod:`mi_svbrdf.io.guard`), skips results already written from the same scan files with the same
settings (the fingerprint of :mod:`mi_svbrdf.io.fingerprint` that ``fit --resume`` checks, kept
in each result as ``fingerprint.json``), runs the rest through an executor and writes each result
atomically as it arrives; a scan that fails is listed in ``batch.json`` with its error and does
not stop the others.
"""
from __future__ import annotations

import functools
import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

from ..io.atomic import json_text
from .executor import Executor, InProcessExecutor, Shared, Task
from .folders import WRITTEN, Finish, local_scan, pack_scan, scratch_folder, write_folder, write_in_worker
from .worker import run_unit

#: Name of the batch report written into the output folder.
REPORT = "batch.json"


def settings_of(config) -> dict:
    """The settings of a fit as JSON (``batch.json``)."""
    return json.loads(json.dumps(config.to_dict(), default=str))


def result_state(folder, fp: dict) -> tuple:
    """``(state, differences)`` of a result folder against the fingerprint ``fp`` of the fit
    asked for (:func:`mi_svbrdf.io.fingerprint.of_scan`): ``"missing"``; ``"done"`` (written by
    this tool from the same scan files with the same settings); ``"different"`` (another fit, or
    no fingerprint: ``differences`` says what)."""
    from ..io import fingerprint, guard
    folder = Path(folder)
    if not folder.exists():
        return "missing", []
    saved = fingerprint.load(folder) if guard.is_tool_output(folder) else None
    if saved is None:
        return "different", ["no fingerprint.json (not a fit-batch result)"]
    diff = fingerprint.differences(saved, fp)
    return ("different", diff) if diff else ("done", [])


def fit_unit(scan, config) -> dict:
    """Fit one scan (a folder path, or a :func:`~mi_svbrdf.cluster.folders.pack_scan` value) and
    return its result folder as ``{relative path: bytes}``. Needs an active variant (see
    :func:`~mi_svbrdf.cluster.worker.run_unit`)."""
    from ..evaluation.errors import result_errors
    from ..fit.pipeline import fit_scan
    from ..io.result import write_result
    from ..io.scan import load_scan
    from .folders import pack_folder
    with local_scan(scan) as scan_dir:
        s = load_scan(scan_dir)
        res = fit_scan(s, config, progress=False)
        extra = {"errors": result_errors(res, s)} if s.gt else {}
        with scratch_folder() as tmp:
            write_result(res, tmp / "result", extra_summary=extra)
            return pack_folder(tmp / "result")


def result_names(scans, out=None) -> list:
    """One result folder name per scan: the scan folder's name, prefixed by its parent's when
    two scans share a name (``00_composed_uniform25``) or when ``out`` already holds a result of
    another scan under that name. A scan that ``out`` already holds a result of keeps that
    result's name, whatever other scans the run has (``batch.json`` stays about the same
    folders)."""
    dirs = [(Path(s).parent if Path(s).name == "scan.json" else Path(s)).resolve() for s in scans]
    held = _results_by_scan(out) if out is not None else {}
    taken = {name: scan for scan, name in held.items()}
    short = [d.name for d in dirs]
    long = [f"{d.parent.name}_{d.name}" for d in dirs]
    clash = len(set(short)) < len(short)
    names = []
    for d, s, l in zip(dirs, short, long):
        if str(d) in held:
            names.append(held[str(d)])
            continue
        n = l if clash else s
        if taken.get(n, str(d)) != str(d):      # that folder is another scan's result
            n = l
        names.append(n)
    if len(set(names)) < len(names):
        dup = sorted({n for n in names if names.count(n) > 1})
        raise ValueError(f"fit-batch: two scans would write the same result folder ({', '.join(dup)}); "
                         "fit them into different --out folders")
    return names


def _results_by_scan(out) -> dict:
    """``{resolved scan folder: result name}`` of the fit-batch results already in ``out``
    (their markers name the scan)."""
    from ..io import guard
    found = {}
    out = Path(out)
    if not out.is_dir():
        return found
    for d in sorted(out.iterdir()):
        if not d.is_dir() or d.is_symlink() or d.name.startswith("."):
            continue
        info = (guard.read_marker(d) or {}).get("info")
        scan = info.get("scan") if isinstance(info, dict) else None
        if isinstance(scan, str):
            found.setdefault(scan, d.name)
    return found


@dataclass
class BatchReport:
    """What a :func:`fit_batch` run did, one row per scan (also written as ``batch.json``)."""

    rows: list = field(default_factory=list)
    """``{"scan", "result", "status" (fitted | skipped | failed), "seconds", "error"}``."""
    seconds: float = 0.0
    """Wall time of the run."""

    def count(self, status: str) -> int:
        return sum(r["status"] == status for r in self.rows)

    def table(self) -> str:
        """Plain-text table of the rows (failures with their error)."""
        w = max([len(Path(r["result"]).name) for r in self.rows] + [6])
        lines = [f"{'result':{w}s}  {'status':8s} {'seconds':>8s}  error"]
        for r in self.rows:
            sec = f"{r['seconds']:8.1f}" if r["seconds"] is not None else f"{'-':>8s}"
            note = r["error"] or ""
            if r.get("retries"):              # a node or worker died: the unit ran again
                note = f"retried {r['retries']}x after a dead worker" + (f"; {note}" if note else "")
            lines.append(f"{Path(r['result']).name:{w}s}  {r['status']:8s} {sec}  {note}")
        return "\n".join(lines)


def fit_batch(scans, out, config, executor: Executor | None = None, variant: str = "llvm_ad_rgb",
              threads: int = 1, overwrite: bool = False, progress: bool = True,
              unit=fit_unit) -> BatchReport:
    """Fit every scan of ``scans`` into ``out/<name>/`` (see :func:`result_names`).

    Args:
        scans: scan folders (or ``scan.json`` files); all are validated before any fit starts,
            each with every check its fit makes first (:func:`mi_svbrdf.fit.pipeline.preflight`:
            a bad scan is refused at once, naming the scan and the file, not as a failed unit).
        out: output folder; a result already there with the same settings is skipped, one with
            other settings is an error unless ``overwrite``.
        config: the :class:`~mi_svbrdf.fit.pipeline.FitConfig` of every fit.
        executor: where units run (default: in-process).
        variant, threads: Mitsuba variant and Dr.Jit/torch threads of each unit (a Ray task asks
            for ``threads`` CPUs, and one GPU with a ``cuda`` variant).
        overwrite: replace results written with other settings.
        unit: the unit function (tests wrap it to inject faults).
    """
    from ..io.scan import check_resolution, scan_inputs
    from ..io import fingerprint, guard
    from ..io.scan import load_scan
    t0 = time.time()
    executor = executor or InProcessExecutor()
    if not scans:
        raise ValueError("fit-batch: give at least one scan")
    if threads < 1:
        raise ValueError(f"threads must be >= 1, got {threads}")
    loaded = [load_scan(s) for s in scans]            # every input checked before any work
    for scan in loaded:
        check_resolution(scan, config.resolution)
    from ..fit.pipeline import preflight
    from ..io.scan import ScanError
    for s, scan in zip(scans, loaded):
        try:
            preflight(scan, config)
        except ScanError as e:
            msg = str(e)
            raise ScanError(msg if str(Path(scan.root)) in msg else f"{s}: {msg}") from None
    result_names(scans)                               # two scans of one name: refused before the guard
    inputs = [p for scan in loaded for p in scan_inputs(scan)]
    out = guard.check_output(out, inputs=inputs, command="fit-batch", into=True, nest=False)
    names = result_names(scans, out)
    earlier = _earlier_rows(out / REPORT)
    others = _other_results(out / REPORT, {str(out / n) for n in names})
    rows, tasks, fps = [], [], {}
    for scan, s, name in zip(loaded, scans, names):
        dest = out / name
        fps[name] = fp = fingerprint.of_scan(scan, settings=config.to_dict())
        state, diff = result_state(dest, fp)
        if state == "different":
            info = (guard.read_marker(dest) or {}).get("info")
            other = info.get("scan") if isinstance(info, dict) else None
            if isinstance(other, str) and other != str(Path(scan.root).resolve()):
                diff = [f"it is the result of another scan, {other}"]
            if not overwrite:
                raise FileExistsError(f"{dest}: a result of another fit ({'; '.join(diff[:4])}); pass "
                                      "--overwrite to replace it, or choose another --out")
            guard.check_output(dest, inputs=inputs, overwrite=True, command="fit-batch")
        rows.append({"scan": str(s), "result": str(dest), "status": "skipped" if state == "done" else "pending",
                     "seconds": None, "error": None, "retries": 0})
        if str(dest) in earlier:          # a rerun keeps what the earlier runs of this unit did
            rows[-1]["earlier"] = earlier[str(dest)]
        if state != "done":
            if executor.ships_files:      # the scan travels to the worker, the result back
                fn, arg = unit, Shared(lambda p=scan.root: pack_scan(p))
            else:                         # shared file system: read and write in the worker
                finish = Finish("fit-batch", {"scan": str(Path(scan.root).resolve())}, fp)
                fn, arg = functools.partial(write_in_worker, unit, str(dest), finish, True), str(scan.root)
            tasks.append(Task(name, run_unit, (fn, variant, threads, arg, config),
                              num_cpus=threads, num_gpus=1 if variant.startswith("cuda") else 0))
    guard.make_dir(out)
    if not (out / guard.MARKER).is_file():
        guard.write_marker(out, "fit-batch")
    for name in names:                                # leftovers of an interrupted write
        guard.clean_leftovers(out / name)
    by_name = {Path(r["result"]).name: r for r in rows}

    def store(task, outcome):
        row = by_name[task.key]
        row["seconds"] = round(outcome.seconds, 3)
        row["retries"] = int(getattr(outcome, "retries", 0))
        if outcome.ok:
            if WRITTEN not in outcome.value:
                scan_dir = str(Path(by_name[task.key]["scan"]).resolve())
                write_folder(outcome.value, out / task.key, overwrite=True,
                             finish=Finish("fit-batch", {"scan": scan_dir}, fps[task.key]))
            row["status"] = "fitted"
        else:
            row["status"], row["error"] = "failed", outcome.error

    report = BatchReport(rows)
    try:
        executor.run(tasks, on_done=store, progress=progress, desc="fit-batch", keep_values=False)
    finally:
        for r in rows:
            if r["status"] == "pending":
                r["status"] = "not run"
        report.seconds = time.time() - t0
        _write_report(out / REPORT, report, config, others)
    return report


def _other_results(path: Path, results: set) -> list:
    """The rows of an existing ``batch.json`` (its ``rows`` and ``other_results``) for results
    this run does not touch and that are still there: a run with fewer or other scans keeps them
    on record instead of dropping them."""
    try:
        d = json.loads(path.read_text())
        rows = [*d.get("rows", []), *d.get("other_results", [])]
    except (OSError, ValueError, AttributeError, TypeError):
        return []
    return [r for r in rows if isinstance(r, dict) and "result" in r and str(r["result"]) not in results
            and Path(str(r["result"])).is_dir()]


def _earlier_rows(path: Path) -> dict:
    """``{result: [earlier runs' rows]}`` of an existing ``batch.json`` (``{}`` when there is none
    or it is unreadable): a rerun appends to them instead of losing the first run's timings."""
    try:
        rows = json.loads(path.read_text()).get("rows", [])
    except (OSError, ValueError, AttributeError):
        return {}
    out = {}
    for r in rows if isinstance(rows, list) else []:
        if not isinstance(r, dict) or "result" not in r:
            continue
        runs = list(r.get("earlier", []))
        if r.get("status") not in ("skipped", "pending"):
            runs.append({k: r.get(k) for k in ("status", "seconds", "error", "retries")})
        out[str(r["result"])] = runs
    return out


def _write_report(path: Path, report: BatchReport, config, others=()):
    tmp = path.with_name(f".{path.name}.{os.getpid()}")
    d = {"rows": report.rows, "seconds": round(report.seconds, 3), "config": settings_of(config)}
    if others:
        d["other_results"] = list(others)        # earlier runs' results that this run did not touch
    tmp.write_text(json_text(d, indent=1))
    os.replace(tmp, path)
