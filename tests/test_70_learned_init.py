"""The learned single-image initializer (mi_svbrdf/initializers/learned): network outputs, shipped weights,
gradients, held-out accuracy, seed disjointness, registration and the 12 real photos."""
import socket

import numpy as np
import pytest
import torch

from mi_svbrdf.initializers import builtin as fi
from mi_svbrdf.initializers.learned import data as D
from mi_svbrdf.initializers.learned import model as M
from mi_svbrdf.initializers.learned.initializer import init_learned
from mi_svbrdf.render.camera import Camera

#: Held-out pool for test 04 (neither the training pool nor the validation pool of the sheets).
TEST_POOL_SEED = 3000
#: Test 04: the learned normals must beat the flat map's error by at least this fraction
#: (measured: 17.1 deg against 38.3 deg, a 55% gain).
MIN_GAIN_OVER_FLAT = 0.30
#: Test 07: fraction of mask pixels whose normals must face the camera.
MIN_FACING = 0.95
#: Test 07: 95th percentile of |discrete Laplacian of depth| / distance, interior of the mask
#: (measured at most 0.0057 on the 12 photos; per-pixel noise of 1% of the distance gives 0.088).
MAX_DEPTH_ROUGHNESS = 0.01
#: Test 07: depth range inside the mask over the distance (measured at least 0.28).
MIN_DEPTH_RELIEF = 0.05


def _model():
    return M.load_model()


# ------------------------------------------------------------------------------------ outputs
@pytest.mark.parametrize("res", [128, 256])
def test01_output_ranges(rng, res):
    """Every output is valid by construction, for random inputs, at 128² and 256²."""
    model = _model()
    x = torch.from_numpy(rng.normal(0, 2, (2, 6, res, res)).astype(np.float32))
    x[:, 4:6] = torch.from_numpy(M.ray_slopes(65.0, res, res))
    with torch.no_grad():
        o = model(x.contiguous(memory_format=torch.channels_last))
    n = o["normal"]
    assert n.shape == (2, 3, res, res)
    assert torch.allclose(n.norm(dim=1), torch.ones(2, res, res), atol=1e-5)
    _, _, v = M.view_frame(x[:, 4:6])
    assert float((n * v).sum(1).min()) > 0.0                    # faces the camera
    assert float(o["depth"].min()) > 0.1 - 1e-6 and float(o["depth"].max()) < 1.9 + 1e-6
    for k in ("diffuse", "specular"):
        assert o[k].shape == (2, 3, res, res)
        assert float(o[k].min()) >= 0.0 and float(o[k].max()) <= 1.0
    assert float(o["roughness"].min()) >= 0.02 - 1e-6 and float(o["roughness"].max()) <= 1.0
    for v_ in o.values():
        assert torch.isfinite(v_).all()


def test02_bad_sizes_are_named():
    model = _model()
    with pytest.raises(ValueError, match="multiple of its stride 16"):
        model(torch.zeros(1, 6, 120, 128))
    with pytest.raises(ValueError, match=r"\(N, 6, H, W\)"):
        model(torch.zeros(1, 5, 128, 128))


# ------------------------------------------------------------------------------------ weights
def test03_weights_load_offline(monkeypatch):
    """The shipped weights exist, are small, and load with every socket refused."""
    path = M.DEFAULT_WEIGHTS
    assert path.is_file() and path.stat().st_size <= 20 * 2 ** 20

    def refuse(*a, **k):
        raise OSError("network access during weight loading")
    monkeypatch.setattr(socket, "socket", refuse)
    monkeypatch.setattr(socket, "create_connection", refuse)
    ck = M.load_checkpoint()
    model = M.load_model()
    assert ck["format"] == "mi_svbrdf.init_net/1"
    assert sum(p.numel() for p in model.parameters()) > 1e5
    assert ck["extra"]["pool_seed"] == D.TRAIN_POOL_SEED
    assert ck["extra"]["final"] is True


def test04_missing_weights_are_named(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.pt"):
        M.load_checkpoint(tmp_path / "nope.pt")
    bad = tmp_path / "bad.pt"
    torch.save({"x": 1}, bad)
    with pytest.raises(ValueError, match="bad.pt: not an init-net checkpoint"):
        M.load_checkpoint(bad)


# ------------------------------------------------------------------------------------ gradients
def test05_gradcheck_float64(rng):
    """float64 gradcheck of a small network (decode included) against finite differences."""
    torch.manual_seed(0)
    net = M.InitNet(M.InitNetConfig(widths=(3, 4))).double().eval()
    for p in net.parameters():             # non-trivial BN statistics
        if p.ndim == 1:
            p.data.uniform_(0.5, 1.5)
    x = torch.from_numpy(rng.normal(0, 1, (1, 6, 4, 4))).double()
    x[:, 4:6] = torch.from_numpy(M.ray_slopes(60.0, 4, 4)).double()
    x.requires_grad_(True)

    def f(inp):
        o = net(inp)
        return torch.cat([o[k] for k in ("normal", "depth", "diffuse", "roughness", "specular")], 1)
    assert f(x).shape == (1, 11, 4, 4)
    assert torch.autograd.gradcheck(f, (x,), eps=1e-6, atol=1e-6, rtol=1e-4)


# ------------------------------------------------------------------------------------ accuracy
@pytest.mark.slow
def test06_heldout_normals_beat_flat():
    """On 10 held-out synthetic samples the base normal error (against n_b ∘ n_d) is at least
    30% below that of a flat map facing the camera."""
    learned, flat = [], []
    rng = np.random.default_rng(7)
    for i in range(10):
        s = D.make_sample(TEST_POOL_SEED, i, D.SampleConfig(res=128, subdivisions=3))
        mask = s["mask"] > 0.5
        cam = Camera(s["fov"], 128, 128, (0.0, 0.0, s["distance"]), (0, 0, 0), (0, 1, 0))
        img = D.expose(s["image"], s["mask"], rng, D.AugmentConfig(quantise_prob=0.5))
        r = init_learned(fi.InitInputs(img, cam, mask=mask))
        gt = s["normal_full"] @ D.camera_frame(cam)            # camera frame -> world
        ang = lambda n: np.degrees(np.arccos(np.clip((n * gt).sum(-1), -1, 1)))[mask].mean()
        learned.append(ang(r.base_normal))
        flat.append(ang(np.broadcast_to(-cam.axes()[2], gt.shape)))
    gain = 1.0 - np.mean(learned) / np.mean(flat)
    assert gain >= MIN_GAIN_OVER_FLAT, (np.mean(learned), np.mean(flat))


def test07_training_seeds_disjoint_from_benchmark():
    """Training, validation and test pools never use a benchmark object's shape or material seed."""
    ck = M.load_checkpoint()
    assert int(ck["extra"]["samples"]) >= 1000           # samples actually trained on
    n = int(ck["extra"]["config"]["samples"])            # their indices are all below this
    assert n >= int(ck["extra"]["samples"])
    bench = D.benchmark_seed_pairs(21, 0)
    assert len(bench) == 21
    bench_seeds = {s for pair in bench for s in pair}
    for pool, count in ((D.TRAIN_POOL_SEED, n), (D.VAL_POOL_SEED, 50), (TEST_POOL_SEED, 10)):
        pairs = D.pool_seed_pairs(pool, count)
        assert len(pairs) == count
        assert not (pairs & bench)
        assert not ({s for pair in pairs for s in pair} & bench_seeds)
    assert not (D.pool_seed_pairs(D.TRAIN_POOL_SEED, n) & D.pool_seed_pairs(TEST_POOL_SEED, 10))


# ------------------------------------------------------------------------------------ registration
def test08_registered_and_returns_init_result():
    """``learned`` is registered, returns a complete InitResult, pads odd sizes, and
    keeps a given intensity."""
    assert "learned" in fi.INITIALIZERS and not fi.INITIALIZERS["learned"].needs_geometry
    cam = Camera(55.0, 100, 72, (0.0, 0.0, 2.0), (0, 0, 0), (0, 1, 0))
    yy, xx = np.mgrid[:72, :100]
    mask = (xx - 50) ** 2 / 35 ** 2 + (yy - 36) ** 2 / 25 ** 2 < 1
    img = np.where(mask[..., None], np.array([0.5, 0.3, 0.2]) * (1.2 - ((xx - 50) / 35) ** 2 -
                                                               ((yy - 36) / 25) ** 2)[..., None],
                   0.0).clip(0, 1).astype(np.float32)
    r = fi.initialize("learned", fi.InitInputs(img, cam, mask=mask, intensity=3.0))
    assert isinstance(r, fi.InitResult) and r.initializer == "learned"
    assert r.intensity == 3.0 and not r.intensity_estimated
    for k, shape in (("depth", (72, 100)), ("positions", (72, 100, 3)),
                     ("base_normal", (72, 100, 3)), ("diffuse", (72, 100, 3)),
                     ("specular", (72, 100, 3)), ("roughness", (72, 100)),
                     ("detail_normal", (72, 100, 3))):
        a = getattr(r, k)
        assert a.shape == shape and a.dtype == np.float32 and np.isfinite(a).all(), k
    assert np.array_equal(r.mask, mask)
    assert np.allclose(r.detail_normal, [0, 0, 1])
    assert (r.depth[mask] > 0).all() and (r.depth[~mask] == 0).all()
    v = np.asarray(cam.origin) - r.positions
    v /= np.linalg.norm(v, axis=-1, keepdims=True)
    assert ((r.base_normal * v).sum(-1)[mask] > 0).all()
    # positions lie on the pixel rays at the depth
    assert np.allclose(r.positions[mask], fi.depth_to_positions(r.depth, cam)[mask], atol=1e-5)
    # no mask given: derived from the image; no intensity: estimated
    r2 = fi.initialize("learned", fi.InitInputs(img, cam))
    assert r2.intensity_estimated and r2.intensity > 0
    assert (r2.mask & mask).sum() > 0.9 * mask.sum()
    with pytest.raises(TypeError, match="LearnedInitConfig"):
        fi.initialize("learned", fi.InitInputs(img, cam), fi.ImageInitConfig())


# ------------------------------------------------------------------------------------ real photos
@pytest.mark.slow
def test09_real_photos():
    """All 12 real photos: nothing NaN, >= 95% of mask pixels face the camera, smooth depth."""
    import cv2
    from mi_svbrdf.initializers.learned.evaluate import run_real
    results = run_real()
    assert len(results) == 12
    for name, _img, r, cam in results:
        m = r.mask
        for k in ("depth", "positions", "base_normal", "diffuse", "specular", "roughness"):
            assert np.isfinite(getattr(r, k)).all(), (name, k)
        assert np.isfinite(r.intensity) and r.intensity > 0, name
        v = np.asarray(cam.origin) - r.positions
        v /= np.linalg.norm(v, axis=-1, keepdims=True)
        facing = ((r.base_normal * v).sum(-1) > 0)[m].mean()
        assert facing >= MIN_FACING, (name, facing)
        inner = cv2.erode(m.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
        d = r.depth.astype(np.float64) / cam.distance
        lap = np.abs(d[:-2, 1:-1] + d[2:, 1:-1] + d[1:-1, :-2] + d[1:-1, 2:] - 4 * d[1:-1, 1:-1])
        rough = np.percentile(lap[inner[1:-1, 1:-1]], 95)
        assert rough <= MAX_DEPTH_ROUGHNESS, (name, rough)
        assert d[m].max() - d[m].min() >= MIN_DEPTH_RELIEF, name      # smooth, but not flat
        assert 0.0 <= r.diffuse.min() and r.diffuse.max() <= 1.0
