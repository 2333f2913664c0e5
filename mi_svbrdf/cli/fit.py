"""``mi-svbrdf fit``, ``render`` and ``demo``: their flags, and the calls into the library
(:mod:`mi_svbrdf.fit.run` fits and writes the result, :func:`mi_svbrdf.io.result.relight` renders
one).

Long work runs only after every input check has passed; results are written atomically; an
interrupted fit leaves its checkpoints in ``.<RESULT>.partial/`` for ``--resume``.
"""
from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np

from ..fit.run import MAX_ITERS, parse_iters
from .common import check_variant, setup, warn_threads


def iters_type(text):
    """argparse ``type`` of ``--iters`` (refused at parse time)."""
    import argparse
    try:
        return parse_iters(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e).split(": ", 1)[-1]) from None


def build_fit_config(args):
    from ..fit.pipeline import FitConfig
    from ..fit.latent import LatentConfig
    from ..fit.refine import RefineConfig
    from ..fit.sharing import SharingConfig
    from ..fit.alpha_check import AlphaCheckConfig
    latent, refine = parse_iters(args.iters)
    return FitConfig(alpha_check=AlphaCheckConfig(enabled=not getattr(args, "no_alpha_check", False)),
                     init=args.init, frames=args.frames, known_lights=args.known_lights,
                     resolution=args.res, distance=args.distance, prior=args.prior,
                     saturated=args.saturated, shadows=getattr(args, "shadows", FitConfig.shadows),
                     latent=LatentConfig(iterations=latent, coarse_iterations=getattr(args, "coarse", 0),
                                         coarse_factor=getattr(args, "coarse_factor", LatentConfig.coarse_factor)),
                     refine=RefineConfig(iterations=refine, sharing=SharingConfig(materials=args.share)))


def add_accuracy_args(p):
    """``--share K`` and ``--saturated``: how the refinement treats k_s and α and clipped pixels."""
    from .common import number_arg
    from ..fit.sharing import SharingConfig
    number_arg(p, "--share", lo=0, hi=64, default=SharingConfig.materials, metavar="K",
               help="share k_s and α between the pixels of K basis materials in the refinement "
                    f"(default {SharingConfig.materials}; 0: per pixel)")
    p.add_argument("--saturated", default="censor", choices=("censor", "drop"),
                   help="saturated pixels: keep them as one-sided terms (censor, default) or drop them")


def add_fit_args(p):
    from .common import number_arg, threads_arg
    number_arg(p, "--frames", lo=1, hi=100000, default=None, metavar="K",
               help="pick K key frames by k-means (default: use every frame)")
    p.add_argument("--known-lights", action="store_true", help="use the scan's light positions (fixed)")
    add_accuracy_args(p)
    p.add_argument("--iters", default="6000,1000", metavar="LATENT,REFINE", type=iters_type,
                   help="iterations of the latent and refinement stages "
                        f"(default 6000,1000; allowed: each in [0, {MAX_ITERS}])")
    from ..fit.latent import LatentConfig
    number_arg(p, "--coarse", lo=0, hi=MAX_ITERS, default=0, metavar="N",
               help="first run N latent iterations at 1/F of the resolution (with the light and specular "
                    "searches there), then the LATENT iterations of --iters at full resolution from that "
                    "fit (a coarse-to-fine schedule; default 0: off)")
    number_arg(p, "--coarse-factor", lo=2, hi=16, default=LatentConfig.coarse_factor, metavar="F",
               help=f"downsampling factor of --coarse (default {LatentConfig.coarse_factor}; F must leave a width "
                    "that divides the scan's)")
    number_arg(p, "--res", lo=8, hi=16384, default=None, metavar="R",
               help="fit at width R; must divide the scan's width (never rounded)")
    p.add_argument("--init", default="auto",
                   help="initializer: auto (geometry if the scan has a mesh/depth, else learned) | "
                        "geometry | learned | image")
    number_arg(p, "--distance", kind=float, lo=0, lo_open=True, hi=1e6, default=None,
               help="camera-to-object distance for --init image (default: the camera's)")
    p.add_argument("--prior", default=None, help="auto-encoder weights (default: shipped)")
    from ..fit.pipeline import SHADOW_POLICIES, FitConfig
    p.add_argument("--shadows", default=FitConfig.shadows, choices=SHADOW_POLICIES,
                   help="cast shadows: auto (only from the scan's own mesh or depth, never from a surface "
                        "the initializer estimated; default) | on | off")
    p.add_argument("--no-alpha-check", action="store_true",
                   help="skip the roughness check after the refinement (one more refinement, from narrow "
                        "lobes, that tells where the frames support the fitted roughness: confidence.exr's B); "
                        "the maps are the same either way")
    p.add_argument("--variant", default="llvm_ad_rgb", help="Mitsuba variant (default llvm_ad_rgb)")
    threads_arg(p)


# ------------------------------------------------------------------------------ commands
def cmd_fit(sub):
    p = sub.add_parser("fit", help="fit SVBRDF maps, normals and lights to a scan folder")
    p.add_argument("scan", help="scan folder (with scan.json) or scan.json")
    p.add_argument("--out", required=True, help="result folder")
    add_fit_args(p)
    p.add_argument("--resume", action="store_true",
                   help="continue an interrupted fit from its checkpoints (refused when the scan or a "
                        "setting changed since)")
    p.add_argument("--restart", action="store_true",
                   help="discard the checkpoints of an interrupted fit and start over")
    p.add_argument("--overwrite", action="store_true",
                   help="replace an existing result folder (only one that mi-svbrdf wrote)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.add_argument("--check", action="store_true",
                   help="only check the scan (every file it names, every frame), the flags and --out, "
                        "then exit (0: the fit would start)")

    def run(a):
        from ..fit.run import check_fit_inputs, check_output, check_resume_flags, run_fit
        from ..io.scan import load_scan
        check_resume_flags(a.resume, a.restart)
        cfg = build_fit_config(a)
        scan = load_scan(a.scan)           # every check before the variant and any long work
        check_output(scan, cfg, a.out, overwrite=a.overwrite, resume=a.resume, restart=a.restart)
        if a.check:
            check_variant(a.variant)
            warn_threads(a)
            inputs = check_fit_inputs(scan, cfg, a.out, resume=a.resume, restart=a.restart,
                                      overwrite=a.overwrite)
            print(f"ok: {scan.root} can be fitted into {a.out} ({len(inputs.frames)} frames at "
                  f"{inputs.camera.width}x{inputs.camera.height})")
            return
        setup(a)
        run_fit(a.scan, a.out, cfg, overwrite=a.overwrite, resume=a.resume, restart=a.restart,
                progress=not a.quiet)
    p.set_defaults(func=run)


def cmd_render(sub):
    p = sub.add_parser("render", help="relight a fit result with a point light or an environment map")
    p.add_argument("result", help="result folder written by 'fit'")
    from .common import number_arg, vec3_type
    p.add_argument("--light", default=None, metavar="X,Y,Z", type=vec3_type, help="point light position")
    number_arg(p, "--intensity", kind=float, lo=0, lo_open=True, default=None,
               help="light intensity (default: the fitted one)")
    p.add_argument("--envmap", default=None, help="environment map (EXR/HDR) instead of a point light")
    number_arg(p, "--spp", lo=1, hi=1 << 16, default=64, help="samples per pixel")
    p.add_argument("--out", required=True, help="output image (.png or .exr)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace an existing --out image (only one that mi-svbrdf wrote)")
    p.add_argument("--variant", default="llvm_ad_rgb")

    def run(a):
        from .common import check_image_out
        from ..io.exr import check_render, write_exr, write_png
        from ..io.result import check_envmap, check_render_light, check_result_files, check_result_folder, relight
        res = check_result_folder(a.result, needs="scene.xml")
        if a.light is None and a.envmap is None:
            raise ValueError("give --light X,Y,Z or --envmap FILE")
        if a.envmap and (a.light is not None or a.intensity is not None):
            raise ValueError("--envmap lights the object by the environment map alone: drop "
                             f"{'--light' if a.light is not None else '--intensity'} (a point light "
                             "and an environment map are not combined)")
        light = np.asarray(a.light, np.float64) if a.light else None
        if a.envmap:
            check_envmap(a.envmap)
        out = Path(a.out)
        check_image_out(out, inputs=[res, a.envmap], overwrite=a.overwrite, command="render")
        check_result_files(res)
        if light is not None:
            check_render_light(res, light)
        setup(a)
        img = relight(res, light=light, envmap=a.envmap, intensity=a.intensity, spp=a.spp)
        check_render(out, img, "render", "--envmap" if a.envmap else "--intensity")
        (write_exr if out.suffix.lower() == ".exr" else write_png)(out, img, command="render")
        print(f"wrote {out}")
    p.set_defaults(func=run)


def cmd_demo(sub):
    p = sub.add_parser("demo", help="the bundled default: generate a small scan and fit it")
    p.add_argument("--out", default="out", help="output folder (scan/ and result/ inside)")
    from .common import number_arg, threads_arg
    number_arg(p, "--res", lo=16, hi=8192, default=128, help="resolution of the demo scan")
    p.add_argument("--iters", default="1500,300", type=iters_type, help="latent,refine iterations")
    p.add_argument("--overwrite", action="store_true",
                   help="replace an earlier demo in --out (its scan is generated again when --res differs)")
    p.add_argument("--variant", default="llvm_ad_rgb")
    threads_arg(p)

    def run(a):
        from ..fit.pipeline import FitConfig
        from ..fit.latent import LatentConfig
        from ..fit.refine import RefineConfig
        from ..fit.run import run_fit
        from ..io import guard
        latent, refine = parse_iters(a.iters)
        out = guard.check_output(a.out, command="demo", into=True, recognise=_is_demo_folder, nest=False)
        setup(a)
        from ..synth.generate import generate_scan
        guard.make_dir(out)
        if not (out / guard.MARKER).is_file():
            guard.write_marker(out, "demo")
        scan_dir = out / "scan"
        width = _scan_width(scan_dir) if (scan_dir / "scan.json").is_file() else None
        earlier = (str(out / "result") if (out / "result").exists() else
                   f"{scan_dir}, made at --res {width}" if width not in (None, a.res) else "")
        if earlier and not a.overwrite:
            raise guard.OutputError(f"--out {out}: holds an earlier demo ({earlier}); pass --overwrite to replace it, "
                                    "or name a new --out")
        if a.overwrite and width not in (None, a.res):
            if not guard.is_tool_output(scan_dir):
                raise guard.OutputError(f"{scan_dir}: was not written by mi-svbrdf; name another --out")
            shutil.rmtree(scan_dir)             # the demo's own scan, made at another --res
        if not (scan_dir / "scan.json").is_file():
            if scan_dir.exists() and not guard.is_tool_output(scan_dir) and any(scan_dir.iterdir()):
                raise guard.OutputError(f"{scan_dir}: exists and was not written by mi-svbrdf; "
                                        "name another --out")
            print(f"generating the default scan (seed 0, {a.res}x{a.res}) in {scan_dir}")
            generate_scan(0, scan_dir, res=a.res, kind="composed")
        cfg = FitConfig(latent=LatentConfig(iterations=latent), refine=RefineConfig(iterations=refine))
        run_fit(scan_dir, out / "result", cfg, overwrite=True, restart=True, command="demo")
        print(f"look at {out / 'result' / 'sheet.png'} (inputs, maps, renders, relit)")
    p.set_defaults(func=run)


def _scan_width(scan_dir):
    from ..io.scan import load_scan
    try:
        return int(load_scan(scan_dir).camera.width)
    except (OSError, ValueError):
        return None


def _is_demo_folder(folder) -> bool:
    """A demo folder written before markers existed: only ``scan/`` and ``result/`` inside."""
    names = {p.name for p in Path(folder).iterdir() if not p.name.startswith(".")}
    return bool(names) and names <= {"scan", "result"}


COMMANDS = [cmd_fit, cmd_render, cmd_demo]
