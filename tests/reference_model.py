"""Plain-numpy float64 reference of the image-formation model (independent of mi_svbrdf.model)."""
import numpy as np


def normalize(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def frame(nb):
    z = normalize(np.asarray(nb, dtype=np.float64))
    e = np.zeros_like(z)
    e[..., 0] = 1.0
    par = np.abs(np.abs(z[..., 0]) - 1.0) < 1e-12
    e[par] = [0.0, 1.0, 0.0]
    x = normalize(e - np.sum(e * z, -1, keepdims=True) * z)
    y = np.cross(z, x)
    return x, y, z


def compose(nb, nd):
    x, y, z = frame(nb)
    nd = np.asarray(nd, dtype=np.float64)
    return nd[..., :1] * x + nd[..., 1:2] * y + nd[..., 2:3] * z


def pixel_value(p, cam, light, n, kd, ks, rough, intensity):
    """I f max(n.w, 0) / d^2 with the GGX model, 0 where n.v <= 0 (float64, (..., 3))."""
    a = np.clip(np.asarray(rough, dtype=np.float64), 0.02, 1.0)[..., None]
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
