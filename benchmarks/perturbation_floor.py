"""How far a fit moves when its input moves by a rounding error: the floor under which a change of
the method cannot be told from chaos.

A fit is bit-identical run to run and at any thread count, but it is not stable: a change in the
last bits of its input (or of any sum on the way, as another CPU's vector width gives) sends it to
a nearby but different end. A change of the method perturbs the fit just as much before it does
anything useful, so a comparison of one fit against one fit measures this chaos as well as the
change. This script measures the chaos.

Each scan is fitted as it is and as ``--copies - 1`` copies whose frames are multiplied by
``1 + eps·N(0, 1)`` (seeded; ``--eps 1e-6``, about 16 float32 rounding steps; saturated
channels, the collocated and test frames, the mask and the ground truth are kept). Every fit is the quick protocol's
(``image`` initializer, lights unknown, 1000 + 1000 iterations, ``--res`` 128 for the 256²
benchmark scans), one thread each, ``--jobs`` at a time. The report gives, per object and column,
the spread (standard deviation) over the copies, and per column the spread of the mean over the
objects. With ``--variant JSON`` (``{"latent": {...}, "refine": {...}, "search": {...}}``, config
fields) every copy is fitted a second time with those overrides, and the report adds the paired
difference of the object means (variant − default) with its standard error: a difference
within about two standard errors is not a measured effect. One ``--out`` holds any number of
variants: the copies and the default fits are made once, and each variant's fits are named by
the digest of its JSON (listed in ``DIR/settings.json``). Every fit records the code digest
that made it; the report lists the reused fits made by other code (``fits_from_other_code``) and
says so on stderr, since a folder outlives commits.

    .venv/bin/python benchmarks/perturbation_floor.py SCAN [SCAN ...] --out DIR [--copies 3]
        [--res 128] [--variant '{"refine": {"lr_final": 0.05}}'] [--jobs 2] [--json]

SCAN is a scan folder with ground truth (``<object>/uniform25``); per-fit results are kept in
``DIR/fits`` and reused by a rerun (the copies in ``DIR/copies``), so an interrupted run resumes.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
sys.path.insert(0, os.path.dirname(__file__))

import common  # noqa: E402

COLUMNS = ("diff", "spe", "rou", "rou_corr", "nrm", "render", "relight_wide", "light")


def perturbed_copy(scan_dir: Path, dest: Path, eps: float, seed: int) -> Path:
    """``dest/<object>/<scan>``: the object folder of ``scan_dir`` (its ``gt`` too), with every
    fitted frame multiplied by ``1 + eps·N(0, 1)`` where it is not saturated (and kept below the
    saturation level there); written once, atomically (a rerun reuses it)."""
    import numpy as np
    from mi_svbrdf.io.exr import read_exr, write_exr
    from mi_svbrdf.io.scan import load_scan
    scan_dir = Path(scan_dir)
    obj = scan_dir.parent
    final = dest / obj.name / scan_dir.name
    if (dest / obj.name / ".complete").is_file():
        return final
    if (dest / obj.name).exists():
        raise FileExistsError(f"{dest / obj.name}: not a copy this script finished (no .complete); "
                              "remove it or choose another --out")
    tmp = dest / f".{obj.name}.tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    for part in obj.iterdir():
        if part.is_dir() and part.name in ("gt", scan_dir.name):
            shutil.copytree(part, tmp / part.name)
    from mi_svbrdf.imaging import SaturationRule
    keep = SaturationRule().linear          # saturated channels stay saturated (and unchanged)
    rng = np.random.default_rng(seed)
    scan = load_scan(tmp / scan_dir.name)
    for fr in scan.frames:
        path = tmp / scan_dir.name / fr.file
        a = read_exr(path)
        moved = (a * (1.0 + eps * rng.standard_normal(a.shape))).astype(np.float32)
        write_exr(path, np.where(a >= keep, a, np.minimum(moved, np.nextafter(np.float32(keep), np.float32(0)))))
    (tmp / ".complete").write_text(json.dumps({"source": str(scan_dir.resolve()), "eps": eps, "seed": seed}))
    os.replace(tmp, dest / obj.name)
    return final


def fit_one(scan_dir: str, res, iters: tuple, overrides: dict, out_file: str) -> dict:
    """The quick-protocol fit of one scan, its Table 1 errors written to ``out_file`` (JSON)."""
    common.setup(1)
    import time
    from mi_svbrdf.evaluation.errors import result_errors
    from mi_svbrdf.fit.pipeline import fit_scan
    from mi_svbrdf.provenance import code_digest
    from mi_svbrdf.io.scan import load_scan
    scan = load_scan(scan_dir)
    cfg = common.quick_fit_config(res, iters, overrides.get("latent"), overrides.get("refine"),
                                  overrides.get("search"))
    t = time.time()
    res_ = fit_scan(scan, cfg, progress=False)
    out = {"scan": scan_dir, "overrides": overrides, "errors": result_errors(res_, scan),
           "seconds": round(time.time() - t, 1),
           "light_decision": next((r.light_decision for r in res_.records if r.light_decision), None),
           "code": code_digest()}
    tmp = out_file + ".tmp"
    Path(tmp).write_text(json.dumps(out))
    os.replace(tmp, out_file)
    return out


def variant_digest(variant: dict) -> str:
    """12 hex digits naming a ``--variant`` (its fits are ``variant-<digest>__<object>__p<k>.json``)."""
    import hashlib
    return hashlib.sha1(json.dumps(variant, sort_keys=True).encode()).hexdigest()[:12]


def _stats(values):
    import numpy as np
    v = np.asarray([x for x in values if x is not None], np.float64)
    if len(v) == 0:
        return None
    return {"mean": float(v.mean()), "std": float(v.std(ddof=1)) if len(v) > 1 else 0.0, "n": int(len(v))}


def summarise(fits: dict, names: list, objects: list) -> dict:
    """``fits[(name, object, copy)]`` = errors → per object and column the mean and spread over
    the copies, per column the mean over objects and its spread, and the paired variant − default
    difference of the object means with its standard error."""
    import numpy as np
    out = {"per_object": {}, "mean": {}, "paired": {}}
    for name in names:
        per = {}
        for o in objects:
            rows = [e for (n, ob, _), e in fits.items() if n == name and ob == o]
            per[o] = {c: _stats([r[c] for r in rows]) for c in COLUMNS}
        out["per_object"][name] = per
        col = {}
        for c in COLUMNS:
            # spread of the mean over objects: from the per-object spreads over the copies
            st = [per[o][c] for o in objects if per[o][c] is not None]
            if not st:
                continue
            mean = float(np.mean([s["mean"] for s in st]))
            se = float(np.sqrt(sum(s["std"] ** 2 / s["n"] for s in st)) / len(st))
            spread = float(np.sqrt(sum(s["std"] ** 2 for s in st)) / len(st))
            col[c] = {"mean": mean, "std_error": se, "one_fit_spread": spread}
        out["mean"][name] = col
    if len(names) == 2:
        a, b = names
        for c in COLUMNS:
            d = []
            for o in objects:
                sa, sb = out["per_object"][a][o][c], out["per_object"][b][o][c]
                if sa is None or sb is None:
                    continue
                d.append((sb["mean"] - sa["mean"], sa["std"] ** 2 / sa["n"] + sb["std"] ** 2 / sb["n"]))
            if d:
                diff = float(np.mean([x for x, _ in d]))
                se = float(np.sqrt(sum(v for _, v in d)) / len(d))
                base = out["mean"][a][c]["mean"]
                out["paired"][c] = {"difference": diff, "std_error": se,
                                    "relative": diff / abs(base) if base else None,
                                    "z": diff / se if se > 0 else None}
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scans", nargs="+", help="scan folders with ground truth (<object>/uniform25)")
    ap.add_argument("--out", required=True, help="folder for the copies and the per-fit results (resumable)")
    ap.add_argument("--copies", type=int, default=3, help="fits per scan: the scan itself and copies - 1 perturbed")
    ap.add_argument("--eps", type=float, default=1e-6, help="relative size of the frames' perturbation")
    ap.add_argument("--res", type=int, default=None, help="fitting resolution (the quick benchmark: 128)")
    ap.add_argument("--iters", default="1000,1000", help="latent and refinement iterations (the quick protocol's)")
    ap.add_argument("--variant", default=None, help="JSON {\"latent\"|\"refine\"|\"search\": {field: value}}")
    ap.add_argument("--jobs", type=int, default=2, help="fits at a time, one thread each")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    if a.copies < 2:
        ap.error("--copies must be at least 2 (the scan and one perturbed copy)")
    try:
        iters = tuple(int(x) for x in a.iters.split(","))
    except ValueError:
        iters = ()
    if len(iters) != 2 or min(iters) < 0:
        ap.error(f"--iters: two counts, latent and refinement (e.g. 1000,1000), got {a.iters!r}")
    try:
        variant = json.loads(a.variant) if a.variant else None
    except ValueError as e:
        ap.error(f"--variant: not JSON ({e})")
    if variant is not None and (not isinstance(variant, dict) or set(variant) - {"latent", "refine", "search"}):
        ap.error("--variant: a JSON object with the keys latent, refine and/or search")
    if variant is not None:                 # unknown fields fail here, before any copy or fit
        try:
            common.quick_fit_config(a.res, iters, variant.get("latent"), variant.get("refine"),
                                    variant.get("search"))
        except TypeError as e:
            ap.error(f"--variant: {e}")
    for s in a.scans:
        if not (Path(s) / "scan.json").is_file():
            ap.error(f"{s}: not a scan folder (no scan.json)")
    out = Path(a.out)
    for s in a.scans:
        obj = Path(s).resolve().parent
        if out.resolve() == obj or obj in out.resolve().parents:
            ap.error(f"--out {out}: inside the input {obj}; choose a folder outside the scans")
    # one folder serves every variant: the copies and the default fits are shared, each variant's
    # fits are named by its digest
    settings = {"copies": a.copies, "eps": a.eps, "res": a.res, "iters": list(iters)}
    saved = out / "settings.json"
    variants = {}
    if saved.is_file():
        before = json.loads(saved.read_text())
        other = {k: v for k, v in settings.items() if k != "copies" and before.get(k) != v}
        if other:
            ap.error(f"{out}: holds fits made with other settings ({', '.join(sorted(other))}); "
                     "choose another --out")
        variants = before.get("variants") or {}
    vname = None
    if variant is not None:
        vname = "variant-" + variant_digest(variant)
        variants[vname] = variant
    (out / "fits").mkdir(parents=True, exist_ok=True)
    tmp = saved.with_name(".settings.json.tmp")
    tmp.write_text(json.dumps(dict(settings, variants=variants)))
    os.replace(tmp, saved)
    names = ["default"] + ([vname] if variant is not None else [])
    jobs, objects = [], []
    from tqdm import tqdm
    for s in tqdm(a.scans, desc="copies", disable=not sys.stderr.isatty()):
        obj = Path(s).parent.name
        objects.append(obj)
        for k in range(a.copies):
            try:
                scan_k = str(s) if k == 0 else str(perturbed_copy(Path(s), out / "copies" / f"p{k}", a.eps, k))
            except FileExistsError as e:
                ap.error(str(e))
            for name in names:
                f = out / "fits" / f"{name}__{obj}__p{k}.json"
                jobs.append((name, obj, k, scan_k, variant if name == vname else {}, str(f)))
    todo = [j for j in jobs if not Path(j[5]).is_file()]
    if todo:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor, as_completed
        with ProcessPoolExecutor(a.jobs, mp_context=mp.get_context("spawn")) as ex:
            futs = [ex.submit(fit_one, j[3], a.res, iters, j[4], j[5]) for j in todo]
            for fut in tqdm(as_completed(futs), total=len(futs), desc="fits"):
                fut.result()
    stored = {(n, o, k): json.loads(Path(f).read_text()) for n, o, k, _, _, f in jobs}
    fits = {key: v["errors"] for key, v in stored.items()}
    report = summarise(fits, names, objects)
    # reused fits may come from older code (a folder outlives commits): say which, never hide it
    from mi_svbrdf.provenance import code_digest
    now = code_digest()
    older = sorted({f"{n}__{o}__p{k}" for (n, o, k), v in stored.items() if v.get("code") != now})
    report["code"] = now
    report["fits_from_other_code"] = older
    if older:
        print(f"note: {len(older)} of {len(stored)} fits were made by other code than {now} "
              f"(or before fits recorded it), e.g. {older[0]}; rerun them in a new --out to be sure",
              file=sys.stderr)
    report.update(copies=a.copies, eps=a.eps, res=a.res, iters=list(iters), variant=variant, objects=objects,
                  machine=common.machine(), date=common.today())
    if a.json:
        print(json.dumps(report))
    else:
        for name in names:
            print(name, " ".join(f"{c} {v['mean']:.4f}±{v['std_error']:.4f}" for c, v in report["mean"][name].items()))
        for c, v in report["paired"].items():
            z = "-" if v["z"] is None else f"{v['z']:.1f}"
            print(f"variant - default {c}: {v['difference']:+.4f} ± {v['std_error']:.4f} (z {z})")


if __name__ == "__main__":
    main()
