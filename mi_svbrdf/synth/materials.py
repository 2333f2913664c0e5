"""Procedural SVBRDF materials (numpy, seeded) for synthetic scans and for training the prior.

A material is a planar patch in its local frame C(p):

* ``diffuse`` k_d and ``specular`` k_s: ``(H, W, 3)`` float32 albedos in [0, 1] with
  ``k_d + k_s <= 1`` per channel;
* ``roughness``: ``(H, W)`` float32 GGX alpha in [0.02, 1];
* ``detail_normal`` n_d: ``(H, W, 3)`` float32 unit vectors with ``z > 0``;
* ``height``: ``(H, W)`` float32 height field the normals are derived from.

**Frame convention.** ``x`` points along +column (to the right in the image), ``y`` along -row
(up in the image) and ``z`` out of the surface, towards the viewer. For a height field
``h(row, col)`` measured in units of the patch width (``W`` pixels = 1 unit):
``n_d ∝ (-dh/dx, -dh/dy, 1)`` with ``dh/dx = W * dh/dcol`` and ``dh/dy = -W * dh/drow``. This is
the frame :func:`mi_svbrdf.model.frame.local_frame` builds for a camera-facing plane
(base normal (0,0,1), camera up = +y), so maps drawn in the capture image line up with C(p).

Families (:data:`FAMILIES`) can be mixed by joining two names with ``"+"``: the second is
blended over the first through a soft noise mask (e.g. ``"wood+paint"``).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..model import ALPHA_MAX, ALPHA_MIN

#: Every single material family the generator knows.
FAMILIES: tuple[str, ...] = ("fbm", "voronoi", "tiles", "wood", "fabric", "metal", "paint", "rust")

#: Probability that ``generate_material(family=None)`` mixes two families.
MIX_PROBABILITY = 0.3


@dataclass
class Material:
    """One procedural SVBRDF patch (see the module docstring for the frame convention)."""

    diffuse: np.ndarray
    """(H, W, 3) float32 diffuse albedo k_d in [0, 1]."""
    specular: np.ndarray
    """(H, W, 3) float32 specular albedo k_s in [0, 1], k_d + k_s <= 1 per channel."""
    roughness: np.ndarray
    """(H, W) float32 GGX alpha in [0.02, 1]."""
    detail_normal: np.ndarray
    """(H, W, 3) float32 unit detail normals in C(p), z > 0."""
    height: np.ndarray
    """(H, W) float32 height field (units of the patch width) the normals come from."""
    family: str
    """Family name, or two names joined by '+' for a mixed material."""


# --------------------------------------------------------------------------------------------
# Noise and colour helpers
# --------------------------------------------------------------------------------------------

def _resize(a: np.ndarray, res: int) -> np.ndarray:
    return cv2.resize(a.astype(np.float32), (res, res), interpolation=cv2.INTER_CUBIC)


def fbm(rng: np.random.Generator, res: int, base: float = 4.0, octaves: int = 5,
         gain: float = 0.5, aspect: float = 1.0) -> np.ndarray:
    """Fractal value noise in about [-1, 1]: octaves of bicubically upsampled random grids.

    ``base`` is the number of cells across the patch at the coarsest octave; ``aspect`` > 1
    stretches features along the columns (fewer cells along x).
    """
    out = np.zeros((res, res), np.float32)
    amp, total, f = 1.0, 0.0, base
    for _ in range(octaves):
        gy = int(np.clip(round(f), 2, res))
        gx = int(np.clip(round(f / aspect), 2, res))
        g = rng.standard_normal((gy + 3, gx + 3)).astype(np.float32)
        up = cv2.resize(g, (res * (gx + 3) // gx, res * (gy + 3) // gy), interpolation=cv2.INTER_CUBIC)
        oy, ox = (up.shape[0] - res) // 2, (up.shape[1] - res) // 2
        out += amp * up[oy:oy + res, ox:ox + res]
        total += amp
        amp *= gain
        f *= 2.0
        if f > res:
            break
    return out / (total * 0.9)


def smoothstep(x, lo, hi):
    """Hermite step of ``x`` from 0 at ``lo`` to 1 at ``hi`` (clamped outside)."""
    t = np.clip((x - lo) / max(hi - lo, 1e-6), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def hsv(h, s, v) -> np.ndarray:
    """HSV (each scalar or array, hue in [0, 1)) to RGB, vectorised."""
    h, s, v = np.broadcast_arrays(np.asarray(h, np.float32) % 1.0, np.asarray(s, np.float32),
                                  np.asarray(v, np.float32))
    k = np.stack([(5.0 + h * 6.0) % 6.0, (3.0 + h * 6.0) % 6.0, (1.0 + h * 6.0) % 6.0], -1)
    return (v[..., None] - v[..., None] * s[..., None] * np.clip(np.minimum(k, 4.0 - k), 0, 1)).astype(np.float32)


def _colour(rng, sat=(0.35, 1.0), val=(0.25, 0.95), hue=None) -> np.ndarray:
    """A random, usually saturated colour (3,)."""
    h = rng.random() if hue is None else hue
    return hsv(h, rng.uniform(*sat), rng.uniform(*val))


def _palette(rng, n) -> np.ndarray:
    """``n`` colours around a random hue (analogous or complementary scheme)."""
    h0 = rng.random()
    spread = rng.choice([0.04, 0.1, 0.5])
    hs = h0 + spread * rng.uniform(-1, 1, n)
    return np.stack([hsv(h, rng.uniform(0.3, 1.0), rng.uniform(0.2, 0.95)) for h in hs])


def _lerp(a, b, t):
    a, b, t = np.asarray(a, np.float32), np.asarray(b, np.float32), np.asarray(t, np.float32)
    if t.ndim == 2 and (a.ndim in (1, 3) or b.ndim in (1, 3)):
        t = t[..., None]  # a per-pixel weight over colours
    return a + (b - a) * t


def pixel_grid(res):
    """Pixel-centre coordinates (u along columns, v along rows) in [0, 1)."""
    c = (np.arange(res, dtype=np.float32) + 0.5) / res
    return np.meshgrid(c, c)  # u[row, col] = col, v[row, col] = row


def _rotate(u, v, theta):
    c, s = np.cos(theta), np.sin(theta)
    return c * (u - 0.5) - s * (v - 0.5) + 0.5, s * (u - 0.5) + c * (v - 0.5) + 0.5


# A layer is the family's raw output before validation: diffuse (H,W,3), specular (H,W,3),
# alpha (H,W), height (H,W, arbitrary units; normalised later) and the target mean slope.

def _layer(kd, ks, alpha, height, slope):
    res = height.shape[0]
    kd = np.broadcast_to(np.asarray(kd, np.float32), (res, res, 3)).copy()
    ks = np.broadcast_to(np.asarray(ks, np.float32), (res, res, 3)).copy()
    alpha = np.broadcast_to(np.asarray(alpha, np.float32), (res, res)).copy()
    return dict(kd=kd, ks=ks, alpha=alpha, height=height.astype(np.float32), slope=float(slope))


def metal_specular(rng) -> np.ndarray:
    """(3,) A coloured metal specular albedo: gold, copper, brass, steel, anodised tints."""
    kind = rng.integers(0, 5)
    if kind == 0:    # gold / brass
        c = hsv(rng.uniform(0.09, 0.15), rng.uniform(0.45, 0.8), rng.uniform(0.7, 0.95))
    elif kind == 1:  # copper / bronze
        c = hsv(rng.uniform(0.02, 0.07), rng.uniform(0.45, 0.75), rng.uniform(0.6, 0.9))
    elif kind == 2:  # steel / silver / aluminium
        c = hsv(rng.uniform(0, 1), rng.uniform(0.0, 0.08), rng.uniform(0.5, 0.95))
    else:            # anodised, saturated
        c = hsv(rng.random(), rng.uniform(0.5, 0.95), rng.uniform(0.45, 0.9))
    return c


# --------------------------------------------------------------------------------------------
# Families
# --------------------------------------------------------------------------------------------

def _fam_fbm(rng, res):
    n = fbm(rng, res, base=rng.uniform(2, 10), octaves=6, gain=rng.uniform(0.4, 0.65))
    m = smoothstep(n, rng.uniform(-0.6, 0.1), rng.uniform(0.15, 0.7))
    c1, c2 = _palette(rng, 2)
    kd = _lerp(c1, c2, m)
    ks_lvl = rng.uniform(0.02, 0.3)
    ks = np.full(3, ks_lvl, np.float32) * (0.7 + 0.6 * m[..., None])
    a1, a2 = rng.uniform(0.05, 0.9, 2)
    alpha = a1 + (a2 - a1) * m
    fine = fbm(rng, res, base=rng.uniform(16, 48), octaves=3)
    return _layer(kd, ks, alpha, n + 0.3 * fine, rng.uniform(0.05, 0.4))


def _voronoi_cells(rng, res, n_pts, u, v):
    pts = rng.random((n_pts, 2)).astype(np.float32)
    # Tile the points 3x3 (kept only near the patch) so border cells stay convex; keep the
    # two nearest distances F1 <= F2 with a running minimum (one pass per point, no (N, P) array).
    off = np.array([[dx, dy] for dx in (-1, 0, 1) for dy in (-1, 0, 1)], np.float32)
    allp = (pts[None] + off[:, None]).reshape(-1, 2)
    idx = np.tile(np.arange(n_pts), 9)
    margin = 2.5 / np.sqrt(n_pts)
    keep = ((allp > -margin) & (allp < 1 + margin)).all(1)
    allp, idx = allp[keep], idx[keep]
    f1 = np.full((res, res), np.inf, np.float32)
    f2 = np.full((res, res), np.inf, np.float32)
    cell = np.zeros((res, res), np.int64)
    for (px, py), i in zip(allp, idx):
        d = (u - px) ** 2 + (v - py) ** 2
        closer = d < f1
        f2 = np.where(closer, f1, np.minimum(f2, d))
        f1 = np.where(closer, d, f1)
        cell = np.where(closer, i, cell)
    f1, f2 = np.sqrt(f1), np.sqrt(f2)
    edge = (f2 - f1) * np.sqrt(n_pts)  # ~0 at cell borders
    f1 = f1 * np.sqrt(n_pts)
    return cell, edge, f1


def _fam_voronoi(rng, res):
    u, v = pixel_grid(res)
    n_pts = int(rng.integers(6, 40))
    cell, edge, f1 = _voronoi_cells(rng, res, n_pts, u, v)
    pal = _palette(rng, 3)
    w = rng.dirichlet(np.ones(3), n_pts).astype(np.float32)
    cell_col = w @ pal * rng.uniform(0.7, 1.15, (n_pts, 1)).astype(np.float32)
    kd = cell_col[cell]
    crack_w = rng.uniform(0.04, 0.25)
    crack = 1.0 - smoothstep(edge, 0.0, crack_w)  # 1 in the cracks
    crack_col = _colour(rng, sat=(0.0, 0.4), val=(0.03, 0.25))
    kd = _lerp(kd, crack_col, crack)
    ks_cell = rng.uniform(0.03, 0.3) * rng.uniform(0.6, 1.2, n_pts).astype(np.float32)
    ks = np.repeat(ks_cell[cell][..., None], 3, -1) * (1.0 - 0.8 * crack[..., None])
    a_cell = rng.uniform(0.05, 0.6) * rng.uniform(0.6, 1.5, n_pts).astype(np.float32)
    alpha = _lerp(a_cell[cell], rng.uniform(0.6, 1.0), crack)
    dome = rng.uniform(0.0, 1.0)
    height = (rng.uniform(-0.3, 0.3, n_pts).astype(np.float32)[cell] - 0.8 * crack
              - dome * 0.4 * f1 + 0.1 * fbm(rng, res, base=24, octaves=2))
    return _layer(kd, ks, alpha, height, rng.uniform(0.08, 0.45))


def _fam_tiles(rng, res):
    u, v = pixel_grid(res)
    rows = int(rng.integers(2, 9))
    bricks = rng.random() < 0.6
    cols = max(1, int(round(rows / rng.uniform(1.5, 3.0)))) if bricks else rows
    y = v * rows
    r = np.floor(y)
    x = u * cols + (0.5 * (r % 2) if bricks else 0.0)
    c = np.floor(x)
    fx, fy = x - c, y - r
    gw = rng.uniform(0.03, 0.12)
    # distance to the nearest tile border, in patch units
    dist = np.minimum(np.minimum(fx, 1 - fx) / cols, np.minimum(fy, 1 - fy) / rows)  # patch units
    gwp = gw / rows  # grout half-width in patch units
    tile = smoothstep(dist, gwp * 0.5, gwp * 1.2)  # 0 in grout, 1 inside a tile
    tid = ((r.astype(np.int64) * 7919 + (c.astype(np.int64) % (cols + 1)) * 104729) % 9973)
    jit = np.random.default_rng(int(rng.integers(1 << 31))).random((9973, 4)).astype(np.float32)[tid]
    base = _palette(rng, 2)
    kd_tile = _lerp(base[0], base[1], jit[..., 0] * rng.uniform(0.2, 1.0))
    kd_tile = kd_tile * (0.8 + 0.35 * jit[..., 1:2]) * (1 + 0.15 * fbm(rng, res, base=20, octaves=3))[..., None]
    grout = _colour(rng, sat=(0.0, 0.25), val=(0.05, 0.3))
    kd = _lerp(grout, kd_tile, tile)
    glaze = rng.random() < 0.5
    ks_t = rng.uniform(0.1, 0.35) if glaze else rng.uniform(0.02, 0.1)
    ks = np.full(3, ks_t, np.float32) * (0.15 + 0.85 * tile[..., None])
    a_t = rng.uniform(0.03, 0.15) if glaze else rng.uniform(0.3, 0.8)
    alpha = _lerp(rng.uniform(0.7, 1.0), a_t * (0.8 + 0.4 * jit[..., 2]), tile)
    height = 0.7 * tile + 0.1 * (jit[..., 3] - 0.5) + 0.06 * fbm(rng, res, base=30, octaves=3) \
        * (1.0 if glaze else 2.5)
    return _layer(kd, ks, alpha, height, rng.uniform(0.08, 0.35))


def _fam_wood(rng, res):
    u, v = pixel_grid(res)
    u, v = _rotate(u, v, rng.choice([0.0, np.pi / 2]) + rng.normal(0, 0.1))
    warp = fbm(rng, res, base=3, octaves=4, aspect=4.0)
    cx, cy = rng.uniform(-1.5, 1.5), rng.uniform(-3, 3)
    # Rings around a far-away axis along u: distance in v mostly, with slow u dependence.
    d = np.sqrt((v - cy) ** 2 + 0.02 * (u - cx) ** 2) + 0.04 * warp
    freq = rng.uniform(6, 25)
    ring = 0.5 + 0.5 * np.sin(2 * np.pi * freq * d)
    ring = ring ** rng.uniform(1.0, 4.0)
    grain = fbm(rng, res, base=40, octaves=3, aspect=12.0)
    hue = rng.uniform(0.03, 0.11) if rng.random() < 0.75 else rng.random()
    early = hsv(hue, rng.uniform(0.4, 0.8), rng.uniform(0.45, 0.85))
    late = hsv(hue + rng.normal(0, 0.015), rng.uniform(0.6, 0.95), rng.uniform(0.12, 0.45))
    kd = _lerp(early, late, np.clip(ring + 0.15 * grain, 0, 1))
    coated = rng.random() < 0.5
    ks = np.full(3, rng.uniform(0.06, 0.2) if coated else rng.uniform(0.02, 0.06), np.float32)
    alpha = (rng.uniform(0.03, 0.12) if coated else rng.uniform(0.35, 0.8)) * (1 + 0.3 * ring)
    height = -0.3 * ring + 0.4 * grain
    return _layer(kd, ks, alpha, height, rng.uniform(0.02, 0.15) if coated else rng.uniform(0.05, 0.25))


def _fam_fabric(rng, res):
    u, v = pixel_grid(res)
    n = int(rng.integers(6, 40))
    x, y = u * n, v * n
    cx, cy = np.floor(x), np.floor(y)
    fx, fy = x - cx, y - cy
    twill = int(rng.integers(1, 3))
    over = ((cx + twill * cy) % (2 * twill) < twill)  # warp thread on top
    prof_warp = np.sin(np.pi * fx) ** 0.6      # across a vertical (warp) thread
    prof_weft = np.sin(np.pi * fy) ** 0.6
    along_warp = np.sin(np.pi * fy)           # bulge along the visible float
    along_weft = np.sin(np.pi * fx)
    h_warp = prof_warp * (0.6 + 0.4 * along_warp)
    h_weft = prof_weft * (0.6 + 0.4 * along_weft)
    height = np.where(over, h_warp + 0.3, h_weft + 0.3)
    fib = fbm(rng, res, base=n * 3, octaves=2)
    c_warp, c_weft = _palette(rng, 2) if rng.random() < 0.6 else np.repeat(_colour(rng)[None], 2, 0)
    kd = np.where(over[..., None], c_warp, c_weft) * (0.75 + 0.3 * height[..., None] / 1.3)[..., :] \
        * (1 + 0.12 * fib[..., None])
    sheen = rng.uniform(0.02, 0.12)
    ks = np.full(3, sheen, np.float32) * (0.5 + 0.5 * (height / 1.3))[..., None]
    alpha = rng.uniform(0.45, 1.0) * (1.0 - 0.2 * height / 1.3)
    return _layer(kd, ks, alpha, height + 0.2 * fib, rng.uniform(0.15, 0.5))


def _fam_metal(rng, res):
    u, v = pixel_grid(res)
    ks_col = metal_specular(rng)
    brushed = fbm(rng, res, base=rng.uniform(30, 90), octaves=3, aspect=rng.uniform(20, 80))
    if rng.random() < 0.5:
        brushed = brushed.T.copy()
    # Random straight scratches.
    scratch = np.zeros((res, res), np.float32)
    n_s = int(rng.integers(0, 25))
    if n_s:
        th = rng.uniform(0, np.pi, n_s)
        off = rng.uniform(-0.5, 0.5, n_s)
        wid = rng.uniform(0.5, 1.5, n_s) / res
        d = np.abs((u[..., None] - 0.5) * np.sin(th) - (v[..., None] - 0.5) * np.cos(th) - off)
        scratch = np.clip(1 - d / wid, 0, 1).max(-1).astype(np.float32)
    blotch = fbm(rng, res, base=rng.uniform(2, 6), octaves=4)
    ks = ks_col * (0.85 + 0.1 * blotch[..., None] - 0.3 * scratch[..., None])
    kd = _colour(rng, val=(0.0, 0.05)) * np.ones((1, 1, 1), np.float32)
    a0 = rng.uniform(0.04, 0.4)
    alpha = a0 * (1 + 0.25 * brushed + 0.3 * blotch) + 0.25 * scratch
    height = 0.3 * brushed - 1.0 * scratch + 0.1 * blotch
    return _layer(kd, ks, alpha, height, rng.uniform(0.02, 0.12))


def _fam_paint(rng, res):
    base = _fam_fbm(rng, res) if rng.random() < 0.5 else _fam_metal(rng, res)
    u, v = pixel_grid(res)
    n_spots = int(rng.integers(3, 30))
    mask = np.zeros((res, res), np.float32)
    colidx = np.zeros((res, res), np.int64)
    pal = np.stack([_colour(rng, sat=(0.6, 1.0), val=(0.4, 1.0)) for _ in range(4)])
    warp = 0.05 * fbm(rng, res, base=6, octaves=3)
    for i in range(n_spots):
        cx, cy = rng.random(2)
        rx, ry = rng.uniform(0.03, 0.18, 2)
        if rng.random() < 0.6:
            d = np.sqrt(((u - cx) / rx) ** 2 + ((v - cy) / ry) ** 2) + warp / rx
        else:
            d = np.maximum(np.abs(u - cx) / rx, np.abs(v - cy) / ry) + warp / rx
        m = smoothstep(1.0 - d, 0.0, 0.08)
        colidx = np.where(m > 0.5, i % 4, colidx)
        mask = np.maximum(mask, m)
    gloss = rng.random() < 0.5
    kd_p = pal[colidx]
    ks_p = rng.uniform(0.05, 0.2) if gloss else rng.uniform(0.02, 0.06)
    a_p = rng.uniform(0.03, 0.12) if gloss else rng.uniform(0.4, 0.9)
    m3 = mask[..., None]
    kd = base["kd"] * (1 - m3) + kd_p * m3
    ks = base["ks"] * (1 - m3) + ks_p * m3
    alpha = base["alpha"] * (1 - mask) + a_p * mask
    hb = base["height"] / (np.abs(base["height"]).max() + 1e-6)
    height = hb * (1 - 0.8 * mask) + 0.5 * mask
    return _layer(kd, ks, alpha, height, 0.5 * (base["slope"] + rng.uniform(0.05, 0.3)))


def _fam_rust(rng, res):
    metal = _fam_metal(rng, res)
    n = fbm(rng, res, base=rng.uniform(3, 10), octaves=6)
    t = rng.uniform(-0.4, 0.4)
    m = smoothstep(n, t, t + rng.uniform(0.05, 0.3))
    patina = rng.random() < 0.35
    if patina:  # verdigris
        c1 = hsv(rng.uniform(0.38, 0.5), rng.uniform(0.3, 0.7), rng.uniform(0.35, 0.75))
        c2 = hsv(rng.uniform(0.45, 0.55), rng.uniform(0.2, 0.6), rng.uniform(0.2, 0.55))
    else:       # iron oxide
        c1 = hsv(rng.uniform(0.02, 0.08), rng.uniform(0.6, 0.95), rng.uniform(0.3, 0.7))
        c2 = hsv(rng.uniform(0.0, 0.06), rng.uniform(0.5, 0.9), rng.uniform(0.1, 0.35))
    fine = fbm(rng, res, base=rng.uniform(20, 50), octaves=3)
    kd_r = _lerp(c1, c2, smoothstep(fine, -0.5, 0.5))
    m3 = m[..., None]
    kd = metal["kd"] * (1 - m3) + kd_r * m3
    ks = metal["ks"] * (1 - m3) + 0.03 * m3
    alpha = metal["alpha"] * (1 - m) + rng.uniform(0.6, 1.0) * m
    height = metal["height"] * 0.3 + m * (0.6 + 0.5 * fine)
    return _layer(kd, ks, alpha, height, rng.uniform(0.1, 0.4))


_FAMILY_FN = {
    "fbm": _fam_fbm, "voronoi": _fam_voronoi, "tiles": _fam_tiles, "wood": _fam_wood,
    "fabric": _fam_fabric, "metal": _fam_metal, "paint": _fam_paint, "rust": _fam_rust,
}


# --------------------------------------------------------------------------------------------
# Assembly
# --------------------------------------------------------------------------------------------

def height_to_normal(height: np.ndarray) -> np.ndarray:
    """Unit normals ``(H, W, 3)`` of a height field in units of the patch width (see module doc)."""
    res = height.shape[1]
    dh_drow, dh_dcol = np.gradient(height.astype(np.float32))
    dx, dy = dh_dcol * res, -dh_drow * res
    n = np.stack([-dx, -dy, np.ones_like(dx)], -1)
    return (n / np.linalg.norm(n, axis=-1, keepdims=True)).astype(np.float32)


def finish_layer(kd, ks, alpha, height, slope: float, family: str) -> Material:
    """Turn raw maps into a valid :class:`Material`.

    Args:
        kd, ks: ``(H, W, 3)`` albedos (any range; clipped to [0, 1], then k_d to ``1 - k_s``).
        alpha: ``(H, W)`` GGX alpha (clipped to [ALPHA_MIN, ALPHA_MAX]).
        height: ``(H, W)`` height field in arbitrary units: it is made zero-mean and scaled so
            its mean slope is ``slope``; normals steeper than ~63 degrees are flattened to that.
        slope: target mean slope |grad h| (height units of the patch width).
        family: the label stored in :attr:`Material.family`.
    """
    h = np.asarray(height, np.float32)
    res = h.shape[1]
    h = h - h.mean()
    g_row, g_col = np.gradient(h)
    mean_slope = np.sqrt(g_row ** 2 + g_col ** 2).mean() * res
    h = h * (float(slope) / max(mean_slope, 1e-8))
    n = height_to_normal(h)
    cap = np.cos(np.deg2rad(63.0))
    if (n[..., 2] < cap).any():
        xy = n[..., :2]
        lim = np.sqrt(1 - cap ** 2) / cap
        s = np.linalg.norm(xy / n[..., 2:3], axis=-1, keepdims=True)
        xy_s = (xy / n[..., 2:3]) * np.minimum(1.0, lim / np.maximum(s, 1e-8))
        n = np.concatenate([xy_s, np.ones_like(xy_s[..., :1])], -1)
        n = n / np.linalg.norm(n, axis=-1, keepdims=True)
    ks = np.clip(ks, 0.0, 1.0)
    kd = np.minimum(np.clip(kd, 0.0, 1.0), 1.0 - ks)
    alpha = np.clip(alpha, ALPHA_MIN, ALPHA_MAX)
    return Material(kd.astype(np.float32), ks.astype(np.float32), alpha.astype(np.float32),
                    n.astype(np.float32), h.astype(np.float32), family)


def check_family(family: str | None, flag: str = "family") -> None:
    """Raise ``ValueError`` naming ``flag`` unless ``family`` is None, a family or two joined by
    ``+`` (cheap: call it before any work)."""
    if family is None:
        return
    try:
        _check_family(str(family))
    except ValueError as e:
        raise ValueError(f"{flag} {family!r}: {e}") from None


def _check_family(family: str) -> list[str]:
    parts = family.split("+")
    for p in parts:
        if p not in _FAMILY_FN:
            raise ValueError(f"unknown material family {p!r} in {family!r} (have: {', '.join(FAMILIES)})")
    if len(parts) > 2:
        raise ValueError(f"material family {family!r}: at most two families can be mixed")
    return parts


def random_family(rng: np.random.Generator, families: tuple[str, ...] = FAMILIES) -> str:
    """Draw a family name from ``families`` (a mix of two with probability MIX_PROBABILITY)."""
    fams = list(families)
    if not fams:
        raise ValueError("random_family: 'families' is empty")
    if len(fams) > 1 and rng.random() < MIX_PROBABILITY:
        a, b = rng.choice(len(fams), 2, replace=False)
        return f"{fams[a]}+{fams[b]}"
    return fams[int(rng.integers(len(fams)))]


def generate_material(seed: int, res: int = 256, family: str | None = None,
                      families: tuple[str, ...] = FAMILIES) -> Material:
    """Generate one material, deterministically for ``(seed, res, family)``.

    Args:
        seed: any non-negative integer.
        res: side length in pixels (>= 8).
        family: a name from :data:`FAMILIES`, two joined by ``"+"``, or ``None`` to draw one
            (from ``families``) with the seed.
        families: the pool ``family=None`` draws from (the leave-one-out training uses it).
    """
    if res < 8:
        raise ValueError(f"generate_material: res must be >= 8, got {res}")
    rng = np.random.default_rng([int(seed), 0x5EB5DF])
    if family is None:
        family = random_family(rng, tuple(families))
    parts = _check_family(family)
    layer = _FAMILY_FN[parts[0]](rng, res)
    if len(parts) == 2:
        top = _FAMILY_FN[parts[1]](rng, res)
        n = fbm(rng, res, base=rng.uniform(2, 6), octaves=5)
        t = rng.uniform(-0.3, 0.3)
        m = smoothstep(n, t, t + rng.uniform(0.03, 0.25))
        h1 = layer["height"] / (layer["height"].std() + 1e-6)
        h2 = top["height"] / (top["height"].std() + 1e-6)
        layer = dict(kd=_lerp(layer["kd"], top["kd"], m), ks=_lerp(layer["ks"], top["ks"], m),
                     alpha=layer["alpha"] + (top["alpha"] - layer["alpha"]) * m,
                     height=h1 + (h2 - h1) * m + 0.5 * m,
                     slope=0.5 * (layer["slope"] + top["slope"]))
    return finish_layer(layer["kd"], layer["ks"], layer["alpha"], layer["height"], layer["slope"],
                        family)


# --------------------------------------------------------------------------------------------
# Contact sheet and map folders
# --------------------------------------------------------------------------------------------

def flash_preview(m: Material, light_height: float = 1.2, intensity: float = 2.0) -> np.ndarray:
    """Render ``m`` (a 1x1 patch at z = 0) under a collocated point light, in numpy (linear RGB).

    Camera and light sit above the patch centre at ``light_height`` (orthographic-ish view,
    per-pixel light and view direction), with the GGX/Smith/Schlick model of
    :mod:`mi_svbrdf.model.ggx`.
    """
    res = m.roughness.shape[0]
    u, v = pixel_grid(res)
    p = np.stack([u - 0.5, 0.5 - v, np.zeros_like(u)], -1)
    l = np.array([0.0, 0.0, light_height], np.float32) - p
    d2 = (l ** 2).sum(-1, keepdims=True)
    w = l / np.sqrt(d2)
    n = m.detail_normal
    cos = np.clip((n * w).sum(-1, keepdims=True), 0, 1)
    a2 = (m.roughness ** 2)[..., None]
    t = cos ** 2 * (a2 - 1) + 1
    D = a2 / (np.pi * t * t)
    G1 = 2 * cos / (cos + np.sqrt(a2 + (1 - a2) * cos ** 2) + 1e-8)
    F = m.specular  # cos(v, h) = 1 for a collocated light
    spec = D * G1 * G1 * F / (4 * cos ** 2 + 1e-8)
    return ((m.diffuse / np.pi + spec) * cos * intensity / d2).astype(np.float32)


def material_sheet(materials, path, labels=None, tile: int = 128, command: str = "") -> Path:
    """Write a contact sheet PNG: one row per material with k_d, k_s, alpha, n_d and a flash preview.

    Args:
        materials: a sequence of :class:`Material`.
        path: output PNG path (written atomically).
        labels: optional strings drawn on each row (default: the family names).
        tile: side length in pixels of each panel.
        command: the command named in the image mark (:func:`mi_svbrdf.io.exr.mark_text`).
    """
    from mi_svbrdf.io.exr import linear_to_srgb, write_png
    materials = list(materials)
    if not materials:
        raise ValueError("material_sheet: no materials given")
    labels = [m.family for m in materials] if labels is None else list(labels)
    if len(labels) != len(materials):
        raise ValueError(f"material_sheet: {len(labels)} labels for {len(materials)} materials")
    rows = []
    for m, lab in zip(materials, labels):
        panels = [linear_to_srgb(m.diffuse), linear_to_srgb(m.specular),
                  np.repeat(m.roughness[..., None], 3, -1), m.detail_normal * 0.5 + 0.5,
                  linear_to_srgb(np.clip(flash_preview(m), 0, 1))]
        panels = [cv2.resize(np.ascontiguousarray(p, np.float32), (tile, tile),
                             interpolation=cv2.INTER_AREA) for p in panels]
        row = np.concatenate(panels, 1)
        row = np.clip(row, 0, 1)
        img8 = (row * 255).astype(np.uint8).copy()
        cv2.putText(img8, str(lab), (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 2)
        cv2.putText(img8, str(lab), (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
        rows.append(img8.astype(np.float32) / 255.0)
    # Two columns of rows when there are many materials.
    if len(rows) > 8:
        half = (len(rows) + 1) // 2
        left, right = rows[:half], rows[half:]
        right += [np.zeros_like(rows[0])] * (half - len(right))
        sheet = np.concatenate([np.concatenate(left, 0), np.ones((half * tile, 8, 3), np.float32),
                                np.concatenate(right, 0)], 1)
    else:
        sheet = np.concatenate(rows, 0)
    return write_png(path, sheet, srgb=False, command=command)


def write_material_maps(m: Material, folder) -> Path:
    """Write ``diffuse.exr``, ``specular.exr``, ``roughness.exr`` (3 channels) and
    ``detail_normal.exr`` into ``folder`` (created)."""
    from mi_svbrdf.io.exr import write_exr
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    write_exr(folder / "diffuse.exr", m.diffuse)
    write_exr(folder / "specular.exr", m.specular)
    write_exr(folder / "roughness.exr", np.repeat(m.roughness[..., None], 3, -1))
    write_exr(folder / "detail_normal.exr", m.detail_normal)
    return folder
