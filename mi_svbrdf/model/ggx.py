"""Cook-Torrance GGX with Smith masking and Schlick Fresnel: the image-formation model.

Every function here is a pure Dr.Jit expression over the active variant's types, so the same code
runs inside the ``svbrdf`` BSDF plugin, inside the deferred multi-light renderer, under AD, and on
any backend (``llvm_ad_rgb``, ``cuda_ad_rgb``).

The model (``n`` unit normal, ``v`` towards the camera, ``w`` towards the light, ``h`` the half
vector, ``α`` the GGX roughness clamped to ``[ALPHA_MIN, ALPHA_MAX]``)::

    D  = α² / (π ((n·h)² (α² − 1) + 1)²)
    G1(c) = 2c / (c + sqrt(α² + (1 − α²) c²)),   G = G1(n·w) G1(n·v)
    F  = k_s + (1 − k_s)(1 − v·h)⁵
    f  = k_d/π + D F G / (4 (n·w)(n·v))
    pixel = I · f · max(n·w, 0) / d²,  and 0 where n·v ≤ 0.

``G1(c)/c`` is evaluated directly (``smith_G1_over_cos``) so that the specular term never divides
by a vanishing cosine.
"""
import drjit as dr

ALPHA_MIN = 0.02
ALPHA_MAX = 1.0


#: The maps whose texels are never negative (the albedos and α), and the albedos, which are also
#: at most 1 (a fit clips them to [0, 1]) up to ``ALBEDO_TOLERANCE`` (the rounding of a stored map).
#: The one statement of the maps' valid range: the ``svbrdf`` plugin and the result and export
#: checks (:func:`mi_svbrdf.io.result.map_value_problem`) both read it.
NON_NEGATIVE_MAPS = ("diffuse", "specular", "roughness")
ALBEDO_MAPS = ("diffuse", "specular")
ALBEDO_TOLERANCE = 1e-4


def clamp_alpha(alpha):
    """Clamp GGX roughness α to the model's range [0.02, 1]."""
    return dr.clip(alpha, ALPHA_MIN, ALPHA_MAX)


def ggx_D(cos_h, alpha):
    """GGX normal distribution D(h) for ``cos_h = n·h``."""
    a2 = alpha * alpha
    t = cos_h * cos_h * (a2 - 1.0) + 1.0
    return a2 / (dr.pi * t * t)


def smith_G1_over_cos(c, alpha):
    """Smith-GGX masking G1(c) divided by c: 2 / (c + sqrt(α² + (1 − α²) c²)), for c ≥ 0."""
    a2 = alpha * alpha
    return 2.0 / (c + dr.sqrt(a2 + (1.0 - a2) * c * c))


def fresnel_schlick(ks, cos_vh):
    """Schlick's Fresnel F = k_s + (1 − k_s)(1 − v·h)⁵ (``ks`` may be a colour)."""
    m = dr.clip(1.0 - cos_vh, 0.0, 1.0)
    m2 = m * m
    return ks + (1.0 - ks) * (m2 * m2 * m)


def brdf_cos_from_cosines(nv, nw, nh, vh, kd, ks, alpha, scale=None):
    """``f · max(n·w, 0)`` (times ``scale`` when given) from the four cosines n·v, n·w, n·h and
    v·h; 0 where ``n·v ≤ 0`` or ``n·w ≤ 0``. The one place the model's terms are combined:
    :func:`brdf_cos` and :func:`shade_point_light` only differ in how they get the cosines."""
    alpha = clamp_alpha(alpha)
    nw_c = dr.maximum(nw, 0.0)
    nv_c = dr.maximum(nv, 1e-7)
    D = ggx_D(nh, alpha)
    F = fresnel_schlick(ks, vh)
    # D F G / (4 nw nv) * nw  ==  D F (G1(nw)/nw) (G1(nv)/nv) nw / 4
    spec = D * smith_G1_over_cos(nw_c, alpha) * smith_G1_over_cos(nv_c, alpha) * (0.25 * nw_c)
    diff = nw_c * dr.inv_pi
    if scale is not None:            # scalar factors first: two products per pixel, not six
        spec, diff = spec * scale, diff * scale
    value = kd * diff + F * spec
    return dr.select((nv > 0.0) & (nw > 0.0), value, 0.0)


def brdf_cos(n, v, w, kd, ks, alpha):
    """``f(v, w) · max(n·w, 0)`` for unit vectors ``n``, ``v``, ``w``; 0 where ``n·v ≤ 0``.

    ``kd`` and ``ks`` are colours, ``alpha`` the (unclamped) roughness. This is the quantity the
    BSDF plugin's ``eval`` returns and the deferred renderer multiplies by ``I / d²``.
    """
    h = dr.normalize(v + w)
    return brdf_cos_from_cosines(dr.dot(n, v), dr.dot(n, w), dr.dot(n, h), dr.dot(v, h), kd, ks, alpha)


def shade_point_light(p, camera, light, n, kd, ks, alpha, intensity):
    """Pixel value ``I · f · max(n·w, 0) / d²`` of a point light at ``light`` (no shadowing).

    ``p`` surface points, ``camera`` the camera centre, ``light`` light positions (any of these may
    broadcast), ``n`` the composed unit normal.

    The renderer evaluates this N times per pixel, so the half vector is never formed: with
    ``t = light − p`` and unit ``v``, ``n·w = n·t / |t|``, ``|v + w|² = 2 + 2 v·w``,
    ``n·h = (n·v + n·w) / |v + w|`` and ``v·h = (1 + v·w) / |v + w|``.
    """
    to_light = light - p
    d2 = dr.squared_norm(to_light)
    inv_d = dr.rsqrt(d2)
    v = dr.normalize(camera - p)
    nv = dr.dot(n, v)
    nw = dr.dot(n, to_light) * inv_d
    vw = dr.dot(v, to_light) * inv_d
    inv_h = dr.rsqrt(dr.maximum(2.0 + 2.0 * vw, 1e-12))
    return brdf_cos_from_cosines(nv, nw, (nv + nw) * inv_h, (1.0 + vw) * inv_h, kd, ks, alpha,
                                 scale=intensity / d2)
