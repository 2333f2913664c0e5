"""Scale-out (issue 15): ``evaluate`` three ways on one machine, Ray's overhead per task, and the
driver's peak memory. ``--json`` prints one object; ``--write`` updates BENCHMARKS.md.

    .venv/bin/python benchmarks/bench_cluster.py [--data data/synth] [--objects 0,3,7,11]
        [--iters 1000,1000] [--classic-iters 1500] [--res 128] [--empty 24] [--json] [--write]

The defaults are ``evaluate --quick`` on 4 objects, Table 1 only (no Fig. 8). The three ways,
each in a fresh driver process, each writing its own evaluation folder from scratch:

* ``in_process``: the default executor, one cell after another, 2 threads per fit;
* ``local_ray``: ``--ray`` (a local Ray instance with the machine's 2 cores), 2 single-threaded
  tasks at a time;
* ``two_nodes``: a simulated 2-node cluster (``ray.cluster_utils.Cluster``, 1 CPU per node).

Ray's overhead per task is measured on empty units in the Ray ways: each empty task receives a
packed scan (the ``uniform25`` scan of the first object, through the object store, as a real cell
does) and returns as many bytes as a cell's result; the overhead is the time a slot is held per
task, ``wall x slots / tasks``. Driver peak memory is the ``ru_maxrss`` of each driver process
(in-process, the driver also runs the fits).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
sys.path.insert(0, os.path.dirname(__file__))

import common  # noqa: E402

WAYS = ("in_process", "local_ray", "two_nodes")
OBJECT_STORE = 512 * 1024 ** 2


def empty_unit(scan, nbytes):
    """An empty unit: touches its (shipped) input, returns ``nbytes`` of output."""
    size = int(scan["files"]["blob"].nbytes) if isinstance(scan, dict) else 0
    return {"result.bin": bytes(int(nbytes)), "input_bytes": size}


def empty_overhead(ex, scan_dir, n: int, nbytes: int) -> dict:
    from mi_svbrdf.cluster.executor import Shared, Task
    from mi_svbrdf.cluster.folders import pack_scan
    shared = Shared(lambda: pack_scan(scan_dir))
    tasks = [Task(f"empty{i}", empty_unit, (shared, nbytes)) for i in range(n)]
    slots = ex.capacity(tasks[0])
    ex.run(tasks[:slots], progress=False)                       # workers started, input stored
    t = time.perf_counter()
    outs = ex.run(tasks, progress=False)
    wall = time.perf_counter() - t
    assert all(o.ok for o in outs), [o.error for o in outs if not o.ok]
    return {"tasks": n, "slots": slots, "wall_s": wall, "overhead_per_task_s": wall * slots / n,
            "input_bytes": outs[0].value["input_bytes"], "output_bytes": nbytes}


def child(a) -> dict:
    """One way, in this (fresh) process."""
    import resource
    from mi_svbrdf.fit.run import parse_iters
    from mi_svbrdf.cluster.executor import InProcessExecutor, RayExecutor
    from mi_svbrdf.evaluation.table1 import EvalConfig, run_evaluation
    common.setup(2, torch_threads=a.child == "in_process")   # a Ray driver needs no torch
    iters = parse_iters(a.iters)
    objects = tuple(int(x) for x in a.objects.split(","))
    cfg = EvalConfig(data=a.data, out=a.child_out, objects=objects, res=a.res, iters=iters,
                     classic_iters=a.classic_iters, init=a.init, fig8=False, progress=False)
    cluster = None
    env = {"OMP_WAIT_POLICY": "PASSIVE"}
    if a.child == "in_process":
        ex, threads = InProcessExecutor(), 2
    elif a.child == "local_ray":
        ex, threads = RayExecutor(None, num_cpus=2, object_store_memory=OBJECT_STORE, env=env), 1
    else:
        import ray
        from ray.cluster_utils import Cluster
        cluster = Cluster(initialize_head=True,
                          head_node_args={"num_cpus": 1, "object_store_memory": OBJECT_STORE // 2})
        cluster.add_node(num_cpus=1, object_store_memory=OBJECT_STORE // 2)
        ray.init(address=cluster.address, runtime_env={"env_vars": env}, configure_logging=False)
        ex, threads = RayExecutor(cluster.address), 1
    out = {"way": a.child, "threads_per_unit": threads}
    try:
        t = time.perf_counter()
        res = run_evaluation(cfg, ex, variant="llvm_ad_rgb", threads=threads)
        out["wall_s"] = time.perf_counter() - t
        out["rows"] = res["rows"]
        out["failed"] = res["failed"]
        cells = [json.load(open(os.path.join(dp, f))) for dp, _, fs in os.walk(os.path.join(a.child_out, "runs"))
                 for f in fs if f.endswith(".json")]
        out["cells"] = len(cells)
        out["cell_seconds_mean"] = sum(c["seconds"] for c in cells) / max(len(cells), 1)
        if a.child != "in_process" and a.empty:
            from pathlib import Path
            first = sorted(Path(a.data).glob(f"{objects[0]:02d}_*"))[0] / "uniform25"
            out["empty_units"] = empty_overhead(ex, first, a.empty, a.empty_bytes)
    finally:
        ex.close()
        if cluster is not None:
            import ray
            ray.shutdown()
            cluster.shutdown()
    out["driver_peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default="data/synth", help="benchmark objects (missing ones are generated)")
    ap.add_argument("--objects", default="0,3,7,11")
    ap.add_argument("--iters", default="1000,1000")
    ap.add_argument("--classic-iters", type=int, default=1500)
    ap.add_argument("--res", type=int, default=128)
    ap.add_argument("--init", default="image")
    ap.add_argument("--ways", default=",".join(WAYS))
    ap.add_argument("--empty", type=int, default=24, help="empty tasks for the overhead (0: skip)")
    ap.add_argument("--empty-bytes", type=int, default=2_000_000, help="output bytes of an empty task")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--write", action="store_true")
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--child-out", default=None, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.child:
        print("BENCH_CLUSTER " + json.dumps(child(a), default=float))
        return
    ways = [w for w in a.ways.split(",") if w]
    bad = [w for w in ways if w not in WAYS]
    if bad:
        raise SystemExit(f"--ways: unknown {bad} (have {', '.join(WAYS)})")
    results = {}
    with tempfile.TemporaryDirectory(prefix="bench_cluster-") as tmp:
        for w in ways:
            cmd = [sys.executable, __file__, "--child", w, "--child-out", os.path.join(tmp, w),
                   "--data", a.data, "--objects", a.objects, "--iters", a.iters, "--classic-iters",
                   str(a.classic_iters), "--res", str(a.res), "--init", a.init, "--empty", str(a.empty),
                   "--empty-bytes", str(a.empty_bytes)]
            p = subprocess.run(cmd, capture_output=True, text=True)
            line = [x for x in p.stdout.splitlines() if x.startswith("BENCH_CLUSTER ")]
            if p.returncode or not line:
                sys.stderr.write(p.stdout[-3000:] + p.stderr[-3000:])
                raise SystemExit(f"{w}: failed (exit {p.returncode})")
            results[w] = json.loads(line[-1].split(" ", 1)[1])
            if not a.json:
                r = results[w]
                print(f"{w}: {r['wall_s']:.1f} s, {r['cells']} cells, driver peak {r['driver_peak_rss_mb']:.0f} MB"
                      + (f", empty-unit overhead {r['empty_units']['overhead_per_task_s']:.3f} s/task"
                         if "empty_units" in r else ""), flush=True)
    ref = results.get("in_process")
    for w, r in results.items():
        if ref and w != "in_process":
            diffs = [abs(r["rows"][m][c] - ref["rows"][m][c]) for m in ref["rows"] for c in ref["rows"][m]
                     if ref["rows"][m][c] is not None and r["rows"][m][c] is not None]
            r["max_row_difference_vs_in_process"] = max(diffs) if diffs else None
            r["speedup_vs_in_process"] = ref["wall_s"] / r["wall_s"]
    summary = {"ways": results, "objects": a.objects, "iters": a.iters, "classic_iters": a.classic_iters,
               "res": a.res, "init": a.init, "machine": common.machine(), "load_average": common.load_average(),
               "date": common.today()}
    print(json.dumps(summary, default=float) if a.json else json.dumps(summary, indent=1, default=float))
    if a.write:
        write_md(summary, argv if argv is not None else sys.argv[1:])


def write_md(s: dict, argv):
    lines = ["| way | threads per unit | wall time | cells | mean cell time | Ray overhead per empty task "
             "| driver peak RSS |",
             "|---|---|---|---|---|---|---|"]
    for w, r in s["ways"].items():
        e = r.get("empty_units")
        lines.append(f"| {w} | {r['threads_per_unit']} | {r['wall_s']:.1f} s | {r['cells']} | "
                     f"{r['cell_seconds_mean']:.1f} s | "
                     + (f"{e['overhead_per_task_s']:.3f} s ({e['tasks']} tasks, {e['slots']} slots)" if e else "-")
                     + f" | {r['driver_peak_rss_mb']:.0f} MB |")
    body = (f"Command: `nice -n 10 .venv/bin/python benchmarks/bench_cluster.py {' '.join(argv)}` — {s['date']}, "
            f"{s['machine']}, load average at the end {s['load_average']}. Objects {s['objects']}, "
            f"{s['res']}², {s['iters']} iterations, baseline ≤ {s['classic_iters']}, init {s['init']}, "
            "Table 1 cells only.\n\n" + "\n".join(lines) + "\n")
    common.update_benchmarks_md("Scale-out on Ray (`benchmarks/bench_cluster.py`)", body)


if __name__ == "__main__":
    main()
