"""How much of a scan's roughness pattern its frames can give back at all: the refinement started
at the ground truth, with the lights known and held, once as it is (``truth``) and once with
the true α replaced by its mean over the object (``flat_alpha``: every other map still at the
truth). What ``flat_alpha`` recovers of the α pattern (its Pearson correlation with the truth,
``rou_corr``) bounds what a fit that knows far less (no maps, no lights) can recover from the same
frames; ``truth`` shows whether the data holds the pattern once it is there.

    .venv/bin/python benchmarks/alpha_floor.py SCAN [SCAN ...] [--res 128] [--iters 1000]
        [--share K] [--threads 2] [--json]

SCAN: a scan folder with ground truth and a mesh (``data/wild/<object>/uniform25``,
``data/synth/<object>/uniform25``). ``--share``: basis materials of the refinement (default:
the fit's own, :class:`mi_svbrdf.fit.refine.RefineConfig`; 0 = per pixel). ``--json`` prints one
object ``{scan: {variant: row}}``.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
sys.path.insert(0, str(Path(__file__).resolve().parent))

import common  # noqa: E402


def floor_rows(scan_dir, res: int, iters: int, share) -> dict:
    """``{"truth": row, "flat_alpha": row}`` for one scan (see the module's docstring)."""
    import numpy as np
    from mi_svbrdf.fit.refine import RefineConfig, refine
    from mi_svbrdf.fit.sharing import SharingConfig
    scan, inp, prob, gt, L, _ = common.truth_start(scan_dir, res)
    gb = prob.gbuffer
    m = gb.mask
    alpha = gt["roughness"][..., 0]
    rc = RefineConfig(iterations=iters, optimize_lights=False)
    if share is not None:
        rc = RefineConfig(iterations=iters, optimize_lights=False, sharing=SharingConfig(materials=share))
    rows = {}
    for name, a0 in (("truth", alpha), ("flat_alpha", np.full_like(alpha, float(alpha[m].mean())))):
        t = time.time()
        fit = refine(prob, common.truth_maps(gb, gt, a0), L, rc, progress=False)
        rows[name] = {**common.map_errors(fit.maps.to_images(gb), gt, m),
                      "alpha_std_truth": float(alpha[m].std()),
                      "loss_start": float(fit.record.losses[0]), "loss_end": float(fit.record.losses[-1]),
                      "seconds": round(time.time() - t, 1)}
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scans", nargs="+")
    ap.add_argument("--res", type=int, default=128)
    ap.add_argument("--iters", type=int, default=1000)
    ap.add_argument("--share", type=int, default=None)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    common.setup(a.threads)
    out = {}
    for s in a.scans:
        out[s] = floor_rows(s, a.res, a.iters, a.share)
        if not a.json:
            for k, row in out[s].items():
                print(f"{s} {k}: " + ", ".join(f"{c} {row[c]:.4g}" for c in ("diff", "rou", "spe", "rou_corr", "nrm")),
                      flush=True)
    if a.json:
        print(json.dumps({"what": "alpha_floor", "res": a.res, "iters": a.iters, "share": a.share,
                          "machine": common.machine(), "date": time.strftime("%Y-%m-%d"), "rows": out}, indent=1))


if __name__ == "__main__":
    main()
