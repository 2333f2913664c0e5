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

from ..evaluation.errors import gt_at_fit_resolution, result_errors  # noqa: F401  (also the old mi_svbrdf.cli_fit name)
from ..io.result import is_legacy_result
from ..io.scan import check_resolution, scan_inputs  # noqa: F401  (re-exported)
from .common import setup


#: Upper bound of each --iters count (a typo guard: 10^6 iterations are days of fitting).
MAX_ITERS = 1_000_000


def parse_iters(text) -> tuple[int, int]:
    """``"6000,1000"`` → (latent, refine) iterations."""
    if isinstance(text, tuple):
        return text
    try:
        parts = [int(x) for x in str(text).split(",")]
    except ValueError:
        raise ValueError(f"--iters {text!r}: expected two integers 'LATENT,REFINE'") from None
    if len(parts) != 2 or min(parts) < 0 or max(parts) > MAX_ITERS:
        raise ValueError(f"--iters {text!r}: expected two integers 'LATENT,REFINE' in [0, {MAX_ITERS}]")
    return parts[0], parts[1]


def iters_type(text):
    """argparse ``type`` of ``--iters`` (refused at parse time)."""
    import argparse
    try:
        return parse_iters(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e).split(": ", 1)[-1]) from None


def parse_vec3(text: str, name: str) -> np.ndarray:
    try:
        v = np.array([float(x) for x in text.split(",")])
    except ValueError:
        v = np.zeros(0)
    if v.shape != (3,) or not np.isfinite(v).all():
        raise ValueError(f"{name} {text!r}: expected 'x,y,z'")
    return v


def build_fit_config(args):
    from ..fit.pipeline import FitConfig
    from ..fit.latent import LatentConfig
    from ..fit.refine import RefineConfig
    from ..fit.sharing import SharingConfig
    latent, refine = parse_iters(args.iters)
    return FitConfig(init=args.init, frames=args.frames, known_lights=args.known_lights,
                     resolution=args.res, distance=args.distance, prior=args.prior,
                     saturated=args.saturated, shadows=getattr(args, "shadows", FitConfig.shadows),
                     latent=LatentConfig(iterations=latent),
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
    number_arg(p, "--res", lo=8, hi=16384, default=None, metavar="R",
               help="fit at width R; must divide the scan's width (never rounded)")
    p.add_argument("--init", default="auto",
                   help="initializer: auto (geometry if the scan has a mesh/depth, else learned) | "
                        "geometry | learned | image")
    number_arg(p, "--distance", kind=float, lo=0, lo_open=True, default=None,
               help="camera-to-object distance for --init image (default: the camera's)")
    p.add_argument("--prior", default=None, help="auto-encoder weights (default: shipped)")
    from ..fit.pipeline import SHADOW_POLICIES, FitConfig
    p.add_argument("--shadows", default=FitConfig.shadows, choices=SHADOW_POLICIES,
                   help="cast shadows: auto (only from the scan's own mesh or depth, never from a surface "
                        "the initializer estimated; default) | on | off")
    p.add_argument("--variant", default="llvm_ad_rgb", help="Mitsuba variant (default llvm_ad_rgb)")
    threads_arg(p)


#: Settings of a fit named by their flag in ``--resume`` messages.
RESUME_FLAGS = {"frames": "--frames", "resolution": "--res", "init": "--init",
                "known_lights": "--known-lights", "prior": "--prior", "distance": "--distance",
                "latent.iterations": "--iters (latent)", "refine.iterations": "--iters (refine)",
                "shadows": "--shadows"}


def check_checkpoints(scan, config, out, resume=False, restart=False, overwrite=False) -> dict:
    """Refuse to reuse or silently drop the checkpoints ``.OUT.partial`` of an interrupted fit:
    ``resume`` needs their fingerprint to match (the message names what differs), and without
    ``resume``, ``restart`` or ``overwrite`` they are kept and the run refused. Returns the
    current fingerprint."""
    from ..io import fingerprint, guard
    state = guard.partial_dir(out)
    fp = fingerprint.of_scan(scan, settings=config.to_dict())
    has_ckpt = state.is_dir() and any(p.name != fingerprint.FILENAME for p in state.iterdir())
    if has_ckpt and resume and not restart:
        fingerprint.check(state, fp, flags=RESUME_FLAGS)
    elif has_ckpt and not (restart or overwrite):
        raise FileExistsError(f"{state}: checkpoints of an interrupted fit into {out}; pass --resume to "
                              "continue it or --restart to start over")
    return fp


def prepare_state(scan, out, config, resume=False, restart=False, overwrite=False) -> Path:
    """The checkpoint folder ``.OUT.partial`` of a fit into ``out``, checked for ``--resume``.

    Leftovers of dead runs (``.OUT.tmp-*``) are removed. Existing checkpoints are reused only
    with ``resume`` and when their fingerprint (scan files, settings) matches; ``restart`` or
    ``overwrite`` start over; without any of the three, checkpoints are kept and the run refused.
    """
    from ..io import fingerprint, guard
    state = guard.partial_dir(out)
    fp = check_checkpoints(scan, config, out, resume, restart, overwrite)
    guard.clean_leftovers(out, keep_partial=resume and not restart)
    state.mkdir(parents=True, exist_ok=True)
    fingerprint.save(state, fp)
    return state


def check_fit_inputs(scan, config, out, resume=False, restart=False, overwrite=False):
    """Every check a fit makes before its long work, without fitting or writing anything, in
    the fit's order (:func:`mi_svbrdf.fit.pipeline.preflight`: the frames, the collocated image,
    mask, depth and mesh, ``--known-lights``, ``--init``, the prior and initializer weights), then
    the checkpoints ``--resume`` would use. Returns the prepared
    :class:`~mi_svbrdf.fit.pipeline.FitInputs`."""
    from ..fit.pipeline import preflight
    inputs, _ = preflight(scan, config)
    check_checkpoints(scan, config, out, resume, restart, overwrite)
    return inputs


class FitInterrupted(KeyboardInterrupt):
    """Ctrl-C during a fit; the message says where the checkpoints are."""


def run_fit(scan_path, out, config, overwrite=False, resume=False, progress=True, quiet=False,
            restart=False, command="fit"):
    """Fit ``scan_path`` into the result folder ``out``; returns (FitResult, out).

    Every check (output guard, ``--res``, ``--resume`` fingerprint) runs before any long work.
    Once the fit is done, its result is written whatever happens to the optional extras (the
    errors against ground truth are skipped with a warning if they fail).
    """
    from ..io import lock
    out = Path(out)
    with lock.hold(out, command=command):      # one writer per output and checkpoint folder
        return _run_fit(scan_path, out, config, overwrite, resume, progress, quiet, restart, command)


def _run_fit(scan_path, out, config, overwrite, resume, progress, quiet, restart, command):
    from .. import interrupts
    from ..fit.pipeline import fit_scan
    from ..io import guard
    from ..io.result import write_result
    from ..io.scan import load_scan
    scan = load_scan(scan_path)
    guard.check_output(out, inputs=scan_inputs(scan) + ([config.prior] if config.prior else []),
                       overwrite=overwrite, resume=resume, command=command, recognise=is_legacy_result)
    check_resolution(scan, config.resolution)
    state = prepare_state(scan, out, config, resume=resume, restart=restart, overwrite=overwrite)
    try:
        res = fit_scan(scan, config, progress=progress, state_dir=state)
    except BaseException as e:
        kept = not _drop_if_empty(state)
        if isinstance(e, KeyboardInterrupt) or (isinstance(e, Exception) and interrupts.seen()):
            if not kept:
                raise FitInterrupted("interrupted before the first checkpoint; nothing was kept") from None
            raise FitInterrupted(f"interrupted: checkpoints kept in {state}; rerun the same command "
                                 "with --resume to continue") from None
        raise
    extra, gt = {}, None
    if scan.gt:
        try:
            extra["errors"] = result_errors(res, scan)
            gt = gt_at_fit_resolution(res, scan)
        except (KeyboardInterrupt, SystemExit):
            raise
        except Exception as e:
            print(f"warning: errors against the ground truth skipped ({type(e).__name__}: {e})",
                  file=sys.stderr)
    try:
        write_result(res, out, overwrite=overwrite, extra_summary=extra, command=command,
                     marker_info={"scan": str(Path(scan.root).resolve())}, gt=gt)
    except KeyboardInterrupt:
        raise FitInterrupted(f"interrupted while writing {out}: the fit is saved in {state}; rerun the "
                             "same command with --resume to write it") from None
    except Exception:
        print(f"note: the fit is saved in {state}; rerun the same command with --resume to write "
              "the result", file=sys.stderr)
        raise
    shutil.rmtree(state, ignore_errors=True)
    if not quiet:
        total = sum(res.seconds.values())
        print(f"wrote {out} ({total:.1f} s: " + ", ".join(f"{k} {v:.1f} s" for k, v in res.seconds.items()) + ")")
        if extra.get("errors"):
            from ..io.atomic import json_text
            print("errors vs ground truth: " + json_text({k: (round(v, 4) if v is not None else None)
                                                         for k, v in extra["errors"].items()}))
    return res, out


def _drop_if_empty(state: Path) -> bool:
    """Remove a checkpoint folder that holds nothing but its fingerprint; True if removed."""
    try:
        if state.is_dir() and all(p.name == "fingerprint.json" for p in state.iterdir()):
            shutil.rmtree(state, ignore_errors=True)
            return True
    except OSError:
        pass
    return not state.exists()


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
        from ..io import guard
        from ..io.scan import load_scan
        cfg = build_fit_config(a)
        scan = load_scan(a.scan)           # every check before the variant and any long work
        guard.check_output(a.out, inputs=scan_inputs(scan) + ([cfg.prior] if cfg.prior else []),
                           overwrite=a.overwrite, resume=a.resume, command="fit", recognise=is_legacy_result)
        check_resolution(scan, cfg.resolution)
        check_checkpoints(scan, cfg, a.out, a.resume, a.restart, a.overwrite)
        if a.check:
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
        from ..io.exr import write_exr, write_png
        res = Path(a.result)
        if not (res / "scene.xml").is_file():
            raise FileNotFoundError(f"{res}: not a fit result (no scene.xml)")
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
        setup(a)
        img = relight(res, light=light, envmap=a.envmap, intensity=a.intensity, spp=a.spp)
        (write_exr if out.suffix.lower() == ".exr" else write_png)(out, img, command="render")
        print(f"wrote {out}")
    p.set_defaults(func=run)


def check_envmap(path):
    """Refuse an ``--envmap`` that is missing or not a readable EXR/HDR image (cheap)."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"--envmap {p}: file not found")
    if p.suffix.lower() not in (".exr", ".hdr", ".rgbe", ".pfm", ".png", ".jpg", ".jpeg"):
        raise ValueError(f"--envmap {p}: expected an .exr or .hdr image")
    if p.suffix.lower() == ".exr":
        from ..io.exr import read_exr
        read_exr(p)
    else:
        import cv2
        if cv2.imread(str(p), cv2.IMREAD_UNCHANGED) is None:
            raise ValueError(f"--envmap {p}: not a readable image")


def check_result_files(result_dir):
    """Refuse a result folder with a missing or unreadable map, mesh or lights.json (naming it)."""
    from ..io.exr import read_exr
    from ..io.result import MAP_FILES
    d = Path(result_dir)
    for k in MAP_FILES:
        m = read_exr(d / f"{k}.exr")                   # ImageError names the file
        if not np.isfinite(m).all():
            n = int((~np.isfinite(m)).any(-1).sum())
            raise ValueError(f"{d / (k + '.exr')}: {n} texels are NaN or Inf; cannot render them "
                             "(refit the scan: fit --overwrite)")
    lj = d / "lights.json"
    try:
        v = json.loads(lj.read_text())["intensity"]
        float(v)
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise ValueError(f"{lj}: missing or malformed ({type(e).__name__}: {e})") from None
    if not (d / "object.ply").is_file():
        raise FileNotFoundError(f"{d / 'object.ply'}: file not found (not a complete fit result)")


def relight(result_dir, light=None, envmap=None, intensity=None, spp=64):
    """Render a result folder with Mitsuba (``direct`` + point light, or ``path`` + envmap)."""
    import mitsuba as mi
    from .common import load_scene_file
    result_dir = Path(result_dir)
    lj = json.loads((result_dir / "lights.json").read_text())
    I = float(intensity if intensity is not None else lj["intensity"])
    if envmap is None:
        scene = load_scene_file(mi, result_dir / "scene.xml", lx=float(light[0]), ly=float(light[1]),
                                lz=float(light[2]), intensity=I, spp=spp)
        return mi.render(scene).numpy()
    scene = load_scene_file(mi, result_dir / "scene.xml", spp=spp)
    params = {"type": "scene", "integrator": {"type": "path", "max_depth": 4},
              "sensor": scene.sensors()[0], "emitter": {"type": "envmap", "filename": str(envmap)}}
    for i, s in enumerate(scene.shapes()):
        params[f"shape{i}"] = s
    try:
        scene = mi.load_dict(params)
    except Exception as e:
        raise ValueError(f"--envmap {envmap}: Mitsuba cannot load it: {' '.join(str(e).split())}") from None
    return mi.render(scene, spp=spp).numpy()


def cmd_demo(sub):
    p = sub.add_parser("demo", help="the bundled default: generate a small scan and fit it")
    p.add_argument("--out", default="out", help="output folder (scan/ and result/ inside)")
    from .common import number_arg, threads_arg
    number_arg(p, "--res", lo=16, hi=8192, default=128, help="resolution of the demo scan")
    p.add_argument("--iters", default="1500,300", type=iters_type, help="latent,refine iterations")
    p.add_argument("--variant", default="llvm_ad_rgb")
    threads_arg(p)

    def run(a):
        from ..fit.pipeline import FitConfig
        from ..fit.latent import LatentConfig
        from ..fit.refine import RefineConfig
        from ..io import guard
        latent, refine = parse_iters(a.iters)
        out = guard.check_output(a.out, command="demo", into=True, recognise=_is_demo_folder)
        setup(a)
        from ..synth.generate import generate_scan
        guard.make_dir(out)
        if not (out / guard.MARKER).is_file():
            guard.write_marker(out, "demo")
        scan_dir = out / "scan"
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


def _is_demo_folder(folder) -> bool:
    """A demo folder written before markers existed: only ``scan/`` and ``result/`` inside."""
    names = {p.name for p in Path(folder).iterdir() if not p.name.startswith(".")}
    return bool(names) and names <= {"scan", "result"}


COMMANDS = [cmd_fit, cmd_render, cmd_demo]
