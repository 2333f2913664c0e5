"""The ``mi-svbrdf`` command line.

Each sub-command is declared by one ``_cmd_<name>(sub)`` function that adds its parser and sets
``func``; the work itself lives in the library modules, which the notebooks call too. Imports are
lazy so that ``mi-svbrdf --help`` is instant. The CLI, unlike the library, picks the Mitsuba
variant (``--variant``, default ``llvm_ad_rgb``).
"""
from __future__ import annotations

import argparse
import os
import sys

from .common import (MAX_THREADS, Parser, check_image_out, describe_range,  # noqa: F401  (re-exported)
                     number_arg, param_type, set_variant, threads_arg, vec3_type)


#: The most samples per pixel ``render`` and ``render-scene`` take.
SPP_MAX = 1 << 16


def _variant_arg(p):
    p.add_argument("--variant", default="llvm_ad_rgb", help="Mitsuba variant (default llvm_ad_rgb)")


def _cmd_render_scene(sub):
    p = sub.add_parser("render-scene", help="render a Mitsuba scene XML (with the svbrdf plugins registered)")
    p.add_argument("scene", help="scene XML file")
    p.add_argument("--out", required=True, help="output image (.exr or .png)")
    number_arg(p, "--spp", lo=1, hi=SPP_MAX, default=None,
               help="samples per pixel (default: the scene's own sample count, e.g. --param spp=N of a "
                    "result's scene.xml, 64 by default)")
    p.add_argument("--param", action="append", default=[], metavar="NAME=VALUE", type=param_type,
                   help="override an XML <default> (repeatable)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace an existing --out image (only one that mi-svbrdf wrote)")
    _variant_arg(p)

    def run(a):
        from pathlib import Path
        from ..render.scene_file import load_scene_file, scene_files
        scene_file = Path(a.scene)
        if scene_file.is_dir():
            raise FileNotFoundError(f"{scene_file}: is a folder, not a scene file (name its .xml file, "
                                    "e.g. a result's scene.xml)")
        if not scene_file.is_file():
            raise FileNotFoundError(f"{scene_file}: scene file not found")
        out = Path(a.out)
        check_image_out(out, inputs=[scene_file, *scene_files(scene_file, dict(a.param))], overwrite=a.overwrite,
                        command="render-scene")
        mi = set_variant(a.variant)
        from mi_svbrdf.io.exr import check_render, write_exr, write_png
        scene = load_scene_file(mi, scene_file, **dict(a.param))
        spp = a.spp
        if spp is None:                  # the scene's own sampler (its $spp, --param spp=N)
            spp = int(scene.sensors()[0].sampler().sample_count())
            if not 1 <= spp <= SPP_MAX:
                raise ValueError(f"{scene_file}: the scene's sampler takes {spp} samples per pixel "
                                 f"({', '.join(f'{k}={v}' for k, v in a.param if k == 'spp') or 'its default'}); "
                                 f"give 1 to {SPP_MAX} (--param spp=N or --spp N)")
        img = check_render(out, mi.render(scene, spp=spp).numpy(), "render-scene", "the scene's emitters and --param")
        (write_exr if out.suffix.lower() == ".exr" else write_png)(out, img, command="render-scene")
        print(f"wrote {out}")
    p.set_defaults(func=run)


def _cmd_materials(sub):
    p = sub.add_parser("materials", help="draw procedural SVBRDF materials (contact sheet, map folders, histograms)")
    number_arg(p, "--count", lo=1, hi=100000, default=16, help="number of materials (default 16)")
    number_arg(p, "--seed", lo=0, default=0, help="material i uses seed SEED + i (default 0)")
    number_arg(p, "--res", lo=16, hi=8192, default=256, help="side length in pixels (default 256)")
    p.add_argument("--generator", choices=("families", "composed", "mix"), default="families",
                   help="families: the fixed families (default); composed: the compositional generator; "
                        "mix: the prior's training mix of both")
    p.add_argument("--family", default=None, help="family (or two joined by '+'); --generator families only; "
                   "default: random")
    p.add_argument("--exclude", action="append", default=[], metavar="COMP",
                   help="leave this component out of composed materials (repeatable)")
    p.add_argument("--require", default=None, metavar="COMP", help="every composed material contains COMP")
    number_arg(p, "--composed-fraction", kind=float, lo=0, hi=1, default=None,
               help="--generator mix: share of composed materials (default 0.75)")
    p.add_argument("--out", default=None, help="contact sheet PNG")
    number_arg(p, "--tile", lo=16, hi=1024, default=128, help="contact sheet panel size in pixels (default 128)")
    p.add_argument("--maps-out", default=None, help="folder for one sub-folder of EXR maps per material")
    p.add_argument("--hist", default=None, metavar="PNG",
                   help="histograms of per-pixel alpha, k_s, k_d luminance and the metal fraction over the set")
    p.add_argument("--overwrite", action="store_true",
                   help="replace existing outputs (only ones that mi-svbrdf wrote)")

    def run(a):
        from pathlib import Path
        from tqdm import tqdm
        from mi_svbrdf.synth.composed import (COMPONENTS, MapSampler, check_components, generate_composed,
                                               generate_training_material, write_histograms)
        from mi_svbrdf.synth.materials import check_family, generate_material, material_sheet, write_material_maps
        if a.count < 1:
            raise ValueError(f"--count must be >= 1, got {a.count}")
        if a.out is None and a.maps_out is None and a.hist is None:
            raise ValueError("give --out (contact sheet), --maps-out (map folders) and/or --hist (histograms)")
        from mi_svbrdf.io import guard
        from mi_svbrdf.io.exr import check_image_output
        for flag, val in (("--out", a.out), ("--hist", a.hist)):
            if val is not None and Path(val).suffix.lower() != ".png":
                raise ValueError(f"{flag} {val!r}: expected a .png file")
            if val is not None:
                check_image_output(val, overwrite=a.overwrite, flag=flag, command="materials",
                                   suffixes=(".png",))
        if a.out is not None and a.hist is not None and os.path.realpath(a.out) == os.path.realpath(a.hist):
            raise ValueError(f"--out and --hist name the same file {a.out}")
        if a.maps_out is not None:
            maps = os.path.realpath(a.maps_out)
            for flag, val in (("--out", a.out), ("--hist", a.hist)):    # before anything is written
                if val is not None and os.path.realpath(val) == maps:
                    raise ValueError(f"{flag} {val} and --maps-out {a.maps_out} name the same path; "
                                     "give the image and the map folder different names")
                if val is not None and os.path.realpath(val).startswith(maps + os.sep):
                    raise ValueError(f"{flag} {val}: is inside --maps-out {a.maps_out}; write it somewhere else")
            guard.check_output(a.maps_out, command="materials", into=True, overwrite=a.overwrite,
                               flag="--maps-out")
            if (Path(a.maps_out).is_dir() and not a.overwrite
                    and any(p.name != guard.MARKER for p in Path(a.maps_out).iterdir())):
                raise guard.OutputError(f"--maps-out {a.maps_out}: already holds material folders; pass "
                                        "--overwrite to replace them, or name a new folder")
        if a.generator == "families":
            check_family(a.family, "--family")
            if a.exclude or a.require:
                raise ValueError("--exclude/--require apply to --generator composed or mix")
        elif a.family is not None:
            raise ValueError("--family applies to --generator families only")
        try:
            exclude, require = check_components(tuple(a.exclude), a.require)
        except ValueError as e:
            raise ValueError(f"--{e} (components: {', '.join(COMPONENTS)})") from None
        if a.generator == "mix" and require is not None:
            raise ValueError("--require applies to --generator composed (the mix also draws old families)")
        if a.composed_fraction is not None and a.generator != "mix":
            raise ValueError("--composed-fraction applies to --generator mix only")
        fraction = 0.75 if a.composed_fraction is None else a.composed_fraction

        def draw(seed):
            if a.generator == "composed":
                return generate_composed(seed, a.res, exclude, require)
            if a.generator == "mix":
                return generate_training_material(seed, a.res, fraction, exclude)
            return generate_material(seed, a.res, a.family)

        mats, sampler = [], MapSampler()
        staging = None
        if a.maps_out:              # assembled beside --maps-out, moved into place when complete
            from mi_svbrdf.io.atomic import swap_in_dir
            guard.clean_leftovers(a.maps_out)       # a killed run's staging folder (its lock is free)
            staging = guard.staging_dir(a.maps_out)
            guard.write_marker(staging, "materials")
        try:
            for i in tqdm(range(a.count), desc="materials", disable=a.count < 32):
                m = draw(a.seed + i)
                if staging is not None:
                    name = m.family.replace("composed:", "c-").replace("+", "-")
                    write_material_maps(m, staging / f"{i:04d}_{name}")
                if a.out:
                    mats.append(m)
                if a.hist:
                    sampler.add(m)
            if staging is not None:
                swap_in_dir(staging, a.maps_out)
        finally:
            if staging is not None and staging.exists():
                import shutil
                shutil.rmtree(staging, ignore_errors=True)   # interrupted: --maps-out is as it was
        if a.out:
            material_sheet(mats, a.out, labels=[f"{a.seed + i} {m.family}" for i, m in enumerate(mats)],
                           tile=a.tile, command="materials")
            print(f"wrote {a.out}")
        if a.maps_out:
            print(f"wrote {a.count} material folders under {a.maps_out}")
        if a.hist:
            write_histograms(sampler, a.hist, title=f"{a.count} materials, --generator {a.generator}, {a.res}²",
                             command="materials")
            st = sampler.stats()
            print(f"metallic materials: {st['metal_fraction']:.1%} of {st['count']}")
            print("per-pixel quantiles  q05 / q25 / q50 / q75 / q95")
            for key, what in (("alpha", "alpha"), ("ks_dielectric", "k_s dielectric"),
                              ("ks_metal", "k_s metallic"), ("kd_luminance", "k_d luminance")):
                if st[key]:
                    print(f"  {what:15s}" + " / ".join(f"{v:.3f}" for v in st[key].values()))
            print(f"wrote {a.hist}")
    p.set_defaults(func=run)


def _cmd_train_prior(sub):
    p = sub.add_parser("train-prior", help="train the SVBRDF auto-encoder on procedural materials")
    number_arg(p, "--minutes", kind=float, lo=0, lo_open=True, default=40.0, help="wall-clock budget (default 40)")
    p.add_argument("--out", default="mi_svbrdf/prior/weights/prior.pt", help="checkpoint path")
    number_arg(p, "--steps", lo=0, default=0,
               help="stop after this many steps, the LR schedule spanning them (default 0: the "
                    "--minutes budget alone)")
    number_arg(p, "--seed", lo=0, default=0)
    p.add_argument("--log-dir", default="logs/prior", help="loss curve, held-out sheet, history.json")
    p.add_argument("--exclude-family", default=None, help="leave this family out of training")
    p.add_argument("--generator", choices=("families", "composed", "mix"), default="mix",
                   help="training materials: the 8 families, the compositional generator, or a mix "
                        "(default mix: 75%% composed)")
    p.add_argument("--exclude-component", action="append", default=[], metavar="COMP",
                   help="leave this component of the compositional generator out (repeatable)")
    number_arg(p, "--normal-weight", kind=float, lo=0, default=1.0,
               help="weight of the mean n_d angle (radians) in the loss (default 1)")
    number_arg(p, "--specular-weight", kind=float, lo=0, default=1.5,
               help="weight of the k_s L1 loss (default 1.5)")
    p.add_argument("--out-kernel", type=int, choices=(1, 3), default=None,
                   help="v2 only: size of the output convolution (default 1; 3 gives each 4x4 output "
                        "block its neighbours' features, about 1.26x the decoder's cost)")
    number_arg(p, "--half-width", lo=0, default=0,
               help="v2 only: channels of a decoder level at 1/2 resolution (default 0: none, the "
                    "shipped v2; 16 costs about 1.2x the decoder's time, bench_decoder.py)")
    p.add_argument("--arch", choices=("v1", "v2"), default="v2",
                   help="decoder layout: v2 (default; fast, no 1/2-resolution level) or v1 (the first "
                        "prior's: 32/64/128 channels with a 1/2-resolution level)")
    p.add_argument("--resume", action="store_true",
                   help="continue the run whose state is in --log-dir (train_state.pt), same settings; "
                        "--minutes may change (the schedule then spans the new budget)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace an existing --out checkpoint (only weights that train-prior wrote)")
    threads_arg(p, default=2, help="torch threads (default 2)")
    p.add_argument("--no-progress", action="store_true")

    def run(a):
        from pathlib import Path
        from mi_svbrdf.io import guard
        from mi_svbrdf.prior.autoencoder import V2_CONFIG, AEConfig
        from mi_svbrdf.prior.train import TrainConfig, check_train_paths, train_prior
        from mi_svbrdf.synth.materials import FAMILIES
        if a.out_kernel is not None and a.arch != "v2":
            raise ValueError("--out-kernel applies to --arch v2 (v1's output convolution is 3x3)")
        if a.half_width and a.arch != "v2":
            raise ValueError("--half-width applies to --arch v2 (v1 always has its 32-channel 1/2 level)")
        if a.exclude_component:
            from mi_svbrdf.synth.composed import COMPONENTS
            for c in a.exclude_component:
                if c not in COMPONENTS:
                    raise ValueError(f"--exclude-component {c!r} is not one of {', '.join(COMPONENTS)}")
            if a.generator == "families":
                raise ValueError("--exclude-component needs --generator composed or mix")
        from .common import check_weights_out
        check_weights_out(a.out, "train-prior", "mi_svbrdf.prior/1", overwrite=a.overwrite or a.resume)
        guard.check_output(a.log_dir, command="train-prior", into=True, recognise=guard.is_log_folder,
                           flag="--log-dir")
        ae = AEConfig() if a.arch == "v1" else AEConfig(**{**V2_CONFIG, "out_kernel": a.out_kernel or 1,
                                                            "widths": (a.half_width,) + V2_CONFIG["widths"][1:]})
        fams = ()
        if a.exclude_family:
            if a.generator != "families":
                raise ValueError("--exclude-family needs --generator families (the composed generator "
                                 "has --exclude-component)")
            if a.exclude_family not in FAMILIES:
                raise ValueError(f"--exclude-family {a.exclude_family!r} is not one of {', '.join(FAMILIES)}")
            fams = tuple(f for f in FAMILIES if f != a.exclude_family)
        cfg = TrainConfig(minutes=a.minutes, steps=a.steps, seed=a.seed, out=a.out, log_dir=a.log_dir, families=fams,
                          generator=a.generator, exclude_components=tuple(a.exclude_component),
                          ae=ae, w_normal=a.normal_weight, w_specular=a.specular_weight,
                          resume=a.resume, threads=a.threads, progress=not a.no_progress)
        check_train_paths(cfg)                 # before the marker: a refusal writes nothing
        guard.make_dir(a.log_dir)
        if not (Path(a.log_dir) / guard.MARKER).is_file():
            guard.write_marker(a.log_dir, "train-prior")
        s = train_prior(cfg)
        v = s["final_val"]
        print(f"trained {s['steps']} steps in {s['train_seconds'] / 60:.1f} min; wrote {s['out']}; "
              f"val kd {v['diffuse_rmse']:.4f} ks {v['specular_rmse']:.4f} alpha {v['roughness_rmse']:.4f} "
              f"n_d {v['normal_deg']:.2f} deg chroma {v['chroma_ratio']:.3f}")
    p.set_defaults(func=run)


def _cmd_prior_eval(sub):
    p = sub.add_parser("prior-eval", help="encode->decode held-out material folders; compare with PCA")
    p.add_argument("dir", help="folder with one sub-folder per material (materials --maps-out)")
    p.add_argument("--weights", default=None, help="checkpoint (default: the shipped weights)")
    p.add_argument("--json", action="store_true", help="print one JSON object")

    def run(a):
        from mi_svbrdf.prior.autoencoder import load_checkpoint, load_prior
        from mi_svbrdf.prior.evaluate import METRIC_KEYS, PCABaseline, evaluate_folder
        model = load_prior(a.weights, flag="--weights")
        ck = load_checkpoint(a.weights, flag="--weights")
        pca = PCABaseline.from_dict(ck["extra"]["pca"]) if "pca" in ck.get("extra", {}) else None
        res = evaluate_folder(a.dir, model, pca)
        if a.json:
            from mi_svbrdf.io.atomic import json_text
            print(json_text(res))          # a metric that cannot be computed is null, never NaN
            return
        print(f"{res['count']} materials in {a.dir}")
        print(f"{'':12s}" + "".join(f"{k:>16s}" for k in METRIC_KEYS))
        rows = ([("autoencoder", res)] + ([("pca", res["pca"])] if "pca" in res else [])
                + [("trivial", res["trivial"])])
        for name, r in rows:
            print(f"{name:12s}" + "".join(f"{r[k]:16.4f}" for k in METRIC_KEYS))
    p.set_defaults(func=run)


def _cmd_generate(sub):
    p = sub.add_parser("generate", help="write a named set of synthetic scans with ground truth")
    p.add_argument("--set", default="benchmark", dest="set_name", choices=("benchmark", "mini", "wild"),
                   help="object set: benchmark (15 composed + 6 meshes), mini, or wild (the out-of-distribution "
                        "set of mi_svbrdf.synth.wild; --res only, default 128) (default benchmark)")
    number_arg(p, "--seed", lo=0, default=0, help="seed of the set's shapes and materials (default 0)")
    p.add_argument("--out", default="data/synth", help="output folder (default data/synth)")
    number_arg(p, "--res", lo=16, hi=8192, default=None, help="image width and height (default 256; wild 128)")
    number_arg(p, "--only", lo=1, default=None, metavar="N", help="only the set's first N objects")
    p.add_argument("--png", action="store_true", help="8-bit sRGB PNG frames instead of linear EXR")
    p.add_argument("--video", action="store_true", help="also a video scan (mp4 of a flashlight sweep)")
    p.add_argument("--family", default=None, help="material family for every object (default: random)")
    _variant_arg(p)
    threads_arg(p, help="Dr.Jit threads of each object (0: Dr.Jit's default in-process, 1 per Ray task)")
    from .cluster import add_cluster_args
    add_cluster_args(p)

    def run(a):
        from mi_svbrdf.io import guard
        from mi_svbrdf.synth.generate import GenerateConfig, generate_set, is_set_folder
        from mi_svbrdf.synth.materials import check_family
        from mi_svbrdf.synth.protocol import ProtocolConfig
        from .cluster import executor_from_args, jobs_of, unit_threads
        check_family(a.family, "--family")
        if a.set_name == "wild":
            from mi_svbrdf.synth.wild import generate_wild
            if a.png or a.video or a.family or a.ray is not None or a.only is not None:
                raise ValueError("--set wild: takes --out and --res only (its materials and frames are fixed)")
            out = a.out if a.out != "data/synth" else "data/wild"
            guard.check_output(out, command="generate", into=True, nest=False)
            set_variant(a.variant)
            with executor_from_args(a) as ex:
                done = generate_wild(out, res=a.res or 128, executor=ex, variant=a.variant,
                                     threads=unit_threads(a) if a.threads or jobs_of(a) > 1 else 0)
            print(f"{len(done)} objects in {out}")
            return
        a.res = a.res or 256
        guard.check_output(a.out, command="generate", into=True, recognise=is_set_folder, nest=False)
        cfg = GenerateConfig(protocol=ProtocolConfig(res=a.res), material_family=a.family,
                             frame_format="png" if a.png else "exr", video=a.video)
        set_variant(a.variant)
        if a.ray is None and a.timeout is None and not a.threads and jobs_of(a) == 1:   # the plain in-process loop
            done = generate_set(a.set_name, a.seed, a.out, cfg, only=a.only)
        else:
            with executor_from_args(a) as ex:
                done = generate_set(a.set_name, a.seed, a.out, cfg, only=a.only, executor=ex,
                                    variant=a.variant, threads=unit_threads(a))
        print(f"{len(done)} objects in {a.out}")
    p.set_defaults(func=run)


def _cmd_scan_from_video(sub):
    from ..render.camera import FOV_MAX_DEG
    p = sub.add_parser("scan-from-video", help="a video (or photo folder) + collocated shot -> a scan folder")
    p.add_argument("video", help="video file (.mp4, .mov, ...) or a folder of photos, 8-bit sRGB")
    p.add_argument("--collocated", required=True, metavar="IMG", help="photo lit by a flash at the camera")
    number_arg(p, "--fov", kind=float, lo=0, hi=FOV_MAX_DEG, lo_open=True, default=None, metavar="F",
               help="horizontal field of view of the camera in degrees (required)")
    p.add_argument("--out", required=True, metavar="SCAN", help="scan folder to write")
    number_arg(p, "--distance", kind=float, lo=0, lo_open=True, hi=1e6, default=2.0, metavar="D",
               help="camera-to-object distance in scene units (default 2)")
    p.add_argument("--mask", default=None, metavar="M", help="object mask image (default: from the collocated shot)")
    number_arg(p, "--k", lo=1, default=None, metavar="K",
               help="key frames the fit will pick: fail if the capture has fewer frames")
    number_arg(p, "--width", lo=16, hi=16384, default=None, help="resize everything to this width")
    number_arg(p, "--step", lo=1, default=1, help="keep every STEP-th frame (default 1)")
    number_arg(p, "--max-frames", lo=1, default=None, help="keep at most this many frames")
    p.add_argument("--store", default="frames", choices=("frames", "video"),
                   help="frames: PNG frames, saturated pixels white (default); video: copy the video")
    p.add_argument("--no-exposure-check", action="store_true", help="skip the AE/AWB checks")
    p.add_argument("--overwrite", action="store_true", help="replace an existing scan folder")

    def run(a):
        from mi_svbrdf.io.capture import CaptureConfig, scan_from_capture
        cfg = CaptureConfig(fov_deg=a.fov, distance=a.distance, k=a.k, width=a.width, step=a.step,
                            max_frames=a.max_frames, store=a.store,
                            check_exposure=not a.no_exposure_check)
        rep = scan_from_capture(a.video, a.collocated, a.out, cfg, mask=a.mask,
                                overwrite=a.overwrite, progress=True)
        for w in rep.warnings:
            print(f"warning: {w}", file=sys.stderr)
        print(f"wrote {rep.scan_dir}: {rep.frames} frames {rep.width}x{rep.height}, "
              f"{100 * rep.saturated_fraction:.2f}% pixels saturated (excluded), mask "
              f"{rep.mask_pixels} px ({rep.mask_source}); next: mi-svbrdf fit {rep.scan_dir} --out RESULT")
    p.set_defaults(func=run)


def _cmd_train_init(sub):
    from .train_init import add_train_init
    add_train_init(sub)


def _cmd_fit_batch(sub):
    from .cluster import add_fit_batch
    add_fit_batch(sub)


def _pipeline_commands():
    from .fit import COMMANDS as fit_commands
    return fit_commands


def _cmd_evaluate(sub):
    from .evaluate import cmd_evaluate
    cmd_evaluate(sub)


def _export_commands():
    from .export import COMMANDS as export_commands
    return export_commands


COMMANDS = [_cmd_render_scene, _cmd_materials, _cmd_train_prior, _cmd_prior_eval, _cmd_generate,
            _cmd_train_init,
            _cmd_scan_from_video,
            *_pipeline_commands(), _cmd_evaluate, *_export_commands(), _cmd_fit_batch]


EPILOG = """exit codes: 0 done, 2 bad input (one line naming the file or flag), 130 interrupted
(Ctrl-C), 143 terminated (SIGTERM), 1 internal error. --debug (anywhere on the line) shows the traceback of an error."""


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="mi-svbrdf", description=__doc__.splitlines()[0], epilog=EPILOG)
    parser.add_argument("--debug", action="store_true", help="show tracebacks of errors")
    sub = parser.add_subparsers(dest="command", required=True)
    for add in COMMANDS:
        add(sub)
    return parser


#: Errors that mean bad input or a failing environment (exit 2); anything else is a bug (exit 1).
INPUT_ERRORS = (ValueError, OSError, ArithmeticError, EOFError)


def describe_error(e: BaseException) -> str:
    """One line for an error: an ``OSError`` as ``FILE: cause``, others as their message."""
    if isinstance(e, OSError) and e.strerror:
        where = e.filename if e.filename is not None else ""
        if getattr(e, "filename2", None):
            where = f"{where} -> {e.filename2}"
        text = f"{where}: {e.strerror}" if where else e.strerror
    else:
        text = str(e) or type(e).__name__
    return " ".join(text.split())


def main(argv=None) -> int:
    """Run the CLI; returns the exit code (0 done, 2 bad input, 130 interrupted by Ctrl-C, 143 by
    SIGTERM, 1 a bug)."""
    import traceback
    from .. import interrupts
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv
    argv = [x for x in argv if x != "--debug"]
    interrupts.install()
    try:
        try:
            args = build_parser().parse_args(argv)
        except SystemExit as e:             # argparse: bad flag (2) or --help (0)
            return int(e.code or 0) if not isinstance(e.code, str) else 2
        import contextlib
        from .common import lock_outputs
        with contextlib.ExitStack() as stack:
            lock_outputs(args, stack)       # one writer per output, for the whole run
            rc = args.func(args)
    except SystemExit:
        raise
    except KeyboardInterrupt as e:
        if debug:
            traceback.print_exc()
        print(str(e) if str(e) else "interrupted", file=sys.stderr)
        return interrupts.exit_code()
    except BaseException as e:  # one line per error, the traceback only with --debug
        if debug:
            traceback.print_exc()
        if interrupts.seen():
            print("interrupted", file=sys.stderr)
            return interrupts.exit_code()
        if isinstance(e, INPUT_ERRORS):
            print(f"error: {describe_error(e)}", file=sys.stderr)
            return 2
        print(f"internal error: {type(e).__name__}: {describe_error(e)} (rerun with --debug for the "
              "traceback and report it)", file=sys.stderr)
        return 1
    return int(rc or 0)


def entry():
    """The ``mi-svbrdf`` console script: :func:`main`, then exit with its code. After a Ctrl-C the
    process ends at once (``os._exit``): Dr.Jit, interrupted inside native code, may not survive
    the interpreter's shutdown, and nothing is left to clean up (outputs are atomic)."""
    code = main()
    if code in (130, 143):
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    sys.exit(code)


if __name__ == "__main__":
    entry()
