"""Round trip of the glTF export through current Blender (issue 27): ``bpy`` 5.0.1 from PyPI.

For each case (the demo's copper, a fitted dielectric, constant maps on the dielectric's mesh)
and each export profile (``specular``, the default, and ``core``), the script

1. exports the result with ``mi_svbrdf.io.export`` (``--light``: a KHR_lights_punctual point
   light at the capture camera with the fitted intensity);
2. imports the .glb with Blender's own importer (``bpy.ops.import_scene.gltf``, lighting mode
   ``COMPAT``: a point light of I candela becomes 4π·I W, our units) and renders it with Cycles on
   the CPU from the glb's camera, under the glb's light: 16 spp, direct light only
   (max bounces 0), Standard view transform, black world, one ray through each pixel centre
   (Gaussian filter 0.01 px), for each ``--layering`` (none, rgb, max). Two renders: the
   material as imported, and the same with the
   Principled BSDF's distribution set to single-scatter GGX (ours);
3. renders the result with ``mi-svbrdf render --light <camera origin>`` (the fitted intensity);
4. compares them over the result's mask eroded by one pixel (where Blender's alpha is 1):
   relative L1 ``Σ|B − M| / ΣM`` over pixels and channels, and per channel the ratio
   ``ΣB_c / ΣM_c``.

It also records what the importer leaves: the active camera, the resolution, the view transform,
the world, the light's power under the default lighting mode, the Principled inputs it links.

``bpy`` 5.0.1 pins numpy 1.26.4, which the project's environment (numpy 2) must not be
downgraded to, so Blender runs in its own virtual environment: ``scripts/setup_blender.sh``
makes ``.tools/venv-blender`` (``pip install 'bpy==5.0.1' OpenEXR``; the same pin is the
``blender`` extra in pyproject.toml). ``--bpy-python`` or ``MI_SVBRDF_BPY_PYTHON`` names another
interpreter that imports bpy 5.x.

    nice -n 10 .venv/bin/python benchmarks/blender5_roundtrip.py [--demo /work/out/demo/result]
        [--dielectric RESULT] [--out /tmp/blender5_roundtrip] [--samples 16] [--json] [--write]
        [--sheet docs/blender5_roundtrip.png]
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
BPY_VERSION = "5.0.1"
PROFILES = ("specular", "core")


# ============================================================================ inside bpy
def bpy_obj(job: dict, out_dir: Path):
    """Import the texture set's mesh.obj (its mesh.mtl) with Blender's OBJ importer and record
    which image feeds which Principled input, and in which colour space."""
    import bpy
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.wm.obj_import(filepath=job["obj"])
    out = {"blender": bpy.app.version_string, "materials": {}}
    for m in bpy.data.materials:
        if not m.node_tree:
            continue
        pr = [n for n in m.node_tree.nodes if n.type == "BSDF_PRINCIPLED"]
        links = {}
        for link in m.node_tree.links:
            if pr and (link.to_node == pr[0] or link.to_node.type == "NORMAL_MAP"):
                src = link.from_node
                img = getattr(src, "image", None)
                links[f"{link.to_node.type}.{link.to_socket.name}"] = (
                    [img.name, img.colorspace_settings.name] if img is not None else [src.type, None])
        out["materials"][m.name] = links
    (out_dir / "blender_info.json").write_text(json.dumps(out, indent=1))


def bpy_main(job_path: str):
    import bpy
    job = json.loads(Path(job_path).read_text())
    out_dir = Path(job["out_dir"])
    if "obj" in job:
        return bpy_obj(job, out_dir)
    info = {"blender": bpy.app.version_string}
    # what a user gets with the importer's defaults (lighting mode SPEC)
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.import_scene.gltf(filepath=job["glb"])
    sc = bpy.context.scene
    lights = [o for o in sc.objects if o.type == "LIGHT"]
    info["default_import"] = {
        "active_camera": sc.camera.name if sc.camera else None,
        "resolution": [sc.render.resolution_x, sc.render.resolution_y],
        "view_transform": sc.view_settings.view_transform,
        "world": sc.world.name if sc.world else None,
        "cameras": [o.name for o in sc.objects if o.type == "CAMERA"],
        "light_energy_W": [float(o.data.energy) for o in lights]}
    # the round trip: lighting mode COMPAT (P = 4 pi I), the glb's camera and light
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.import_scene.gltf(filepath=job["glb"], export_import_convert_lighting_mode="COMPAT")
    sc = bpy.context.scene
    cams = [o for o in sc.objects if o.type == "CAMERA"]
    lights = [o for o in sc.objects if o.type == "LIGHT"]
    if not cams or not lights:
        raise SystemExit(f"{job['glb']}: the import has {len(cams)} cameras and {len(lights)} lights "
                         "(export with the camera and --light)")
    sc.camera = cams[0]
    cd = cams[0].data
    res = cd.get("mi_svbrdf_resolution")       # the camera's extras: the capture's resolution
    W, H = (int(res[0]), int(res[1])) if res is not None else (job["width"], job["height"])
    info["light"] = {"energy_W": float(lights[0].data.energy), "type": lights[0].data.type,
                     "location": list(lights[0].matrix_world.translation),
                     "camera_location": list(cams[0].matrix_world.translation),
                     "radius": float(lights[0].data.shadow_soft_size)}
    lights[0].data.shadow_soft_size = 0.0     # glTF's punctual light: a point
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    import common
    common.cycles_direct_light(sc, job)
    sc.render.resolution_x, sc.render.resolution_y = W, H
    sc.render.resolution_percentage = 100
    sc.render.film_transparent = True
    sc.view_settings.view_transform = "Standard"
    sc.view_settings.look = "None"
    sc.view_settings.exposure = 0.0
    sc.view_settings.gamma = 1.0
    sc.render.image_settings.file_format = "OPEN_EXR"
    sc.render.image_settings.color_depth = "32"
    sc.render.image_settings.color_mode = "RGBA"
    world = bpy.data.worlds.new("black")
    sc.world = world
    world.use_nodes = True
    world.node_tree.nodes["Background"].inputs[1].default_value = 0.0
    mats = []
    for m in bpy.data.materials:
        for n in (m.node_tree.nodes if m.node_tree else []):
            if n.type == "BSDF_PRINCIPLED":
                linked = {k: n.inputs[k].is_linked for k in ("Base Color", "Metallic", "Roughness",
                                                              "Specular IOR Level", "Specular Tint", "Normal")}
                mats.append({"name": m.name, "distribution": n.distribution, "linked": linked,
                             "ior": float(n.inputs["IOR"].default_value),
                             "specular_ior_level": float(n.inputs["Specular IOR Level"].default_value)})
    info["materials"] = mats
    info["renders"] = {}
    for var in ("import", "ggx"):
        if var == "ggx":
            for m in bpy.data.materials:
                for n in (m.node_tree.nodes if m.node_tree else []):
                    if n.type == "BSDF_PRINCIPLED":
                        n.distribution = "GGX"
        path = out_dir / f"blender_{var}.exr"
        sc.render.filepath = str(path)
        t = time.perf_counter()
        bpy.ops.render.render(write_still=True)
        info["renders"][var] = {"file": str(path), "seconds": round(time.perf_counter() - t, 2)}
    (out_dir / "blender_info.json").write_text(json.dumps(info, indent=1))


# ============================================================================ driver
def find_bpy_python(arg: str | None) -> str:
    """An interpreter that imports bpy 5.x: ``--bpy-python``, ``MI_SVBRDF_BPY_PYTHON``,
    ``.tools/venv-blender`` (scripts/setup_blender.sh), or this one."""
    cands = [arg, os.environ.get("MI_SVBRDF_BPY_PYTHON"), str(ROOT / ".tools" / "venv-blender" / "bin" / "python"),
             sys.executable]
    for c in cands:
        if not c or not Path(c).exists():
            continue
        r = subprocess.run([c, "-c", "import bpy; print(bpy.app.version_string)"], capture_output=True, text=True)
        if r.returncode == 0 and r.stdout.strip().split()[-1].startswith("5."):
            return c
    raise SystemExit("bpy 5.x not found: run scripts/setup_blender.sh (makes .tools/venv-blender with "
                     f"bpy=={BPY_VERSION}) or pass --bpy-python")


def run_bpy(py: str, job: dict, out_dir: Path) -> dict:
    out_dir.mkdir(parents=True, exist_ok=True)
    job = dict(job, out_dir=str(out_dir))
    jp = out_dir / "job.json"
    jp.write_text(json.dumps(job))
    t = time.perf_counter()
    r = subprocess.run(["nice", "-n", "10", py, str(Path(__file__).resolve()), "--inside-bpy", str(jp)],
                       capture_output=True, text=True)
    (out_dir / "blender.log").write_text(r.stdout + r.stderr)
    if r.returncode != 0 or "Traceback" in r.stdout + r.stderr:
        raise SystemExit(f"bpy failed (see {out_dir / 'blender.log'}):\n{(r.stdout + r.stderr)[-3000:]}")
    info = json.loads((out_dir / "blender_info.json").read_text())
    info["seconds"] = round(time.perf_counter() - t, 1)
    return info


def read_rgba(path):
    import OpenEXR
    import numpy as np
    with OpenEXR.File(str(path)) as f:
        ch = {k: np.asarray(v.pixels, np.float32) for k, v in f.channels().items()}
    if "RGBA" in ch:
        a = ch["RGBA"]
        return a[..., :3], a[..., 3]
    if "RGB" in ch:
        return ch["RGB"], ch.get("A", np.ones(ch["RGB"].shape[:2], np.float32))
    return np.stack([ch["R"], ch["G"], ch["B"]], -1), ch.get("A")


def our_render(result: Path, light, out: Path, spp: int) -> "np.ndarray":  # noqa: F821
    """``mi-svbrdf render`` of the result under a point light at ``light`` (fitted intensity)."""
    from mi_svbrdf.io.exr import read_exr
    exe = Path(sys.executable).parent / "mi-svbrdf"
    cmd = [str(exe), "render", str(result), "--light", ",".join(f"{x:.9g}" for x in light),
           "--spp", str(spp), "--out", str(out)]
    if out.exists():
        out.unlink()
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed:\n{r.stderr[-2000:]}")
    return read_exr(out)[..., :3]


def object_pixels(mask, alpha):
    """The result's mask eroded by one pixel (no silhouette pixels), where Blender's alpha is 1."""
    m = mask.copy()
    er = m.copy()
    er[1:] &= m[:-1]
    er[:-1] &= m[1:]
    er[:, 1:] &= m[:, :-1]
    er[:, :-1] &= m[:, 1:]
    return er & (alpha > 0.999)


def compare(ours, other, sel) -> dict:
    """Relative L1 Σ|B − M| / ΣM over ``sel`` and the channels, and per channel ΣB_c / ΣM_c."""
    import numpy as np
    o, b = ours[sel].astype(np.float64), other[sel].astype(np.float64)
    return {"rel_l1": round(float(np.abs(b - o).sum() / max(o.sum(), 1e-12)), 4),
            "ratio_rgb": [round(float(x), 4) for x in b.sum(0) / np.maximum(o.sum(0), 1e-12)],
            "rel_l1_rgb": [round(float(x), 4) for x in np.abs(b - o).sum(0) / np.maximum(o.sum(0), 1e-12)],
            "pixels": int(sel.sum())}


def make_constant(result: Path, work: Path) -> Path:
    """A copy of ``result`` with constant maps (k_d 0.5, k_s 0.04, α 0.3) and the geometric
    normals (``blender_roundtrip.make_constant``)."""
    sys.path.insert(0, os.path.dirname(__file__))
    from blender_roundtrip import make_constant as mc
    return mc(result, work)


COMMAND = ("nice -n 10 .venv/bin/python benchmarks/blender5_roundtrip.py --demo DEMO/result "
           "--dielectric PAINT_RESULT --sheet docs/blender5_roundtrip.png --json")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--demo", default=None, help="the demo's result folder (coloured metal; mi-svbrdf demo)")
    ap.add_argument("--dielectric", default=None, help="a fitted dielectric result folder")
    ap.add_argument("--out", default="/tmp/blender5_roundtrip", help="work folder (kept)")
    ap.add_argument("--samples", type=int, default=16, help="Cycles samples per pixel (default 16)")
    ap.add_argument("--spp", type=int, default=16, help="mi-svbrdf render samples per pixel (default 16)")
    ap.add_argument("--profiles", default=",".join(PROFILES), help="export profiles (default specular,core)")
    ap.add_argument("--bpy-python", default=None, help="a Python that imports bpy 5.x")
    ap.add_argument("--sheet", default=None, help="also write the comparison sheet here")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    a = ap.parse_args(argv)
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    sys.path.insert(0, os.path.dirname(__file__))
    import common
    py = find_bpy_python(a.bpy_python)
    common.setup()
    from mi_svbrdf.io.export import ExportConfig, export_glb
    from mi_svbrdf.io.result import load_result
    work = Path(a.out)
    work.mkdir(parents=True, exist_ok=True)
    cases = common.roundtrip_cases(a.demo, a.dielectric, work, make_constant)
    report = {"date": common.today(), "machine": common.machine(), "samples": a.samples, "spp": a.spp,
              "bpy_python": py, "results": {}}
    rows = []
    # (profile, --layering): rgb is the default; on the core profile max = rgb (F0 0.04 is grey)
    variants = [(p, lay) for p in a.profiles.split(",")
                for lay in (("none", "rgb", "max") if p == "specular" else ("none", "rgb"))]
    for kind, result in cases:
        r = load_result(result)
        cam = r["summary"]["camera"]
        m = r["mask"]
        ours = our_render(result, cam["origin"], work / f"ours_{kind.split()[0]}.exr", a.spp)
        entry = {"result": str(result), "intensity": float(r["lights"]["intensity"]),
                 "k_d_mean": r["diffuse"][m].mean(0).round(4).tolist(),
                 "k_s_mean": r["specular"][m].mean(0).round(4).tolist(),
                 "alpha_mean": round(float(r["roughness"][m][:, 0].mean()), 4), "profiles": {}}
        imgs = [("mi-svbrdf render", ours)]
        for prof, lay in variants:
            tag = f"{prof}, {lay}"
            glb = work / f"{kind.split()[0]}_{prof}_{lay}.glb"
            export_glb(result, glb, ExportConfig(profile=prof, light=True, layering=lay), overwrite=True)
            bdir = work / f"bpy_{kind.split()[0]}_{prof}_{lay}"
            info = run_bpy(py, {"glb": str(glb), "samples": a.samples, "width": cam["width"],
                                "height": cam["height"]}, bdir)
            rec = {"glb": str(glb), "blender": info}
            for var in ("import", "ggx"):
                rgb, al = read_rgba(bdir / f"blender_{var}.exr")
                sel = object_pixels(m, al)
                rec[var] = compare(ours, rgb, sel)
                if var == "import":
                    imgs.append((f"Blender 5: {tag}", rgb))
            entry["profiles"][tag] = rec
        rows.append((kind, imgs))
        report["results"][kind] = entry
    # the texture set's mesh.obj + mesh.mtl through Blender's OBJ importer (first case)
    from mi_svbrdf.io.export import export_textures
    tex = work / "texture_set"
    export_textures(cases[0][1], tex, overwrite=True)
    report["obj_import"] = run_bpy(py, {"obj": str(tex / "mesh.obj")}, work / "bpy_obj")
    return common.finish_roundtrip(
        work, report, rows, "exported .glb (with --light) imported by Blender 5.0 (bpy), Cycles, beside "
        "mi-svbrdf render, light at the camera", a.sheet, a.json,
        lambda kind, tag, rec: f"{kind:14s} {tag:14s} " + "  ".join(
            f"{v}: rel L1 {rec[v]['rel_l1']:.3f} ratio " + "/".join(f"{x:.3f}" for x in rec[v]["ratio_rgb"])
            for v in ("import", "ggx")))


if __name__ == "__main__":
    if len(sys.argv) > 2 and sys.argv[1] == "--inside-bpy":
        bpy_main(sys.argv[2])
    else:
        main()
