"""A/B timing of the fused loss-and-gradient kernel against another checkout's, in one process.

Loads ``mi_svbrdf/render/deferred.py`` of ``--old`` (a checkout of another commit, e.g. made by
``git worktree add /tmp/base 7d3f480``) beside this checkout's, builds both renderers over the
same 256² scan, and times ``loss_grad`` with every gradient (maps, lights, intensity) in
alternating rounds, so that the machine's load hits both alike. Prints the medians and the
median ratio new/old; ``--json`` prints one object.

    .venv/bin/python benchmarks/ab_kernel.py --old /tmp/base [--scan DIR] [--rounds 8] [--json]
"""
from __future__ import annotations

import argparse
import importlib.util
import json
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
sys.path.insert(0, os.path.dirname(__file__))

import common  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--old", required=True, help="root of the other checkout")
    ap.add_argument("--scan", default=None, help="a 256² scan folder (default: seed 0 generated)")
    ap.add_argument("--rounds", type=int, default=8)
    ap.add_argument("--calls", type=int, default=20)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    common.setup(2)
    import numpy as np
    import drjit as dr
    import mitsuba as mi
    from mi_svbrdf.render import deferred as new
    spec = importlib.util.spec_from_file_location("mi_svbrdf.render.deferred_old",
                                                  Path(a.old) / "mi_svbrdf/render/deferred.py")
    old = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = old
    spec.loader.exec_module(old)
    from mi_svbrdf.fit.pipeline import FitConfig, initial_maps, initialise, prepare_inputs
    from mi_svbrdf.fit.problem import build_problem
    from mi_svbrdf.io.scan import load_scan
    scan_dir = a.scan
    if scan_dir is None:
        from mi_svbrdf.synth.generate import generate_scan
        scan_dir = Path(tempfile.mkdtemp()) / "scan"
        generate_scan(0, scan_dir, res=256)
    scan = load_scan(scan_dir)
    cfg = FitConfig(init="geometry")
    inp = prepare_inputs(scan, cfg)
    scene, init, _, _ = initialise(inp, cfg)
    prob = build_problem(scene, inp.camera, inp.frames, init.intensity, True)
    gb = prob.gbuffer
    maps = prob.maps_from_images(initial_maps(gb, init))
    L = mi.Point3f(np.ascontiguousarray(np.asarray(inp.lights_gt, np.float32).T))
    vis = prob.visibility(np.asarray(inp.lights_gt))
    R = {"old": old.DeferredRenderer(scene, gb), "new": new.DeferredRenderer(scene, gb)}
    T = {k: r.make_target(inp.frames) for k, r in R.items()}
    wrt = new.GRAD_KEYS
    intensity = dr.opaque(mi.Float, 1.0)
    times = {k: [] for k in R}
    for rnd in range(a.rounds):
        for k in (("old", "new") if rnd % 2 == 0 else ("new", "old")):
            r = R[k]
            for _ in range(3):
                r.loss_grad(maps, L, intensity, T[k], vis, wrt=wrt)
            t0 = time.perf_counter()
            for _ in range(a.calls):
                loss, g = r.loss_grad(maps, L, intensity, T[k], vis, wrt=wrt)
                dr.eval(loss, g)
                float(loss[0])
            times[k].append((time.perf_counter() - t0) / a.calls * 1000)
    ratio = float(np.median(np.array(times["new"]) / np.array(times["old"])))
    rec = {"old_ms": float(np.median(times["old"])), "new_ms": float(np.median(times["new"])), "ratio": ratio,
           "pixels": gb.count, "lights": int(dr.width(L)), "machine": common.machine(),
           "load_average": common.load_average(), "date": common.today()}
    print(json.dumps(rec) if a.json else
          f"loss_grad, {gb.count} pixels, {rec['lights']} lights: old {rec['old_ms']:.1f} ms, "
          f"new {rec['new_ms']:.1f} ms, new/old {ratio:.3f}")


if __name__ == "__main__":
    main()
