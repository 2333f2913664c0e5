"""Geometry the renderer traces: a triangle mesh (OBJ/PLY/trimesh) or a depth map in the capture
view, triangulated. Every loader returns an ``mi.Scene`` holding one shape with id ``object``.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .camera import Camera


class GeometryError(ValueError):
    """Missing, unreadable or degenerate geometry; the message names the file or parameter."""


def _read_mesh(path: Path):
    import trimesh
    if not path.is_file():
        raise GeometryError(f"{path}: mesh file not found")
    try:
        mesh = trimesh.load(str(path), force="mesh", process=False)
    except Exception as e:
        raise GeometryError(f"{path}: not a readable mesh ({e})") from None
    if not hasattr(mesh, "faces") or len(mesh.faces) == 0:
        raise GeometryError(f"{path}: mesh has no triangles")
    return mesh


def mesh_arrays(mesh, name: str | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(vertices (V,3) float32, faces (F,3) uint32) of a trimesh or a path to OBJ/PLY; ``name``
    (default: the path, or "mesh") starts the message of a mesh that is refused."""
    name = name or "mesh"
    if isinstance(mesh, (str, Path)):
        name = name if name != "mesh" else str(mesh)
        mesh = _read_mesh(Path(mesh))
    return checked_arrays(mesh.vertices, mesh.faces, name)


def checked_arrays(vertices, faces, name: str = "mesh") -> tuple[np.ndarray, np.ndarray]:
    """(vertices (V,3) float32, faces (F,3) uint32) from array-likes; GeometryError when malformed."""
    v = np.asarray(vertices, dtype=np.float32)
    f = np.asarray(faces, dtype=np.int64)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
        raise GeometryError(f"{name}: expected a triangle mesh, got vertices {v.shape}, faces {f.shape}")
    if not np.isfinite(v).all():
        raise GeometryError(f"{name}: mesh vertices contain NaN or inf")
    if f.min() < 0 or f.max() >= len(v):
        raise GeometryError(f"{name}: face indices out of range")
    return v, f.astype(np.uint32)


def inside_bounding_box(points, vertices) -> np.ndarray:
    """``(N,)`` bool: which of ``points`` (``(N,3)``) lie strictly inside the axis-aligned bounding
    box of ``vertices``. The one rule for "a light inside the object" (a flash there lights nothing
    the camera sees), read by ``fit --known-lights`` and by ``render --light``."""
    P = np.asarray(points, np.float64).reshape(-1, 3)
    v = np.asarray(vertices, np.float64).reshape(-1, 3)
    if len(v) == 0 or not np.isfinite(v).all():
        return np.zeros(len(P), bool)
    return ((P > v.min(0)) & (P < v.max(0))).all(1)


def silhouette(vertices, faces, camera: Camera) -> np.ndarray:
    """``(H, W)`` bool: the pixels of ``camera`` whose centre lies inside a projected triangle
    of the mesh (numpy and OpenCV, no renderer; occlusion does not change a silhouette).
    Triangles with a vertex at or behind the camera's plane are left out."""
    import cv2
    v = np.asarray(vertices, np.float64).reshape(-1, 3)
    f = np.asarray(faces, np.int64).reshape(-1, 3)
    H, W = camera.height, camera.width
    out = np.zeros((H, W), np.uint8)
    if len(f) == 0:
        return out.astype(bool)
    _, _, fwd = camera.axes()
    z = (v - np.asarray(camera.origin)) @ fwd
    front = (z[f] > 1e-9 * max(1.0, float(np.abs(z).max()))).all(axis=1)
    uv = camera.project_np(np.where(z[:, None] > 0, v, np.asarray(camera.target, np.float64)))
    shift = 8                                          # 1/256-pixel vertex precision
    px = uv[f[front]] * (W, H) - 0.5                   # pixel centres at integers
    px = np.clip(px, -4.0 * max(H, W), 5.0 * max(H, W))
    pts = np.round(px * (1 << shift)).astype(np.int32)
    for tri in pts:                    # one at a time: fillPoly of many XORs their overlaps
        cv2.fillConvexPoly(out, tri, 1, lineType=cv2.LINE_8, shift=shift)
    return out.astype(bool)


def mitsuba_mesh(vertices: np.ndarray, faces: np.ndarray, name: str = "object", bsdf=None):
    """Build an ``mi.Mesh`` from numpy arrays (needs an active variant)."""
    import drjit as dr
    import mitsuba as mi
    props = mi.Properties()
    if bsdf is not None:
        props["bsdf"] = bsdf
    m = mi.Mesh(name, len(vertices), len(faces), props, has_vertex_normals=False,
                has_vertex_texcoords=False)
    params = mi.traverse(m)
    params["vertex_positions"] = dr.ravel(mi.Point3f(np.ascontiguousarray(vertices.T)))
    params["faces"] = dr.ravel(mi.Vector3u(np.ascontiguousarray(faces.T)))
    params.update()
    return m


def depth_to_mesh_arrays(depth: np.ndarray, camera: Camera, mask: np.ndarray | None = None):
    """Triangulate a depth map (distance along the view axis) of the capture view.

    Every valid pixel (``mask`` and depth > 0) becomes a quad of two triangles. Its corners sit
    at the mean depth of the valid pixels sharing that corner, at film positions shifted by a
    quarter pixel (−¼, −¼) from the pixel's corners: the pixel-centre ray then hits the interior
    of one triangle, ¼ pixel from every edge (a ray through a shared vertex or edge can miss both
    triangles in float32). Returns (vertices (V, 3) float32, faces (F, 3) uint32).
    """
    depth = np.asarray(depth, dtype=np.float64)
    if depth.ndim == 3:
        depth = depth[..., 0]
    if depth.shape != (camera.height, camera.width):
        raise GeometryError(f"depth: shape {depth.shape} does not match the camera "
                            f"({camera.height}, {camera.width})")
    if not np.isfinite(depth).all():
        raise GeometryError("depth: contains NaN or inf")
    valid = depth > 0
    if mask is not None:
        valid &= np.asarray(mask, dtype=bool)
    if not valid.any():
        raise GeometryError("depth: no valid pixel (depth > 0 inside the mask)")
    H, W = depth.shape
    # corner depth = mean over the (up to 4) valid pixels sharing the corner
    dpad = np.pad(np.where(valid, depth, 0.0), 1)
    vpad = np.pad(valid.astype(np.float64), 1)
    s = dpad[:-1, :-1] + dpad[:-1, 1:] + dpad[1:, :-1] + dpad[1:, 1:]
    c = vpad[:-1, :-1] + vpad[:-1, 1:] + vpad[1:, :-1] + vpad[1:, 1:]
    corner_depth = np.divide(s, c, out=np.zeros_like(s), where=c > 0)          # (H+1, W+1)
    _, _, fwd = camera.axes()
    dirs = camera.film_directions((np.arange(W + 1) - 0.25) / W, (np.arange(H + 1) - 0.25) / H)
    corners = np.asarray(camera.origin) + dirs * (corner_depth / (dirs @ fwd))[..., None]
    used = c > 0
    vid = -np.ones((H + 1, W + 1), dtype=np.int64)
    vid[used] = np.arange(used.sum())
    r, q = np.nonzero(valid)
    a, b = vid[r, q], vid[r, q + 1]
    cc, d = vid[r + 1, q], vid[r + 1, q + 1]
    faces = np.concatenate([np.stack([a, cc, b], 1), np.stack([b, cc, d], 1)])
    return corners[used].astype(np.float32), faces.astype(np.uint32)


def load_geometry(mesh=None, depth=None, camera: Camera | None = None, mask=None, bsdf=None,
                  vertices=None, faces=None):
    """An ``mi.Scene`` with the object as shape ``object``.

    Args:
        mesh: path to an OBJ/PLY file, or a ``trimesh.Trimesh``.
        vertices, faces: ``(V, 3)`` / ``(F, 3)`` arrays of a triangle mesh, used when ``mesh`` is
            None (e.g. a result's ``geometry``).
        depth: (H, W) depth map along the view axis (or a path to an EXR), used when ``mesh`` is
            None; needs ``camera``.
        camera: the capture camera (for ``depth``).
        mask: optional (H, W) bool mask restricting the depth map.
        bsdf: optional BSDF object/dict for the shape (for ``mi.render``).
    """
    import mitsuba as mi
    if mesh is not None:
        v, f = mesh_arrays(mesh)
    elif vertices is not None or faces is not None:
        if vertices is None or faces is None:
            raise GeometryError("load_geometry: give both vertices and faces")
        v, f = checked_arrays(vertices, faces)
    elif depth is not None:
        if camera is None:
            raise GeometryError("depth: a camera (fov) is needed to triangulate a depth map")
        if isinstance(depth, (str, Path)):
            from ..io.exr import read_exr
            depth = read_exr(depth)[..., 0]
        v, f = depth_to_mesh_arrays(depth, camera, mask)
    else:
        raise GeometryError("load_geometry: give a mesh, vertices and faces, or a depth map")
    if isinstance(bsdf, dict):
        bsdf = mi.load_dict(bsdf)
    shape = mitsuba_mesh(v, f, "object", bsdf)
    return mi.load_dict({"type": "scene", "object": shape})
