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
#: The columns of the wild table.
COLUMNS = ("diff", "spe", "rou", "rou_corr", "nrm", "render", "relight_wide", "light")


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
    """The :class:`~mi_svbrdf.fit.pipeline.FitConfig` of a cell."""
    from ..fit.latent import LatentConfig
    from ..fit.pipeline import FitConfig
    from ..fit.refine import RefineConfig
    from ..fit.specular_search import SpecularSearchConfig
    extra = {"specular_search": SpecularSearchConfig(iterations=0)} if cell == "Opt_2_plain" else {}
    return FitConfig(init=cfg.init, latent=LatentConfig(iterations=int(cfg.iters[0])),
                     refine=RefineConfig(iterations=int(cfg.iters[1])), **extra)


def ensure_wild(cfg: WildEvalConfig) -> list:
    """The chosen objects' folders, generating the missing ones (each atomically)."""
    from ..io import guard
    from ..synth.wild import WILD, generate_wild_object
    from ..synth.generate import UNIFORM, check_set_folder
    out = Path(cfg.data)
    check_set_folder(out, {"set": "wild", "res": int(cfg.res)}, [out / spec.name for spec in WILD],
                     scans=(UNIFORM,))
    out.mkdir(parents=True, exist_ok=True)
    if not (out / guard.MARKER).is_file():
        guard.write_marker(out, "generate", {"set": "wild", "res": int(cfg.res)})
    chosen = WILD if cfg.objects is None else [WILD[int(i)] for i in cfg.objects]
    folders = []
    for spec in chosen:
        folder = out / spec.name
        if not folder.exists():
            print(f"generating {folder}", flush=True)
            generate_wild_object(spec, folder, cfg.res)
        folders.append((spec, folder))
    return folders


def run_wild(cfg: WildEvalConfig) -> dict:
    """Fit every chosen object in every cell (reusing stored cells of the same key); returns
    ``{"rows": {cell: {object: metrics}}, "means": {cell: metrics}, ...}`` and writes
    ``wild.md`` and ``wild.json`` into ``cfg.out``."""
    from ..fit.pipeline import fit_scan
    from ..io.atomic import json_safe, write_json, write_text
    from ..io.scan import load_scan
    from .errors import result_errors
    from ..synth.generate import UNIFORM
    out = Path(cfg.out)
    (out / "runs").mkdir(parents=True, exist_ok=True)
    from ..provenance import code_digest
    digest = code_digest()
    rows = {c: {} for c in cfg.cells}
    extra = {c: {} for c in cfg.cells}
    for spec, folder in ensure_wild(cfg):
        for cell in cfg.cells:
            fc = fit_config(cfg, cell)
            key = hashlib.sha1(json.dumps({"object": asdict(spec), "res": cfg.res, "fit": fc.to_dict(),
                                           "code": digest}, sort_keys=True, default=str).encode()).hexdigest()[:16]
            path = out / "runs" / spec.name / f"{cell}.json"
            stored = json.loads(path.read_text()) if path.is_file() else None
            if stored is None or stored.get("key") != key:
                if cfg.progress:
                    print(f"fitting {spec.name} [{cell}]", flush=True)
                scan = load_scan(folder / UNIFORM)
                t = time.time()
                res = fit_scan(scan, fc, progress=cfg.progress)
                stored = json_safe({"key": key, "code": digest, "row": result_errors(res, scan),
                                    "seconds": round(time.time() - t, 1), "specular_search": res.specular_search})
                path.parent.mkdir(parents=True, exist_ok=True)
                write_json(path, stored)
            rows[cell][spec.name] = stored["row"]
            extra[cell][spec.name] = {"seconds": stored["seconds"],
                                      "held_back": (stored.get("specular_search") or {}).get("held_back")}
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
