"""Time to accuracy of the latent stage: one Table 1 cell (its settings exactly as ``mi-svbrdf
evaluate`` makes them, full protocol or ``--quick``) fitted with the latent stage stopped after
N iterations and with learning-rate variants, each followed by the cell's own refinement. Compare
the rows with the cell's 6000-iteration result (``docs/table1_full/runs``,
``benchmarks/full_table.py``), or, with ``--quick``, with the quick table's cells (N = 1000).

    .venv/bin/python benchmarks/latent_schedule.py data/synth 11_composed --mode Opt_2 \\
        --iters 1500,3000 [--lr 3e-3] [--lr-final 0.05] [--beta1 0.9] [--threads 1] [--quick] [--json]

Every N is a separate fit from the start (a cosine decay depends on N); they share one
specular start search (:mod:`mi_svbrdf.fit.start_cache`, in a temporary folder), which is the
same for every N. One line per fit, and with ``--json`` one object ``{N: {"row": metrics,
"latent_seconds": s}}`` on the last line.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
sys.path.insert(0, str(Path(__file__).resolve().parent))

import common  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("data", help="folder of the benchmark set (mi-svbrdf generate --set benchmark)")
    ap.add_argument("object", help="object folder inside it, e.g. 11_composed")
    ap.add_argument("--mode", default="Opt_2", choices=("Opt_1", "Opt_2", "Opt_3"))
    ap.add_argument("--iters", default="1000,2000,3000", help="comma-separated latent iterations N")
    ap.add_argument("--lr", type=float, default=1e-3, help="LatentConfig.lr (default the paper's 1e-3)")
    ap.add_argument("--lr-final", type=float, default=1.0, help="LatentConfig.lr_final (1: constant)")
    ap.add_argument("--beta1", type=float, default=0.5, help="Adam β1 of the latent stage (the paper: 0.5)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--quick", action="store_true",
                    help="the quick protocol's cell (128², refinement 1000) instead of the full protocol's")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    try:
        ns = [int(x) for x in a.iters.split(",")]
    except ValueError:
        ap.error(f"--iters {a.iters!r}: expected comma-separated integers")
    scan_dir = Path(a.data) / a.object / ("dense400" if a.mode == "Opt_3" else "uniform25")
    if not (scan_dir / "scan.json").is_file():
        ap.error(f"{scan_dir}: no scan.json (generate the set first: mi-svbrdf generate --set benchmark)")
    common.setup(a.threads)
    from mi_svbrdf.evaluation.errors import result_errors
    from mi_svbrdf.evaluation.table1 import EvalConfig, cell_spec
    from mi_svbrdf.fit.pipeline import fit_scan
    from mi_svbrdf.io.scan import load_scan
    import tempfile
    ec = EvalConfig.quick(out=os.devnull) if a.quick else EvalConfig(out=os.devnull)
    _, fc, _ = cell_spec(str(scan_dir), ec, a.mode, 25 if a.mode == "Opt_3" else None)
    scan = load_scan(scan_dir)
    out = {}
    with tempfile.TemporaryDirectory(prefix="latent_schedule_") as starts:
        for n in ns:
            c = replace(fc, latent=replace(fc.latent, iterations=n, lr=a.lr, lr_final=a.lr_final, beta1=a.beta1))
            t = time.time()
            res = fit_scan(scan, c, progress=not a.json, start_cache=starts)
            row = result_errors(res, scan)
            if a.mode == "Opt_1":
                row["light"] = None
            out[n] = {"row": row, "latent_seconds": res.seconds.get("latent"), "seconds": time.time() - t}
            print(f"{a.object} {a.mode} N={n} lr={a.lr:g} lr_final={a.lr_final:g} beta1={a.beta1:g}: " +
                  " ".join(f"{k} {v:.4f}" for k, v in row.items() if v is not None), flush=True)
    if a.json:
        print(json.dumps(out, default=float))


if __name__ == "__main__":
    main()
