"""``mi-svbrdf evaluate``: the synthetic benchmark (:mod:`mi_svbrdf.evaluation.table1`)."""
from __future__ import annotations

from pathlib import Path

from ..evaluation.table1 import (EvalConfig, failed_markdown, init_rows, init_rows_markdown, run_evaluation,
                                 table_markdown)
from ..io.atomic import json_text, write_text
from .common import setup, threads_arg


def _is_eval_folder(folder) -> bool:
    """An evaluation folder written before markers existed (its tables, figures and runs/)."""
    known = {"runs", "table1.md", "table1.json", "fig6.png", "fig8.png", "init_rows.md", "init_rows.json"}
    names = {p.name for p in Path(folder).iterdir() if not p.name.startswith(".")}
    return bool(names) and names <= known


def cmd_evaluate(sub):
    p = sub.add_parser("evaluate", help="run the synthetic benchmark: Table 1, Fig. 6 and Fig. 8")
    p.add_argument("--set", default="benchmark", choices=("benchmark", "mini", "wild"),
                   help="benchmark (Table 1), mini, or wild: the out-of-distribution set, never tuned on "
                        "(mi_svbrdf.synth.wild; lights unknown, with and without the specular search)")
    p.add_argument("--quick", action="store_true", help="the 2-core protocol (about 30 minutes)")
    p.add_argument("--data", default=None,
                   help="scan folder (missing scans are generated; default data/synth, data/wild for --set wild)")
    p.add_argument("--out", default="eval", help="output folder")
    p.add_argument("--init", default="image", help="initializer: image | geometry | learned")
    p.add_argument("--no-fig8", action="store_true", help="skip the Fig. 8 sweep over k")
    p.add_argument("--init-rows", action="store_true",
                   help="only the Init row of every initializer (no optimisation; fast)")
    p.add_argument("--objects", default=None, help="comma-separated object indices")
    p.add_argument("--json", action="store_true", help="print the table as JSON on the last line")
    p.add_argument("--keep-maps", action="store_true",
                   help="also keep each cell's fitted maps as runs/<object>/<cell>.npz")
    p.add_argument("--no-share-starts", action="store_true",
                   help="run every cell's specular start search anew instead of reusing a stored one "
                        "with the same inputs from <out>/starts (the same results; for timing)")
    p.add_argument("--variant", default="llvm_ad_rgb")
    p.add_argument("--prior", default=None, metavar="FILE",
                   help="auto-encoder weights of the latent stage (default: the shipped prior; e.g. "
                        "mi_svbrdf/prior/weights/prior_v2.pt; with --ray on other machines the file "
                        "must exist there at the same path)")
    threads_arg(p, help="Dr.Jit/torch threads of each fit (0: 1 per unit when several run at once, as by "
                        "default one per core in local workers, or with --ray; all cores in-process with "
                        "--jobs 1). Given, the cells run one after another in-process unless --jobs says otherwise")
    from .cluster import add_cluster_args
    from .fit import add_accuracy_args
    add_cluster_args(p, auto_jobs=True)
    add_accuracy_args(p)

    def run(a):
        import contextlib
        from .common import lock_output
        data = a.data or ("data/wild" if a.set == "wild" else "data/synth")
        with contextlib.ExitStack() as stack:
            lock_output(data, "evaluate", stack, flag="--data")    # missing scans are generated there
            return _run(a)

    def _run(a):
        from .cluster import check_cluster_args, executor_from_args, unit_threads
        from ..io import guard
        check_cluster_args(a)
        if a.set == "wild":
            return _run_wild(a)
        a.data = a.data or "data/synth"
        from ..synth.generate import is_set_folder, set_objects
        kw = dict(set=a.set, data=a.data, out=a.out, init=a.init, fig8=not a.no_fig8,
                  progress=not a.json, keep_maps=a.keep_maps, share=a.share, saturated=a.saturated,
                  prior=a.prior, share_starts=not a.no_share_starts)
        if a.prior is not None:
            from ..prior.autoencoder import load_checkpoint
            load_checkpoint(a.prior)      # missing or unreadable: an error naming it, before any work
        n = len(set_objects(a.set))
        if a.objects:
            try:
                kw["objects"] = tuple(int(x) for x in a.objects.split(","))
            except ValueError:
                raise ValueError(f"--objects {a.objects!r}: expected comma-separated integers") from None
            bad = [i for i in kw["objects"] if not 0 <= i < n]
            if bad:
                raise ValueError(f"--objects {a.objects!r}: the set {a.set!r} has objects 0..{n - 1}, got {bad[0]}")
        cfg = EvalConfig.quick(**kw) if a.quick else EvalConfig(**kw)
        guard.check_output(cfg.data, command="evaluate", into=True, recognise=is_set_folder, flag="--data",
                           commands=("generate", "evaluate"))
        guard.check_output(cfg.out, inputs=[cfg.data], command="evaluate", into=True,
                           recognise=_is_eval_folder)
        guard.make_dir(cfg.out)
        if not (Path(cfg.out) / guard.MARKER).is_file():
            guard.write_marker(cfg.out, "evaluate")
        setup(a)
        if a.init_rows:
            rows = init_rows(cfg)
            out = Path(cfg.out)
            out.mkdir(parents=True, exist_ok=True)
            # one table per object set: a run with other --objects adds its own, never replaces one
            stem = "init_rows" + ("" if cfg.objects is None else "_objects-" + "-".join(map(str, cfg.objects)))
            write_text(out / f"{stem}.json", json_text(rows, indent=1, default=float))
            write_text(out / f"{stem}.md", init_rows_markdown(rows))
            print(init_rows_markdown(rows))
            print(f"wrote {cfg.out}/{stem}.md, {stem}.json")
            if a.json:
                print(json_text({"init_rows": rows}, default=float))
            return
        with executor_from_args(a) as ex:
            res = run_evaluation(cfg, ex, variant=a.variant, threads=unit_threads(a))
        print(table_markdown(res["rows"]) + failed_markdown(res["failed"]))
        print(f"wrote {cfg.out}/" + ", ".join(["table1.md", "table1.json", *res.get("figures", [])]))   # what it drew
        if a.json:
            print(json_text({"rows": res["rows"], "failed": res["failed"]}))
        if res["failed"]:                  # as fit-batch: a failed unit is exit 2, named above
            import sys
            from ..evaluation.table1 import failed_advice
            print(f"error: {failed_advice(res['failed'])}", file=sys.stderr)
            return 2
        return 0
    p.set_defaults(func=run)


def _run_wild(a):
    """``evaluate --set wild``."""
    from ..evaluation.wild import WildEvalConfig, run_wild
    from ..io import guard
    objects = None
    if a.objects:
        try:
            objects = tuple(int(x) for x in a.objects.split(","))
        except ValueError:
            raise ValueError(f"--objects {a.objects!r}: expected comma-separated integers") from None
    if a.ray is not None or a.quick or a.init_rows or a.prior is not None:
        raise ValueError("--set wild: runs on this machine (in-process or --jobs N local workers) at the quick "
                         "protocol (128², 1000 + 1000) with the shipped prior; --ray, --quick, --init-rows and "
                         "--prior do not apply")
    cfg = WildEvalConfig(data=a.data or "data/wild", out=a.out if a.out != "eval" else "eval_wild",
                         init=a.init, objects=objects, progress=not a.json)
    guard.check_output(cfg.data, command="evaluate", into=True, flag="--data", commands=("generate", "evaluate"))
    guard.check_output(cfg.out, inputs=[cfg.data], command="evaluate", into=True)
    guard.make_dir(cfg.out)
    if not (Path(cfg.out) / guard.MARKER).is_file():
        guard.write_marker(cfg.out, "evaluate")
    setup(a)
    from .cluster import executor_from_args, unit_threads
    with executor_from_args(a) as ex:
        res = run_wild(cfg, ex, variant=a.variant, threads=unit_threads(a))
    from ..evaluation.wild import wild_markdown
    print(wild_markdown(res))
    print(f"wrote {cfg.out}/wild.md, wild.json")
    if a.json:
        print(json_text({"rows": res["rows"], "means": res["means"]}))
    return 0
