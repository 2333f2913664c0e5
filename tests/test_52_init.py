"""Stage-1 initializers (initializers/builtin.py): silhouette inflation, k_d from I_col, the geometry path,
the depth triangulation, and the 12 real collocated photos."""
from pathlib import Path

import cv2
import numpy as np
import pytest

from mi_svbrdf.initializers import builtin as fi
from mi_svbrdf.io.exr import linear_to_srgb, read_ldr, read_mask, srgb_to_linear
from mi_svbrdf.render.camera import Camera
from mi_svbrdf.render.geometry import depth_to_mesh_arrays

REAL = Path(__file__).resolve().parents[1] / "data" / "real_flash"
LUM = np.array([0.2126, 0.7152, 0.0722])


def _q8(x):
    return srgb_to_linear(np.round(linear_to_srgb(x) * 255.0) / 255.0)


def _sphere(res=128, radius=0.6, intensity=4.0, albedo=None, fov=60.0, dist=2.0):
    """Numpy render of a Lambertian sphere at the target under the collocated flash.

    Returns (camera, I_col, hit mask, positions, normals, albedo map)."""
    cam = Camera(fov, res, res, (0.0, 0.0, dist), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0))
    d = cam.pixel_directions()
    o = np.asarray(cam.origin)
    b = d @ o
    disc = b * b - (o @ o - radius ** 2)
    hit = disc > 0
    t = -b - np.sqrt(np.maximum(disc, 0.0))
    p = o + d * t[..., None]
    n = p / radius
    if albedo is None:
        alb = np.broadcast_to(np.array([0.6, 0.45, 0.3]), p.shape)
    else:
        alb = albedo(p)
    cos = np.maximum((n * -d).sum(-1), 0.0)
    img = alb / np.pi * (intensity * cos / (t * t))[..., None]
    img = np.where(hit[..., None], np.clip(img, 0, 1), 0.0).astype(np.float32)
    return cam, img, hit, p, n, np.asarray(alb)


def _texture(p):
    return np.stack([0.45 + 0.3 * np.sin(9 * p[..., 0]), 0.35 + 0.2 * np.cos(7 * p[..., 1]),
                     0.3 + 0.15 * np.sin(5 * p[..., 0] + 4 * p[..., 1])], -1)


def _angle(a, b):
    return np.degrees(np.arccos(np.clip((a * b).sum(-1), -1.0, 1.0)))


def test01_disc_inflates_to_a_hemisphere():
    h, w, R = 96, 96, 30.0
    yy, xx = np.mgrid[0:h, 0:w] + 0.5
    r = np.hypot(xx - 48, yy - 48)
    mask = r < R
    height, info = fi.inflate_silhouette(mask)
    inner = r < 0.8 * R
    # discrete Dirichlet boundary sits half a pixel outside the last mask pixel
    ref = np.sqrt(np.maximum((R + 0.5) ** 2 - r ** 2, 0.0))
    err = np.abs(height - ref)[inner].max() / R
    assert err < 0.03, f"inflated disc deviates from a hemisphere by {err:.3f} R"
    assert (height[~mask] == 0).all() and info["cg_iterations"] > 0


def test02_image_init_mask_and_normals_on_a_sphere():
    cam, img, hit, _, n_true, _ = _sphere()
    res = fi.initialize("image", fi.InitInputs(_q8(img), cam, intensity=4.0))
    iou = (res.mask & hit).sum() / (res.mask | hit).sum()
    assert iou > 0.95, f"mask IoU {iou:.4f}"
    m = res.mask & hit
    err = _angle(res.base_normal, n_true)[m].mean()
    facing = np.broadcast_to(-cam.axes()[2], n_true.shape)          # a flat map facing the camera
    flat = _angle(facing, n_true)[m].mean()
    # measured: 1.2 deg against 34.4 deg for a flat map facing the camera
    assert err < 4.0 and err < 0.2 * flat, f"normal error {err:.2f} deg, flat {flat:.2f} deg"
    nrm = np.linalg.norm(res.base_normal, axis=-1)
    assert np.allclose(nrm, 1.0, atol=1e-5)
    assert (res.depth[~res.mask] == 0).all() and (res.depth[res.mask] > 0).all()


def test03_image_init_diffuse_tracks_a_texture_with_known_intensity():
    cam, img, hit, _, n_true, alb = _sphere(albedo=_texture)
    res = fi.init_from_image(_q8(img), cam, intensity=4.0)
    cosv = (n_true * -cam.pixel_directions()).sum(-1)
    sel = res.mask & hit & (cosv > 0.3)
    rel = np.abs(res.diffuse[sel] - alb[sel]) / alb[sel]
    # measured: median 5 % (the inflated cap is a little off the true sphere's depth)
    assert np.median(rel) < 0.10, f"median k_d relative error {np.median(rel):.3f}"
    corr = np.corrcoef(res.diffuse[sel].ravel(), alb[sel].ravel())[0, 1]
    assert corr > 0.95, f"k_d does not follow the texture (corr {corr:.3f})"
    assert res.diffuse.min() >= 0 and res.diffuse.max() <= 1
    assert np.allclose(res.specular, fi.ImageInitConfig().specular)
    assert np.allclose(res.detail_normal, [0, 0, 1])


def test04_geometry_init_is_exact_with_a_true_gbuffer():
    cam, img, hit, p, n, alb = _sphere(albedo=_texture)
    res = fi.init_from_geometry(img, cam, positions=p, normals=-n, mask=hit, intensity=4.0)
    assert res.info["flipped_normals"] == hit.sum()             # inside-out normals are turned
    assert _angle(res.base_normal, n)[hit].max() < 0.05   # float32 maps
    cosv = (n * -cam.pixel_directions()).sum(-1)
    sel = hit & (cosv > 0.15)
    assert np.abs(res.diffuse[sel] - alb[sel]).max() < 1e-4
    # intensity estimated from the true median albedo luminance
    med = float(np.median((alb @ LUM)[hit & (cosv >= 0.5)]))
    est = fi.init_from_geometry(img, cam, positions=p, normals=n, mask=hit,
                                config=fi.GeometryInitConfig(median_albedo=med))
    assert est.intensity_estimated and est.intensity == pytest.approx(4.0, rel=0.02)
    # the depth path gives the same geometry
    _, _, fwd = cam.axes()
    depth = np.where(hit, (p - np.asarray(cam.origin)) @ fwd, 0.0)
    via_depth = fi.initialize("geometry", fi.InitInputs(img, cam, mask=hit, depth=depth,
                                                        intensity=4.0))
    assert np.abs(via_depth.positions - res.positions)[hit].max() < 1e-5
    inner = cv2.erode(hit.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    assert _angle(via_depth.base_normal, n)[inner].mean() < 1.0


def test05_depth_triangulation_reproduces_a_plane():
    cam = Camera(50.0, 40, 30, (0.3, -0.2, 2.0), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0))
    p0 = np.array([0.0, 0.0, -0.1])
    nrm = np.array([0.3, -0.2, 1.0])
    nrm /= np.linalg.norm(nrm)
    d = cam.pixel_directions()
    o = np.asarray(cam.origin)
    t = ((p0 - o) @ nrm) / (d @ nrm)
    _, _, fwd = cam.axes()
    depth = t * (d @ fwd)
    mask = np.zeros((30, 40), bool)
    mask[3:27, 5:36] = True
    mask[10:14, 20:25] = False                       # a hole: border triangles of 3 vertices
    # the one depth triangulation (the fit's): two triangles per mask pixel, facing the camera;
    # corners sit at the mean depth of their pixels, so they leave a plane by up to 0.008 here
    # and tilt its faces by up to 4.9° (measured 2026-12-15)
    v, f = depth_to_mesh_arrays(depth, cam, mask)
    assert len(f) == 2 * mask.sum()
    tri = v[f].astype(np.float64)
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    fn /= np.linalg.norm(fn, axis=1, keepdims=True)
    assert np.abs((v - p0) @ nrm).max() < 0.02
    assert np.abs(fn @ nrm).min() > np.cos(np.radians(8.0))
    assert ((fn * (o - tri.mean(1))).sum(-1) > 0).all(), "faces must face the camera"
    # normals_from_depth agrees with the plane too
    nd = fi.normals_from_depth(depth, cam, mask)
    assert _angle(nd, nrm)[mask].max() < 1e-4          # degrees (arccos rounding)


@pytest.mark.slow
@pytest.mark.skipif(not REAL.is_dir(), reason="data/real_flash missing")
def test06_image_init_on_the_real_photos():
    cam = Camera(60.0, 256, 256, (0.0, 0.0, 2.0), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0))
    d = cam.pixel_directions()
    files = sorted(REAL.glob("*input.png"))
    assert len(files) == 12
    for f in files:
        img = read_ldr(f)
        mask = read_mask(REAL / f.name.replace("input", "mask"))
        res = fi.init_from_image(img, cam, mask=mask)
        for name, a in res.maps().items():
            assert np.isfinite(a).all(), f"{f.name}: NaN/inf in {name}"
        facing = ((res.base_normal * -d).sum(-1) > 0.05)[res.mask].mean()
        assert facing >= 0.95, f"{f.name}: only {facing:.3f} of the normals face the camera"
        # depth is smooth inside the (eroded) mask: the discrete Laplacian stays tiny against
        # the depth (measured below 0.01 for a mean depth of ~1.8)
        z = res.depth.astype(np.float64)
        inner = cv2.erode(res.mask.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
        lap = np.abs(4 * z[1:-1, 1:-1] - z[:-2, 1:-1] - z[2:, 1:-1] - z[1:-1, :-2] - z[1:-1, 2:])
        assert lap[inner[1:-1, 1:-1]].max() < 0.02 * z[res.mask].mean(), f"{f.name}: rough depth"
        kd = res.diffuse[res.mask]
        assert kd.min() >= 0 and kd.max() <= 1 and (kd >= 0.999).mean() < 0.5
        assert res.intensity_estimated and res.intensity > 0


def test07_bad_input_is_named():
    cam, img, hit, p, n, _ = _sphere(res=32)
    with pytest.raises(ValueError, match="32x32 but the camera is 64x64"):
        fi.init_from_image(img, cam.scaled(64))
    with pytest.raises(ValueError, match="mask is empty"):
        fi.init_from_image(img, cam, mask=np.zeros((32, 32), bool))
    with pytest.raises(ValueError, match="uniform"):
        fi.init_from_image(np.zeros_like(img), cam)
    with pytest.raises(ValueError, match="black or saturated"):
        fi.init_from_image(np.zeros_like(img), cam, mask=hit)
    with pytest.raises(ValueError, match="unknown initializer 'nope'"):
        fi.initialize("nope", fi.InitInputs(img, cam))
    with pytest.raises(TypeError, match="takes a ImageInitConfig"):
        fi.initialize("image", fi.InitInputs(img, cam), fi.GeometryInitConfig())
    with pytest.raises(ValueError, match="needs positions"):
        fi.initialize("geometry", fi.InitInputs(img, cam, mask=hit))
    with pytest.raises(ValueError, match="depth_anchor"):
        fi.init_from_image(img, cam, config=fi.ImageInitConfig(depth_anchor="middle"))
    bad = img.copy()
    bad[0, 0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        fi.init_from_image(bad, cam)


def test08_registry_and_depth_anchor():
    assert {"geometry", "image"} <= set(fi.INITIALIZERS)
    assert fi.INITIALIZERS["geometry"].needs_geometry
    assert not fi.INITIALIZERS["image"].needs_geometry

    def const(inputs, config):
        return fi.init_image(inputs, fi.ImageInitConfig(roughness=config.roughness))

    try:
        fi.register_initializer("test_const", const, fi.ImageInitConfig)
        fi.register_initializer("test_const", const, fi.ImageInitConfig)     # idempotent
        cam, img, *_ = _sphere(res=32)
        out = fi.initialize("test_const", fi.InitInputs(img, cam),
                            fi.ImageInitConfig(roughness=0.7))
        assert np.allclose(out.roughness, 0.7)
    finally:
        fi.INITIALIZERS.pop("test_const", None)
    # mean anchor: the mean depth over the mask is the given distance
    cam, img, hit, *_ = _sphere(res=48)
    r = fi.init_from_image(img, cam, mask=hit, distance=3.0,
                           config=fi.ImageInitConfig(depth_anchor="mean"))
    assert r.depth[r.mask].mean() == pytest.approx(3.0, rel=1e-6)


#: Silhouette inflation of a sphere, fov 10° and 70° (128², the sphere 35% of the half frame),
#: in units of its radius R. Measured 2026-12-20: mean position error 0.026 / 0.056 R, max 0.144
#: / 0.151 R; depth extent 0.85 of the true cap's at both fovs; longest mesh edge 0.156 R.
SPHERE_MEAN_ERR, SPHERE_MAX_ERR = 0.08, 0.2
SPHERE_EXTENT = (0.75, 1.1)
SPHERE_MAX_EDGE = 0.2


@pytest.mark.parametrize("fov", [10.0, 70.0])
def test09_a_sphere_silhouette_inflates_to_a_sphere_in_world_units(fov, variant):
    dist = 2.0
    radius = 0.35 * dist * np.tan(np.radians(fov / 2))
    cam, _, hit, p, _, _ = _sphere(res=128, radius=radius, fov=fov, dist=dist)
    depth, _ = fi.depth_from_silhouette(hit, cam)
    q = fi.depth_to_positions(depth, cam)
    err = np.linalg.norm(q - p, axis=-1)[hit] / radius
    assert err.mean() < SPHERE_MEAN_ERR and err.max() < SPHERE_MAX_ERR, \
        f"fov {fov}: position error mean {err.mean():.3f} R, max {err.max():.3f} R"
    extent = np.ptp(q[hit][:, 2]) / np.ptp(p[hit][:, 2])
    assert SPHERE_EXTENT[0] < extent < SPHERE_EXTENT[1], f"fov {fov}: depth extent {extent:.3f} of the truth"
    v, f = depth_to_mesh_arrays(depth, cam, hit)
    edges = np.linalg.norm(v[f] - v[np.roll(f, 1, axis=1)], axis=-1).max() / radius
    assert edges < SPHERE_MAX_EDGE, f"fov {fov}: a mesh edge of {edges:.3f} R"
    # no geometry outside the mask: every vertex projects into the mask grown by one pixel
    uv = cam.project_np(v.astype(np.float64))
    col = np.clip((uv[:, 0] * cam.width).astype(int), 0, cam.width - 1)
    row = np.clip((uv[:, 1] * cam.height).astype(int), 0, cam.height - 1)
    grown = cv2.dilate(hit.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    assert grown[row, col].all(), f"fov {fov}: {(~grown[row, col]).sum()} vertices outside the mask"
    # the inflated sphere casts no shadow on itself under lights within 20° of the view axis
    from mi_svbrdf.render import DeferredRenderer, load_geometry, trace_gbuffer
    scene = load_geometry(vertices=v, faces=f)
    r = DeferredRenderer(scene, trace_gbuffer(scene, cam))
    ang = np.radians([5.0, 20.0])[:, None]
    az = np.linspace(0, 2 * np.pi, 6, endpoint=False)[None, :]
    lights = 3 * dist * np.stack([np.sin(ang) * np.cos(az), np.sin(ang) * np.sin(az),
                                  np.cos(ang) * np.ones_like(az)], -1).reshape(-1, 3)
    shadowed = (np.asarray(r.visibility(lights)) < 0.5).mean()
    assert shadowed == 0.0, f"fov {fov}: {shadowed:.4f} of the lanes shadowed by the inflated sphere"


#: The learned initializer's depth on a sphere (128², 35% of the half frame), in units of R.
#: Measured 2026-12-20 with the relief scaled by the silhouette: mean position error 0.119 /
#: 0.093 R at fov 10° / 60°, depth extent 1.32 / 1.33 of the truth; as the network predicts it
#: (``depth_scale="network"``, what ``auto`` keeps inside the training fovs 40-70°): 2.01 / 0.35 R
#: and 5.7 / 1.0.
LEARNED_SPHERE_MEAN_ERR, LEARNED_SPHERE_EXTENT = 0.2, 1.5


@pytest.mark.parametrize("fov", [10.0, 60.0])
def test10_learned_depth_follows_the_lens(fov):
    import mi_svbrdf.fit  # noqa: F401  (registers the learned initializer)
    from mi_svbrdf.initializers.learned.initializer import LearnedInitConfig
    dist = 2.0
    radius = 0.35 * dist * np.tan(np.radians(fov / 2))
    cam, img, hit, p, _, _ = _sphere(res=128, radius=radius, fov=fov, dist=dist, intensity=4.0)
    r = fi.initialize("learned", fi.InitInputs(img, cam, mask=hit), LearnedInitConfig(depth_scale="silhouette"))
    q = fi.depth_to_positions(r.depth, cam)
    err = np.linalg.norm(q - p, axis=-1)[hit].mean() / radius
    extent = np.ptp(q[hit][:, 2]) / np.ptp(p[hit][:, 2])
    assert err < LEARNED_SPHERE_MEAN_ERR and extent < LEARNED_SPHERE_EXTENT, \
        f"fov {fov}: position error {err:.3f} R, depth extent {extent:.2f} of the truth"
    assert r.info["depth_relief_scale"] > 0
    # auto: the network's own relief inside its training fovs, the silhouette's outside them
    auto = fi.initialize("learned", fi.InitInputs(img, cam, mask=hit))
    assert ("depth_relief_scale" in auto.info) == (fov == 10.0)
    with pytest.raises(ValueError, match="depth_scale"):
        LearnedInitConfig(depth_scale="sometimes")
