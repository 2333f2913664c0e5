"""How honest ``confidence.exr``'s B is about where α was measured, on the wild set: per object,
the share of pixels B calls measured or inferred among those whose true lobe no light covers
(lower is more honest), and the α error where B = 1 against B = 0 (B = 1 should have the smaller
one), for B from lobe coverage alone and for B with the α check (:mod:`mi_svbrdf.fit.alpha_check`).

Each object is fitted once as the wild set's Opt_2 cell, with the α check on (the check changes
no map, so both B come from the same fit). "Unobserved": no light covers the *true* lobe
(:func:`mi_svbrdf.fit.confidence.own_lobe_coverage` on the ground truth). ``--json`` prints one
object.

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


def _stats(B, unobserved, err2):
    e = lambda s: round(float(np.sqrt(err2[s].mean())), 4) if s.any() else None  # noqa: E731
    return {"B": round(float(B.mean()), 3), "B_on_unobserved": round(float(B[unobserved].mean()), 3)
            if unobserved.any() else None, "alpha_rmse_B1": e(B), "alpha_rmse_B0": e(~B)}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default="data/wild")
    ap.add_argument("--objects", default=None, help="comma-separated wild indices (default: all)")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    common.setup(1)
    from mi_svbrdf.evaluation.errors import gt_at_fit_resolution
    from mi_svbrdf.evaluation.wild import WildEvalConfig, fit_config
    from mi_svbrdf.fit.alpha_check import AlphaCheckConfig
    from mi_svbrdf.fit.confidence import own_lobe_coverage
    from mi_svbrdf.fit.pipeline import fit_scan
    from mi_svbrdf.io.scan import load_scan
    from mi_svbrdf.render import DeferredRenderer, SVBRDFMaps, load_geometry, trace_gbuffer
    from mi_svbrdf.synth.wild import WILD
    chosen = range(len(WILD)) if a.objects is None else [int(i) for i in a.objects.split(",")]
    rows = {}
    for i in chosen:
        spec = WILD[i]
        scan = load_scan(Path(a.data) / spec.name / "uniform25")
        cfg = replace(fit_config(WildEvalConfig(), "Opt_2"), alpha_check=AlphaCheckConfig())
        t = time.time()
        res = fit_scan(scan, cfg, progress=False)
        seconds = time.time() - t
        scene = load_geometry(vertices=res.geometry[0], faces=res.geometry[1])
        gb = trace_gbuffer(scene, res.camera)
        r = DeferredRenderer(scene, gb)
        g = gt_at_fit_resolution(res, scan)
        nb = np.where(gb.mask[..., None], g.get("base_normal", g.get("normal")), [0, 0, 1.0])
        truth = SVBRDFMaps.from_images(gb, g["diffuse"], g["specular"], g["roughness"][..., 0],
                                       g.get("detail_normal"), nb)
        unobserved = own_lobe_coverage(r, truth, scan.lights()[np.asarray(res.frame_indices)]) < 1
        c = res.confidence[gb.mask]
        err2 = (res.maps["roughness"][..., 0][gb.mask] - g["roughness"][..., 0][gb.mask]) ** 2
        coverage_only = (c[:, 0] >= 1) | (c[:, 1] >= 0.1)
        rows[spec.name] = {"pixels": int(gb.count), "unobserved": round(float(unobserved.mean()), 3),
                           "unsupported": res.alpha_check["unsupported"],
                           "coverage_only": _stats(coverage_only, unobserved, err2),
                           "with_check": _stats(c[:, 2] > 0.5, unobserved, err2),
                           "seconds": {"fit": round(seconds, 1),
                                       "alpha_check": round(res.seconds.get("alpha_check", 0.0), 1),
                                       "refine": round(res.seconds.get("refine", 0.0), 1)}}
        if not a.json:
            print(spec.name, json.dumps(rows[spec.name]), flush=True)
    if a.json:
        print(json.dumps({"rows": rows, "machine": common.machine(), "date": common.today()}))


if __name__ == "__main__":
    main()
