"""The SVBRDF auto-encoder: valid decoder ranges, float64 gradcheck, shipped weights, shapes,
augmentation consistent with the normals, the PCA baseline, prior-eval and a training smoke run."""
import json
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
    assert res["count"] == 2 and 0 < res["diffuse_rmse"] < 0.2 and 0.3 < res["chroma_ratio"] < 1.7
    assert main(["prior-eval", str(tmp_path / "missing")]) == 2


def test10_train_smoke(tmp_path):
    from mi_svbrdf.prior.train import TrainConfig, train_prior
    # 6 s of training: more than 5 steps even on a loaded 2-core machine (3 s gave exactly 5 at load 20)
    cfg = TrainConfig(minutes=0.1, out=str(tmp_path / "p.pt"), log_dir=str(tmp_path / "log"),
                      ae=AEConfig(latent_channels=4, widths=(8, 8, 8)), batch=2, crop=16,
                      pool_size=3, pool_res=(32,), val_count=2, pca_materials=2, progress=False)
    s = train_prior(cfg)
    assert s["steps"] > 5
    model = load_prior(tmp_path / "p.pt")
    assert model.config.latent_channels == 4
    assert (tmp_path / "log" / "loss_curve.png").stat().st_size > 1000
    assert (tmp_path / "log" / "heldout_sheet.png").stat().st_size > 1000
    (tmp_path / "bad.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="bad.pt"):
        load_prior(tmp_path / "bad.pt")


def test11_pca_initialisation_is_the_linear_code():
    """After init_linear_from_pca the model is exactly the raw-space PCA code."""
    from mi_svbrdf.prior.autoencoder import inverse_activate
    torch.manual_seed(3)
    maps = torch.cat([material_to_tensor(generate_material(s, 32)) for s in range(3)])
    raw = inverse_activate(maps)
    pca = PCABaseline.fit(raw, 8)
    model = SVBRDFAutoencoder(AEConfig(latent_channels=8, widths=(8, 8, 8)))
    model.init_linear_from_pca(pca.mean, pca.basis)
    with torch.no_grad():
        got = model(maps)
        x = raw.reshape(3, 10, 4, 8, 4, 8).permute(0, 2, 4, 1, 3, 5).reshape(-1, 640) - pca.mean
        rec = ((x @ pca.basis.T) @ pca.basis + pca.mean).reshape(3, 4, 4, 10, 8, 8)
        ref = activate(rec.permute(0, 3, 1, 4, 2, 5).reshape(3, 10, 32, 32))
    assert (got - ref).abs().max() < 1e-4
    with pytest.raises(ValueError, match="basis"):
        model.init_linear_from_pca(pca.mean, pca.basis[:4])
