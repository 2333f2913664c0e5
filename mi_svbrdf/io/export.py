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

Material, ``specular`` profile (the default: glTF metallic-roughness, ``metallicFactor = 0``)
    * ``baseColorTexture``: ``k_d / (1 − k_s)`` (see "layering" below; ``k_d / (1 − max k_s)``
      with ``layering="max"``, ``k_d`` itself with ``layering="none"``) encoded sRGB (8 bit), the
      object mask in its alpha (``alphaMode = MASK``, cutoff 0.5);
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

Material, ``core`` profile (metallic-roughness only, no extension)
    For viewers and engines that read no extension (there the ``specular`` profile is a
    dielectric with F0 = 0.04 whatever k_s was): a per-texel metallic m (B of
    ``metallicRoughnessTexture``, ``metallicFactor = 1``) and base colour fitted by
    :func:`core_encoding` so that the diffuse ``(1 − m) · base`` and the F0
    ``(1 − m) · 0.04 + m · base`` approximate k_d and k_s: a coloured or bright k_s becomes a
    metal with base colour ≈ k_s, a k_s of 0.04 a dielectric with base colour = k_d. Roughness and
    normal texture as in the ``specular`` profile.

Extras
    The capture camera is the scene's first node (``camera``; its ``extras`` hold the capture's
    resolution as ``mi_svbrdf_resolution``); ``light`` adds a KHR_lights_punctual point light
    at the camera with the fitted intensity I in candela (a glTF renderer's pixel is then
    I · f · cos / d², as ours).

Where glTF's model differs from ours
    glTF layers the diffuse lobe under the Fresnel-weighted specular:
    ``f = (1 − F) · k_d / π + F · D G / (4 n·l n·v)`` (roughly: the spec mixes with the
    largest component of F), while ours adds them with no ``(1 − F)``: ``f = k_d / π + F D G / (4
    n·l n·v)``. A glTF renderer so shows the diffuse darker by about ``k_s`` at normal incidence
    (4 % for a dielectric with k_s = 0.04, up to k_s for a metal-like fit) and more towards
    grazing. ``layering`` (see :data:`LAYERINGS`) divides the base colour by ``1 − F0`` (clipped
    to 1), which undoes it at normal incidence (v·h = 1, exact for a light at the camera):
    channel by channel (``rgb``, the default: three.js's ``(1 − F)``) or by the largest channel of
    F0 (``max``: what Blender 5.0 / Cycles does, measured). ``k_d``, ``k_s``
    above 1 are clipped to 1 (the fit keeps them in [0, 1]).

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
from ..model import ALPHA_MAX, ALPHA_MIN
from .atomic import json_text
from .exr import atomic_write, linear_to_srgb, swap_in_dir
from .tangents import (barycentric_2d, interpolated_frame, vertex_normals, vertex_tangents,
                       world_to_tangent)

FORMATS = ("glb", "textures", "mitsuba")

#: material profiles of the .glb: ``specular`` (metallic 0, k_s in KHR_materials_specular: exact
#: in viewers that read the extension) and ``core`` (k_d and k_s encoded into core glTF's
#: metallic-roughness, a per-texel metallic: for viewers and engines without the extension)
PROFILES = ("specular", "core")

#: how the base colour compensates glTF's (1 − F) on the diffuse (:attr:`ExportConfig.layering`)
LAYERINGS = ("rgb", "max", "none")

#: weight of the diffuse equation in :func:`core_encoding`'s least squares (the specular's is 1):
#: chosen on the demo's copper rendered by Blender 5.0 under the camera light (weights 1, 4, 16,
#: 64: blue-channel ratio 0.80, 0.84, 0.95, 1.23 to our render; BENCHMARKS.md)
CORE_DIFFUSE_WEIGHT = 16.0

#: F0 of core glTF's dielectric (ior 1.5): what a viewer without KHR_materials_specular shows
CORE_DIELECTRIC_F0 = 0.04

#: ``asset.generator`` of the .glb files this module writes (an existing .glb is replaced only
#: when its generator starts with it: the file's equivalent of the output guard's marker)
GENERATOR = "mi_svbrdf"

#: files of a result that a ``mitsuba`` export copies (those ``scene.xml`` names, and the rest
#: of the maps, the mask and the fitted lights)
#: A fitted normal shorter than this has no direction: it is exported as the mesh's normal,
#: (0, 0, 1) in tangent space (the flat texel (128, 128, 255) a glTF viewer expects), and
#: counted (``texels_zero_normal``; the CLI warns), never encoded as (128, 128, 128).
ZERO_NORMAL = 1e-6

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
    """Also write the capture camera as a glTF camera node (looking at the object as captured);
    it is glTF's camera 0 and the scene's first node."""
    profile: str = "specular"
    """Material encoding of the .glb (one of :data:`PROFILES`): ``specular`` writes k_s through
    KHR_materials_specular (metallic 0); ``core`` encodes k_d and k_s into metallic-roughness
    only (see :func:`core_encoding`)."""
    light: bool = False
    """Also write a KHR_lights_punctual point light at the capture camera with the fitted
    intensity (candela = our radiant intensity I: a pixel is I · f · cos / d² in both)."""
    layering: str = "rgb"
    """How the base colour undoes, at normal incidence, the (1 − F) that glTF puts on the diffuse
    and our model does not (one of :data:`LAYERINGS`): ``rgb`` divides by 1 − F0 channel by
    channel (three.js), ``max`` by 1 − the largest channel of F0 (Blender 5.0 / Cycles), ``none``
    writes k_d itself. F0 is k_s (``specular`` profile) or 0.04 (the ``core`` profile's dielectric
    part, where ``rgb`` and ``max`` agree); clipped to 1. Measured in BENCHMARKS.md."""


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
    intensity: float | None = None
    """The fitted light intensity I (``lights.json``), None when the result has none."""


# ------------------------------------------------------------------------------ reading
def _load(result_dir):
    from ..render.camera import Camera
    from ..render.geometry import GeometryError, mesh_arrays
    from .result import load_result
    result_dir = Path(result_dir)
    if not result_dir.is_dir():
        raise FileNotFoundError(f"{result_dir}: result folder not found")
    try:
        res = load_result(result_dir)       # maps (ImageError) and lights.json (ValueError)
    except ValueError as e:
        raise ExportError(str(e)) from None
    check_finite_maps(result_dir, res, res["mask"])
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


def check_finite_maps(result_dir, maps: dict, mask=None):
    """Refuse (:class:`ExportError`) a result whose maps hold NaN or Inf, a negative albedo or
    roughness, or a zero roughness on an object texel of ``mask``
    (:func:`mi_svbrdf.io.result.map_value_problem`), naming the first such map and its count of
    bad texels: an export never turns them into black or white texels."""
    from .result import check_map_values
    check_map_values(result_dir, maps, mask, doing="export", error=ExportError)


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
#: The ``--ior`` an export accepts: real dielectrics' range. Near 1, F0 goes to 0 and the specular
#: factors that keep F0 = k_s grow without bound (ior 1.0000001 wrote a factor of 4e14).
IOR_RANGE = (1.05, 4.0)


def roughness_outside_model(roughness, mask) -> int:
    """How many object texels (``mask``) have an alpha outside the model's ``[ALPHA_MIN,
    ALPHA_MAX]``: the renderer clamps them to the nearest bound, and so do the ``glb`` and
    ``textures`` exports; a ``mitsuba`` export copies the map as it is (the plugin clamps). The
    CLI warns."""
    a = np.asarray(roughness, np.float64)[..., 0][np.asarray(mask, bool)]
    return int(((a < ALPHA_MIN) | (a > ALPHA_MAX)).sum())


def build_export(result_dir, config: ExportConfig | None = None):
    """The exported mesh and textures of a result folder: ``(ExportMesh, ExportMaps)``."""
    cfg = config or ExportConfig()
    if not IOR_RANGE[0] <= cfg.ior <= IOR_RANGE[1]:
        raise ValueError(f"ExportConfig.ior must be in [{IOR_RANGE[0]}, {IOR_RANGE[1]}], got {cfg.ior} (near 1 the "
                         "specular factors that keep F0 = k_s grow without bound, and float32 readers lose the ior)")
    if cfg.pad < 0:
        raise ValueError(f"ExportConfig.pad must be >= 0, got {cfg.pad}")
    if cfg.layering not in LAYERINGS:
        raise ValueError(f"ExportConfig.layering must be one of {', '.join(LAYERINGS)}, got {cfg.layering!r}")
    if cfg.profile not in PROFILES:
        raise ValueError(f"ExportConfig.profile must be one of {', '.join(PROFILES)}, got {cfg.profile!r}")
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
    length = np.linalg.norm(n_world, axis=1, keepdims=True)
    zero = length[:, 0] < ZERO_NORMAL
    n_world /= np.maximum(length, 1e-12)
    n_ts = np.zeros((H, W, 3), np.float64)
    n_ts[..., 2] = 1.0
    n_ts[jj, ii] = world_to_tangent(n_world, frame)
    n_ts[jj[zero], ii[zero]] = (0.0, 0.0, 1.0)   # no normal fitted: the mesh's own (flat texel)
    maps = {k: res[k] for k in ("diffuse", "specular", "roughness", "normal")}
    extras = {"faces_in_ply": int(len(F)), "faces_exported": int(len(src)),
              "faces_dropped_at_frame_edge": dropped_frame,
              "mask_texels": int(mask.sum()), "texels_without_face": int((mask & ~covered).sum()),
              "texels_zero_normal": int(zero.sum()),
              "texels_roughness_clamped": roughness_outside_model(res["roughness"], mask)}
    intensity = (res.get("lights") or {}).get("intensity")
    if cfg.light and not (isinstance(intensity, (int, float)) and intensity > 0):
        raise ExportError(f"{Path(result_dir) / 'lights.json'}: no positive 'intensity' for the "
                          "exported light (ExportConfig.light)")
    return mesh, ExportMaps(camera, covered, maps, n_ts.astype(np.float32), texel_face, extras,
                            None if intensity is None else float(intensity))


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


def _finite(x) -> np.ndarray:
    """``x`` as an array; :class:`ExportError` when a value computed from the maps is NaN or
    Inf (a cast to an integer texture would silently make it 0)."""
    x = np.asarray(x)
    bad = ~np.isfinite(x)
    if bad.any():
        n = int((bad.any(-1) if x.ndim == 3 else bad).sum())     # texels of (H, W, C) or (H, W)
        raise ExportError(f"{n} texels of a texture computed from the maps are NaN or Inf; nothing "
                          "was written")
    return x


def _u8(x) -> np.ndarray:
    return np.round(np.clip(_finite(x), 0.0, 1.0) * 255.0).astype(np.uint8)


def core_encoding(kd: np.ndarray, ks: np.ndarray, f0: float = CORE_DIELECTRIC_F0,
                  compensate_layering: bool = False,
                  diffuse_weight: float = CORE_DIFFUSE_WEIGHT) -> tuple[np.ndarray, np.ndarray]:
    """k_d and k_s (linear RGB ``(..., 3)``) in core glTF's metallic-roughness: ``(base colour
    (..., 3) linear, metallic (...))``.

    Core glTF mixes a dielectric (diffuse ``base``, F0 = ``f0``) and a metal (F0 = ``base``, no
    diffuse) by ``metallic`` m, so a texel shows diffuse ``(1 − m) · base`` and F0
    ``(1 − m) · f0 + m · base``. Per texel, m runs over the 256 values an 8-bit texture holds;
    for each, the base colour is the least-squares solution (clipped to [0, 1]) of
    ``(1 − m) · base = k_d`` (weight ``diffuse_weight``) and ``(1 − m) · f0 + m · base = k_s``
    (weight 1) over the three channels, and the m with the least weighted squared error is kept
    (a dim diffuse under a bright specular otherwise disappears into the metal). A grey k_s of
    0.04 gives m = 0 and base = k_d exactly; a bright or coloured k_s over a dark k_d (a metal)
    gives m → 1 and base → k_s.
    With ``compensate_layering`` the dielectric part's base colour is divided by ``1 − f0``
    (clipped to 1), so that glTF's ``(1 − F)`` on the diffuse gives back k_d at normal incidence.
    """
    kd = np.clip(np.asarray(kd, np.float64), 0.0, 1.0)
    ks = np.clip(np.asarray(ks, np.float64), 0.0, 1.0)
    shape = kd.shape[:-1]
    kd, ks = kd.reshape(-1, 3), ks.reshape(-1, 3)
    # the diffuse a glTF renderer shows for (m, base) is (1 - m) * base * g: g = 1 - f0 at normal
    # incidence when the layering is compensated for in the encoding, else 1 (our k_d as is)
    g = (1.0 - f0) if compensate_layering else 1.0
    best_err = np.full(len(kd), np.inf)
    best_m = np.zeros(len(kd))
    best_b = np.zeros_like(kd)
    for k in range(256):
        m = k / 255.0
        a_d, a_s, c_s = (1.0 - m) * g, m, (1.0 - m) * f0
        w = diffuse_weight
        den = w * a_d * a_d + a_s * a_s
        b = np.clip((w * a_d * kd + a_s * (ks - c_s)) / den, 0.0, 1.0)
        err = np.sum(w * (a_d * b - kd) ** 2 + (c_s + a_s * b - ks) ** 2, axis=1)
        better = err < best_err - 1e-15
        best_err[better], best_m[better], best_b[better] = err[better], m, b[better]
    return best_b.reshape(shape + (3,)), best_m.reshape(shape)


def texture_images(em: ExportMaps, config: ExportConfig | None = None) -> dict:
    """The textures as integer arrays ``(H, W, C)`` (RGB order), keyed by role:

    ``base_color`` (RGBA u8: sRGB k_d, mask alpha), ``metallic_roughness`` (RGB u8: G =
    sqrt(alpha), B = 0), ``specular_color`` (RGB u8: sRGB k_s), ``normal`` (RGB u8: tangent
    space, OpenGL), ``roughness`` (u8: sqrt(alpha)), ``alpha`` (u16: alpha), ``mask`` (u8);
    ``gltf_base_color`` (the .glb's base colour of the ``specular`` profile: ``base_color``, or
    k_d / (1 − k_s) per :attr:`ExportConfig.layering`); and with ``profile = "core"``
    (:func:`core_encoding`): ``core_base_color`` (RGBA u8:
    sRGB base colour, mask alpha), ``core_metallic_roughness`` (RGB u8: G = sqrt(alpha), B =
    metallic), ``metallic`` (u8).
    """
    cfg = config or ExportConfig()
    m, pad = em.mask, cfg.pad
    kd = _pad(np.clip(em.maps["diffuse"], 0, 1), m, pad)
    ks = _pad(np.clip(em.maps["specular"], 0, 1), m, pad)
    alpha = _pad(np.clip(em.maps["roughness"][..., 0], ALPHA_MIN, ALPHA_MAX), m, pad)   # what the model renders
    nts = _pad(em.normal_tangent, m, pad)
    nts /= np.maximum(np.linalg.norm(nts, axis=-1, keepdims=True), 1e-12)
    rough = np.sqrt(np.clip(alpha, 0, 1))
    a8 = m.astype(np.uint8) * 255
    mr = np.stack([np.full(m.shape, 255, np.uint8), _u8(rough), np.zeros(m.shape, np.uint8)], -1)
    kd_spec = kd                       # glTF's diffuse is (1 - F) k_d, F -> k_s at normal incidence
    if cfg.layering == "rgb":
        kd_spec = np.clip(kd / np.maximum(1.0 - ks, 1e-3), 0.0, 1.0)
    elif cfg.layering == "max":
        kd_spec = np.clip(kd / np.maximum(1.0 - ks.max(axis=-1, keepdims=True), 1e-3), 0.0, 1.0)
    out = {
        "base_color": np.concatenate([_u8(linear_to_srgb(kd)), a8[..., None]], axis=-1),
        "gltf_base_color": np.concatenate([_u8(linear_to_srgb(kd_spec)), a8[..., None]], axis=-1),
        "metallic_roughness": mr,
        "specular_color": _u8(linear_to_srgb(ks)),
        "normal": _u8(nts * 0.5 + 0.5),
        "roughness": _u8(rough),
        "alpha": np.round(np.clip(_finite(alpha), 0, 1) * 65535.0).astype(np.uint16),
        "mask": a8,
    }
    if cfg.profile == "core":
        base_core, metal = core_encoding(kd, ks, compensate_layering=cfg.layering != "none")
        mr_core = mr.copy()
        mr_core[..., 2] = _u8(metal)
        out["core_base_color"] = np.concatenate([_u8(linear_to_srgb(base_core)), a8[..., None]], axis=-1)
        out["core_metallic_roughness"] = mr_core
        out["metallic"] = _u8(metal)
    return out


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

    core = cfg.profile == "core"
    if core:
        roles = {"base_color": "core_base_color", "metallic_roughness": "core_metallic_roughness",
                 "normal": "normal"}
    else:
        roles = {"base_color": "gltf_base_color", "metallic_roughness": "metallic_roughness",
                 "normal": "normal", "specular_color": "specular_color"}
    names = list(roles)
    images = [g.Image(bufferView=add_view(_png_bytes(tex[roles[r]])), mimeType="image/png", name=r)
              for r in names]
    textures = [g.Texture(sampler=0, source=k, name=r) for k, r in enumerate(names)]
    ti = {r: k for k, r in enumerate(names)}
    sampler = g.Sampler(magFilter=g.LINEAR, minFilter=g.LINEAR_MIPMAP_LINEAR,
                        wrapS=g.CLAMP_TO_EDGE, wrapT=g.CLAMP_TO_EDGE)
    base_note = "k_d (sRGB)" + {"rgb": ", divided by (1 - k_s) per channel",
                                "max": ", divided by (1 - max(k_s))", "none": ""}[cfg.layering] + \
        ("" if cfg.layering == "none" else ": glTF's (1 - F) layering undone at normal incidence")
    if core:
        extensions = {}
        notes = {"profile": "core: metallic-roughness only, no extensions",
                 "baseColor": "least-squares fit of (1 - m) base = k_d and (1 - m) 0.04 + m base = k_s "
                              "(sRGB)" + ("" if cfg.layering == "none" else ", diffuse part / 0.96"),
                 "metallic": "m per texel (B channel)", "roughness": "sqrt(alpha) (G channel)"}
        used = []
    else:
        scale = 1.0 / f0_of_ior(cfg.ior)
        extensions = {
            "KHR_materials_specular": {"specularFactor": 1.0,
                                       "specularColorFactor": [scale, scale, scale],
                                       "specularColorTexture": {"index": ti["specular_color"]}},
            "KHR_materials_ior": {"ior": float(cfg.ior)},
        }
        notes = {"profile": "specular: KHR_materials_specular carries k_s, metallic 0",
                 "baseColor": base_note, "roughness": "sqrt(alpha) (G channel)",
                 "specularColor": "k_s (sRGB) times specularColorFactor = 1/F0(ior): F0 = k_s"}
        used = ["KHR_materials_specular", "KHR_materials_ior"]
    notes = {"model": "k_d/pi + F D G / (4 n.l n.v), Schlick F from F0 = k_s, GGX alpha", **notes,
             "normal": "tangent space, OpenGL (+Y up), mesh TANGENT attribute"}
    material = g.Material(
        name="mi_svbrdf",
        pbrMetallicRoughness=g.PbrMetallicRoughness(
            baseColorTexture=g.TextureInfo(index=ti["base_color"]),
            metallicFactor=1.0 if core else 0.0, roughnessFactor=1.0,
            metallicRoughnessTexture=g.TextureInfo(index=ti["metallic_roughness"])),
        normalTexture=g.NormalMaterialTexture(index=ti["normal"], scale=1.0),
        alphaMode=g.MASK, alphaCutoff=0.5, doubleSided=False,
        extensions=extensions, extras={"mi_svbrdf": notes})
    prim = g.Primitive(attributes=g.Attributes(POSITION=i_pos, NORMAL=i_nrm, TANGENT=i_tan,
                                               TEXCOORD_0=i_uv),
                       indices=i_idx, material=0, mode=g.TRIANGLES)
    # the camera first: glTF's camera 0 and the scene's first node (the web check opens on it)
    nodes = []
    cameras = []
    cam = em.camera
    if cfg.camera:
        yfov = 2.0 * np.arctan(cam.tan_half_fov / cam.aspect)
        cameras = [g.Camera(type=g.PERSPECTIVE, name="capture_camera",
                            perspective=g.Perspective(aspectRatio=float(cam.aspect), yfov=float(yfov),
                                                      znear=0.01),
                            extras={"mi_svbrdf_resolution": [int(cam.width), int(cam.height)]})]
        nodes.append(g.Node(camera=0, matrix=_camera_matrix(cam), name="capture_camera"))
    nodes.append(g.Node(mesh=0, name="object"))
    doc_ext = {}
    if cfg.light:
        if em.intensity is None or not em.intensity > 0:
            raise ExportError("no positive light intensity for the exported light (ExportConfig.light)")
        doc_ext["KHR_lights_punctual"] = {"lights": [
            {"type": "point", "name": "capture_light", "color": [1.0, 1.0, 1.0],
             "intensity": float(em.intensity)}]}
        nodes.append(g.Node(name="capture_light", translation=[float(x) for x in cam.origin],
                            extensions={"KHR_lights_punctual": {"light": 0}}))
        used.append("KHR_lights_punctual")
    doc = g.GLTF2(
        asset=g.Asset(version="2.0", generator=f"{GENERATOR} {__version__} (pygltflib)"),
        extensionsUsed=used, extensions=doc_ext,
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
    if out.is_symlink():
        if not out.exists():
            raise guard.OutputError(f"{flag} {out}: is a broken symbolic link; remove it or name another file")
        raise guard.OutputError(f"{flag} {out}: is a symbolic link (to {os.readlink(out)}); name the file "
                                "itself (a link is never replaced by a file)")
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


#: the material of the texture set's ``mesh.obj`` (``mesh.mtl``, ``usemtl``)
MTL_MATERIAL = "mi_svbrdf"


def mtl_text(ior: float = 1.5) -> str:
    """``mesh.mtl``: the texture set's maps under the keys of the Wavefront MTL format and of its
    PBR extension (Pr, Pm, map_Pr, norm; Blender 5.0's OBJ importer links map_Pr). The MTL
    model has no Schlick F0: ``map_Ks`` names k_s (= F0), which importers read as a specular
    colour; roughness is the perceptual one (sqrt(alpha)), as in glTF and Blender."""
    return "\n".join([
        "# mi_svbrdf export --format textures: the maps of mesh.obj (see material.json)",
        "# f = k_d/pi + F D G / (4 n.l n.v), GGX alpha = Pr^2, Schlick F0 = k_s (specular_color.png)",
        f"newmtl {MTL_MATERIAL}",
        "Ka 0 0 0",
        "Kd 1 1 1",
        "Ks 1 1 1",
        "Ke 0 0 0",
        f"Ni {ior:.6g}",
        "d 1",
        "illum 2",
        "Pr 1",
        "Pm 0",
        "map_Kd base_color.png",
        "map_Ks specular_color.png",
        "map_Pr roughness.png",
        "# tangent-space normal map, OpenGL convention (+Y up): norm (PBR extension) and map_Bump -bm",
        "norm normal.png",
        "map_Bump -bm 1 normal.png",
        "",
    ])


def _write_obj(path: Path, mesh: ExportMesh, mtl: str | None = None):
    """Wavefront OBJ with positions, UVs (OBJ's v runs up: 1 − v) and normals; with ``mtl`` (a
    file name beside it) it names that material library and uses :data:`MTL_MATERIAL`."""
    lines = ["# mi_svbrdf export: the surface the capture camera saw; UVs = its projection"]
    if mtl:
        lines.append(f"mtllib {mtl}")
    lines += [f"v {x:.7g} {y:.7g} {z:.7g}" for x, y, z in mesh.vertices]
    lines += [f"vt {u:.7g} {1.0 - v:.7g}" for u, v in mesh.uv]
    lines += [f"vn {x:.6g} {y:.6g} {z:.6g}" for x, y, z in mesh.normals]
    if mtl:
        lines.append(f"usemtl {MTL_MATERIAL}")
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
    "mesh.obj": {"content": "the surface the capture camera saw, UVs = its projection, vertex normals; "
                            "mtllib mesh.mtl, usemtl " + MTL_MATERIAL},
    "mesh.mtl": {"content": "the material of mesh.obj: map_Kd base_color.png, map_Ks specular_color.png, "
                            "map_Pr roughness.png (PBR extension), norm / map_Bump normal.png"},
}


def export_textures(result_dir, out, config: ExportConfig | None = None,
                    overwrite: bool = False) -> dict:
    """Write the PNG texture set, ``mesh.obj`` and ``material.json`` to the folder ``out``."""
    cfg = config or ExportConfig()
    out = _check_folder_out(out, result_dir, overwrite)
    mesh, em = build_export(result_dir, cfg)
    tex = texture_images(em, cfg)
    guard.clean_leftovers(out)          # a killed export's staging folder (the lock is ours)
    tmp = guard.staging_dir(out)
    try:
        files = {"base_color.png": tex["base_color"], "roughness.png": tex["roughness"],
                 "alpha.png": tex["alpha"], "specular_color.png": tex["specular_color"],
                 "normal.png": tex["normal"], "mask.png": tex["mask"]}
        for name, img in files.items():
            (tmp / name).write_bytes(_png_bytes(img))
        _write_obj(tmp / "mesh.obj", mesh, "mesh.mtl")
        (tmp / "mesh.mtl").write_text(mtl_text(cfg.ior))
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
        (tmp / "material.json").write_text(json_text(meta, indent=1))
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
    from .result import check_result_folder
    result_dir, out = check_result_folder(result_dir), Path(out)
    missing = [f for f in MITSUBA_FILES if not (result_dir / f).is_file()]
    if missing:
        raise ExportError(f"{result_dir}: missing {', '.join(missing)}")
    out = _check_folder_out(out, result_dir, overwrite)
    from .exr import ImageError, read_exr, read_mask
    from .result import MAP_FILES, read_lights
    try:
        mask = read_mask(result_dir / "mask.png")
        maps = {k: read_exr(result_dir / f"{k}.exr") for k in MAP_FILES if f"{k}.exr" in MITSUBA_FILES}
        check_finite_maps(result_dir, maps, mask)
    except ImageError as e:
        raise ExportError(str(e)) from None
    clamped = roughness_outside_model(maps["roughness"], mask) if maps["roughness"].shape[:2] == mask.shape else 0
    try:
        lights = read_lights(result_dir)
    except ValueError as e:
        raise ExportError(str(e)) from None
    check_mitsuba_files(result_dir, lights)
    guard.clean_leftovers(out)          # a killed export's staging folder (the lock is ours)
    tmp = guard.staging_dir(out)
    try:
        for f in MITSUBA_FILES:
            shutil.copy2(result_dir / f, tmp / f)
        _publish(tmp, out, result_dir, "mitsuba")
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return {"out": str(out), "files": list(MITSUBA_FILES), "texels_roughness_clamped": clamped}


def check_mitsuba_files(result_dir, lights: dict):
    """Refuse (:class:`ExportError`, naming the file) a result whose ``lights.json`` (``lights``:
    its content) has no finite positive intensity or malformed positions, whose ``object.ply``
    is not a readable triangle mesh, or whose ``scene.xml`` / ``lights.xml`` is not a Mitsuba
    XML: an export copies nothing broken."""
    import xml.etree.ElementTree as ET
    from ..render.geometry import GeometryError, mesh_arrays
    from .result import check_lights
    d = Path(result_dir)
    lj = d / "lights.json"
    try:
        check_lights(lj, {"positions": None, **lights}, need_intensity=True)
    except ValueError as e:
        raise ExportError(str(e)) from None
    try:
        mesh_arrays(d / "object.ply")
    except GeometryError as e:
        raise ExportError(str(e)) from None
    for name in ("scene.xml", "lights.xml"):
        try:
            root = ET.parse(d / name).getroot()
        except (ET.ParseError, OSError) as e:
            raise ExportError(f"{d / name}: not a readable XML file ({e})") from None
        if root.tag != "scene":
            raise ExportError(f"{d / name}: not a Mitsuba scene (its root element is <{root.tag}>)")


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
