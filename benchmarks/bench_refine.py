"""Refinement benchmark (issue 13): ms per refinement iteration with and without the shared
specular basis, and how the iteration grows with the number of lights (frames).

Scene: bench_render's (256², a sphere, random maps). Measured in one run, in one process:

  per_pixel_ms     ``refine`` with per-pixel k_s and α (``SharingConfig(materials=0)``), 25 lights
  shared_ms        ``refine`` with the shared basis (K = 6, gated residuals), 25 lights
  lights_N_ms      ``refine`` with per-pixel maps under N lights (N = 25, 100, 400: 5×5, 10×10,
                   20×20 grids over the same 2×2 square)
  *_setup_ms       the stage's fixed cost per call (the basis' clustering, recording the frozen
                   kernels), which a 1000-iteration refinement spreads over its iterations

A stage's per-iteration figure is the difference of two runs, ``(T(3n) − T(n)) / 2n`` with
``n = --iters`` (default 100, the gate's refresh period, so both runs refresh it equally often),
after one warm-up run that compiles the kernels; its setup is ``T(n) − n · per-iteration``. The
per-pixel and shared pairs alternate ``--repeats`` times (default 5) and each figure is the
median, because single pairs on the 2-core VM scattered by ±30%. The
lights are optimised. ``--json`` prints one object; ``--write`` updates BENCHMARKS.md.

    .venv/bin/python benchmarks/bench_refine.py [--json] [--write] [--iters N]
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
sys.path.insert(0, os.path.dirname(__file__))

import numpy as np

import common  # noqa: E402
from bench_render import scene_setup  # noqa: E402


def grid(n: int) -> np.ndarray:
    g = np.linspace(-1, 1, n)
    return np.array([[x, y, 2.0] for y in g for x in g])


def time_refine(scene, cam, maps, lights, iters: int, materials: int) -> tuple:
    """(ms per iteration, ms of fixed cost per call) of ``refine`` (see the module docstring)."""
    from mi_svbrdf.fit.problem import build_problem
    from mi_svbrdf.fit.refine import RefineConfig, refine
    from mi_svbrdf.fit.sharing import SharingConfig
    from mi_svbrdf.render import DeferredRenderer, trace_gbuffer
    gb = trace_gbuffer(scene, cam)
    imgs = np.clip(DeferredRenderer(scene, gb).render_images(maps, lights, 8.0), 0, 1)
    problem = build_problem(scene, cam, imgs, 8.0, True)
    cfg = lambda n: RefineConfig(iterations=n, sharing=SharingConfig(materials=materials))
    refine(problem, maps, lights + 0.05, cfg(20), progress=False)            # JIT and caches
    wall = []
    for n in (iters, 3 * iters):
        t = time.perf_counter()
        refine(problem, maps, lights + 0.05, cfg(n), progress=False)
        wall.append((time.perf_counter() - t) * 1000)
    per_iter = (wall[1] - wall[0]) / (2 * iters)
    return per_iter, wall[0] - iters * per_iter


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--write", action="store_true", help="update BENCHMARKS.md")
    ap.add_argument("--iters", type=int, default=100)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=2)
    a = ap.parse_args(argv)
    common.setup(a.threads)
    cam, mesh, scene, gb, maps, lights, _ = scene_setup()
    res, runs = {}, {"per_pixel": [], "shared": []}
    for _ in range(a.repeats):
        for name, k in (("per_pixel", 0), ("shared", 6)):
            runs[name].append(time_refine(scene, cam, maps, lights, a.iters, k))
    for name, r in runs.items():
        res[f"{name}_ms"], res[f"{name}_setup_ms"] = (float(np.median([x[i] for x in r])) for i in (0, 1))
    res["shared_over_per_pixel"] = res["shared_ms"] / res["per_pixel_ms"]
    for n in (5, 10, 20):
        res[f"lights_{n * n}_ms"] = time_refine(scene, cam, maps, grid(n), max(10, a.iters // (n * n // 25)), 0)[0]
    res.update(pixels=gb.count, machine=common.machine(), load_average=common.load_average(),
               date=common.today(), threads=a.threads)
    if a.json:
        print(json.dumps(res))
    else:
        for k, v in res.items():
            print(f"{k:24s} {v:.3f}" if isinstance(v, float) else f"{k:24s} {v}")
    if a.write:
        body = f"""Command: `.venv/bin/python benchmarks/bench_refine.py --write` — {res['date']}, {res['machine']},
`llvm_ad_rgb`, {a.threads} threads, load average at the end {res['load_average']}.
bench_render's scene (256², {res['pixels']} object pixels); ms per refinement iteration (fused
loss_grad + Adam + the shared basis' Dr.Jit step), lights optimised: the steady per-iteration
cost, from two runs of {a.iters} and {3 * a.iters} iterations (median of {a.repeats} alternating pairs);
"setup" is the fixed cost per call.

| measure | value | target |
|---|---|---|
| per-pixel k_s and α, 25 lights | {res['per_pixel_ms']:.1f} ms | |
| shared basis (K = 6, gated residuals), 25 lights | {res['shared_ms']:.1f} ms | \
≤ 1.2× per-pixel: {res['shared_over_per_pixel']:.2f}× |
| setup per call: per-pixel / shared | {res['per_pixel_setup_ms']:.0f} / {res['shared_setup_ms']:.0f} ms | |
| per-pixel, 100 lights | {res['lights_100_ms']:.1f} ms | |
| per-pixel, 400 lights | {res['lights_400_ms']:.1f} ms | |
"""
        common.update_benchmarks_md("Refinement: shared basis and light count (`benchmarks/bench_refine.py`)", body)
    return res


if __name__ == "__main__":
    main()
