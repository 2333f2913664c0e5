"""Export of a fit result (issue 16): glTF 2.0 .glb, PNG texture set, Mitsuba folder.

The checks read the files back with independent code (pygltflib, trimesh, OpenCV, Khronos'
validator), not with the exporter's own helpers.
"""
import json
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from mi_svbrdf.cli import main as cli_main
from mi_svbrdf.fit.run import run_fit
from mi_svbrdf.fit.latent import LatentConfig
from mi_svbrdf.fit.pipeline import FitConfig
from mi_svbrdf.fit.refine import RefineConfig
from mi_svbrdf.io.exr import read_exr, srgb_to_linear
from mi_svbrdf.io.export import ExportConfig, export
from mi_svbrdf.render.camera import Camera
from mi_svbrdf.synth.generate import generate_scan

ROOT = Path(__file__).resolve().parent.parent
#: the tangent frame must reproduce the fitted normal to this angle (8-bit texture quantisation
#: alone gives at most ~0.4 degrees)
NORMAL_MAX_DEG = 1.0


@pytest.fixture(scope="module")
def result(tmp_path_factory):
    d = tmp_path_factory.mktemp("export")
    generate_scan(3, d / "scan", res=48)
    cfg = FitConfig(latent=LatentConfig(iterations=0), refine=RefineConfig(iterations=20),
                    init="geometry", known_lights=True)
    run_fit(d / "scan", d / "result", cfg, progress=False, quiet=True)
    return d / "result"


@pytest.fixture(scope="module")
def glb(result, tmp_path_factory):
    out = tmp_path_factory.mktemp("glb") / "object.glb"
    info = export(result, out, "glb")
    assert out.is_file() and info["faces"] > 0
    return out


def _gltf(path):
    import pygltflib
    return pygltflib.GLTF2().load_binary(str(path))


def _accessor(doc, index):
    import pygltflib
    acc = doc.accessors[index]
    view = doc.bufferViews[acc.bufferView]
    blob = doc.binary_blob()
    dtype = {pygltflib.FLOAT: np.float32, pygltflib.UNSIGNED_INT: np.uint32,
             pygltflib.UNSIGNED_SHORT: np.uint16}[acc.componentType]
    width = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4}[acc.type]
    start = view.byteOffset + (acc.byteOffset or 0)
    a = np.frombuffer(blob, dtype=dtype, count=acc.count * width, offset=start)
    return a.reshape(acc.count, width) if width > 1 else a


def _image(doc, texture_index):
    import cv2
    img = doc.images[doc.textures[texture_index].source]
    view = doc.bufferViews[img.bufferView]
    data = doc.binary_blob()[view.byteOffset:view.byteOffset + view.byteLength]
    assert img.mimeType == "image/png"
    a = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    return a[..., [2, 1, 0, 3]] if a.shape[-1] == 4 else a[..., ::-1]


def _mesh(doc):
    prim = doc.meshes[0].primitives[0]
    at = prim.attributes
    return (_accessor(doc, prim.indices).reshape(-1, 3), _accessor(doc, at.POSITION),
            _accessor(doc, at.NORMAL), _accessor(doc, at.TANGENT), _accessor(doc, at.TEXCOORD_0))


def _in_interval(x, lo, hi, eps=1e-6):
    return bool(np.all((x >= np.minimum(lo, hi) - eps) & (x <= np.maximum(lo, hi) + eps)))


def test01_glb_mesh_accessors_counts_bounds_and_uvs(result, glb):
    doc = _gltf(glb)
    faces, pos, nrm, tan, uv = _mesh(doc)
    prim = doc.meshes[0].primitives[0]
    assert doc.accessors[prim.indices].count == faces.size and faces.max() < len(pos)
    for k in (prim.attributes.NORMAL, prim.attributes.TANGENT, prim.attributes.TEXCOORD_0):
        assert doc.accessors[k].count == len(pos)
    acc = doc.accessors[prim.attributes.POSITION]
    assert np.allclose(acc.min, pos.min(axis=0)) and np.allclose(acc.max, pos.max(axis=0))
    assert uv.min() >= 0.0 and uv.max() <= 1.0
    assert np.allclose(np.linalg.norm(nrm, axis=1), 1, atol=1e-5)
    assert np.allclose(np.linalg.norm(tan[:, :3], axis=1), 1, atol=1e-5)
    assert np.all(np.abs(tan[:, 3]) == 1) and np.abs(np.sum(tan[:, :3] * nrm, axis=1)).max() < 1e-4
    # every vertex is a vertex of object.ply, and its UV is its capture-camera projection
    import trimesh
    ply = trimesh.load(str(result / "object.ply"), process=False)
    cam = Camera(**json.loads((result / "summary.json").read_text())["camera"])
    d = np.linalg.norm(pos[:, None, :].astype(np.float64) - ply.vertices[None, ::1], axis=2).min(axis=1)
    assert d.max() < 1e-5
    assert np.abs(uv - cam.project_np(pos)).max() < 1e-5
    # counter-clockwise seen from the camera: every face's normal points towards it
    p = pos[faces].astype(np.float64)
    fn = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    assert np.all(np.sum(fn * (np.asarray(cam.origin) - p.mean(axis=1)), axis=1) > 0)
    # the glTF camera node is the capture camera: it projects the vertices to their UVs
    node = [n for n in doc.nodes if n.camera is not None][0]
    M = np.asarray(node.matrix, np.float64).reshape(4, 4).T
    persp = doc.cameras[node.camera].perspective
    q = (np.c_[pos, np.ones(len(pos))] @ np.linalg.inv(M).T)[:, :3]       # camera space, -Z forward
    ty = np.tan(persp.yfov / 2)
    u = 0.5 + 0.5 * q[:, 0] / (-q[:, 2] * ty * persp.aspectRatio)
    v = 0.5 - 0.5 * q[:, 1] / (-q[:, 2] * ty)
    assert np.abs(np.c_[u, v] - uv).max() < 1e-5


def test02_textures_decode_to_the_maps_within_8_bit_quantisation(result, glb, tmp_path):
    import pygltflib
    doc = _gltf(glb)
    mat = doc.materials[0]
    pbr = mat.pbrMetallicRoughness
    assert pbr.metallicFactor == 0.0 and pbr.roughnessFactor == 1.0
    assert mat.alphaMode == pygltflib.MASK
    base = _image(doc, pbr.baseColorTexture.index)
    mr = _image(doc, pbr.metallicRoughnessTexture.index)
    spec_ext = mat.extensions["KHR_materials_specular"]
    ior = mat.extensions["KHR_materials_ior"]["ior"]
    spec = _image(doc, spec_ext["specularColorTexture"]["index"])
    maps = {k: read_exr(result / f"{k}.exr") for k in ("diffuse", "specular", "roughness")}
    m = base[..., 3] == 255
    assert m.sum() > 0.9 * (read_exr(result / "normal.exr").any(axis=-1)).sum()
    assert np.all(base[..., 3][~m] == 0)
    q = base[..., :3][m].astype(np.float64) / 255
    lo, hi = srgb_to_linear(np.clip(q - 0.5 / 255, 0, 1)), srgb_to_linear(np.clip(q + 0.5 / 255, 0, 1))
    # the default undoes glTF's (1 - F) at normal incidence: base colour = k_d / (1 - k_s)
    kd = np.clip(maps["diffuse"][m], 0, 1)
    ks = np.clip(maps["specular"][m], 0, 1)
    assert _in_interval(np.clip(kd / np.maximum(1 - ks, 1e-3), 0, 1), lo, hi, eps=1e-5)
    # without the compensation, the base colour is k_d itself
    plain = tmp_path / "plain.glb"
    export(result, plain, "glb", ExportConfig(layering="none"))
    q = _image(_gltf(plain), pbr.baseColorTexture.index)[..., :3][m].astype(np.float64) / 255
    lo, hi = srgb_to_linear(np.clip(q - 0.5 / 255, 0, 1)), srgb_to_linear(np.clip(q + 0.5 / 255, 0, 1))
    assert _in_interval(kd, lo, hi)
    # roughness: G = sqrt(alpha); metallic (B) = 0
    g = mr[..., 1][m].astype(np.float64) / 255
    alpha = maps["roughness"][..., 0][m]
    assert _in_interval(alpha, np.clip(g - 0.5 / 255, 0, 1) ** 2, (g + 0.5 / 255) ** 2)
    assert np.all(mr[..., 2] == 0)
    # F0 = min(F0(ior) * specularColorFactor * texture, 1) * specularFactor = k_s
    f0_ior = ((ior - 1) / (ior + 1)) ** 2
    fac = np.asarray(spec_ext["specularColorFactor"]) * f0_ior * spec_ext.get("specularFactor", 1.0)
    s = spec[m].astype(np.float64) / 255
    lo = np.minimum(srgb_to_linear(np.clip(s - 0.5 / 255, 0, 1)) * fac, 1)
    hi = np.minimum(srgb_to_linear(np.clip(s + 0.5 / 255, 0, 1)) * fac, 1)
    assert _in_interval(maps["specular"][m], lo, hi)


def _uv_face_per_texel(faces, pos, uv, cam):
    """Independent point-in-triangle search: for each texel centre, the nearest face (from the
    camera) whose UV triangle holds it, and its UV barycentrics."""
    H, W = cam.height, cam.width
    jj, ii = np.mgrid[0:H, 0:W]
    c = np.c_[(ii.ravel() + 0.5) / W, (jj.ravel() + 0.5) / H]
    t = uv[faces].astype(np.float64)
    a, b, cc = t[:, 0], t[:, 1], t[:, 2]
    depth = (pos.astype(np.float64) - np.asarray(cam.origin)) @ cam.axes()[2]
    best = np.full(len(c), -1)
    bary = np.zeros((len(c), 3))
    bestd = np.full(len(c), np.inf)
    den = (b[:, 1] - cc[:, 1]) * (a[:, 0] - cc[:, 0]) + (cc[:, 0] - b[:, 0]) * (a[:, 1] - cc[:, 1])
    for s in range(0, len(c), 256):
        p = c[s:s + 256, None, :]
        l0 = ((b[:, 1] - cc[:, 1]) * (p[..., 0] - cc[:, 0]) + (cc[:, 0] - b[:, 0]) * (p[..., 1] - cc[:, 1])) / den
        l1 = ((cc[:, 1] - a[:, 1]) * (p[..., 0] - cc[:, 0]) + (a[:, 0] - cc[:, 0]) * (p[..., 1] - cc[:, 1])) / den
        l2 = 1 - l0 - l1
        inside = (l0 >= -1e-9) & (l1 >= -1e-9) & (l2 >= -1e-9)
        z = np.where(inside, l0 * depth[faces[:, 0]] + l1 * depth[faces[:, 1]] + l2 * depth[faces[:, 2]], np.inf)
        k = np.argmin(z, axis=1)
        ok = np.isfinite(z[np.arange(len(k)), k])
        rows = np.arange(s, s + len(k))
        best[rows[ok]] = k[ok]
        bestd[rows[ok]] = z[np.arange(len(k)), k][ok]
        bary[rows] = np.stack([l0, l1, l2], -1)[np.arange(len(k)), k]
    return best.reshape(H, W), bary.reshape(H, W, 3)


def test03_tangent_frame_reproduces_the_fitted_normal_at_texel_centres(result, glb):
    doc = _gltf(glb)
    faces, pos, nrm, tan, uv = _mesh(doc)
    cam = Camera(**json.loads((result / "summary.json").read_text())["camera"])
    mat = doc.materials[0]
    ntex = _image(doc, mat.normalTexture.index).astype(np.float64) / 255 * 2 - 1
    m = _image(doc, mat.pbrMetallicRoughness.baseColorTexture.index)[..., 3] == 255
    face, bary = _uv_face_per_texel(faces, pos, uv, cam)
    assert np.all(face[m] >= 0)
    f = faces[face[m]]
    w = bary[m][..., None]
    unit = lambda v: v / np.linalg.norm(v, axis=-1, keepdims=True)
    N = unit(np.sum(w * nrm[f], axis=1))
    T = unit(np.sum(w * tan[f][..., :3], axis=1))
    B = unit(np.sum(w * np.cross(nrm[f], tan[f][..., :3]) * tan[f][..., 3:], axis=1))
    x = ntex[m]
    n = unit(x[:, :1] * T + x[:, 1:2] * B + x[:, 2:3] * N)
    fitted = unit(read_exr(result / "normal.exr")[m].astype(np.float64))
    err = np.degrees(np.arccos(np.clip(np.sum(n * fitted, axis=1), -1, 1)))
    assert err.max() < NORMAL_MAX_DEG, f"max {err.max():.3f} deg, mean {err.mean():.3f}"
    # +Y up the image: for a surface facing the camera, B points along the camera's up
    facing = N @ -cam.axes()[2] > 0.95
    assert facing.any() and np.all(B[facing] @ cam.axes()[1] > 0.5)


def test04_trimesh_loads_the_glb(glb):
    import trimesh
    scene = trimesh.load(str(glb))
    geoms = list(scene.geometry.values())
    doc = _gltf(glb)
    faces, pos, *_ = _mesh(doc)
    assert len(geoms) == 1 and len(geoms[0].faces) == len(faces)
    assert geoms[0].visual.uv is not None and len(geoms[0].visual.uv) == len(geoms[0].vertices)


def _validator():
    node = shutil.which("node")
    lib = ROOT / ".tools" / "node_modules" / "gltf-validator"
    return node, lib


def test05_khronos_validator_reports_no_errors_or_warnings(glb):
    node, lib = _validator()
    if node is None:
        pytest.skip("glTF-Validator not run: node is not installed (scripts/setup.sh installs "
                    "npm's gltf-validator into .tools/ when node and npm are present)")
    if not lib.is_dir():
        if os.environ.get("CI"):
            pytest.fail(f"{lib}: missing although node is installed (scripts/setup.sh installs it)")
        pytest.skip(f"glTF-Validator not run: {lib} missing (run scripts/setup.sh with npm present)")
    r = subprocess.run([node, str(ROOT / "scripts" / "gltf_validate.js"), str(glb)],
                       capture_output=True, text=True, timeout=120)
    report = json.loads(r.stdout)
    issues = report["issues"]
    bad = [m for m in issues["messages"] if m["severity"] <= 1]
    assert issues["numErrors"] == 0 and issues["numWarnings"] == 0, bad
    assert r.returncode == 0
    assert report["info"]["totalTriangleCount"] == len(_mesh(_gltf(glb))[0])


def test06_texture_set_files_and_conventions(result, glb, tmp_path):
    import cv2
    import trimesh
    out = tmp_path / "tex"
    export(result, out, "textures")
    meta = json.loads((out / "material.json").read_text())
    for name in meta["files"]:
        assert (out / name).is_file(), name
    assert meta["files"]["base_color.png"]["colorspace"] == "sRGB"
    assert meta["files"]["roughness.png"]["colorspace"] == "linear"
    assert "OpenGL" in meta["files"]["normal.png"]["convention"]
    alpha16 = cv2.imread(str(out / "alpha.png"), cv2.IMREAD_UNCHANGED)
    rough8 = cv2.imread(str(out / "roughness.png"), cv2.IMREAD_UNCHANGED)
    mask = cv2.imread(str(out / "mask.png"), cv2.IMREAD_UNCHANGED) > 0
    assert alpha16.dtype == np.uint16 and rough8.dtype == np.uint8
    alpha = read_exr(result / "roughness.exr")[..., 0]
    assert np.abs(alpha16[mask] / 65535.0 - alpha[mask]).max() <= 0.5 / 65535 + 1e-6
    assert np.abs(rough8[mask] / 255.0 - np.sqrt(alpha[mask])).max() <= 0.5 / 255 + 1e-6
    doc = _gltf(glb)
    # the same tangent-space normal texture as in the .glb
    n_png = cv2.imread(str(out / "normal.png"))[..., ::-1]
    assert np.array_equal(n_png, _image(doc, doc.materials[0].normalTexture.index))
    obj = trimesh.load(str(out / "mesh.obj"), process=False)
    uv_glb = _mesh(doc)[4]
    assert len(obj.faces) == len(_mesh(doc)[0])
    assert np.allclose(np.sort(obj.visual.uv[:, 0]), np.sort(uv_glb[:, 0]), atol=1e-5)


def test07_mitsuba_folder_loads_from_any_working_directory(result, tmp_path, monkeypatch):
    import mitsuba as mi
    out = tmp_path / "deep" / "mitsuba"
    export(result, out, "mitsuba")
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    scene = mi.load_file(str(out / "scene.xml"), spp=2)
    img = mi.render(scene).numpy()
    assert np.isfinite(img).all() and img.max() > 0.01
    # a relative path from another folder works too
    monkeypatch.chdir(tmp_path / "deep")
    assert mi.load_file("mitsuba/scene.xml", spp=2) is not None


def test08_cli_exports_all_formats_and_never_overwrites_silently(result, tmp_path, capsys):
    g = tmp_path / "o.glb"
    assert cli_main(["export", str(result), "--out", str(g)]) == 0
    before = g.read_bytes()
    assert cli_main(["export", str(result), "--out", str(g)]) == 2
    assert "exists" in capsys.readouterr().err and g.read_bytes() == before
    assert cli_main(["export", str(result), "--out", str(g), "--overwrite", "--no-camera"]) == 0
    assert _gltf(g).cameras == []
    assert cli_main(["export", str(result), "--format", "textures", "--out", str(tmp_path / "t")]) == 0
    assert cli_main(["export", str(result), "--format", "mitsuba", "--out", str(tmp_path / "m")]) == 0
    assert (tmp_path / "t" / "material.json").is_file() and (tmp_path / "m" / "scene.xml").is_file()
    # bad input: clear errors naming the file, nothing written
    assert cli_main(["export", str(tmp_path), "--out", str(tmp_path / "x.glb")]) == 2
    assert "not a mi_svbrdf result (no lights.json)" in capsys.readouterr().err
    assert cli_main(["export", str(result), "--out", str(tmp_path / "x.gltf")]) == 2
    assert not (tmp_path / "x.glb").exists() and not (tmp_path / "x.gltf").exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


def test09_specular_factors_follow_the_ior(result, tmp_path):
    out = tmp_path / "ior.glb"
    export(result, out, "glb", ExportConfig(ior=1.8))
    ext = _gltf(out).materials[0].extensions
    f0 = ((1.8 - 1) / (1.8 + 1)) ** 2
    assert ext["KHR_materials_ior"]["ior"] == pytest.approx(1.8)
    assert np.allclose(np.asarray(ext["KHR_materials_specular"]["specularColorFactor"]) * f0, 1.0)
    with pytest.raises(ValueError, match="ior"):
        export(result, tmp_path / "bad.glb", "glb", ExportConfig(ior=1.0))


def test10_output_guard_rules(result, tmp_path, capsys):
    from mi_svbrdf.io import guard
    # never inside the result it reads
    assert cli_main(["export", str(result), "--out", str(result / "object.glb")]) == 2
    assert "inside the result" in capsys.readouterr().err and not (result / "object.glb").exists()
    # a file this tool did not write is never replaced, even with --overwrite
    foreign = tmp_path / "foreign.glb"
    foreign.write_bytes(b"not mine")
    assert cli_main(["export", str(result), "--out", str(foreign), "--overwrite"]) == 2
    assert "not written by mi-svbrdf" in capsys.readouterr().err and foreign.read_bytes() == b"not mine"
    # folders: marker written; a foreign folder is refused whatever the flags
    out = tmp_path / "tex"
    export(result, out, "textures")
    assert guard.is_tool_output(out) and guard.read_marker(out)["command"] == "export"
    export(result, out, "textures", overwrite=True)
    other = tmp_path / "someone_elses"
    other.mkdir()
    (other / "keep.txt").write_text("x")
    with pytest.raises(guard.OutputError, match="not written by mi-svbrdf"):
        export(result, other, "mitsuba", overwrite=True)
    assert (other / "keep.txt").read_text() == "x"


# ------------------------------------------------------------------------------ issue 27
#: a coloured metal (copper-like k_s over a near-black k_d) and a dielectric (grey k_s 0.04)
COPPER_KS, COPPER_KD = (0.95, 0.64, 0.54), (0.01, 0.01, 0.01)
PLASTIC_KS, PLASTIC_KD = (0.04, 0.04, 0.04), (0.5, 0.2, 0.1)


@pytest.fixture(scope="module")
def two_material_result(result, tmp_path_factory):
    """The fixture's result with constant maps: the left half of the image a coloured metal, the
    right half a dielectric."""
    from mi_svbrdf.io.exr import write_exr
    out = tmp_path_factory.mktemp("two") / "result"
    shutil.copytree(result, out)
    kd = read_exr(out / "diffuse.exr")
    H, W = kd.shape[:2]
    left = (np.arange(W) < W // 2)[None, :, None]
    write_exr(out / "diffuse.exr", np.where(left, COPPER_KD, PLASTIC_KD).astype(np.float32)
              * np.ones((H, W, 3), np.float32))
    write_exr(out / "specular.exr", np.where(left, COPPER_KS, PLASTIC_KS).astype(np.float32)
              * np.ones((H, W, 3), np.float32))
    return out


def _decode_srgb(u8):
    return srgb_to_linear(u8.astype(np.float64) / 255)


def test11_core_profile_encodes_metal_and_dielectric_texels(two_material_result, tmp_path):
    out = tmp_path / "core.glb"
    export(two_material_result, out, "glb", ExportConfig(profile="core"))
    doc = _gltf(out)
    assert not doc.extensionsUsed and not doc.materials[0].extensions
    pbr = doc.materials[0].pbrMetallicRoughness
    assert pbr.metallicFactor == 1.0 and pbr.roughnessFactor == 1.0
    base = _image(doc, pbr.baseColorTexture.index)
    mr = _image(doc, pbr.metallicRoughnessTexture.index)
    m = base[..., 3] == 255
    W = m.shape[1]
    left = m.copy()
    left[:, W // 2 - 2:] = False          # away from the boundary (the texture padding)
    right = m.copy()
    right[:, :W // 2 + 2] = False
    assert left.sum() > 20 and right.sum() > 20
    metal, rgb = mr[..., 2].astype(np.float64) / 255, _decode_srgb(base[..., :3])
    # the coloured metal: metallic ~ 1, base colour ~ k_s (coloured: red > green > blue)
    assert metal[left].min() > 0.95
    assert np.abs(rgb[left] - COPPER_KS).max() < 0.03
    # what core glTF shows there: F0 = (1 - m) 0.04 + m base ~ k_s, diffuse (1 - m) base ~ k_d
    f0 = (1 - metal[left, None]) * 0.04 + metal[left, None] * rgb[left]
    assert np.abs(f0 - COPPER_KS).max() < 0.03
    assert np.abs((1 - metal[left, None]) * rgb[left] - COPPER_KD).max() < 0.03
    # the dielectric: metallic 0 and base colour = k_d / (1 - 0.04) (glTF's (1 - F) undone at
    # normal incidence; F0 0.04 is then core glTF's own)
    assert np.all(mr[..., 2][right] == 0)
    assert np.abs(rgb[right] - np.asarray(PLASTIC_KD) / 0.96).max() < 0.01
    plain = tmp_path / "plain.glb"
    export(two_material_result, plain, "glb", ExportConfig(profile="core", layering="none"))
    d = _gltf(plain)
    rgb_plain = _decode_srgb(_image(d, d.materials[0].pbrMetallicRoughness.baseColorTexture.index)[..., :3])
    assert np.abs(rgb_plain[right] - PLASTIC_KD).max() < 0.01
    # roughness unchanged: G = sqrt(alpha)
    alpha = read_exr(two_material_result / "roughness.exr")[..., 0]
    g = mr[..., 1][m].astype(np.float64) / 255
    assert np.abs(g - np.sqrt(alpha[m])).max() <= 0.5 / 255 + 1e-6


def test12_core_encoding_least_squares():
    from mi_svbrdf.io.export import core_encoding
    kd = np.array([[0.5, 0.2, 0.1], [0.01, 0.01, 0.01], [0.3, 0.3, 0.3], [0.0, 0.0, 0.0]])
    ks = np.array([[0.04, 0.04, 0.04], [0.95, 0.64, 0.54], [0.5, 0.5, 0.5], [0.9, 0.9, 0.9]])
    base, metal = core_encoding(kd, ks)
    assert metal[0] == 0 and np.allclose(base[0], kd[0], atol=1e-9)
    assert metal[1] > 0.95 and metal[3] == 1 and np.allclose(base[3], ks[3], atol=1e-9)
    # a bright grey k_s over a grey k_d: partly metal, both lobes within 0.1
    assert 0.2 < metal[2] < 0.8
    assert np.abs((1 - metal[2]) * base[2] - kd[2]).max() < 0.1
    assert np.abs((1 - metal[2]) * 0.04 + metal[2] * base[2] - ks[2]).max() < 0.1
    # metallic on the 8-bit grid, base colour in [0, 1]
    assert np.allclose(metal * 255, np.round(metal * 255)) and base.min() >= 0 and base.max() <= 1
    # compensating glTF's (1 - F) divides the dielectric's base colour by 0.96
    base_c, metal_c = core_encoding(kd[:1], ks[:1], compensate_layering=True)
    assert metal_c[0] == 0 and np.allclose(base_c[0], kd[0] / 0.96, atol=1e-9)


def test13_texture_set_mtl_names_the_textures(result, tmp_path):
    out = tmp_path / "tex"
    export(result, out, "textures")
    obj = (out / "mesh.obj").read_text().splitlines()
    assert "mtllib mesh.mtl" in obj
    use = [i for i, ln in enumerate(obj) if ln.startswith("usemtl ")]
    first_face = next(i for i, ln in enumerate(obj) if ln.startswith("f "))
    assert len(use) == 1 and use[0] < first_face
    name = obj[use[0]].split(None, 1)[1]
    mtl = (out / "mesh.mtl").read_text().splitlines()
    keys = {}
    current = None
    for ln in mtl:
        parts = ln.split()
        if not parts or parts[0].startswith("#"):
            continue
        if parts[0] == "newmtl":
            current = parts[1]
        elif current == name:
            keys[parts[0]] = parts[1:]
    assert current == name
    for key, file in (("map_Kd", "base_color.png"), ("map_Ks", "specular_color.png"),
                      ("map_Pr", "roughness.png"), ("norm", "normal.png"), ("map_Bump", "normal.png")):
        assert keys[key][-1] == file and (out / file).is_file(), key
    assert float(keys["Pm"][0]) == 0.0 and float(keys["Pr"][0]) == 1.0
    assert keys["map_Bump"][:2] == ["-bm", "1"]
    assert "mesh.mtl" in json.loads((out / "material.json").read_text())["files"]
    # trimesh follows mtllib / usemtl to the diffuse texture
    import trimesh
    mesh = trimesh.load(str(out / "mesh.obj"), process=False)
    img = mesh.visual.material.image
    assert img is not None and img.size == (Camera(**json.loads(
        (result / "summary.json").read_text())["camera"]).width,) * 2


def test14_light_node_at_the_camera_and_camera_first(result, glb, tmp_path):
    out = tmp_path / "light.glb"
    export(result, out, "glb", ExportConfig(light=True))
    doc = _gltf(out)
    assert "KHR_lights_punctual" in doc.extensionsUsed
    lights = doc.extensions["KHR_lights_punctual"]["lights"]
    assert len(lights) == 1 and lights[0]["type"] == "point"
    intensity = json.loads((result / "lights.json").read_text())["intensity"]
    assert lights[0]["intensity"] == pytest.approx(intensity, rel=1e-6)
    scene = doc.scenes[doc.scene]
    lnodes = [i for i in scene.nodes if (doc.nodes[i].extensions or {}).get("KHR_lights_punctual")]
    assert len(lnodes) == 1
    ln = doc.nodes[lnodes[0]]
    cam = json.loads((result / "summary.json").read_text())["camera"]
    assert ln.extensions["KHR_lights_punctual"]["light"] == 0
    assert np.allclose(ln.translation, cam["origin"], atol=1e-6) and ln.matrix is None
    # the capture camera is the scene's first node (a viewer's default view)
    first = doc.nodes[scene.nodes[0]]
    assert first.camera == 0 and doc.cameras[0].name == "capture_camera"
    assert np.allclose(np.asarray(first.matrix).reshape(4, 4).T[:3, 3], cam["origin"], atol=1e-6)
    # no light unless asked for
    default = _gltf(glb)
    assert "KHR_lights_punctual" not in (default.extensionsUsed or [])
    assert not (default.extensions or {}).get("KHR_lights_punctual")


@pytest.mark.parametrize("cfg", [ExportConfig(profile="core"), ExportConfig(profile="core", light=True),
                                 ExportConfig(light=True, layering="max"),
                                 ExportConfig(profile="core", layering="none", camera=False)],
                         ids=["core", "core_light", "specular_light_max", "core_plain_nocam"])
def test15_khronos_validator_every_profile(result, tmp_path, cfg):
    node, lib = _validator()
    if node is None or not lib.is_dir():
        pytest.skip("glTF-Validator not run: node or .tools/node_modules/gltf-validator missing")
    out = tmp_path / "p.glb"
    export(result, out, "glb", cfg)
    r = subprocess.run([node, str(ROOT / "scripts" / "gltf_validate.js"), str(out)],
                       capture_output=True, text=True, timeout=120)
    issues = json.loads(r.stdout)["issues"]
    assert issues["numErrors"] == 0 and issues["numWarnings"] == 0, issues["messages"]
    assert r.returncode == 0


def test16_cli_profile_light_flags(result, tmp_path, capsys):
    g = tmp_path / "c.glb"
    assert cli_main(["export", str(result), "--out", str(g), "--profile", "core", "--light"]) == 0
    doc = _gltf(g)
    assert doc.extensionsUsed == ["KHR_lights_punctual"]
    assert doc.materials[0].pbrMetallicRoughness.metallicFactor == 1.0
    # the default stays the KHR_materials_specular profile, without a light
    d = tmp_path / "d.glb"
    assert cli_main(["export", str(result), "--out", str(d)]) == 0
    assert sorted(_gltf(d).extensionsUsed) == ["KHR_materials_ior", "KHR_materials_specular"]
    p = tmp_path / "p.glb"
    assert cli_main(["export", str(result), "--out", str(p), "--layering", "none"]) == 0
    assert _gltf(p).materials[0].extras["mi_svbrdf"]["baseColor"] == "k_d (sRGB)"
    assert "(1 - k_s) per channel" in _gltf(d).materials[0].extras["mi_svbrdf"]["baseColor"]
    # --layering max: k_d / (1 - max(k_s)), one factor for the three channels
    x = tmp_path / "x.glb"
    assert cli_main(["export", str(result), "--out", str(x), "--layering", "max"]) == 0
    doc = _gltf(x)
    img = _image(doc, doc.materials[0].pbrMetallicRoughness.baseColorTexture.index)
    base, m = _decode_srgb(img[..., :3]), img[..., 3] == 255
    kd = np.clip(read_exr(result / "diffuse.exr")[m], 0, 1)
    ks = np.clip(read_exr(result / "specular.exr")[m], 0, 1)
    want = np.clip(kd / (1 - ks.max(axis=1, keepdims=True)), 0, 1)
    assert np.abs(base[m] - want).max() < 0.02
    assert cli_main(["export", str(result), "--format", "textures", "--out", str(tmp_path / "t"),
                     "--profile", "core"]) == 2
    err = capsys.readouterr().err
    assert "--profile" in err and len(err.strip().splitlines()) == 1


def _bpy_python():
    """An interpreter with bpy 5.x (scripts/setup_blender.sh: .tools/venv-blender), or None."""
    for c in (os.environ.get("MI_SVBRDF_BPY_PYTHON"), str(ROOT / ".tools" / "venv-blender" / "bin" / "python")):
        if c and Path(c).exists():
            return c
    return None


BPY_CHECK = r"""
import json, math, sys
import bpy
bpy.ops.wm.read_factory_settings(use_empty=True)
bpy.ops.import_scene.gltf(filepath=sys.argv[1], export_import_convert_lighting_mode="COMPAT")
sc = bpy.context.scene
cams = [o for o in sc.objects if o.type == "CAMERA"]
lights = [o for o in sc.objects if o.type == "LIGHT"]
pr = [n for m in bpy.data.materials if m.node_tree for n in m.node_tree.nodes if n.type == "BSDF_PRINCIPLED"]
print(json.dumps({"version": bpy.app.version_string, "cameras": len(cams), "lights": len(lights),
                  "light_type": lights[0].data.type if lights else None,
                  "energy": lights[0].data.energy if lights else None,
                  "light_at": list(lights[0].matrix_world.translation) if lights else None,
                  "camera_at": list(cams[0].matrix_world.translation) if cams else None,
                  "resolution": list(cams[0].data.get("mi_svbrdf_resolution", [])) if cams else None,
                  "metallic_linked": pr[0].inputs["Metallic"].is_linked}))
"""


@pytest.mark.slow
def test17_blender5_imports_camera_light_and_core_metallic(result, tmp_path):
    py = _bpy_python()
    if py is None:
        pytest.skip("bpy 5 not installed (optional: scripts/setup_blender.sh)")
    out = tmp_path / "b.glb"
    export(result, out, "glb", ExportConfig(profile="core", light=True))
    r = subprocess.run([py, "-c", BPY_CHECK, str(out)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    info = json.loads(r.stdout.strip().splitlines()[-1])
    assert info["version"].startswith("5.") and info["cameras"] == 1 and info["lights"] == 1
    assert info["light_type"] == "POINT" and info["metallic_linked"]
    intensity = json.loads((result / "lights.json").read_text())["intensity"]
    assert info["energy"] == pytest.approx(4 * np.pi * intensity, rel=1e-5)      # COMPAT: 4 pi cd
    assert np.allclose(info["light_at"], info["camera_at"], atol=1e-5)
    cam = json.loads((result / "summary.json").read_text())["camera"]
    assert info["resolution"] == [cam["width"], cam["height"]]


@pytest.mark.slow
def test18_threejs_renders_the_glb_from_its_camera_under_its_light(two_material_result, tmp_path):
    """three.js (npm, .tools/) in headless Chromium (Debian) opens the core .glb on its camera,
    lit by its light, in our units (benchmarks/web_roundtrip.py measures how close)."""
    import sys
    if shutil.which("chromium") is None or not (ROOT / ".tools" / "node_modules" / "three").is_dir():
        pytest.skip("three.js check not run: needs Debian's chromium and npm's three in .tools/")
    sys.path.insert(0, str(ROOT / "benchmarks"))
    from web_roundtrip import PAGE, THREE, render_in_chromium
    from blender5_roundtrip import object_pixels
    site = tmp_path / "site"
    site.mkdir()
    (site / "index.html").write_text(PAGE)
    (site / "three").symlink_to(THREE)
    export(two_material_result, site / "c.glb", "glb", ExportConfig(profile="core", light=True))
    cam = json.loads((two_material_result / "summary.json").read_text())["camera"]
    W, H = cam["width"], cam["height"]
    got = render_in_chromium(site, {"glb": "c.glb", "width": W, "height": H})
    info = json.loads(got["info"])
    assert info["lights"] == 1 and info["materials"] == ["MeshStandardMaterial"]
    px = np.frombuffer(got["pixels"], np.float32).reshape(H, W, 4)[::-1]
    import mitsuba as mi
    from mi_svbrdf.io.result import relight
    assert mi.variant() is not None
    ours = np.asarray(relight(two_material_result, light=np.asarray(cam["origin"]), spp=4))[..., :3]
    from mi_svbrdf.io.result import load_result
    sel = object_pixels(load_result(two_material_result)["mask"], px[..., 3])
    assert sel.sum() > 0.5 * load_result(two_material_result)["mask"].sum()
    ratio = px[..., :3][sel].sum(0) / ours[sel].sum(0)
    # measured 1.30 / 1.23 / 1.23 on this 48² fixture (three.js widens highlights by the normal's
    # screen-space change, large on a coarse mesh; 0.98-1.05 on the 128² dielectric of
    # BENCHMARKS.md): the bounds catch a wrong camera, a missing light or wrong light units
    assert np.all((ratio > 0.7) & (ratio < 1.5)), ratio
