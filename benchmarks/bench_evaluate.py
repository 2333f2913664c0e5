"""Wall time of the Table 1 evaluation, with the shared specular start search against without it.

Each run is ``mi-svbrdf evaluate --set benchmark --quick --no-fig8 --data DATA --out OUT/<run>
--threads T --json [--objects ..]`` in a fresh ``--out`` (no cached cells), as a separate process;
the runs alternate between the default (Opt_2's search stored in ``<out>/starts`` and reused by
Classic) and ``--no-share-starts``, so that both see the same machine. It reports each run's
wall time, the per-stage seconds summed over its cells, the ratio of the two variants' mean
times, and whether their Table 1 rows are equal to the last bit (they must be). The scans in
DATA must exist (``mi-svbrdf generate --set benchmark --res 128 --out DATA`` or a previous
``evaluate``), so that generation is not timed.

    .venv/bin/python benchmarks/bench_evaluate.py --data data/synth --out /tmp/bench_eval
        [--objects 15] [--repeats 1] [--threads 2] [--full] [--json]

``--full`` drops ``--quick`` (256², 6000 + 1000: hours per object).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
sys.path.insert(0, os.path.dirname(__file__))

import common  # noqa: E402


def stage_seconds(out: Path) -> dict:
    """Per-stage fit seconds summed over the cells of an evaluation folder, and how many cells
    reused a stored search."""
    total, reused, cells = {}, 0, 0
    for f in sorted((out / "runs").rglob("*.json")):
        cell = json.loads(f.read_text())
        cells += 1
        reused += bool(cell.get("search_reused"))
        for k, v in (cell.get("fit_seconds") or {}).items():
            total[k] = round(total.get(k, 0.0) + float(v), 1)
    return {"cells": cells, "reused": reused, "stages": total}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True, help="folder of the generated benchmark scans")
    ap.add_argument("--out", required=True, help="a new folder for the runs")
    ap.add_argument("--objects", default=None, help="comma-separated object indices (default: the quick six)")
    ap.add_argument("--repeats", type=int, default=1, help="runs of each variant")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--full", action="store_true", help="the full protocol instead of --quick")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    out = Path(a.out)
    if out.exists():
        sys.exit(f"bench_evaluate: --out {out} exists; name a new folder")
    if not Path(a.data).is_dir():
        sys.exit(f"bench_evaluate: --data {a.data}: no such folder (generate the scans first)")
    exe = Path(sys.executable).with_name("mi-svbrdf")
    runs = []
    for i in range(a.repeats):
        for shared in (True, False):
            name = f"{'shared' if shared else 'unshared'}_{i}"
            cmd = [str(exe), "evaluate", "--set", "benchmark", "--no-fig8", "--data", a.data,
                   "--out", str(out / name), "--threads", str(a.threads), "--json"]
            cmd += [] if a.full else ["--quick"]
            cmd += ["--objects", a.objects] if a.objects else []
            cmd += [] if shared else ["--no-share-starts"]
            t0 = time.time()
            done = subprocess.run(cmd, capture_output=True, text=True)
            wall = time.time() - t0
            if done.returncode != 0:
                sys.exit(f"bench_evaluate: {' '.join(cmd)} failed ({done.returncode}):\n{done.stderr[-3000:]}")
            table = json.loads(done.stdout.strip().splitlines()[-1])
            runs.append({"name": name, "shared": shared, "seconds": round(wall, 1),
                         "rows": table["rows"], **stage_seconds(out / name)})
            if not a.json:
                print(f"{name}: {wall:.0f} s, {runs[-1]['reused']} of {runs[-1]['cells']} cells reused a search, "
                      f"stages {runs[-1]['stages']}", flush=True)
    mean = lambda s: sum(r["seconds"] for r in runs if r["shared"] == s) / a.repeats
    same = all(json.dumps(r["rows"], sort_keys=True) == json.dumps(runs[0]["rows"], sort_keys=True) for r in runs)
    res = {"benchmark": "bench_evaluate", "date": common.today(), "machine": common.machine(),
           "load": common.load_average(), "threads": a.threads, "objects": a.objects or "quick six",
           "protocol": "full" if a.full else "quick", "runs": runs,
           "shared_over_unshared": round(mean(True) / mean(False), 3), "rows_equal": same}
    if a.json:
        print(json.dumps(res))
    else:
        print(f"shared / unshared wall time: {res['shared_over_unshared']:.3f}; rows equal: {same}")
    if not same:
        sys.exit("bench_evaluate: the two variants' rows differ")


if __name__ == "__main__":
    main()
