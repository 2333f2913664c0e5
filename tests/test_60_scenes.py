"""The bundled scene XMLs (scenes/*.xml): each loads with ``mi.load_file`` and its ``<default>``
overrides, and renders at small resolution to a finite image that is not black; the relight
template reproduces a fit result's own renders."""
from pathlib import Path

import mitsuba as mi
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
SCENES = ROOT / "scenes"
#: Smallest fraction of pixels with some light for a render to count as "not black".
MIN_LIT = 0.05
#: Largest mean |difference| (linear, object pixels) between the relight XML and the fit's render.
RELIGHT_TOL = 0.005


@pytest.fixture(scope="module")
def result_dir(tmp_path_factory):
    """A tiny real fit result (32², 10 refinement iterations) written by write_result."""
    from mi_svbrdf.fit.latent import LatentConfig
    from mi_svbrdf.fit.pipeline import FitConfig, fit_scan
    from mi_svbrdf.fit.refine import RefineConfig
    from mi_svbrdf.io.result import write_result
    from mi_svbrdf.io.scan import load_scan
    from mi_svbrdf.synth.generate import generate_scan
    tmp = tmp_path_factory.mktemp("scenes")
    scan = load_scan(generate_scan(4, tmp / "scan", res=32, kind="composed"))
    cfg = FitConfig(known_lights=True, latent=LatentConfig(iterations=0),
                    refine=RefineConfig(iterations=10))
    res = fit_scan(scan, cfg, progress=False)
    return write_result(res, tmp / "result")


def _render(name, spp=4, **params):
    scene = mi.load_file(str(SCENES / name), res=32, spp=spp, **params)
    return scene, np.asarray(mi.render(scene))


def _check(img):
    assert img.shape == (32, 32, 3)
    assert np.isfinite(img).all()
    assert img.min() >= 0
    lit = (img.max(-1) > 1e-4).mean()
    assert lit >= MIN_LIT, lit


def test01_every_xml_is_tested():
    assert sorted(p.name for p in SCENES.glob("*.xml")) == sorted(
        ["default_scan.xml", "result_relight.xml", "result_relight_env.xml", "material_preview.xml"])


def test02_default_scan_renders_and_exposes_the_maps():
    scene, img = _render("default_scan.xml")
    _check(img)
    params = mi.traverse(scene)
    for k in ("diffuse", "specular", "roughness", "detail_normal"):
        assert f"object.bsdf.{k}" in params
    assert params["object.bsdf.diffuse"].shape == (128, 128, 3)
    # the light is a parameter: moving it changes the image
    _, img2 = _render("default_scan.xml", lx=-1.0, ly=-0.5)
    assert np.abs(img - img2).mean() > 0.1 * img.mean()


def test03_material_preview_renders():
    _, img = _render("material_preview.xml")
    _check(img)


def test04_result_relight_point_light_matches_the_fit_render(result_dir):
    import json
    from mi_svbrdf.io.exr import read_ldr, read_mask
    lights = json.loads((result_dir / "lights.json").read_text())
    l0 = lights["positions"][0]
    _, img = _render("result_relight.xml", spp=64, result=str(result_dir), lx=l0[0], ly=l0[1],
                     lz=l0[2], intensity=lights["intensity"])
    _check(img)
    ref = read_ldr(result_dir / "renders" / "000.png")        # linear, clipped to [0, 1]
    mask = read_mask(result_dir / "mask.png")
    # object pixels away from the silhouette (the box pixel filter blends the rim with black)
    import cv2
    inner = cv2.erode(mask.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    diff = np.abs(np.clip(img, 0, 1) - ref)[inner].mean()
    print(f"relight vs fit render: mean |diff| {diff:.4f}")
    assert diff < RELIGHT_TOL, diff


def test05_result_relight_env_and_area_light_under_path(result_dir):
    _, img = _render("result_relight_env.xml", spp=8, result=str(result_dir))
    _check(img)
    # the area light alone (no environment) still lights the object
    _, img_area = _render("result_relight_env.xml", spp=8, result=str(result_dir), env_scale=0.0)
    _check(img_area)
    # env_scale and area_radiance drive the only two lights, and light adds: with the same
    # sampler seed the full image is the sum of the two one-light images (measured: mean
    # relative difference 7.7e-9, largest 4.5e-8, 2026-12-15), and with both at 0 it is black
    _, img_env = _render("result_relight_env.xml", spp=8, result=str(result_dir), area_radiance=0.0)
    _, dark = _render("result_relight_env.xml", spp=8, result=str(result_dir), env_scale=0.0,
                      area_radiance=0.0)
    assert np.abs(img - img_env - img_area).mean() < 1e-5 * img.mean()
    assert np.abs(img_area).mean() > 0.01 * img.mean()                # measured 0.030
    assert dark.max() == 0.0


def test06_result_relight_from_another_view(result_dir):
    _, img = _render("result_relight.xml", result=str(result_dir), sx=0.8, sy=0.3, sz=1.8)
    _check(img)


def test07_missing_result_folder_names_the_file(tmp_path):
    with pytest.raises(Exception, match="object.ply|diffuse.exr"):
        mi.load_file(str(SCENES / "result_relight.xml"), res=32, result=str(tmp_path / "nope"))
