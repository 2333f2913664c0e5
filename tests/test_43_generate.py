"""The synthetic protocol and generator: exact light grids, determinism, valid values, frames that
the renderer reproduces from gt/, atomic and resumable writing, and the CLI."""
import json
import os

import numpy as np
import pytest

import mitsuba as mi

from mi_svbrdf.io.scan import load_scan
from mi_svbrdf.synth import generate as G
from mi_svbrdf.synth import protocol as P

RES = 32


@pytest.fixture(scope="module")
def scan_dir(tmp_path_factory):
    """One uniform-25 scan at 32² (composed shape), generated once for the module."""
    return G.generate_scan(5, tmp_path_factory.mktemp("gen") / "scan", res=RES)


def test01_light_grids_exact():
    cam = P.capture_camera()
    assert cam.origin == (0.0, 0.0, 2.0) and cam.fov_deg == 60.0 and (cam.width, cam.height) == (256, 256)
    v5 = [-1.0, -0.5, 0.0, 0.5, 1.0]
    v4 = [-0.75, -0.25, 0.25, 0.75]
    want_train = np.array([[a, b, 2.0] for b in v5 for a in v5])
    want_test = np.array([[a, b, 2.0] for b in v4 for a in v4])
    assert np.array_equal(P.lights_train(cam), want_train)
    assert np.array_equal(P.lights_test(cam), want_test)
    dense = P.lights_dense(cam)
    assert dense.shape == (400, 3) and np.all(dense[:, 2] == 2.0)
    assert np.array_equal(dense[[0, 19, 380, 399], :2], [[-1, -1], [1, -1], [-1, 1], [1, 1]])
    assert np.allclose(np.diff(dense[:20, 0]), 2.0 / 19, atol=1e-15)
    assert np.array_equal(P.collocated_light(cam), [0.0, 0.0, 2.0])
    # every test light is the centre of a training cell: 4 training lights at distance sqrt(2)/4
    d = np.linalg.norm(want_test[:, None] - want_train[None], axis=-1)
    assert np.all(np.sum(np.isclose(d, np.sqrt(2) / 4), axis=1) == 4)


def test02_light_plane_of_a_moved_camera():
    cfg = P.ProtocolConfig()
    cam = P.capture_camera(cfg, center=(0.5, -1.0, 3.0))
    for lights in (P.lights_train(cam), P.lights_test(cam), P.lights_dense(cam)):
        rel = lights - np.asarray(cam.origin)
        co = np.subtract(cam.target, cam.origin)
        assert np.abs(rel @ co).max() < 1e-12          # in the plane through C perpendicular to CO
        assert np.abs(rel).max() <= 1.0 + 1e-12        # inside the 2x2 square around C
    sweep = P.sweep_lights(cam, 50, cfg)
    steps = np.linalg.norm(np.diff(sweep, axis=0), axis=1)
    arc = (6 * 2.0 + 5 * 0.4) / 49                      # path length / steps (6 passes)
    assert np.all(steps <= arc + 1e-12) and np.all(steps > 0.7 * arc)  # continuous, constant speed
    assert np.mean(np.isclose(steps, arc)) > 0.7      # (chords are shorter only at the turns)
    assert np.allclose(sweep[0] - np.asarray(cam.origin), [-1.0, -1.0, 0.0])


def test03_numpy_frame_matches_the_model(rng):
    from mi_svbrdf.model.frame import compose_normal
    nb = rng.normal(size=(200, 3))
    nb[0] = [1.0, 0.0, 0.0]                            # the fallback branch of C(p)
    nb[1] = [-1.0, 0.0, 0.0]
    nb /= np.linalg.norm(nb, axis=1, keepdims=True)
    nd = rng.normal(size=(200, 3))
    nd[:, 2] = np.abs(nd[:, 2]) + 0.5
    nd /= np.linalg.norm(nd, axis=1, keepdims=True)
    ref = compose_normal(mi.Vector3f(nb.T.astype(np.float32)), mi.Vector3f(nd.T.astype(np.float32)))
    got = P.compose_normal_np(nb, nd)
    err = np.abs(got - np.asarray(ref).T).max()
    assert err < 1e-5, f"largest difference {err}"


def test04_same_seed_identical_scan(tmp_path, scan_dir):
    again = G.generate_scan(5, tmp_path / "again", res=RES)
    other = G.generate_scan(6, tmp_path / "other", res=RES)
    a, b, c = load_scan(scan_dir), load_scan(again), load_scan(other)
    assert a == b
    assert (scan_dir / "scan.json").read_text() == (again / "scan.json").read_text()
    assert np.array_equal(a.load_frames(), b.load_frames())
    ga, gb_ = a.load_gt(), b.load_gt()
    assert all(np.array_equal(ga[k], gb_[k]) for k in ga)
    assert not np.array_equal(a.load_frames(), c.load_frames())


def test05_value_ranges(scan_dir):
    scan = load_scan(scan_dir)
    assert len(scan.frames) == 25 and len(scan.test) == 16 and scan.collocated is not None
    assert scan.camera.width == RES and scan.colorspace == "linear" and scan.intensity > 0
    assert np.array_equal(scan.lights(), P.lights_train(scan.camera))
    mask = scan.load_mask()
    assert 0.15 < mask.mean() < 0.6
    frames = scan.load_frames()
    test, _ = scan.load_test()
    col = scan.load_collocated()
    for imgs in (frames, test, col[None]):
        assert imgs.min() >= 0.0 and imgs.max() <= 1.0
        assert np.all(imgs[:, ~mask] == 0.0)             # black background, no light off the object
    assert np.percentile(col[mask], 99) == pytest.approx(0.8, abs=0.03)  # exposure
    gt = scan.load_gt()
    kd, ks, a = gt["diffuse"], gt["specular"], gt["roughness"]
    assert kd.min() >= 0 and ks.min() >= 0 and (kd + ks).max() <= 1.0 + 1e-6
    assert a.min() >= 0.02 - 1e-7 and a.max() <= 1.0
    for name in ("normal", "base_normal"):
        n = gt[name]
        assert np.allclose(np.linalg.norm(n[mask], axis=-1), 1.0, atol=1e-4), name
        assert np.all(n[~mask] == 0.0), name
    nd = gt["detail_normal"]
    assert np.allclose(np.linalg.norm(nd, axis=-1), 1.0, atol=1e-4) and nd[..., 2].min() > 0
    view = -scan.camera.pixel_directions()[mask]
    assert np.mean(np.sum(gt["base_normal"][mask] * view, axis=-1) > 0) > 0.98  # faces the camera
    depth = scan.load_depth()
    assert np.all((depth[mask] > 1.0) & (depth[mask] < 3.0)) and np.all(depth[~mask] == 0)
    # normal = base normal ∘ detail normal
    assert np.abs(P.compose_normal_np(gt["base_normal"][mask], nd[mask]) - gt["normal"][mask]).max() < 1e-4


def test06_rerendering_gt_reproduces_the_frames(scan_dir):
    from mi_svbrdf.render import SVBRDFMaps, load_geometry, render_images, trace_gbuffer
    scan = load_scan(scan_dir)
    scene = load_geometry(mesh=scan.path(scan.mesh))
    gb = trace_gbuffer(scene, scan.camera)
    assert np.array_equal(gb.mask, scan.load_mask())
    gt = scan.load_gt()
    maps = SVBRDFMaps.from_images(gb, diffuse=gt["diffuse"], specular=gt["specular"],
                                  roughness=gt["roughness"], detail_normal=gt["detail_normal"],
                                  base_normal=gt["base_normal"])
    test, lights = scan.load_test()
    for stored, lit in ((scan.load_frames(), scan.lights()), (test, lights),
                        (scan.load_collocated()[None], [scan.collocated.light])):
        again = np.clip(render_images(scene, gb, maps, np.asarray(lit), scan.intensity), 0, 1)
        err = np.abs(again - stored).max()
        assert err < 2e-4, f"largest difference {err}"
        assert stored.max() > 0.3  # not trivially black


def test07_failure_leaves_no_partial_scan(tmp_path, monkeypatch):
    calls = {"n": 0}
    real = G._write_images

    def flaky(folder, sub, images, fmt):
        calls["n"] += 1
        if calls["n"] == 2:  # after the frames were written
            raise OSError("disk full (simulated)")
        return real(folder, sub, images, fmt)

    monkeypatch.setattr(G, "_write_images", flaky)
    with pytest.raises(OSError, match="simulated"):
        G.generate_scan(1, tmp_path / "broken", res=RES)
    assert os.listdir(tmp_path) == []                  # no scan folder and no temp folder
    monkeypatch.setattr(G, "_write_images", real)
    G.generate_scan(1, tmp_path / "ok", res=RES)
    with pytest.raises(FileExistsError, match="already exists"):
        G.generate_scan(1, tmp_path / "ok", res=RES)


@pytest.mark.slow
def test08_cli_set_is_resumable(tmp_path, variant):
    from mi_svbrdf.cli import main
    out = tmp_path / "synth"
    args = ["generate", "--set", "mini", "--seed", "0", "--out", str(out), "--res", str(RES),
            "--variant", variant]
    assert main(args + ["--only", "1"]) == 0
    first = out / "00_composed"
    for sub in (G.UNIFORM, G.DENSE):
        s = load_scan(first / sub)
        assert s.gt["diffuse"] == "../gt/diffuse.exr" and s.mask == "../gt/mask.png"
    assert len(load_scan(first / G.DENSE).frames) == 400
    assert np.array_equal(load_scan(first / G.DENSE).lights(), P.lights_dense(s.camera))
    stamp = (first / G.UNIFORM / "scan.json").stat().st_mtime_ns
    (out / ".tmp-01_composed-stale").mkdir()           # left by an interrupted run
    assert main(args + ["--only", "2"]) == 0
    assert (first / G.UNIFORM / "scan.json").stat().st_mtime_ns == stamp  # skipped
    assert sorted(p.name for p in out.iterdir()) == [".mi_svbrdf.json", "00_composed", "01_composed"]
    info = json.loads((out / "01_composed" / "gt" / "info.json").read_text())
    assert info["kind"] == "composed" and info["intensity"] > 0
    assert main(["generate", "--set", "nope", "--out", str(out), "--variant", variant]) == 2


def test09_png_and_video_outputs(tmp_path, scan_dir):
    cfg = G.GenerateConfig(protocol=P.ProtocolConfig(res=RES), frame_format="png", video=True,
                           video_frames=12)
    obj = G.make_object(5, "composed", cfg)
    folder = G.generate_object(obj, tmp_path / "obj", cfg)
    png = load_scan(folder / G.UNIFORM)
    assert png.colorspace == "srgb" and png.frames[0].file.endswith(".png")
    exr = load_scan(scan_dir).load_frames()
    err = np.abs(png.load_frames() - exr)
    assert err.max() < 6e-3 and err.mean() < 1e-3    # the same frames, 8-bit quantised
    vid = load_scan(folder / G.VIDEO)
    assert vid.video == "capture.mp4" and vid.num_frames == 12 and not vid.frames
    assert len(vid.extra["video_lights"]) == 12
    fr = vid.load_frames([0, 11])
    assert fr.shape == (2, RES, RES, 3) and fr.max() > 0.1


#: Path-traced against deferred frames of the same wild object (64², 16 spp): the mean over the
#: object agreed within 1-2% on 2026-12-20 (1.011, 1.002, 1.022); the path tracer adds
#: inter-reflections, so it may only be brighter, by a little.
PATH_OVER_DEFERRED = (0.97, 1.08)


@pytest.mark.slow
def test10_wild_materials_and_objects(tmp_path, variant):
    from mi_svbrdf.evaluation.wild import WildEvalConfig, run_wild
    from mi_svbrdf.synth import wild as W
    glossy, metal = W.wild_material("glossy:1", 64), W.wild_material("metal:3", 64)
    assert 0.03 - 1e-6 <= glossy.roughness.min() and glossy.roughness.max() <= 0.1 + 1e-6
    assert glossy.roughness.std() > 0.01 and abs(np.corrcoef(glossy.roughness.ravel(),
                                                            glossy.diffuse.mean(-1).ravel())[0, 1]) < 0.5
    assert np.allclose(metal.diffuse, 0.02) and (metal.specular.max(-1) > 0.4).all()
    with pytest.raises(ValueError, match="wild material"):
        W.wild_material("plastic:1", 64)
    # a path-traced object: written, loadable, and as bright as the deferred render
    spec = next(s for s in W.WILD if s.path_traced)
    obj, cfg = W.make_wild_object(spec, 64)
    lights = P.lights_train(obj.gb.camera, cfg.protocol)[[0, 12]]
    a = G.render(obj, lights, config=cfg)
    b = W.path_trace(obj, lights, spp=16)
    ratio = b[:, obj.gb.mask].mean() / a[:, obj.gb.mask].mean()
    assert PATH_OVER_DEFERRED[0] < ratio < PATH_OVER_DEFERRED[1], ratio
    folder = W.generate_wild_object(W.WILD[0], tmp_path / "data" / W.WILD[0].name, 32)
    scan = load_scan(folder / G.UNIFORM)
    assert len(scan.frames) == 25 and scan.camera.fov_deg == W.CAPTURES[W.WILD[0].capture].fov_deg
    # the evaluation: a cell is computed once, then reused while its key holds
    cfg = WildEvalConfig(data=str(tmp_path / "data"), out=str(tmp_path / "eval"), res=32, iters=(0, 5),
                         objects=(0,), cells=("Opt_2_plain",), progress=False)
    first = run_wild(cfg)
    cell = tmp_path / "eval" / "runs" / W.WILD[0].name / "Opt_2_plain.json"
    stamp = cell.stat().st_mtime_ns
    again = run_wild(cfg)
    assert cell.stat().st_mtime_ns == stamp and again["rows"] == first["rows"]
    row = first["rows"]["Opt_2_plain"][W.WILD[0].name]
    assert row["nrm"] is not None and row["light"] is not None
    # the same evaluation in two local worker processes (evaluate --jobs 2): the object is
    # generated and the cell fitted there, to the same bytes and the same row
    from dataclasses import replace
    from mi_svbrdf.cluster.executor import ProcessExecutor
    with ProcessExecutor(2, env={"OMP_WAIT_POLICY": "PASSIVE"}) as ex:
        other = run_wild(replace(cfg, data=str(tmp_path / "data2"), out=str(tmp_path / "eval2")), ex,
                         variant=variant, threads=1)
    assert other["rows"] == first["rows"]
    files = sorted(f.relative_to(folder) for f in folder.rglob("*") if f.is_file())
    assert files and all((tmp_path / "data2" / W.WILD[0].name / f).read_bytes() == (folder / f).read_bytes()
                         for f in files)
    json.loads((tmp_path / "eval" / "wild.json").read_text())
    with pytest.raises(ValueError, match="cells"):
        WildEvalConfig(cells=("Opt_9",))
