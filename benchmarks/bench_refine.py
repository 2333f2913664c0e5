"""Refinement benchmark (issue 13): ms per refinement iteration with and without the shared
specular basis, and how the iteration grows with the number of lights (frames).

Scene: bench_render's (256², a sphere, random maps). Measured in one run, in one process:

  per_pixel_ms   ``refine`` with per-pixel k_s and α (``SharingConfig(materials=0)``), 25 lights
  shared_ms      ``refine`` with the shared basis (K = 6, gated residuals), 25 lights
  lights_N_ms    ``refine`` with per-pixel maps under N lights (N = 25, 100, 400: 5×5, 10×10,
                 20×20 grids over the same 2×2 square)

Each figure is the stage's wall time over its iterations (the first 20 iterations, which include
the JIT, excluded), with the lights optimised. ``--json`` prints one object; ``--write`` updates
BENCHMARKS.md.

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


def time_refine(scene, cam, maps, lights, iters: int, materials: int) -> float:
    """ms per iteration of ``refine`` after 20 warm-up iterations."""
    from mi_svbrdf.fit.problem import build_problem
    from mi_svbrdf.fit.refine import RefineConfig, refine
    from mi_svbrdf.fit.sharing import SharingConfig
    from mi_svbrdf.render import DeferredRenderer, trace_gbuffer
    gb = trace_gbuffer(scene, cam)
    imgs = np.clip(DeferredRenderer(scene, gb).render_images(maps, lights, 8.0), 0, 1)
    problem = build_problem(scene, cam, imgs, 8.0, True)
    cfg = lambda n: RefineConfig(iterations=n, sharing=SharingConfig(materials=materials))
    refine(problem, maps, lights + 0.05, cfg(20), progress=False)            # JIT and caches
    t = time.perf_counter()
    refine(problem, maps, lights + 0.05, cfg(iters), progress=False)
    return (time.perf_counter() - t) / iters * 1000


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--write", action="store_true", help="update BENCHMARKS.md")
    ap.add_argument("--iters", type=int, default=100)
    ap.add_argument("--threads", type=int, default=2)
    a = ap.parse_args(argv)
    common.setup(a.threads)
    cam, mesh, scene, gb, maps, lights, _ = scene_setup()
    res = {"per_pixel_ms": time_refine(scene, cam, maps, lights, a.iters, 0),
           "shared_ms": time_refine(scene, cam, maps, lights, a.iters, 6)}
    res["shared_over_per_pixel"] = res["shared_ms"] / res["per_pixel_ms"]
    for n in (5, 10, 20):
        res[f"lights_{n * n}_ms"] = time_refine(scene, cam, maps, grid(n), max(10, a.iters // (n * n // 25)), 0)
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
loss_grad + Adam + the shared basis' numpy step), lights optimised, warm-up excluded.

| measure | value | target |
|---|---|---|
| per-pixel k_s and α, 25 lights | {res['per_pixel_ms']:.1f} ms | |
| shared basis (K = 6, gated residuals), 25 lights | {res['shared_ms']:.1f} ms | \
≤ 1.2× per-pixel: {res['shared_over_per_pixel']:.2f}× |
| per-pixel, 100 lights | {res['lights_100_ms']:.1f} ms | |
| per-pixel, 400 lights | {res['lights_400_ms']:.1f} ms | |
"""
        common.update_benchmarks_md("Refinement: shared basis and light count (`benchmarks/bench_refine.py`)", body)
    return res


if __name__ == "__main__":
    main()
