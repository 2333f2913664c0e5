"""Round trip of the glTF export through an independent renderer (issue 16): Blender/Cycles.

For a dielectric and a metal result (synthetic scans of the ``paint`` and ``metal`` material
families, fitted with the known lights) and for the dielectric's mesh with constant maps, the
script

1. exports the result with ``mi_svbrdf.io.export`` (``--format glb``);
2. imports the .glb headless in Blender (``blender -b -P this_file -- job.json``, the glTF
   importer Blender ships) and renders it with Cycles on the CPU, direct light only, from the
   capture camera, with a point light (radius 0) at the capture camera, then at two off-axis
   positions of the capture grid: as imported, with the importer's specular corrected (see
   below), and corrected with texel (Closest) texture lookups;
3. renders the result with mi_svbrdf's own deferred renderer under the same lights (shadows on);
4. compares them on the object pixels (the result's mask, eroded by one pixel, where Blender's
   alpha is 1): relative L1 ``Σ|B − M| / ΣM`` over pixels and channels, and the bias ``ΣB / ΣM``;
   and, as a diagnostic, against our model fed what Blender's BSDF got (its normal and UV
   passes, k_s as its luminance) with Lambert's or Burley's diffuse.

Light units: our pixel value is ``I · f · cos / d²`` for a point light of intensity ``I``. A
Cycles point light of power ``P`` watts has radiant intensity ``P / (4π)`` per steradian, so the
script sets ``P = 4π · I`` (checked by ``--calibrate``). ``--bsdf-check`` compares Cycles'
Principled BSDF with our model on a sphere.

Blender is Debian's (3.4), installed with apt-get when missing, with python3-numpy (its glTF
importer needs numpy; the script gives numpy 1.24 back the ``np.bool`` alias that importer uses).
Blender 3.4's importer maps ``KHR_materials_specular`` to the Principled BSDF's scalar
"Specular" from the sRGB-encoded texture values, clipped to 1 (see BENCHMARKS.md); the corrected
renders drive Specular by the linear k_s's luminance / 0.08 instead.

    nice -n 10 .venv/bin/python benchmarks/blender_roundtrip.py [--res 128] [--samples 8]
        [--iters 150] [--out /tmp/blender_roundtrip] [--json] [--write]
        [--sheet docs/blender_roundtrip.png] [--calibrate] [--bsdf-check] [--no-fix-specular]
"""
from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

try:
    import bpy  # noqa: F401  (inside Blender)
    IN_BLENDER = True
except ImportError:
    IN_BLENDER = False


# ============================================================================ inside Blender
def _gltf_to_blender(p):
    """glTF is +Y up; Blender's importer turns (x, y, z) into (x, -z, y)."""
    return (p[0], -p[2], p[1])


def blender_main(job_path: str):
    import bpy
    from mathutils import Matrix, Vector
    job = json.loads(Path(job_path).read_text())
    bpy.ops.wm.read_factory_settings(use_empty=True)
    sc = bpy.context.scene
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    import common
    common.cycles_direct_light(sc, job)
    cam = job["camera"]
    sc.render.resolution_x, sc.render.resolution_y = cam["width"], cam["height"]
    sc.render.resolution_percentage = 100
    sc.render.film_transparent = True
    sc.view_settings.view_transform = "Standard"
    sc.render.image_settings.file_format = "OPEN_EXR_MULTILAYER"
    sc.render.image_settings.color_depth = "32"
    sc.view_layers[0].use_pass_normal = True     # Cycles' shading normal, for the normal check
    sc.view_layers[0].use_pass_uv = True
    sc.view_layers[0].use_pass_diffuse_color = True
    sc.render.image_settings.color_mode = "RGBA"
    world = bpy.data.worlds.new("black")
    sc.world = world
    world.use_nodes = True
    world.node_tree.nodes["Background"].inputs[1].default_value = 0.0

    if job.get("bsdf_check"):          # a smooth sphere, one Principled BSDF, light at the camera
        bpy.ops.mesh.primitive_uv_sphere_add(radius=1, segments=256, ring_count=128, location=(0, 0, 0))
        bpy.ops.object.shade_smooth()
        mat = bpy.data.materials.new("principled")
        mat.use_nodes = True
        pr = mat.node_tree.nodes["Principled BSDF"]
        c = job["bsdf_check"]
        pr.inputs["Base Color"].default_value = (c["kd"], c["kd"], c["kd"], 1)
        pr.inputs["Specular"].default_value = c["specular"]
        pr.inputs["Roughness"].default_value = c["roughness"]
        pr.inputs["Specular Tint"].default_value = 0.0
        pr.inputs["Sheen Tint"].default_value = 0.0
        bpy.context.object.data.materials.append(mat)
        cam_loc, cam_fwd, cam_up, lights = (0, -3, 0), (0, 1, 0), (0, 0, 1), [[0, -3, 0]]
        world_pts = False
    elif job.get("calibrate"):
        bpy.ops.mesh.primitive_plane_add(size=10, location=(0, 0, 0))
        mat = bpy.data.materials.new("white")
        mat.use_nodes = True
        nt = mat.node_tree
        nt.nodes.clear()
        d = nt.nodes.new("ShaderNodeBsdfDiffuse")
        d.inputs[0].default_value = (1, 1, 1, 1)
        d.inputs[1].default_value = 0.0
        o = nt.nodes.new("ShaderNodeOutputMaterial")
        nt.links.new(d.outputs[0], o.inputs[0])
        bpy.context.object.data.materials.append(mat)
        cam_loc, cam_fwd, cam_up, lights = (0, 0, 3), (0, 0, -1), (0, 1, 0), [[0, 0, 1]]
        world_pts = False
    else:
        import numpy as np
        if not hasattr(np, "bool"):       # Blender 3.4's importer uses np.bool (gone in numpy 1.24)
            np.bool = bool
        bpy.ops.import_scene.gltf(filepath=job["glb"])
        for ob in list(sc.objects):          # the glTF's own camera: ours is set up below
            if ob.type == "CAMERA":
                bpy.data.objects.remove(ob)
        cam_loc, world_pts = cam["origin"], True
        o, t, u = (Vector(cam[k]) for k in ("origin", "target", "up"))
        cam_fwd, cam_up = tuple((t - o).normalized()), tuple(u)
        lights = job["lights"]
    # the capture camera (horizontal fov), in Blender's frame
    conv = _gltf_to_blender if world_pts else (lambda p: tuple(p))
    loc, fwd, up = Vector(conv(cam_loc)), Vector(conv(cam_fwd)).normalized(), Vector(conv(cam_up))
    right = fwd.cross(up).normalized()
    up = right.cross(fwd).normalized()
    R = Matrix((right, up, -fwd)).transposed()
    cd = bpy.data.cameras.new("capture")
    cd.sensor_fit = "HORIZONTAL"
    cd.angle = math.radians(cam.get("fov_deg", 60.0)) if world_pts else \
        (2 * math.atan(1.05 / math.sqrt(8)) if job.get("bsdf_check") else 0.05)
    cd.clip_start = 1e-3
    co = bpy.data.objects.new("capture", cd)
    co.matrix_world = Matrix.Translation(loc) @ R.to_4x4()
    sc.collection.objects.link(co)
    sc.camera = co

    variants = ["import"]
    if job.get("fix_specular") and not job.get("calibrate"):
        variants += ["fixed", "fixed_closest"]
    ld = bpy.data.lights.new("flash", "POINT")
    ld.energy = 4.0 * math.pi * float(job.get("intensity", 1.0))
    ld.shadow_soft_size = 0.0
    lo = bpy.data.objects.new("flash", ld)
    sc.collection.objects.link(lo)
    info = {"materials": []}
    for var in variants:
        if var == "fixed":
            _fix_specular(bpy)
        if var == "fixed_closest":        # diagnostic: texel values, no filtering, as ours
            for m in bpy.data.materials:
                for n in (m.node_tree.nodes if m.use_nodes else []):
                    if n.type == "TEX_IMAGE":
                        n.interpolation = "Closest"
        for i, p in enumerate(lights):
            lo.location = Vector(conv(p))
            sc.render.filepath = str(Path(job["out_dir"]) / f"{var}_{i:02d}.exr")
            bpy.ops.render.render(write_still=True)
    for m in bpy.data.materials:
        if m.use_nodes:
            for n in m.node_tree.nodes:
                if n.type == "BSDF_PRINCIPLED":
                    info["materials"].append({
                        "name": m.name, "distribution": n.distribution, "blend_method": m.blend_method,
                        "specular_linked": n.inputs["Specular"].is_linked,
                        "specular": float(n.inputs["Specular"].default_value),
                        "specular_tint_linked": n.inputs["Specular Tint"].is_linked,
                        "specular_tint": float(n.inputs["Specular Tint"].default_value),
                        "metallic": float(n.inputs["Metallic"].default_value)})
    # what the importer made of KHR_materials_specular, on the object texels
    import numpy as np
    imgs = bpy.data.images
    if "base_color" in imgs and "Specular" in imgs:
        a = np.array(imgs["base_color"].pixels[:]).reshape(-1, 4)[:, 3] > 0.5
        spec = np.array(imgs["Specular"].pixels[:]).reshape(-1, 4)[:, 0]
        info["importer_specular_clipped_fraction"] = round(float(np.mean(spec[a] >= 0.999)), 4)
        if "Specular Tint" in imgs:
            tint = np.array(imgs["Specular Tint"].pixels[:]).reshape(-1, 4)[:, 0]
            info["importer_specular_tint_median"] = round(float(np.median(tint[a])), 3)
    info["blender"] = bpy.app.version_string
    (Path(job["out_dir"]) / "blender_info.json").write_text(json.dumps(info, indent=1))


def _fix_specular(bpy):
    """Drive the Principled "Specular" input by the linear k_s: F0 = 0.08 · Specular =
    luminance(k_s) (the importer's own luminance weights), with no tint."""
    for m in bpy.data.materials:
        if not m.use_nodes:
            continue
        nt = m.node_tree
        pr = [n for n in nt.nodes if n.type == "BSDF_PRINCIPLED"]
        tex = [n for n in nt.nodes if n.type == "TEX_IMAGE" and n.image is not None
               and "specular_color" in n.image.name]
        if not pr or not tex:
            continue
        pr = pr[0]
        src = tex[0]           # the specularColorTexture (sRGB): Blender linearises it on sampling
        sep = nt.nodes.new("ShaderNodeSeparateColor")
        nt.links.new(src.outputs["Color"], sep.inputs[0])
        acc = None
        for ch, w in zip(range(3), (0.3, 0.6, 0.1)):
            mul = nt.nodes.new("ShaderNodeMath")
            mul.operation = "MULTIPLY"
            nt.links.new(sep.outputs[ch], mul.inputs[0])
            mul.inputs[1].default_value = w / 0.08
            if acc is None:
                acc = mul
            else:
                add = nt.nodes.new("ShaderNodeMath")
                add.operation = "ADD"
                nt.links.new(acc.outputs[0], add.inputs[0])
                nt.links.new(mul.outputs[0], add.inputs[1])
                acc = add
        nt.links.new(acc.outputs[0], pr.inputs["Specular"])
        for link in list(nt.links):
            if link.to_socket == pr.inputs["Specular Tint"]:
                nt.links.remove(link)
        pr.inputs["Specular Tint"].default_value = 0.0


# ============================================================================ driver
def _blender_has_numpy(exe) -> bool:
    r = subprocess.run([exe, "-b", "--factory-startup", "--python-expr", "import numpy"],
                       capture_output=True, text=True)
    return r.returncode == 0 and "Error" not in r.stdout + r.stderr


def ensure_blender() -> str:
    """Debian's blender, and python3-numpy (its glTF importer needs numpy)."""
    exe = shutil.which("blender")
    if exe and _blender_has_numpy(exe):
        return exe
    print("[blender_roundtrip] installing Debian's blender and python3-numpy (apt-get)", file=sys.stderr)
    sudo = [] if os.geteuid() == 0 else ["sudo"]
    subprocess.run(sudo + ["apt-get", "update", "-qq"], check=True)
    subprocess.run(sudo + ["apt-get", "install", "-y", "-qq", "blender", "python3-numpy"], check=True)
    exe = shutil.which("blender")
    if not exe:
        raise SystemExit("blender not found after apt-get install blender")
    return exe


def run_blender(exe: str, job: dict, out_dir: Path) -> dict:
    out_dir.mkdir(parents=True, exist_ok=True)
    job = dict(job, out_dir=str(out_dir))
    jp = out_dir / "job.json"
    jp.write_text(json.dumps(job))
    t = time.perf_counter()
    r = subprocess.run(["nice", "-n", "10", exe, "-b", "--factory-startup", "-noaudio", "-P",
                        str(Path(__file__).resolve()), "--", str(jp)],
                       capture_output=True, text=True)
    (out_dir / "blender.log").write_text(r.stdout + r.stderr)
    if r.returncode != 0 or "Traceback" in r.stdout + r.stderr:
        raise SystemExit(f"blender failed (see {out_dir / 'blender.log'}):\n{(r.stdout + r.stderr)[-3000:]}")
    info = json.loads((out_dir / "blender_info.json").read_text()) if (out_dir / "blender_info.json").is_file() else {}
    info["seconds"] = round(time.perf_counter() - t, 1)
    return info


def _read_exr_layers(path):
    """(rgb, alpha, shading normal in glTF's frame or None) of a Blender EXR (multilayer or not)."""
    import OpenEXR
    import numpy as np
    with OpenEXR.File(str(path)) as f:
        ch = {k: np.asarray(v.pixels, np.float32) for k, v in f.channels().items()}
    rgba = ch.get("ViewLayer.Combined", ch.get("RGBA"))
    n = uv = None
    if "ViewLayer.UV.U" in ch:          # Blender's v runs up: glTF v = 1 - V
        uv = np.stack([ch["ViewLayer.UV.U"], 1.0 - ch["ViewLayer.UV.V"]], -1)
    if "ViewLayer.Normal.X" in ch:      # Blender is Z-up: glTF (x, y, z) = Blender (x, z, -y)
        n = np.stack([ch["ViewLayer.Normal.X"], ch["ViewLayer.Normal.Z"], -ch["ViewLayer.Normal.Y"]], -1)
        n /= np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
    return rgba[..., :3], rgba[..., 3], n, uv


def make_result(family: str, seed: int, res: int, iters: int, work: Path) -> Path:
    """A synthetic scan of one material family, fitted with the known lights (refine only)."""
    from mi_svbrdf.fit.run import run_fit
    from mi_svbrdf.fit.latent import LatentConfig
    from mi_svbrdf.fit.pipeline import FitConfig
    from mi_svbrdf.fit.refine import RefineConfig
    from mi_svbrdf.synth.generate import GenerateConfig, generate_scan
    scan, result = work / f"scan_{family}", work / f"result_{family}"
    if not (scan / "scan.json").is_file():
        generate_scan(seed, scan, res=res, config=GenerateConfig(material_family=family))
    if not (result / "lights.json").is_file():
        cfg = FitConfig(latent=LatentConfig(iterations=0), refine=RefineConfig(iterations=iters),
                        init="geometry", known_lights=True)
        run_fit(scan, result, cfg, progress=False, quiet=True, overwrite=True)
    return result


def make_constant(result: Path, work: Path) -> Path:
    """A copy of ``result`` with constant maps (k_d 0.5, k_s 0.04, α 0.3) and the geometric
    normals: checks the export (mesh, UVs, tangents, units) without texture filtering."""
    import numpy as np
    from mi_svbrdf.io.exr import write_exr
    from mi_svbrdf.render import Camera, load_geometry, trace_gbuffer
    out = work / "result_constant"
    if out.exists():
        shutil.rmtree(out)
    shutil.copytree(result, out)
    cam = Camera(**json.loads((out / "summary.json").read_text())["camera"])
    gb = trace_gbuffer(load_geometry(mesh=str(out / "object.ply")), cam)
    m = gb.mask[..., None]
    for name, v in (("diffuse", 0.5), ("specular", 0.04), ("roughness", 0.3)):
        write_exr(out / f"{name}.exr", np.where(m, v, 0.0).astype(np.float32))
    n = gb.scatter(gb.normals_np())
    dn = np.zeros_like(n)
    dn[..., 2] = 1.0
    for name, v in (("normal", n), ("base_normal", n), ("detail_normal", dn)):
        write_exr(out / f"{name}.exr", v)
    from mi_svbrdf.io.exr import write_mask
    write_mask(out / "mask.png", gb.mask)
    return out


def pick_lights(result: Path):
    """The capture camera, then two off-axis positions of the capture grid: the farthest one
    and the one nearest half that distance."""
    import numpy as np
    summary = json.loads((result / "summary.json").read_text())
    grid = np.asarray(json.loads((result / "lights.json").read_text())["positions"], float)
    o = np.asarray(summary["camera"]["origin"], float)
    d = np.linalg.norm(grid - o, axis=1)
    far = int(np.argmax(d))
    mid = int(np.argmin(np.abs(d - 0.5 * d[far]) + (np.arange(len(d)) == far) * 1e9))
    return [o.tolist(), grid[far].tolist(), grid[mid].tolist()], summary["camera"]


def our_renders(result: Path, lights):
    """mi_svbrdf's deferred renderer (shadows on) of a result under ``lights``."""
    import numpy as np
    from mi_svbrdf.io.result import load_result
    from mi_svbrdf.render import Camera, SVBRDFMaps, load_geometry, render_images, trace_gbuffer
    r = load_result(result)
    cam = Camera(**r["summary"]["camera"])
    scene = load_geometry(mesh=str(result / "object.ply"))
    gb = trace_gbuffer(scene, cam)
    maps = SVBRDFMaps.from_images(gb, r["diffuse"], r["specular"], r["roughness"][..., 0],
                                  r["detail_normal"], r["base_normal"])
    return np.asarray(render_images(scene, gb, maps, np.asarray(lights), r["lights"]["intensity"], True)), r


def shade_np(P, origin, light, n, kd, ks, alpha, intensity, diffuse="lambert"):
    """Our model in numpy (pixels ``(P, 3)`` arrays), with its Lambert diffuse or, as a
    diagnostic, the diffuse of Cycles 3.4's Principled BSDF (Burley's, with retro-reflection:
    ``k_d/π [(1 − F_L/2)(1 − F_V/2) + R (F_L + F_V + F_L F_V (R − 1))]``, ``F = (1 − cos)^5``,
    ``R = 2 r (l·h)²``, ``r = sqrt(α)``)."""
    import numpy as np
    a = np.clip(alpha, 0.02, 1.0)[:, None]
    t = light - P
    d2 = np.sum(t * t, axis=1, keepdims=True)
    w = t / np.sqrt(d2)
    v = origin - P
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    h = v + w
    h /= np.linalg.norm(h, axis=1, keepdims=True)
    nv, nw = np.sum(n * v, 1, keepdims=True), np.sum(n * w, 1, keepdims=True)
    nh, vh = np.sum(n * h, 1, keepdims=True), np.sum(v * h, 1, keepdims=True)
    nwc, nvc = np.maximum(nw, 0), np.maximum(nv, 1e-7)
    a2 = a * a
    D = a2 / (np.pi * (nh * nh * (a2 - 1) + 1) ** 2)
    g1 = lambda c: 2.0 / (c + np.sqrt(a2 + (1 - a2) * c * c))
    F = ks + (1 - ks) * np.clip(1 - vh, 0, 1) ** 5
    spec = F * D * g1(nwc) * g1(nvc) * 0.25 * nwc
    if diffuse == "lambert":
        fd = kd / np.pi
    else:
        FL, FV = (1 - nwc) ** 5, (1 - np.clip(nv, 0, 1)) ** 5
        R = 2.0 * np.sqrt(a) * vh * vh
        fd = kd / np.pi * ((1 - 0.5 * FL) * (1 - 0.5 * FV) + R * (FL + FV + FL * FV * (R - 1)))
    val = (fd * nwc + spec) * intensity / d2
    return np.where((nv > 0) & (nw > 0), val, 0.0)


def explained_render(result: Path, light, normal, uv, diffuse="lambert", encoded=True):
    """Our model fed what Blender's Principled BSDF gets: Blender's shading normals, the maps
    sampled bilinearly at Blender's UVs, k_s grey (its luminance, the importer's 0.3/0.6/0.1),
    and the diffuse ``diffuse`` (see :func:`shade_np`); shadows from our renderer."""
    import numpy as np
    from mi_svbrdf.io.result import load_result
    from mi_svbrdf.render import Camera, SVBRDFMaps, load_geometry, render_images, trace_gbuffer
    r = load_result(result)
    cam = Camera(**r["summary"]["camera"])
    scene = load_geometry(mesh=str(result / "object.ply"))
    gb = trace_gbuffer(scene, cam)
    ok = np.linalg.norm(normal, axis=-1) > 0.5
    n = np.where(ok[..., None], normal, r["normal"])
    if encoded:       # filter the textures as stored (sRGB colours, sqrt(alpha)), then decode
        from mi_svbrdf.io.exr import linear_to_srgb, srgb_to_linear
        kd, ks = (srgb_to_linear(np.clip(bilinear(linear_to_srgb(x), uv), 0, 1))
                  for x in (r["diffuse"], r["specular"]))
        al = bilinear(np.sqrt(np.clip(r["roughness"][..., 0], 0, 1)), uv) ** 2
    else:
        kd, ks, al = (bilinear(x, uv) for x in (r["diffuse"], r["specular"], r["roughness"][..., 0]))
    ks = np.repeat((ks @ np.array([0.3, 0.6, 0.1]))[..., None], 3, axis=-1)
    g = lambda img: gb.gather(img).astype(np.float64)
    P = gb.positions_np().astype(np.float64)
    nn = g(n)
    nn /= np.maximum(np.linalg.norm(nn, axis=1, keepdims=True), 1e-12)
    val = shade_np(P, np.asarray(cam.origin), np.asarray(light, float), nn, g(kd), g(ks), g(al),
                   float(r["lights"]["intensity"]), diffuse)
    # shadows: where our renderer (its own maps) is dark with shadows and lit without
    maps = SVBRDFMaps.from_images(gb, r["diffuse"], r["specular"], r["roughness"][..., 0],
                                  r["detail_normal"], r["base_normal"])
    with_s = render_images(scene, gb, maps, np.asarray([light]), r["lights"]["intensity"], True)[0]
    without = render_images(scene, gb, maps, np.asarray([light]), r["lights"]["intensity"], False)[0]
    lit = ~((with_s.sum(-1) <= 1e-9) & (without.sum(-1) > 1e-9))
    return gb.scatter(val.astype(np.float32)) * lit[..., None]


def bilinear(img, uv):
    """``img (H, W[, C])`` sampled bilinearly at glTF UVs ``uv (H, W, 2)`` (texel centres at
    ((i + 0.5) / W, (j + 0.5) / H)), clamped at the border."""
    import numpy as np
    H, W = img.shape[:2]
    x = np.clip(uv[..., 0] * W - 0.5, 0, W - 1)
    y = np.clip(uv[..., 1] * H - 0.5, 0, H - 1)
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    x1, y1 = np.minimum(x0 + 1, W - 1), np.minimum(y0 + 1, H - 1)
    fx, fy = x - x0, y - y0
    if img.ndim == 3:
        fx, fy = fx[..., None], fy[..., None]
    return ((img[y0, x0] * (1 - fx) + img[y0, x1] * fx) * (1 - fy) +
            (img[y1, x0] * (1 - fx) + img[y1, x1] * fx) * fy)


def object_pixels(mask, alpha):
    """The result's mask eroded by one pixel (no silhouette pixels), where Blender's alpha is 1."""
    m = mask.copy()
    er = m.copy()
    er[1:] &= m[:-1]; er[:-1] &= m[1:]; er[:, 1:] &= m[:, :-1]; er[:, :-1] &= m[:, 1:]
    return er & (alpha > 0.999)


def compare(ours, blender, sel):
    """Relative L1 Σ|B − M| / ΣM and bias ΣB / ΣM over the pixels ``sel`` and the channels."""
    import numpy as np
    o, b = ours[sel], blender[sel]
    return {"rel_l1": round(float(np.abs(b - o).sum() / max(o.sum(), 1e-12)), 4),
            "bias": round(float(b.sum() / max(o.sum(), 1e-12)), 4), "pixels": int(sel.sum())}


def sheet(path: Path, rows: list, title: str):
    """One PNG of the rows (:func:`common.sheet`)."""
    import common
    common.sheet(path, rows, title, height=2.1)


def calibrate_figures(exr) -> dict:
    """The calibration render against (1/π) cos / d² at each pixel's plane point (camera 3
    above the plane, fov 0.05 rad, light 1 above it, 16² pixels)."""
    import numpy as np
    rgb, _, _, _ = _read_exr_layers(exr)
    h = 3.0 * math.tan(0.025)
    x = (np.arange(16) + 0.5) / 16 * 2 * h - h
    r2 = x[None, :] ** 2 + x[:, None] ** 2
    expected = (1.0 / math.pi) / (1.0 + r2) ** 1.5
    return {"calibration_plane_mean": float(rgb[..., 0].mean()), "expected_mean": float(expected.mean()),
            "ratio": float(rgb[..., 0].mean() / expected.mean()),
            "max_pixel_rel_err": float(np.abs(rgb[..., 0] / expected - 1).max())}


EXPLANATION = """What the figures say (measured with this script's diagnostics):

* **The export itself is faithful.** Blender's shading normals (its own MikkTSpace tangents
  from the exported UVs and normals, the normal texture filtered) are within 0.18–0.20°
  (median) of the fitted normals. Fed the inputs Blender's BSDF got (its normal and UV passes,
  k_s as its luminance) and Burley's diffuse, our model matches the corrected renders to
  0.5–1.2 % on all three results; texel (Closest) lookups change the figures by at most 0.2
  points.
* **Blender 3.4's importer mishandles KHR_materials_specular** (its
  `gltf2_blender_KHR_materials_specular.py`): it computes the Principled "Specular" from the
  *sRGB-encoded* specular-colour texture values (Blender's `Image.pixels` of an 8-bit image)
  times `specularColorFactor`, keeps only their luminance, and stores the result in an 8-bit
  image, so Specular is clipped to 1 (F0 ≤ 0.08; see the importer table). It also derives a
  Specular Tint (towards the base colour) from those values.
  A k_s of 0.04 comes out too bright (bias 1.05–1.06, constant row), a fitted k_s of 0.1–0.2
  too dark (bias 0.80–0.96). "Corrected" (`--no-fix-specular` skips it) drives Specular by the
  luminance of the linearised texture / 0.08, with no tint.
* **Principled BSDF v1 has no coloured F0**: Specular is a scalar, Specular Tint only tints
  towards the base colour. Coloured k_s (both fitted results here: the fit's k_s is not grey)
  becomes its luminance; this is most of what separates the corrected renders of the fitted
  results from ours (corrected vs ours 6.7–10.9 % on the dielectric; vs our model with grey
  k_s and Lambert's diffuse 2.2–3.2 %).
* **Principled v1's diffuse is Burley's, not Lambert**: brighter towards grazing, 2–3 % over
  these objects (constant row: corrected vs ours 2.1–2.8 %, vs our model with Burley's diffuse
  0.5–0.8 %). On the sphere (`--bsdf-check` table) Cycles matches our model with Burley's
  diffuse to 0.03 % and is 24 % above Lambert at n·v 0.25–0.35, 84 % at 0.05–0.15; its
  specular alone matches our GGX/Smith/Schlick to 0.03 %.
  The sum matches too: Cycles 3.4's Principled v1 adds diffuse and specular without the
  (1 − F) layering glTF specifies, so that difference of the glTF model from ours does not
  show here; a viewer that follows the spec darkens the diffuse by about k_s at normal
  incidence (not measured).
* **The metal** is a fitted `metal`-family result whose k_s (0.12–0.19) the fit kept
  dielectric-like (metallic = 0 always): the same causes, the importer's clipping weighing
  more (bias 0.80–0.88 as imported, 1.04–1.06 corrected, 7.7–10.1 % corrected vs ours).

The 5 % target on the dielectric holds for grey k_s with the importer's specular corrected
(constant row, 2.1–2.8 %); it does not hold as imported (5.3–6.0 % constant, 10.1–17.1 %
fitted) nor for the fitted dielectric's coloured k_s in Principled v1 (6.7–10.9 % corrected),
for the reasons above.
"""


BSDF_CASES = {"diffuse": {"kd": 0.5, "specular": 0.0, "roughness": 0.6},
              "specular": {"kd": 0.0, "specular": 0.5, "roughness": 0.6},
              "both": {"kd": 0.5, "specular": 0.5, "roughness": 0.6}}


def bsdf_check(exe, work: Path) -> dict:
    """Cycles' Principled BSDF on a unit sphere (camera and light 3 units away, 64²) against
    :func:`shade_np` with Lambert's and with Burley's diffuse: relative L1, and the median ratio
    Cycles / ours per band of n·v."""
    import numpy as np
    out = {}
    t = 1.05 / math.sqrt(8)
    ii, jj = np.meshgrid(np.arange(64), np.arange(64))
    d = np.stack([((ii + .5) / 64 * 2 - 1) * t, np.ones((64, 64)), (1 - (jj + .5) / 64 * 2) * t], -1)
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    o = np.array([0.0, -3.0, 0.0])
    b = d @ o
    disc = b * b - (o @ o - 1)
    p = o + (-b - np.sqrt(np.maximum(disc, 0)))[..., None] * d
    for name, c in BSDF_CASES.items():
        run_blender(exe, {"bsdf_check": c, "samples": 4, "camera": {"width": 64, "height": 64}},
                    work / f"bsdf_{name}")
        rgb, al, _, _ = _read_exr_layers(work / f"bsdf_{name}" / "import_00.exr")
        sel = (al > 0.999) & (disc > 0)
        P = p[sel]
        n = P / np.linalg.norm(P, axis=1, keepdims=True)
        nv = np.sum(n * (o - P) / np.linalg.norm(o - P, axis=1, keepdims=True), 1)
        m = len(P)
        rec = {}
        for dif in ("lambert", "principled_v1"):
            v = shade_np(P, o, o, n, np.full((m, 3), c["kd"]), np.full((m, 3), 0.08 * c["specular"]),
                         np.full(m, c["roughness"] ** 2), 1.0, dif)
            bl = rgb[sel]
            ratio = bl[:, 0] / np.maximum(v[:, 0], 1e-12)
            rec[dif] = {"rel_l1": round(float(np.abs(bl - v).sum() / v.sum()), 4),
                        "median_ratio_by_nv": {f"{lo:.2f}-{hi:.2f}": round(float(np.median(ratio[(nv >= lo) & (nv < hi)])), 3)
                                               for lo, hi in ((0.9, 1.0), (0.5, 0.7), (0.25, 0.35), (0.05, 0.15))}}
        out[name] = rec
    return out


COMMAND = ("nice -n 10 .venv/bin/python benchmarks/blender_roundtrip.py --res 128 --iters 150 "
           "--samples 8 --sheet docs/blender_roundtrip.png --write")


def benchmarks_md(report: dict, calibration: dict, bsdf: dict) -> str:
    """The BENCHMARKS.md section of a report."""
    lines = [
        f"Command: `{COMMAND}` — {report['date']}, {report['machine']}, Blender "
        f"{next(iter(report['results'].values()))['blender'].get('blender', '?')} (Debian), Cycles CPU, "
        f"{report['res']}², {report['samples']} spp, direct light only, Gaussian pixel filter 0.01 px, "
        "light threshold 0.",
        "",
        "Each result (a synthetic scan of the `paint` or `metal` family, fitted with the known "
        "lights, 150 refine iterations; and the dielectric's mesh with constant maps k_d 0.5, "
        "k_s 0.04, α 0.3 and the geometric normals) is exported with `mi-svbrdf export --format glb`, "
        "imported by Blender's own glTF importer and rendered from the capture camera under a point "
        "light at the camera, then at two positions of the capture grid. Figures: relative L1 "
        "Σ|B − M| / ΣM over the object pixels (mask eroded by 1 px, Blender alpha 1) and channels, "
        "and the bias ΣB / ΣM, against mi_svbrdf's renderer M (shadows on).",
        "",
        "| result | k_s mean (RGB) | light | as imported | importer's specular corrected | + texel lookups (Closest) | corrected vs our model fed Blender's inputs, Lambert / Principled diffuse |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    f = lambda d: f"{d['rel_l1']:.3f} (bias {d['bias']:.3f})"
    for kind, e in report["results"].items():
        for i, rec in enumerate(e["per_light"]):
            name = "camera" if i == 0 else "grid " + ",".join(f"{x:g}" for x in rec["light"])
            ks = ", ".join(f"{x:.3f}" for x in e["k_s_mean"])
            lines.append(f"| {kind} ({e['family']}) | {ks} | {name} | {f(rec['import'])} | {f(rec['fixed'])} | "
                         f"{f(rec['fixed_closest'])} | {rec['fixed_vs_explained_lambert']['rel_l1']:.3f} / "
                         f"{rec['fixed_vs_explained_principled_v1']['rel_l1']:.3f} |")
    lines += ["", "Blender's shading normal (its normal pass) against the fitted normal, camera light, degrees:", "",
              "| result | as imported (Linear textures): mean / median / p95 | Closest: mean / median / p95 |",
              "| --- | --- | --- |"]
    for kind, e in report["results"].items():
        nd = e.get("normal_deg", {})
        g = lambda d: f"{d['mean']:.2f} / {d['median']:.2f} / {d['p95']:.2f}" if d else "-"
        lines.append(f"| {kind} | {g(nd.get('import'))} | {g(nd.get('fixed_closest'))} |")
    lines += ["", "What Blender's importer made of `KHR_materials_specular` (object texels): the fraction "
              "whose Principled Specular is clipped at 1, and the median Specular Tint:", "",
              "| result | Specular clipped at 1 | Specular Tint median |", "| --- | --- | --- |"]
    for kind, e in report["results"].items():
        b = e["blender"]
        lines.append(f"| {kind} | {b.get('importer_specular_clipped_fraction', float('nan')):.3f} | "
                     f"{b.get('importer_specular_tint_median', float('nan')):.3f} |")
    lines += ["", "Cycles' Principled BSDF alone (`--bsdf-check`: a smooth unit sphere, camera and point light "
              "3 units away, Base Color k_d, Specular 0.5 = F0 0.04, Roughness 0.6) against our model "
              "with Lambert's or with Burley's diffuse: relative L1, and the median ratio Cycles / ours "
              "per band of n·v:", "",
              "| case | diffuse model | rel L1 | n·v 0.9–1 | 0.5–0.7 | 0.25–0.35 | 0.05–0.15 |",
              "| --- | --- | --- | --- | --- | --- | --- |"]
    for name, rec in bsdf.items():
        for dif, r in rec.items():
            q = list(r["median_ratio_by_nv"].values())
            lines.append(f"| {name} | {'Lambert (ours)' if dif == 'lambert' else 'Burley (Principled v1)'} | "
                         f"{r['rel_l1']:.4f} | " + " | ".join(f"{x:.3f}" for x in q) + " |")
    lines += ["", f"Light units: `--calibrate` (a white Lambertian plane 1 unit under a 4π W point light) "
              f"renders at {calibration['ratio']:.5f} × the expected (1/π) cos/d² (largest pixel error "
              f"{calibration['max_pixel_rel_err']:.1e}): a Cycles point light of P watts is our intensity "
              "I = P / (4π).", ""]
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="/tmp/blender_roundtrip", help="work folder (kept)")
    ap.add_argument("--res", type=int, default=128, help="scan and render resolution (default 128)")
    ap.add_argument("--samples", type=int, default=8, help="Cycles samples per pixel (default 8)")
    ap.add_argument("--iters", type=int, default=150, help="refine iterations of each fit (default 150)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--families", default="paint,metal", help="dielectric,metal material families")
    ap.add_argument("--no-fix-specular", action="store_true", help="skip the corrected-importer renders")
    ap.add_argument("--calibrate", action="store_true", help="only check Blender's light units")
    ap.add_argument("--bsdf-check", action="store_true",
                    help="only compare Cycles' Principled BSDF with our model on a sphere")
    ap.add_argument("--sheet", default=None, help="also write the comparison sheet here (e.g. docs/blender_roundtrip.png)")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--from-report", default=None, metavar="REPORT_JSON",
                    help="only rewrite the BENCHMARKS.md section from a saved report.json of --write")
    ap.add_argument("--write", action="store_true", help="update BENCHMARKS.md")
    a = ap.parse_args(argv)
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    sys.path.insert(0, os.path.dirname(__file__))
    import numpy as np
    import common
    if a.from_report:
        rep = json.loads(Path(a.from_report).read_text())
        common.update_benchmarks_md("glTF export round trip in Blender (`benchmarks/blender_roundtrip.py`)",
                                    benchmarks_md(rep, rep["calibration"], rep["bsdf_check"]) + "\n" + EXPLANATION)
        return rep
    exe = ensure_blender()
    work = Path(a.out)
    work.mkdir(parents=True, exist_ok=True)
    if a.bsdf_check:
        out = bsdf_check(exe, work)
        print(json.dumps(out))
        return out
    if a.calibrate:
        run_blender(exe, {"calibrate": True, "samples": 4, "camera": {"width": 16, "height": 16}},
                    work / "calibrate")
        out = calibrate_figures(work / "calibrate" / "import_00.exr")
        print(json.dumps(out))
        return out
    common.setup()
    from mi_svbrdf.io.export import ExportConfig, export_glb
    report = {"date": common.today(), "machine": common.machine(), "res": a.res, "samples": a.samples,
              "results": {}}
    rows = []
    fams = a.families.split(",")
    cases = [("dielectric", fams[0]), ("metal", fams[1]), ("constant", fams[0])]
    for kind, fam in cases:
        t0 = time.perf_counter()
        result = make_result(fam, a.seed, a.res, a.iters, work)
        if kind == "constant":
            result = make_constant(result, work)
            fam = "constant maps on the dielectric's mesh"
        t_fit = time.perf_counter() - t0
        glb = work / f"{kind}.glb"
        # base colour = k_d, as the Blender 3.4 rows were measured (no (1 - F) layering there)
        export_glb(result, glb, ExportConfig(compensate_layering=False), overwrite=True)
        lights, cam = pick_lights(result)
        ours, r = our_renders(result, lights)
        bdir = work / f"blender_{kind}"
        info = run_blender(exe, {"glb": str(glb), "camera": cam, "lights": lights,
                                 "intensity": 1.0, "samples": a.samples,
                                 "fix_specular": not a.no_fix_specular}, bdir)
        I = float(r["lights"]["intensity"])
        m = r["mask"]
        entry = {"family": fam, "result": str(result), "glb": str(glb), "intensity": I,
                 "k_s_mean": r["specular"][m].mean(axis=0).round(4).tolist(),
                 "k_d_mean": r["diffuse"][m].mean(axis=0).round(4).tolist(),
                 "alpha_mean": round(float(r["roughness"][m][:, 0].mean()), 4),
                 "lights": lights, "blender": info, "fit_seconds": round(t_fit, 1), "per_light": []}
        imgs = []
        for i, p in enumerate(lights):
            rec = {"light": [round(x, 3) for x in p]}
            for tag in ("import", "fixed", "fixed_closest"):
                f = bdir / f"{tag}_{i:02d}.exr"
                if not f.is_file():
                    continue
                rgb, al, nb, uvb = _read_exr_layers(f)
                rgb = rgb * I                           # Blender rendered with I = 1
                sel = object_pixels(m, al)
                rec[tag] = compare(ours[i], rgb, sel)
                if tag == "fixed" and nb is not None:
                    # what remains once our model is fed what Blender's BSDF gets
                    for dif in ("lambert", "principled_v1"):
                        ex = explained_render(result, p, nb, uvb, dif)
                        rec[f"fixed_vs_explained_{dif}"] = compare(ex, rgb, sel)
                if tag == "import":
                    b_img = rgb
                if i == 0 and nb is not None:           # Blender's shading normal vs the fit's
                    nf = r["normal"] / np.maximum(np.linalg.norm(r["normal"], axis=-1, keepdims=True), 1e-12)
                    ang = np.degrees(np.arccos(np.clip(np.sum(nb[sel] * nf[sel], -1), -1, 1)))
                    entry.setdefault("normal_deg", {})[tag] = {
                        "mean": round(float(ang.mean()), 3), "median": round(float(np.median(ang)), 3),
                        "p95": round(float(np.percentile(ang, 95)), 3)}
            entry["per_light"].append(rec)
            name = "camera light" if i == 0 else f"grid light {i}"
            imgs += [(f"mi_svbrdf, {name}", np.clip(ours[i], 0, None)), (f"Blender, {name}", b_img)]
        rows.append((kind, imgs))
        report["results"][kind] = entry
    sheet(work / "sheet.png", rows, "exported .glb rendered by Blender 3.4 Cycles (imported as is) "
          "beside mi_svbrdf's own renderer")
    if a.sheet:
        shutil.copy2(work / "sheet.png", a.sheet)
    (work / "report.json").write_text(json.dumps(report, indent=1))
    if a.write:
        run_blender(exe, {"calibrate": True, "samples": 4, "camera": {"width": 16, "height": 16}},
                    work / "calibrate")
        cal = calibrate_figures(work / "calibrate" / "import_00.exr")
        report["calibration"] = cal
        report["bsdf_check"] = bsdf_check(exe, work)
        (work / "report.json").write_text(json.dumps(report, indent=1))
        body = benchmarks_md(report, cal, report["bsdf_check"])
        common.update_benchmarks_md("glTF export round trip in Blender (`benchmarks/blender_roundtrip.py`)",
                                    body + "\n" + EXPLANATION)
    if a.json:
        print(json.dumps(report))
    else:
        for kind, e in report["results"].items():
            for rec in e["per_light"]:
                s = "  ".join(f"{t}: rel L1 {rec[t]['rel_l1']:.3f} bias {rec[t]['bias']:.3f}"
                              for t in ("import", "fixed", "fixed_closest", "fixed_vs_explained_lambert", "fixed_vs_explained_principled_v1") if t in rec)
                print(f"{kind:10s} light {rec['light']}: {s}")
    return report


if __name__ == "__main__":
    if IN_BLENDER:
        blender_main(sys.argv[sys.argv.index("--") + 1])
    else:
        main()
