"""A tiny numpy renderer for test inputs: a sphere at the origin seen from (0, 0, 2) with a 60°
fov, lit by point lights (Lambert + a Phong-like highlight). Independent of mi_svbrdf's renderer,
so key-frame and video tests do not depend on it."""
import numpy as np


def render_sphere(lights, res=48, radius=0.6, ks=0.6, gain=2.0, textured=True):
    """Linear, unclipped images ``(N, res, res, 3)`` and the hit mask ``(res, res)``."""
    t = np.tan(np.radians(30.0))
    u = (np.arange(res) + 0.5) / res
    d = np.stack(np.broadcast_arrays((2 * u - 1)[None, :] * t, (1 - 2 * u)[:, None] * t,
                                     -np.ones((1, 1))), -1)
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    o = np.array([0.0, 0.0, 2.0])
    b = d @ o
    disc = b * b - (o @ o - radius ** 2)
    hit = disc > 0
    p = o + d * (-b - np.sqrt(np.maximum(disc, 0)))[..., None]
    n = p / radius
    if textured:
        alb = np.stack([0.5 + 0.3 * np.sin(8 * p[..., 0]), 0.4 + 0.2 * np.cos(6 * p[..., 1]),
                        0.3 + 0.2 * np.sin(5 * p[..., 0] + 3 * p[..., 1])], -1)
    else:
        alb = np.broadcast_to([0.6, 0.45, 0.3], p.shape)
    out = []
    for light in lights:
        w = light - p
        dist = np.linalg.norm(w, axis=-1)
        w /= dist[..., None]
        cos = np.maximum((n * w).sum(-1), 0.0)
        h = w - d
        h /= np.linalg.norm(h, axis=-1, keepdims=True)
        fall = 4.0 * cos / dist ** 2
        spec = ks * np.maximum((n * h).sum(-1), 0) ** 50 * fall
        img = alb / np.pi * fall[..., None] + spec[..., None]
        out.append(np.where(hit[..., None], img, 0.0))
    return np.asarray(out) * gain, hit
