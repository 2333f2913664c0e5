"""Why a coloured metal's k_s comes out low: three measurements on one scan with ground truth.

``level``: the loss of the true maps and of the true maps with k_s scaled (lights known), then a
short refinement from each (per pixel, or with the shared basis) and where its k_s ends.

``linear``: the k_d and k_s that :func:`mi_svbrdf.fit.specular_search.linear_albedo` solves per
pixel from the initializer's normals and the true lights, per candidate α, against the truth.

``fit``: the quick protocol's fit (lights unknown, 1000 + 1000 iterations, ``image`` initializer),
with ``--search``, ``--latent`` and ``--refine`` overriding fields (JSON) of
:class:`~mi_svbrdf.fit.specular_search.SpecularSearchConfig`, :class:`~mi_svbrdf.fit.latent.LatentConfig`
and :class:`~mi_svbrdf.fit.refine.RefineConfig`. It reports the errors, the light error after each
stage, the mean fitted and true maps, and the search's record.

    .venv/bin/python benchmarks/metal_diagnosis.py level data/wild/03_composed_metal_phone/uniform25
    .venv/bin/python benchmarks/metal_diagnosis.py linear SCAN [--ridge 1e-4]
    .venv/bin/python benchmarks/metal_diagnosis.py fit SCAN --search '{"linear_starts": true}' [--json]

The scan is fitted at its own resolution (the wild set's scans are 128²).
"""
from __future__ import annotations

import argparse
import json
import os
import sys

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
sys.path.insert(0, os.path.dirname(__file__))

import common  # noqa: E402


def _problem(scan_dir):
    """(scan, inputs, init, problem, ground-truth maps (H, W, C) at the problem's size)."""
    import cv2
    import numpy as np
    from mi_svbrdf.fit.pipeline import FitConfig, initialise, preflight
    from mi_svbrdf.fit.problem import build_problem
    from mi_svbrdf.io.scan import load_scan
    scan = load_scan(scan_dir)
    cfg = FitConfig(init="image")
    inputs, _ = preflight(scan, cfg, "latent")
    scene, init, _, from_scan = initialise(inputs, cfg)
    problem = build_problem(scene, inputs.camera, inputs.frames, init.intensity, intensity_known=True,
                            fixed_lights=None, saturation=cfg.saturation_rule, cast_shadows=from_scan)
    H, W = problem.gbuffer.mask.shape
    g = {k: v if v.shape[0] == H else cv2.resize(v.astype(np.float32), (W, H), interpolation=cv2.INTER_AREA)
         for k, v in scan.load_gt().items() if k in ("diffuse", "specular", "roughness", "detail_normal",
                                                      "base_normal")}
    if g["roughness"].ndim == 3:
        g["roughness"] = g["roughness"][..., 0]
    return scan, inputs, init, problem, g


def _mean(img, mask):
    import numpy as np
    return [round(float(x), 4) for x in np.atleast_1d(np.asarray(img)[mask].mean(0))]


def level(a) -> dict:
    import drjit as dr
    import numpy as np
    from mi_svbrdf.fit.refine import RefineConfig, refine
    from mi_svbrdf.fit.sharing import SharingConfig
    from mi_svbrdf.render import SVBRDFMaps
    _, inputs, init, problem, g = _problem(a.scan)
    gb, r = problem.gbuffer, problem.renderer
    lights = np.asarray(inputs.lights_gt, np.float64)
    I = float(init.intensity)

    def maps(scale):
        return SVBRDFMaps.from_images(gb, g["diffuse"], np.clip(g["specular"] * scale, 0, 1), g["roughness"],
                                      g["detail_normal"], g["base_normal"])

    def loss(m):
        total = 0.0
        with dr.suspend_grad():
            for i in range(len(lights)):
                t = r.make_target(inputs.frames[i:i + 1], problem.saturation)
                vis = problem.visibility(lights[i:i + 1], per_light=False)
                total += float(r.loss(r.shade(m, lights[i:i + 1], I, vis), t)[0])
        return total / len(lights)
    out = {"true_specular": _mean(g["specular"], gb.mask), "loss": {}, "refine": []}
    for s in a.scales:
        out["loss"][str(s)] = round(loss(maps(s)), 6)
    for share in (0, 6):
        for s in (1.0, min(a.scales)):
            rc = RefineConfig(iterations=a.iters, optimize_lights=False, sharing=SharingConfig(materials=share))
            res = refine(problem, maps(s), lights, rc, progress=False, intensity=I)
            im = res.maps.to_images(gb)
            out["refine"].append({"share": share, "start_scale": s, "loss_first": round(res.record.losses[0], 6),
                                  "loss_last": round(res.record.losses[-1], 6),
                                  "specular": _mean(im["specular"], gb.mask),
                                  "roughness": _mean(im["roughness"], gb.mask)})
    return out


def linear(a) -> dict:
    import numpy as np
    from mi_svbrdf.fit.pipeline import initial_maps
    from mi_svbrdf.fit.specular_search import linear_albedo
    _, inputs, init, problem, g = _problem(a.scan)
    gb = problem.gbuffer
    m = gb.mask
    start = problem.maps_from_images(initial_maps(gb, init))
    im0 = start.to_images(gb)
    err = lambda im, k: round(float(np.abs(im[k][m] - g[k][m]).mean()), 4)
    out = {"true": {k: _mean(g[k], m) for k in ("diffuse", "specular")},
           "init": {"diffuse": _mean(im0["diffuse"], m), "err_diffuse": err(im0, "diffuse"),
                    "err_specular": err(im0, "specular")}, "alpha": {}}
    for al in a.alphas:
        im = linear_albedo(problem, start, np.asarray(inputs.lights_gt, np.float64), init.intensity, al,
                           a.ridge).to_images(gb)
        out["alpha"][str(al)] = {"diffuse": _mean(im["diffuse"], m), "specular": _mean(im["specular"], m),
                                 "err_diffuse": err(im, "diffuse"), "err_specular": err(im, "specular")}
    return out


def fit(a) -> dict:
    import time
    import numpy as np
    from mi_svbrdf.evaluation.errors import gt_at_fit_resolution, result_errors
    from mi_svbrdf.fit.pipeline import fit_scan
    from mi_svbrdf.io.scan import load_scan
    scan = load_scan(a.scan)
    cfg = common.quick_fit_config(a.res, a.fit_iters, json.loads(a.latent), json.loads(a.refine),
                                  json.loads(a.search))
    t = time.time()
    res = fit_scan(scan, cfg, progress=False)
    g = gt_at_fit_resolution(res, scan)
    mk = np.asarray(res.mask).astype(bool)
    means = {k: {"fit": _mean(res.maps[k], mk), "true": _mean(g[k], mk)}
             for k in ("diffuse", "specular", "roughness") if k in g}
    curve = None
    if scan.lights() is not None:  # mean light error after the search and after each stage (Fig. 6)
        gl = scan.lights()[res.frame_indices]
        curve = [("search", round(float(np.linalg.norm(res.lights_init - gl, axis=1).mean()), 5))]
        curve += [(r.name, round(float(np.linalg.norm(np.asarray(r.lights[-1]) - gl, axis=1).mean()), 5))
                  for r in res.records if r.lights]
    return {"errors": result_errors(res, scan), "means": means, "search": res.specular_search,
            "lights_curve": curve, "seconds": round(time.time() - t, 1)}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("what", choices=("level", "linear", "fit"))
    ap.add_argument("scan", help="a scan folder with ground truth (e.g. data/wild/<object>/uniform25)")
    ap.add_argument("--scales", type=float, nargs="+", default=[1.0, 0.67, 0.8, 1.2], help="level: k_s scales")
    ap.add_argument("--iters", type=int, default=300, help="level: refinement iterations")
    ap.add_argument("--alphas", type=float, nargs="+", default=[0.03, 0.1, 0.25, 0.5], help="linear: α candidates")
    ap.add_argument("--ridge", type=float, default=0.05, help="linear: linear_albedo's ridge")
    ap.add_argument("--search", default="{}", help="fit: SpecularSearchConfig fields as JSON")
    ap.add_argument("--latent", default="{}", help="fit: LatentConfig fields as JSON (e.g. lr, lr_final, beta1)")
    ap.add_argument("--refine", default="{}", help="fit: RefineConfig fields as JSON (e.g. optimize_lights)")
    ap.add_argument("--fit-iters", type=int, nargs=2, default=[1000, 1000], help="fit: latent and refine")
    ap.add_argument("--res", type=int, default=None, help="fit: resolution (the quick Table 1 fits at 128)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    common.setup(a.threads)
    out = {"level": level, "linear": linear, "fit": fit}[a.what](a)
    out.update(what=a.what, scan=a.scan, machine=common.machine(), date=common.today())
    print(json.dumps(out, default=str) if a.json else json.dumps(out, indent=1, default=str))


if __name__ == "__main__":
    main()
