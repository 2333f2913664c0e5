"""The image-formation model of :mod:`mi_svbrdf.model.ggx` in plain numpy (float64).

The one numpy twin of the model: library code that works on numpy arrays (the learned
initializer's collocated shading) uses it, and the reference tests check the Dr.Jit model, the
``svbrdf`` plugin and the deferred renderer against it (``tests/test_01_model.py``).
"""
from __future__ import annotations

import numpy as np

from .ggx import ALPHA_MAX, ALPHA_MIN


def normalize(v):
    """``v`` divided by its length along the last axis."""
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def frame(nb):
    """The orthonormal frame ``(x, y, z)`` of :func:`mi_svbrdf.model.local_frame` around ``nb``."""
    z = normalize(np.asarray(nb, dtype=np.float64))
    e = np.zeros_like(z)
    e[..., 0] = 1.0
    par = np.abs(np.abs(z[..., 0]) - 1.0) < 1e-12
    e[par] = [0.0, 1.0, 0.0]
    x = normalize(e - np.sum(e * z, -1, keepdims=True) * z)
    y = np.cross(z, x)
    return x, y, z


def compose(nb, nd):
    """The detail normal ``nd`` (tangent space) in the frame of the base normal ``nb``
    (:func:`mi_svbrdf.model.compose_normal`, before normalisation)."""
    x, y, z = frame(nb)
    nd = np.asarray(nd, dtype=np.float64)
    return nd[..., :1] * x + nd[..., 1:2] * y + nd[..., 2:3] * z


def pixel_value(p, cam, light, n, kd, ks, rough, intensity):
    """I f max(n.w, 0) / d^2 with the GGX model, 0 where n.v <= 0 (float64, (..., 3))
    (:func:`mi_svbrdf.model.shade_point_light`)."""
    a = np.clip(np.asarray(rough, dtype=np.float64), ALPHA_MIN, ALPHA_MAX)[..., None]
    v = normalize(cam - p)
    l = light - p
    d2 = np.sum(l * l, -1, keepdims=True)
    w = l / np.sqrt(d2)
    h = normalize(v + w)
    nv = np.sum(n * v, -1, keepdims=True)
    nw = np.sum(n * w, -1, keepdims=True)
    nh = np.sum(n * h, -1, keepdims=True)
    vh = np.sum(v * h, -1, keepdims=True)
    a2 = a * a
    D = a2 / (np.pi * (nh * nh * (a2 - 1) + 1) ** 2)
    G1 = lambda c: 2 * c / (c + np.sqrt(a2 + (1 - a2) * c * c))
    with np.errstate(divide="ignore", invalid="ignore"):
        G = G1(np.maximum(nw, 0)) * G1(nv)
        F = ks + (1 - ks) * (1 - vh) ** 5
        f = kd / np.pi + D * F * G / (4 * nw * nv)
        val = intensity * f * np.maximum(nw, 0) / d2
    return np.where((nv > 0) & (nw > 0), val, 0.0)


def collocated_shading(normals, positions, origin, diffuse, specular, roughness) -> np.ndarray:
    """:func:`pixel_value` at unit intensity with the light at the camera ``origin``, ``(H, W, 3)``.

    With ``w = v = h`` the Fresnel term is ``k_s`` and ``G1(c)/c`` is evaluated directly, so the
    specular term stays finite at grazing angles; the squared distance is floored at 1e-12.
    """
    to_cam = np.asarray(origin, np.float64) - positions
    d2 = np.maximum((to_cam * to_cam).sum(-1), 1e-12)
    v = to_cam / np.sqrt(d2)[..., None]
    c = np.clip((normals * v).sum(-1), 0.0, 1.0)
    a2 = np.clip(roughness, ALPHA_MIN, ALPHA_MAX) ** 2
    t = c * c * (a2 - 1.0) + 1.0
    D = a2 / (np.pi * t * t)
    g1c = 2.0 / (c + np.sqrt(a2 + (1.0 - a2) * c * c))
    spec = D * g1c * g1c * 0.25 * c
    val = diffuse * (c / np.pi)[..., None] + specular * spec[..., None]
    return np.where((c > 0)[..., None], val / d2[..., None], 0.0)
