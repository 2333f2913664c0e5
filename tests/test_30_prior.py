"""The SVBRDF auto-encoder: valid decoder ranges, float64 gradcheck, shipped weights, shapes,
augmentation consistent with the normals, the PCA baseline, prior-eval and a training smoke run."""
import json
import math
import socket

import numpy as np
import pytest
import torch

from mi_svbrdf.prior.autoencoder import (AEConfig, SVBRDFAutoencoder, activate, load_prior,
                                         maps_to_tensor, material_to_tensor, tensor_to_maps)
from mi_svbrdf.prior.evaluate import PCABaseline, aggregate, reconstruction_metrics
from mi_svbrdf.prior.train import augment, downscale2
from mi_svbrdf.synth.materials import generate_material, height_to_normal

TINY = AEConfig(latent_channels=3, widths=(4, 4, 4), blocks=1)


def _assert_valid_maps(y):
    n, kd, a, ks = y[:, 0:3], y[:, 3:6], y[:, 6], y[:, 7:10]
    assert torch.isfinite(y).all()
    assert (torch.linalg.vector_norm(n, dim=1) - 1).abs().max() < 1e-5
    assert n[:, 2].min() > 0
    assert kd.min() >= 0 and kd.max() <= 1 and ks.min() >= 0 and ks.max() <= 1
    assert (kd + ks).max() <= 1 + 1e-6
    assert a.min() >= 0.02 - 1e-7 and a.max() <= 1.0


def test01_decoder_ranges_random_z():
    torch.manual_seed(0)
    model = SVBRDFAutoencoder(AEConfig(latent_channels=8, widths=(8, 8, 16))).eval()
    for scale in (0.1, 3.0, 30.0):
        with torch.no_grad():
            y = model.decode(scale * torch.randn(2, 8, 3, 4))
        assert y.shape == (2, 10, 24, 32)
        _assert_valid_maps(y)
    # the activation alone, on extreme raw values
    _assert_valid_maps(activate(torch.tensor([-1e4, 1e4, 50.0]).repeat(1, 10, 1)[:, :10, None, :]))


def test02_gradcheck_decoder_float64():
    torch.manual_seed(1)
    model = SVBRDFAutoencoder(TINY).double()
    z = torch.randn(1, 3, 1, 1, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(model.decode, (z,), eps=1e-6, atol=1e-6, rtol=1e-4)
    # encoder + decoder on a real material, checked along random directions (fast mode)
    x = material_to_tensor(generate_material(0, 8)).double().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda t: model.decode(model.encode(t)), (x,), eps=1e-6,
                                    atol=1e-6, rtol=1e-4, fast_mode=True)


def test03_shipped_weights_load_without_network(monkeypatch):
    def no_net(*a, **k):
        raise AssertionError("network access attempted")
    monkeypatch.setattr(socket, "socket", no_net)
    monkeypatch.setattr(socket, "create_connection", no_net)
    model = load_prior()
    assert not model.training
    assert all(not p.requires_grad for p in model.parameters())
    # trained, not random: held-out materials (seeds unused in training) come back close, far
    # closer than with an untrained network of the same architecture
    t = torch.cat([material_to_tensor(generate_material(123_456 + i, 128)) for i in range(4)])
    torch.manual_seed(0)
    untrained = SVBRDFAutoencoder(model.config).eval()
    with torch.no_grad():
        m = aggregate([reconstruction_metrics(model.decode(model.encode(t)), t)])
        u = aggregate([reconstruction_metrics(untrained.decode(untrained.encode(t)), t)])
    assert m["diffuse_rmse"] < 0.08 and m["normal_deg"] < 8.0 and 0.8 < m["chroma_ratio"] < 1.2, m
    assert m["diffuse_rmse"] < 0.5 * u["diffuse_rmse"], (m, u)


def test04_encode_decode_shapes_non_square():
    model = load_prior()
    c = model.config.latent_channels
    for h, w in ((24, 40), (64, 16), (8, 8)):
        x = material_to_tensor(generate_material(h + w, 64))[:, :, :h, :w]
        with torch.no_grad():
            z = model.encode(x)
            y = model.decode(z)
        assert z.shape == (1, c, h // 8, w // 8)
        assert y.shape == (1, 10, h, w)
        _assert_valid_maps(y)
    with pytest.raises(ValueError, match="multiples of 8"):
        model.encode(torch.zeros(1, 10, 12, 16))
    with pytest.raises(ValueError, match="10"):
        model.encode(torch.zeros(1, 9, 16, 16))


def test05_maps_tensor_roundtrip():
    m = generate_material(5, 16)
    t = maps_to_tensor(m.diffuse, m.specular, np.repeat(m.roughness[..., None], 3, -1), m.detail_normal)
    assert t.shape == (1, 10, 16, 16) and t.dtype == torch.float32
    d = tensor_to_maps(t)
    for k in ("diffuse", "specular", "roughness", "detail_normal"):
        assert np.array_equal(d[k], getattr(m, k)), k
    with pytest.raises(ValueError, match="specular"):
        maps_to_tensor(m.diffuse, m.specular[:8], m.roughness, m.detail_normal)


def test06_augment_matches_transformed_height():
    """Flipping / rotating the maps equals recomputing the normals of the flipped / rotated
    height field."""
    m = generate_material(9, 32, "fabric")
    h = m.height.astype(np.float64)
    base = maps_to_tensor(m.diffuse, m.specular, m.roughness, height_to_normal(h))
    for rot in range(4):
        for fc in (False, True):
            for fr in (False, True):
                hh = h[:, ::-1] if fc else h
                hh = hh[::-1, :] if fr else hh
                hh = np.rot90(hh, rot)
                ref = maps_to_tensor(m.diffuse, m.specular, m.roughness, height_to_normal(hh.copy()))
                got = augment(base, rot, fc, fr)
                err = (got[:, 0:3] - ref[:, 0:3]).abs().max()
                assert err < 1e-5, (rot, fc, fr, float(err))
    d = downscale2(base)
    assert d.shape == (1, 10, 16, 16)
    _assert_valid_maps(d)


def test07_pca_baseline():
    maps = torch.cat([material_to_tensor(generate_material(s, 32)) for s in range(4)])
    full = PCABaseline.fit(maps, 640)
    np.testing.assert_allclose(full.reconstruct(maps).numpy(), maps.numpy(), atol=1e-4)
    small = PCABaseline.fit(maps, 4)
    rec = small.reconstruct(maps)
    _assert_valid_maps(rec)
    e_small = aggregate([reconstruction_metrics(rec, maps)])["diffuse_rmse"]
    e_mid = aggregate([reconstruction_metrics(PCABaseline.fit(maps, 32).reconstruct(maps), maps)])["diffuse_rmse"]
    assert e_mid < e_small


def test08_metrics_by_hand():
    t = material_to_tensor(generate_material(2, 16))
    p = t.clone()
    p[:, 3:6] = (p[:, 3:6] + 0.1).clamp(max=0.9)  # k_d off; rest exact
    m = aggregate([reconstruction_metrics(p, t)])
    ref = np.sqrt(((p[:, 3:6] - t[:, 3:6]).numpy().astype(np.float64) ** 2).mean())
    assert abs(m["diffuse_rmse"] - ref) < 1e-9
    assert m["specular_rmse"] == 0 and m["roughness_rmse"] == 0 and m["normal_deg"] < 1e-4
    rot = t.clone()
    ang = np.deg2rad(10.0)
    rot[:, 0:3] = torch.tensor([np.sin(ang), 0.0, np.cos(ang)], dtype=torch.float32)[None, :, None, None]
    flat = t.clone()
    flat[:, 0:3] = torch.tensor([0.0, 0.0, 1.0])[None, :, None, None]
    assert abs(aggregate([reconstruction_metrics(rot, flat)])["normal_deg"] - 10.0) < 1e-3


def test09_prior_eval_cli(tmp_path, capsys):
    from mi_svbrdf.cli import main
    d = tmp_path / "maps"
    assert main(["materials", "--count", "2", "--seed", "500000", "--res", "32", "--maps-out", str(d)]) == 0
    capsys.readouterr()
    assert main(["prior-eval", str(d), "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    for k in ("diffuse_rmse", "specular_rmse", "roughness_rmse", "normal_deg", "chroma_ratio"):
        assert np.isfinite(res[k]) and np.isfinite(res["pca"][k]), k
        assert np.isfinite(res["trivial"][k]), k
    # the trained prior beats the trivial baseline (mean maps, flat normal) on every map
    for k in ("diffuse_rmse", "specular_rmse", "roughness_rmse", "normal_deg"):
        assert res[k] < res["trivial"][k], (k, res[k], res["trivial"][k])
    assert res["count"] == 2 and 0 < res["diffuse_rmse"] < 0.2 and 0.3 < res["chroma_ratio"] < 1.7
    assert main(["prior-eval", str(tmp_path / "missing")]) == 2


def test10_train_smoke(tmp_path):
    from mi_svbrdf.prior.train import TrainConfig, train_prior
    # 6 s of training: more than 5 steps even on a loaded 2-core machine (3 s gave exactly 5 at load 20)
    cfg = TrainConfig(minutes=0.1, out=str(tmp_path / "p.pt"), log_dir=str(tmp_path / "log"),
                      ae=AEConfig(latent_channels=4, widths=(8, 8, 8)), batch=2, crop=16,
                      pool_size=3, pool_res=(32,), scales=(1, 2), scale_weights=(0.5, 0.5),
                      val_count=2, pca_materials=2, progress=False)
    s = train_prior(cfg)
    assert s["steps"] > 5
    model = load_prior(tmp_path / "p.pt")
    assert model.config.latent_channels == 4
    assert (tmp_path / "log" / "loss_curve.png").stat().st_size > 1000
    assert (tmp_path / "log" / "heldout_sheet.png").stat().st_size > 1000
    (tmp_path / "bad.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="bad.pt"):
        load_prior(tmp_path / "bad.pt")


@pytest.mark.parametrize("arch,w2", [("v1", 8), ("v2", 0), ("v2", 8)], ids=["v1", "v2", "v2-half"])
def test11_pca_initialisation_is_the_linear_code(arch, w2):
    """After init_linear_from_pca the model is exactly the raw-space PCA code (both decoders:
    v2 lays the patch out differently, so this checks its permutation)."""
    from mi_svbrdf.prior.autoencoder import inverse_activate
    torch.manual_seed(3)
    maps = torch.cat([material_to_tensor(generate_material(s, 32)) for s in range(3)])
    raw = inverse_activate(maps)
    pca = PCABaseline.fit(raw, 8)
    model = SVBRDFAutoencoder(AEConfig(latent_channels=8, widths=(w2, 8, 8), arch=arch))
    model.init_linear_from_pca(pca.mean, pca.basis)
    with torch.no_grad():
        got = model(maps)
        x = raw.reshape(3, 10, 4, 8, 4, 8).permute(0, 2, 4, 1, 3, 5).reshape(-1, 640) - pca.mean
        rec = ((x @ pca.basis.T) @ pca.basis + pca.mean).reshape(3, 4, 4, 10, 8, 8)
        ref = activate(rec.permute(0, 3, 1, 4, 2, 5).reshape(3, 10, 32, 32))
    assert (got - ref).abs().max() < 1e-4
    with pytest.raises(ValueError, match="basis"):
        model.init_linear_from_pca(pca.mean, pca.basis[:4])


V2_TINY = AEConfig(latent_channels=3, widths=(0, 4, 8), blocks=1, arch="v2", out_kernel=1)
#: v2 with a level at 1/2 (2x2 sub-pixel output).
V2_HALF_TINY = AEConfig(latent_channels=3, widths=(4, 4, 8), blocks=1, arch="v2", out_kernel=1)


@pytest.mark.parametrize("cfg", [TINY, V2_TINY, V2_HALF_TINY], ids=["v1", "v2", "v2-half"])
def test12_decode_rows_equals_full_decode(cfg):
    """decode_rows (what the latent stage runs) gives the full decode's pixels, values and
    gradients, for random pixels of a non-square latent."""
    torch.manual_seed(4)
    model = SVBRDFAutoencoder(cfg).eval()
    with torch.no_grad():                   # the residual path's last layer starts at zero: wake it
        for p in model.parameters():
            p.add_(0.3 * torch.randn_like(p))
    z = torch.randn(1, cfg.latent_channels, 3, 5, requires_grad=True)
    idx = torch.randperm(24 * 40)[:200]
    w = torch.randn(200, 10)
    full = model.decode(z)[0].permute(1, 2, 0).reshape(-1, 10)[idx]
    g_full, = torch.autograd.grad((full * w).sum(), z)
    rows = model.decode_rows(z, model.pixel_rows(idx, 40))
    g_rows, = torch.autograd.grad((rows * w).sum(), z)
    assert (rows - full).abs().max() < 1e-5
    assert (g_rows - g_full).abs().max() < 1e-4 * g_full.abs().max()
    _assert_valid_maps(rows.T[None, :, :, None])
    with pytest.raises(ValueError, match="batch"):
        model.decode_rows(torch.zeros(2, cfg.latent_channels, 1, 1), model.pixel_rows([0], 8))


@pytest.mark.parametrize("cfg", [V2_TINY, V2_HALF_TINY], ids=["v2", "v2-half"])
def test13_v2_gradcheck_and_reach(cfg):
    torch.manual_seed(5)
    model = SVBRDFAutoencoder(cfg).double()
    z = torch.randn(1, 3, 2, 1, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(model.decode, (z,), eps=1e-6, atol=1e-6, rtol=1e-4)
    # the reach is exact: a pixel does not change when latent cells beyond it change
    reach = model.decoder_reach()
    import math
    m = math.ceil(reach)
    c = m + 1                                                 # the watched cell
    z = torch.randn(1, 3, 2 * m + 3, 2 * m + 3, dtype=torch.float64)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.3 * torch.randn_like(p))
        base = model.decode(z)[0, :, 8 * c:8 * c + 8, 8 * c:8 * c + 8]
        far = z.clone()
        far[:, :, 0] += 5.0                                   # cells m + 1 away: beyond the reach
        far[:, :, :, -1] += 5.0
        assert (model.decode(far)[0, :, 8 * c:8 * c + 8, 8 * c:8 * c + 8] - base).abs().max() < 1e-12
        near = z.clone()
        near[:, :, c - m + 1] += 5.0                          # within the reach
        assert (model.decode(near)[0, :, 8 * c:8 * c + 8, 8 * c:8 * c + 8] - base).abs().max() > 1e-6


def test14_train_resume_continues_and_checks_settings(tmp_path):
    from mi_svbrdf.prior.train import TrainConfig, train_prior
    kw = dict(out=str(tmp_path / "p.pt"), log_dir=str(tmp_path / "log"), generator="families",
              ae=AEConfig(latent_channels=4, widths=(0, 8, 8), arch="v2"), batch=2, crop=16,
              pool_size=3, pool_res=(32,), scales=(1, 2), scale_weights=(0.5, 0.5), val_count=2,
              pca_materials=2, progress=False)
    first = train_prior(TrainConfig(minutes=1, steps=6, **kw))
    assert first["steps"] == 6                        # the step budget stops it
    with pytest.raises(FileExistsError, match="--resume"):
        train_prior(TrainConfig(minutes=1, steps=6, **kw))
    with pytest.raises(ValueError, match="batch"):
        train_prior(TrainConfig(minutes=1, steps=12, resume=True, **{**kw, "batch": 3}))
    second = train_prior(TrainConfig(minutes=1, steps=12, resume=True, **kw))
    assert second["resumed"] and second["steps"] == 12
    assert second["train_seconds"] >= first["train_seconds"]
    hist = json.loads((tmp_path / "log" / "history.json").read_text())["history"]
    assert len(hist["val"]) >= 2                      # the first run's validation is kept
    assert load_prior(tmp_path / "p.pt").extra["step"] == second["steps"]
    with pytest.raises(FileNotFoundError, match="train_state"):
        train_prior(TrainConfig(minutes=1, steps=6, resume=True, **{**kw, "log_dir": str(tmp_path / "other")}))


def test15_trivial_baseline_by_hand():
    from mi_svbrdf.prior.evaluate import trivial_baseline
    t = material_to_tensor(generate_material(7, 16))
    b = trivial_baseline(t)
    assert torch.equal(b[:, 0:3], torch.tensor([0.0, 0.0, 1.0])[None, :, None, None].expand(1, 3, 16, 16))
    for c in range(3, 10):
        assert torch.allclose(b[0, c], t[0, c].mean().expand(16, 16))
    flat = t.clone()
    flat[:, 3:] = flat[:, 3:].mean((2, 3), keepdim=True)
    flat[:, 0:3] = torch.tensor([0.0, 0.0, 1.0])[None, :, None, None]
    m = aggregate([reconstruction_metrics(trivial_baseline(flat), flat)])
    assert m["diffuse_rmse"] < 1e-7 and m["normal_deg"] < 1e-4


def test16_resumed_training_equals_an_uninterrupted_run(tmp_path, monkeypatch):
    """A run of 12 steps killed after step 6, then resumed, ends with the weights of the same run
    left alone (pool, random states and optimiser all restored; one thread, so the arithmetic is
    repeatable)."""
    import mi_svbrdf.prior.train as tr
    kw = dict(generator="mix", ae=AEConfig(latent_channels=4, widths=(0, 8, 8), arch="v2"), batch=2,
              crop=16, pool_size=3, pool_res=(32,), scales=(1, 2), scale_weights=(0.5, 0.5), val_count=2,
              pca_materials=2, progress=False, threads=1, minutes=5, warmup_steps=3, steps=12,
              checkpoint_every_s=0.0)
    a, b = tmp_path / "a", tmp_path / "b"
    tr.train_prior(tr.TrainConfig(out=str(a / "p.pt"), log_dir=str(a / "log"), **kw))
    real, calls = tr.prior_loss, []

    def dies_at_step_7(*args):
        calls.append(1)
        if len(calls) == 7:
            raise KeyboardInterrupt
        return real(*args)
    monkeypatch.setattr(tr, "prior_loss", dies_at_step_7)
    with pytest.raises(KeyboardInterrupt):
        tr.train_prior(tr.TrainConfig(out=str(b / "p.pt"), log_dir=str(b / "log"), **kw))
    monkeypatch.setattr(tr, "prior_loss", real)
    assert load_prior(b / "p.pt").extra["step"] == 6
    tr.train_prior(tr.TrainConfig(resume=True, out=str(b / "p.pt"), log_dir=str(b / "log"), **kw))
    wa, wb = load_prior(a / "p.pt").state_dict(), load_prior(b / "p.pt").state_dict()
    assert all(torch.equal(wa[k], wb[k]) for k in wa)


@pytest.mark.parametrize("which", ["V2_WEIGHTS", "V2_MIX_WEIGHTS"])
def test17_shipped_v2_weights_are_trained(which):
    """Both v2 weights load as the v2 decoder and reconstruct held-out materials of the
    compositional mix (which ``prior_v2.pt`` never saw) far better than an untrained network and
    than the trivial baseline. Measured at these 4 materials, 128²: ``prior_v2.pt`` k_d 0.050,
    k_s 0.022, α 0.067, n_d 6.8°; ``prior_v2_mix.pt`` 0.051, 0.028, 0.073, 7.7°; untrained 0.37,
    0.27, 0.36, 37.6°; trivial 0.126, 0.049, 0.168, 12.1°."""
    import mi_svbrdf.prior.autoencoder as ae
    from mi_svbrdf.prior.evaluate import trivial_baseline
    from mi_svbrdf.synth.composed import generate_training_material
    model = load_prior(getattr(ae, which))
    assert model.config.arch == "v2"
    t = torch.cat([material_to_tensor(generate_training_material(123_456 + i, 128)) for i in range(4)])
    with torch.no_grad():
        m = aggregate([reconstruction_metrics(model.decode(model.encode(t)), t)])
    triv = aggregate([reconstruction_metrics(trivial_baseline(t), t)])
    assert m["diffuse_rmse"] < 0.08 and m["normal_deg"] < 10.0 and 0.8 < m["chroma_ratio"] < 1.2, m
    for k in ("diffuse_rmse", "specular_rmse", "roughness_rmse", "normal_deg"):
        assert m[k] < 0.75 * triv[k], (k, m[k], triv[k])


def test18_train_prior_cli_refuses_bad_flags_before_any_work(tmp_path, capsys):
    from mi_svbrdf.cli import main
    out, log = tmp_path / "p.pt", tmp_path / "log"
    base = ["train-prior", "--minutes", "0.01", "--out", str(out), "--log-dir", str(log), "--no-progress"]
    assert main(base + ["--exclude-component", "marble"]) == 2
    assert "marble" in capsys.readouterr().err
    assert main(base + ["--generator", "families", "--exclude-component", "wood"]) == 2
    assert main(base + ["--exclude-family", "wood"]) == 2           # the mix has components instead
    assert "--generator families" in capsys.readouterr().err
    assert main(base + ["--resume"]) == 2                            # nothing to resume
    assert "train_state" in capsys.readouterr().err
    assert not out.exists()


def test19_train_prior_cli_passes_loss_and_decoder_flags(tmp_path, capsys, monkeypatch):
    """--specular-weight, --out-kernel and --half-width reach the TrainConfig; --out-kernel or
    --half-width with v1 is refused before anything is written."""
    import mi_svbrdf.prior.train as train
    from mi_svbrdf.cli import main
    out, log = tmp_path / "p.pt", tmp_path / "log"
    base = ["train-prior", "--minutes", "0.01", "--out", str(out), "--log-dir", str(log), "--no-progress"]
    assert main(base + ["--arch", "v1", "--out-kernel", "3"]) == 2
    assert "--out-kernel" in capsys.readouterr().err
    assert main(base + ["--arch", "v1", "--half-width", "16"]) == 2
    assert "--half-width" in capsys.readouterr().err
    assert not out.exists() and not log.exists()
    seen = {}

    def fake(cfg):
        seen["cfg"] = cfg
        return {"steps": 0, "train_seconds": 0.0, "out": str(out),
                "final_val": dict(diffuse_rmse=0, specular_rmse=0, roughness_rmse=0, normal_deg=0, chroma_ratio=1)}
    monkeypatch.setattr(train, "train_prior", fake)
    assert main(base + ["--out-kernel", "3", "--specular-weight", "3"]) == 0
    cfg = seen["cfg"]
    assert cfg.ae.arch == "v2" and cfg.ae.out_kernel == 3 and cfg.w_specular == 3.0
    assert cfg.ae.widths == (0, 48, 96) and cfg.ae.sub_pixels == 4
    assert main(base + ["--half-width", "16"]) == 0
    assert seen["cfg"].ae.widths == (16, 48, 96) and seen["cfg"].ae.sub_pixels == 2
    assert main(base + ["--arch", "v1"]) == 0
    assert seen["cfg"].ae.out_kernel == 3 and seen["cfg"].w_specular == 1.5      # v1's own 3x3; the default weight


@pytest.mark.parametrize("shape,box,weights", [((24, 13), (0, 24, 0, 13), "v1"), ((11, 30), (2, 10, 3, 27), "v1"),
                                               ((32, 32), (3, 28, 5, 30), "v1"), ((22, 22), (1, 21, 0, 19), "v2")],
                         ids=["tall", "wide-box", "fit-like-box", "v2"])
def test20_banded_decoder_matches_the_whole_and_ignores_the_worker_count(shape, box, weights):
    """BandedDecoder (the latent stage's decoder): the shipped priors decoded on the pixels'
    bounding box only (v1 in four stages, each on the region the next reads; v2 in one), in one
    band or two, give the whole decode's pixels and gradients up to rounding, split the box's
    longer side, and give the same bytes whatever torch's thread count and with 1, 2 and 3
    workers (each band on one torch thread, summed in band order)."""
    from mi_svbrdf.prior.autoencoder import V2_WEIGHTS
    from mi_svbrdf.prior.banded import BandedDecoder, plan_bands
    model = load_prior(V2_WEIGHTS if weights == "v2" else None)
    assert [(s, m) for _, s, m in model.decoder_stages()] == ([(1, 3), (2, 1), (2, 1), (2, 1)] if weights == "v1"
                                                              else [(8, 4)])
    torch.manual_seed(6)
    h, w = shape
    z0 = 0.5 * torch.randn(1, 32, h, w)
    ys = torch.randint(8 * box[0], 8 * box[1], (3000,))
    xs = torch.randint(8 * box[2], 8 * box[3], (3000,))
    ys[0], ys[1], xs[0], xs[1] = 8 * box[0], 8 * box[1] - 1, 8 * box[2], 8 * box[3] - 1   # the box's corners
    idx = ys * 8 * w + xs
    wt = torch.randn(3000, 10)

    def run(dec):
        z = z0.clone().requires_grad_(True)
        rows = dec(z)
        g, = torch.autograd.grad((rows * wt).sum(), z)
        return rows.detach(), g
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        whole = run(lambda z: model.decode_rows(z, model.pixel_rows(idx, 8 * w)))
        with BandedDecoder(model, (h, w), idx, max_bands=1) as bd:
            assert bd.bands == 1 and bd.box == box and bd.whole == (weights == "v2")   # v2: its own decode_rows
            one = run(bd.decode_rows)
        got = {}
        for threads, workers in ((1, 1), (4, 1), (4, 2), (1, 3)):     # torch's threads never matter
            torch.set_num_threads(threads)
            with BandedDecoder(model, (h, w), idx, max_bands=2, workers=workers) as bd:
                long_rows = box[1] - box[0] >= box[3] - box[2]
                assert bd.bands == 2 and bd.dim == (2 if long_rows else 3) and bd.workers == min(workers, 2)
                got[threads, workers] = run(bd.decode_rows)
            assert torch.get_num_threads() == threads                 # the caller's setting is kept
    finally:
        torch.set_num_threads(before)
    if weights == "v2":
        assert torch.equal(one[0], whole[0]) and torch.equal(one[1], whole[1])
    for rows, g in (one, got[1, 1]):
        assert (rows - whole[0]).abs().max() < 1e-5
        assert (g - whole[1]).abs().max() < 1e-5 * whole[1].abs().max()
    for key in ((4, 1), (4, 2), (1, 3)):
        assert torch.equal(got[key][0], got[1, 1][0]) and torch.equal(got[key][1], got[1, 1][1]), key
    # too short for two bands next to the reach (v1: 5 cells, v2: 4): one band of the box
    short = 4 * math.ceil(model.decoder_reach()) - 1
    every = torch.arange(64 * short * short)
    with BandedDecoder(model, (short, short), every, workers=2) as bd:
        assert bd.bands == 1 and bd.box == (0, short, 0, short)
        z = 0.5 * torch.randn(1, 32, short, short)
        ref = model.decode_rows(z, model.pixel_rows(every, 8 * short))
        assert (bd.decode_rows(z) - ref).abs().max() < 1e-5
    assert plan_bands(19, 5) == 1 and plan_bands(20, 5) == 2 and plan_bands(64, 5, max_bands=1) == 1
    # a model whose weights train is decoded whole, by its own path
    tiny = SVBRDFAutoencoder(TINY)
    zt = torch.randn(1, 3, 40, 40)
    with BandedDecoder(tiny, (40, 40), idx) as bd:
        assert bd.whole and bd.bands == 1
        assert torch.equal(bd.decode_rows(zt), tiny.decode_rows(zt, tiny.pixel_rows(idx, 320)))
    with pytest.raises(ValueError, match="index"):
        BandedDecoder(model, (4, 4), torch.tensor([16 * 64]))


def test20b_the_region_plan_of_each_stage():
    """axis_plan: each stage reads its output's tile plus its margin (clipped to the grid), its
    bands tile that output, and the last narrowing lands on the box's pixels."""
    from mi_svbrdf.prior.banded import axis_plan
    stages = [(1, 3), (2, 1), (2, 1), (2, 1)]                     # the shipped v1 decoder
    plans, cut = axis_plan(32, 3, 20, stages, 1)
    # backwards from pixels [24, 160): 1/2 tile [12, 80) reads [11, 81); 1/4 tile [5, 41) reads
    # [4, 42); 1/8 tile [2, 21) reads [1, 22); the 1/8 level's tile [1, 22) reads z [0, 25)
    assert plans == [[(0, 25, 1, 22)], [(0, 21, 2, 40)], [(0, 38, 2, 74)], [(1, 71, 2, 138)]]
    assert cut == (0, 136)
    two, cut2 = axis_plan(32, 3, 20, stages, 2)                   # two bands: each its own margin
    assert two[0] == [(0, 14, 1, 11), (8, 25, 3, 14)] and cut2 == cut
    for one_band, bands in zip(plans, two):                       # the bands' kept outputs tile the stage's
        assert sum(k1 - k0 for *_, k0, k1 in bands) == one_band[0][3] - one_band[0][2]
    assert axis_plan(32, 0, 32, stages, 1)[0][0] == [(0, 32, 0, 32)]        # the whole z: no margin to add
    assert axis_plan(16, 2, 14, [(8, 0)], 1) == ([[(2, 14, 0, 96)]], (0, 96))   # the linear code: none
    with pytest.raises(ValueError, match="axis_plan"):
        axis_plan(8, 5, 5, stages, 1)
