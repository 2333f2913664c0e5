"""Procedural material generation speed: the fixed families and the compositional generator.

Times ``generate_material(seed, res)`` (``families``), ``generate_composed(seed, res)``
(``composed``) and ``generate_training_material(seed, res)`` (``mix``, the prior's training mix)
for seeds 1..N after one warm-up call, at each resolution of ``--res``, in one process (timing on
a loaded 2-core machine belongs here, not in a test). ``--json`` prints one JSON object;
``--write`` updates BENCHMARKS.md.

    .venv/bin/python benchmarks/bench_materials.py [--count 20] [--res 64,128,256]
        [--generators families,composed,mix] [--json] [--write]
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import load_average, machine, today, update_benchmarks_md  # noqa: E402

_CALLS = {"families": "generate_material", "composed": "generate_composed", "mix": "generate_training_material"}


def _generator(name):
    from mi_svbrdf.synth.composed import generate_composed, generate_training_material
    from mi_svbrdf.synth.materials import generate_material
    return {"families": generate_material, "composed": generate_composed,
            "mix": generate_training_material}[name]


def time_generator(name: str, res: int, count: int) -> dict:
    """Median / mean / slowest ms of ``count`` seeds (1..count) after a warm-up call."""
    gen = _generator(name)
    gen(0, res)
    times = []
    for s in range(1, count + 1):
        t = time.perf_counter()
        gen(s, res)
        times.append(time.perf_counter() - t)
    times.sort()
    return {"generator": name, "res": res, "count": count, "median_ms": 1000 * times[len(times) // 2],
            "mean_ms": 1000 * sum(times) / len(times), "max_ms": 1000 * times[-1]}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--count", type=int, default=20)
    ap.add_argument("--res", default="64,128,256", help="comma-separated resolutions")
    ap.add_argument("--generators", default="families,composed,mix", help="comma-separated: " + ", ".join(_CALLS))
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--write", action="store_true")
    a = ap.parse_args(argv)
    res = [int(r) for r in a.res.split(",")]
    gens = a.generators.split(",")
    for g in gens:
        if g not in _CALLS:
            ap.error(f"--generators: unknown generator {g!r} (have: {', '.join(_CALLS)})")
    rows = [time_generator(g, r, a.count) for g in gens for r in res]
    out = {"rows": rows, "date": today(), "machine": machine(), "load_average": load_average()}
    if a.write:
        table = "\n".join(f"| `{_CALLS[r['generator']]}(seed, {r['res']})` | {r['res']}² | {r['median_ms']:.1f} ms "
                          f"| {r['mean_ms']:.1f} / {r['max_ms']:.1f} ms |" for r in rows)
        body = f"""Command: `.venv/bin/python benchmarks/bench_materials.py --count {a.count} --res {a.res} \
--generators {a.generators} --write`
— {out['date']}, {out['machine']}, load average at the end {out['load_average']}.

| call | res | median of {a.count} seeds | mean / slowest |
|---|---|---|---|
{table}
"""
        update_benchmarks_md("Procedural materials (`benchmarks/bench_materials.py`)", body)
    if a.json:
        print(json.dumps(out))
    else:
        for r in rows:
            print(f"{r['generator']:9s} {r['res']:4d}²: median {r['median_ms']:.1f} ms, mean {r['mean_ms']:.1f} ms, "
                  f"max {r['max_ms']:.1f} ms over {r['count']} seeds")


if __name__ == "__main__":
    main()
