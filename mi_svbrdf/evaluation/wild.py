"""``evaluate --set wild``: the maps on the out-of-distribution set of :mod:`mi_svbrdf.synth.wild`.

Each object is fitted with the lights unknown, as a user fits a capture (Opt_2 of Table 1), in
two cells: ``Opt_2`` (the default fit) and ``Opt_2_plain`` (the same fit with the specular start
search off), so that every search decision is judged on data it was not developed on.

Every cell is stored as ``runs/<object>/<cell>.json`` as soon as it finishes, with the content
key it was made under: the object's definition, the fit settings and a digest of the package's
code and weights. A rerun reuses a cell only when its key matches, so results made by other code
or settings are recomputed, never mixed in, and the key does not depend on where the data lies.
"""
from __future__ import annotations

import hashlib
import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

#: The cells of a wild evaluation.
WILD_CELLS = ("Opt_2", "Opt_2_plain")
#: The columns of the wild table (the Table 1 columns of :func:`.errors.result_errors`, then
#: ``conf_unobs`` and ``conf_gap``: how honest ``confidence.exr`` is, :func:`.errors.confidence_honesty`).
COLUMNS = ("diff", "spe", "rou", "rou_corr", "nrm", "render", "relight_wide", "light", "conf_unobs", "conf_gap")


@dataclass
class WildEvalConfig:
    """Settings of :func:`run_wild`."""

    data: str = "data/wild"
    """Folder of the wild object folders (missing ones are generated)."""
    out: str = "eval_wild"
    """Output folder: wild.md, wild.json and the runs/ cells."""
    res: int = 128
    """Resolution of the generated scans and of the fits."""
    iters: tuple = (1000, 1000)
    """Latent and refinement iterations (the quick protocol's)."""
    init: str = "image"
    """Initializer (as the benchmark: from I_col alone)."""
    objects: tuple | None = None
    """Indices into :data:`mi_svbrdf.synth.wild.WILD` (None: all)."""
    cells: tuple = WILD_CELLS
    """Cells to run (names from :data:`WILD_CELLS`)."""
    progress: bool = True
    """Show progress bars."""

    def __post_init__(self):
        from ..synth.wild import WILD
        bad = [c for c in self.cells if c not in WILD_CELLS]
        if bad:
            raise ValueError(f"WildEvalConfig.cells: unknown {bad} (known: {WILD_CELLS})")
        if self.objects is not None:
            wrong = [i for i in self.objects if not 0 <= int(i) < len(WILD)]
            if wrong:
                raise ValueError(f"WildEvalConfig.objects: the wild set has objects 0..{len(WILD) - 1}, got {wrong[0]}")
        if len(self.iters) != 2 or min(self.iters) < 0:
            raise ValueError(f"WildEvalConfig.iters: expected two counts >= 0, got {self.iters}")


def fit_config(cfg: WildEvalConfig, cell: str):
    """The :class:`~mi_svbrdf.fit.pipeline.FitConfig` of a cell (with the α check, as ``fit``
    runs it: it changes no map, and its B is what ``conf_unobs`` and ``conf_gap`` score)."""
    from ..fit.latent import LatentConfig
    from ..fit.pipeline import FitConfig
    from ..fit.refine import RefineConfig
    from ..fit.specular_search import SpecularSearchConfig
    extra = {"specular_search": SpecularSearchConfig(iterations=0)} if cell == "Opt_2_plain" else {}
    return FitConfig(init=cfg.init, latent=LatentConfig(iterations=int(cfg.iters[0])),
                     refine=RefineConfig(iterations=int(cfg.iters[1])), **extra)


def ensure_wild(cfg: WildEvalConfig, executor=None, variant: str | None = None, threads: int = 0) -> list:
    """The chosen objects' ``(spec, folder)``, generating the missing ones (each atomically; as
    units of ``executor`` when one is given, see
    :func:`mi_svbrdf.synth.wild.generate_wild_objects`)."""
    from ..synth.wild import WILD, generate_wild_objects
    chosen = list(range(len(WILD))) if cfg.objects is None else [int(i) for i in cfg.objects]
    folders = generate_wild_objects(cfg.data, cfg.res, chosen, executor, variant, threads, cfg.progress)
    return [(WILD[i], f) for i, f in zip(chosen, folders)]


def cell_key(spec, cfg: WildEvalConfig, fc, digest: str) -> str:
    """The content key of a cell: the object's definition, the resolution, the fit settings and
    the code digest (never a path)."""
    return hashlib.sha1(json.dumps({"object": asdict(spec), "res": cfg.res, "fit": fc.to_dict(),
                                    "code": digest}, sort_keys=True, default=str).encode()).hexdigest()[:16]


def compute_cell(folder: str, fc, key: str, digest: str, progress: bool = False) -> dict:
    """Fit one wild cell (the scan ``folder/uniform25`` with ``fc``) and score it; returns the
    record stored as ``runs/<object>/<cell>.json`` (a unit of work of :func:`run_wild`)."""
    from ..fit.pipeline import fit_scan
    from ..io.atomic import json_safe
    from ..io.scan import load_scan
    from ..synth.generate import UNIFORM
    from .errors import result_errors
    scan = load_scan(Path(folder) / UNIFORM)
    t = time.time()
    res = fit_scan(scan, fc, progress=progress)
    return json_safe({"key": key, "code": digest, "row": result_errors(res, scan, honesty=True),
                      "seconds": round(time.time() - t, 1), "specular_search": res.specular_search})


def run_wild(cfg: WildEvalConfig, executor=None, variant: str | None = None, threads: int = 0) -> dict:
    """Fit every chosen object in every cell (reusing stored cells of the same key); returns
    ``{"rows": {cell: {object: metrics}}, "means": {cell: metrics}, ...}`` and writes
    ``wild.md`` and ``wild.json`` into ``cfg.out``.

    Every missing object and every cell to fit is a unit of ``executor`` (default: in-process,
    one after another; a local :class:`~mi_svbrdf.cluster.executor.ProcessExecutor` runs them
    side by side), run with ``variant`` and ``threads``, and each cell is written as it arrives.
    A fit is the same at any thread count, so every executor gives the same cells. Cells that
    failed are raised after the others are written."""
    from ..cluster.executor import InProcessExecutor, Task, UnitsFailed
    from ..cluster.worker import run_unit
    from ..io.atomic import write_json, write_text
    from ..provenance import code_digest
    executor = executor or InProcessExecutor()
    if executor.ships_files:
        raise ValueError("run_wild: the executor must see this machine's files (no Ray)")
    out = Path(cfg.out)
    (out / "runs").mkdir(parents=True, exist_ok=True)
    digest = code_digest()
    rows = {c: {} for c in cfg.cells}
    extra = {c: {} for c in cfg.cells}
    tasks, where, stored = [], {}, {}
    for spec, folder in ensure_wild(cfg, executor, variant, threads):
        for cell in cfg.cells:
            fc = fit_config(cfg, cell)
            key = cell_key(spec, cfg, fc, digest)
            path = out / "runs" / spec.name / f"{cell}.json"
            old = json.loads(path.read_text()) if path.is_file() else None
            if old is not None and old.get("key") == key:
                stored[spec.name, cell] = old
                continue
            name = f"{spec.name}/{cell}"
            where[name] = (spec.name, cell, path)
            tasks.append(Task(name, run_unit, (compute_cell, variant, threads, str(folder), fc, key, digest),
                              num_cpus=max(threads, 1)))

    def store(task, outcome):
        if not outcome.ok:
            return
        name, cell, path = where[task.key]
        path.parent.mkdir(parents=True, exist_ok=True)
        write_json(path, outcome.value)
        stored[name, cell] = outcome.value
        if cfg.progress:
            from tqdm import tqdm
            r, took = outcome.value["row"], outcome.value["seconds"]
            tqdm.write(f"{task.key:40s} " + " ".join(f"{k} {_fmt(r.get(k), 2 if k == 'nrm' else 4)}"
                                                     for k in COLUMNS) + f"  ({took:.0f} s)")
    outs = executor.run(tasks, on_done=store, progress=cfg.progress, desc="evaluate wild", keep_values=False)
    failed = {o.key: o.error for o in outs if not o.ok}
    if failed:
        raise UnitsFailed("wild cells", failed, len(tasks))
    from ..synth.wild import WILD
    order = {s.name: i for i, s in enumerate(WILD)}
    for (name, cell), record in sorted(stored.items(), key=lambda kv: (order[kv[0][0]], cfg.cells.index(kv[0][1]))):
        rows[cell][name] = record["row"]
        extra[cell][name] = {"seconds": record["seconds"],
                             "held_back": (record.get("specular_search") or {}).get("held_back")}
    means = {c: {k: _mean([r[k] for r in rows[c].values()]) for k in COLUMNS} for c in cfg.cells}
    result = {"rows": rows, "means": means, "cells": extra, "code": digest, "res": cfg.res,
              "iters": list(cfg.iters), "init": cfg.init}
    write_json(out / "wild.json", result)
    write_text(out / "wild.md", wild_markdown(result))
    return result


def _mean(values):
    v = [x for x in values if x is not None]
    return float(np.mean(v)) if v else None


def _fmt(v, nd=4):
    return "–" if v is None else f"{v:.{nd}f}"


def wild_markdown(result: dict) -> str:
    """The wild table: one block per cell, a row per object and the mean."""
    lines = []
    for cell, rows in result["rows"].items():
        lines += [f"**{cell}**", "", "| object | " + " | ".join(COLUMNS) + " |",
                  "|---" * (len(COLUMNS) + 1) + "|"]
        for name, r in rows.items():
            lines.append(f"| {name} | " + " | ".join(_fmt(r[k], 2 if k == "nrm" else 4) for k in COLUMNS) + " |")
        m = result["means"][cell]
        lines += ["| **mean** | " + " | ".join(_fmt(m[k], 2 if k == "nrm" else 4) for k in COLUMNS) + " |", ""]
    return "\n".join(lines) + "\n"
