"""The reflectance model (mi_svbrdf.model) against its numpy twin (mi_svbrdf.model.numpy_ref)
and the shared vectors."""
import json
import os

import numpy as np
import pytest

import mitsuba as mi

from mi_svbrdf.model import compose_normal, local_frame, shade_point_light
from mi_svbrdf.model import numpy_ref as ref
from conftest import SHARED

#: float32 Dr.Jit against the float64 references
RTOL_RANDOM = 1e-4        # the bound on random configurations
RTOL_VECTORS = 1e-3       # the reference vectors' README: about 1e-3 relative in float32
ATOL = 1e-6


def V(a):
    return mi.Vector3f(np.ascontiguousarray(np.asarray(a, dtype=np.float32).T))


def C(a):
    return mi.Color3f(np.ascontiguousarray(np.asarray(a, dtype=np.float32).T))


def random_config(rng, n):
    """Random shading configurations, including grazing views and tilted detail normals."""
    p = rng.uniform(-0.5, 0.5, (n, 3))
    cam = np.array([0.0, 0.0, 2.0]) + rng.normal(0, 0.05, (n, 3))
    light = np.stack([rng.uniform(-1.5, 1.5, n), rng.uniform(-1.5, 1.5, n), rng.uniform(1.0, 3.0, n)], 1)
    # base normals: half of them near-grazing w.r.t. the view
    nb = ref.normalize(rng.normal(size=(n, 3)) + np.array([0, 0, 1.0]))
    v = ref.normalize(cam - p)
    graze = rng.random(n) < 0.5
    t = ref.normalize(np.cross(v, rng.normal(size=(n, 3))))
    nb[graze] = ref.normalize(t[graze] + v[graze] * rng.uniform(0.02, 0.2, (graze.sum(), 1)))
    nd = ref.normalize(np.concatenate([rng.normal(0, 0.35, (n, 2)), np.ones((n, 1))], 1))
    kd = rng.uniform(0, 0.7, (n, 3))
    ks = rng.uniform(0, 1, (n, 3)) * (1 - kd)
    rough = rng.uniform(0.0, 1.1, n)
    return p, cam, light, nb, nd, kd, ks, rough


def test01_eval_matches_numpy_reference(rng):
    p, cam, light, nb, nd, kd, ks, rough = random_config(rng, 4000)
    n_ref = ref.compose(nb, nd)
    expected = ref.pixel_value(p, cam, light, n_ref, kd, ks, rough, 5.0)
    n = compose_normal(V(nb), V(nd))
    got = np.asarray(shade_point_light(V(p), V(cam), V(light), n, C(kd), C(ks),
                                       mi.Float(rough.astype(np.float32)), 5.0)).T
    np.testing.assert_allclose(np.asarray(n).T, n_ref, atol=2e-6)
    # the relative bound applies where the value is not a cancellation near the terminator
    nw = np.sum(n_ref * ref.normalize(light - p), -1)
    nv = np.sum(n_ref * ref.normalize(cam - p), -1)
    ok = (np.abs(nw) > 1e-3) & (np.abs(nv) > 1e-3)
    err = np.abs(got - expected)[ok] / np.maximum(np.abs(expected[ok]), 1e-12)
    big = np.abs(expected[ok]) > 1e-6
    assert ok.sum() > 3500 and (nv < 0.2).sum() > 500   # grazing views are really covered
    assert err[big].max() <= RTOL_RANDOM, f"max relative error {err[big].max():.3g}"
    assert np.abs(got - expected).max() <= ATOL * 10 + RTOL_RANDOM * np.abs(expected).max()


def test02_shared_reference_vectors():
    path = os.path.join(SHARED, "data", "reference_vectors", "ggx_point_light.json")
    if not os.path.exists(path):
        pytest.skip("../shared/data/reference_vectors not present")
    cases = json.load(open(path))["cases"]
    assert len(cases) == 300
    A = lambda k: np.array([c[k] for c in cases], dtype=np.float64)
    n = compose_normal(V(A("base_normal")), V(A("detail_normal")))
    val = shade_point_light(V(A("p")), V(A("camera")), V(A("light")), n, C(A("diffuse")),
                            C(A("specular")), mi.Float(A("roughness").astype(np.float32)),
                            mi.Float(A("intensity").astype(np.float32)))
    got, exp = np.asarray(val).T, A("expected_value")
    np.testing.assert_allclose(np.asarray(n).T, A("expected_normal"), atol=1e-5)
    np.testing.assert_allclose(got, exp, rtol=RTOL_VECTORS, atol=ATOL)
    back = np.array([c["back_facing"] for c in cases])
    assert back.any() and (got[back] == 0).all()


def test03_frame_orthonormal_and_perpendicular_to_x(rng):
    nb = ref.normalize(rng.normal(size=(1000, 3)))
    nb[:4] = [[1, 0, 0], [-1, 0, 0], [1, 1e-6, 0], [0, 0, 1]]
    nb = ref.normalize(nb)
    x, y, z = (np.asarray(a).T for a in local_frame(V(nb)))
    for a in (x, y, z):
        np.testing.assert_allclose(np.linalg.norm(a, axis=1), 1.0, atol=1e-5)
    for a, b in ((x, y), (y, z), (x, z)):
        assert np.abs(np.sum(a * b, 1)).max() < 1e-5
    assert np.abs(y[:, 0]).max() < 1e-5, "y must be perpendicular to (1,0,0)"
    np.testing.assert_allclose(np.cross(z, x), y, atol=1e-5)     # right-handed
    rx, ry, rz = ref.frame(nb)
    np.testing.assert_allclose(x[4:], rx[4:], atol=1e-5)


def test04_flat_detail_normal_gives_base_normal(rng):
    nb = ref.normalize(rng.normal(size=(500, 3)))
    nb[0] = [1, 0, 0]
    nb[1] = [-1, 0, 0]
    n = np.asarray(compose_normal(V(nb), V(np.tile([0, 0, 1.0], (500, 1))))).T
    np.testing.assert_allclose(n, nb, atol=1e-6)


def test05_degenerate_frame_uses_y_fallback():
    x, y, z = (np.asarray(a).T for a in local_frame(V([[1, 0, 0], [-1, 0, 0]])))
    assert np.all(np.isfinite(x)) and np.all(np.isfinite(y))
    np.testing.assert_allclose(x, [[0, 1, 0], [0, 1, 0]], atol=1e-7)
    np.testing.assert_allclose(y, [[0, 0, 1], [0, 0, -1]], atol=1e-7)


def test06_numpy_collocated_shading_matches_the_model(rng):
    """The numpy twin's collocated shading (the learned initializer's) is the model with the
    light at the camera, at unit intensity."""
    p, cam, _, nb, _, kd, ks, rough = random_config(rng, 4000)
    cam = np.array([0.0, 0.0, 2.0])
    got = ref.collocated_shading(nb, p, cam, kd, ks, rough)
    cams = np.broadcast_to(cam, p.shape)
    expected = ref.pixel_value(p, cams, cams, nb, kd, ks, rough, 1.0)
    np.testing.assert_allclose(got, expected, rtol=1e-9, atol=1e-12)
    model = np.asarray(shade_point_light(V(p), V(cams), V(cams), V(nb), C(kd), C(ks),
                                         mi.Float(rough.astype(np.float32)), 1.0)).T
    big = np.abs(expected) > 1e-6
    err = np.abs(model - expected)[big] / np.abs(expected[big])
    assert big.sum() > 2000 and err.max() <= RTOL_RANDOM, f"max relative error {err.max():.3g}"
