"""Repeatability check: the same fit, run as separate processes (3 runs at 2 threads and 1 run
at 1 thread by default), compared byte for byte in every map, ``lights.json`` and the errors.

Each run is ``mi-svbrdf demo --out DIR/run_<i> --threads T --iters L,R`` (the bundled demo scan,
lights unknown: every stage, the light search and the specular search included). ``--json``
prints one object; ``--write`` updates BENCHMARKS.md.

    .venv/bin/python benchmarks/bench_repeat.py --out /tmp/repeat [--iters 1500,300]
        [--threads 2,2,2,1] [--json] [--write]
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
sys.path.insert(0, os.path.dirname(__file__))

import common  # noqa: E402

#: The files of a result that must repeat exactly.
COMPARED = ("diffuse.exr", "specular.exr", "roughness.exr", "detail_normal.exr", "base_normal.exr",
            "normal.exr", "confidence.exr", "lights.json")


def digests(result: Path) -> dict:
    """md5 of every :data:`COMPARED` file of a result folder."""
    return {f: hashlib.md5((result / f).read_bytes()).hexdigest() for f in COMPARED}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, help="a new folder for the runs")
    ap.add_argument("--iters", default=None, help="latent,refine iterations (default: the demo's)")
    ap.add_argument("--threads", default="2,2,2,1", help="thread count of each run")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--write", action="store_true")
    a = ap.parse_args(argv)
    out = Path(a.out)
    if out.exists():
        sys.exit(f"bench_repeat: --out {out} exists; name a new folder")
    threads = [int(t) for t in a.threads.split(",")]
    exe = Path(sys.executable).with_name("mi-svbrdf")
    runs = []
    for i, t in enumerate(threads):
        cmd = [str(exe), "demo", "--out", str(out / f"run_{i}"), "--threads", str(t)]
        if a.iters:
            cmd += ["--iters", a.iters]
        t0 = time.time()
        done = subprocess.run(cmd, capture_output=True, text=True)
        if done.returncode != 0:
            sys.exit(f"bench_repeat: run {i} failed ({done.returncode}):\n{done.stderr[-2000:]}")
        errors = next((json.loads(line.split(":", 1)[1]) for line in done.stdout.splitlines()
                       if line.startswith("errors vs ground truth:")), None)
        runs.append({"threads": t, "seconds": round(time.time() - t0, 1), "errors": errors,
                     "digests": digests(out / f"run_{i}" / "result")})
    ref = runs[0]["digests"]
    differ = sorted({f for r in runs[1:] for f in COMPARED if r["digests"][f] != ref[f]})
    rec = {"identical": not differ, "differing_files": differ, "threads": threads, "iters": a.iters or "demo default",
           "runs": [{k: v for k, v in r.items() if k != "digests"} for r in runs],
           "machine": common.machine(), "load_average": common.load_average(), "date": common.today()}
    if a.json:
        print(json.dumps(rec))
    else:
        print(f"{len(runs)} runs at threads {threads}: " +
              ("byte-identical" if not differ else f"differ in {', '.join(differ)}"))
        for r in rec["runs"]:
            print(f"  threads {r['threads']}: {r['seconds']} s, errors {r['errors']}")
    if a.write:
        cmd = f".venv/bin/python benchmarks/bench_repeat.py --out DIR --threads {a.threads}" + \
            (f" --iters {a.iters}" if a.iters else "")
        body = (f"`{cmd}` ({rec['date']}, {rec['machine']}, load {rec['load_average']}): "
                f"{len(runs)} `mi-svbrdf demo` runs, threads {threads}: " +
                ("**byte-identical** in every map, `confidence.exr` and `lights.json`." if not differ
                 else f"**differ** in {', '.join(differ)}.") +
                "\n\n| run | threads | s | errors |\n|---|---|---|---|\n" +
                "\n".join(f"| {i} | {r['threads']} | {r['seconds']} | {json.dumps(r['errors'])} |"
                          for i, r in enumerate(rec["runs"])))
        common.update_benchmarks_md("Repeatability (`bench_repeat`)", body)
    return 0 if not differ else 1


if __name__ == "__main__":
    sys.exit(main())
