"""The accuracy diagnosis of docs/accuracy.md (issue 13): why roughness and k_s were not
recovered, and what the shared basis and the censored loss change.

Every experiment is a list of fits; each fit is cached under ``--out`` as ``<name>.json`` (its
metrics) and ``<name>.npz`` (its maps), so an interrupted run resumes where it stopped and
``report`` can be rerun alone. Experiments:

  coverage   lobe coverage of the ground truth per object, for 25/50/100/400 lights
  stages     Init, the latent stage alone (refine 0) and the full fit, per-pixel vs shared
  ablation   Opt_2 with {per-pixel, shared} × {saturation dropped, censored}
  gtstart    the refinement started at the ground truth with known lights (is it a minimum?)
  frames     Opt_1 with 25, 50, 100, 400 frames of the dense scan (k-means key frames)
  full       quick (128², 1000 + 1000) against the full protocol (256², 6000 + 1000)
  report     figures (docs/accuracy_*.png) and a JSON summary from the cache

    .venv/bin/python benchmarks/diagnose_accuracy.py EXPERIMENT [--data data/synth]
        [--out eval/diagnosis] [--objects 0,3,7,11,15,17] [--json]
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np

import common  # noqa: E402
from common import setup  # noqa: E402

#: Configurations of the shared / per-pixel comparison (refinement settings).
VARIANTS = {"per_pixel": 0, "shared": 6}


def folders(data: str, objects) -> list:
    from mi_svbrdf.evaluation.table1 import EvalConfig, ensure_objects
    cfg = EvalConfig.quick(data=data)
    if objects is not None:
        cfg.objects = tuple(objects)
    return ensure_objects(cfg)


def fit_config(res: int, iters: tuple, materials: int, saturated: str, known: bool = False,
               frames=None, init: str = "image"):
    from mi_svbrdf.fit.latent import LatentConfig
    from mi_svbrdf.fit.pipeline import FitConfig
    from mi_svbrdf.fit.refine import RefineConfig
    from mi_svbrdf.fit.sharing import SharingConfig
    return FitConfig(init=init, frames=frames, known_lights=known, resolution=res, saturated=saturated,
                     latent=LatentConfig(iterations=iters[0]),
                     refine=RefineConfig(iterations=iters[1], sharing=SharingConfig(materials=materials)))


def run_fit(out: Path, name: str, scan_dir: Path, cfg) -> dict:
    """One cached fit: its metric row (``result_errors``) plus the Init row."""
    from mi_svbrdf.evaluation.errors import result_errors
    from mi_svbrdf.fit.pipeline import fit_scan
    from mi_svbrdf.io.scan import load_scan
    path = out / f"{name}.json"
    if path.is_file():
        return json.loads(path.read_text())
    scan = load_scan(scan_dir)
    t = time.time()
    res = fit_scan(scan, cfg, progress=False)
    row = result_errors(res, scan)
    init_row = result_errors(dataclasses.replace(res, maps=res.init_maps), scan)
    rec = {"name": name, "scan": str(scan_dir), "row": row, "init": init_row, "seconds": time.time() - t,
           "sharing": res.records[-1].sharing if res.records else None}
    np.savez_compressed(out / f"{name}.npz", mask=res.mask, confidence=res.confidence,
                        **{f"map_{k}": v for k, v in res.maps.items()})
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(rec, indent=1, default=float))
    os.replace(tmp, path)
    print(f"{name}: " + " ".join(f"{k}={v:.4f}" for k, v in row.items() if isinstance(v, float)), flush=True)
    return rec


def exp_stages(out, objs):
    for f in objs:
        for v, K in VARIANTS.items():
            for stage, iters in (("latent", (1000, 0)), ("full", (1000, 1000))):
                if stage == "latent" and K:
                    continue                    # the latent stage does not share
                run_fit(out, f"stages_{f.name}_{stage}_{v}", f / "uniform25", fit_config(128, iters, K, "censor"))


def exp_ablation(out, objs):
    for f in objs:
        for v, K in VARIANTS.items():
            for sat in ("drop", "censor"):
                run_fit(out, f"ablation_{f.name}_{v}_{sat}", f / "uniform25", fit_config(128, (1000, 1000), K, sat))


def exp_frames(out, objs):
    for f in objs:
        for k in (25, 50, 100, 400):
            for v, K in VARIANTS.items():
                run_fit(out, f"frames_{f.name}_{k}_{v}", f / "dense400",
                        fit_config(128, (1000, 1000), K, "censor", known=True, frames=None if k == 400 else k))


def exp_full(out, objs):
    for f in objs:
        for v, K in VARIANTS.items():
            run_fit(out, f"full_{f.name}_{v}", f / "uniform25", fit_config(256, (6000, 1000), K, "censor"))


def exp_gtstart(out, objs):
    """The refinement from the ground truth with the lights known and fixed. Its relight_wide
    (the fit's renders against the truth's, the evaluation's wide light grid) is what the data
    allows near the truth: the floor the issue's relight_wide target is compared with."""
    from types import SimpleNamespace
    from mi_svbrdf.evaluation.errors import relight_wide_error
    from mi_svbrdf.fit.refine import RefineConfig, refine
    from mi_svbrdf.fit.sharing import SharingConfig
    for f in objs:
        for v, K in VARIANTS.items():
            path = out / f"gtstart_{f.name}_{v}.json"
            if path.is_file():
                continue
            scan, inp, prob, gt, L, geometry = common.truth_start(f / "uniform25", 128)
            gb = prob.gbuffer
            m0 = common.truth_maps(gb, gt, gt["roughness"][..., 0])
            fit = refine(prob, m0, L, RefineConfig(iterations=1000, optimize_lights=False,
                                                   sharing=SharingConfig(materials=K)), progress=False)
            o = fit.maps.to_images(gb)
            r = o["roughness"][..., 0] if o["roughness"].ndim == 3 else o["roughness"]
            m = gb.mask
            row = {**common.map_errors(o, gt, m),
                   "loss_at_truth": fit.record.losses[0], "loss_end": fit.record.losses[-1]}
            fitted = SimpleNamespace(geometry=geometry, camera=inp.camera, intensity=scan.intensity,
                                     maps={**o, "roughness": r[..., None]})
            row["relight_wide"] = relight_wide_error(fitted, gt, m, scan.intensity)
            path.write_text(json.dumps({"row": row}, indent=1))
            print(f"gtstart {f.name} {v}: {row}", flush=True)


def exp_coverage(out, objs, res=128):
    from mi_svbrdf.fit.confidence import lobe_coverage
    from mi_svbrdf.imaging import area_downsample
    from mi_svbrdf.io.scan import load_scan
    from mi_svbrdf.render import DeferredRenderer, as_points, load_geometry, mesh_arrays, trace_gbuffer
    rows = []
    for folder in objs:
        uni, dense = load_scan(folder / "uniform25"), load_scan(folder / "dense400")
        f = uni.camera.width // res
        cam = uni.camera.scaled(res, res)
        gt = uni.load_gt()
        v_, f_ = mesh_arrays(uni.load_mesh())
        scene = load_geometry(vertices=v_, faces=f_)
        gb = trace_gbuffer(scene, cam)
        r = DeferredRenderer(scene, gb)
        ds = lambda a: area_downsample(np.asarray(a, np.float32).reshape(a.shape[0], a.shape[1], -1)[None], f)[0]
        n = ds(gt["normal"]).reshape(-1, 3)[gb.index]
        alpha = ds(gt["roughness"])[..., 0].reshape(-1)[gb.index]
        origin = np.asarray(cam.origin, np.float64)
        row = {"object": folder.name, "alpha_mean": float(alpha.mean()),
               "ks_mean": float(ds(gt["specular"]).reshape(-1, 3)[gb.index].mean())}
        dl = dense.lights()
        rng = np.random.default_rng(0)
        sets = {"25": uni.lights(), "50": dl[np.sort(rng.choice(400, 50, replace=False))],
                "100": dl[np.sort(rng.choice(400, 100, replace=False))], "400": dl}
        for name, L in sets.items():
            L = np.concatenate([L, origin[None]], 0)          # + the collocated flash
            vis = np.stack([np.asarray(x) for x in r.visibility(as_points(L), per_light=True)])
            cov = lobe_coverage(gb.positions_np(), n, alpha, L, origin, vis)
            row[f"uncovered_{name}"] = float((cov == 0).mean())
            if name == "25":
                np.save(out / f"coverage_{folder.name}.npy", gb.scatter(cov))
        rows.append(row)
        print(row, flush=True)
    (out / "coverage.json").write_text(json.dumps(rows, indent=1))
    return rows


def report(out: Path, objs) -> dict:
    """Figures and the JSON summary from the cache (what exists of it)."""
    from matplotlib.figure import Figure
    from mi_svbrdf.evaluation.errors import gt_at_fit_resolution
    from mi_svbrdf.io.scan import load_scan
    load = lambda n: json.loads((out / f"{n}.json").read_text()) if (out / f"{n}.json").is_file() else None
    summary = {}
    covs = [(f.name, np.load(out / f"coverage_{f.name}.npy")) for f in objs
            if (out / f"coverage_{f.name}.npy").is_file()]
    if covs:
        fig = Figure(figsize=(2.2 * len(covs) + 1.2, 2.6), dpi=100, layout="constrained")
        for i, (name, c) in enumerate(covs):
            ax = fig.add_subplot(1, len(covs), i + 1)
            ax.axis("off")
            im = ax.imshow(np.minimum(c, 10), cmap="magma", vmin=0, vmax=10)
            ax.set_title(f"{name}", fontsize=8)
        fig.colorbar(im, ax=fig.axes, shrink=0.8, label="frames covering the lobe")
        fig.suptitle("Frames (of 25 + the collocated one) whose half vector falls within the true "
                     "lobe's half maximum; black: never", fontsize=9)
        fig.savefig(out / "accuracy_coverage.png")
    # error against coverage (ablation fits, censored), pooled over the objects
    bins = [(0, 0), (1, 2), (3, 5), (6, 1000)]
    err = {v: {k: [[] for _ in bins] for k in ("roughness", "specular", "diffuse")} for v in VARIANTS}
    for f in objs:
        cov_path = out / f"coverage_{f.name}.npy"
        if not cov_path.is_file():
            continue
        cov = np.load(cov_path)
        scan = load_scan(f / "uniform25")
        for v in VARIANTS:
            p = out / f"ablation_{f.name}_{v}_censor.npz"
            if not p.is_file():
                continue
            d = np.load(p)
            res = type("R", (), {"camera": scan.camera.scaled(128, 128)})
            g = gt_at_fit_resolution(res, scan)
            m = d["mask"]
            for k in err[v]:
                e = np.abs(np.clip(d[f"map_{k}"], 0, 1) - np.clip(g[k], 0, 1))
                e = e.mean(-1) if e.ndim == 3 else e
                for i, (lo, hi) in enumerate(bins):
                    sel = m & (cov >= lo) & (cov <= hi)
                    err[v][k][i].extend(e[sel].tolist())
    if any(err["per_pixel"]["roughness"]):
        fig = Figure(figsize=(10, 3.2), dpi=100)
        labels = [f"{lo}" if lo == hi else (f"{lo}–{hi}" if hi < 1000 else f"≥{lo}") for lo, hi in bins]
        summary["error_vs_coverage"] = {}
        for j, k in enumerate(("roughness", "specular", "diffuse")):
            ax = fig.add_subplot(1, 3, j + 1)
            for v, c in zip(VARIANTS, ("C0", "C1")):
                mean = [float(np.mean(x)) if x else np.nan for x in err[v][k]]
                summary["error_vs_coverage"][f"{k}_{v}"] = mean
                ax.plot(range(len(bins)), mean, "o-", color=c, label=v)
            share = [len(x) for x in err["per_pixel"][k]]
            ax.set_xticks(range(len(bins)), [f"{lb}\n({s / max(sum(share), 1):.0%})" for lb, s in zip(labels, share)])
            ax.set_xlabel("frames covering the true lobe (share of pixels)")
            ax.set_ylabel(f"mean |error| of {k}")
            ax.grid(alpha=0.3)
            ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(out / "accuracy_error_vs_coverage.png")
        summary["error_vs_coverage_bins"] = labels
    # tables
    experiments = (
        ("stages", [("Init", "init", "stages_{o}_full_per_pixel"),
                    ("latent", "row", "stages_{o}_latent_per_pixel"),
                    ("refine per-pixel", "row", "stages_{o}_full_per_pixel"),
                    ("refine shared", "row", "stages_{o}_full_shared")]),
        ("ablation", [(f"{v} {s}", "row", f"ablation_{{o}}_{v}_{s}") for v in VARIANTS for s in ("drop", "censor")]),
        ("gtstart", [(v, "row", f"gtstart_{{o}}_{v}") for v in VARIANTS]),
        ("full", [(v, "row", f"full_{{o}}_{v}") for v in VARIANTS]),
        ("frames", [(f"{k} {v}", "row", f"frames_{{o}}_{k}_{v}") for k in (25, 50, 100, 400) for v in VARIANTS]))
    for exp, names in experiments:
        table = {}
        for label, key, pattern in names:
            rows = {}
            for f in objs:
                rec = load(pattern.format(o=f.name))
                if rec is not None:
                    rows[f.name] = rec[key]
            if rows:
                cols = {}
                for c in ("diff", "rou", "spe", "nrm", "render", "light", "rou_corr", "relight_wide"):
                    vals = [r[c] for r in rows.values() if r.get(c) is not None]
                    cols[c] = float(np.mean(vals)) if vals else None
                table[label] = {"mean": cols, "objects": rows}
        if table:
            summary[exp] = table
    (out / "summary.json").write_text(json.dumps(summary, indent=1, default=float))
    return summary


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("experiment", choices=["coverage", "stages", "ablation", "gtstart", "frames", "full", "report"])
    ap.add_argument("--data", default="data/synth")
    ap.add_argument("--out", default="eval/diagnosis")
    ap.add_argument("--objects", default="0,3,7,11,15,17", help="benchmark indices")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    setup()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    objs = folders(a.data, [int(x) for x in a.objects.split(",")])
    if a.experiment == "report":
        res = report(out, objs)
    elif a.experiment == "coverage":
        res = exp_coverage(out, objs)
    else:
        res = {"stages": exp_stages, "ablation": exp_ablation, "gtstart": exp_gtstart,
               "frames": exp_frames, "full": exp_full}[a.experiment](out, objs)
    if a.json:
        print(json.dumps(res, indent=1, default=float))


if __name__ == "__main__":
    main()
