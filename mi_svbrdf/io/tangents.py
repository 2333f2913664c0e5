"""Per-vertex normals and tangent frames of a UV-mapped triangle mesh, and tangent-space normals.

Pure numpy. The conventions are glTF 2.0's, which are MikkTSpace's:

* the tangent ``T`` points along increasing ``u``;
* the bitangent is ``B = w · (N × T)`` with ``w = ±1`` the fourth component of the ``TANGENT``
  attribute, and points *up the image*: along decreasing glTF ``v`` (glTF's ``v`` runs down the
  image, from its first row), which is OpenGL's "+Y up" normal-map convention;
* a tangent-space normal ``(x, y, z)`` means ``normalize(x T + y B + z N)``.

Tangents are built the way MikkTSpace builds them for a mesh without seams: each corner's
face tangent (and bitangent) is projected onto the tangent plane of the vertex normal, normalised,
and summed with the corner angle as weight. The frame at a point inside a triangle is the
barycentric interpolation of its three vertex frames, each axis normalised (as the glTF sample
viewer's shader does).
"""
from __future__ import annotations

import numpy as np

_EPS = 1e-12


def _normalize(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.maximum(n, _EPS)


def face_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Unnormalised face normals ``(e1 × e2)`` (length twice the triangle's area), ``(F, 3)``."""
    p = np.asarray(vertices, np.float64)[faces]
    return np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])


def corner_angles(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Interior angle of every triangle corner, ``(F, 3)`` radians."""
    p = np.asarray(vertices, np.float64)[faces]
    out = np.empty(faces.shape, np.float64)
    for k in range(3):
        a = _normalize(p[:, (k + 1) % 3] - p[:, k])
        b = _normalize(p[:, (k + 2) % 3] - p[:, k])
        out[:, k] = np.arccos(np.clip(np.sum(a * b, axis=1), -1.0, 1.0))
    return out


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals ``(V, 3)`` (faces' winding gives the side)."""
    fn = face_normals(vertices, faces)
    n = np.zeros((len(vertices), 3), np.float64)
    for k in range(3):
        np.add.at(n, faces[:, k], fn)
    bad = np.linalg.norm(n, axis=1) < _EPS
    n[bad] = (0.0, 0.0, 1.0)
    return _normalize(n)


def face_uv_derivatives(vertices: np.ndarray, faces: np.ndarray, uv: np.ndarray):
    """``(dP/du, dP/dv)`` of every face, two ``(F, 3)`` arrays (0 where the UV map is degenerate)."""
    p = np.asarray(vertices, np.float64)[faces]
    t = np.asarray(uv, np.float64)[faces]
    e1, e2 = p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]
    d1, d2 = t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]
    det = d1[:, 0] * d2[:, 1] - d2[:, 0] * d1[:, 1]
    ok = np.abs(det) > 1e-20
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)[:, None]
    dpdu = (e1 * d2[:, 1:2] - e2 * d1[:, 1:2]) * inv
    dpdv = (e2 * d1[:, 0:1] - e1 * d2[:, 0:1]) * inv
    return dpdu, dpdv


def vertex_tangents(vertices: np.ndarray, faces: np.ndarray, uv: np.ndarray,
                    normals: np.ndarray) -> np.ndarray:
    """glTF ``TANGENT`` attribute ``(V, 4)``: unit ``xyz`` orthogonal to ``normals``, ``w = ±1``."""
    dpdu, dpdv = face_uv_derivatives(vertices, faces, uv)
    up = -dpdv                                    # glTF v runs down the image: "up" is -v
    ang = corner_angles(vertices, faces)
    N = np.asarray(normals, np.float64)
    T = np.zeros((len(vertices), 3))
    B = np.zeros((len(vertices), 3))
    for k in range(3):
        n = N[faces[:, k]]
        t = _normalize(dpdu - np.sum(dpdu * n, axis=1, keepdims=True) * n)
        b = _normalize(up - np.sum(up * n, axis=1, keepdims=True) * n)
        np.add.at(T, faces[:, k], ang[:, k:k + 1] * t)
        np.add.at(B, faces[:, k], ang[:, k:k + 1] * b)
    # Gram-Schmidt once more (the weighted sum of tangent-plane vectors stays in the plane,
    # up to rounding), and a fallback axis where the UV map gave nothing
    T = T - np.sum(T * N, axis=1, keepdims=True) * N
    bad = np.linalg.norm(T, axis=1) < 1e-9
    if bad.any():
        ref = np.where(np.abs(N[bad, 0:1]) < 0.9, [[1.0, 0, 0]], [[0, 1.0, 0]])
        T[bad] = ref - np.sum(ref * N[bad], axis=1, keepdims=True) * N[bad]
    T = _normalize(T)
    w = np.where(np.sum(np.cross(N, T) * B, axis=1) < 0.0, -1.0, 1.0)
    return np.concatenate([T, w[:, None]], axis=1)


def barycentric_2d(points: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """Barycentric coordinates ``(P, 3)`` of 2-D ``points (P, 2)`` in triangles ``tri (P, 3, 2)``."""
    a, b, c = (np.asarray(tri[:, k], np.float64) for k in range(3))
    p = np.asarray(points, np.float64)
    v0, v1, v2 = b - a, c - a, p - a
    det = v0[:, 0] * v1[:, 1] - v1[:, 0] * v0[:, 1]
    det = np.where(np.abs(det) > 1e-30, det, 1e-30)
    l1 = (v2[:, 0] * v1[:, 1] - v1[:, 0] * v2[:, 1]) / det
    l2 = (v0[:, 0] * v2[:, 1] - v2[:, 0] * v0[:, 1]) / det
    return np.stack([1.0 - l1 - l2, l1, l2], axis=1)


def interpolated_frame(faces: np.ndarray, bary: np.ndarray, normals: np.ndarray,
                       tangents: np.ndarray):
    """Unit ``(T, B, N)`` at points with barycentrics ``bary (P, 3)`` in ``faces (P, 3)``:
    each vertex's ``B = w (N × T)`` and the three axes interpolated, then normalised."""
    N = np.asarray(normals, np.float64)[faces]                        # (P, 3, 3)
    T4 = np.asarray(tangents, np.float64)[faces]
    T = T4[..., :3]
    B = np.cross(N, T) * T4[..., 3:4]
    w = np.asarray(bary, np.float64)[..., None]
    return tuple(_normalize(np.sum(w * x, axis=1)) for x in (T, B, N))


def world_to_tangent(n: np.ndarray, frame) -> np.ndarray:
    """Unit tangent-space normals that :func:`tangent_to_world` maps back to the unit world
    normals ``n (P, 3)``: the frame's inverse applied, then normalised (the frame need not be
    orthogonal after interpolation)."""
    T, B, N = frame
    M = np.stack([T, B, N], axis=-1)                                  # columns T, B, N
    x = np.linalg.solve(M, np.asarray(n, np.float64)[..., None])[..., 0]
    return _normalize(x)


def tangent_to_world(x: np.ndarray, frame) -> np.ndarray:
    """World normals ``normalize(x T + y B + z N)`` of tangent-space normals ``x (P, 3)``."""
    T, B, N = frame
    x = np.asarray(x, np.float64)
    return _normalize(x[:, 0:1] * T + x[:, 1:2] * B + x[:, 2:3] * N)
