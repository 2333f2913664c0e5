"""How much of each wild object can show its own roughness: the share of its pixels whose true
GGX lobe is covered by at least one (two) of the scan's 25 lights, at lobe level 0.5
(:func:`mi_svbrdf.fit.confidence.own_lobe_coverage` on the ground-truth maps and lights).

A pixel no light covers shows no highlight of its own, so its α can only be inferred from other
pixels; where the α pattern is independent of k_d (the wild materials), it is not observable
there. ``--json`` prints one object.

    .venv/bin/python benchmarks/wild_coverage.py --data data/wild [--json]
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
sys.path.insert(0, os.path.dirname(__file__))

import common  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default="data/wild")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    common.setup(2)
    import numpy as np
    from mi_svbrdf.fit.confidence import own_lobe_coverage
    from mi_svbrdf.io.exr import read_exr
    from mi_svbrdf.io.scan import load_scan
    from mi_svbrdf.render import DeferredRenderer, SVBRDFMaps, load_geometry, trace_gbuffer
    from mi_svbrdf.synth.wild import WILD
    rows = {}
    for spec in WILD:
        d = Path(a.data) / spec.name
        scan = load_scan(d / "uniform25")
        scene = load_geometry(mesh=d / "gt" / "object.ply")
        gb = trace_gbuffer(scene, scan.camera)
        g = {k: read_exr(d / "gt" / f"{k}.exr")
             for k in ("diffuse", "specular", "roughness", "detail_normal", "base_normal")}
        maps = SVBRDFMaps.from_images(gb, g["diffuse"], g["specular"], g["roughness"][..., 0],
                                      g["detail_normal"], g["base_normal"])
        cov = own_lobe_coverage(DeferredRenderer(scene, gb), maps, scan.lights())
        al = g["roughness"][..., 0][gb.mask]
        rows[spec.name] = {"pixels": int(gb.count), "covered_1": round(float(np.mean(cov >= 1)), 3),
                           "covered_2": round(float(np.mean(cov >= 2)), 3),
                           "alpha": [round(float(al.min()), 3), round(float(al.max()), 3)]}
    if a.json:
        print(json.dumps({"rows": rows, "machine": common.machine(), "date": common.today()}))
    else:
        for k, r in rows.items():
            print(f"{k:30s} pixels {r['pixels']:5d}  covered by >=1 light {r['covered_1']:.2f}, "
                  f">=2 {r['covered_2']:.2f}; alpha {r['alpha'][0]}-{r['alpha'][1]}")


if __name__ == "__main__":
    main()
