"""Compositional procedural SVBRDF materials (numpy, seeded): the prior's training distribution.

Where :mod:`mi_svbrdf.synth.materials` draws one of eight fixed families, this module *composes*
a material from parts, so that the training set covers combinations no family holds:

1. a **base** material: dielectric (about 80 %: grey k_s log-uniform in 0.02–0.08) or metal
   (coloured k_s from :func:`~mi_svbrdf.synth.materials.metal_specular`, k_d near 0), with a
   log-uniform GGX alpha over about 0.03–0.9;
2. one or two **patterns** from ``tiles``, ``wood``, ``stone``, ``weave``, ``print``, ``noise``
   (the second at another scale), each giving a colour map, a pattern signal and a height
   field; a fine micro-relief of the base is always added, so heights vary at several scales;
3. the **coupling** of alpha and k_s to the pattern: they *follow* the pattern signal (and hence
   k_d), *oppose* it, or vary *independently* through their own noise, a third of the time each;
4. optional **wear**: scratches, dirt in the cavities and low-frequency blotches, edge wear on
   the convex parts of the relief, rust patches;
5. optional **decals** and painted regions (spots, labels, stripes, a painted half);
6. optional **blend** of two such materials through a mask (organic, straight split, patchwork
   or the first material's grooves).

The names in :data:`COMPONENTS` can be left out (``exclude``) or forced in (``require``), which is
how the leave-one-component-out training and evaluation sets are built. The label stored in
:attr:`~mi_svbrdf.synth.materials.Material.family` is ``"composed:"`` followed by the components
used, e.g. ``"composed:stone+noise+wear"``. Maps follow the frame convention of
:mod:`mi_svbrdf.synth.materials`.

:func:`generate_training_material` mixes composed materials with the old families, and
:class:`MapSampler`, :func:`distribution_stats` and :func:`write_histograms` describe a drawn set
(for the model card).
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from mi_svbrdf.imaging import LUMINANCE
from mi_svbrdf.synth.materials import (Material, fbm, finish_layer, generate_material, hsv,
                                        metal_specular, pixel_grid, smoothstep)

#: Components that ``exclude`` / ``require`` accept (the first six are patterns).
COMPONENTS: tuple[str, ...] = ("tiles", "wood", "stone", "weave", "print", "noise", "wear", "decals", "blend")

#: The pattern components (every composed material has at least one).
PATTERNS: tuple[str, ...] = COMPONENTS[:6]

#: Probability that a base material is a metal.
METAL_PROBABILITY = 0.25
#: Probabilities of a second pattern, of wear, of decals and of a blend of two materials.
SECOND_PATTERN_PROBABILITY = 0.45
WEAR_PROBABILITY = 0.5
DECALS_PROBABILITY = 0.3
BLEND_PROBABILITY = 0.25

_DIELECTRIC_KS = (0.02, 0.08)
_ALPHA_RANGE = (0.03, 0.9)


# --------------------------------------------------------------------------------------------
# Small helpers
# --------------------------------------------------------------------------------------------

def _loguniform(rng, lo, hi, size=None):
    return np.exp(rng.uniform(np.log(lo), np.log(hi), size))


def _unit(x):
    """Map an array to [0, 1] by its own 1st and 99th percentiles."""
    lo, hi = np.percentile(x, [1, 99])
    return np.clip((x - lo) / max(hi - lo, 1e-6), 0.0, 1.0).astype(np.float32)


def _std1(h):
    h = h - h.mean()
    return (h / (h.std() + 1e-6)).astype(np.float32)


def _mix(a, b, t):
    t = np.asarray(t, np.float32)
    if t.ndim == 2 and (np.ndim(a) == 3 or np.ndim(b) == 3 or np.ndim(a) == 1 or np.ndim(b) == 1):
        t = t[..., None]
    return (np.asarray(a, np.float32) * (1 - t) + np.asarray(b, np.float32) * t).astype(np.float32)


def _rotated_grid(rng, res, angles):
    u, v = pixel_grid(res)
    th = float(rng.choice(angles)) + rng.normal(0, 0.03)
    c, s = np.cos(th), np.sin(th)
    return c * (u - 0.5) - s * (v - 0.5) + 0.5, s * (u - 0.5) + c * (v - 0.5) + 0.5


def _hash01(ids, rng, n=4):
    """Per-integer-id random numbers in [0, 1), ``(..., n)`` (ids may be negative)."""
    table = rng.random((4093, n)).astype(np.float32)
    return table[np.asarray(ids, np.int64) % 4093]


def _dielectric_colour(rng):
    """A k_d colour with real-surface statistics: mostly muted, sometimes saturated."""
    if rng.random() < 0.6:
        return hsv(rng.random(), rng.uniform(0.05, 0.5), rng.uniform(0.15, 0.85))
    return hsv(rng.random(), rng.uniform(0.5, 0.95), rng.uniform(0.2, 0.8))


def _palette(rng, n):
    """``n`` k_d colours around one hue (analogous, or with a complementary accent)."""
    h0 = rng.random()
    spread = float(rng.choice([0.03, 0.08, 0.5]))
    sat0 = rng.uniform(0.05, 0.9)
    out = [hsv(h0 + spread * rng.uniform(-1, 1), np.clip(sat0 + rng.normal(0, 0.15), 0, 1),
               rng.uniform(0.12, 0.9)) for _ in range(n)]
    return np.stack(out).astype(np.float32)


def _worley(rng, res, cells, jitter=0.9):
    """Cellular noise on a jittered grid of ``cells`` x ``cells`` points (periodic).

    Returns the cell id (H, W) int64, the border distance F2 - F1 and F1, both in cell units.
    """
    u, v = pixel_grid(res)
    x, y = u * cells, v * cells
    ix, iy = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
    jit = 0.5 + jitter * (rng.random((cells, cells, 2)).astype(np.float32) - 0.5)
    f1 = np.full((res, res), np.inf, np.float32)
    f2 = np.full((res, res), np.inf, np.float32)
    cid = np.zeros((res, res), np.int64)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            cx, cy = ix + dx, iy + dy
            j = jit[cy % cells, cx % cells]
            d = (x - cx - j[..., 0]) ** 2 + (y - cy - j[..., 1]) ** 2
            closer = d < f1
            f2 = np.where(closer, f1, np.minimum(f2, d))
            f1 = np.where(closer, d, f1)
            cid = np.where(closer, (cy % cells) * cells + (cx % cells), cid)
    f1, f2 = np.sqrt(f1), np.sqrt(f2)
    return cid, (f2 - f1).astype(np.float32), f1.astype(np.float32)


# --------------------------------------------------------------------------------------------
# Patterns: each returns kd (H,W,3), a pattern signal t in [0,1] (H,W) and a height (H,W, std 1)
# --------------------------------------------------------------------------------------------

def _pat_tiles(rng, res):
    u, v = _rotated_grid(rng, res, [0.0, np.pi / 2])
    rows = int(rng.integers(2, 12))
    kind = rng.choice(["grid", "brick", "brick", "plank"])
    cols = rows if kind == "grid" else max(1, int(round(rows / rng.uniform(1.6, 4.0 if kind == "brick" else 8.0))))
    y = v * rows
    r = np.floor(y)
    if kind == "brick":
        shift = 0.5 * (r % 2)
    elif kind == "plank":   # planks: a random offset per row
        shift = _hash01(r.astype(np.int64), rng, 1)[..., 0]
    else:
        shift = 0.0
    x = u * cols + shift
    c = np.floor(x)
    fx, fy = x - c, y - r
    dist = np.minimum(np.minimum(fx, 1 - fx) / cols, np.minimum(fy, 1 - fy) / rows)
    gw = rng.uniform(0.02, 0.1) / rows
    bevel = rng.uniform(1.2, 4.0)
    tile = smoothstep(dist, gw * 0.5, gw * bevel)             # 0 in the grout, 1 on a tile
    tid = r.astype(np.int64) * 7919 + c.astype(np.int64) * 104729
    jit = _hash01(tid, rng, 4)
    pal = _palette(rng, 2)
    var = rng.uniform(0.0, 1.0)
    kd_t = _mix(pal[0], pal[1], jit[..., 0] * var) * (0.8 + 0.35 * jit[..., 1:2])
    kd_t = kd_t * (1 + 0.12 * fbm(rng, res, base=rng.uniform(10, 30), octaves=3))[..., None]
    grout = hsv(rng.random(), rng.uniform(0, 0.25), rng.uniform(0.05, 0.6))
    kd = _mix(grout, kd_t, tile)
    t = tile * (0.75 + 0.25 * jit[..., 2])
    height = 1.0 * tile + 0.15 * (jit[..., 3] - 0.5) * tile \
        + 0.05 * fbm(rng, res, base=rng.uniform(15, 40), octaves=3)
    return kd, t.astype(np.float32), _std1(height)


def _pat_wood(rng, res):
    u, v = _rotated_grid(rng, res, [0.0, np.pi / 2])
    warp = fbm(rng, res, base=3, octaves=4, aspect=4.0)
    cy = rng.uniform(-3, 3)
    d = np.sqrt((v - cy) ** 2 + 0.02 * (u - rng.uniform(-1.5, 1.5)) ** 2) + rng.uniform(0.02, 0.08) * warp
    ring = (0.5 + 0.5 * np.sin(2 * np.pi * rng.uniform(5, 30) * d)) ** rng.uniform(1.0, 4.0)
    grain = fbm(rng, res, base=rng.uniform(25, 60), octaves=3, aspect=rng.uniform(6, 16))
    planks = int(rng.integers(0, 7))
    seam = np.zeros_like(u)
    if planks:
        fv = (v * planks) % 1.0
        seam = 1.0 - smoothstep(np.minimum(fv, 1 - fv) / planks, 0.002, 0.006 + 0.01 * rng.random())
        pid = np.floor(v * planks).astype(np.int64)
        ring = np.clip(ring + 0.3 * (_hash01(pid, rng, 1)[..., 0] - 0.5), 0, 1)
    hue = rng.uniform(0.03, 0.12) if rng.random() < 0.8 else rng.random()
    early = hsv(hue, rng.uniform(0.3, 0.8), rng.uniform(0.4, 0.85))
    late = hsv(hue + rng.normal(0, 0.015), rng.uniform(0.5, 0.95), rng.uniform(0.1, 0.45))
    t = np.clip(ring + 0.15 * grain, 0, 1)
    kd = _mix(early, late, t) * (1 - 0.7 * seam[..., None])
    height = -0.3 * ring + 0.4 * grain - 1.5 * seam
    return kd, (t * (1 - seam)).astype(np.float32), _std1(height)


def _pat_stone(rng, res):
    kind = rng.choice(["cobble", "flagstone", "marble", "granite"])
    pal = _palette(rng, 3)
    if kind in ("cobble", "flagstone"):
        cells = int(rng.integers(3, 14))
        cid, edge, f1 = _worley(rng, res, cells, jitter=rng.uniform(0.6, 1.0))
        jit = _hash01(cid, rng, 4)
        w = jit[..., :3] / jit[..., :3].sum(-1, keepdims=True)
        kd_c = np.einsum("hwk,kc->hwc", w, pal) * (0.75 + 0.4 * jit[..., 3:4])
        crack = 1.0 - smoothstep(edge, 0.0, rng.uniform(0.05, 0.25))   # 1 in the joints
        mortar = hsv(rng.random(), rng.uniform(0, 0.3), rng.uniform(0.05, 0.5))
        speck = fbm(rng, res, base=rng.uniform(30, 80), octaves=2)
        kd = _mix(kd_c * (1 + 0.15 * speck)[..., None], mortar, crack)
        dome = rng.uniform(0.2, 1.0) if kind == "cobble" else rng.uniform(0.0, 0.2)
        height = -1.0 * crack - dome * f1 + 0.2 * (jit[..., 0] - 0.5) + 0.15 * speck
        t = (1 - crack) * (0.6 + 0.4 * jit[..., 1])
    elif kind == "marble":
        u, v = _rotated_grid(rng, res, [0.0, np.pi / 4, np.pi / 2, 3 * np.pi / 4])
        warp = fbm(rng, res, base=rng.uniform(2, 5), octaves=6, gain=0.6)
        vein = np.abs(np.sin(2 * np.pi * (rng.uniform(1, 5) * u + rng.uniform(0.5, 2.0) * warp)))
        t = 1.0 - vein ** rng.uniform(0.15, 0.5)                        # 1 on the veins
        kd = _mix(pal[0] * 0.4 + 0.55, pal[1] * rng.uniform(0.2, 0.8), t)
        height = -0.5 * t + 0.3 * fbm(rng, res, base=40, octaves=2)
    else:  # granite: speckles of three minerals
        n1 = fbm(rng, res, base=rng.uniform(40, 90), octaves=2)
        n2 = fbm(rng, res, base=rng.uniform(40, 90), octaves=2)
        a = smoothstep(n1, 0.1, 0.3)
        b = smoothstep(n2, 0.2, 0.4)
        kd = _mix(_mix(pal[0], pal[1], a), pal[2], b)
        t = np.clip(0.5 * a + 0.5 * b, 0, 1)
        height = 0.4 * n1 + 0.4 * n2 + 0.5 * fbm(rng, res, base=4, octaves=3)
    return kd.astype(np.float32), np.asarray(t, np.float32), _std1(height)


def _pat_weave(rng, res):
    u, v = _rotated_grid(rng, res, [0.0, 0.0, np.pi / 4, np.pi / 2])
    n = int(rng.integers(6, max(8, res // 5)))
    x, y = u * n, v * n
    cx, cy = np.floor(x), np.floor(y)
    fx, fy = x - cx, y - cy
    kind = rng.choice(["plain", "twill", "basket", "satin"])
    if kind == "plain":
        over = (cx + cy) % 2 < 1
    elif kind == "twill":
        k = int(rng.integers(2, 4))
        over = (cx + cy) % (2 * k) < k
    elif kind == "basket":
        over = (np.floor(cx / 2) + np.floor(cy / 2)) % 2 < 1
    else:
        over = (cx * 2 + cy) % 5 > 0
    gap = rng.uniform(0.0, 0.25)
    prof_warp = np.clip(np.sin(np.pi * fx) * (1 + gap) - gap, 0, 1) ** 0.6
    prof_weft = np.clip(np.sin(np.pi * fy) * (1 + gap) - gap, 0, 1) ** 0.6
    h_warp = prof_warp * (0.6 + 0.4 * np.sin(np.pi * fy))
    h_weft = prof_weft * (0.6 + 0.4 * np.sin(np.pi * fx))
    height = np.where(over, h_warp, h_weft)
    fib = fbm(rng, res, base=min(res, n * 3), octaves=2)
    if rng.random() < 0.5:
        c_warp, c_weft = _palette(rng, 2)
    else:
        c_warp = c_weft = _dielectric_colour(rng)
    kd = np.where(over[..., None], c_warp, c_weft) * (0.7 + 0.35 * height[..., None]) \
        * (1 + 0.12 * fib[..., None])
    t = np.where(over, 0.7, 0.3) * (0.6 + 0.4 * height)
    return kd.astype(np.float32), t.astype(np.float32), _std1(height + 0.15 * fib)


def _pat_print(rng, res):
    u, v = _rotated_grid(rng, res, [0.0, np.pi / 4, np.pi / 2, np.pi / 6])
    f = rng.uniform(3, 20)
    kind = rng.choice(["stripes", "checks", "dots", "plaid", "waves", "damask"])
    if kind == "stripes":
        ink = smoothstep(np.sin(2 * np.pi * f * u), rng.uniform(-0.6, 0.6), 1.0) > 0.5
        ink = ink.astype(np.float32)
    elif kind == "checks":
        ink = (((np.floor(u * f) + np.floor(v * f)) % 2) < 1).astype(np.float32)
    elif kind == "dots":
        r = np.sqrt(((u * f) % 1 - 0.5) ** 2 + ((v * f) % 1 - 0.5) ** 2)
        ink = 1.0 - smoothstep(r, rng.uniform(0.12, 0.35), 0.38)
    elif kind == "plaid":
        a = (np.sin(2 * np.pi * f * u) > rng.uniform(0, 0.8)).astype(np.float32)
        b = (np.sin(2 * np.pi * f * v) > rng.uniform(0, 0.8)).astype(np.float32)
        ink = 0.5 * a + 0.5 * b
    elif kind == "waves":
        ink = smoothstep(np.sin(2 * np.pi * f * (v + 0.05 * np.sin(2 * np.pi * f * 0.5 * u))), -0.2, 0.2)
    else:  # damask-like: a product of sines through a threshold
        w = np.sin(2 * np.pi * f * u) * np.sin(2 * np.pi * f * v) + 0.5 * np.sin(2 * np.pi * 2 * f * (u + v))
        ink = smoothstep(w, 0.1, 0.3)
    pal = _palette(rng, 3)
    paper = fbm(rng, res, base=rng.uniform(30, 90), octaves=2)
    kd = _mix(pal[0], pal[1], ink)
    if kind == "plaid":
        kd = _mix(kd, pal[2], (ink > 0.9).astype(np.float32))
    kd = kd * (1 + 0.05 * paper[..., None])
    height = 0.3 * ink + 0.7 * paper          # ink relief on a textured substrate
    return kd.astype(np.float32), np.asarray(ink, np.float32), _std1(height)


def _pat_noise(rng, res):
    base = rng.uniform(2, 14)
    n = fbm(rng, res, base=base, octaves=6, gain=rng.uniform(0.4, 0.7))
    kind = rng.choice(["smooth", "ridged", "threshold"])
    if kind == "ridged":
        n = 1.0 - 2.0 * np.abs(n)
    t = _unit(n) if kind != "threshold" else smoothstep(n, (th := rng.uniform(-0.3, 0.3)), th + rng.uniform(0.02, 0.3))
    pal = _palette(rng, 3)
    kd = _mix(_mix(pal[0], pal[1], t), pal[2], smoothstep(fbm(rng, res, base=base * 2, octaves=4), 0.2, 0.6))
    fine = fbm(rng, res, base=rng.uniform(20, 60), octaves=3)
    height = n + rng.uniform(0.1, 0.5) * fine
    return kd.astype(np.float32), np.asarray(t, np.float32), _std1(height)


_PATTERN_FN = {"tiles": _pat_tiles, "wood": _pat_wood, "stone": _pat_stone, "weave": _pat_weave,
               "print": _pat_print, "noise": _pat_noise}

# Mean slope ranges per primary pattern (the relief strength after finish_layer).
_SLOPE = {"tiles": (0.08, 0.35), "wood": (0.02, 0.2), "stone": (0.08, 0.45), "weave": (0.15, 0.5),
          "print": (0.01, 0.08), "noise": (0.03, 0.4)}


# --------------------------------------------------------------------------------------------
# One material: base + patterns + coupling
# --------------------------------------------------------------------------------------------

def _coupling_signal(rng, res, t):
    """The signal alpha and k_s follow: the pattern, its opposite, or noise of their own."""
    mode = int(rng.integers(3))
    if mode == 0:
        return t
    if mode == 1:
        return 1.0 - t
    return _unit(fbm(rng, res, base=rng.uniform(2, 20), octaves=5))


def _sub_material(rng, res, patterns):
    """A base material with ``patterns`` (1 or 2 names) as a layer dict."""
    metal = rng.random() < METAL_PROBABILITY
    kd, t, h = _PATTERN_FN[patterns[0]](rng, res)
    height = h.copy()
    if len(patterns) > 1:  # a second pattern at another scale: modulates colour, adds relief
        kd2, t2, h2 = _PATTERN_FN[patterns[1]](rng, res)
        w = rng.uniform(0.2, 0.6)
        kd = _mix(kd, kd * (0.6 + 0.8 * kd2 / (kd2.mean() + 1e-3)) if rng.random() < 0.5 else kd2,
                  w * np.asarray(t2, np.float32))
        t = np.clip((1 - w) * t + w * t2, 0, 1)
        height = height + rng.uniform(0.2, 0.8) * h2
    height = height + rng.uniform(0.05, 0.3) * _std1(fbm(rng, res, base=rng.uniform(40, 120), octaves=2))

    s = _coupling_signal(rng, res, t)
    a0 = _loguniform(rng, *_ALPHA_RANGE)
    a_amp = rng.uniform(0.2, 1.6)
    alpha = a0 * np.exp(a_amp * (s - 0.5))
    k_amp = rng.uniform(0.1, 0.8)
    if metal:
        ks_col = metal_specular(rng)
        ks = ks_col * (1 - 0.25 * k_amp * (1 - s))[..., None] * (0.9 + 0.1 * t)[..., None]
        kd = kd * rng.uniform(0.0, 0.06)
        alpha = np.minimum(alpha, rng.uniform(0.3, 0.7))
    else:
        ks0 = _loguniform(rng, *_DIELECTRIC_KS)
        ks = np.repeat((ks0 * (1 + k_amp * (s - 0.5)))[..., None], 3, -1)
    slope = rng.uniform(*_SLOPE[patterns[0]])
    return dict(kd=kd.astype(np.float32), ks=ks.astype(np.float32), alpha=alpha.astype(np.float32),
                height=_std1(height), slope=float(slope), metal=metal)


# --------------------------------------------------------------------------------------------
# Wear, decals, blend
# --------------------------------------------------------------------------------------------

def _relief(height, res):
    """Convex (edge) and concave (cavity) masks in [0, 1] from a std-1 height field."""
    sig = max(1.0, res / 96)
    blur = cv2.GaussianBlur(height, (0, 0), sig)
    d = height - blur
    sd = d.std() + 1e-6
    return smoothstep(d / sd, 0.5, 2.0), smoothstep(-d / sd, 0.3, 1.5)


def _wear(rng, res, L):
    """Scratches, dirt, edge wear and rust on the layer dict ``L`` (in place)."""
    # Rust is mostly a metal's wear; a dielectric gets it rarely (a painted iron surface).
    prob = dict(scratches=0.45, dirt=0.45, edges=0.45, rust=0.5 if L["metal"] else 0.1)
    kinds = [k for k, p in prob.items() if rng.random() < p]
    if not kinds:
        kinds = [str(rng.choice(["scratches", "dirt", "edges"]))]
    edge, cavity = _relief(L["height"], res)
    u, v = pixel_grid(res)
    if "scratches" in kinds:
        n = int(rng.integers(3, 40))
        p0 = rng.random((n, 2)).astype(np.float32)
        main = rng.uniform(0, np.pi)
        th = main + rng.normal(0, rng.uniform(0.05, 1.5), n)
        ln = rng.uniform(0.1, 0.8, n)
        wid = rng.uniform(0.4, 1.5, n) / res + 0.5 / res
        dx, dy = np.cos(th).astype(np.float32), np.sin(th).astype(np.float32)
        scratch = np.zeros((res, res), np.float32)
        for i in range(n):   # distance to a segment, one pass per scratch
            qx, qy = u - p0[i, 0], v - p0[i, 1]
            along = np.clip(qx * dx[i] + qy * dy[i], 0, ln[i])
            d = np.sqrt((qx - along * dx[i]) ** 2 + (qy - along * dy[i]) ** 2)
            np.maximum(scratch, np.clip(1 - d / wid[i], 0, 1) * rng.uniform(0.4, 1.0), out=scratch)
        L["alpha"] = _mix(L["alpha"], np.maximum(L["alpha"], rng.uniform(0.2, 0.6)), scratch)
        L["ks"] = L["ks"] * (1 + rng.uniform(-0.4, 0.4) * scratch)[..., None]
        L["height"] = L["height"] - rng.uniform(0.5, 2.0) * scratch
    if "dirt" in kinds:
        blot = smoothstep(fbm(rng, res, base=rng.uniform(1.5, 6), octaves=5), rng.uniform(-0.3, 0.3), 0.6)
        m = np.clip(rng.uniform(0.3, 1.0) * cavity + rng.uniform(0.0, 0.7) * blot, 0, 1) * rng.uniform(0.4, 0.95)
        dirt = hsv(rng.uniform(0.05, 0.12), rng.uniform(0.2, 0.6), rng.uniform(0.05, 0.3))
        L["kd"] = _mix(L["kd"], dirt, m)
        L["alpha"] = _mix(L["alpha"], np.maximum(L["alpha"], rng.uniform(0.5, 0.95)), m)
        L["ks"] = L["ks"] * (1 - 0.6 * m)[..., None] + (0.03 * m)[..., None]
    if "edges" in kinds:
        chip = smoothstep(fbm(rng, res, base=rng.uniform(10, 40), octaves=3), -0.2, 0.3)
        m = np.clip(edge * (0.5 + chip), 0, 1)
        if L["metal"]:     # worn metal edges: polished, brighter
            L["alpha"] = _mix(L["alpha"], L["alpha"] * 0.5, m)
            L["ks"] = L["ks"] * (1 + 0.15 * m)[..., None]
        else:              # worn paint / glaze: lighter, duller
            under = hsv(rng.random(), rng.uniform(0, 0.3), rng.uniform(0.5, 0.9))
            L["kd"] = _mix(L["kd"], under, m)
            L["alpha"] = _mix(L["alpha"], np.maximum(L["alpha"], 0.4), m)
    if "rust" in kinds:
        n = fbm(rng, res, base=rng.uniform(3, 10), octaves=6)
        th = rng.uniform(0.0, 0.6)
        m = smoothstep(n, th, th + rng.uniform(0.05, 0.3))
        fine = fbm(rng, res, base=rng.uniform(20, 50), octaves=3)
        c1 = hsv(rng.uniform(0.02, 0.08), rng.uniform(0.6, 0.95), rng.uniform(0.3, 0.7))
        c2 = hsv(rng.uniform(0.0, 0.06), rng.uniform(0.5, 0.9), rng.uniform(0.1, 0.35))
        L["kd"] = _mix(L["kd"], _mix(c1, c2, smoothstep(fine, -0.5, 0.5)), m)
        L["ks"] = _mix(L["ks"], np.full(3, rng.uniform(0.02, 0.04), np.float32), m)
        L["alpha"] = _mix(L["alpha"], rng.uniform(0.6, 1.0), m)
        L["height"] = L["height"] + m * (0.8 + 0.6 * fine)


def _decals(rng, res, L):
    """Painted spots, labels, stripes or a painted half over the layer dict ``L`` (in place)."""
    u, v = pixel_grid(res)
    mask = np.zeros((res, res), np.float32)
    col = np.zeros((res, res, 3), np.float32)
    pal = np.stack([hsv(rng.random(), rng.uniform(0.3, 1.0), rng.uniform(0.2, 0.95)) for _ in range(3)])
    kind = rng.choice(["spots", "labels", "stripes", "half"])
    warp = 0.03 * fbm(rng, res, base=6, octaves=3)
    if kind in ("spots", "labels"):
        for i in range(int(rng.integers(1, 12))):
            cx, cy = rng.random(2)
            rx, ry = rng.uniform(0.03, 0.2, 2)
            if kind == "spots":
                d = np.sqrt(((u - cx) / rx) ** 2 + ((v - cy) / ry) ** 2) + warp / rx
            else:
                d = np.maximum(np.abs(u - cx) / rx, np.abs(v - cy) / ry)
            m = smoothstep(1.0 - d, 0.0, 0.05 if kind == "spots" else 0.01)
            col = np.where((m > 0.5)[..., None], pal[i % 3], col)
            mask = np.maximum(mask, m)
    elif kind == "stripes":
        th = rng.uniform(0, np.pi)
        d = (u - 0.5) * np.cos(th) + (v - 0.5) * np.sin(th)
        period, width = rng.uniform(0.15, 0.6), rng.uniform(0.02, 0.1)
        m = smoothstep(width - np.abs((d % period) - period / 2), 0.0, 0.004)
        mask, col = m.astype(np.float32), np.broadcast_to(pal[0], (res, res, 3)).copy()
    else:
        th = rng.uniform(0, 2 * np.pi)
        d = (u - 0.5) * np.cos(th) + (v - 0.5) * np.sin(th) - rng.uniform(-0.3, 0.3) + warp
        mask = smoothstep(d, 0.0, 0.01).astype(np.float32)
        col = np.broadcast_to(pal[0], (res, res, 3)).copy()
    mask = mask * rng.uniform(0.85, 1.0)
    gloss = rng.random() < 0.5
    a_p = _loguniform(rng, 0.03, 0.15) if gloss else _loguniform(rng, 0.3, 0.9)
    L["kd"] = _mix(L["kd"], col, mask)
    L["ks"] = _mix(L["ks"], np.full(3, _loguniform(rng, *_DIELECTRIC_KS), np.float32), mask)
    L["alpha"] = _mix(L["alpha"], a_p, mask)
    fill = rng.uniform(0.3, 0.9)   # paint fills part of the relief below it
    L["height"] = L["height"] * (1 - fill * mask) + rng.uniform(0.1, 0.6) * mask


def _blend_mask(rng, res, a):
    kind = rng.choice(["organic", "split", "patchwork", "grooves"])
    if kind == "organic":
        n = fbm(rng, res, base=rng.uniform(2, 6), octaves=5)
        t = rng.uniform(-0.3, 0.3)
        return smoothstep(n, t, t + rng.uniform(0.02, 0.25))
    if kind == "split":
        u, v = pixel_grid(res)
        th = rng.uniform(0, 2 * np.pi)
        d = (u - 0.5) * np.cos(th) + (v - 0.5) * np.sin(th) - rng.uniform(-0.25, 0.25) \
            + rng.uniform(0, 0.05) * fbm(rng, res, base=8, octaves=3)
        return smoothstep(d, 0.0, rng.uniform(0.003, 0.05))
    if kind == "patchwork":
        cid, edge, _ = _worley(rng, res, int(rng.integers(2, 6)))
        sel = _hash01(cid, rng, 1)[..., 0] < rng.uniform(0.3, 0.7)
        return sel.astype(np.float32)
    _, cavity = _relief(a["height"], res)  # the second material shows in the first one's grooves
    return np.clip(cavity * 1.5, 0, 1)


def _blend(rng, res, a, b):
    m = _blend_mask(rng, res, a).astype(np.float32)
    out = dict(kd=_mix(a["kd"], b["kd"], m), ks=_mix(a["ks"], b["ks"], m),
               alpha=_mix(a["alpha"], b["alpha"], m),
               height=_std1(_mix(a["height"], b["height"], m) + rng.uniform(-0.5, 0.5) * m),
               slope=float(_mix(a["slope"], b["slope"], m.mean())), metal=bool(a["metal"] and b["metal"]))
    return out


# --------------------------------------------------------------------------------------------
# Public API
# --------------------------------------------------------------------------------------------

def check_components(exclude=(), require: str | None = None) -> tuple[tuple[str, ...], str | None]:
    """Validate ``exclude`` / ``require`` (cheap; call before any work). Returns them normalised.

    Raises ``ValueError`` naming the parameter for an unknown component, a ``require`` that is
    also excluded, or an ``exclude`` that leaves no pattern."""
    if isinstance(exclude, str):
        exclude = (exclude,)
    exclude = tuple(dict.fromkeys(str(e) for e in exclude))
    for e in exclude:
        if e not in COMPONENTS:
            raise ValueError(f"exclude: unknown component {e!r} (have: {', '.join(COMPONENTS)})")
    if require is not None:
        require = str(require)
        if require not in COMPONENTS:
            raise ValueError(f"require: unknown component {require!r} (have: {', '.join(COMPONENTS)})")
        if require in exclude:
            raise ValueError(f"require: component {require!r} is also in exclude")
    if all(p in exclude for p in PATTERNS):
        raise ValueError(f"exclude: at least one pattern ({', '.join(PATTERNS)}) must remain")
    return exclude, require


def generate_composed(seed: int, res: int = 256, exclude: tuple[str, ...] = (),
                      require: str | None = None) -> Material:
    """Compose one material, deterministically for its arguments (see the module docstring).

    Args:
        seed: any non-negative integer.
        res: side length in pixels (>= 8).
        exclude: components of :data:`COMPONENTS` never used.
        require: a component that must be present (``None``: no constraint).

    Returns:
        A :class:`~mi_svbrdf.synth.materials.Material` whose ``family`` is ``"composed:"`` and the
        components used, joined by ``"+"`` in :data:`COMPONENTS` order.
    """
    exclude, require = check_components(exclude, require)
    if res < 8:
        raise ValueError(f"generate_composed: res must be >= 8, got {res}")
    rng = np.random.default_rng([int(seed), 0xC0305ED])
    pats = [p for p in PATTERNS if p not in exclude]

    def on(name, prob):
        return name == require or (name not in exclude and rng.random() < prob)

    def draw_patterns(first=None):
        first = first if first is not None else str(rng.choice(pats))
        out = [first]
        others = [p for p in pats if p != first]
        if others and rng.random() < SECOND_PATTERN_PROBABILITY:
            out.append(str(rng.choice(others)))
        return out

    blend = on("blend", BLEND_PROBABILITY)
    wear = on("wear", WEAR_PROBABILITY)
    decals = on("decals", DECALS_PROBABILITY)
    pa = draw_patterns(require if require in PATTERNS else None)
    layer = _sub_material(rng, res, pa)
    used = set(pa)
    if blend:
        pb = draw_patterns()
        used |= set(pb)
        layer = _blend(rng, res, layer, _sub_material(rng, res, pb))
    if wear:
        _wear(rng, res, layer)
    if decals:
        _decals(rng, res, layer)
    used |= {n for n, f in (("wear", wear), ("decals", decals), ("blend", blend)) if f}
    label = "composed:" + "+".join(c for c in COMPONENTS if c in used)
    return finish_layer(layer["kd"], layer["ks"], layer["alpha"], layer["height"], layer["slope"], label)


def generate_training_material(seed: int, res: int = 256, composed_fraction: float = 0.75,
                               exclude: tuple[str, ...] = ()) -> Material:
    """The prior's training mix: a composed material with probability ``composed_fraction``,
    otherwise one of the fixed families of :func:`~mi_svbrdf.synth.materials.generate_material`.

    Deterministic for its arguments; ``exclude`` applies to the composed part only."""
    if not 0.0 <= float(composed_fraction) <= 1.0:
        raise ValueError(f"composed_fraction must be in [0, 1], got {composed_fraction}")
    exclude, _ = check_components(exclude)
    if np.random.default_rng([int(seed), 0x313A]).random() < composed_fraction:
        return generate_composed(seed, res, exclude)
    return generate_material(seed, res)


def components_of(m: Material) -> tuple[str, ...]:
    """The components named in a composed material's label (``()`` for the old families)."""
    if not m.family.startswith("composed:"):
        return ()
    return tuple(m.family[len("composed:"):].split("+"))


def is_metallic(m: Material) -> bool:
    """Whether most of ``m``'s pixels have more specular than diffuse albedo (a metal)."""
    return bool((m.specular.mean(-1) > m.diffuse.mean(-1)).mean() > 0.5)


class MapSampler:
    """Accumulates a subsample of each material's pixels, so a large set can be summarised
    without keeping it in memory (:meth:`add` per material, then :meth:`stats` or
    :func:`write_histograms`).

    Args:
        max_pixels: at most this many pixels (a regular stride) are kept per material.
    """

    _LUMA = np.asarray(LUMINANCE, np.float32)

    def __init__(self, max_pixels: int = 4096):
        self.max_pixels = int(max_pixels)
        self.alpha: list[np.ndarray] = []
        """Per material, the sampled GGX alpha."""
        self.ks_dielectric: list[np.ndarray] = []
        """Per dielectric material, the sampled k_s (mean over rgb)."""
        self.ks_metal: list[np.ndarray] = []
        """Per metallic material (:func:`is_metallic`), the sampled k_s (mean over rgb)."""
        self.kd_luminance: list[np.ndarray] = []
        """Per material, the sampled k_d luminance (Rec. 709 weights)."""
        self.count = 0
        self.metals = 0
        self.components = {c: 0 for c in COMPONENTS}

    def add(self, m: Material) -> None:
        step = max(1, m.roughness.size // self.max_pixels)
        self.count += 1
        self.alpha.append(m.roughness.reshape(-1)[::step].copy())
        met = is_metallic(m)
        self.metals += met
        (self.ks_metal if met else self.ks_dielectric).append(m.specular.mean(-1).reshape(-1)[::step])
        self.kd_luminance.append(m.diffuse.reshape(-1, 3)[::step] @ self._LUMA)
        for c in components_of(m):
            self.components[c] += 1

    def stats(self) -> dict:
        """A JSON-able summary: ``count``, ``metal_fraction``, the q05/q25/q50/q75/q95 per-pixel
        quantiles of ``alpha``, ``ks_dielectric``, ``ks_metal`` and ``kd_luminance`` (``None``
        where no material contributed), and ``component_fraction`` per component."""
        if not self.count:
            raise ValueError("MapSampler.stats: no materials added")
        q = (0.05, 0.25, 0.5, 0.75, 0.95)

        def quant(parts):
            if not parts:
                return None
            return {f"q{round(p * 100):02d}": float(v) for p, v in zip(q, np.quantile(np.concatenate(parts), q))}

        return dict(count=self.count, metal_fraction=self.metals / self.count, alpha=quant(self.alpha),
                    ks_dielectric=quant(self.ks_dielectric), ks_metal=quant(self.ks_metal),
                    kd_luminance=quant(self.kd_luminance),
                    component_fraction={c: n / self.count for c, n in self.components.items()})


def distribution_stats(materials, max_pixels: int = 4096) -> dict:
    """:meth:`MapSampler.stats` of ``materials`` (per-pixel quantiles of alpha, k_s and k_d
    luminance, the fraction of metallic materials, how often each component appears)."""
    sampler = MapSampler(max_pixels)
    for m in materials:
        sampler.add(m)
    return sampler.stats()


def write_histograms(sampler: MapSampler, path, title: str = "", command: str = "") -> Path:
    """Write a PNG of the histograms of ``sampler``'s materials: per-pixel alpha and k_s (log
    axes, dielectric and metallic stacked), k_d luminance, and the fractions of metallic
    materials and of each component. Written atomically (matplotlib's Figure API)."""
    from matplotlib.figure import Figure

    from mi_svbrdf.io.atomic import atomic_write
    st = sampler.stats()
    cat = lambda parts: np.concatenate(parts) if parts else np.zeros(0, np.float32)  # noqa: E731
    fig = Figure(figsize=(15, 3.4), dpi=100)
    axs = fig.subplots(1, 4)
    a = cat(sampler.alpha)
    axs[0].hist(a, bins=np.geomspace(0.02, 1.0, 40), color="tab:blue")
    axs[0].set_xscale("log")
    axs[0].set_title(f"GGX α per pixel (median {np.median(a):.3f})")
    bins = np.geomspace(0.005, 1.0, 48)
    axs[1].axvspan(0.02, 0.08, color="tab:green", alpha=0.12, label="0.02–0.08")
    axs[1].hist([cat(sampler.ks_dielectric), cat(sampler.ks_metal)], bins=bins, stacked=True,
                label=["dielectric", "metallic"], color=["tab:gray", "tab:orange"])
    axs[1].set_xscale("log")
    axs[1].legend(fontsize=8)
    axs[1].set_title("k_s per pixel (mean over rgb)")
    axs[2].hist(cat(sampler.kd_luminance), bins=40, range=(0, 1), color="tab:brown")
    axs[2].set_title("k_d luminance per pixel")
    names = ["metallic"] + list(COMPONENTS)
    vals = [st["metal_fraction"]] + [st["component_fraction"][c] for c in COMPONENTS]
    axs[3].bar(range(len(names)), vals, color=["tab:orange"] + ["tab:blue"] * len(COMPONENTS))
    axs[3].set_xticks(range(len(names)), names, rotation=45, ha="right", fontsize=8)
    axs[3].set_ylim(0, 1)
    axs[3].set_title("fraction of materials")
    fig.suptitle(title or f"{st['count']} materials")
    fig.tight_layout()
    from mi_svbrdf.io.exr import IMAGE_KEY, mark_text
    return atomic_write(path, lambda tmp: fig.savefig(tmp, format="png", metadata={IMAGE_KEY: mark_text(command)}))
