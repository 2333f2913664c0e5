"""Helpers shared by the benchmark scripts: machine description, peak RSS, BENCHMARKS.md."""
from __future__ import annotations

import datetime
import os
import platform
import re
import resource
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def setup(threads: int = 2, torch_threads: bool = True):
    """What every benchmark does first: ``llvm_ad_rgb``, ``threads`` Dr.Jit (and torch) threads,
    the plugins registered."""
    import drjit as dr
    import mitsuba as mi
    mi.set_variant("llvm_ad_rgb")
    dr.set_thread_count(threads)
    if torch_threads:
        import torch
        torch.set_num_threads(threads)
    import mi_svbrdf
    mi_svbrdf.register()


def machine() -> str:
    """CPU model, widest vector extension, cores and kernel. The vector extension matters: Dr.Jit
    compiles its kernels for it, and a fit on an AVX-512 machine differs in the last bits (and so,
    after thousands of iterations, in its maps) from the same fit on an AVX2 one."""
    model, isa = None, ""
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name") and model is None:
                model = line.split(":", 1)[1].strip()
            elif line.startswith("flags") and not isa:
                flags = set(line.split(":", 1)[1].split())
                isa = "AVX-512" if "avx512f" in flags else "AVX2" if "avx2" in flags else ""
    except OSError:
        pass
    model = model or platform.processor() or "cpu"
    return f"{model}{f' ({isa})' if isa else ''}, {os.cpu_count()} cores, {platform.system()} {platform.release()}"


def quick_fit_config(res=None, iters=(1000, 1000), latent=None, refine=None, search=None):
    """The quick protocol's :class:`~mi_svbrdf.fit.pipeline.FitConfig` (``image`` initializer,
    lights unknown, ``iters`` latent + refinement iterations, fitting resolution ``res``), with
    ``latent``, ``refine`` and ``search`` (dicts) overriding fields of the stage configs."""
    from mi_svbrdf.fit.latent import LatentConfig
    from mi_svbrdf.fit.pipeline import FitConfig
    from mi_svbrdf.fit.refine import RefineConfig
    from mi_svbrdf.fit.specular_search import SpecularSearchConfig
    return FitConfig(init="image", resolution=res,
                     latent=LatentConfig(iterations=iters[0], **(latent or {})),
                     refine=RefineConfig(iterations=iters[1], **(refine or {})),
                     specular_search=SpecularSearchConfig(**(search or {})))


def load_average() -> str:
    try:
        return " ".join(open("/proc/loadavg").read().split()[:3])
    except OSError:
        return "?"


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def today() -> str:
    return datetime.date.today().isoformat()


def update_benchmarks_md(section: str, body: str):
    """Replace (or append) the section ``## {section}`` of BENCHMARKS.md with ``body``."""
    path = ROOT / "BENCHMARKS.md"
    header = "# Benchmarks\n\nMeasured numbers only, each with its command, date and machine.\n"
    text = path.read_text() if path.exists() else header
    block = f"## {section}\n\n{body.strip()}\n"
    pat = re.compile(rf"^## {re.escape(section)}\n.*?(?=^## |\Z)", re.S | re.M)
    if pat.search(text):
        text = pat.sub(block + "\n", text)
    else:
        text = text.rstrip() + "\n\n" + block
    tmp = path.with_suffix(".md.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def sheet(path, rows: list, title: str, height: float = 2.15):
    """Rows of ``(label, [(name, image)])`` as one PNG (matplotlib's Figure API): linear images
    are shown sRGB-encoded, an image named ``diff`` as it is."""
    import numpy as np
    from matplotlib.figure import Figure
    from mi_svbrdf.io.exr import linear_to_srgb
    ncol = max(len(r[1]) for r in rows)
    fig = Figure(figsize=(2.0 * ncol, height * len(rows)), dpi=100)
    for i, (label, imgs) in enumerate(rows):
        for j, (name, img) in enumerate(imgs):
            ax = fig.add_subplot(len(rows), ncol, i * ncol + j + 1)
            ax.axis("off")
            shown = img if name == "diff" else linear_to_srgb(np.clip(img, 0, None))
            ax.imshow(np.clip(shown, 0, 1))
            ax.set_title(f"{label}: {name}", fontsize=7)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)


def roundtrip_cases(demo, dielectric, work, make_constant) -> list:
    """``(label, result folder)`` of the export round trips: the demo's copper, a dielectric and
    constant maps on the dielectric's mesh (``make_constant(result, work)``)."""
    cases = []
    if demo:
        cases.append(("copper (demo)", Path(demo)))
    if dielectric:
        cases.append(("dielectric", Path(dielectric)))
        cases.append(("constant", make_constant(Path(dielectric), Path(work))))
    if not cases:
        raise SystemExit("give --demo and/or --dielectric result folders")
    return cases


def cycles_direct_light(scene, job: dict):
    """Blender Cycles set up as our renderer renders: CPU, ``job["samples"]`` samples, no
    denoising or adaptive sampling, direct light only, one ray through the pixel centre, fixed
    seed and ``job["threads"]`` threads (default 2). Runs inside Blender (``bpy``)."""
    scene.render.engine = "CYCLES"
    cy = scene.cycles
    cy.device = "CPU"
    cy.samples = int(job["samples"])
    cy.use_denoising = False
    cy.use_adaptive_sampling = False
    cy.max_bounces = 0                      # direct light only, like our renderer
    cy.transparent_max_bounces = 16         # alpha-masked texels let rays through
    # one ray through the pixel centre, as ours: a 0.01-pixel Gaussian (Cycles' BOX filter
    # ignores filter_width and jitters over the whole pixel: measured on a random texture)
    cy.pixel_filter_type = "GAUSSIAN"
    cy.filter_width = 0.01
    cy.light_sampling_threshold = 0.0       # the default 0.01 drops dim light samples at random
    cy.seed = 0
    scene.render.threads_mode = "FIXED"
    scene.render.threads = int(job.get("threads", 2))
    return cy


def finish_roundtrip(work, report: dict, rows: list, title: str, sheet_to, as_json: bool, line) -> dict:
    """The end of a viewer round trip: the sheet of ``rows`` copied to ``sheet_to`` (when given),
    ``work/report.json``, and the report printed as JSON or as one ``line(kind, tag, record)``
    per case and profile."""
    import json
    import shutil
    work = Path(work)
    if sheet_to:
        sheet(work / "sheet.png", rows, title)
        shutil.copy2(work / "sheet.png", sheet_to)
    (work / "report.json").write_text(json.dumps(report, indent=1))
    if as_json:
        print(json.dumps(report))
    else:
        for kind, e in report["results"].items():
            for tag, rec in e["profiles"].items():
                print(line(kind, tag, rec))
    return report


def truth_start(scan_dir, res: int):
    """What a refinement from the ground truth with the lights known needs, for one scan with a
    mesh and ``gt/``: ``(scan, inputs, problem, gt, lights, (vertices, faces))``. ``gt`` holds the
    true maps area-averaged to ``res`` (normals renormalised); ``lights`` the frames' true lights
    plus the collocated one (the last image, kept fixed)."""
    import numpy as np
    from mi_svbrdf.fit.pipeline import FitConfig, prepare_inputs
    from mi_svbrdf.fit.problem import build_problem
    from mi_svbrdf.imaging import area_downsample
    from mi_svbrdf.io.scan import load_scan
    from mi_svbrdf.render import load_geometry, mesh_arrays
    scan = load_scan(scan_dir)
    if scan.mesh is None or not scan.gt:
        raise SystemExit(f"{scan_dir}: needs a mesh and ground truth")
    res = min(res, scan.camera.width)
    inp = prepare_inputs(scan, FitConfig(resolution=res, known_lights=True))
    v, f = mesh_arrays(scan.load_mesh())
    images = np.concatenate([inp.frames, inp.collocated[None]], 0)
    fixed = np.arange(len(images)) == len(images) - 1
    prob = build_problem(load_geometry(vertices=v, faces=f), inp.camera, images, scan.intensity, True,
                         fixed_lights=fixed)
    fac = scan.camera.width // res
    gt = {k: area_downsample(np.asarray(x, np.float32).reshape(x.shape[0], x.shape[1], -1)[None], fac)[0]
          for k, x in scan.load_gt().items()}
    for k in ("normal", "base_normal", "detail_normal"):
        gt[k] /= np.maximum(np.linalg.norm(gt[k], axis=-1, keepdims=True), 1e-8)
    lights = np.concatenate([inp.lights_gt, np.asarray(inp.camera.origin)[None]], 0)
    return scan, inp, prob, gt, lights, (v, f)


def truth_maps(gbuffer, gt: dict, alpha):
    """The true maps as a fit's starting point, with roughness ``alpha`` (H, W) in place of the
    true one; base normals outside the mask are +z."""
    import numpy as np
    from mi_svbrdf.render import SVBRDFMaps
    return SVBRDFMaps.from_images(gbuffer, gt["diffuse"], gt["specular"], alpha, gt["detail_normal"],
                                  np.where(gbuffer.mask[..., None], gt["base_normal"], [0, 0, 1.0]))


def map_errors(images: dict, gt: dict, mask) -> dict:
    """diff / rou / spe RMSE, α's Pearson correlation and the composed normal's mean angle of
    fitted map images (``SVBRDFMaps.to_images``) against ``gt``."""
    from mi_svbrdf.evaluation import metrics
    from mi_svbrdf.synth.protocol import compose_normal_np
    r = images["roughness"][..., 0] if images["roughness"].ndim == 3 else images["roughness"]
    alpha = gt["roughness"][..., 0]
    return {"diff": metrics.map_rmse(images["diffuse"], gt["diffuse"], mask),
            "rou": metrics.map_rmse(r, alpha, mask),
            "spe": metrics.map_rmse(images["specular"], gt["specular"], mask),
            "rou_corr": metrics.pearson(r, alpha, mask),
            "nrm": metrics.normal_error_deg(compose_normal_np(images["base_normal"], images["detail_normal"]),
                                            gt["normal"], mask)}
