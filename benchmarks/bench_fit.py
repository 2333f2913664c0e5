"""Full-fit timing (issue 5): wall time per stage of ``fit`` on a benchmark scan (25 frames,
256² by default) and the per-iteration cost of each stage. ``--json`` prints one object;
``--write`` updates BENCHMARKS.md.

    .venv/bin/python benchmarks/bench_fit.py [--scan data/synth/00_composed/uniform25]
        [--iters 6000,1000] [--res 256] [--prior FILE] [--latent JSON] [--json] [--write]

``--latent '{"coarse_iterations": 4000}'`` times a coarse-to-fine schedule (any
:class:`LatentConfig` field; ``iterations`` comes from ``--iters``).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
sys.path.insert(0, os.path.dirname(__file__))

import common  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scan", default="data/synth/00_composed/uniform25")
    ap.add_argument("--iters", default="6000,1000")
    ap.add_argument("--res", type=int, default=None)
    ap.add_argument("--init", default="geometry")
    ap.add_argument("--prior", default=None, help="auto-encoder weights (default: shipped)")
    ap.add_argument("--latent", default="{}", help="LatentConfig fields as JSON (e.g. coarse_iterations)")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--write", action="store_true")
    a = ap.parse_args(argv)
    common.setup(2)
    from mi_svbrdf.fit.run import parse_iters
    from mi_svbrdf.fit.latent import LatentConfig
    from mi_svbrdf.fit.pipeline import FitConfig, fit_scan
    from mi_svbrdf.fit.refine import RefineConfig
    from mi_svbrdf.io.scan import load_scan
    li, ri = parse_iters(a.iters)
    scan = load_scan(a.scan)
    lat = LatentConfig(**{**json.loads(a.latent), "iterations": li})
    cfg = FitConfig(init=a.init, resolution=a.res, prior=a.prior, latent=lat,
                    refine=RefineConfig(iterations=ri))
    t = time.perf_counter()
    res = fit_scan(scan, cfg, progress=not a.json)
    total = time.perf_counter() - t
    stages = {r.name: {"iterations": r.iterations, "seconds": r.seconds,
                       "ms_per_iter": 1000 * r.seconds / max(r.iterations, 1)} for r in res.records}
    out = {"total_s": total, "seconds": res.seconds, "stages": stages, "frames": len(res.frame_indices),
           "res": res.camera.width, "iters": [li, ri], "machine": common.machine(),
           "load_average": common.load_average(), "date": common.today(), "peak_rss_mb": common.peak_rss_mb(),
           "prior": a.prior or "shipped", "latent": json.loads(a.latent)}
    lat, ref = stages.get("latent"), stages.get("refine")
    if lat and ref and "latent_coarse" not in stages:
        # what a 6000 + 1000 fit costs at the measured per-iteration rates (labelled as such)
        out["projected_full_protocol_s"] = (6000 * lat["ms_per_iter"] + 1000 * ref["ms_per_iter"]) / 1000 + \
            sum(v for k, v in res.seconds.items() if k not in ("latent", "refine"))
    if a.json:
        print(json.dumps(out, default=float))
    else:
        print(json.dumps(out, indent=1, default=float))
    if a.write:
        rows = "\n".join(f"| {k} | {v['iterations']} | {v['seconds']:.1f} s | {v['ms_per_iter']:.1f} ms |"
                         for k, v in stages.items())
        other = ", ".join(f"{k} {v:.1f} s" for k, v in res.seconds.items() if k not in stages)
        proj = out.get("projected_full_protocol_s")
        res_flag = f" --res {a.res}" if a.res else ""
        prior_flag = f" --prior {a.prior}" if a.prior else ""
        latent_flag = f" --latent '{a.latent}'" if json.loads(a.latent) else ""
        cmd = (f".venv/bin/python benchmarks/bench_fit.py --scan {a.scan} --iters {a.iters}{res_flag}"
               f"{prior_flag}{latent_flag} --write")
        body = f"""Command: `{cmd}`
— {out['date']}, {out['machine']}, load average at the end {out['load_average']}.
Scan `{a.scan}` ({out['frames']} frames, fitted at {out['res']}²), init `{a.init}`. Total {total:.1f} s ({other}).

| stage | iterations | seconds | per iteration |
|---|---|---|---|
{rows}
""" + (f"\nThis is the full protocol (6000 + 1000 iterations), run: {total / 60:.1f} minutes of wall time; "
       f"target ≤ 4 minutes (issue 14).\n" if [li, ri] == [6000, 1000] and "latent_coarse" not in stages else
       f"\nAt these per-iteration rates a full-protocol fit (6000 + 1000 iterations) would take "
       f"{proj / 60:.1f} minutes (projected from the measured rates, not run); "
       f"target ≤ 4 minutes (issue 14).\n" if proj else "")
        common.update_benchmarks_md(f"Full fit (`benchmarks/bench_fit.py`, {out['res']}²)", body)
    return out


if __name__ == "__main__":
    main()
