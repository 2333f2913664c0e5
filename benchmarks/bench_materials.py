"""Procedural material generation speed (``mi_svbrdf.synth.materials.generate_material``).

Times ``generate_material(seed, 64)`` for seeds 1..N after one warm-up call (the measurement
that used to be a wall-clock assertion in tests/test_20_materials.py; timing on a loaded
2-core machine belongs here, not in a test). ``--json`` prints one JSON object; ``--write``
updates BENCHMARKS.md.

    .venv/bin/python benchmarks/bench_materials.py [--count 20] [--res 64] [--json] [--write]
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import load_average, machine, today, update_benchmarks_md  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--count", type=int, default=20)
    ap.add_argument("--res", type=int, default=64)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--write", action="store_true")
    a = ap.parse_args(argv)
    from mi_svbrdf.synth.materials import generate_material
    generate_material(0, a.res)                      # warm-up (imports, caches)
    times = []
    for s in range(1, a.count + 1):
        t = time.perf_counter()
        generate_material(s, a.res)
        times.append(time.perf_counter() - t)
    times.sort()
    out = {"res": a.res, "count": a.count, "median_ms": 1000 * times[len(times) // 2],
           "max_ms": 1000 * times[-1], "mean_ms": 1000 * sum(times) / len(times),
           "date": today(), "machine": machine(), "load_average": load_average()}
    if a.write:
        body = f"""Command: `.venv/bin/python benchmarks/bench_materials.py --count {a.count} --res {a.res} --write`
— {out['date']}, {out['machine']}, load average at the end {out['load_average']}.

| measure | value |
|---|---|
| `generate_material(seed, {a.res})`, median of {a.count} seeds | {out['median_ms']:.1f} ms |
| mean / slowest | {out['mean_ms']:.1f} / {out['max_ms']:.1f} ms |
"""
        update_benchmarks_md("Procedural materials (`benchmarks/bench_materials.py`)", body)
    print(json.dumps(out) if a.json else
          f"generate_material at {a.res}²: median {out['median_ms']:.1f} ms, mean {out['mean_ms']:.1f} ms, "
          f"max {out['max_ms']:.1f} ms over {a.count} seeds")


if __name__ == "__main__":
    main()
