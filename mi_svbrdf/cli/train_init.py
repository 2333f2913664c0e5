"""``mi-svbrdf train-init``: render the sample cache (if needed) and train the learned initializer.

Imports are lazy (no torch until the command runs), so ``mi-svbrdf --help`` stays instant.
"""
from __future__ import annotations


#: The fewest ``--samples``: one half-resolution batch (``InitTrainConfig.batch_half``; not
#: imported, so that ``--help`` needs no torch).
MIN_SAMPLES = 16


def is_cache_folder(folder) -> bool:
    """A sample cache written before markers existed: nothing but ``poolSEED_NNNN.npz`` shards."""
    import re
    from pathlib import Path
    names = [p.name for p in Path(folder).iterdir() if not p.name.startswith(".")]
    return bool(names) and all(re.fullmatch(r"pool\d+_\d{4}\.npz", n) for n in names)


def add_train_init(sub):
    """Add the ``train-init`` sub-command to an argparse sub-parsers object."""
    p = sub.add_parser("train-init", help="train the learned single-image initializer on synthetic "
                                          "collocated scans")
    from .common import number_arg, threads_arg
    number_arg(p, "--minutes", kind=float, lo=0, lo_open=True, default=55.0, help="training budget (default 55)")
    number_arg(p, "--seed", lo=0, default=0, help="torch / batch seed (default 0)")
    number_arg(p, "--samples", lo=MIN_SAMPLES, default=2000, help="training samples (default 2000; at least "
               "one batch)")
    p.add_argument("--cache", default="logs/init_cache", help="sample cache folder")
    p.add_argument("--overwrite", action="store_true",
                   help="replace an existing --out checkpoint (only weights that train-init wrote)")
    p.add_argument("--out", default=None, help="checkpoint (default: the shipped weights' path)")
    p.add_argument("--log-dir", default="logs/train_init", help="loss curve, sheet, history.json")
    threads_arg(p, default=1, help="torch threads (default 1)")
    p.add_argument("--no-generate", action="store_true",
                   help="train on the cached samples only (error if there are none)")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--variant", default="llvm_ad_rgb", help="Mitsuba variant for the cache")

    def run(a):
        from pathlib import Path
        from mi_svbrdf.initializers.learned.model import DEFAULT_WEIGHTS
        from mi_svbrdf.initializers.learned.train import (InitTrainConfig, check_train_paths, ensure_cache,
                                                           train_init)
        from mi_svbrdf.io import guard
        from .common import check_weights_out
        check_weights_out(a.out or str(DEFAULT_WEIGHTS), "train-init", "mi_svbrdf.init_net/1",
                          overwrite=a.overwrite)
        guard.check_output(a.cache, command="train-init", into=True, recognise=is_cache_folder,
                           flag="--cache")
        guard.check_output(a.log_dir, command="train-init", into=True, recognise=guard.is_log_folder,
                           flag="--log-dir")
        cfg = InitTrainConfig(minutes=a.minutes, seed=a.seed, samples=a.samples, cache=a.cache,
                              out=a.out or str(DEFAULT_WEIGHTS), log_dir=a.log_dir,
                              threads=a.threads, progress=not a.no_progress)
        check_train_paths(cfg, generate=not a.no_generate)     # a refusal writes nothing
        guard.make_dir(a.log_dir)
        if not (Path(a.log_dir) / guard.MARKER).is_file():
            guard.write_marker(a.log_dir, "train-init")
        guard.make_dir(a.cache)
        if not (Path(a.cache) / guard.MARKER).is_file():
            guard.write_marker(a.cache, "train-init")
        if not a.no_generate:
            from .common import set_variant
            set_variant(a.variant)
            ensure_cache(cfg, progress=not a.no_progress)
        s = train_init(cfg)
        v = s["final_val"]
        print(f"trained {s['steps']} steps in {s['train_seconds'] / 60:.1f} min on {s['samples']} "
              f"samples; wrote {s['out']}; held-out normal {v['normal_deg']:.2f} deg (flat "
              f"{v['flat_normal_deg']:.2f}), raw kd {v['diffuse_rmse']:.4f} "
              f"ks {v['specular_rmse']:.4f} alpha {v['roughness_rmse']:.4f}")
    p.set_defaults(func=run)
