"""Prior benchmark (issue 14): reconstruction (encode -> decode) of held-out procedural materials
at 256², 128² and 64², for one or more weights, beside the trivial baseline (each material's mean
maps, flat normal) and the weights' own PCA code; and the leave-one-component-out table.

    .venv/bin/python benchmarks/bench_prior.py [--json] [--weights NAME=FILE ...]
        [--count 100] [--lofo DIR] [--lofo-count 40]

Sets (seeds never used in training, which starts at 1e9; validation uses 9e8):

* ``mix``: the training mix (:func:`mi_svbrdf.synth.composed.generate_training_material`),
  seeds 777000 + i, at each resolution (the same seeds at a lower resolution: denser features);
* ``families``: the 8 original families (:func:`generate_material`), seeds 777000 + i, 256²
  (the first prior's held-out set);
* with ``--lofo DIR`` (a folder with ``<component>/prior.pt`` trained with
  ``train-prior --exclude-component <component>`` and ``none/prior.pt`` trained with nothing
  excluded, same budget): for each component, materials that contain it (``require``), seeds
  778000 + i at 128², reconstructed by the model that never saw it, by the same-budget control
  and by every ``--weights``.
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

KEYS = ("diffuse_rmse", "specular_rmse", "roughness_rmse", "normal_deg", "chroma_ratio")


def _load(path):
    from mi_svbrdf.prior.autoencoder import load_checkpoint, load_prior
    from mi_svbrdf.prior.evaluate import PCABaseline
    ck = load_checkpoint(path)
    pca = PCABaseline.from_dict(ck["extra"]["pca"]) if "pca" in ck.get("extra", {}) else None
    return load_prior(path), pca


def _row(r: dict) -> str:
    return " | ".join(f"{r[k]:.4f}" if k != "normal_deg" else f"{r[k]:.2f}°" for k in KEYS)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--weights", nargs="+", default=None, metavar="NAME=FILE",
                    help="weights to compare (default: shipped=the shipped weights)")
    ap.add_argument("--count", type=int, default=100)
    ap.add_argument("--res", type=int, nargs="+", default=[256, 128, 64])
    ap.add_argument("--lofo", default=None)
    ap.add_argument("--lofo-count", type=int, default=40)
    ap.add_argument("--threads", type=int, default=2)
    a = ap.parse_args(argv)
    common.setup(a.threads, torch_threads=True)
    from mi_svbrdf.prior.autoencoder import DEFAULT_WEIGHTS, material_to_tensor
    from mi_svbrdf.prior.evaluate import evaluate_tensors
    from mi_svbrdf.synth.composed import COMPONENTS, generate_composed, generate_training_material
    from mi_svbrdf.synth.materials import generate_material
    weights = dict(w.split("=", 1) for w in (a.weights or [f"shipped={DEFAULT_WEIGHTS}"]))
    models = {k: _load(v) for k, v in weights.items()}
    t0 = time.time()
    out = {"sets": {}, "lofo": {}, "weights": {k: str(v) for k, v in weights.items()}}
    sets = {f"mix {r}": [material_to_tensor(generate_training_material(777000 + i, r)) for i in range(a.count)]
            for r in a.res}
    sets["families 256"] = [material_to_tensor(generate_material(777000 + i, 256)) for i in range(a.count)]
    for name, ts in sets.items():
        out["sets"][name] = {k: evaluate_tensors(ts, m, pca) for k, (m, pca) in models.items()}
    if a.lofo:
        from pathlib import Path
        control = _load(Path(a.lofo) / "none" / "prior.pt")
        for c in COMPONENTS:
            f = Path(a.lofo) / c / "prior.pt"
            if not f.is_file():
                continue
            ts = [material_to_tensor(generate_composed(778000 + i, 128, require=c)) for i in range(a.lofo_count)]
            row = {"without": evaluate_tensors(ts, _load(f)[0]), "control": evaluate_tensors(ts, control[0])}
            for k, (m, _) in models.items():
                row[k] = evaluate_tensors(ts, m)
            out["lofo"][c] = row
    out.update(seconds=time.time() - t0, machine=common.machine(), date=common.today(),
               load_average=common.load_average(), count=a.count)
    if a.json:
        print(json.dumps(out))
        return out
    print("| set | model | k_d | k_s | α | n_d | chroma |\n|---|---|---|---|---|---|---|")
    for name, per in out["sets"].items():
        first = next(iter(per.values()))
        for k, r in per.items():
            print(f"| {name} | {k} | {_row(r)} |")
            if "pca" in r:
                print(f"| {name} | {k}'s PCA | {_row(r['pca'])} |")
        print(f"| {name} | trivial | {_row(first['trivial'])} |")
    if out["lofo"]:
        print("\n| component (materials with it, 128²) | model | k_d | k_s | α | n_d | chroma |")
        print("|---|---|---|---|---|---|---|")
        for c, row in out["lofo"].items():
            for k, r in row.items():
                print(f"| {c} | {k} | {_row(r)} |")
            print(f"| {c} | trivial | {_row(row['without']['trivial'])} |")
    return out


if __name__ == "__main__":
    main()
