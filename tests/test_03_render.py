"""The G-buffer and the deferred multi-light renderer: against mi.render, AD against central
differences, the loss, a smoke recovery, and bad input."""
import cv2
import numpy as np
import pytest
import trimesh

import drjit as dr
import mitsuba as mi

from mi_svbrdf.bsdfs import svbrdf_from_maps
from mi_svbrdf.fit.optim import Adam
from mi_svbrdf.imaging import SaturationRule
from mi_svbrdf.render import (Camera, DeferredRenderer, GeometryError, MapError, SVBRDFMaps,
                              as_points, load_geometry, trace_gbuffer)
from mi_svbrdf.render.geometry import mesh_arrays, mitsuba_mesh
from mi_svbrdf.model import numpy_ref as ref

#: mean relative difference of the deferred renderer against mi.render (direct, point emitters)
MAX_REL_VS_MI_RENDER = 0.01
#: relative tolerance of reverse-mode AD against central differences (float32)
AD_RTOL = 2e-2
#: smoke recovery: diffuse RMSE after per-pixel optimisation with known lights
SMOKE_DIFFUSE_RMSE = 0.02


def sphere_scene(radius=0.8, subdiv=5):
    mesh = trimesh.creation.icosphere(subdivisions=subdiv, radius=radius)
    return mesh, load_geometry(mesh=mesh)


def random_maps(rng, H, W, rough=(0.15, 0.6), tilt=0.3):
    kd = rng.uniform(0.05, 0.7, (H, W, 3))
    ks = rng.uniform(0.0, 0.3, (H, W, 3))
    a = rng.uniform(*rough, (H, W))
    nd = ref.normalize(np.concatenate([rng.normal(0, tilt, (H, W, 2)), np.ones((H, W, 1))], -1))
    return kd, ks, a, nd


def grid_lights(n=5, z=2.0, half=1.0):
    g = np.linspace(-half, half, n)
    return np.array([[x, y, z] for y in g for x in g])


def test01_gbuffer_hits_project_to_pixel_centres():
    cam = Camera(fov_deg=60, width=40, height=30)
    _, scene = sphere_scene()
    gb = trace_gbuffer(scene, cam)
    uv = cam.project_np(gb.positions_np()) * [cam.width, cam.height]
    rows, cols = np.divmod(gb.index, cam.width)
    np.testing.assert_allclose(uv, np.stack([cols + 0.5, rows + 0.5], 1), atol=2e-3)
    n = gb.normals_np()
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1, atol=1e-5)
    assert (np.sum(n * (np.asarray(cam.origin) - gb.positions_np()), 1) > 0).all()
    # sphere of radius 0.8 at distance 2: depth of the centre pixel ~ 1.2
    d = gb.depth_np()
    assert abs(d[15, 20] - 1.2) < 0.02 and d[0, 0] == 0


def test02_matches_mi_render_direct_with_point_emitters(rng):
    cam = Camera(width=128, height=128)
    mesh, scene = sphere_scene()
    gb = trace_gbuffer(scene, cam)
    kd, ks, a, nd = random_maps(rng, 128, 128, rough=(0.25, 0.6), tilt=0.2)
    # an occluder so that shadows are exercised: a small box between light 0 and the sphere,
    # outside the camera's view (so no depth edges inside the mask)
    box = trimesh.creation.box(extents=[0.08, 0.08, 0.08])
    box.apply_translation([0.765, 0.765, 1.7])
    both = trimesh.util.concatenate([mesh, box])
    scene2 = load_geometry(mesh=both)
    gb2 = trace_gbuffer(scene2, cam)
    maps2 = SVBRDFMaps.from_images(gb2, kd, ks, a, nd)
    lights = np.array([[0.9, 0.9, 2.0], [-1.0, 0.3, 2.0]])
    r = DeferredRenderer(scene2, gb2)
    ours = r.render_images(maps2, lights, 6.0, shadows=True)
    img = maps2.to_images(gb2)
    b = svbrdf_from_maps(cam, img)
    v, f = mesh_arrays(both)
    assert (gb2.mask == gb.mask).all(), "the occluder must stay out of view"
    inner = cv2.erode(gb2.mask.astype(np.uint8), np.ones((3, 3), np.uint8), borderValue=0).astype(bool)
    shadowed_any = False
    for i, l in enumerate(lights):
        s = mi.load_dict({"type": "scene", "integrator": {"type": "direct"},
                          "sensor": cam.to_sensor_dict(spp=512), "obj": mitsuba_mesh(v, f, "obj", b),
                          "light": {"type": "point", "position": l.tolist(),
                                    "intensity": {"type": "uniform", "value": 6.0}}})
        theirs = mi.render(s, seed=i).numpy()
        # pixels on a shadow boundary are partly lit within their footprint (mi.render averages
        # the footprint, the G-buffer samples its centre): compare away from those edges
        vis = gb2.scatter(np.asarray(r.visibility(as_points(lights[i:i + 1])))).astype(np.uint8)
        k = np.ones((3, 3), np.uint8)
        edge = cv2.dilate(vis, k) != cv2.erode(vis, k)
        keep = inner & ~edge
        assert keep.sum() > 0.8 * inner.sum() or i == 0
        rel = np.abs(ours[i] - theirs)[keep].sum() / theirs[keep].sum()
        assert rel <= MAX_REL_VS_MI_RENDER, f"light {i}: mean relative difference {rel:.4f}"
        unshadowed = DeferredRenderer(scene2, gb2).render_images(maps2, lights[i:i + 1], 6.0, shadows=False)[0]
        shadowed_any |= bool(((unshadowed - ours[i]).max(-1) > 0.05)[inner].sum() > 20)
    assert shadowed_any, "the occluder should cast a visible shadow"


def _ad_setup(rng, H=24, W=24):
    cam = Camera(width=W, height=H)
    _, scene = sphere_scene(subdiv=4)
    gb = trace_gbuffer(scene, cam)
    kd, ks, a, nd = random_maps(rng, H, W)
    nb = gb.scatter(ref.normalize(gb.normals_np() + rng.normal(0, 0.1, (gb.count, 3))))
    maps = SVBRDFMaps.from_images(gb, kd, ks, a, nd, nb)
    lights = np.array([[0.6, 0.4, 2.0], [-0.5, -0.8, 1.8], [0.1, 1.0, 2.2]])
    w = mi.Color3f(rng.uniform(0.5, 1.5, (3, 3 * gb.count)).astype(np.float32))
    return gb, scene, maps, lights, w


def _objective(r, maps, lights, intensity, w):
    """A smooth scalar of the rendered lanes: Σ w · value over lanes and channels."""
    t = r.shade(maps, lights, intensity) * w
    return dr.sum(t[0] + t[1] + t[2])


def _objective64(r, maps, lights, intensity, w):
    """The same objective, summed in float64 on the host (for finite differences)."""
    v = np.asarray(r.shade(maps, lights, intensity), dtype=np.float64)
    return float(np.sum(v * np.asarray(w, dtype=np.float64)))


@pytest.mark.parametrize("name,channel,step", [("diffuse", 1, 1e-2), ("specular", 0, 1e-2),
                                               ("roughness", None, 2e-3), ("detail_normal", 0, 2e-3),
                                               ("base_normal", 1, 2e-3)])
def test03_ad_matches_central_differences_for_a_texel(rng, name, channel, step):
    gb, scene, maps, lights, w = _ad_setup(rng)
    r = DeferredRenderer(scene, gb)
    L = as_points(lights)
    texel = gb.count // 2 + 3
    base = dict(maps.items())
    x = base[name]
    dr.enable_grad(x)
    dr.backward(_objective(r, SVBRDFMaps(**base), L, 4.0, w))
    g = dr.grad(x)
    ad = float((g[channel] if channel is not None else g)[texel])

    def eval_with(delta):
        arr = np.array(dr.detach(x))
        if channel is None:
            arr[texel] += delta
        else:
            arr[channel, texel] += delta
        m = dict(base)
        m[name] = type(x)(arr)
        return _objective64(r, SVBRDFMaps(**m), L, 4.0, w)
    fd = (eval_with(step) - eval_with(-step)) / (2 * step)
    assert abs(fd) > 1e-4, "degenerate configuration: derivative too small to test"
    assert abs(ad - fd) <= AD_RTOL * abs(fd), f"{name}: AD {ad:.6g} vs FD {fd:.6g}"


def test04_ad_matches_central_differences_for_lights_and_intensity(rng):
    gb, scene, maps, lights, w = _ad_setup(rng)
    r = DeferredRenderer(scene, gb)
    L = as_points(lights)
    I = mi.Float(4.0)
    dr.enable_grad(L, I)
    dr.backward(_objective(r, maps, L, I, w))
    gL, gI = np.asarray(dr.grad(L)), float(dr.grad(I)[0])
    h = 1e-2
    for li, c in ((0, 0), (1, 2), (2, 1)):
        def at(d):
            arr = lights.copy()
            arr[li, c] += d
            return _objective64(r, maps, as_points(arr), 4.0, w)
        fd = (at(h) - at(-h)) / (2 * h)
        assert abs(fd) > 1e-3
        assert abs(gL[c, li] - fd) <= AD_RTOL * abs(fd), f"light {li}.{c}: AD {gL[c, li]} vs FD {fd}"
    hI = 1e-2
    fdI = (_objective64(r, maps, L, 4.0 + hI, w) - _objective64(r, maps, L, 4.0 - hI, w)) / (2 * hI)
    assert abs(gI - fdI) <= AD_RTOL * abs(fdI)


def test05_loss_is_log_l1_and_censors_or_skips_saturated_pixels(rng):
    cam = Camera(width=16, height=16)
    _, scene = sphere_scene(subdiv=3)
    gb = trace_gbuffer(scene, cam)
    r = DeferredRenderer(scene, gb)
    target = rng.uniform(0.0, 0.9, (2, 16, 16, 3)).astype(np.float32)
    target[0, 8, 8] = [0.995, 0.2, 0.2]           # saturated in one channel
    target[1, 8, 8] = [1.0, 1.0, 1.0]             # saturated in all three
    pred = rng.uniform(0.0, 1.0, (2, 16, 16, 3)).astype(np.float32)
    pred[0, 8, 8, 0] = 0.5                        # below its threshold: penalised
    pred[1, 8, 8] = [1.5, 0.2, 0.995]             # above, below, above
    flat = lambda im: mi.Color3f(np.ascontiguousarray(im.reshape(2, -1, 3)[:, gb.index].reshape(-1, 3).T))
    log_l1 = np.abs(np.log(pred + 0.01) - np.log(target + 0.01))
    # drop: lanes with a saturated channel leave the loss
    got = float(r.loss(flat(pred), r.make_target(target, SaturationRule(mode="drop")))[0])
    obj = np.broadcast_to(gb.mask, (2, 16, 16)) & (target.max(-1) < 0.99)
    exp = log_l1[obj].mean()
    assert abs(got - exp) < 1e-5 * exp
    assert gb.mask[8, 8] and not obj[0, 8, 8]
    # censor (default): every lane stays; a saturated channel counts max(0, log(t+ε) − log(x+ε))
    t = r.make_target(target)
    assert t.saturated_fraction == pytest.approx(2 / (2 * gb.count))
    got = float(r.loss(flat(pred), t)[0])
    terms = log_l1.copy()
    thr = np.float32(0.99)
    sat = target >= thr
    terms[sat] = np.maximum(0.0, np.log(thr + 0.01) - np.log(pred[sat] + 0.01))
    assert terms[1, 8, 8, 0] == 0 and terms[1, 8, 8, 2] == 0 and terms[1, 8, 8, 1] > 0
    assert terms[0, 8, 8, 0] > 0
    allobj = np.broadcast_to(gb.mask, (2, 16, 16))
    exp = terms[allobj].mean()
    assert abs(got - exp) < 1e-5 * exp
    with pytest.raises(ValueError, match="mode"):
        SaturationRule(mode="keep")
    with pytest.raises(TypeError, match="SaturationRule"):
        r.make_target(target, 0.99)


def test06_smoke_recovery_with_known_lights(rng):
    H = W = 64
    cam = Camera(width=W, height=H)
    _, scene = sphere_scene(subdiv=4)
    gb = trace_gbuffer(scene, cam)
    kd, ks, a, _ = random_maps(rng, H, W, rough=(0.3, 0.5))
    ks[:] = 0.1
    gt = SVBRDFMaps.from_images(gb, kd, ks, a)
    lights = grid_lights()
    r = DeferredRenderer(scene, gb)
    imgs = np.clip(r.render_images(gt, lights, 5.0), 0, 1)
    target = r.make_target(imgs)
    vis = r.visibility(as_points(lights), per_light=True)
    init = SVBRDFMaps.constant(gb, diffuse=(0.3, 0.3, 0.3), specular=(0.1, 0.1, 0.1), roughness=0.4)
    clamp01 = lambda x: dr.clip(x, 0.0, 1.0)
    opt = Adam({"diffuse": init.diffuse}, lr=2e-2, beta1=0.9, project={"diffuse": clamp01})
    L = as_points(lights)
    for _ in range(150):     # the optimisation loop's path: fused loss_grad + Adam
        m = SVBRDFMaps(opt["diffuse"], init.specular, init.roughness, init.detail_normal, init.base_normal)
        _, g = r.loss_grad(m, L, 5.0, target, vis, wrt=("diffuse",))
        opt.step(grads=g)
    est = np.asarray(opt["diffuse"]).T
    true = np.asarray(gt.diffuse).T
    rmse = float(np.sqrt(np.mean((est - true) ** 2)))
    assert rmse <= SMOKE_DIFFUSE_RMSE, f"diffuse RMSE {rmse:.4f}"


def test07_depth_map_geometry_reproduces_a_plane():
    cam = Camera(width=32, height=32)
    depth = np.full((32, 32), 1.5, np.float32)
    scene = load_geometry(depth=depth, camera=cam)
    gb = trace_gbuffer(scene, cam)
    assert gb.mask.all(), f"{(~gb.mask).sum()} pixel-centre rays missed the triangulated depth map"
    np.testing.assert_allclose(gb.depth_np(), 1.5, atol=1e-4)
    np.testing.assert_allclose(gb.normals_np(), np.tile([0, 0, 1.0], (gb.count, 1)), atol=1e-4)
    # a masked depth map covers exactly the mask
    mask = np.zeros((32, 32), bool)
    mask[5:20, 8:30] = True
    gb2 = trace_gbuffer(load_geometry(depth=depth, camera=cam, mask=mask), cam)
    assert (gb2.mask == mask).all()


def test08_bad_input_gets_named_errors(tmp_path, rng):
    with pytest.raises(GeometryError, match="missing.ply"):
        load_geometry(mesh=tmp_path / "missing.ply")
    bad = tmp_path / "bad.obj"
    bad.write_text("this is not a mesh\n")
    with pytest.raises(GeometryError, match="bad.obj"):
        load_geometry(mesh=bad)
    _, scene = sphere_scene(subdiv=2)
    with pytest.raises(ValueError, match="sees no geometry"):
        trace_gbuffer(scene, Camera(width=8, height=8, origin=(0, 0, 2), target=(0, 0, 5)))
    cam = Camera(width=16, height=16)
    gb = trace_gbuffer(scene, cam)
    kd, ks, a, nd = random_maps(rng, 16, 16)
    with pytest.raises(MapError, match="specular"):
        SVBRDFMaps.from_images(gb, kd, ks[:8], a)
    kd[3, 3, 0] = np.nan
    with pytest.raises(MapError, match="diffuse.*NaN"):
        SVBRDFMaps.from_images(gb, kd, ks, a)
    with pytest.raises(MapError, match="roughness.*below"):
        SVBRDFMaps.from_images(gb, np.abs(np.nan_to_num(kd)), ks, -a)
    with pytest.raises(GeometryError, match="depth.*camera"):
        load_geometry(depth=np.ones((8, 9)), camera=cam)


#: relative agreement of the fused, frozen loss_grad with reverse-mode AD of shade + loss
FUSED_RTOL = 1e-4


@pytest.mark.parametrize("saturated", ["censor", "drop"])
def test09_fused_loss_grad_matches_reverse_mode_of_shade_and_loss(rng, saturated):
    gb, scene, maps, lights, _ = _ad_setup(rng, H=32, W=32)
    r = DeferredRenderer(scene, gb)
    kd, ks, a, nd = random_maps(rng, 32, 32)
    gt = SVBRDFMaps.from_images(gb, kd, ks, a, nd)
    imgs = r.render_images(gt, lights, 5.0)
    imgs[0, 16, 16] = 1.0                     # a saturated pixel: censored (or dropped) in both paths
    imgs[1, 10:14, 10:14, 0] = 1.0            # saturated in one channel only
    target = r.make_target(np.clip(imgs, 0, 1), SaturationRule(mode=saturated))
    assert (target.censored is not None) == (saturated == "censor")
    L, I = as_points(lights + 0.03), mi.Float(4.5)
    params = dict(maps.items(), lights=L, intensity=I)
    dr.enable_grad(*params.values())
    m = SVBRDFMaps(*[params[k] for k in ("diffuse", "specular", "roughness", "detail_normal", "base_normal")])
    ref_loss = r.loss(r.shade(m, L, I, r.visibility(L)), target)
    dr.backward(ref_loss)
    vis = r.visibility(L, per_light=True)
    for _ in range(3):                        # the recording, then replays of it
        loss, g = r.loss_grad(m, L, I, target, vis, wrt=tuple(params))
    assert abs(float(loss[0]) - float(ref_loss[0])) <= FUSED_RTOL * float(ref_loss[0])
    for k, x in params.items():
        want, got = np.asarray(dr.grad(x)), np.asarray(g[k])
        assert np.abs(want).max() > 0, k
        assert np.abs(got - want).max() <= FUSED_RTOL * np.abs(want).max(), k
    # a subset of parameters, and a replay that sees new values
    loss2, g2 = r.loss_grad(m, L, 2.0 * I[0], target, vis, wrt=("diffuse",))
    assert set(g2) == {"diffuse"} and float(loss2[0]) != float(loss[0])
    with pytest.raises(ValueError, match="wrt.*albedo"):
        r.loss_grad(m, L, I, target, vis, wrt=("albedo",))
    with pytest.raises(ValueError, match="target"):
        r.loss_grad(m, as_points(lights[:2]), I, target, vis[:2])
