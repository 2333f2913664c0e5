"""The ``svbrdf`` BSDF plugin: eval against the reference, sampling (chi²), AD-exposed maps, XML."""
import os

import numpy as np
import pytest

import drjit as dr
import mitsuba as mi
from mitsuba.chi2 import BSDFAdapter, ChiSquareTest, SphericalDomain

import mi_svbrdf
from mi_svbrdf.bsdfs import svbrdf_from_maps
from mi_svbrdf.render import Camera
from mi_svbrdf.model import numpy_ref as ref

RTOL_EVAL = 1e-4
ROOT = os.path.join(os.path.dirname(__file__), "..")


def camera_bsdf(cam: Camera, maps: dict):
    return svbrdf_from_maps(cam, maps)


def make_si(p, ng, v):
    n = len(p)
    si = dr.zeros(mi.SurfaceInteraction3f, n)
    si.p = mi.Point3f(np.ascontiguousarray(p.T.astype(np.float32)))
    si.n = mi.Normal3f(np.ascontiguousarray(ng.T.astype(np.float32)))
    si.sh_frame = mi.Frame3f(si.n)
    si.wi = si.sh_frame.to_local(mi.Vector3f(np.ascontiguousarray(v.T.astype(np.float32))))
    return si


def test01_register_is_idempotent_and_needs_ad_variant():
    mi_svbrdf.register()
    mi_svbrdf.register()
    assert isinstance(mi.load_dict({"type": "svbrdf"}), mi.BSDF)


def test02_eval_matches_reference_with_camera_lookup(rng):
    cam = Camera(fov_deg=50, width=12, height=8)
    H, W = cam.height, cam.width
    kd = rng.uniform(0, 0.7, (H, W, 3))
    ks = rng.uniform(0, 1, (H, W, 3)) * (1 - kd)
    a = rng.uniform(0.05, 1.0, (H, W, 1))
    nd = ref.normalize(np.concatenate([rng.normal(0, 0.4, (H, W, 2)), np.ones((H, W, 1))], -1))
    nb = ref.normalize(rng.normal(size=(H, W, 3)) + [0, 0, 1.5])
    bsdf = camera_bsdf(cam, dict(diffuse=kd, specular=ks, roughness=a, detail_normal=nd, base_normal=nb))
    # points on random pixel-centre rays, at random depths
    n = 3000
    rows, cols = rng.integers(0, H, n), rng.integers(0, W, n)
    dirs = cam.pixel_directions()[rows, cols]
    p = np.asarray(cam.origin) + dirs * rng.uniform(1.0, 3.0, (n, 1))
    ng = ref.normalize(rng.normal(size=(n, 3)) + [0, 0, 2.0])
    v = ref.normalize(np.asarray(cam.origin) - p)
    w = ref.normalize(rng.normal(size=(n, 3)) + [0, 0, 1.0])
    si = make_si(p, ng, v)
    wo = si.sh_frame.to_local(mi.Vector3f(np.ascontiguousarray(w.T.astype(np.float32))))
    got = np.asarray(bsdf.eval(mi.BSDFContext(), si, wo)).T
    nref = ref.compose(nb[rows, cols], nd[rows, cols])
    # pixel value with I = d² = 1 at the light: eval = f · max(n·w, 0)
    exp = ref.pixel_value(p, np.asarray(cam.origin), p + w, nref, kd[rows, cols], ks[rows, cols],
                          a[rows, cols, 0], 1.0)
    nw, nv = np.sum(nref * w, -1), np.sum(nref * v, -1)
    ok = (np.abs(nw) > 1e-3) & (np.abs(nv) > 1e-3) & (np.sum(ng * w, -1) > 1e-3) & (np.sum(ng * v, -1) > 1e-3)
    big = ok[:, None] & (np.abs(exp) > 1e-6)
    assert big.sum() > 2000
    rel = np.abs(got - exp)[big] / np.abs(exp)[big]
    assert rel.max() <= RTOL_EVAL, f"max relative error {rel.max():.3g}"


@pytest.mark.parametrize("alpha", [0.05, 0.3, 0.8])
def test03_sample_matches_pdf_chi2(alpha):
    nd = ref.normalize(np.array([0.25, -0.15, 1.0]))
    bsdf = {"type": "svbrdf", "diffuse": {"type": "rgb", "value": [0.5, 0.4, 0.3]},
            "specular": {"type": "rgb", "value": [0.3, 0.3, 0.3]}, "roughness": alpha,
            "detail_normal": {"type": "rgb", "value": nd.tolist()}}
    wi = ref.normalize(np.array([0.3, 0.2, 0.9]))
    sample_func, pdf_func = BSDFAdapter("svbrdf", bsdf, wi=wi.tolist())
    chi2 = ChiSquareTest(domain=SphericalDomain(), sample_func=sample_func, pdf_func=pdf_func,
                         sample_dim=3, res=121, ires=8)
    assert chi2.run(), chi2.messages


def _random_local(rng, n):
    return ref.normalize(rng.normal(size=(n, 3)) + [0, 0, 1.2])


def test04_eval_pdf_agrees_and_reciprocity(rng):
    bsdf = mi.load_dict({"type": "svbrdf", "diffuse": 0.4, "specular": 0.3, "roughness": 0.25,
                         "detail_normal": {"type": "rgb", "value": ref.normalize(np.array([0.2, 0.1, 1])).tolist()}})
    n = 2000
    a, b = _random_local(rng, n), _random_local(rng, n)
    ctx = mi.BSDFContext()

    def si_with(wi):
        si = dr.zeros(mi.SurfaceInteraction3f, n)
        si.sh_frame = mi.Frame3f(mi.Vector3f(0, 0, 1))
        si.n = mi.Normal3f(0, 0, 1)
        si.wi = mi.Vector3f(np.ascontiguousarray(wi.T.astype(np.float32)))
        return si
    vec = lambda x: mi.Vector3f(np.ascontiguousarray(x.T.astype(np.float32)))
    e1, p1 = bsdf.eval_pdf(ctx, si_with(a), vec(b))
    np.testing.assert_allclose(np.asarray(e1), np.asarray(bsdf.eval(ctx, si_with(a), vec(b))), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(p1), np.asarray(bsdf.pdf(ctx, si_with(a), vec(b))), rtol=1e-6)
    # reciprocity: f(a, b) = f(b, a), i.e. eval(a→b)/cos(b) = eval(b→a)/cos(a) about n
    nvec = ref.normalize(np.array([0.2, 0.1, 1.0]))
    ca, cb = a @ nvec, b @ nvec
    e2 = np.asarray(bsdf.eval(ctx, si_with(b), vec(a)))
    ok = (ca > 1e-2) & (cb > 1e-2)
    assert ok.sum() > 1000
    np.testing.assert_allclose((np.asarray(e1) / cb)[:, ok], (e2 / ca)[:, ok], rtol=2e-4)


#: The model as specified has no (1 − F) weighting of the diffuse lobe, so it is energy-conserving
#: only away from grazing: with k_d + k_s = 1 the measured directional albedo stays ≤ 1 up to a
#: view angle of 40° (1.002 at 45° for k_s = 0.04, α = 0.05) and exceeds it further towards grazing
#: (e.g. 1.31 at 80° for k_s = 0.04, α = 0.05).
ALBEDO_MAX_ANGLE_DEG = 40


@pytest.mark.parametrize("kd,ks", [(0.96, 0.04), (0.5, 0.5), (0.0, 1.0)])
def test05_directional_albedo_at_most_one(kd, ks):
    n = 2 ** 18
    sampler = mi.load_dict({"type": "independent"})
    for alpha in (0.05, 0.3, 1.0):
        bsdf = mi.load_dict({"type": "svbrdf", "diffuse": kd, "specular": ks, "roughness": alpha})
        for theta in (0.0, 30.0, ALBEDO_MAX_ANGLE_DEG):
            t = np.radians(theta)
            si = dr.zeros(mi.SurfaceInteraction3f, n)
            si.wi = mi.Vector3f(float(np.sin(t)), 0.0, float(np.cos(t)))
            sampler.seed(7, n)
            _, w = bsdf.sample(mi.BSDFContext(), si, sampler.next_1d(), sampler.next_2d())
            wv = np.asarray(w[0])
            mean, sem = wv.mean(), wv.std() / np.sqrt(n)
            assert mean <= 1.0 + 4 * sem + 1e-3, f"albedo {mean:.4f} at {theta}°, alpha {alpha}"
            assert mean > 0.25


def test06_traverse_exposes_every_map_differentiably():
    params = mi.traverse(mi.load_dict({"type": "svbrdf"}))
    for k in ("diffuse", "specular", "roughness", "detail_normal", "base_normal"):
        assert k in params and not (params.flags(k) & mi.ParamFlags.NonDifferentiable.value)


def test07_gradient_flows_to_maps():
    bsdf = mi.load_dict({"type": "svbrdf", "diffuse": 0.3, "roughness": 0.4})
    params = mi.traverse(bsdf)
    dr.enable_grad(params["diffuse"])
    params.update()
    si = dr.zeros(mi.SurfaceInteraction3f, 1)
    si.wi = mi.Vector3f(0, 0, 1)
    val = bsdf.eval(mi.BSDFContext(), si, mi.Vector3f(0, 0.6, 0.8))
    dr.backward(val[0])
    g = np.asarray(dr.grad(params["diffuse"])).ravel()
    np.testing.assert_allclose(g, [0.8 / np.pi, 0, 0], rtol=1e-5, atol=1e-7)


def test08_bad_input_is_named(tmp_path):
    with pytest.raises(Exception, match="diffuse.*not found"):
        mi.load_dict({"type": "svbrdf", "diffuse": str(tmp_path / "missing.exr")})
    bad = tmp_path / "bad.exr"
    bad.write_bytes(b"not an exr")
    with pytest.raises(Exception, match="specular"):
        mi.load_dict({"type": "svbrdf", "specular": str(bad)})
    with pytest.raises(Exception, match="roughness.*negative"):
        mi.load_dict({"type": "svbrdf", "roughness": -0.5})
