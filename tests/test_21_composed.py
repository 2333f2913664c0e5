"""The compositional material generator: determinism, validity, exclude/require, statistics, CLI.

Statistics bounds were measured over seeds 0-59 at 64² (2026-12-15: metallic 0.23, median
dielectric k_s 0.040, alpha q05 0.036 / q95 0.73; other seed blocks gave metallic 0.12-0.25)."""

import numpy as np
import pytest

from mi_svbrdf.synth.composed import (COMPONENTS, PATTERNS, MapSampler, components_of,
                                       distribution_stats, generate_composed, generate_training_material,
                                       is_metallic)
from mi_svbrdf.synth.materials import FAMILIES, height_to_normal

MAPS = ("diffuse", "specular", "roughness", "detail_normal", "height")


def _assert_valid(m, what):
    res = m.roughness.shape[0]
    assert m.diffuse.shape == m.specular.shape == m.detail_normal.shape == (res, res, 3), what
    for name in MAPS:
        a = getattr(m, name)
        assert a.dtype == np.float32 and np.isfinite(a).all(), (what, name)
    assert m.diffuse.min() >= 0 and m.specular.min() >= 0 and m.specular.max() <= 1, what
    assert (m.diffuse + m.specular).max() <= 1 + 1e-6, what
    assert m.roughness.min() >= 0.02 - 1e-7 and m.roughness.max() <= 1.0, what
    assert np.abs(np.linalg.norm(m.detail_normal, axis=-1) - 1).max() < 1e-4, what
    assert m.detail_normal[..., 2].min() > 0, what


@pytest.fixture(scope="module")
def drawn():
    """60 composed materials at 64² (seeds 0-59)."""
    return [generate_composed(s, 64) for s in range(60)]


def test01_deterministic():
    a, b, c = generate_composed(7, 48), generate_composed(7, 48), generate_composed(8, 48)
    for k in MAPS:
        assert np.array_equal(getattr(a, k), getattr(b, k)), k
    assert a.family == b.family
    assert not np.array_equal(a.diffuse, c.diffuse)
    x, y = generate_composed(7, 48, exclude=("wear",), require="stone"), \
        generate_composed(7, 48, exclude=("wear",), require="stone")
    assert np.array_equal(x.roughness, y.roughness) and x.family == y.family


def test02_valid_with_relief_and_labels(drawn):
    for s, m in enumerate(drawn):
        _assert_valid(m, f"seed {s} {m.family}")
        assert m.family.startswith("composed:"), m.family
        comps = components_of(m)
        assert comps and set(comps) <= set(COMPONENTS) and set(comps) & set(PATTERNS), m.family
        assert list(comps) == [c for c in COMPONENTS if c in comps], m.family  # canonical order
        # not flat, and the normals are the height field's where the slope cap is inactive
        assert np.degrees(np.arccos(m.detail_normal[..., 2])).mean() > 0.3, m.family
        ref = height_to_normal(m.height)
        ok = ref[..., 2] > np.cos(np.deg2rad(62.0))
        np.testing.assert_allclose(m.detail_normal[ok], ref[ok], atol=1e-4)
    used = {c for m in drawn for c in components_of(m)}
    assert used == set(COMPONENTS)                     # every component appears in 60 draws


@pytest.mark.parametrize("comp", COMPONENTS)
def test03_exclude_and_require(comp):
    for s in range(50 if comp in ("blend", "stone") else 20):
        m = generate_composed(s, 32, exclude=(comp,))
        assert comp not in components_of(m), (s, m.family)
    for s in range(8):
        m = generate_composed(s, 32, require=comp)
        assert comp in components_of(m), (s, m.family)
        _assert_valid(m, m.family)


def test04_exclude_several_and_bad_names():
    for s in range(20):
        m = generate_composed(s, 32, exclude=("tiles", "wood", "stone", "weave", "blend"))
        assert set(components_of(m)) & {"tiles", "wood", "stone", "weave", "blend"} == set()
    with pytest.raises(ValueError, match="exclude: unknown component 'marble'"):
        generate_composed(0, 32, exclude=("marble",))
    with pytest.raises(ValueError, match="require: unknown component 'fbm'"):
        generate_composed(0, 32, require="fbm")
    with pytest.raises(ValueError, match="require: component 'wear' is also in exclude"):
        generate_composed(0, 32, exclude=("wear",), require="wear")
    with pytest.raises(ValueError, match="exclude: at least one pattern"):
        generate_composed(0, 32, exclude=PATTERNS)
    with pytest.raises(ValueError, match="res"):
        generate_composed(0, 4)


def test05_statistics_follow_real_surfaces(drawn):
    st = distribution_stats(drawn)
    assert 0.07 <= st["metal_fraction"] <= 0.4, st["metal_fraction"]          # measured 0.23
    assert 0.025 <= st["ks_dielectric"]["q50"] <= 0.065, st["ks_dielectric"]   # measured 0.040
    assert 0.015 <= st["ks_dielectric"]["q05"] and st["ks_dielectric"]["q95"] <= 0.12
    assert st["alpha"]["q05"] < 0.05 and st["alpha"]["q95"] > 0.6, st["alpha"]
    for m in drawn:
        if is_metallic(m):      # metals: coloured or bright k_s, k_d near 0 on most pixels
            met = m.specular.mean(-1) > m.diffuse.mean(-1)
            assert np.median(m.diffuse.mean(-1)[met]) < 0.07, m.family
            assert np.median(m.specular.mean(-1)[met]) > 0.15, m.family
    # alpha follows k_d in some materials, opposes it in others and is unrelated in the rest
    corr = []
    for m in drawn:
        lum, a = m.diffuse.mean(-1).ravel(), np.log(m.roughness).ravel()
        if lum.std() > 1e-3 and a.std() > 1e-3:
            corr.append(np.corrcoef(lum, a)[0, 1])
    corr = np.array(corr)
    assert (corr > 0.3).sum() >= 5 and (corr < -0.3).sum() >= 5 and (np.abs(corr) < 0.15).sum() >= 5


def test06_training_mix():
    mats = [generate_training_material(s, 32) for s in range(40)]
    comp = [m.family.startswith("composed:") for m in mats]
    assert 0.5 <= np.mean(comp) <= 0.95                       # composed_fraction 0.75
    old = {p for m, c in zip(mats, comp) if not c for p in m.family.split("+")}
    assert old and old <= set(FAMILIES)
    a, b = generate_training_material(3, 32), generate_training_material(3, 32)
    assert a.family == b.family and np.array_equal(a.diffuse, b.diffuse)
    assert all(m.family.startswith("composed:") for m in
               (generate_training_material(s, 32, composed_fraction=1.0) for s in range(5)))
    assert not any(m.family.startswith("composed:") for m in
                   (generate_training_material(s, 32, composed_fraction=0.0) for s in range(5)))
    for s in range(20):
        assert "wood" not in components_of(generate_training_material(s, 32, exclude=("wood",)))
    with pytest.raises(ValueError, match="composed_fraction"):
        generate_training_material(0, 32, composed_fraction=1.5)


def test07_cli(tmp_path):
    import cv2
    from mi_svbrdf.cli import main
    from mi_svbrdf.io.exr import read_exr
    sheet, hist, maps = tmp_path / "s.png", tmp_path / "h.png", tmp_path / "maps"
    assert main(["materials", "--generator", "composed", "--count", "3", "--res", "32", "--seed", "5",
                 "--require", "weave", "--exclude", "wear", "--out", str(sheet), "--hist", str(hist),
                 "--maps-out", str(maps)]) == 0
    for p in (sheet, hist):
        img = cv2.imread(str(p))
        assert img is not None and img.std() > 10, p
    subs = sorted(p for p in maps.iterdir() if p.is_dir())         # (and the .mi_svbrdf.json marker)
    assert len(subs) == 3 and all("weave" in s.name and "wear" not in s.name for s in subs)
    m = generate_composed(5, 32, exclude=("wear",), require="weave")
    np.testing.assert_allclose(read_exr(subs[0] / "diffuse.exr"), m.diffuse, atol=1e-6)
    assert main(["materials", "--generator", "mix", "--count", "4", "--res", "32", "--composed-fraction", "0",
                 "--maps-out", str(tmp_path / "mix"), "--hist", str(tmp_path / "mix.png")]) == 0
    assert not any("c-" in s.name for s in (tmp_path / "mix").iterdir() if s.is_dir())   # only the old families
    assert (tmp_path / "mix.png").is_file()


def test08_sampler_streams_the_same_statistics(drawn):
    sampler = MapSampler(max_pixels=1024)
    for m in drawn[:10]:
        sampler.add(m)
    st = sampler.stats()
    assert st == distribution_stats(drawn[:10], max_pixels=1024)
    assert st["count"] == 10 and len(sampler.alpha) == 10 and all(a.size == 1024 for a in sampler.alpha)
    assert sum(st["component_fraction"][p] > 0 for p in PATTERNS) >= 3
    with pytest.raises(ValueError, match="no materials"):
        MapSampler().stats()


@pytest.mark.parametrize("args, msg", [
    (["--generator", "composed", "--exclude", "marble"], "--exclude: unknown component 'marble'"),
    (["--generator", "composed", "--require", "fbm"], "--require: unknown component 'fbm'"),
    (["--generator", "composed", "--require", "wear", "--exclude", "wear"], "also in exclude"),
    (["--exclude", "wear"], "--generator composed or mix"),
    (["--generator", "composed", "--family", "wood"], "--family applies"),
    (["--generator", "mix", "--require", "wood"], "--require applies"),
    (["--hist", "h.jpg"], "--hist 'h.jpg': expected a .png"),
    (["--generator", "composed", "--composed-fraction", "0.5"], "--composed-fraction applies"),
    (["--generator", "mix", "--composed-fraction", "1.5"], "--composed-fraction"),
])
def test09_cli_bad_input(tmp_path, capsys, args, msg):
    from mi_svbrdf.cli import main
    out = tmp_path / "never.png"
    assert main(["materials", "--count", "2", "--res", "32", "--out", str(out), *args]) == 2
    assert msg in capsys.readouterr().err
    assert not out.exists()
    assert main(["materials", "--generator", "stone"]) == 2   # argparse choices
