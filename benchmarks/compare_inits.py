"""Opt_3 (25 k-means key frames of the dense scan, unknown lights) started from each
initializer, quick-protocol settings (issue 7: ``learned`` must be no worse than ``image``).

    .venv/bin/python benchmarks/compare_inits.py [--objects 7,11,15] [--inits learned,image]

Fits are cached under ``eval/quick_inits/runs`` (as ``mi-svbrdf evaluate`` does); the means go to
``eval/quick_inits/opt3_by_init.json`` and are printed as JSON on the last line.
"""
from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

import sys

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
sys.path.insert(0, os.path.dirname(__file__))

import common  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--objects", default="7,11,15")
    ap.add_argument("--inits", default="learned,image")
    ap.add_argument("--data", default="data/synth")
    ap.add_argument("--out", default="eval/quick_inits")
    a = ap.parse_args(argv)
    common.setup(2, torch_threads=False)
    from mi_svbrdf.evaluation.table1 import EvalConfig, mean_rows, ensure_objects, run_one
    objs = tuple(int(x) for x in a.objects.split(","))
    out = {}
    for init in a.inits.split(","):
        cfg = EvalConfig.quick(init=init, out=a.out, data=a.data, objects=objs, progress=False)
        rows = []
        for folder in ensure_objects(cfg):
            r = run_one(folder / "dense400", cfg, "Opt_3", k=cfg.k)
            rows.append(r["row"])
            print(init, folder.name, {k: (round(v, 4) if v is not None else None) for k, v in r["row"].items()},
                  flush=True)
        out[init] = mean_rows(rows)
    Path(a.out).mkdir(parents=True, exist_ok=True)
    Path(a.out, "opt3_by_init.json").write_text(json.dumps(out, indent=1))
    print(json.dumps(out))


if __name__ == "__main__":
    main()
