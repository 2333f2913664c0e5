"""Init-row figures (Table 1's columns diff, rou, spe, nrm) of initializers on benchmark objects.

:func:`evaluate` (the command ``python -m mi_svbrdf.cli.init_eval [--res 128] [--objects 0-20]
[--init learned,image]``) renders each benchmark object's collocated image exactly as
``generate_set("benchmark", seed=0)`` does (same seeds, same exposure, LDR clip), runs each
initializer with the object's mask and flash intensity (what a benchmark scan gives), and returns
per-object rows and the means.
"""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from mi_svbrdf.io.atomic import atomic_write


def benchmark_case(index: int, res: int = 128):
    """``(InitInputs, gt maps, name)`` of benchmark object ``index`` at ``res``.

    Needs an active Mitsuba variant.
    """
    from dataclasses import replace
    from mi_svbrdf.initializers.builtin import InitInputs
    from mi_svbrdf.synth import protocol as P
    from mi_svbrdf.synth.generate import GenerateConfig, ldr, make_object, render, set_objects
    items = dict(set_objects("benchmark"))
    if index not in items:
        raise ValueError(f"benchmark object index must be in 0..{len(items) - 1}, got {index}")
    cfg = GenerateConfig()
    cfg = replace(cfg, protocol=replace(cfg.protocol, res=int(res)))
    obj = make_object(0, items[index], cfg, index=index)
    cam = obj.gb.camera
    col = ldr(render(obj, P.collocated_light(cam)[None], config=cfg))[0]
    ii = InitInputs(collocated=col, camera=cam, mask=obj.gb.mask, intensity=obj.intensity)
    return ii, obj.gt, obj.name


def init_metrics(result, gt: dict, mask) -> dict:
    """diff / rou / spe RMSE and the normal error (deg) of an InitResult against ground truth."""
    from mi_svbrdf.evaluation.metrics import svbrdf_metrics
    m = svbrdf_metrics(result.maps(), gt, mask)
    return {"diff": m["diffuse_rmse"], "rou": m["roughness_rmse"], "spe": m["specular_rmse"],
            "nrm": m["normal_deg"]}


def evaluate(indices, res: int = 128, inits=("learned", "image"), configs: dict | None = None,
             progress: bool = True) -> dict:
    """Per-object and mean Init rows ``{"objects": [...], "mean": {init: row}}``."""
    from mi_svbrdf.initializers.builtin import initialize
    configs = configs or {}
    rows = []
    for i in indices:
        ii, gt, name = benchmark_case(i, res)
        row = {"index": int(i), "name": name}
        for init in inits:
            t = time.time()
            r = initialize(init, ii, configs.get(init))
            row[init] = init_metrics(r, gt, ii.mask)
            row[init]["seconds"] = time.time() - t
        rows.append(row)
        if progress:
            print(name, "  ".join(f"{k}: " + " ".join(f"{c} {row[k][c]:.4f}" for c in
                                                      ("diff", "rou", "spe", "nrm"))
                                  for k in inits), flush=True)
    mean = {k: {c: float(np.mean([r[k][c] for r in rows])) for c in
                ("diff", "rou", "spe", "nrm", "seconds")} for k in inits}
    return {"res": res, "objects": rows, "mean": mean}


# ----------------------------------------------------------------------------------- real photos
#: The shipped real collocated photos (``Ninput.png`` + ``Nmask.png``, see their SOURCES.md).
REAL_DIR = Path(__file__).resolve().parents[3] / "data" / "real_flash"


def real_photos(folder=None) -> list:
    """``[(name, linear image (H, W, 3), bool mask (H, W))]`` of the real photos, by number."""
    from mi_svbrdf.io.exr import read_ldr, read_mask
    folder = Path(folder or REAL_DIR)
    files = sorted(folder.glob("*input.png"), key=lambda f: int(f.name[:-len("input.png")]))
    if not files:
        raise FileNotFoundError(f"{folder}: no *input.png photos")
    return [(f.name[:-len("input.png")], read_ldr(f),
             read_mask(folder / f.name.replace("input", "mask"))) for f in files]


def run_real(fov_deg: float = 60.0, config=None, folder=None) -> list:
    """``[(name, image, InitResult, camera)]``: the ``learned`` initializer on every real photo
    (mask given, intensity unknown, an assumed horizontal fov)."""
    from mi_svbrdf.initializers.builtin import InitInputs
    from mi_svbrdf.initializers.learned.initializer import init_learned
    from mi_svbrdf.render.camera import Camera
    out = []
    for name, img, mask in real_photos(folder):
        h, w = mask.shape
        cam = Camera(fov_deg, w, h, (0.0, 0.0, 2.0), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0))
        out.append((name, img, init_learned(InitInputs(img, cam, mask=mask), config), cam))
    return out


def real_sheet(path, results=None, config=None) -> Path:
    """Contact sheet PNG: per real photo, photo | base normal | depth | k_d | α | k_s."""
    from matplotlib.figure import Figure      # no pyplot: no global backend or figure state
    from mi_svbrdf.initializers.learned.data import camera_frame
    from mi_svbrdf.io.exr import linear_to_srgb
    results = results or run_real(config=config)
    cols = ["photo", "normal (camera)", "depth", "k_d", "α", "k_s"]
    fig = Figure(figsize=(1.5 * len(cols), 1.5 * len(results)))
    axes = fig.subplots(len(results), len(cols))
    srgb = lambda a: np.clip(linear_to_srgb(np.clip(a, 0, 1).astype(np.float32)), 0, 1)
    for j, (name, img, r, cam) in enumerate(results):
        m = r.mask
        ncam = r.base_normal @ camera_frame(cam).T
        d = r.depth
        lo, hi = np.percentile(d[m], 1), np.percentile(d[m], 99) + 1e-6
        ims = [srgb(img), np.where(m[..., None], 0.5 + 0.5 * ncam, 0),
               np.where(m, np.clip((hi - d) / (hi - lo), 0, 1), 0),
               srgb(np.where(m[..., None], r.diffuse, 0)), np.where(m, r.roughness, 0),
               srgb(np.where(m[..., None], r.specular, 0))]
        for c, im in enumerate(ims):
            ax = axes[j, c]
            ax.imshow(im, cmap="gray" if im.ndim == 2 else None, vmin=0, vmax=1)
            ax.set_xticks([])
            ax.set_yticks([])
            if j == 0:
                ax.set_title(cols[c], fontsize=8)
        axes[j, 0].set_ylabel(name, fontsize=8)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=80))
    return path
