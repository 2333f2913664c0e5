"""Export a fit result to the formats other tools read: glTF 2.0 (``.glb``), a PNG texture set,
and a self-contained Mitsuba scene folder.

Mesh and UVs
    The exported mesh is the part of the result's ``object.ply`` (the geometry the fit traced)
    that the capture camera saw: the faces hit by a camera ray through an object pixel, plus the
    faces whose centroid the camera sees inside the object's mask. Faces with a vertex outside the
    frame are left out, so every UV lies in [0, 1]. Each face is wound counter-clockwise as seen
    from the camera. The UVs are the capture camera's projection: glTF's ``(u, v)`` are the film
    coordinates, ``(0, 0)`` the top-left corner of the first pixel, so the image-space maps are the
    textures as they are and texel ``(i, j)`` is pixel ``(i, j)``.

Material (glTF metallic-roughness, ``metallicFactor = 0``)
    * ``baseColorTexture``: ``k_d`` encoded sRGB (8 bit), the object mask in its alpha
      (``alphaMode = MASK``, cutoff 0.5);
    * ``metallicRoughnessTexture``: G = ``sqrt(alpha)`` (glTF's perceptual roughness; glTF's GGX
      alpha is its square), B = 0 (metallic), R = 255 (unused);
    * ``KHR_materials_ior``: ``ior`` (1.5 by default), and ``KHR_materials_specular``:
      ``specularColorTexture`` = ``k_s`` encoded sRGB, ``specularColorFactor`` = ``1 / F0(ior)``
      (25 for ior 1.5) and ``specularFactor`` = 1. glTF's dielectric Fresnel is
      ``F0 = min(F0(ior) · specularColorFactor · texture, 1) · specularFactor`` with
      ``F0(ior) = ((ior − 1) / (ior + 1))²``, and ``F90 = specularFactor``, so F0 = ``k_s`` and
      F90 = 1 exactly as in our Schlick term, up to 8-bit sRGB quantisation;
    * ``normalTexture``: the fitted world normal in the mesh's tangent frame (see
      :mod:`mi_svbrdf.io.tangents`), OpenGL convention (+Y up the image); the mesh carries the
      ``NORMAL`` and ``TANGENT`` attributes the texture was made with.

Where glTF's model differs from ours
    glTF layers the diffuse lobe under the Fresnel-weighted specular:
    ``f = (1 − F) · k_d / π + F · D G / (4 n·l n·v)`` (roughly: the spec mixes with the
    largest component of F), while ours adds them with no ``(1 − F)``: ``f = k_d / π + F D G / (4
    n·l n·v)``. A glTF renderer so shows the diffuse darker by about ``k_s`` at normal incidence
    (4 % for a dielectric with k_s = 0.04, up to k_s for a metal-like fit) and more towards
    grazing. ``k_d``, ``k_s`` above 1 are clipped to 1 (the fit keeps them in [0, 1]).

The glTF and texture exports trace rays and so need an active Mitsuba variant; the Mitsuba export
copies files only.
"""
from __future__ import annotations

import json
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import guard
from .exr import atomic_write, linear_to_srgb, swap_in_dir
from .tangents import (barycentric_2d, interpolated_frame, vertex_normals, vertex_tangents,
                       world_to_tangent)

FORMATS = ("glb", "textures", "mitsuba")

#: ``asset.generator`` of the .glb files this module writes (an existing .glb is replaced only
#: when its generator starts with it: the file's equivalent of the output guard's marker)
GENERATOR = "mi_svbrdf"

#: files of a result that a ``mitsuba`` export copies (those ``scene.xml`` names, and the rest
#: of the maps, the mask and the fitted lights)
MITSUBA_FILES = ("scene.xml", "object.ply", "diffuse.exr", "specular.exr", "roughness.exr",
                 "normal.exr", "base_normal.exr", "detail_normal.exr", "mask.png", "lights.xml",
                 "lights.json")


class ExportError(ValueError):
    """A result folder that cannot be exported; the message names the file."""


@dataclass
class ExportConfig:
    """Options of an export."""

    ior: float = 1.5
    """Index of refraction written in ``KHR_materials_ior``; ``specularColorFactor`` is chosen so
    that F0 = ``k_s`` under it (must be > 1)."""
    pad: int = 4
    """Texels outside the object are filled with their nearest object texel's value up to this
    distance, so that texture filtering at the silhouette does not blend in black."""
    camera: bool = True
    """Also write the capture camera as a glTF camera node (looking at the object as captured)."""


@dataclass
class ExportMesh:
    """The exported surface: what the capture camera saw of ``object.ply``."""

    vertices: np.ndarray
    """``(V, 3)`` float32 world positions."""
    faces: np.ndarray
    """``(F, 3)`` uint32, counter-clockwise seen from the capture camera."""
    uv: np.ndarray
    """``(V, 2)`` float32 glTF texture coordinates (the capture camera's film coordinates)."""
    normals: np.ndarray
    """``(V, 3)`` float32 unit vertex normals."""
    tangents: np.ndarray
    """``(V, 4)`` float32 glTF tangents (unit xyz, w = ±1)."""
    source_faces: np.ndarray
    """``(F,)`` index of every face in ``object.ply``."""


@dataclass
class ExportMaps:
    """The textures, all ``(H, W, C)`` at the capture camera's resolution."""

    camera: object
    """The capture camera (:class:`mi_svbrdf.render.camera.Camera`)."""
    mask: np.ndarray
    """``(H, W)`` bool: object texels whose surface is in the exported mesh."""
    maps: dict
    """The result's maps (``diffuse``, ``specular``, ``roughness`` (alpha), ``normal`` (world))."""
    normal_tangent: np.ndarray
    """``(H, W, 3)`` unit tangent-space normals of the object texels ((0, 0, 1) elsewhere)."""
    texel_face: np.ndarray
    """``(H, W)`` int64 face of :class:`ExportMesh` under each texel centre (-1: none)."""
    extras: dict = field(default_factory=dict)
    """Counts for the report (faces kept and dropped, texels without a face)."""


# ------------------------------------------------------------------------------ reading
def _load(result_dir):
    from ..render.camera import Camera
    from ..render.geometry import GeometryError, mesh_arrays
    from .exr import ImageError
    from .result import load_result
    result_dir = Path(result_dir)
    if not result_dir.is_dir():
        raise FileNotFoundError(f"{result_dir}: result folder not found")
    try:
        res = load_result(result_dir)
    except ImageError as e:
        raise ExportError(str(e)) from None
    check_finite_maps(result_dir, res)
    cam = res["summary"].get("camera")
    if not cam:
        raise ExportError(f"{result_dir / 'summary.json'}: no 'camera' entry (not a fit result?)")
    camera = Camera(**cam)
    for k in ("diffuse", "specular", "roughness", "normal"):
        if res[k].shape[:2] != (camera.height, camera.width):
            raise ExportError(f"{result_dir / (k + '.exr')}: {res[k].shape[1]}x{res[k].shape[0]} "
                              f"does not match the camera's {camera.width}x{camera.height}")
    try:
        v, f = mesh_arrays(result_dir / "object.ply")
    except GeometryError as e:
        raise ExportError(str(e)) from None
    return res, camera, v.astype(np.float64), f.astype(np.int64)


def check_finite_maps(result_dir, maps: dict):
    """Refuse (:class:`ExportError`) a result whose maps hold NaN or Inf, naming the first such
    map and its count of bad texels: an export never turns them into black or white texels."""
    from .result import MAP_FILES
    for k in MAP_FILES:
        if k not in maps:
            continue
        a = np.asarray(maps[k])
        bad = ~np.isfinite(a)
        if bad.any():
            n = int(bad.reshape(a.shape[0], a.shape[1], -1).any(-1).sum())
            raise ExportError(f"{Path(result_dir) / (k + '.exr')}: {n} texels are NaN or Inf; refusing to "
                              "export them (refit the scan: fit --overwrite)")


def _trace(vertices, faces, origin, directions):
    """(hit, face index, distance) of rays from ``origin`` along unit ``directions (P, 3)``."""
    import mitsuba as mi
    from ..render.geometry import mitsuba_mesh
    scene = mi.load_dict({"type": "scene", "object": mitsuba_mesh(
        vertices.astype(np.float32), faces.astype(np.uint32))})
    d = np.ascontiguousarray(directions.T, dtype=np.float32)
    o = np.ascontiguousarray(np.broadcast_to(np.asarray(origin, np.float32)[:, None], d.shape))
    si = scene.ray_intersect(mi.Ray3f(mi.Point3f(o), mi.Vector3f(d)))
    hit = np.asarray(si.is_valid(), bool)
    prim = np.where(hit, np.asarray(si.prim_index, np.int64), -1)
    return hit, prim, np.asarray(si.t, np.float64)


def _need_variant():
    import mitsuba as mi
    if mi.variant() is None:
        raise RuntimeError("mi_svbrdf.io.export: glb/textures export traces rays: set a Mitsuba "
                           "variant first (mi.set_variant('llvm_ad_rgb'))")


# ------------------------------------------------------------------------------ mesh + maps
def build_export(result_dir, config: ExportConfig | None = None):
    """The exported mesh and textures of a result folder: ``(ExportMesh, ExportMaps)``."""
    cfg = config or ExportConfig()
    if not cfg.ior > 1.0:
        raise ValueError(f"ExportConfig.ior must be > 1, got {cfg.ior}")
    if cfg.pad < 0:
        raise ValueError(f"ExportConfig.pad must be >= 0, got {cfg.pad}")
    _need_variant()
    res, camera, V, F = _load(result_dir)
    H, W = camera.height, camera.width
    origin = np.asarray(camera.origin, np.float64)
    mask = np.asarray(res["mask"], bool)

    # faces under the object pixels' centre rays
    hit, prim, _ = _trace(V, F, origin, camera.pixel_directions().reshape(-1, 3))
    prim = prim.reshape(H, W)
    seen = np.zeros(len(F), bool)
    seen[prim[mask & (prim >= 0)]] = True
    # faces whose centroid the camera sees, inside the (1-pixel dilated) mask
    c = V[F].mean(axis=1)
    to_c = c - origin
    dist = np.linalg.norm(to_c, axis=1)
    hit_c, prim_c, t_c = _trace(V, F, origin, to_c / dist[:, None])
    vis = hit_c & ((prim_c == np.arange(len(F))) | (np.abs(t_c - dist) <= 1e-5 * dist))
    uv_c = camera.project_np(c)
    col = np.floor(uv_c[:, 0] * W).astype(np.int64)
    row = np.floor(uv_c[:, 1] * H).astype(np.int64)
    inside = (col >= 0) & (col < W) & (row >= 0) & (row < H)
    grown = mask.copy()
    grown[1:] |= mask[:-1]
    grown[:-1] |= mask[1:]
    grown[:, 1:] |= grown[:, :-1].copy()
    grown[:, :-1] |= grown[:, 1:].copy()
    vis &= inside
    vis[inside] &= grown[row[inside], col[inside]]
    keep = seen | vis

    uv_all = camera.project_np(V)
    in_frame = np.all((uv_all[F] >= 0.0) & (uv_all[F] <= 1.0), axis=(1, 2))
    fn = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    t = uv_all[F]
    uv_area = 0.5 * ((t[:, 1, 0] - t[:, 0, 0]) * (t[:, 2, 1] - t[:, 0, 1]) -
                     (t[:, 2, 0] - t[:, 0, 0]) * (t[:, 1, 1] - t[:, 0, 1]))
    nondegenerate = (np.linalg.norm(fn, axis=1) > 1e-14) & (np.abs(uv_area) > 1e-14)
    dropped_frame = int((keep & ~in_frame).sum())
    keep &= in_frame & nondegenerate
    if not keep.any():
        raise ExportError(f"{Path(result_dir) / 'object.ply'}: the capture camera sees none of "
                          "its faces inside the mask")
    src = np.nonzero(keep)[0]
    faces = F[src].copy()
    # counter-clockwise seen from the camera (face normal towards it)
    back = np.sum(fn[src] * (origin - c[src]), axis=1) < 0
    faces[back] = faces[back][:, [0, 2, 1]]
    used, inv = np.unique(faces, return_inverse=True)
    faces = inv.reshape(-1, 3)
    verts = V[used]
    uv = uv_all[used]
    normals = vertex_normals(verts, faces)
    tangents = vertex_tangents(verts, faces, uv, normals)
    mesh = ExportMesh(verts.astype(np.float32), faces.astype(np.uint32), uv.astype(np.float32),
                      normals.astype(np.float32), tangents.astype(np.float32), src)

    # texel -> exported face, and the tangent-space normal texture
    remap = np.full(len(F), -1, np.int64)
    remap[src] = np.arange(len(src))
    texel_face = np.where(prim >= 0, remap[np.maximum(prim, 0)], -1)
    texel_face[~mask] = -1
    covered = texel_face >= 0
    jj, ii = np.nonzero(covered)
    centres = np.stack([(ii + 0.5) / W, (jj + 0.5) / H], axis=1)
    fc = faces[texel_face[jj, ii]]
    bary = barycentric_2d(centres, uv[fc])
    frame = interpolated_frame(fc, bary, normals, tangents)
    n_world = res["normal"][jj, ii].astype(np.float64)
    n_world /= np.maximum(np.linalg.norm(n_world, axis=1, keepdims=True), 1e-12)
    n_ts = np.zeros((H, W, 3), np.float64)
    n_ts[..., 2] = 1.0
    n_ts[jj, ii] = world_to_tangent(n_world, frame)
    maps = {k: res[k] for k in ("diffuse", "specular", "roughness", "normal")}
    extras = {"faces_in_ply": int(len(F)), "faces_exported": int(len(src)),
              "faces_dropped_at_frame_edge": dropped_frame,
              "mask_texels": int(mask.sum()), "texels_without_face": int((mask & ~covered).sum())}
    return mesh, ExportMaps(camera, covered, maps, n_ts.astype(np.float32), texel_face, extras)


# ------------------------------------------------------------------------------ textures
def _pad(img: np.ndarray, mask: np.ndarray, steps: int) -> np.ndarray:
    """Fill texels outside ``mask`` with the mean of their known 8-neighbours, ``steps`` rings."""
    out = np.array(img, dtype=np.float64)
    known = mask.copy()
    if out.ndim == 2:
        out = out[..., None]
    out[~known] = 0.0
    H, W = known.shape
    for _ in range(steps):
        acc = np.zeros_like(out)
        cnt = np.zeros((H, W), np.float64)
        p = np.pad(out * known[..., None], ((1, 1), (1, 1), (0, 0)))
        k = np.pad(known.astype(np.float64), 1)
        for dy in (-1, 0, 1):
            for dx in (-1, 0, 1):
                if dy == 0 and dx == 0:
                    continue
                acc += p[1 + dy:1 + dy + H, 1 + dx:1 + dx + W]
                cnt += k[1 + dy:1 + dy + H, 1 + dx:1 + dx + W]
        new = (~known) & (cnt > 0)
        if not new.any():
            break
        out[new] = acc[new] / cnt[new][:, None]
        known = known | new
    return out if img.ndim == 3 else out[..., 0]


def _u8(x) -> np.ndarray:
    return np.round(np.clip(x, 0.0, 1.0) * 255.0).astype(np.uint8)


def texture_images(em: ExportMaps, config: ExportConfig | None = None) -> dict:
    """The textures as integer arrays ``(H, W, C)`` (RGB order), keyed by role:

    ``base_color`` (RGBA u8: sRGB k_d, mask alpha), ``metallic_roughness`` (RGB u8),
    ``specular_color`` (RGB u8: sRGB k_s), ``normal`` (RGB u8: tangent space, OpenGL),
    ``roughness`` (u8: sqrt(alpha)), ``alpha`` (u16: alpha), ``mask`` (u8).
    """
    cfg = config or ExportConfig()
    m, pad = em.mask, cfg.pad
    kd = _pad(np.clip(em.maps["diffuse"], 0, 1), m, pad)
    ks = _pad(np.clip(em.maps["specular"], 0, 1), m, pad)
    alpha = _pad(np.clip(em.maps["roughness"][..., 0], 0, 1), m, pad)
    nts = _pad(em.normal_tangent, m, pad)
    nts /= np.maximum(np.linalg.norm(nts, axis=-1, keepdims=True), 1e-12)
    rough = np.sqrt(np.clip(alpha, 0, 1))
    a8 = m.astype(np.uint8) * 255
    mr = np.stack([np.full(m.shape, 255, np.uint8), _u8(rough), np.zeros(m.shape, np.uint8)], -1)
    return {
        "base_color": np.concatenate([_u8(linear_to_srgb(kd)), a8[..., None]], axis=-1),
        "metallic_roughness": mr,
        "specular_color": _u8(linear_to_srgb(ks)),
        "normal": _u8(nts * 0.5 + 0.5),
        "roughness": _u8(rough),
        "alpha": np.round(np.clip(alpha, 0, 1) * 65535.0).astype(np.uint16),
        "mask": a8,
    }


def _png_bytes(img: np.ndarray) -> bytes:
    import cv2
    if img.ndim == 3:
        img = img[..., ::-1] if img.shape[-1] == 3 else img[..., [2, 1, 0, 3]]
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(img))
    if not ok:
        raise ExportError("could not encode a PNG texture")
    return buf.tobytes()


def f0_of_ior(ior: float) -> float:
    """glTF's dielectric F0 for an index of refraction: ((ior − 1) / (ior + 1))²."""
    return ((ior - 1.0) / (ior + 1.0)) ** 2


# ------------------------------------------------------------------------------ glb
def _camera_matrix(camera) -> list:
    """Column-major 4x4 node matrix of the capture camera (glTF cameras look down -Z, +Y up)."""
    left, up, fwd = camera.axes()
    M = np.eye(4)
    M[:3, 0], M[:3, 1], M[:3, 2], M[:3, 3] = -left, up, -fwd, camera.origin
    return [float(x) for x in M.T.ravel()]


def gltf_document(mesh: ExportMesh, em: ExportMaps, config: ExportConfig | None = None):
    """A ``pygltflib.GLTF2`` with its binary blob set (write it with ``save_binary``)."""
    import pygltflib as g
    from ..version import __version__
    cfg = config or ExportConfig()
    tex = texture_images(em, cfg)
    blob = bytearray()
    views: list = []

    def add_view(data: bytes, target=None) -> int:
        while len(blob) % 4:
            blob.append(0)
        views.append(g.BufferView(buffer=0, byteOffset=len(blob), byteLength=len(data), target=target))
        blob.extend(data)
        return len(views) - 1

    accessors: list = []

    def add_accessor(arr: np.ndarray, kind: str, target, bounds: bool = False) -> int:
        arr = np.ascontiguousarray(arr)
        ctype = {np.dtype(np.float32): g.FLOAT, np.dtype(np.uint32): g.UNSIGNED_INT}[arr.dtype]
        acc = g.Accessor(bufferView=add_view(arr.tobytes(), target), componentType=ctype,
                         count=int(arr.shape[0] if kind != "SCALAR" else arr.size), type=kind)
        if bounds:
            a2 = arr.reshape(acc.count, -1)
            acc.min = [float(x) if ctype == g.FLOAT else int(x) for x in a2.min(axis=0)]
            acc.max = [float(x) if ctype == g.FLOAT else int(x) for x in a2.max(axis=0)]
        accessors.append(acc)
        return len(accessors) - 1

    i_idx = add_accessor(mesh.faces.astype(np.uint32).ravel(), "SCALAR", g.ELEMENT_ARRAY_BUFFER, True)
    i_pos = add_accessor(mesh.vertices.astype(np.float32), "VEC3", g.ARRAY_BUFFER, True)
    i_nrm = add_accessor(mesh.normals.astype(np.float32), "VEC3", g.ARRAY_BUFFER)
    i_tan = add_accessor(mesh.tangents.astype(np.float32), "VEC4", g.ARRAY_BUFFER)
    i_uv = add_accessor(mesh.uv.astype(np.float32), "VEC2", g.ARRAY_BUFFER, True)

    roles = ("base_color", "metallic_roughness", "specular_color", "normal")
    images = [g.Image(bufferView=add_view(_png_bytes(tex[r])), mimeType="image/png", name=r)
              for r in roles]
    textures = [g.Texture(sampler=0, source=k, name=r) for k, r in enumerate(roles)]
    sampler = g.Sampler(magFilter=g.LINEAR, minFilter=g.LINEAR_MIPMAP_LINEAR,
                        wrapS=g.CLAMP_TO_EDGE, wrapT=g.CLAMP_TO_EDGE)
    scale = 1.0 / f0_of_ior(cfg.ior)
    material = g.Material(
        name="mi_svbrdf",
        pbrMetallicRoughness=g.PbrMetallicRoughness(
            baseColorTexture=g.TextureInfo(index=0), metallicFactor=0.0, roughnessFactor=1.0,
            metallicRoughnessTexture=g.TextureInfo(index=1)),
        normalTexture=g.NormalMaterialTexture(index=3, scale=1.0),
        alphaMode=g.MASK, alphaCutoff=0.5, doubleSided=False,
        extensions={
            "KHR_materials_specular": {"specularFactor": 1.0,
                                       "specularColorFactor": [scale, scale, scale],
                                       "specularColorTexture": {"index": 2}},
            "KHR_materials_ior": {"ior": float(cfg.ior)},
        },
        extras={"mi_svbrdf": {
            "model": "k_d/pi + F D G / (4 n.l n.v), Schlick F from F0 = k_s, GGX alpha",
            "baseColor": "k_d (sRGB)", "roughness": "sqrt(alpha) (G channel)",
            "specularColor": "k_s (sRGB) times specularColorFactor = 1/F0(ior): F0 = k_s",
            "normal": "tangent space, OpenGL (+Y up), mesh TANGENT attribute"}})
    prim = g.Primitive(attributes=g.Attributes(POSITION=i_pos, NORMAL=i_nrm, TANGENT=i_tan,
                                               TEXCOORD_0=i_uv),
                       indices=i_idx, material=0, mode=g.TRIANGLES)
    nodes = [g.Node(mesh=0, name="object")]
    cameras = []
    cam = em.camera
    if cfg.camera:
        yfov = 2.0 * np.arctan(cam.tan_half_fov / cam.aspect)
        cameras = [g.Camera(type=g.PERSPECTIVE, name="capture_camera",
                            perspective=g.Perspective(aspectRatio=float(cam.aspect), yfov=float(yfov),
                                                      znear=0.01))]
        nodes.append(g.Node(camera=0, matrix=_camera_matrix(cam), name="capture_camera"))
    doc = g.GLTF2(
        asset=g.Asset(version="2.0", generator=f"{GENERATOR} {__version__} (pygltflib)"),
        extensionsUsed=["KHR_materials_specular", "KHR_materials_ior"],
        scene=0, scenes=[g.Scene(nodes=list(range(len(nodes))), name="scan")], nodes=nodes,
        meshes=[g.Mesh(primitives=[prim], name="object")], materials=[material],
        accessors=accessors, bufferViews=views, buffers=[g.Buffer(byteLength=len(blob))],
        images=images, textures=textures, samplers=[sampler], cameras=cameras)
    doc.set_binary_blob(bytes(blob))
    return doc


# ------------------------------------------------------------------------------ writers
def glb_generator(path) -> str | None:
    """``asset.generator`` of a .glb file (read from its JSON chunk), or None if unreadable."""
    try:
        with open(path, "rb") as f:
            head = f.read(20)
            if len(head) < 20 or head[:4] != b"glTF":
                return None
            n = int.from_bytes(head[12:16], "little")
            if head[16:20] != b"JSON" or n > 64 << 20:
                return None
            doc = json.loads(f.read(n))
        return str(doc.get("asset", {}).get("generator", "")) or None
    except (OSError, ValueError):
        return None


def check_glb_output(out, result_dir, overwrite: bool = False, flag: str = "--out") -> Path:
    """The output rules of :mod:`mi_svbrdf.io.guard`, for a single .glb file: it ends in .glb,
    is not a folder, does not sit inside the result it is made from, and an existing file is
    replaced only with ``overwrite`` and only when this tool wrote it (its ``asset.generator``)."""
    out = Path(out)
    if out.suffix.lower() != ".glb":
        raise guard.OutputError(f"{flag} {out}: a glb export is one file ending in .glb")
    if out.is_dir():
        raise guard.OutputError(f"{flag} {out}: is a folder; name a .glb file")
    real = Path(os.path.realpath(out))
    src = Path(os.path.realpath(result_dir))
    if real.is_relative_to(src):
        raise guard.OutputError(f"{flag} {out}: is inside the result {result_dir}; write the export "
                                "somewhere else (a result folder is replaced whole by fit --overwrite)")
    if out.is_symlink() and not out.exists():
        raise guard.OutputError(f"{flag} {out}: is a broken symbolic link; remove it or name another file")
    guard.check_not_inside_output(out, "export", flag)
    guard.check_name_length(out, flag, extra=10)
    if out.exists():
        gen = glb_generator(out)
        if gen is None or not gen.startswith(GENERATOR):
            raise guard.OutputError(f"{flag} {out}: exists and was not written by mi-svbrdf; it is "
                                    "never replaced, even with --overwrite: name a new file")
        if not overwrite:
            raise guard.OutputError(f"{flag} {out}: already exists; pass --overwrite to replace it, "
                                    "or name a new file")
    parent = real.parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not os.access(parent, os.W_OK | os.X_OK):
        raise guard.OutputError(f"{flag} {out}: cannot write into {parent} (permission denied)")
    return out


def export_glb(result_dir, out, config: ExportConfig | None = None, overwrite: bool = False) -> dict:
    """Write ``out`` (.glb) from a result folder, atomically; returns a summary dict."""
    out = check_glb_output(out, result_dir, overwrite)
    mesh, em = build_export(result_dir, config)
    doc = gltf_document(mesh, em, config)
    atomic_write(out, lambda tmp: doc.save_binary(str(tmp)))
    return {"out": str(out), "vertices": int(len(mesh.vertices)), "faces": int(len(mesh.faces)),
            **em.extras}


def _check_folder_out(out, result_dir, overwrite: bool) -> Path:
    return guard.check_output(out, inputs=[result_dir], overwrite=overwrite, command="export")


def _write_obj(path: Path, mesh: ExportMesh):
    """Wavefront OBJ with positions, UVs (OBJ's v runs up: 1 − v) and normals."""
    lines = ["# mi_svbrdf export: the surface the capture camera saw; UVs = its projection"]
    lines += [f"v {x:.7g} {y:.7g} {z:.7g}" for x, y, z in mesh.vertices]
    lines += [f"vt {u:.7g} {1.0 - v:.7g}" for u, v in mesh.uv]
    lines += [f"vn {x:.6g} {y:.6g} {z:.6g}" for x, y, z in mesh.normals]
    lines += ["f " + " ".join(f"{i + 1}/{i + 1}/{i + 1}" for i in f) for f in mesh.faces]
    path.write_text("\n".join(lines) + "\n")


#: what each file of the texture set holds (written to material.json)
TEXTURE_FILES = {
    "base_color.png": {"content": "k_d (diffuse albedo)", "colorspace": "sRGB", "bits": 8,
                       "alpha": "object mask"},
    "roughness.png": {"content": "sqrt(alpha): perceptual roughness (glTF, Blender, Unreal)",
                      "colorspace": "linear", "bits": 8},
    "alpha.png": {"content": "GGX alpha itself (= roughness.png squared)", "colorspace": "linear",
                  "bits": 16},
    "specular_color.png": {"content": "k_s = F0 at normal incidence (Schlick, F90 = 1)",
                           "colorspace": "sRGB", "bits": 8},
    "normal.png": {"content": "normal in the mesh's tangent frame (mesh.obj), (x, y, z) * 0.5 + 0.5",
                   "colorspace": "linear", "bits": 8,
                   "convention": "OpenGL: +Y (green) points up the image (MikkTSpace, glTF, Blender); "
                                 "for DirectX engines invert the green channel"},
    "mask.png": {"content": "object texels (255) with a surface in mesh.obj", "colorspace": "linear",
                 "bits": 8},
    "mesh.obj": {"content": "the surface the capture camera saw, UVs = its projection, vertex normals"},
}


def export_textures(result_dir, out, config: ExportConfig | None = None,
                    overwrite: bool = False) -> dict:
    """Write the PNG texture set, ``mesh.obj`` and ``material.json`` to the folder ``out``."""
    cfg = config or ExportConfig()
    out = _check_folder_out(out, result_dir, overwrite)
    mesh, em = build_export(result_dir, cfg)
    tex = texture_images(em, cfg)
    tmp = guard.staging_dir(out)
    try:
        files = {"base_color.png": tex["base_color"], "roughness.png": tex["roughness"],
                 "alpha.png": tex["alpha"], "specular_color.png": tex["specular_color"],
                 "normal.png": tex["normal"], "mask.png": tex["mask"]}
        for name, img in files.items():
            (tmp / name).write_bytes(_png_bytes(img))
        _write_obj(tmp / "mesh.obj", mesh)
        cam = em.camera
        meta = {
            "generator": "mi_svbrdf export --format textures",
            "source": str(Path(result_dir)),
            "model": "f = k_d/pi + F D G / (4 n.l n.v); GGX D and Smith G with alpha; "
                     "Schlick F = k_s + (1 - k_s)(1 - v.h)^5",
            "files": TEXTURE_FILES,
            "uv": "capture-camera projection; texel (i, j) is pixel (i, j); OBJ vt = (u, 1 - v)",
            "camera": cam.to_dict(),
            "gltf_equivalent": {"metallic": 0.0, "ior": cfg.ior,
                                "specularColorFactor": 1.0 / f0_of_ior(cfg.ior), "specularFactor": 1.0},
            "counts": {"vertices": int(len(mesh.vertices)), "faces": int(len(mesh.faces)), **em.extras},
        }
        (tmp / "material.json").write_text(json.dumps(meta, indent=1))
        _publish(tmp, out, result_dir, "textures")
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return {"out": str(out), "vertices": int(len(mesh.vertices)), "faces": int(len(mesh.faces)),
            **em.extras}


def _publish(tmp: Path, out: Path, result_dir, fmt: str):
    """Mark the finished staging folder ``tmp`` as an export of ``result_dir`` and move it to ``out``."""
    guard.write_marker(tmp, "export", {"result": str(result_dir), "format": fmt})
    guard.honour_umask_tree(tmp)
    swap_in_dir(tmp, out)


def export_mitsuba(result_dir, out, overwrite: bool = False) -> dict:
    """Copy the result's ``scene.xml``, mesh, maps, mask and lights into the folder ``out``.

    ``scene.xml`` names its files relative to itself, which Mitsuba resolves against the XML's
    folder: ``mi.load_file(out / "scene.xml")`` works from any working directory (with
    ``mi_svbrdf.register()``).
    """
    result_dir, out = Path(result_dir), Path(out)
    if not (result_dir / "lights.json").is_file():
        raise FileNotFoundError(f"{result_dir}: not a mi_svbrdf result (no lights.json)")
    missing = [f for f in MITSUBA_FILES if not (result_dir / f).is_file()]
    if missing:
        raise ExportError(f"{result_dir}: missing {', '.join(missing)}")
    out = _check_folder_out(out, result_dir, overwrite)
    from .exr import read_exr
    from .result import MAP_FILES
    check_finite_maps(result_dir, {k: read_exr(result_dir / f"{k}.exr") for k in MAP_FILES
                                   if f"{k}.exr" in MITSUBA_FILES})
    tmp = guard.staging_dir(out)
    try:
        for f in MITSUBA_FILES:
            shutil.copy2(result_dir / f, tmp / f)
        _publish(tmp, out, result_dir, "mitsuba")
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return {"out": str(out), "files": list(MITSUBA_FILES)}


def export(result_dir, out, format: str = "glb", config: ExportConfig | None = None,
           overwrite: bool = False) -> dict:
    """Export a result folder as ``glb`` (a file), ``textures`` or ``mitsuba`` (folders)."""
    if format not in FORMATS:
        raise ValueError(f"format {format!r} is not one of {', '.join(FORMATS)}")
    if format == "glb":
        return export_glb(result_dir, out, config, overwrite)
    if format == "textures":
        return export_textures(result_dir, out, config, overwrite)
    return export_mitsuba(result_dir, out, overwrite)
