"""The α check (mi_svbrdf.fit.alpha_check): per-pixel losses, the rule, and what it flags."""
import numpy as np
import pytest
import trimesh

import mitsuba as mi

from mi_svbrdf.fit.alpha_check import AlphaCheckConfig, check_alpha, narrow_start, pixel_loss, unsupported
from mi_svbrdf.fit.common import StageResult
from mi_svbrdf.fit.problem import build_problem
from mi_svbrdf.render import Camera, DeferredRenderer, SVBRDFMaps, load_geometry, trace_gbuffer


def _sphere(res=24):
    cam = Camera(width=res, height=res)
    scene = load_geometry(mesh=trimesh.creation.icosphere(subdivisions=4, radius=0.8))
    return cam, scene, trace_gbuffer(scene, cam)


def test01_pixel_losses_are_the_loss_terms_of_each_pixel(rng):
    """Summed over the pixels and normalised, the per-pixel losses are the loss (censored
    channels included); each is the pixel's own log-L1 terms summed over lights and channels."""
    cam, scene, gb = _sphere(16)
    r = DeferredRenderer(scene, gb)
    target = rng.uniform(0.0, 0.9, (3, 16, 16, 3)).astype(np.float32)
    target[0, 8, 8] = [0.995, 0.2, 0.2]                       # one censored channel
    pred = rng.uniform(0.0, 1.0, (3, 16, 16, 3)).astype(np.float32)
    flat = lambda im: mi.Color3f(np.ascontiguousarray(im.reshape(3, -1, 3)[:, gb.index].reshape(-1, 3).T))
    t = r.make_target(target)
    per = r.pixel_losses(flat(pred), t)
    assert per.shape == (gb.count,)
    total = float(r.loss(flat(pred), t)[0])
    assert abs(per.sum() * float(t.norm[0]) - total) < 1e-5 * total
    terms = np.abs(np.log(pred + 0.01) - np.log(target + 0.01))
    sat = target >= 0.99
    terms[sat] = np.maximum(0.0, np.log(np.float32(0.99) + 0.01) - np.log(pred[sat] + 0.01))
    exp = terms.reshape(3, -1, 3)[:, gb.index].sum((0, 2))
    np.testing.assert_allclose(per, exp, rtol=1e-5)


def test02_the_rule_flags_a_different_alpha_that_explains_the_pixel_as_well():
    cfg = AlphaCheckConfig(loss_margin=0.25, loss_floor=0.0)
    a = np.array([0.5, 0.5, 0.5, 0.5, 0.06])
    b = np.array([0.05, 0.05, 0.05, 0.4, 0.05])
    lf = np.ones(5)
    ln = np.array([1.2, 2.0, 0.5, 1.0, 1.0])
    # within the margin / clearly worse / better / α within the ratio / α within the ratio
    assert unsupported(a, b, lf, ln, 75, cfg).tolist() == [True, False, True, False, False]
    # the floor: an exact fit (loss 0) against a narrow one 0.001 per observation off
    floor = AlphaCheckConfig(loss_floor=0.002)
    assert unsupported([0.5, 0.5], [0.05, 0.05], [0.0, 0.0], [0.075, 0.3], 75, floor).tolist() == [True, False]


@pytest.mark.parametrize("field, value", [("alpha", 0.0), ("alpha", 2.0), ("ratio", 1.0),
                                          ("loss_margin", -0.1), ("loss_floor", -1.0)])
def test03_bad_settings_are_refused_by_name(field, value):
    with pytest.raises(ValueError, match=f"AlphaCheckConfig.{field}"):
        AlphaCheckConfig(**{field: value})


def test04_a_broad_fit_of_a_narrow_lobe_is_unsupported_and_of_a_broad_one_is_not():
    """Frames of a sphere whose left half has a broad lobe (α 0.5) and whose right half a narrow
    one (α 0.05), lit from around the camera. A fit that is right except that every α is 0.5 is
    unsupported on the right half (the narrow fit explains those pixels, exactly), and supported
    on the left, where the broad lobe shows and the narrow fit cannot explain it."""
    cam, scene, gb = _sphere(24)
    H = W = 24
    left = np.zeros((H, W), bool)
    left[:, : W // 2] = True
    kd = np.full((H, W, 3), 0.4)
    ks = np.full((H, W, 3), 0.08)
    alpha = np.where(left, 0.5, 0.05)
    truth = SVBRDFMaps.from_images(gb, kd, ks, alpha)
    g = np.linspace(-0.6, 0.6, 4)
    lights = np.array([[x, y, 3.0] for y in g for x in g])
    r = DeferredRenderer(scene, gb)
    frames = np.clip(r.render_images(truth, lights, 6.0), 0.0, 1.0)
    problem = build_problem(scene, cam, frames, 6.0, intensity_known=True)
    broad = SVBRDFMaps.from_images(gb, kd, ks, np.full((H, W), 0.5))
    fit = StageResult(broad, lights, 6.0, None)
    narrow = StageResult(narrow_start(truth, 0.05), lights, 6.0, None)
    flags, summary = check_alpha(problem, fit, narrow, AlphaCheckConfig())
    on_left = left.reshape(-1)[gb.index]
    assert flags[~on_left].mean() > 0.9, flags[~on_left].mean()
    assert flags[on_left].mean() < 0.1, flags[on_left].mean()
    assert summary["unsupported"] == pytest.approx(flags.mean(), abs=1e-4)
    assert summary["loss_fit"] > 0 and summary["loss_narrow"] > 0
    # the per-pixel losses behind it: the fit's own loss is 0 on the left, the narrow fit's on the right
    lf = pixel_loss(problem, fit.maps, lights, 6.0)
    ln = pixel_loss(problem, narrow.maps, lights, 6.0)
    assert np.median(lf[on_left]) < 1e-3 < np.median(ln[on_left])
    assert np.median(ln[~on_left]) < 1e-3 < np.median(lf[~on_left])


def test05_the_check_changes_no_map_and_a_resumed_fit_reuses_it(tmp_path, monkeypatch):
    """A tiny real fit with the check on and off: the same bytes in every map and light; off, no
    mask and B from coverage alone; on, B is 0 on the unsupported pixels. With a state folder the
    narrow refinement is a saved stage, and a rerun reuses it instead of refining again."""
    from dataclasses import replace
    import mi_svbrdf.fit.alpha_check as AC
    from mi_svbrdf.fit.latent import LatentConfig
    from mi_svbrdf.fit.pipeline import FitConfig, fit_scan
    from mi_svbrdf.fit.refine import RefineConfig
    from mi_svbrdf.io.scan import load_scan
    from mi_svbrdf.synth.generate import generate_scan
    scan = load_scan(generate_scan(1, tmp_path / "scan", res=32))
    cfg = FitConfig(init="geometry", latent=LatentConfig(iterations=0), refine=RefineConfig(iterations=20))
    state = tmp_path / "state"
    on = fit_scan(scan, cfg, progress=False, state_dir=state)
    off = fit_scan(scan, replace(cfg, alpha_check=AlphaCheckConfig(enabled=False)), progress=False)
    for k in on.maps:
        assert np.array_equal(on.maps[k], off.maps[k]), k
    assert np.array_equal(on.lights, off.lights)
    assert off.alpha_unsupported is None and off.alpha_check is None
    m = on.mask
    coverage = m & ((on.confidence[..., 0] >= 1) | (on.confidence[..., 1] >= 0.1))
    assert np.array_equal(off.confidence[..., 2] > 0, coverage)
    assert np.array_equal(on.confidence[..., 2] > 0, coverage & ~on.alpha_unsupported)
    assert on.alpha_check["unsupported"] == pytest.approx(on.alpha_unsupported[m].mean(), abs=1e-4)
    assert (state / "stage_alpha_check.npz").is_file()

    def refused(*a, **k):
        raise AssertionError("the saved narrow refinement was not reused")
    monkeypatch.setattr(AC, "narrow_start", refused)
    again = fit_scan(scan, cfg, progress=False, state_dir=state)
    assert np.array_equal(again.alpha_unsupported, on.alpha_unsupported)
    assert again.alpha_check == on.alpha_check


def test06_confidence_honesty_scores_B_against_the_truth(tmp_path, monkeypatch):
    """``conf_unobs`` is the share of truly unobserved pixels that B keeps, ``conf_gap`` the α RMSE
    where B is 0 minus where it is 1: a B that keeps exactly the pixels of small α error scores a
    positive gap, its complement a negative one; a B of all ones keeps every unobserved pixel and
    has no gap; without the true lights there is no score."""
    from dataclasses import replace
    from mi_svbrdf.evaluation.errors import confidence_honesty, gt_at_fit_resolution
    from mi_svbrdf.fit.latent import LatentConfig
    from mi_svbrdf.fit.pipeline import FitConfig, fit_scan
    from mi_svbrdf.fit.refine import RefineConfig
    from mi_svbrdf.io.scan import load_scan
    from mi_svbrdf.synth.generate import generate_scan
    scan = load_scan(generate_scan(1, tmp_path / "scan", res=32))
    res = fit_scan(scan, FitConfig(init="geometry", latent=LatentConfig(iterations=0),
                                   refine=RefineConfig(iterations=20)), progress=False)
    m = res.mask
    h = confidence_honesty(res, scan, detail=True)
    assert h["unobserved"] is not None and 0 < h["unobserved"] <= 1 and 0 <= h["B"] <= 1

    def with_B(b):
        c = np.array(res.confidence)
        c[..., 2] = b
        return replace(res, confidence=c)
    every = confidence_honesty(with_B(m.astype(np.float32)), scan)
    assert every["conf_unobs"] == 1.0 and every["conf_gap"] is None
    g = gt_at_fit_resolution(res, scan)
    err = np.abs(res.maps["roughness"][..., 0] - g["roughness"][..., 0])
    small = m & (err <= np.median(err[m]))
    good = confidence_honesty(with_B(small.astype(np.float32)), scan, detail=True)
    bad = confidence_honesty(with_B((m & ~small).astype(np.float32)), scan)
    assert good["conf_gap"] > 0 and bad["conf_gap"] == pytest.approx(-good["conf_gap"])
    assert good["alpha_rmse_B1"] < good["alpha_rmse_B0"]
    monkeypatch.setattr(type(scan), "lights", lambda self, which="frames": None)
    assert confidence_honesty(res, scan) == {"conf_unobs": None, "conf_gap": None}
