"""Procedural SVBRDF materials: determinism, value ranges, map correlations, frame, CLI."""

import numpy as np
import pytest

from mi_svbrdf.synth.materials import (FAMILIES, generate_material, height_to_normal,
                                        material_sheet, random_family)


def _assert_valid(m, what):
    res = m.roughness.shape[0]
    assert m.diffuse.shape == m.specular.shape == m.detail_normal.shape == (res, res, 3), what
    for name in ("diffuse", "specular", "roughness", "detail_normal", "height"):
        a = getattr(m, name)
        assert a.dtype == np.float32, (what, name)
        assert np.isfinite(a).all(), (what, name)
    assert m.diffuse.min() >= 0 and m.diffuse.max() <= 1, what
    assert m.specular.min() >= 0 and m.specular.max() <= 1, what
    assert (m.diffuse + m.specular).max() <= 1 + 1e-6, what
    assert m.roughness.min() >= 0.02 - 1e-7 and m.roughness.max() <= 1.0, what
    n = np.linalg.norm(m.detail_normal, axis=-1)
    assert np.abs(n - 1).max() < 1e-4, what
    assert m.detail_normal[..., 2].min() > 0, what


def test01_same_seed_identical():
    a, b = generate_material(11, 64), generate_material(11, 64)
    c = generate_material(12, 64)
    for k in ("diffuse", "specular", "roughness", "detail_normal", "height"):
        assert np.array_equal(getattr(a, k), getattr(b, k)), k
    assert a.family == b.family
    assert not np.array_equal(a.diffuse, c.diffuse)


@pytest.mark.parametrize("family", FAMILIES + ("wood+paint", "tiles+rust", "fabric+metal"))
def test02_ranges_every_family(family):
    for seed in (0, 1):
        m = generate_material(seed, 64, family)
        assert m.family == family
        _assert_valid(m, f"{family} seed {seed}")
        # not flat: every family has some relief and some texture
        assert np.degrees(np.arccos(m.detail_normal[..., 2])).mean() > 0.5, family
        assert m.diffuse.std() + m.specular.std() + m.roughness.std() > 1e-3, family


def test03_normal_frame_convention():
    """x along +column, y along -row: a height rising to the right tilts n_d to -x, one rising
    upwards (towards row 0) tilts it to -y; slopes are per patch width."""
    res = 32
    c = (np.arange(res) + 0.5) / res
    ramp_x = np.tile(c[None, :], (res, 1)) * 0.5           # dh/dx = 0.5
    ramp_up = np.tile(c[::-1, None], (1, res)) * 0.25       # dh/dy = 0.25
    n1, n2 = height_to_normal(ramp_x), height_to_normal(ramp_up)
    np.testing.assert_allclose(n1[5, 5], np.array([-0.5, 0, 1]) / np.sqrt(1.25), atol=1e-5)
    np.testing.assert_allclose(n2[5, 5], np.array([0, -0.25, 1]) / np.sqrt(1.0625), atol=1e-5)
    # a generated material's normals are the height field's (where the slope cap is inactive)
    m = generate_material(3, 64, "voronoi")
    ref = height_to_normal(m.height)
    ok = ref[..., 2] > np.cos(np.deg2rad(62.0))
    assert ok.mean() > 0.9
    np.testing.assert_allclose(m.detail_normal[ok], ref[ok], atol=1e-4)


def test04_correlated_maps():
    # tiles: grout (the lowest 15% of the height) is darker and rougher than the tiles
    for seed in range(3):
        m = generate_material(seed, 128, "tiles")
        low = m.height < np.quantile(m.height, 0.15)
        high = m.height > np.quantile(m.height, 0.5)
        assert m.diffuse[low].mean() < m.diffuse[high].mean(), seed
        assert m.roughness[low].mean() > m.roughness[high].mean(), seed
    # metal: low k_d, high k_s
    for seed in range(3):
        m = generate_material(seed, 64, "metal")
        assert m.diffuse.mean() < 0.06 and m.specular.mean() > 0.3, seed


def test05_colours_saturated_and_varied():
    mats = [generate_material(s, 64) for s in range(24)]
    chroma = [np.abs(m.diffuse - m.diffuse.mean(-1, keepdims=True)).mean() for m in mats]
    assert np.median(chroma) > 0.04
    hues = [np.argmax(m.diffuse.reshape(-1, 3).mean(0)) for m in mats]
    assert len(set(hues)) == 3  # red-, green- and blue-dominated materials all occur
    fams = {random_family(np.random.default_rng(s)) for s in range(200)}
    assert set(FAMILIES) <= {p for f in fams for p in f.split("+")}
    assert any("+" in f for f in fams)


def test07_bad_family_errors():
    with pytest.raises(ValueError, match="unknown material family 'marble'"):
        generate_material(0, 32, "marble")
    with pytest.raises(ValueError, match="res"):
        generate_material(0, 4)


def test08_cli_sheet_and_maps(tmp_path):
    import cv2
    from mi_svbrdf.cli import main
    from mi_svbrdf.io.exr import read_exr
    sheet, maps = tmp_path / "sheet.png", tmp_path / "maps"
    assert main(["materials", "--count", "3", "--seed", "40", "--res", "32", "--out", str(sheet),
                 "--maps-out", str(maps)]) == 0
    img = cv2.imread(str(sheet))
    assert img is not None and img.shape[0] >= 3 * 96 and img.shape[1] >= 5 * 96
    assert img.std() > 10
    subs = sorted(p for p in maps.iterdir() if p.is_dir())        # (and the .mi_svbrdf.json marker)
    assert len(subs) == 3
    for i, sub in enumerate(subs):
        m = generate_material(40 + i, 32)
        np.testing.assert_allclose(read_exr(sub / "diffuse.exr"), m.diffuse, atol=1e-6)
        np.testing.assert_allclose(read_exr(sub / "specular.exr"), m.specular, atol=1e-6)
        r = read_exr(sub / "roughness.exr")
        assert r.shape == (32, 32, 3)
        np.testing.assert_allclose(r, np.repeat(m.roughness[..., None], 3, -1), atol=1e-6)
        np.testing.assert_allclose(read_exr(sub / "detail_normal.exr"), m.detail_normal, atol=1e-6)
    assert main(["materials", "--count", "2"]) == 2  # neither --out nor --maps-out


def test09_sheet_label_mismatch(tmp_path):
    m = generate_material(0, 32)
    with pytest.raises(ValueError, match="labels"):
        material_sheet([m], tmp_path / "s.png", labels=["a", "b"])
