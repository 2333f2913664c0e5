"""The scan pipeline (issue 5): light search, stages, result folder, resume, bad input."""
import json
import shutil
from dataclasses import replace

import numpy as np
import pytest

from mi_svbrdf.fit.run import run_fit
from mi_svbrdf.fit.common import cosine_factor
from mi_svbrdf.fit.latent import LatentConfig
from mi_svbrdf.fit.lights import LightSearchConfig, search_lights
from mi_svbrdf.fit.pipeline import FitConfig, fit_scan
from mi_svbrdf.fit.refine import ClassicConfig, RefineConfig
from mi_svbrdf.fit.specular_search import SpecularSearchConfig
from mi_svbrdf.io.result import MAP_FILES, load_result
from mi_svbrdf.io.scan import ScanError, load_scan
from mi_svbrdf.render import load_geometry
from mi_svbrdf.synth.generate import generate_scan

#: light search with ground-truth maps at native resolution: mean position error bound
SEARCH_GT_MAX_ERR = 0.05
#: refinement with known lights from the geometry init must improve k_d RMSE by this factor
REFINE_IMPROVEMENT = 0.8


@pytest.fixture(scope="module")
def scan48(tmp_path_factory):
    d = tmp_path_factory.mktemp("scan") / "s48"
    generate_scan(3, d, res=48)
    return d


@pytest.fixture(scope="module")
def dense48(tmp_path_factory):
    d = tmp_path_factory.mktemp("scan") / "d48"
    generate_scan(3, d, res=48, dense=True)
    return d


def no_latent(**kw):
    """Short fits: no latent stage and no specular start search (its probes are Adam steps too)."""
    base = dict(latent=LatentConfig(iterations=0), refine=RefineConfig(iterations=60, checkpoint_every=20),
                specular_search=SpecularSearchConfig(iterations=0))
    base.update(kw)
    return FitConfig(**base)


def test01_light_search_with_true_maps_finds_the_lights(scan48):
    scan = load_scan(scan48)
    gt = scan.load_gt()
    scene = load_geometry(mesh=scan.path(scan.mesh))
    res = search_lights(scene, scan.camera, scan.load_frames(), gt, scan.intensity,
                        LightSearchConfig(resolution=48))
    err = np.linalg.norm(res.lights - scan.lights(), axis=1)
    assert res.rounds >= 2
    assert err.mean() <= SEARCH_GT_MAX_ERR, f"mean light error {err.mean():.3f}"
    # rounds refine: the first round's best is no better than the last
    first = np.linalg.norm(res.history[0] - scan.lights(), axis=1).mean()
    assert err.mean() <= first + 1e-9


def test02_refine_with_known_lights_improves_on_init(scan48):
    scan = load_scan(scan48)
    cfg = no_latent(init="geometry", known_lights=True, refine=RefineConfig(iterations=150))
    res = fit_scan(scan, cfg, progress=False)
    gt = scan.load_gt()
    m = res.mask
    e0 = np.sqrt(np.mean((res.init_maps["diffuse"][m] - gt["diffuse"][m]) ** 2))
    e1 = np.sqrt(np.mean((res.maps["diffuse"][m] - gt["diffuse"][m]) ** 2))
    assert e1 < REFINE_IMPROVEMENT * e0, f"k_d RMSE {e0:.4f} -> {e1:.4f}"
    assert np.allclose(res.lights, scan.lights())          # known lights stay fixed
    assert [r.name for r in res.records] == ["refine"] and res.records[0].iterations == 150


def test03_fit_writes_a_complete_result_atomically(scan48, tmp_path):
    out = tmp_path / "result"
    res, _ = run_fit(scan48, out, no_latent(), progress=False, quiet=True)
    for k in MAP_FILES:
        assert (out / f"{k}.exr").is_file()
    for f in ("lights.json", "lights.xml", "loss.png", "scene.xml", "summary.json", "sheet.png", "mask.png",
              "object.ply"):
        assert (out / f).is_file(), f
    assert len(list((out / "renders").glob("*.png"))) == 25 and list((out / "relit").glob("*.png"))
    lj = json.loads((out / "lights.json").read_text())
    assert len(lj["positions"]) == 25 and lj["frames"][0] == "frames/000.exr"
    summary = json.loads((out / "summary.json").read_text())
    assert {"init", "light_search", "refine"} <= set(summary["seconds"])
    # the summary's loss is the last iteration's, and the 60 refinement iterations lower the loss
    # (measured: 0.203 -> 0.100, a ratio of 0.49, 2026-12-15)
    losses = res.records[-1].losses
    assert summary["final_loss"] == pytest.approx(losses[-1], rel=1e-12)
    assert summary["final_loss"] < 0.7 * losses[0]
    assert "errors" in summary and summary["errors"]["light"] is not None
    r = load_result(out)
    assert r["diffuse"].shape == (48, 48, 3)
    # never overwritten without overwrite=True; nothing half-written beside it
    from mi_svbrdf.io.guard import OutputError
    with pytest.raises(OutputError, match="already exists"):
        run_fit(scan48, out, no_latent(), progress=False, quiet=True)
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


def test04_scene_xml_of_a_result_renders(scan48, tmp_path):
    import mitsuba as mi
    out = tmp_path / "r"
    run_fit(scan48, out, no_latent(refine=RefineConfig(iterations=5)), progress=False, quiet=True)
    scene = mi.load_file(str(out / "scene.xml"), spp=4)
    img = mi.render(scene).numpy()
    assert np.isfinite(img).all() and img.max() > 0.01


def test05_interrupted_fit_resumes_from_its_checkpoint(scan48, tmp_path, monkeypatch):
    from mi_svbrdf.fit import optim
    out = tmp_path / "res"
    real_step = optim.Adam.step
    calls = {"n": 0}

    # one call per iteration: the maps' optimiser (the shared basis has an Adam of its own)
    main = lambda grads: grads is not None and "diffuse" in grads

    def flaky(self, keys=None, grads=None, **kw):
        calls["n"] += main(grads)
        if calls["n"] == 45:
            raise KeyboardInterrupt
        return real_step(self, keys, grads, **kw)
    monkeypatch.setattr(optim.Adam, "step", flaky)
    with pytest.raises(KeyboardInterrupt):
        run_fit(scan48, out, no_latent(), progress=False, quiet=True)
    state = tmp_path / ".res.partial"
    assert not out.exists() and (state / "ckpt_refine.npz").is_file()
    with np.load(state / "ckpt_refine.npz") as f:
        assert int(f["__iteration__"]) == 40
    monkeypatch.setattr(optim.Adam, "step", real_step)
    calls["n"] = 0
    def counted_step(self, keys=None, grads=None, **kw):
        calls["n"] += main(grads)
        return real_step(self, keys, grads, **kw)
    monkeypatch.setattr(optim.Adam, "step", counted_step)
    res, _ = run_fit(scan48, out, no_latent(), resume=True, progress=False, quiet=True)
    # the remaining 20 refinement iterations, then the α check's own 60 (a refinement from narrow lobes)
    assert calls["n"] == 20 + 60, "resume must run only the remaining 20 iterations (and the α check)"
    assert res.records[0].iterations == 60 and out.is_dir() and not state.exists()


def test06_classic_baseline_stops_when_the_loss_stalls(scan48):
    scan = load_scan(scan48)
    cfg = no_latent(classic=ClassicConfig(iterations=3000, patience=50, min_improvement=0.05))
    res = fit_scan(scan, cfg, progress=False, method="classic")
    rec = res.records[0]
    assert rec.name == "classic" and 100 <= rec.iterations < 3000
    np.testing.assert_allclose(res.maps["detail_normal"][res.mask], np.tile([0, 0, 1.0], (res.mask.sum(), 1)),
                               atol=1e-6)


def test07_key_frames_pick_k_of_the_dense_frames(dense48):
    scan = load_scan(dense48)
    res = fit_scan(scan, no_latent(frames=5, refine=RefineConfig(iterations=5)), progress=False)
    assert len(res.frame_indices) == 5 and len(set(res.frame_indices)) == 5
    assert res.lights.shape == (5, 3)


def test08_bad_input_fails_before_long_work(scan48, tmp_path):
    scan = load_scan(scan48)
    with pytest.raises(ScanError, match="fewer than the k = 30"):
        fit_scan(scan, no_latent(frames=30), progress=False)
    # all-black frame
    bad = tmp_path / "black"
    shutil.copytree(scan48, bad)
    from mi_svbrdf.io.exr import write_exr
    write_exr(bad / "frames" / "003.exr", np.zeros((48, 48, 3)))
    with pytest.raises(ScanError, match="003.exr.*black"):
        fit_scan(load_scan(bad), no_latent(), progress=False)
    # frames of different sizes
    write_exr(bad / "frames" / "003.exr", np.full((24, 48, 3), 0.2))
    with pytest.raises(ScanError, match="003.exr"):
        fit_scan(load_scan(bad), no_latent(), progress=False)
    # missing collocated image
    s = load_scan(scan48)
    s.collocated = None
    with pytest.raises(ScanError, match="collocated"):
        fit_scan(s, no_latent(), progress=False)
    # unknown colour space
    d = json.loads((scan48 / "scan.json").read_text())
    d["colorspace"] = "acescg"
    (tmp_path / "cs").mkdir()
    (tmp_path / "cs" / "scan.json").write_text(json.dumps(d))
    with pytest.raises(ScanError, match="colorspace"):
        load_scan(tmp_path / "cs", check_files=False)
    # bad --iters
    from mi_svbrdf.fit.run import parse_iters
    with pytest.raises(ValueError, match="iters"):
        parse_iters("100")


def test09_initializer_choice_and_the_scans_geometry(scan48):
    from mi_svbrdf.fit.pipeline import initialise, prepare_inputs
    from mi_svbrdf.render.geometry import mesh_arrays
    scan = load_scan(scan48)
    nv = len(mesh_arrays(scan.load_mesh())[0])
    for name in ("learned", "image"):
        cfg = no_latent(init=name)
        _, res, (v, f), _ = initialise(prepare_inputs(scan, cfg), cfg)
        assert res.initializer == name
        assert len(v) == nv, f"{name}: the scan's mesh must be traced, not the estimated depth"
        cfg = no_latent(init=name, geometry_from_scan=False)
        _, _, (v2, _), _ = initialise(prepare_inputs(scan, cfg), cfg)
        assert len(v2) != nv
    # auto: geometry when the scan has a mesh, the learned network when it has none
    cfg = no_latent()
    assert initialise(prepare_inputs(scan, cfg), cfg)[1].initializer == "geometry"
    bare = load_scan(scan48)
    bare.mesh = bare.depth = None
    assert initialise(prepare_inputs(bare, cfg), cfg)[1].initializer == "learned"


def test10_fixed_lights_do_not_move_in_the_latent_stage_or_the_refinement(scan48):
    """The collocated frame's flash is a light at the camera that no stage may move."""
    from mi_svbrdf.fit.latent import latent_stage
    from mi_svbrdf.fit.problem import build_problem
    from mi_svbrdf.fit.refine import refine
    from mi_svbrdf.prior.autoencoder import load_prior
    from mi_svbrdf.render import SVBRDFMaps, trace_gbuffer
    scan = load_scan(scan48)
    scene = load_geometry(mesh=scan.path(scan.mesh))
    frames = scan.load_frames()[:4]
    images = np.concatenate([frames, scan.load_collocated()[None]], 0)
    fixed = np.array([False] * 4 + [True])
    problem = build_problem(scene, scan.camera, images, scan.intensity, True, fixed_lights=fixed)
    lights = np.concatenate([scan.lights()[:4] + 0.1, np.asarray(scan.camera.origin)[None]], 0)
    gb = trace_gbuffer(scene, scan.camera)
    maps = SVBRDFMaps.constant(gb)
    out = refine(problem, maps, lights, RefineConfig(iterations=30), progress=False).lights
    assert np.array_equal(out[4], lights[4]) and np.abs(out[:4] - lights[:4]).max() > 1e-3
    img = maps.to_images(gb)
    out2 = latent_stage(problem, load_prior(), img, lights, LatentConfig(iterations=10), progress=False).lights
    assert np.allclose(out2[4], lights[4], atol=1e-7) and np.abs(out2[:4] - lights[:4]).max() > 1e-4
    with pytest.raises(ValueError, match="fixed_lights"):
        build_problem(scene, scan.camera, images, scan.intensity, True, fixed_lights=fixed[:3])


def test11_collocated_frame_is_fitted_but_not_reported(scan48):
    scan = load_scan(scan48)
    for on in (True, False):
        res = fit_scan(scan, no_latent(collocated_frame=on, refine=RefineConfig(iterations=10)),
                       progress=False)
        assert res.lights.shape == (25, 3) and all(np.shape(x) == (25, 3) for x in res.records[0].lights)


def _fit_bytes(scan, threads: int, **latent) -> dict:
    """The maps, lights and intensity of a short fit with every stage on (unknown lights), run
    with ``threads`` Dr.Jit threads (torch follows FitConfig.torch_threads), as raw bytes."""
    import drjit as dr
    before = dr.thread_count()
    dr.set_thread_count(threads)
    try:
        cfg = FitConfig(latent=LatentConfig(iterations=30, **latent), refine=RefineConfig(iterations=30),
                        specular_search=SpecularSearchConfig(iterations=8, polish=8))
        res = fit_scan(scan, cfg, progress=False)
    finally:
        dr.set_thread_count(before)
    out = {k: np.ascontiguousarray(v, np.float32).tobytes() for k, v in res.maps.items()}
    out["lights"] = np.ascontiguousarray(res.lights).tobytes()
    out["intensity"] = np.float64(res.intensity).tobytes()
    return out


@pytest.mark.slow
def test12_a_fit_gives_the_same_bytes_at_every_thread_count(scan48):
    # Every reduction of the fit has a fixed order (no expanded scatter-adds, torch at
    # FitConfig.torch_threads), so 1, 2 and 4 threads and a rerun give identical maps and lights.
    scan = load_scan(scan48)
    ref = _fit_bytes(scan, 1)
    for threads in (2, 4, 2):
        got = _fit_bytes(scan, threads)
        differ = sorted(k for k in ref if got[k] != ref[k])
        assert not differ, f"{threads} threads: {differ} differ from the 1-thread fit"


@pytest.mark.slow
def test12b_a_banded_decoder_gives_the_same_bytes_at_every_thread_count(scan48, monkeypatch):
    # With LatentConfig.decode_bands the latent stage decodes z in bands, as many at once as
    # Dr.Jit has threads. Forced here on the 48² scan's 6-row latent (at 256² 2 bands need no force).
    from mi_svbrdf.prior import banded
    seen = []
    real = banded.BandedDecoder.__init__

    def spy(self, *a, **kw):
        real(self, *a, **kw)
        seen.append((self.bands, self.workers))
    monkeypatch.setattr(banded, "MIN_INNER_PER_MARGIN", 0.2)
    monkeypatch.setattr(banded.BandedDecoder, "__init__", spy)
    scan = load_scan(scan48)
    ref = _fit_bytes(scan, 1, decode_bands=2)
    got = _fit_bytes(scan, 2, decode_bands=2)
    assert seen == [(2, 1), (2, 2)], seen
    differ = sorted(k for k in ref if got[k] != ref[k])
    assert not differ, f"2 threads: {differ} differ from the 1-thread fit"
    for bad in (dict(decode_bands=0), dict(decode_workers=-1)):
        with pytest.raises(ValueError, match="decode_bands must be >= 1 and decode_workers >= 0"):
            FitConfig(latent=LatentConfig(**bad))


def test13_estimated_geometry_casts_no_shadows_unless_asked(scan48, monkeypatch):
    # FitConfig.shadows="auto": shadow rays only against the scan's own geometry; a surface the
    # image initializer inflated casts none (its unseen back would invent occluders).
    seen = []
    from mi_svbrdf.fit import problem as problem_mod
    real = problem_mod.build_problem

    def spy(*a, **kw):
        p = real(*a, **kw)
        seen.append(p.cast_shadows)
        return p
    monkeypatch.setattr(problem_mod, "build_problem", spy)
    scan = load_scan(scan48)
    short = dict(refine=RefineConfig(iterations=2))
    for kw, want in ((dict(), True), (dict(init="image", geometry_from_scan=False), False),
                     (dict(init="image", geometry_from_scan=False, shadows="on"), True),
                     (dict(shadows="off"), False)):
        seen.clear()
        fit_scan(scan, no_latent(**kw, **short), progress=False)
        assert seen == [want], f"{kw}: cast_shadows {seen}, expected {want}"
    with pytest.raises(ValueError, match="FitConfig.shadows"):
        FitConfig(shadows="sometimes")
    # the command line: fit --shadows reaches the FitConfig
    from mi_svbrdf.cli.fit import build_fit_config
    from mi_svbrdf.cli.main import build_parser
    args = build_parser().parse_args(["fit", str(scan48), "--out", "unused", "--shadows", "off"])
    assert build_fit_config(args).shadows == "off"
    assert build_fit_config(build_parser().parse_args(["fit", str(scan48), "--out", "unused"])).shadows == "auto"


@pytest.mark.slow
def test14_scale_trials_after_the_latent_stage_are_recorded_and_leave_the_maps_alone_unless_kept(scan48):
    # SpecularSearchConfig.scale_after_latent: an identity scaling can never beat the unscaled
    # maps (gain 0), so the fit must equal the same fit without trials, byte for byte, and the
    # trial is on record in the search's summary.
    scan = load_scan(scan48)

    def fit(**search):
        cfg = FitConfig(latent=LatentConfig(iterations=20), refine=RefineConfig(iterations=20),
                        specular_search=SpecularSearchConfig(iterations=8, polish=8, metal_iterations=10, **search))
        return fit_scan(scan, cfg, progress=False)
    plain = fit()
    trial = fit(scale_trials=((1.0, 1.0),), scale_after_latent=True)
    rec = trial.specular_search["scale_after_latent"]
    assert len(rec) == 1 and rec[0]["roughness"] == 1.0 and rec[0]["kept"] is False and rec[0]["gain"] == 0.0
    assert "scale_after_latent" not in plain.specular_search
    for k, v in plain.maps.items():
        assert np.array_equal(np.asarray(v), np.asarray(trial.maps[k])), k
    assert np.array_equal(plain.lights, trial.lights)


def test15_latent_stage_stops_when_its_loss_stalls_and_is_unchanged_without_patience(scan48):
    """``LatentConfig.patience``: the latent stage ends at the first iteration where its loss
    stalled (the baseline's rule, :func:`loss_stalled`), and its maps then equal those of a fit
    run for exactly that many iterations; ``patience`` 0 runs every iteration."""
    from mi_svbrdf.fit.common import loss_stalled
    assert not loss_stalled([3.0, 2.0, 1.0], 2, 0.1)                      # fewer than 2 windows
    assert loss_stalled([1.0, 1.0, 0.999, 0.999], 2, 1e-2)                # 0.1% better: stalled
    assert not loss_stalled([1.0, 1.0, 0.5, 0.5], 2, 1e-2)                # 50% better
    assert not loss_stalled([1.0] * 10, 0, 1e-2)                          # 0: never
    scan = load_scan(scan48)
    base = dict(specular_search=SpecularSearchConfig(iterations=0), refine=RefineConfig(iterations=0))
    stopped = fit_scan(scan, FitConfig(latent=LatentConfig(iterations=400, patience=15, min_improvement=0.02),
                                       **base), progress=False)
    rec = stopped.records[0]
    assert rec.name == "latent" and 30 <= rec.iterations < 400, rec.iterations
    assert loss_stalled(rec.losses, 15, 0.02) and not any(
        loss_stalled(rec.losses[:i], 15, 0.02) for i in range(1, rec.iterations))
    exact = fit_scan(scan, FitConfig(latent=LatentConfig(iterations=rec.iterations), **base), progress=False)
    assert exact.records[0].iterations == rec.iterations
    for k in ("diffuse", "specular", "roughness", "base_normal"):
        np.testing.assert_array_equal(stopped.maps[k], exact.maps[k], err_msg=k)


def test16_a_resumed_stage_goes_on_exactly_and_a_decayed_learning_rate_changes_the_fit(scan48, tmp_path, capsys,
                                                                                      monkeypatch):
    """A latent stage (with ``LatentConfig.lr_final``'s cosine decay) and a refinement (with the
    shared basis' gate and ``RefineConfig.lr_final``), each resumed from its checkpoint at 40 of 50
    iterations while the lights move and their shadows are refreshed every 20, give the maps of an
    uninterrupted run byte for byte: the checkpoint keeps the lights the shadows were computed
    for, and the refresh at the resumed iteration happens as it would have. Before, a resumed
    latent stage differed by up to 0.003 in k_d. The decays change the fit (a constant learning
    rate gives other maps). A fit with a specular start search resumes with
    the search it stored in its state folder, also when the package's code changed since (the
    search is one of the fit's stages; the shared start cache, keyed by the code, is not asked)."""
    scan = load_scan(scan48)
    off = SpecularSearchConfig(iterations=0)
    lat = LatentConfig(iterations=50, lr=3e-3, lr_final=0.05, checkpoint_every=20, shadow_every=20)
    cases = {"latent": FitConfig(specular_search=off, latent=lat, refine=RefineConfig(iterations=0)),
             "refine": FitConfig(specular_search=off, latent=LatentConfig(iterations=0),
                                 refine=RefineConfig(iterations=50, lr_final=0.05, checkpoint_every=20,
                                                     shadow_every=20)),
             # the same with a (short) specular start search: the resumed fit reads it from the state
             "search": FitConfig(specular_search=SpecularSearchConfig(iterations=5, polish=5, decision_polish=5),
                                 latent=LatentConfig(iterations=0),
                                 refine=RefineConfig(iterations=50, checkpoint_every=20, shadow_every=20))}
    for case, cfg in cases.items():
        stage = "refine" if case == "search" else case
        whole = fit_scan(scan, cfg, progress=False)
        state = tmp_path / case
        first = fit_scan(scan, cfg, progress=False, state_dir=state)
        assert (state / f"ckpt_{stage}.npz").is_file()
        (state / f"stage_{stage}.npz").unlink()            # as if stopped after the checkpoint at 40
        resumed = fit_scan(scan, cfg, progress=False, state_dir=state)
        assert resumed.records[-1].iterations == 50
        if case == "search":
            assert first.specular_search["reused"] is False and resumed.specular_search["reused"] is True
            assert len(list(state.glob("specular_search_*.npz"))) == 1
            assert (state / "stage_specular_search.npz").is_file()
            import mi_svbrdf.provenance as provenance
            monkeypatch.setattr(provenance, "code_digest", lambda: "another-code-version")
            (state / "stage_refine.npz").unlink()
            later = fit_scan(scan, cfg, progress=False, state_dir=state)
            monkeypatch.undo()
            assert later.specular_search["reused"] is True
            assert len(list(state.glob("specular_search_*.npz"))) == 1
            np.testing.assert_array_equal(later.maps["specular"], whole.maps["specular"])
            # a store that cannot be written (here a file, not a folder) warns; the fit goes on
            blocked = tmp_path / "not_a_folder"
            blocked.write_text("")
            unstored = fit_scan(scan, cfg, progress=False, start_cache=blocked)
            assert "was not stored" in capsys.readouterr().err
            np.testing.assert_array_equal(unstored.maps["specular"], whole.maps["specular"])
        for k in ("diffuse", "specular", "roughness", "base_normal"):
            np.testing.assert_array_equal(resumed.maps[k], whole.maps[k], err_msg=f"{case} {k}")
        if stage == "latent":
            constant = fit_scan(scan, replace(cfg, latent=replace(lat, lr_final=1.0)), progress=False)
            assert np.abs(constant.maps["diffuse"] - whole.maps["diffuse"]).max() > 1e-4
        if case == "refine":                  # the refinement's decay changes its fit too
            constant = fit_scan(scan, replace(cfg, refine=replace(cfg.refine, lr_final=1.0)), progress=False)
            assert np.abs(constant.maps["diffuse"] - whole.maps["diffuse"]).max() > 1e-4
            assert np.abs(constant.maps["specular"] - whole.maps["specular"]).max() > 1e-4
    assert cosine_factor(0, 50, 0.05) == 1.0 and abs(cosine_factor(50, 50, 0.05) - 0.05) < 1e-12


def test17_the_refinements_light_decision_is_on_record_and_holds_the_lights_when_it_says_so(scan48, tmp_path,
                                                                                           monkeypatch):
    """``RefineConfig.light_trial``: the held-back decision (:func:`decide_light_motion`) runs
    between the latent stage and the refinement, its record is the refine stage's (and in
    ``summary.json``), its trials capped at the refinement's iterations (30 asked, 20 run), and
    a resumed fit reads it from the saved stage. When it says "held", the
    refinement ends at the latent stage's lights exactly; with the lights known it is not run.
    Negative settings are refused when the FitConfig is made, before any work."""
    import importlib
    refine_mod = importlib.import_module("mi_svbrdf.fit.refine")
    from mi_svbrdf.io.result import write_result
    scan = load_scan(scan48)
    off = SpecularSearchConfig(iterations=0)
    cfg = FitConfig(specular_search=off, latent=LatentConfig(iterations=20),
                    refine=RefineConfig(iterations=20, light_trial=30))
    state = tmp_path / "state"
    res = fit_scan(scan, cfg, progress=False, state_dir=state)
    rec = res.records[-1].light_decision
    assert res.records[-1].name == "refine" and rec["iterations"] == 20 and rec["lights"] in ("free", "held"), rec
    assert "light_decision" in res.seconds
    again = fit_scan(scan, cfg, progress=False, state_dir=state)      # every stage read back
    assert again.records[-1].light_decision == rec and "light_decision" not in again.seconds
    summary = json.loads((write_result(res, tmp_path / "out") / "summary.json").read_text())
    assert summary["stages"][-1]["light_decision"] == rec
    # a decision to hold: the refinement's lights are the latent stage's, to the bit
    latent_only = fit_scan(scan, replace(cfg, refine=RefineConfig(iterations=0)), progress=False)
    monkeypatch.setattr(refine_mod, "decide_light_motion", lambda *a, **k: (False, {"lights": "held"}))
    held = fit_scan(scan, cfg, progress=False)
    assert held.records[-1].light_decision == {"lights": "held"}
    np.testing.assert_array_equal(held.lights, latent_only.lights)
    assert not np.array_equal(res.lights, latent_only.lights) or rec["lights"] == "held"
    monkeypatch.undo()
    known = fit_scan(scan, replace(cfg, known_lights=True), progress=False)
    assert known.records[-1].light_decision is None
    for bad in ({"light_trial": -1}, {"light_trial_polish": -5}, {"light_trial_z": -1.0}):
        with pytest.raises(ValueError, match="FitConfig.refine: light_trial"):     # before any work
            FitConfig(refine=RefineConfig(**bad))


def test18_a_coarse_to_fine_latent_schedule_hands_its_lights_and_maps_on_and_resumes(scan48, tmp_path):
    """``LatentConfig.coarse_iterations``: a coarse fit at 1/2 of the resolution (24² here) runs
    the light search, the specular start search and its latent iterations; the full-resolution
    fit goes on from its lights unchanged and its maps upsampled (:mod:`mi_svbrdf.fit.coarse`),
    with the stages on record (``latent_coarse``) and the search's resolution named. With no
    full-resolution iterations the result is the coarse fit's, handed on to the bit. A rerun
    from the state folder reads every stage back and gives the same bytes. A factor that does
    not divide the scan is refused naming the setting."""
    from mi_svbrdf.fit.coarse import upsample_maps
    scan = load_scan(scan48)
    search = SpecularSearchConfig(iterations=8, polish=8)
    cfg = FitConfig(specular_search=search, latent=LatentConfig(iterations=10, coarse_iterations=20),
                    refine=RefineConfig(iterations=10))
    state = tmp_path / "state"
    res = fit_scan(scan, cfg, progress=False, state_dir=state)
    assert [r.name for r in res.records] == ["latent_coarse", "latent", "refine"]
    assert res.specular_search["resolution"] == 24 and res.maps["diffuse"].shape == (48, 48, 3)
    assert "coarse_latent" in res.seconds and "coarse_specular_search" in res.seconds
    assert "specular_search" not in res.seconds and "light_search" not in res.seconds
    again = fit_scan(scan, cfg, progress=False, state_dir=state)
    assert "coarse_latent" in again.seconds
    for k in res.maps:
        np.testing.assert_array_equal(again.maps[k], res.maps[k], err_msg=k)
    np.testing.assert_array_equal(again.lights, res.lights)
    # the handover alone: no full-resolution iterations
    alone = FitConfig(specular_search=search, resolution=24, latent=LatentConfig(iterations=20),
                      refine=RefineConfig(iterations=0))
    coarse = fit_scan(scan, alone, progress=False)
    handed = fit_scan(scan, replace(cfg, latent=LatentConfig(iterations=0, coarse_iterations=20),
                                    refine=RefineConfig(iterations=0)), progress=False)
    np.testing.assert_array_equal(handed.lights, coarse.lights)
    assert handed.intensity == coarse.intensity
    want = upsample_maps(coarse.maps, coarse.init_maps, coarse.mask, handed.init_maps, handed.mask)
    m = handed.mask
    for k in ("diffuse", "specular", "roughness"):
        np.testing.assert_allclose(handed.maps[k][m], want[k][m], rtol=0, atol=1e-6, err_msg=k)
    with pytest.raises(ValueError, match=r"latent.coarse_factor \(--coarse-factor\) 5"):
        fit_scan(scan, replace(cfg, latent=LatentConfig(iterations=0, coarse_iterations=5, coarse_factor=5)),
                 progress=False)
    for bad in ({"coarse_iterations": -1}, {"coarse_factor": 1}, {"coarse_factor": 2.5}):
        with pytest.raises(ValueError, match="FitConfig.latent: coarse_iterations"):
            FitConfig(latent=LatentConfig(**bad))


#: bilinear upsampling reproduces a linear ramp away from the clamped border, to float32 rounding
UPSAMPLE_RAMP_ATOL = 1e-5


def test19_the_coarse_fits_maps_upsample_without_inventing_values():
    """:func:`mi_svbrdf.fit.coarse.upsample` inverts an area downsampling of a linear ramp
    (pixel centres aligned) away from the border; :func:`fill_background` gives every pixel off
    the mask its nearest object pixel's value; :func:`upsample_maps` keeps the full-resolution
    base normal where the coarse fit did not correct its own, and replaces the other maps."""
    from mi_svbrdf.fit.coarse import coarse_resolution, fill_background, upsample, upsample_maps
    assert coarse_resolution(256, 192, 2) == 128 and coarse_resolution(60, 60, 3) == 20
    for w, h, f in ((60, 60, 7), (64, 48, 5), (64, 50, 4), (48, 48, 8)):   # a side not a multiple; < 8 left
        with pytest.raises(ValueError, match=rf"coarse_factor \(--coarse-factor\) {f}: the fit's {w}x{h}"):
            coarse_resolution(w, h, f)
    from mi_svbrdf.imaging import area_downsample
    yy, xx = np.mgrid[0:32, 0:32].astype(np.float32)
    ramp = np.stack([0.01 * xx + 0.02 * yy, 0.5 - 0.01 * yy, np.full_like(xx, 0.3)], -1)
    up = upsample(area_downsample(ramp[None], 2)[0], (32, 32))
    np.testing.assert_allclose(up[1:-1, 1:-1], ramp[1:-1, 1:-1], rtol=0, atol=UPSAMPLE_RAMP_ATOL)
    assert up.shape == (32, 32, 3)
    with pytest.raises(ValueError, match="integer factor"):
        upsample(ramp, (48, 40))
    mask = np.zeros((6, 6), bool)
    mask[1, 1] = mask[4, 4] = True
    img = np.zeros((6, 6, 1), np.float32)
    img[1, 1], img[4, 4] = 1.0, 2.0
    filled = fill_background(img, mask)[..., 0]
    assert filled[0, 0] == 1.0 and filled[5, 5] == 2.0 and filled[1, 2] == 1.0 and filled[4, 3] == 2.0
    assert set(np.unique(filled)) == {1.0, 2.0}
    # maps: a coarse fit that did not move its base normal leaves the fine one as it was
    fmask = np.ones((8, 8), bool)
    cmask = np.ones((4, 4), bool)
    rng = np.random.default_rng(0)
    nb = rng.normal(size=(8, 8, 3)).astype(np.float32) + [0, 0, 3]
    nb /= np.linalg.norm(nb, axis=-1, keepdims=True)
    cn = np.tile(np.float32([0, 0, 1]), (4, 4, 1))
    coarse = {"diffuse": np.full((4, 4, 3), 0.2, np.float32), "specular": np.full((4, 4, 3), 0.1, np.float32),
              "roughness": np.full((4, 4, 3), 0.4, np.float32), "detail_normal": cn, "base_normal": cn}
    fine = {"diffuse": np.zeros((8, 8, 3), np.float32), "specular": np.zeros((8, 8, 3), np.float32),
            "roughness": np.zeros((8, 8, 3), np.float32), "detail_normal": np.tile(cn[:1, :1], (8, 8, 1)),
            "base_normal": nb, "normal": nb}
    out = upsample_maps(coarse, {"base_normal": cn}, cmask, fine, fmask)
    np.testing.assert_allclose(out["base_normal"], nb, rtol=0, atol=1e-6)
    np.testing.assert_allclose(out["diffuse"], 0.2, rtol=0, atol=1e-6)
    np.testing.assert_allclose(out["roughness"], 0.4, rtol=0, atol=1e-6)
