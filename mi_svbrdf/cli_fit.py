"""``mi-svbrdf fit``, ``evaluate``, ``render`` and ``demo``: the CLI side of the pipeline.

Long work runs only after every input check has passed; results are written atomically; an
interrupted fit leaves its checkpoints in ``.<RESULT>.partial/`` for ``--resume``.
"""
from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import numpy as np


def parse_iters(text: str) -> tuple[int, int]:
    """``"6000,1000"`` → (latent, refine) iterations."""
    try:
        parts = [int(x) for x in str(text).split(",")]
    except ValueError:
        raise ValueError(f"--iters {text!r}: expected two integers 'LATENT,REFINE'") from None
    if len(parts) != 2 or min(parts) < 0:
        raise ValueError(f"--iters {text!r}: expected two non-negative integers 'LATENT,REFINE'")
    return parts[0], parts[1]


def parse_vec3(text: str, name: str) -> np.ndarray:
    try:
        v = np.array([float(x) for x in text.split(",")])
    except ValueError:
        v = np.zeros(0)
    if v.shape != (3,) or not np.isfinite(v).all():
        raise ValueError(f"{name} {text!r}: expected 'x,y,z'")
    return v


def build_fit_config(args):
    from .fit.pipeline import FitConfig
    from .fit.latent import LatentConfig
    from .fit.refine import RefineConfig
    latent, refine = parse_iters(args.iters)
    return FitConfig(init=args.init, frames=args.frames, known_lights=args.known_lights,
                     resolution=args.res, distance=args.distance, prior=args.prior,
                     latent=LatentConfig(iterations=latent), refine=RefineConfig(iterations=refine))


def add_fit_args(p):
    p.add_argument("--frames", type=int, default=None, metavar="K",
                   help="pick K key frames by k-means (default: use every frame)")
    p.add_argument("--known-lights", action="store_true", help="use the scan's light positions (fixed)")
    p.add_argument("--iters", default="6000,1000", metavar="LATENT,REFINE",
                   help="iterations of the latent and refinement stages (default 6000,1000)")
    p.add_argument("--res", type=int, default=None, metavar="R", help="fit at width R (integer downscale)")
    p.add_argument("--init", default="auto",
                   help="initializer: auto (geometry if the scan has a mesh/depth, else learned) | "
                        "geometry | learned | image")
    p.add_argument("--distance", type=float, default=None,
                   help="camera-to-object distance for --init image (default: the camera's)")
    p.add_argument("--prior", default=None, help="auto-encoder weights (default: shipped)")
    p.add_argument("--variant", default="llvm_ad_rgb", help="Mitsuba variant (default llvm_ad_rgb)")
    p.add_argument("--threads", type=int, default=0, help="Dr.Jit/torch threads (0: all cores)")


def _setup(args):
    from .cli import set_variant
    mi = set_variant(args.variant)
    if getattr(args, "threads", 0):
        import drjit as dr
        import torch
        dr.set_thread_count(args.threads)
        torch.set_num_threads(args.threads)
    return mi


def run_fit(scan_path, out, config, overwrite=False, resume=False, progress=True, quiet=False):
    """Fit ``scan_path`` into the result folder ``out``; returns (FitResult, out)."""
    from .fit.pipeline import fit_scan
    from .io.result import write_result
    from .io.scan import load_scan
    out = Path(out)
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out}: result exists; pass --overwrite to replace it")
    scan = load_scan(scan_path)
    state = out.parent / f".{out.name}.partial"
    if state.exists() and not resume:
        shutil.rmtree(state)
    state.mkdir(parents=True, exist_ok=True)
    try:
        res = fit_scan(scan, config, progress=progress, state_dir=state)
    except KeyboardInterrupt:
        print(f"\ninterrupted: checkpoints kept in {state}; rerun with --resume to continue",
              file=sys.stderr)
        raise
    extra = {}
    if scan.gt:
        extra["errors"] = result_errors(res, scan)
    write_result(res, out, overwrite=overwrite, extra_summary=extra)
    shutil.rmtree(state, ignore_errors=True)
    if not quiet:
        total = sum(res.seconds.values())
        print(f"wrote {out} ({total:.1f} s: " + ", ".join(f"{k} {v:.1f} s" for k, v in res.seconds.items()) + ")")
        if extra.get("errors"):
            print("errors vs ground truth: " + json.dumps({k: (round(v, 4) if v is not None else None)
                                                           for k, v in extra["errors"].items()}))
    return res, out


def result_errors(res, scan, renders_est=None, test=None) -> dict:
    """Table 1 metrics of a fit against the scan's ground truth (at the fit resolution)."""
    from . import metrics
    from .fit.lights import area_downsample
    gt = scan.load_gt()
    f = scan.camera.width // res.camera.width
    g = {}
    for k, v in gt.items():
        v = np.asarray(v, np.float32)
        v = v if v.ndim == 3 else v[..., None]
        v = area_downsample(v[None], f)[0] if f > 1 else v
        if "normal" in k:
            v = v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-8)
        g[k] = v
    mask = res.mask & (np.linalg.norm(g["normal"], axis=-1) > 0.5)
    if scan.mask is not None:
        m = scan.load_mask()
        if f > 1:
            m = area_downsample(m[None, ..., None].astype(np.float32), f)[0, ..., 0] > 0.99
        mask &= m
    out = {"diff": metrics.map_rmse(res.maps["diffuse"], g["diffuse"], mask),
           "rou": metrics.map_rmse(res.maps["roughness"][..., 0], g["roughness"][..., 0], mask),
           "spe": metrics.map_rmse(res.maps["specular"], g["specular"], mask),
           "nrm": metrics.normal_error_deg(res.maps["normal"], g["normal"], mask),
           "render": None, "light": None}
    gl = scan.lights()
    if gl is not None:
        out["light"] = metrics.light_error(res.lights, gl[res.frame_indices])
    if scan.test:
        out["render"] = test_render_error(res, scan, mask, f)
    return out


def test_render_error(res, scan, mask, factor, maps=None) -> float:
    """Render RMSE of the fitted model under the scan's test lights (images clipped to [0, 1])."""
    from . import metrics
    from .fit.lights import area_downsample
    from .fit.pipeline import _Arrays
    from .render import SVBRDFMaps, load_geometry, render_images, trace_gbuffer
    imgs, lights = scan.load_test()
    if factor > 1:
        imgs = area_downsample(imgs, factor)
    m = maps if maps is not None else res.maps
    scene = load_geometry(mesh=_Arrays(*res.geometry))
    gb = trace_gbuffer(scene, res.camera)
    sv = SVBRDFMaps.from_images(gb, m["diffuse"], m["specular"], m["roughness"][..., 0],
                                m["detail_normal"], np.where(gb.mask[..., None], m["base_normal"], [0, 0, 1.0]))
    est = np.clip(render_images(scene, gb, sv, lights, res.intensity, True), 0, 1)
    return metrics.render_rmse(est, np.clip(imgs, 0, 1), mask)


# ------------------------------------------------------------------------------ commands
def cmd_fit(sub):
    p = sub.add_parser("fit", help="fit SVBRDF maps, normals and lights to a scan folder")
    p.add_argument("scan", help="scan folder (with scan.json) or scan.json")
    p.add_argument("--out", required=True, help="result folder")
    add_fit_args(p)
    p.add_argument("--resume", action="store_true", help="continue an interrupted fit from its checkpoints")
    p.add_argument("--overwrite", action="store_true", help="replace an existing result folder")
    p.add_argument("--quiet", action="store_true", help="no progress bars")

    def run(a):
        cfg = build_fit_config(a)          # validates --iters before any work
        if Path(a.out).exists() and not a.overwrite:
            raise FileExistsError(f"{a.out}: result exists; pass --overwrite to replace it")
        _setup(a)
        run_fit(a.scan, a.out, cfg, overwrite=a.overwrite, resume=a.resume, progress=not a.quiet)
    p.set_defaults(func=run)


def cmd_render(sub):
    p = sub.add_parser("render", help="relight a fit result with a point light or an environment map")
    p.add_argument("result", help="result folder written by 'fit'")
    p.add_argument("--light", default=None, metavar="X,Y,Z", help="point light position")
    p.add_argument("--intensity", type=float, default=None, help="light intensity (default: the fitted one)")
    p.add_argument("--envmap", default=None, help="environment map (EXR/HDR) instead of a point light")
    p.add_argument("--spp", type=int, default=64)
    p.add_argument("--out", required=True, help="output image (.png or .exr)")
    p.add_argument("--variant", default="llvm_ad_rgb")

    def run(a):
        from .io.exr import write_exr, write_png
        res = Path(a.result)
        if not (res / "scene.xml").is_file():
            raise FileNotFoundError(f"{res}: not a fit result (no scene.xml)")
        if a.light is None and a.envmap is None:
            raise ValueError("give --light X,Y,Z or --envmap FILE")
        light = parse_vec3(a.light, "--light") if a.light else None
        if a.envmap and not Path(a.envmap).is_file():
            raise FileNotFoundError(f"--envmap {a.envmap}: file not found")
        _setup(a)
        img = relight(res, light=light, envmap=a.envmap, intensity=a.intensity, spp=a.spp)
        out = Path(a.out)
        (write_exr if out.suffix.lower() == ".exr" else write_png)(out, img)
        print(f"wrote {out}")
    p.set_defaults(func=run)


def relight(result_dir, light=None, envmap=None, intensity=None, spp=64):
    """Render a result folder with Mitsuba (``direct`` + point light, or ``path`` + envmap)."""
    import mitsuba as mi
    result_dir = Path(result_dir)
    lj = json.loads((result_dir / "lights.json").read_text())
    I = float(intensity if intensity is not None else lj["intensity"])
    if envmap is None:
        scene = mi.load_file(str(result_dir / "scene.xml"), lx=float(light[0]), ly=float(light[1]),
                             lz=float(light[2]), intensity=I, spp=spp)
        return mi.render(scene).numpy()
    scene = mi.load_file(str(result_dir / "scene.xml"), spp=spp)
    params = {"type": "scene", "integrator": {"type": "path", "max_depth": 4},
              "sensor": scene.sensors()[0], "emitter": {"type": "envmap", "filename": str(envmap)}}
    for i, s in enumerate(scene.shapes()):
        params[f"shape{i}"] = s
    return mi.render(mi.load_dict(params), spp=spp).numpy()


def cmd_demo(sub):
    p = sub.add_parser("demo", help="the bundled default: generate a small scan and fit it")
    p.add_argument("--out", default="out", help="output folder (scan/ and result/ inside)")
    p.add_argument("--res", type=int, default=128, help="resolution of the demo scan")
    p.add_argument("--iters", default="1500,300", help="latent,refine iterations")
    p.add_argument("--variant", default="llvm_ad_rgb")
    p.add_argument("--threads", type=int, default=0)

    def run(a):
        from .fit.pipeline import FitConfig
        from .fit.latent import LatentConfig
        from .fit.refine import RefineConfig
        latent, refine = parse_iters(a.iters)
        _setup(a)
        from .synth.generate import generate_scan
        out = Path(a.out)
        scan_dir = out / "scan"
        if not (scan_dir / "scan.json").is_file():
            print(f"generating the default scan (seed 0, {a.res}x{a.res}) in {scan_dir}")
            generate_scan(0, scan_dir, res=a.res, kind="composed")
        cfg = FitConfig(latent=LatentConfig(iterations=latent), refine=RefineConfig(iterations=refine))
        run_fit(scan_dir, out / "result", cfg, overwrite=True)
        print(f"look at {out / 'result' / 'sheet.png'} (inputs, maps, renders, relit)")
    p.set_defaults(func=run)


def cmd_evaluate(sub):
    from .evaluate import cmd_evaluate as add
    add(sub)


COMMANDS = [cmd_fit, cmd_render, cmd_demo, cmd_evaluate]
