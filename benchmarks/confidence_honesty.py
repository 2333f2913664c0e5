"""How honest ``confidence.exr``'s B is about where α was measured, on the wild set: per object,
``conf_unobs`` (the share of the pixels whose true lobe no light covers that B calls measured or
inferred; lower is more honest) and ``conf_gap`` (the α RMSE where B = 0 minus where B = 1;
positive when B keeps the better pixels), with the two RMSEs, for B from lobe coverage alone
and for B with the α check (:mod:`mi_svbrdf.fit.alpha_check`).

Each object is fitted once as the wild set's Opt_2 cell, which runs the α check (it changes no
map, so both B come from the same fit): :func:`mi_svbrdf.evaluation.errors.confidence_honesty`,
as ``evaluate --set wild`` scores it. ``--json`` prints one object.

    .venv/bin/python benchmarks/confidence_honesty.py --data data/wild [--objects 0,1] [--json]
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
sys.path.insert(0, os.path.dirname(__file__))

import common  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default="data/wild")
    ap.add_argument("--objects", default=None, help="comma-separated wild indices (default: all)")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    common.setup(1)
    from mi_svbrdf.evaluation.errors import confidence_honesty
    from mi_svbrdf.evaluation.wild import WildEvalConfig, fit_config
    from mi_svbrdf.fit.confidence import measured_or_inferred
    from mi_svbrdf.fit.pipeline import fit_scan
    from mi_svbrdf.io.scan import load_scan
    from mi_svbrdf.synth.wild import WILD
    chosen = range(len(WILD)) if a.objects is None else [int(i) for i in a.objects.split(",")]
    rows = {}
    for i in chosen:
        spec = WILD[i]
        scan = load_scan(Path(a.data) / spec.name / "uniform25")
        t = time.time()
        res = fit_scan(scan, fit_config(WildEvalConfig(), "Opt_2"), progress=False)
        seconds = time.time() - t
        c = np.array(res.confidence)
        c[..., 2] = res.mask & measured_or_inferred(c[..., 0], c[..., 1])     # B from coverage alone
        rows[spec.name] = {"unsupported": res.alpha_check["unsupported"],
                           "coverage_only": confidence_honesty(replace(res, confidence=c), scan, detail=True),
                           "with_check": confidence_honesty(res, scan, detail=True),
                           "seconds": {"fit": round(seconds, 1),
                                       "alpha_check": round(res.seconds.get("alpha_check", 0.0), 1),
                                       "refine": round(res.seconds.get("refine", 0.0), 1)}}
        if not a.json:
            print(spec.name, json.dumps(rows[spec.name]), flush=True)
    if a.json:
        print(json.dumps({"rows": rows, "machine": common.machine(), "date": common.today()}))


if __name__ == "__main__":
    main()
