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


def mesh_arrays(mesh) -> tuple[np.ndarray, np.ndarray]:
    """(vertices (V,3) float32, faces (F,3) uint32) of a trimesh or a path to OBJ/PLY."""
    name = "mesh"
    if isinstance(mesh, (str, Path)):
        name = str(mesh)
        mesh = _read_mesh(Path(mesh))
    v = np.asarray(mesh.vertices, dtype=np.float32)
    f = np.asarray(mesh.faces, dtype=np.int64)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
        raise GeometryError(f"{name}: expected a triangle mesh, got vertices {v.shape}, faces {f.shape}")
    if not np.isfinite(v).all():
        raise GeometryError(f"{name}: mesh vertices contain NaN or inf")
    if f.min() < 0 or f.max() >= len(v):
        raise GeometryError(f"{name}: face indices out of range")
    return v, f.astype(np.uint32)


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

    Pixel centres are unprojected through the camera; two triangles join each 2×2 block of valid
    pixels (``mask`` and depth > 0). Returns (vertices, faces) as numpy arrays.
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
    if valid.sum() < 4:
        raise GeometryError("depth: fewer than 4 valid pixels")
    _, _, fwd = camera.axes()
    dirs = camera.pixel_directions()
    pos = np.asarray(camera.origin) + dirs * (depth / (dirs @ fwd))[..., None]
    H, W = depth.shape
    vid = -np.ones((H, W), dtype=np.int64)
    vid[valid] = np.arange(valid.sum())
    a, b, c, d = vid[:-1, :-1], vid[:-1, 1:], vid[1:, :-1], vid[1:, 1:]
    t1 = np.stack([a, c, b], -1).reshape(-1, 3)
    t2 = np.stack([b, c, d], -1).reshape(-1, 3)
    faces = np.concatenate([t1[(t1 >= 0).all(1)], t2[(t2 >= 0).all(1)]])
    if len(faces) == 0:
        raise GeometryError("depth: no 2x2 block of valid pixels to triangulate")
    return pos[valid].astype(np.float32), faces.astype(np.uint32)


def load_geometry(mesh=None, depth=None, camera: Camera | None = None, mask=None, bsdf=None):
    """An ``mi.Scene`` with the object as shape ``object``.

    Args:
        mesh: path to an OBJ/PLY file, or a ``trimesh.Trimesh``.
        depth: (H, W) depth map along the view axis (or a path to an EXR), used when ``mesh`` is
            None; needs ``camera``.
        camera: the capture camera (for ``depth``).
        mask: optional (H, W) bool mask restricting the depth map.
        bsdf: optional BSDF object/dict for the shape (for ``mi.render``).
    """
    import mitsuba as mi
    if mesh is not None:
        v, f = mesh_arrays(mesh)
    elif depth is not None:
        if camera is None:
            raise GeometryError("depth: a camera (fov) is needed to triangulate a depth map")
        if isinstance(depth, (str, Path)):
            from ..io.exr import read_exr
            depth = read_exr(depth)[..., 0]
        v, f = depth_to_mesh_arrays(depth, camera, mask)
    else:
        raise GeometryError("load_geometry: give a mesh or a depth map")
    if isinstance(bsdf, dict):
        bsdf = mi.load_dict(bsdf)
    shape = mitsuba_mesh(v, f, "object", bsdf)
    return mi.load_dict({"type": "scene", "object": shape})
