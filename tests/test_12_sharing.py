"""Roughness and specular that are really recovered (issue 13): the shared specular basis, the
censored loss, lobe coverage / confidence, and the rou_corr and relight_wide metrics."""
from dataclasses import replace

import numpy as np
import pytest
import trimesh

from mi_svbrdf.evaluation import metrics
from mi_svbrdf.evaluation.errors import relight_wide_lights
from mi_svbrdf.fit.confidence import lobe_coverage, lobe_ratio, material_coverage
from mi_svbrdf.fit.problem import build_problem
from mi_svbrdf.imaging import SaturationRule
from mi_svbrdf.fit.refine import RefineConfig, refine
from mi_svbrdf.fit.sharing import SharedSpecular, SharingConfig, kmeans, material_features
from mi_svbrdf.render import Camera, SVBRDFMaps, load_geometry, trace_gbuffer

#: two-material sphere, 3×3 lights, wrong start: α RMSE with sharing / without must be below this
#: (measured 2026-12-15: 0.020 / 0.258 = 0.08)
SHARING_ALPHA_GAIN = 0.25
#: the same for k_s (measured: 0.080 / 0.166 = 0.48)
SHARING_SPECULAR_GAIN = 0.7
#: specular search on a metal sphere (k_s 0.4, α 0.15): relative k_s and absolute α tolerance of
#: the best probe's means (measured 2026-12-15, lights known: k_s 0.374, α 0.161)
SEARCH_KS_TOL = 0.15
#: the basis' float32 Dr.Jit gradients against the float64 reference, as a fraction of the
#: largest gradient of each parameter (measured 2026-12-17: 4e-5, on the logits, whose c − c̄
#: cancels; 1e-7 on the others)
FLOAT32_GRAD_TOL = 2e-4
SEARCH_ALPHA_TOL = 0.04
#: normals the search keeps against the tilted start's error (measured 2026-12-17: 0.36° / 13.0°)
SEARCH_NORMAL_GAIN = 0.15
#: normals after a 100-iteration polish against the 20-iteration probe alone (measured
#: 2026-12-17: 0.31° / 2.87°, from 13.0° at the start)
POLISH_GAIN = 0.3
#: metal trials on a half-metal sphere started in the diffuse basin: the metal half's mean k_d
#: with the trials against without (measured 2026-12-17: 0.112 / 0.170, truth 0.01), and its
#: mean |k_s error| (0.207 / 0.261)
METAL_KD_GAIN = 0.8
METAL_KS_GAIN = 0.85
#: linear_albedo at the true α and normals, lights known, noise-free frames, ridge 1e-4: largest
#: mean per-channel error of k_d and k_s (measured 0.019 on the metal, 0.011 on the dielectric).
LINEAR_TOL = 0.03
#: polish_lights: bound on the held-back lights' mean error after 150 steps from 0.135 off (measured 0.0054)
POLISH_150 = 0.02
#: polish_lights: the held-back loss after the search falls by at least this factor (measured 2.8)
POLISH_LOSS_FACTOR = 1.8


def two_material_sphere(res=48, intensity=5.0, lights_n=3, ks=(0.35, 0.12), alpha=(0.08, 0.3)):
    """A sphere whose left half is material 0 and right half material 1, under a sparse grid."""
    cam = Camera(width=res, height=res)
    scene = load_geometry(mesh=trimesh.creation.icosphere(subdivisions=4, radius=0.8))
    gb = trace_gbuffer(scene, cam)
    H = W = res
    left = (np.arange(W) < W // 2)[None, :].repeat(H, 0)
    kd = np.where(left[..., None], [0.6, 0.15, 0.1], [0.1, 0.2, 0.5])
    ks_img = np.where(left[..., None], ks[0], ks[1]) * np.ones((H, W, 3))
    a_img = np.where(left, alpha[0], alpha[1])
    gt = SVBRDFMaps.from_images(gb, kd, ks_img, a_img)
    g = np.linspace(-1.0, 1.0, lights_n)
    lights = np.array([[x, y, 2.0] for y in g for x in g])
    return cam, scene, gb, gt, lights, (kd, ks_img, a_img)


def fit_specular(cam, scene, gb, gt, lights, truth, intensity, materials, saturated="censor", iters=600):
    from mi_svbrdf.render import DeferredRenderer
    kd, ks_img, a_img = truth
    imgs = np.clip(DeferredRenderer(scene, gb).render_images(gt, lights, intensity), 0, 1)
    problem = build_problem(scene, cam, imgs, intensity, True, saturation=SaturationRule(mode=saturated))
    start = SVBRDFMaps.from_images(gb, kd, np.full_like(ks_img, 0.2), np.full_like(a_img, 0.5))
    cfg = RefineConfig(iterations=iters, optimize_lights=False, sharing=SharingConfig(materials=materials))
    r = refine(problem, start, lights, cfg, progress=False)
    maps, rec = r.maps, r.record
    out = maps.to_images(gb)
    a = out["roughness"][..., 0] if out["roughness"].ndim == 3 else out["roughness"]
    return (metrics.map_rmse(a, a_img, gb.mask), metrics.map_rmse(out["specular"], ks_img, gb.mask),
            problem.target.saturated_fraction, rec)


def test01_kmeans_is_deterministic_and_separates_materials(rng):
    x = np.concatenate([rng.normal(0, 0.1, (200, 3)), rng.normal(3, 0.1, (100, 3))])
    c1, l1 = kmeans(x, 2, seed=0)
    c2, l2 = kmeans(x, 2, seed=0)
    assert np.array_equal(l1, l2) and np.array_equal(c1, c2)
    assert len(set(l1[:200])) == 1 and len(set(l1[200:])) == 1 and l1[0] != l1[-1]
    # fewer distinct rows than k: the empty clusters are dropped
    c, lab = kmeans(np.zeros((10, 3)), 4)
    assert len(c) == 1 and (lab == 0).all()
    f = material_features(rng.uniform(0, 1, (50, 3)), rng.uniform(0, 1, (50, 3)), rng.uniform(0.05, 1, 50))
    assert f.shape == (50, 5) and np.isfinite(f).all()


def reference_maps(prm: dict, base) -> tuple:
    """The basis' maps in float64 numpy, straight from the formula of :class:`SharedSpecular`
    (no clipping: the test keeps the maps inside their ranges)."""
    b = prm["blend"]
    w = np.exp(b - b.max(0))
    w /= w.sum(0)
    ks = np.exp(w.T @ prm["log_specular"] + prm["res_specular"])
    al = np.exp(w.T @ prm["log_roughness"] + prm["res_roughness"])
    if base is not None:
        ks, al = ks * base[0], al * base[1]
    return ks, al, w


@pytest.mark.parametrize("mode", ["correct", "replace"])
def test02_shared_basis_chain_rule_matches_finite_differences(rng, mode):
    """The Dr.Jit maps and gradients of the basis equal a float64 numpy reference of the same
    formula, whose chain rule is checked against central differences."""
    import mitsuba as mi
    P = 40
    kd = np.concatenate([np.full((20, 3), 0.1), np.full((20, 3), 0.8)])
    sh = SharedSpecular(kd, rng.uniform(0.05, 0.5, (P, 3)), rng.uniform(0.1, 0.6, P),
                        SharingConfig(materials=2, mode=mode), lr=1e-3, beta1=0.5, alpha_range=(0.01, 1.0))
    assert sh.K == 2
    prm = sh.arrays()
    assert prm["blend"].shape == (2, P) and prm["log_specular"].shape == (2, 3)
    if mode == "correct":                     # starts exactly at the given maps
        assert np.allclose(sh.maps(np.float64)[1], np.clip(sh.base[1], 0.01, 1.0), rtol=1e-5)
        prm["log_specular"] = rng.normal(0, 0.1, (2, 3))
        prm["log_roughness"] = rng.normal(0, 0.1, 2)
    prm["blend"] = prm["blend"] + rng.normal(0, 0.3, (2, P))
    prm["res_specular"] = rng.normal(0, 0.1, (P, 3))
    prm["res_roughness"] = rng.normal(0, 0.1, P)
    sh.load_arrays(prm)
    ks, al, w = reference_maps(prm, sh.base)
    assert ks.max() < 1 and al.min() > 0.01          # no clipping inside this test
    got_ks, got_al = sh.maps(np.float64)
    assert np.allclose(got_ks, ks, rtol=1e-5) and np.allclose(got_al, al, rtol=1e-5)
    assert np.allclose(sh.weights(), w, rtol=1e-5, atol=1e-7)
    ts, ta = rng.uniform(0, 1, (P, 3)), rng.uniform(0, 1, P)
    def loss(q):
        k, a, _ = reference_maps(q, sh.base)
        return 0.5 * (np.square(k - ts).sum() + np.square(a - ta).sum())
    gks, gal = ks - ts, al - ta
    qs, qa = gks * ks, gal * al
    ref = {"log_specular": w @ qs, "log_roughness": w @ qa, "res_specular": qs, "res_roughness": qa}
    c = qs @ prm["log_specular"].T + qa[:, None] * prm["log_roughness"][None]
    ref["blend"] = (w.T * (c - (c * w.T).sum(1, keepdims=True))).T
    for k, g in ref.items():                          # the reference chain rule
        for idx in [(0,) * g.ndim, tuple(n - 1 for n in g.shape)]:
            h, q = 1e-6, {x: np.copy(v) for x, v in prm.items()}
            q[k][idx] += h
            up = loss(q)
            q[k][idx] -= 2 * h
            fd = (up - loss(q)) / (2 * h)
            assert abs(fd - g[idx]) <= 1e-6 * max(1.0, abs(fd)), (k, idx, fd, g[idx])
    got = sh.gradients(mi.Color3f(np.ascontiguousarray(gks.T.astype(np.float32))), mi.Float(gal.astype(np.float32)))
    got = sh.as_arrays(got)
    for k, g in ref.items():                          # Dr.Jit (float32) against it
        assert np.abs(got[k] - g).max() <= FLOAT32_GRAD_TOL * np.abs(g).max(), (k, np.abs(got[k] - g).max())
    state = {k: np.copy(v) for k, v in sh.state_dict().items()}
    # the gate: pixels that saw no highlight of their own keep their logits and residuals
    gate = np.zeros(P)
    gate[:5] = 2.0
    sh.set_gate(gate)
    sh.step(gks.astype(np.float32), gal.astype(np.float32))
    after = sh.arrays()
    assert not np.allclose(after["log_specular"], state["s_p_log_specular"])
    for k in ("blend", "res_roughness", "res_specular"):
        moved = np.abs(after[k] - state[f"s_p_{k}"])
        moved = moved.max(0) if k == "blend" else moved.reshape(P, -1).max(1)
        assert (moved[:5] > 0).all() and (moved[5:] == 0).all(), k
    sh.load_state_dict(state)
    assert np.array_equal(sh.arrays()["log_specular"], state["s_p_log_specular"]) and sh.t == 0
    assert np.array_equal(sh.gate, state["s_gate"])


def test03_lobe_ratio_and_coverage():
    p = np.zeros((3, 3))
    n = np.array([[0, 0, 1.0], [0, 0, 1.0], [0, 0, -1.0]])
    alpha = np.array([0.2, 0.2, 0.2])
    cam = np.array([0, 0, 2.0])
    # mirror configuration: the light at the camera puts h on n → D = D_max
    r = lobe_ratio(p, n, alpha, cam, cam)
    assert r[0] == pytest.approx(1.0) and r[2] == 0.0          # facing away: nothing
    # the half maximum: (α²/(α²cos²θ + sin²θ))² = ½  ⇔  tan²θ = α²(√2 − 1)/(1 − α²(√2 − 1))·…
    a2 = 0.04
    c2 = (a2 / np.sqrt(0.5) - 1) / (a2 - 1)                    # cos²θ at the half maximum
    theta = np.arccos(np.sqrt(c2))
    # h tilted by θ from n: the light is mirrored about h from the camera direction (0, 0, 1)
    h = np.array([np.sin(theta), 0, np.cos(theta)])
    for eps, expect in ((-1e-3, 1), (1e-3, 0)):
        t = theta + eps
        h = np.array([np.sin(t), 0, np.cos(t)])
        l = 2 * h * h[2] - np.array([0, 0, 1.0])
        cov = lobe_coverage(p[:1], n[:1], alpha[:1], [100 * l], 100 * np.array([0, 0, 1.0]))
        assert cov[0] == expect, (eps, lobe_ratio(p[:1], n[:1], alpha[:1], 100 * l, [0, 0, 100.0]))
    vis = np.zeros((1, 1))
    assert lobe_coverage(p[:1], n[:1], alpha[:1], [cam], cam, visibility=vis)[0] == 0
    # material coverage: a pixel with no highlight of its own inherits its material's share
    own = np.array([2, 0, 0, 0], np.float32)
    w = np.array([[1, 1, 0, 0], [0, 0, 1, 1]], np.float64)
    assert material_coverage(own, w).tolist() == [0.5, 0.5, 0.0, 0.0]
    assert material_coverage(own, None).tolist() == [1, 0, 0, 0]


def test04_pearson_and_the_relight_wide_grid():
    m = np.ones((4, 4), bool)
    x = np.arange(16, dtype=float).reshape(4, 4)
    assert metrics.pearson(x, 2 * x + 1, m) == pytest.approx(1.0)
    assert metrics.pearson(x, -x, m) == pytest.approx(-1.0)
    assert metrics.pearson(np.ones((4, 4)), x, m) is None
    cam = Camera(width=16, height=16)
    L = relight_wide_lights(cam)
    assert L.shape == (169, 3)
    d = L - np.asarray(cam.origin)
    assert np.allclose(d @ np.asarray(cam.axes()[2]), 0, atol=1e-9)      # in the camera plane
    assert np.abs(d).max() == pytest.approx(2.0)                          # a 4 × 4 square
    assert len(np.unique(np.round(d[:, 0], 6))) == 13


def test05_shared_basis_recovers_alpha_and_ks_where_per_pixel_cannot():
    """Measured (48², 3×3 lights, 600 iterations, start k_s 0.2 / α 0.5, 2026-12-15): α RMSE
    0.258 per pixel → 0.020 shared; k_s RMSE 0.166 → 0.080."""
    setup = two_material_sphere()
    a0, s0, _, _ = fit_specular(*setup, 5.0, materials=0)
    a2, s2, _, rec = fit_specular(*setup, 5.0, materials=2)
    assert rec.sharing is not None and len(rec.sharing["roughness"]) == 2
    assert a2 <= SHARING_ALPHA_GAIN * a0, (a0, a2)
    assert s2 <= SHARING_SPECULAR_GAIN * s0, (s0, s2)


def test06_censored_saturation_beats_dropping_it():
    """Highlights clipped (intensity 10, 4.8% of the lanes saturated): with the saturated
    channels kept as one-sided terms, α and k_s come out closer to the truth than with their
    pixels dropped. Measured 2026-12-15: α RMSE 0.028 censored, 0.058 dropped; k_s 0.108, 0.164."""
    setup = two_material_sphere()
    a_c, s_c, frac, _ = fit_specular(*setup, 10.0, materials=2, saturated="censor")
    a_d, s_d, _, _ = fit_specular(*setup, 10.0, materials=2, saturated="drop")
    assert frac > 0.01
    assert a_c < a_d and s_c < s_d, (a_c, a_d, s_c, s_d)


def test07_result_has_confidence_and_the_new_metrics(tmp_path, capsys):
    """A tiny real fit: confidence.exr is in the result with its documented channels, and the
    summary's errors carry rou_corr and relight_wide; the truth scores relight_wide 0 and
    rou_corr 1 against itself."""
    import dataclasses
    import json
    from mi_svbrdf.fit.run import run_fit
    from mi_svbrdf.evaluation.errors import gt_at_fit_resolution, result_errors
    from mi_svbrdf.fit.latent import LatentConfig
    from mi_svbrdf.fit.pipeline import FitConfig
    from mi_svbrdf.io.exr import read_exr
    from mi_svbrdf.io.scan import load_scan
    from mi_svbrdf.synth.generate import generate_scan
    scan_dir = generate_scan(1, tmp_path / "scan", res=32)
    cfg = FitConfig(init="geometry", known_lights=True, latent=LatentConfig(iterations=0),
                    refine=RefineConfig(iterations=20))
    res, out = run_fit(scan_dir, tmp_path / "result", cfg, progress=False)
    c = read_exr(out / "confidence.exr")
    m = res.mask
    assert c.shape == m.shape + (3,)
    assert (c[~m] == 0).all()
    n_lights = len(res.lights) + 1                    # + the collocated frame
    assert (c[..., 0] >= 0).all() and (c[..., 0] <= n_lights).all() and c[..., 0].max() >= 1
    assert (c[..., 1] >= 0).all() and (c[..., 1] <= 1 + 1e-6).all()
    assert set(np.unique(c[..., 2])) <= {0.0, 1.0}
    und = res.alpha_unsupported                        # the α check ran (a latent fit with a refinement)
    assert und is not None and und.shape == m.shape and not und[~m].any()
    assert np.array_equal(c[..., 2] > 0, m & ((c[..., 0] >= 1) | (c[..., 1] >= 0.1)) & ~und)
    check = json.loads((out / "summary.json").read_text())["alpha_check"]
    assert check["alpha"] == cfg.alpha_check.alpha and abs(check["unsupported"] - und[m].mean()) < 1e-4
    said = capsys.readouterr().out       # the fit says how much of the object B keeps, and what the check found
    assert f"measured or inferred on {100 * (c[..., 2][m] > 0).mean():.0f}% of the object" in said
    assert f"do not support the fitted α on {100 * check['unsupported']:.0f}%" in said
    errors = json.loads((out / "summary.json").read_text())["errors"]
    assert -1 <= errors["rou_corr"] <= 1 and errors["relight_wide"] > 0
    # R counts a pixel's covering frames only where its lobe stands out of the diffuse light
    from mi_svbrdf.fit.confidence import HIGHLIGHT_CONTRAST, confidence_map, lobe_contrast
    from mi_svbrdf.render import DeferredRenderer, SVBRDFMaps, load_geometry, trace_gbuffer
    scene = load_geometry(vertices=res.geometry[0], faces=res.geometry[1])
    gb = trace_gbuffer(scene, res.camera)
    mp = res.maps
    sv = SVBRDFMaps.from_images(gb, mp["diffuse"], mp["specular"], mp["roughness"][..., 0], mp["detail_normal"],
                                np.where(gb.mask[..., None], mp["base_normal"], [0, 0, 1.0]))
    r = DeferredRenderer(scene, gb)
    every = confidence_map(r, sv, res.lights, min_contrast=0.0)[..., 0][gb.mask]
    honest = confidence_map(r, sv, res.lights)[..., 0][gb.mask]
    contrast = lobe_contrast(mp["diffuse"][gb.mask], mp["specular"][gb.mask], mp["roughness"][..., 0][gb.mask])
    assert np.array_equal(honest, np.where(contrast >= HIGHLIGHT_CONTRAST, every, 0)) and every.max() >= 1
    assert not confidence_map(r, sv, res.lights, min_contrast=1e9)[..., 0].any()
    # the truth against itself
    scan = load_scan(scan_dir)
    g = gt_at_fit_resolution(res, scan)
    truth = dict(res.maps, diffuse=g["diffuse"], specular=g["specular"],
                 roughness=np.repeat(g["roughness"], 3, -1), base_normal=g["base_normal"],
                 detail_normal=g["detail_normal"], normal=g["normal"])
    e = result_errors(dataclasses.replace(res, maps=truth), scan)
    assert e["relight_wide"] < 1e-4 and e["rou_corr"] == pytest.approx(1.0, abs=1e-6)


def test08_specular_search_finds_the_basin_of_a_metal():
    """A one-material metal sphere (k_s 0.4, α 0.15) started at the initializer's constants
    (k_s 0.1, α 0.4), lights known: the best probe lands near the truth, and it scores clearly
    below a rough dielectric start."""
    from mi_svbrdf.fit.specular_search import SpecularSearchConfig, search_specular
    from mi_svbrdf.render import DeferredRenderer
    cam, scene, gb, _, lights, (kd, _, _) = two_material_sphere()
    kd = np.full_like(kd, 0.05)
    H, W = kd.shape[:2]
    gt = SVBRDFMaps.from_images(gb, kd, np.full((H, W, 3), 0.4), np.full((H, W), 0.15))
    imgs = np.clip(DeferredRenderer(scene, gb).render_images(gt, lights, 5.0), 0, 1)
    problem = build_problem(scene, cam, imgs, 5.0, True)
    start = SVBRDFMaps.from_images(gb, kd, np.full((H, W, 3), 0.1), np.full((H, W), 0.4))
    res = search_specular(problem, start, lights, 5.0, SpecularSearchConfig(), known_lights=True)
    assert len(res.scores) == 12
    score = {(k, a): s for k, a, s in res.scores}
    assert min(score.values()) < 0.95 * score[(0.04, 0.5)]           # measured: 0.0160 vs 0.0180
    assert abs(res.mean_specular - 0.4) <= SEARCH_KS_TOL * 0.4, res.summary()
    assert abs(res.mean_roughness - 0.15) <= SEARCH_ALPHA_TOL, res.summary()


def tilted_sphere():
    """The two-material sphere under 5×5 known lights, with a start whose normals are tilted by
    about 13° and k_s 0.1 / α 0.4; returns (problem, lights, start, err), err(maps) the mean
    angle of the maps' composed normal to the truth."""
    from mi_svbrdf.model import compose_normal
    from mi_svbrdf.render import DeferredRenderer
    cam, scene, gb, gt, lights, (kd, ks_img, a_img) = two_material_sphere(lights_n=5)
    imgs = np.clip(DeferredRenderer(scene, gb).render_images(gt, lights, 5.0), 0, 1)
    problem = build_problem(scene, cam, imgs, 5.0, True)
    n_true = gb.normals_np()
    tilted = n_true + np.array([0.25, 0.0, 0.0])
    tilted /= np.linalg.norm(tilted, axis=1, keepdims=True)
    start = SVBRDFMaps.from_images(gb, kd, np.full_like(ks_img, 0.1), np.full_like(a_img, 0.4),
                                   base_normal=gb.scatter(tilted))
    err = lambda m: metrics.normal_error_deg(
        gb.scatter(np.asarray(compose_normal(m.base_normal, m.detail_normal)).T), gb.scatter(n_true), gb.mask)
    return problem, lights, start, err


def test09_specular_search_keeps_the_normals_its_best_probe_found():
    """The initializer's normals tilted by about 13°, lights known: the search returns its best
    probe's composed normal as n_b (with a flat n_d), closer to the truth than the start, which
    is what the latent stage then starts from; with ``keep_normals=False`` the start's normals
    come back unchanged. Measured 2026-12-17: 13.0° at the start, 0.36° kept."""
    from mi_svbrdf.fit.specular_search import SpecularSearchConfig, search_specular
    problem, lights, start, err = tilted_sphere()
    cfg = SpecularSearchConfig(specular=(0.15,), roughness=(0.1, 0.3), polish=0)
    kept = search_specular(problem, start, lights, 5.0, cfg, known_lights=True)
    held = search_specular(problem, start, lights, 5.0, replace(cfg, keep_normals=False), known_lights=True)
    e0, e_kept, e_held = err(start), err(kept.maps), err(held.maps)
    assert np.allclose(np.asarray(kept.maps.detail_normal)[2], 1.0)
    assert e_held == pytest.approx(e0, abs=1e-3)
    assert e_kept <= SEARCH_NORMAL_GAIN * e0, (e0, e_kept)


def test10_polish_continues_the_best_probe():
    """Probes cut to 20 iterations leave the tilted normals part-way; ``polish`` continues the
    best probe alone and brings them closer (see POLISH_GAIN)."""
    from mi_svbrdf.fit.specular_search import SpecularSearchConfig, search_specular
    problem, lights, start, err = tilted_sphere()
    cfg = SpecularSearchConfig(specular=(0.15,), roughness=(0.3,), iterations=20, score_last=5, polish=0)
    short = search_specular(problem, start, lights, 5.0, cfg, known_lights=True)
    polished = search_specular(problem, start, lights, 5.0, replace(cfg, polish=100), known_lights=True)
    assert np.allclose(np.asarray(polished.maps.detail_normal)[2], 1.0)
    assert err(polished.maps) <= POLISH_GAIN * err(short.maps), (err(short.maps), err(polished.maps))
    with pytest.raises(ValueError, match="polish"):
        search_specular(problem, start, lights, 5.0, replace(cfg, polish=-1), known_lights=True)


def test11_shared_refinement_is_bit_reproducible():
    """Two identical refinements with the shared basis give identical maps: the basis' sums over
    the pixels are ordered reductions (atomic scatter-adds differed in the 5th digit from run to
    run, measured 2026-12-17)."""
    setup = two_material_sphere(res=64)
    a = fit_specular(*setup, 5.0, materials=6, iters=100)
    b = fit_specular(*setup, 5.0, materials=6, iters=100)
    assert a[0] == b[0] and a[1] == b[1] and a[3].losses == b[3].losses


def test12_metal_trials_move_a_diffuse_looking_metal_into_k_s():
    """Left half a dielectric (k_d orange, k_s 0.04, α 0.5), right half a broad copper-like metal
    (k_d 0.01, k_s (0.7, 0.45, 0.3), α 0.45) under a narrow 5×5 grid, started with the metal's
    colour painted into k_d, lights known: without metal trials the fit stays in that basin; with
    them (SpecularSearchConfig.metal_regions) regions of the metal are converted, and its k_d
    falls and k_s comes closer to the truth, while the dielectric half keeps its maps."""
    from mi_svbrdf.fit.specular_search import SpecularSearchConfig, search_specular
    from mi_svbrdf.render import DeferredRenderer
    cam, scene, gb, _, lights, (kd, _, _) = two_material_sphere(lights_n=5)
    lights = lights * np.array([0.4, 0.4, 1.0])
    H, W = kd.shape[:2]
    left = (np.arange(W) < W // 2)[None, :].repeat(H, 0)
    kd_t = np.where(left[..., None], [0.6, 0.3, 0.15], [0.01, 0.01, 0.01])
    ks_t = np.where(left[..., None], [0.04, 0.04, 0.04], [0.7, 0.45, 0.3])
    gt = SVBRDFMaps.from_images(gb, kd_t, ks_t, np.where(left, 0.5, 0.45))
    imgs = np.clip(DeferredRenderer(scene, gb).render_images(gt, lights, 5.0), 0, 1)
    problem = build_problem(scene, cam, imgs, 5.0, True)
    start = SVBRDFMaps.from_images(gb, np.where(left[..., None], kd_t, [0.5, 0.3, 0.2]), np.full((H, W, 3), 0.04),
                                   np.full((H, W), 0.4))
    # held_back=0: the metal trials alone decide here (the held-back choice has test14)
    cfg = SpecularSearchConfig(specular=(0.04,), roughness=(0.4,), iterations=150, polish=150,
                               metal_features=(1.0, 0.0, 0.0), held_back=0)
    out = {}
    for n in (0, 4):
        res = search_specular(problem, start, lights, 5.0, replace(cfg, metal_regions=n), known_lights=True)
        out[n] = (res, res.maps.to_images(gb))
    metal, diel = gb.mask & ~left, gb.mask & left
    assert out[0][0].metal == [] and any(t["kept"] for t in out[4][0].metal), out[4][0].metal
    kd_of = {n: o["diffuse"][metal].mean() for n, (_, o) in out.items()}
    ks_err = {n: np.abs(o["specular"][metal] - ks_t[metal]).mean() for n, (_, o) in out.items()}
    assert kd_of[4] <= METAL_KD_GAIN * kd_of[0], kd_of
    assert ks_err[4] <= METAL_KS_GAIN * ks_err[0], ks_err
    for k in ("diffuse", "specular"):
        assert np.abs(out[4][1][k][diel] - out[0][1][k][diel]).mean() < 0.01, k
    assert out[4][0].summary()["metal"][0]["held_back"] is None      # no frames held back
    for bad in (dict(metal_regions=-1), dict(metal_iterations=0), dict(metal_diffuse=1.0)):
        with pytest.raises(ValueError, match=next(iter(bad))):
            search_specular(problem, start, lights, 5.0, replace(replace(cfg, metal_regions=4), **bad),
                            known_lights=True)


def test13_grey_specular_prior_gradient_matches_central_differences(rng):
    """RefineConfig.specular_chroma's term: zero for grey k_s, and its k_s gradient (k_d's share
    held) against central differences of its value, to float32 accuracy; on a metal pixel
    (k_d = 0) it is zero."""
    import drjit as dr
    import mitsuba as mi
    from mi_svbrdf.fit.refine import specular_chroma_term
    P = 40
    kd = rng.uniform(0.05, 0.8, (P, 3))
    kd[0] = 0.0                                             # a metal
    ks = rng.uniform(0.02, 0.6, (P, 3))

    def maps(ks_):
        c3 = lambda a: mi.Color3f(np.ascontiguousarray(a.T.astype(np.float32)))
        n = mi.Vector3f(np.zeros(P, np.float32), np.zeros(P, np.float32), np.ones(P, np.float32))
        return SVBRDFMaps(c3(kd), c3(ks_), mi.Float(np.full(P, 0.3, np.float32)), n, n)

    zero = mi.Color3f(np.zeros((3, P), np.float32))
    w = mi.Float(0.5)
    grey, _ = specular_chroma_term(maps(np.repeat(ks[:, :1], 3, 1)), zero, w)
    assert grey == pytest.approx(0.0, abs=1e-9)
    value, g = specular_chroma_term(maps(ks), zero, w)
    g = np.asarray(g).T
    assert value > 0 and np.all(g[0] == 0.0)
    lum_d, lum_s = kd.mean(1), ks.mean(1)
    share = lum_d / (lum_d + lum_s + 1e-6)                 # held, as in the term

    def value_np(ks_):
        ls = np.log(ks_ + 1e-3)
        d = ls - ls.mean(1, keepdims=True)
        return 0.5 * np.mean(share * (d ** 2).sum(1))
    assert value == pytest.approx(value_np(ks), rel=1e-5)
    h = 1e-6
    for p, c in [(1, 0), (5, 2), (17, 1), (39, 0)]:
        e = np.zeros_like(ks)
        e[p, c] = h
        fd = (value_np(ks + e) - value_np(ks - e)) / (2 * h)
        assert g[p, c] == pytest.approx(fd, rel=2e-3, abs=1e-7), (p, c)
    dr.eval()


def test14_held_back_frames_decide_between_the_search_and_the_plain_start():
    """A one-material sphere with a sharp highlight (k_s 0.3, α 0.05) under 5×5 lights (known,
    so held-back frames are scored under their true lights): when the only candidate is a broad
    lobe (0.4, 0.5), the plain start at the truth wins on the held-back frames and is kept; when
    the plain start is the broad lobe and the candidates hold the truth, the search's pick is
    kept. Either way the returned α is the sharp one."""
    from mi_svbrdf.fit.held_back import held_back_frames
    from mi_svbrdf.fit.specular_search import SpecularSearchConfig, search_specular
    from mi_svbrdf.render import DeferredRenderer
    cam, scene, gb, _, lights, (kd, _, _) = two_material_sphere(lights_n=5)
    H, W = kd.shape[:2]
    kd = np.full_like(kd, 0.3)
    gt = SVBRDFMaps.from_images(gb, kd, np.full((H, W, 3), 0.3), np.full((H, W), 0.05))
    imgs = np.clip(DeferredRenderer(scene, gb).render_images(gt, lights, 5.0), 0, 1)
    problem = build_problem(scene, cam, imgs, 5.0, True)
    assert list(held_back_frames(problem, 4)) == [2, 6, 10, 14, 18, 22]
    assert held_back_frames(problem, 0) is None
    sharp = SVBRDFMaps.from_images(gb, kd, np.full((H, W, 3), 0.3), np.full((H, W), 0.05))
    broad = SVBRDFMaps.from_images(gb, kd, np.full((H, W, 3), 0.4), np.full((H, W), 0.5))
    cfg = SpecularSearchConfig(iterations=60, polish=60, decision_polish=60, materials=1)
    plain_wins = search_specular(problem, sharp, lights, 5.0, replace(cfg, specular=(0.4,), roughness=(0.5,)),
                                 known_lights=True)
    search_wins = search_specular(problem, broad, lights, 5.0, replace(cfg, specular=(0.3,), roughness=(0.05,)),
                                  known_lights=True)
    d1, d2 = plain_wins.held_back, search_wins.held_back
    assert d1["kept"] == "plain" and d1["plain"] < d1["search"], d1
    assert plain_wins.roughness == pytest.approx(0.05) and plain_wins.specular == pytest.approx(0.3)
    assert d2["kept"] == "search" and d2["search"] < d2["plain"], d2
    for res in (plain_wins, search_wins):
        assert res.mean_roughness < 0.1, res.summary()
    assert plain_wins.summary()["held_back"]["frames"] == [2, 6, 10, 14, 18, 22]
    # a tie within the per-frame noise keeps the search; a consistent gain switches
    from mi_svbrdf.fit.held_back import paired_gain
    gain, noise = paired_gain([0.101, 0.099, 0.103, 0.097], [0.1, 0.1, 0.1, 0.1])
    assert abs(gain) <= 2.0 * noise
    gain, noise = paired_gain([0.12, 0.13, 0.125, 0.118], [0.1, 0.1, 0.101, 0.099])
    assert gain > 2.0 * noise
    with pytest.raises(ValueError, match="held_back"):
        search_specular(problem, sharp, lights, 5.0, replace(cfg, held_back=1), known_lights=True)


def _one_material_sphere(kd, ks, alpha, res=48, lights_n=5, intensity=5.0):
    """A sphere of one material under a narrow grid near the camera (lights known)."""
    from mi_svbrdf.render import DeferredRenderer
    cam, scene, gb, _, lights, _ = two_material_sphere(res=res, lights_n=lights_n)
    lights = lights * np.array([0.4, 0.4, 1.0])
    H, W = gb.mask.shape
    kd_t, ks_t = np.broadcast_to(kd, (H, W, 3)).copy(), np.broadcast_to(ks, (H, W, 3)).copy()
    gt = SVBRDFMaps.from_images(gb, kd_t, ks_t, np.full((H, W), alpha))
    imgs = np.clip(DeferredRenderer(scene, gb).render_images(gt, lights, intensity), 0, 1)
    return cam, scene, gb, lights, imgs, kd_t, ks_t


@pytest.mark.parametrize("kind", ["metal", "dielectric"])
def test15_linear_albedo_solves_kd_and_ks_from_the_frames(kind):
    """At the true α and normals, :func:`linear_albedo` recovers a copper-like metal's coloured
    k_s (and its k_d near 0) and a dielectric's k_d from a start that has them swapped
    (k_d 0.3, k_s 0.04), within LINEAR_TOL per channel, with a ridge of 1e-4. Under lights this
    close to the camera the two terms are nearly collinear: the default ridge (0.05) stays near
    the start (measured: the metal's k_s 0.13 instead of 0.7), so it is a damped step there.
    Frames out of the loss (held back) do not count: spoiling one changes nothing."""
    from mi_svbrdf.fit.held_back import with_frames_held_back
    from mi_svbrdf.fit.specular_search import linear_albedo
    kd, ks = ((0.01, 0.01, 0.01), (0.7, 0.45, 0.3)) if kind == "metal" else ((0.6, 0.3, 0.15), (0.04,) * 3)
    cam, scene, gb, lights, imgs, kd_t, ks_t = _one_material_sphere(kd, ks, 0.3)
    problem = build_problem(scene, cam, imgs, 5.0, True)
    H, W = gb.mask.shape
    start = SVBRDFMaps.from_images(gb, np.full((H, W, 3), 0.3), np.full((H, W, 3), 0.04), np.full((H, W), 0.5))
    out = linear_albedo(problem, start, lights, 5.0, 0.3, ridge=1e-4).to_images(gb)
    m = gb.mask
    err_kd = np.abs(out["diffuse"][m] - kd_t[m]).mean(0)
    err_ks = np.abs(out["specular"][m] - ks_t[m]).mean(0)
    assert err_kd.max() < LINEAR_TOL and err_ks.max() < LINEAR_TOL, (err_kd, err_ks)
    spoiled = imgs.copy()
    spoiled[3] = np.clip(spoiled[3] * 3.0 + 0.1, 0, 1)
    held = np.array([3])
    a = linear_albedo(with_frames_held_back(build_problem(scene, cam, imgs, 5.0, True), held), start, lights, 5.0, 0.3)
    b = linear_albedo(with_frames_held_back(build_problem(scene, cam, spoiled, 5.0, True), held), start, lights, 5.0,
                      0.3)
    assert np.array_equal(np.asarray(a.specular), np.asarray(b.specular))
    assert np.array_equal(np.asarray(a.diffuse), np.asarray(b.diffuse))



def test16_all_frames_polish_refines_the_kept_start_on_every_frame():
    """SpecularSearchConfig.all_frames_polish: the probes and polishes never see the held-back
    frames, so dimming those frames leaves the search's maps unchanged to the bit (the decision
    being the same); with an all-frames polish after the decision, the kept start is refined on
    them too and the maps change. A negative count is refused."""
    from mi_svbrdf.fit.held_back import held_back_frames
    from mi_svbrdf.fit.specular_search import SpecularSearchConfig, search_specular
    from mi_svbrdf.render import DeferredRenderer
    cam, scene, gb, _, lights, (kd, _, _) = two_material_sphere(lights_n=5)
    H, W = kd.shape[:2]
    kd = np.full_like(kd, 0.3)
    gt = SVBRDFMaps.from_images(gb, kd, np.full((H, W, 3), 0.3), np.full((H, W), 0.08))
    imgs = np.clip(DeferredRenderer(scene, gb).render_images(gt, lights, 5.0), 0, 1)
    dimmed = imgs.copy()
    held = held_back_frames(build_problem(scene, cam, imgs, 5.0, True), 4)
    dimmed[held] *= 0.8
    start = SVBRDFMaps.from_images(gb, kd * 2.0, np.full((H, W, 3), 0.02), np.full((H, W), 0.8))
    cfg = SpecularSearchConfig(specular=(0.3,), roughness=(0.08,), iterations=30, polish=30, materials=1,
                               refit=False)
    out = {}
    for n in (0, 30):
        for name, im in (("same", imgs), ("dimmed", dimmed)):
            res = search_specular(build_problem(scene, cam, im, 5.0, True), start, lights, 5.0,
                                  replace(cfg, all_frames_polish=n), known_lights=True)
            assert res.held_back["kept"] == "search", res.held_back
            out[n, name] = np.asarray(res.maps.specular).tobytes() + np.asarray(res.maps.diffuse).tobytes()
    assert out[0, "same"] == out[0, "dimmed"]
    assert out[30, "same"] != out[30, "dimmed"]
    with pytest.raises(ValueError, match="all_frames_polish"):
        search_specular(build_problem(scene, cam, imgs, 5.0, True), start, lights, 5.0,
                        replace(cfg, all_frames_polish=-1), known_lights=True)


def test17_refit_decides_on_the_split_then_fits_the_winner_on_every_frame():
    """SpecularSearchConfig.refit: the held-back frames decide (on short polishes of the split),
    then the winner's probe and polish run again on all frames from the light search's lights.
    With one candidate and the search kept, that is to the bit the search without held-back
    frames; the decision is recorded and made on ``decision_polish`` iterations (another count,
    another held-back loss). A negative count is refused."""
    from mi_svbrdf.fit.specular_search import SpecularSearchConfig, search_specular
    from mi_svbrdf.render import DeferredRenderer
    cam, scene, gb, _, lights, (kd, _, _) = two_material_sphere(lights_n=5)
    H, W = kd.shape[:2]
    kd = np.full_like(kd, 0.3)
    gt = SVBRDFMaps.from_images(gb, kd, np.full((H, W, 3), 0.3), np.full((H, W), 0.08))
    imgs = np.clip(DeferredRenderer(scene, gb).render_images(gt, lights, 5.0), 0, 1)
    start = SVBRDFMaps.from_images(gb, kd * 2.0, np.full((H, W, 3), 0.02), np.full((H, W), 0.8))
    cfg = SpecularSearchConfig(specular=(0.3,), roughness=(0.08,), iterations=30, polish=30, materials=1)

    def run(**kw):
        return search_specular(build_problem(scene, cam, imgs, 5.0, True), start, lights, 5.0, replace(cfg, **kw),
                               known_lights=True)
    maps = lambda r: b"".join(np.asarray(x).tobytes() for x in (r.maps.diffuse, r.maps.specular, r.maps.roughness,
                                                                r.maps.base_normal))
    plain = run(held_back=0)
    refit = run(refit=True, decision_polish=10)
    split = run(refit=False)
    assert plain.held_back is None and refit.held_back["kept"] == "search", refit.held_back
    assert maps(refit) == maps(plain)
    assert maps(split) != maps(plain)
    other = run(refit=True, decision_polish=20)
    assert other.held_back["search"] != refit.held_back["search"]
    assert maps(other) == maps(refit)
    with pytest.raises(ValueError, match="decision_polish"):
        run(refit=True, decision_polish=-1)
    # the held-back frames' searched lights are polished before the decision (decision_light_polish,
    # 150 by default): known lights are used as they are, unknown ones scored after the polish differ
    assert run(refit=True, decision_polish=10, decision_light_polish=0).held_back == refit.held_back
    unknown = {}
    for steps in (0, 150):
        unknown[steps] = search_specular(build_problem(scene, cam, imgs, 5.0, True), start, lights, 5.0,
                                         replace(cfg, refit=True, decision_polish=10, iterations=5, polish=5,
                                                 decision_light_polish=steps)).held_back
    assert unknown[0]["search"] != unknown[150]["search"] and unknown[0]["frames"] == unknown[150]["frames"]
    with pytest.raises(ValueError, match="decision_light_polish"):
        run(refit=True, decision_light_polish=-1)


def test18_held_back_frames_decide_whether_the_refinement_moves_the_lights():
    """:func:`decide_light_motion`: a sphere at its true maps, but every light of the start 0.5
    off in x (lights unknown). Held at the wrong lights, the refinement can only bend the maps to
    them, so the held-back frames (their lights searched for each trial's maps) prefer the trial
    that moved the lights, by far more than the paired noise: the lights move. Started at the
    true lights, the held trial is the better one and is kept when no margin is asked. The record names
    the held-back frames and both mean losses; bad settings are refused by name."""
    from mi_svbrdf.fit.held_back import held_back_frames
    from mi_svbrdf.fit.refine import decide_light_motion
    from mi_svbrdf.render import DeferredRenderer
    cam, scene, gb, gt, lights, _ = two_material_sphere(lights_n=5)
    imgs = np.clip(DeferredRenderer(scene, gb).render_images(gt, lights, 5.0), 0, 1)
    problem = build_problem(scene, cam, imgs, 5.0, True)
    wrong = lights + np.array([0.5, 0.0, 0.0])
    cfg = RefineConfig(iterations=200, light_trial=60, sharing=SharingConfig(materials=2))
    move, rec = decide_light_motion(problem, gt, wrong, cfg, 4, intensity=5.0)
    assert move and rec["lights"] == "free", rec
    assert rec["frames"] == [int(i) for i in held_back_frames(problem, 4)] and rec["iterations"] == 60
    assert rec["free"] < rec["held"] and -rec["gain"] > 2.0 * rec["noise"], rec
    # at the true lights, moving them can only drift: the held trial is lower on the held-back
    # frames (measured: 0.0022 against 0.0028), and with no margin asked (z 0) the lights are held
    move, rec = decide_light_motion(problem, gt, lights, replace(cfg, light_trial_z=0.0), 4, intensity=5.0)
    assert not move and rec["lights"] == "held" and rec["held"] < rec["free"], rec
    # with no frame to hold back, nothing is decided and the lights move
    assert decide_light_motion(problem, gt, wrong, cfg, 0, intensity=5.0) == (True, None)
    with pytest.raises(ValueError, match="light_trial_z"):
        decide_light_motion(problem, gt, wrong, replace(cfg, light_trial_z=-1.0), 4)
    with pytest.raises(ValueError, match="light_trial"):
        decide_light_motion(problem, gt, wrong, replace(cfg, light_trial=0), 4)


def test19_the_held_back_frames_searched_lights_are_polished_towards_the_truth():
    """:func:`polish_lights`: the held-back frames' lights, 0.135 off on average (seeded), come to
    within POLISH_150 of the truth in 150 steps at the true maps (measured 0.0054) and closer
    still in 300 (0.0006); 0 steps returns them unchanged. Their held-back loss after the search
    falls by POLISH_LOSS_FACTOR or more with the polish (measured 0.00103 → 0.00037)."""
    from mi_svbrdf.fit.held_back import held_back_frames, held_back_loss, polish_lights
    from mi_svbrdf.render import DeferredRenderer
    cam, scene, gb, gt, lights, _ = two_material_sphere(lights_n=5)
    imgs = np.clip(DeferredRenderer(scene, gb).render_images(gt, lights, 5.0), 0, 1)
    problem = build_problem(scene, cam, imgs, 5.0, True)
    held = held_back_frames(problem, 4)
    off = lights[held] + np.random.default_rng(0).normal(0, 0.1, (len(held), 3))
    err = lambda x: float(np.linalg.norm(x - lights[held], axis=1).mean())
    assert np.array_equal(polish_lights(problem, held, gt, off, 5.0, 0), off)
    e150 = err(polish_lights(problem, held, gt, off, 5.0, 150))
    e300 = err(polish_lights(problem, held, gt, off, 5.0, 300))
    assert e150 < POLISH_150 < err(off) and e300 < e150, (err(off), e150, e300)
    searched = held_back_loss(problem, held, gt, 5.0, False, lights).mean()
    polished = held_back_loss(problem, held, gt, 5.0, False, lights, light_polish=150).mean()
    assert polished * POLISH_LOSS_FACTOR < searched, (searched, polished)


def test18_confidence_counts_only_lobes_that_stand_out_of_the_diffuse_light():
    """A covered lobe is a measurement in confidence.exr only where its peak adds at least
    HIGHLIGHT_CONTRAST of the diffuse light: a glossy dielectric's faint broad lobe (k_s 0.05 over
    α 0.7 on k_d 0.5) does not count, the same k_s on α 0.1 does, and so does a metal's broad lobe."""
    from mi_svbrdf.fit.confidence import HIGHLIGHT_CONTRAST, lobe_contrast
    kd = np.array([[0.5] * 3, [0.5] * 3, [0.02] * 3, [0.0] * 3])
    ks = np.array([[0.05] * 3, [0.05] * 3, [0.8, 0.5, 0.4], [0.04] * 3])
    alpha = np.array([0.7, 0.1, 0.4, 0.5])
    c = lobe_contrast(kd, ks, alpha)
    np.testing.assert_allclose(c, [0.05 / (4 * 0.49 * 0.5), 0.05 / (4 * 0.01 * 0.5),
                                   (1.7 / 3) / (4 * 0.16 * 0.02), 0.04 / (4 * 0.25 * 1e-3)], rtol=1e-5)
    assert (c >= HIGHLIGHT_CONTRAST).tolist() == [False, True, True, True]
