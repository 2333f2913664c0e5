"""The ``svbrdf`` BSDF: per-pixel Cook-Torrance GGX maps looked up in the capture camera's image.

.. rubric:: The model

For a surface point p seen along v (towards the camera/previous vertex) and lit along w::

    n  = n_b ∘ n_d      frame C(p): z = n_b, x = normalize(e − (e·z) z) with e = (1,0,0)
                        (e = (0,1,0) when n_b ∥ (1,0,0)), y = z × x; n = n_d.x x + n_d.y y + n_d.z z
    D  = α² / (π ((n·h)² (α² − 1) + 1)²)
    G  = G1(n·w) G1(n·v),  G1(c) = 2c / (c + sqrt(α² + (1 − α²) c²))
    F  = k_s + (1 − k_s)(1 − v·h)⁵
    f  = k_d/π + D F G / (4 (n·w)(n·v))

``eval`` returns f · max(n·w, 0) (Mitsuba's BSDF value includes the cosine), and 0 where
n·v ≤ 0. Under a point light of intensity I at distance d the pixel is I · f · max(n·w, 0) / d²,
exactly what the deferred renderer of :mod:`mi_svbrdf.render` computes with the same functions
(:mod:`mi_svbrdf.model`). α is clamped to [0.02, 1].

.. rubric:: Map lookup

With ``camera_to_world`` given, a surface point is projected into the capture camera (pinhole,
horizontal ``camera_fov``) and the maps are read at that pixel (nearest texel), so the maps of a
fit render from any viewpoint. Without it, the shape's ``uv`` coordinates are used, like any
Mitsuba texture. Without a ``base_normal`` map the shading normal of the shape is n_b.

.. rubric:: Parameters

=================  ==========================================================================
``diffuse``        k_d, linear RGB in [0, 1]: EXR/PNG file name, bitmap texture, rgb or float
                   (default 0.5). ``traverse`` key ``diffuse`` (TensorXf H×W×3, ∂).
``specular``       k_s, linear RGB in [0, 1] (default 0.04). Key ``specular`` (∂).
``roughness``      GGX α (default 0.3); first channel of a file. Key ``roughness`` (H×W×1, ∂).
``detail_normal``  n_d in C(p), unit xyz with z > 0 (default (0,0,1)). Key ``detail_normal`` (∂).
``base_normal``    n_b, world-space unit xyz (default, or where zero: the shading normal). Key ``base_normal`` (∂).
``camera_to_world``  transform of the capture camera (``<lookat>``), enables projection lookup.
``camera_fov``     horizontal field of view of the capture camera in degrees (default 60).
=================  ==========================================================================

PNG normal maps are decoded as ``2·c − 1``; PNG albedos are sRGB-decoded; EXR is linear.

.. rubric:: Example

.. code-block:: xml

    <bsdf type="svbrdf">
        <string name="diffuse" value="result/diffuse.exr"/>
        <string name="specular" value="result/specular.exr"/>
        <string name="roughness" value="result/roughness.exr"/>
        <string name="detail_normal" value="result/detail_normal.exr"/>
        <string name="base_normal" value="result/base_normal.exr"/>
        <transform name="camera_to_world"><lookat origin="0,0,2" target="0,0,0" up="0,1,0"/></transform>
        <float name="camera_fov" value="60"/>
    </bsdf>

.. code-block:: python

    mi_svbrdf.register()
    bsdf = mi.load_dict({"type": "svbrdf", "diffuse": {"type": "rgb", "value": [0.6, 0.3, 0.2]},
                         "roughness": 0.2})

Sampling draws from a mixture of cosine-weighted diffuse and GGX visible-normal reflection about n.
"""
from __future__ import annotations

import math
from pathlib import Path

import drjit as dr
import mitsuba as mi
import numpy as np

from ..model import ALBEDO_MAPS, ALBEDO_TOLERANCE, NON_NEGATIVE_MAPS, brdf_cos, clamp_alpha, compose_normal

_DEFAULTS = {"diffuse": (0.5, 0.5, 0.5), "specular": (0.04, 0.04, 0.04), "roughness": (0.3,),
             "detail_normal": (0.0, 0.0, 1.0)}
_CHANNELS = {"diffuse": 3, "specular": 3, "roughness": 1, "detail_normal": 3, "base_normal": 3}
_IS_NORMAL = {"detail_normal", "base_normal"}


def _tensor(arr: np.ndarray):
    a = np.ascontiguousarray(arr, dtype=np.float32)
    return mi.TensorXf(a.ravel(), shape=a.shape)


def _resolved(filename: str) -> str:
    path = Path(filename)
    return str(path) if path.is_absolute() else str(mi.file_resolver().resolve(str(path)))


def _load_file(name: str, filename: str) -> np.ndarray:
    from ..io.exr import ImageError, read_image
    path = Path(_resolved(filename))
    if not path.is_file():
        raise ValueError(f"svbrdf: parameter '{name}': file not found: {filename}")
    try:
        if name in _IS_NORMAL and path.suffix.lower() != ".exr":
            return read_image(path, linearize_ldr=False) * 2.0 - 1.0
        return read_image(path, linearize_ldr=(name != "roughness"))
    except ImageError as e:
        raise ValueError(f"svbrdf: parameter '{name}': {e}") from None


def _map_from_props(props, name: str):
    """Read map ``name`` from the plugin properties as an (H, W, C) numpy array (or None)."""
    C = _CHANNELS[name]
    if name not in props:
        return None if name == "base_normal" else np.float32(_DEFAULTS[name]).reshape(1, 1, C)
    t = props.type(name)
    T = mi.Properties.Type
    what = f"parameter '{name}'"
    if t == T.String:
        arr = _load_file(name, props[name])
        what = f"parameter '{name}' ({_resolved(props[name])})"
    elif t in (T.Float, T.Integer):
        arr = np.full((1, 1, C), float(props[name]), np.float32)
    elif t in (T.Color, T.Vector):
        arr = np.asarray(props[name], dtype=np.float32).reshape(1, 1, -1)
    elif t == T.Object:
        tex = props[name]
        params = mi.traverse(tex)
        if "data" in params:
            arr = np.asarray(params["data"], dtype=np.float32)
            if name in _IS_NORMAL and arr.ndim == 3 and arr.min() >= 0:
                arr = arr * 2.0 - 1.0   # an LDR-encoded normal map
        else:  # a constant texture: evaluate once
            si = dr.zeros(mi.SurfaceInteraction3f)
            arr = np.asarray(tex.eval(si), dtype=np.float32).reshape(1, 1, -1)
    else:
        raise ValueError(f"svbrdf: parameter '{name}' has unsupported type {t}")
    if arr.ndim == 2:
        arr = arr[..., None]
    if arr.shape[-1] != C:
        if C == 1:
            arr = arr[..., :1]
        elif arr.shape[-1] == 1:
            arr = np.repeat(arr, C, axis=-1)
        else:
            raise ValueError(f"svbrdf: parameter '{name}' needs {C} channels, has {arr.shape[-1]}")
    if not np.isfinite(arr).all():
        raise ValueError(f"svbrdf: {what} contains NaN or inf")
    if name in NON_NEGATIVE_MAPS and arr.min() < 0:
        raise ValueError(f"svbrdf: {what} has negative values (min {arr.min():.4g})")
    if name in ALBEDO_MAPS and arr.max() > 1.0 + ALBEDO_TOLERANCE:
        n = int((arr > 1.0 + ALBEDO_TOLERANCE).any(axis=-1).sum())
        raise ValueError(f"svbrdf: {what}: {n} texels are above 1 (up to {arr.max():.4g}; "
                         "an albedo is at most 1)")
    return arr


class SVBRDFBSDF(mi.BSDF):
    __doc__ = __doc__

    def __init__(self, props):
        mi.BSDF.__init__(self, props)
        maps = {n: _map_from_props(props, n) for n in _CHANNELS}
        self.diffuse = _tensor(maps["diffuse"])
        self.specular = _tensor(maps["specular"])
        self.roughness = _tensor(maps["roughness"])
        self.detail_normal = _tensor(maps["detail_normal"])
        # a zero base normal means "use the shape's shading normal"
        self.base_normal = _tensor(maps["base_normal"] if maps["base_normal"] is not None
                                   else np.zeros((1, 1, 3), np.float32))
        self.has_camera = "camera_to_world" in props
        if self.has_camera:
            m = np.asarray(props["camera_to_world"].matrix, dtype=np.float64).reshape(4, 4)
            self._cam_left = mi.ScalarVector3f(*m[:3, 0] / np.linalg.norm(m[:3, 0]))
            self._cam_up = mi.ScalarVector3f(*m[:3, 1] / np.linalg.norm(m[:3, 1]))
            self._cam_fwd = mi.ScalarVector3f(*m[:3, 2] / np.linalg.norm(m[:3, 2]))
            self._cam_origin = mi.ScalarPoint3f(*m[:3, 3])
            fov = float(props.get("camera_fov", 60.0))
            if not 0 < fov < 180:
                raise ValueError(f"svbrdf: parameter 'camera_fov' must be in (0, 180), got {fov}")
            self._tan = math.tan(math.radians(fov) / 2)
            self._image_size()
        diff = mi.BSDFFlags.DiffuseReflection | mi.BSDFFlags.FrontSide | mi.BSDFFlags.SpatiallyVarying
        glossy = mi.BSDFFlags.GlossyReflection | mi.BSDFFlags.FrontSide | mi.BSDFFlags.SpatiallyVarying
        self.m_components = [diff, glossy]
        self.m_flags = diff | glossy

    # ------------------------------------------------------------------ lookup
    def _image_size(self):
        """(H, W) of the capture image the camera-space maps cover (1×1 maps are constants)."""
        sizes = {n: tuple(getattr(self, n).shape[:2]) for n in _CHANNELS}
        sizes = {n: s for n, s in sizes.items() if s != (1, 1)}
        if len(set(sizes.values())) > 1:
            raise ValueError(f"svbrdf: camera-space maps must share one size, got {sizes}")
        return next(iter(sizes.values()), (1, 1))

    def _uv(self, si):
        if not self.has_camera:
            return si.uv
        h, w = self._image_size()
        aspect = w / h
        q = si.p - self._cam_origin
        s = 0.5 / (dr.dot(q, self._cam_fwd) * self._tan)
        return mi.Point2f(0.5 - dr.dot(q, self._cam_left) * s,
                          0.5 - aspect * dr.dot(q, self._cam_up) * s)

    @staticmethod
    def _lookup(tensor, uv, T):
        h, w = tensor.shape[0], tensor.shape[1]
        col = dr.clip(mi.Int32(dr.floor(uv.x * w)), 0, w - 1)
        row = dr.clip(mi.Int32(dr.floor(uv.y * h)), 0, h - 1)
        return dr.gather(T, tensor.array, mi.UInt32(row * w + col))

    @staticmethod
    def _shading_frame(si):
        """``si.sh_frame``, or the identity frame where it is uninitialised (all zeros, as in a
        ``dr.zeros(mi.SurfaceInteraction3f)`` built by test adapters)."""
        unset = dr.squared_norm(si.sh_frame.n) == 0
        f = mi.Frame3f(si.sh_frame)
        f.s = dr.select(unset, mi.Vector3f(1, 0, 0), f.s)
        f.t = dr.select(unset, mi.Vector3f(0, 1, 0), f.t)
        f.n = dr.select(unset, mi.Vector3f(0, 0, 1), f.n)
        return f

    def _material(self, si, sh):
        """(n, k_d, k_s, α) at ``si``: the composed world-space normal and the material."""
        uv = self._uv(si)
        kd = self._lookup(self.diffuse, uv, mi.Color3f)
        ks = self._lookup(self.specular, uv, mi.Color3f)
        alpha = clamp_alpha(self._lookup(self.roughness, uv, mi.Float))
        nd = dr.normalize(self._lookup(self.detail_normal, uv, mi.Vector3f))
        nb = self._lookup(self.base_normal, uv, mi.Vector3f)
        nb_len2 = dr.squared_norm(nb)
        nb = dr.select(nb_len2 > 0, nb * dr.rsqrt(dr.maximum(nb_len2, 1e-30)), sh.n)
        return compose_normal(nb, nd), kd, ks, alpha

    @staticmethod
    def _spec_weight(kd, ks):
        sd, ss = dr.mean(kd), dr.mean(ks)
        return dr.clip(ss / dr.maximum(sd + ss, 1e-6), 0.1, 0.9)

    # ------------------------------------------------------------------ BSDF interface
    def _eval_pdf(self, si, wo, active):
        sh = self._shading_frame(si)
        n, kd, ks, alpha = self._material(si, sh)
        wi_w = sh.to_world(si.wi)
        wo_w = sh.to_world(wo)
        value = brdf_cos(n, wi_w, wo_w, kd, ks, alpha)
        frame = mi.Frame3f(n)
        wi_n, wo_n = frame.to_local(wi_w), frame.to_local(wo_w)
        distr = mi.MicrofacetDistribution(mi.MicrofacetType.GGX, alpha, True)
        m = dr.normalize(wi_n + wo_n)
        p_spec = distr.pdf(wi_n, m) / dr.maximum(4.0 * dr.dot(wo_n, m), 1e-12)
        p_diff = mi.warp.square_to_cosine_hemisphere_pdf(wo_n)
        w = self._spec_weight(kd, ks)
        pdf = (1.0 - w) * p_diff + w * p_spec
        valid = active & (mi.Frame3f.cos_theta(wi_n) > 0) & (mi.Frame3f.cos_theta(wo_n) > 0)
        return dr.select(valid, value, 0.0), dr.select(valid, pdf, 0.0)

    def eval(self, ctx, si, wo, active=True):
        return self._eval_pdf(si, wo, active)[0]

    def pdf(self, ctx, si, wo, active=True):
        return self._eval_pdf(si, wo, active)[1]

    def eval_pdf(self, ctx, si, wo, active=True):
        return self._eval_pdf(si, wo, active)

    def sample(self, ctx, si, sample1, sample2, active=True):
        sh = self._shading_frame(si)
        n, kd, ks, alpha = self._material(si, sh)
        frame = mi.Frame3f(n)
        wi_w = sh.to_world(si.wi)
        wi_n = frame.to_local(wi_w)
        w = self._spec_weight(kd, ks)
        choose_spec = sample1 < w
        distr = mi.MicrofacetDistribution(mi.MicrofacetType.GGX, alpha, True)
        m, _ = distr.sample(dr.mulsign(wi_n, mi.Frame3f.cos_theta(wi_n)), sample2)
        wo_spec = 2.0 * dr.dot(wi_n, m) * m - wi_n
        wo_diff = mi.warp.square_to_cosine_hemisphere(sample2)
        wo_n = dr.select(choose_spec, wo_spec, wo_diff)
        wo = sh.to_local(frame.to_world(wo_n))
        value, pdf = self._eval_pdf(si, wo, active)
        bs = dr.zeros(mi.BSDFSample3f)
        bs.wo = wo
        bs.pdf = pdf
        bs.eta = 1.0
        bs.sampled_type = dr.select(choose_spec, mi.UInt32(+mi.BSDFFlags.GlossyReflection),
                                    mi.UInt32(+mi.BSDFFlags.DiffuseReflection))
        bs.sampled_component = dr.select(choose_spec, mi.UInt32(1), mi.UInt32(0))
        ok = active & (pdf > 0) & (mi.Frame3f.cos_theta(wi_n) > 0)
        return bs, dr.select(ok, value / dr.maximum(pdf, 1e-12), 0.0)

    def eval_diffuse_reflectance(self, si, active=True):
        return self._lookup(self.diffuse, self._uv(si), mi.Color3f)

    def traverse(self, callback):
        for name in _CHANNELS:
            callback.put(name, getattr(self, name), mi.ParamFlags.Differentiable)

    def parameters_changed(self, keys):
        for name in keys:
            t = getattr(self, name, None)
            if t is not None and not bool(dr.all(dr.isfinite(dr.detach(t.array)), axis=None)):
                raise ValueError(f"svbrdf: parameter '{name}' became NaN or inf")

    def to_string(self):
        shapes = {n: tuple(getattr(self, n).shape) for n in _CHANNELS}
        return f"SVBRDFBSDF[maps={shapes}, camera_lookup={self.has_camera}]"


def svbrdf_from_maps(camera, maps: dict):
    """An ``svbrdf`` BSDF (camera-projection lookup) holding image-space maps.

    Args:
        camera: the capture :class:`mi_svbrdf.render.Camera`.
        maps: ``(H, W, C)`` numpy maps by name (``diffuse``, ``specular``, ``roughness`` (H, W) or
            (H, W, 1|3), ``detail_normal``, ``base_normal``); missing ones keep their defaults.
    """
    b = mi.load_dict({"type": "svbrdf", "camera_fov": camera.fov_deg,
                      "camera_to_world": mi.ScalarTransform4f().look_at(
                          origin=list(camera.origin), target=list(camera.target), up=list(camera.up))})
    params = mi.traverse(b)
    for name, arr in maps.items():
        if name not in _CHANNELS:
            continue
        a = np.asarray(arr, dtype=np.float32)
        a = a[..., None] if a.ndim == 2 else a
        params[name] = _tensor(a[..., :_CHANNELS[name]])
    params.update()
    return b
