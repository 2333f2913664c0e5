"""How well each pixel's specular lobe was observed: GGX lobe coverage.

A frame *covers* a pixel's lobe when its half vector h (between the directions to the light
and to the camera) falls inside the GGX distribution's half maximum, ``D(h) ≥ ½ D_max``, with
the surface facing both the light and the camera. With ``θ`` the angle between h and the
normal, ``D(θ)/D_max = (α² / (α² cos²θ + sin²θ))²``. A pixel no frame covers saw only the tail of
its lobe, where k_s and α trade off against each other (the tail scales with k_s·α², the peak
with k_s/α²), so its own k_s and α are not measured: they are inferred from other pixels.

A covered lobe is only a measurement if it stands out of the diffuse light: a broad, faint lobe
(a glossy dielectric's k_s of 0.05 spread over α 0.7) is covered by many frames yet adds a few
percent to the pixel, the same images as a narrow lobe the frames missed (docs/accuracy.md,
section 19). :func:`lobe_contrast` is the peak of the lobe against the diffuse term,
``k_s · D_max / 4`` against ``k_d / π``, i.e. ``k_s / (4 α² k_d)`` (channel means; the cosines and
the Fresnel and shadowing terms left out), and ``confidence.exr`` counts a pixel's covering frames
only where it is at least :data:`HIGHLIGHT_CONTRAST`.

:func:`lobe_coverage` counts covering frames per pixel; the fit writes it for its own solution
as ``confidence.exr`` (see the README, "Reading confidence.exr"), and docs/accuracy.md uses it on
the ground truth to explain where roughness can be recovered.
"""
from __future__ import annotations

import numpy as np

#: The least :func:`lobe_contrast` of a lobe whose covering frames ``confidence.exr`` counts as a
#: measurement: the highlight adds at least 10% of the diffuse light at its peak.
HIGHLIGHT_CONTRAST = 0.1
#: The least covered share of a pixel's material (:func:`material_coverage`) for its k_s and α to
#: count as inferred from the same material.
MATERIAL_SHARE = 0.1


def measured_or_inferred(own, material) -> np.ndarray:
    """Bool, elementwise: B of ``confidence.exr`` from coverage alone, own lobe coverage ≥ 1 or
    material coverage ≥ :data:`MATERIAL_SHARE` (any shape)."""
    return (np.asarray(own) >= 1) | (np.asarray(material) >= MATERIAL_SHARE)


def lobe_contrast(diffuse, specular, alpha) -> np.ndarray:
    """``(P,)`` peak of each pixel's GGX lobe against its diffuse term, ``k_s / (4 α² k_d)``
    (``diffuse``/``specular`` ``(P, 3)``, channel means; ``alpha`` ``(P,)``; k_d floored at 1e-3,
    so a metal's lobe always stands out)."""
    kd = np.maximum(np.asarray(diffuse, np.float64).reshape(-1, 3).mean(1), 1e-3)
    ks = np.asarray(specular, np.float64).reshape(-1, 3).mean(1)
    a2 = np.square(np.asarray(alpha, np.float64).reshape(-1))
    return (ks / (4.0 * np.maximum(a2, 1e-8) * kd)).astype(np.float32)


def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _unit(v):
    """Normalise the columns of a ``(3, P)`` array."""
    return v / np.maximum(np.sqrt(_dot(v, v)), 1e-12)


class _Lobes:
    """The per-pixel quantities every light shares (unit normals, α², the view direction), in
    float32 and as ``(3, P)`` columns: the refinement's gate recounts the coverage every
    ``shadow_every`` iterations."""

    def __init__(self, positions, normals, alpha, camera_origin):
        self.p = np.ascontiguousarray(np.asarray(positions, np.float32).reshape(-1, 3).T)
        self.n = _unit(np.asarray(normals, np.float32).reshape(-1, 3).T)
        self.a2 = np.square(np.asarray(alpha, np.float32).reshape(-1))
        self.wv = _unit(np.asarray(camera_origin, np.float32).reshape(3, 1) - self.p)
        self.nv = _dot(self.wv, self.n)

    def ratio(self, light) -> np.ndarray:
        wl = _unit(np.asarray(light, np.float32).reshape(3, 1) - self.p)
        nl = _dot(wl, self.n)
        wl += self.wv                                     # h, unnormalised
        nh = (nl + self.nv) / np.maximum(np.sqrt(_dot(wl, wl)), 1e-12)
        c2 = np.square(np.clip(nh, 0.0, 1.0))
        ratio = np.square(self.a2 / np.maximum(self.a2 * c2 + (1.0 - c2), 1e-12))
        facing = (nl > 0) & (self.nv > 0) & (nh > 0)
        return np.where(facing, ratio, 0.0)


def lobe_ratio(positions, normals, alpha, light, camera_origin) -> np.ndarray:
    """``D(h)/D_max`` of every pixel for one light, 0 where the surface faces away from the
    light or the camera. ``positions``/``normals`` ``(P, 3)``, ``alpha`` ``(P,)``, ``light``
    and ``camera_origin`` ``(3,)``."""
    return _Lobes(positions, normals, alpha, camera_origin).ratio(light)


def lobe_coverage(positions, normals, alpha, lights, camera_origin, visibility=None,
                  level: float = 0.5) -> np.ndarray:
    """Number of lights (frames) whose half vector falls within ``D ≥ level·D_max`` of each
    pixel's lobe: ``(P,)`` float32.

    Args:
        positions, normals: ``(P, 3)`` surface points and (composed) normals.
        alpha: ``(P,)`` GGX roughness.
        lights: ``(N, 3)`` light positions.
        camera_origin: ``(3,)``.
        visibility: optional ``(N, P)`` 0/1 shadow visibility (a shadowed frame covers nothing).
        level: the fraction of the lobe's maximum (½: the half maximum).
    """
    lobes = _Lobes(positions, normals, alpha, camera_origin)
    lights = np.asarray(lights, np.float64).reshape(-1, 3)
    count = np.zeros(lobes.p.shape[1], np.float32)
    for i, l in enumerate(lights):
        hit = lobes.ratio(l) >= level
        if visibility is not None:
            hit &= np.asarray(visibility[i]).reshape(-1) > 0.5
        count += hit
    return count


def material_coverage(own: np.ndarray, weights: np.ndarray | None) -> np.ndarray:
    """Per pixel, the fraction of its material's pixels whose own lobe was covered: with basis
    weights ``w`` ``(K, P)``, ``Σ_k w_k(p) c_k`` where ``c_k`` is the covered share of basis k's
    weight. Without a basis (per-pixel maps) a pixel only has its own coverage: 1 or 0."""
    covered = (np.asarray(own).reshape(-1) > 0).astype(np.float64)
    if weights is None:
        return covered.astype(np.float32)
    w = np.asarray(weights, np.float64)
    c = np.einsum("kp,p->k", w, covered) / np.maximum(w.sum(1), 1e-12)
    return np.einsum("kp,k->p", w, c).astype(np.float32)


def own_lobe_coverage(renderer, maps, lights, visibility=None, level: float = 0.5,
                      min_contrast: float = 0.0) -> np.ndarray:
    """:func:`lobe_coverage` of a fit's current solution: ``maps`` (``SVBRDFMaps`` on the
    renderer's pixels) under ``lights`` ``(N, 3)``, with the renderer's per-light ``visibility``
    (computed when None), at the lobe ``level``; 0 where the lobe's :func:`lobe_contrast` is below
    ``min_contrast`` (0: every lobe counts, as the refinement's gate uses it)."""
    import mitsuba as mi
    from ..model import compose_normal
    from ..render import as_points
    gb = renderer.gb
    n = np.asarray(compose_normal(mi.Vector3f(maps.base_normal), mi.Vector3f(maps.detail_normal)), np.float64).T
    lights = np.asarray(lights, np.float64).reshape(-1, 3)
    if visibility is None:
        visibility = renderer.visibility(as_points(lights), per_light=True)
    vis = np.stack([np.asarray(v) for v in visibility])
    count = lobe_coverage(gb.positions_np(), n, np.asarray(maps.roughness), lights,
                          np.asarray(gb.camera.origin, np.float64), vis, level)
    if min_contrast > 0:
        contrast = lobe_contrast(np.asarray(maps.diffuse, np.float64).T, np.asarray(maps.specular, np.float64).T,
                                 np.asarray(maps.roughness))
        count = np.where(contrast >= min_contrast, count, 0.0).astype(np.float32)
    return count


def confidence_map(renderer, maps, lights, weights=None, shadows: bool = True,
                   min_contrast: float = HIGHLIGHT_CONTRAST, unsupported=None) -> np.ndarray:
    """``(H, W, 3)`` float32 confidence of a fit, zero off the object:

    - R: frames covering the pixel's own fitted lobe (:func:`lobe_coverage`, with shadows), 0
      where that lobe does not stand out of the diffuse light (:func:`lobe_contrast` below
      ``min_contrast``, default :data:`HIGHLIGHT_CONTRAST`);
    - G: the covered share of its material (:func:`material_coverage`): where R is 0 but G is
      high, k_s and α were inferred from other pixels of the same material;
    - B: 1 where the pixel is measured (R ≥ 1) or inferred from a material of which at least 10%
      was measured (G ≥ :data:`MATERIAL_SHARE`), else 0: there k_s and α come from the prior alone.

    ``shadows``: whether the geometry casts shadows (:attr:`FitProblem.cast_shadows`); without,
    every light counts as visible, as in the fit. ``unsupported``: optional ``(P,)`` bool, the
    pixels whose fitted α the frames do not support (:func:`mi_svbrdf.fit.alpha_check.check_alpha`);
    B is 0 there whatever the coverage says.
    """
    vis = None
    if not shadows:
        import mitsuba as mi
        ones = mi.Float(np.ones(renderer.P, np.float32))
        vis = [ones] * int(np.asarray(lights).reshape(-1, 3).shape[0])
    own = own_lobe_coverage(renderer, maps, lights, vis, min_contrast=min_contrast)
    mat = material_coverage(own, weights)
    flag = measured_or_inferred(own, mat)
    if unsupported is not None:
        unsupported = np.asarray(unsupported, bool).reshape(-1)
        if unsupported.shape != flag.shape:
            raise ValueError(f"unsupported: expected ({flag.shape[0]},) bools, got shape {unsupported.shape}")
        flag = flag & ~unsupported
    flag = flag.astype(np.float32)
    return renderer.gb.scatter(np.stack([own, mat, flag], 1))
