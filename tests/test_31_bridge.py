"""The torch ↔ Dr.Jit bridge and the latent stage (issue 4, items 6-7)."""
import numpy as np
import pytest
import torch
import trimesh


from mi_svbrdf.fit.latent import LatentConfig, latent_stage
from mi_svbrdf.fit.problem import build_problem
from mi_svbrdf.prior.autoencoder import SVBRDFAutoencoder, load_prior, maps_to_tensor
from mi_svbrdf.prior.bridge import VisibilityHolder, make_render_loss
from mi_svbrdf.render import Camera, DeferredRenderer, SVBRDFMaps, load_geometry, trace_gbuffer
from mi_svbrdf.synth.materials import generate_material

#: relative agreement of the bridged gradient with central differences (float32 renderer)
FD_RTOL = 5e-2
#: a seed the prior never trained on
HELD_OUT_SEED = 987_654_321


def grid_lights(n=5):
    g = np.linspace(-1, 1, n)
    return np.array([[x, y, 2.0] for y in g for x in g])


def sphere_setup(res):
    cam = Camera(width=res, height=res)
    scene = load_geometry(mesh=trimesh.creation.icosphere(subdivisions=4, radius=0.8))
    return cam, scene, trace_gbuffer(scene, cam)


def render_material(scene, gb, mat, lights, intensity=5.0):
    maps = SVBRDFMaps.from_images(gb, mat.diffuse, mat.specular, mat.roughness, mat.detail_normal)
    return np.clip(DeferredRenderer(scene, gb).render_images(maps, lights, intensity), 0, 1)


def test01_gradient_of_rendered_loss_wrt_a_latent_entry_matches_fd():
    torch.manual_seed(0)
    model = SVBRDFAutoencoder().eval()
    for p in model.parameters():
        p.requires_grad_(False)
    cam, scene, gb = sphere_setup(32)
    mat = generate_material(HELD_OUT_SEED, res=32)
    lights = grid_lights(3)
    imgs = render_material(scene, gb, mat, lights)
    r = DeferredRenderer(scene, gb)
    f = make_render_loss(r, r.make_target(imgs), VisibilityHolder(r.visibility(lights)))
    x = maps_to_tensor(mat.diffuse, mat.specular, mat.roughness, mat.detail_normal)
    z = (model.encode(x) + 0.3 * torch.randn(1, model.config.latent_channels, 4, 4)).detach().requires_grad_()
    idx = torch.from_numpy(gb.index)
    nb = torch.tensor(gb.normals_np().T.copy(), requires_grad=True)
    L = torch.tensor(lights, dtype=torch.float32, requires_grad=True)
    I = torch.tensor([5.0], requires_grad=True)

    def loss():
        m = model.decode(z).permute(0, 2, 3, 1).reshape(-1, 10).index_select(0, idx)
        return f(m, torch.nn.functional.normalize(nb, dim=0).contiguous(), L, I)
    loss().backward()
    # gradients reach every input
    for t in (z, nb, L, I):
        assert t.grad is not None and torch.isfinite(t.grad).all() and t.grad.abs().sum() > 0
    g = z.grad.abs()[0]
    c, i, j = np.unravel_index(int(torch.argmax(g)), g.shape)
    ad = float(z.grad[0, c, i, j])
    h = 2e-2
    with torch.no_grad():
        z[0, c, i, j] += h
        lp = float(loss()[0])
        z[0, c, i, j] -= 2 * h
        lm = float(loss()[0])
        z[0, c, i, j] += h
    fd = (lp - lm) / (2 * h)
    assert abs(fd) > 1e-4
    assert abs(ad - fd) <= FD_RTOL * abs(fd), f"AD {ad:.5g} vs FD {fd:.5g}"


@pytest.mark.slow
def test02_latent_only_fit_beats_the_best_constant_material():
    model = load_prior()
    cam, scene, gb = sphere_setup(64)
    mat = generate_material(HELD_OUT_SEED + 1, res=64)
    lights = grid_lights()
    imgs = render_material(scene, gb, mat, lights)
    problem = build_problem(scene, cam, imgs, 5.0, intensity_known=True)
    m = gb.mask
    const = {"diffuse": np.broadcast_to(np.float32([0.5, 0.5, 0.5]), (64, 64, 3)),
             "specular": np.broadcast_to(np.float32([0.1, 0.1, 0.1]), (64, 64, 3)),
             "roughness": np.full((64, 64), 0.4, np.float32),
             "detail_normal": np.broadcast_to(np.float32([0, 0, 1]), (64, 64, 3)),
             "base_normal": gb.scatter(gb.normals_np())}
    r = latent_stage(problem, model, const, lights, LatentConfig(iterations=500, lr=1e-2, optimize_lights=False),
                     progress=False)
    maps, rec = r.maps, r.record
    est = maps.to_images(gb)
    gt = {"diffuse": mat.diffuse, "specular": mat.specular, "roughness": np.repeat(mat.roughness[..., None], 3, -1)}

    def err(e):
        return np.mean([np.sqrt(np.mean((e[k][m] - gt[k][m]) ** 2)) for k in gt])
    best_const = {k: np.broadcast_to(gt[k][m].mean(0), gt[k].shape) for k in gt}
    assert rec.losses[-1] < rec.losses[0]
    assert err(est) < err(best_const), f"latent fit {err(est):.4f} vs best constant {err(best_const):.4f}"


def test03_shipped_weights_load_without_network(monkeypatch):
    import socket

    def no_net(*a, **k):
        raise OSError("network disabled in this test")
    monkeypatch.setattr(socket, "create_connection", no_net)
    monkeypatch.setattr(socket.socket, "connect", no_net)
    model = load_prior()
    z = torch.zeros(1, model.config.latent_channels, 2, 2)
    out = model.decode(z)
    assert out.shape == (1, 10, 16, 16) and torch.isfinite(out).all()


#: max abs difference between object pixels decoded from a crop of z and from the whole z
CROP_ATOL = 1e-5


def test04_cropped_latent_decodes_object_pixels_exactly():
    from mi_svbrdf.fit.latent import latent_crop
    model = load_prior()
    torch.manual_seed(1)
    z = 3.0 * torch.randn(1, model.config.latent_channels, 32, 32)
    mask = np.zeros((256, 256), bool)
    mask[90:170, 60:150] = True
    r0, r1, c0, c1 = latent_crop(model, mask, z.shape[2:])
    assert (r1 - r0) * (c1 - c0) < 0.5 * 32 * 32, "the crop should be much smaller than z"
    with torch.no_grad():
        full = model.decode(z)[0]
        part = model.decode(z[:, :, r0:r1, c0:c1])[0]
    rows, cols = np.nonzero(mask)
    a = full[:, rows, cols]
    b = part[:, rows - 8 * r0, cols - 8 * c0]
    assert float((a - b).abs().max()) <= CROP_ATOL
    # the margin is needed: without it the object pixels near the crop's border change
    t0 = 90 // 8
    with torch.no_grad():
        tight = model.decode(z[:, :, t0:r1, c0:c1])[0]
    d = tight[:, rows - 8 * t0, cols - 8 * c0] - full[:, rows, cols]
    assert float(d.abs().max()) > 100 * CROP_ATOL
    assert latent_crop(model, mask, z.shape[2:], crop=False) == (0, 32, 0, 32)


#: relative agreement of the light and intensity gradients with ``loss_grad`` called directly:
#: they are reductions over pixels that Dr.Jit splits between threads, so they vary in the last
#: bits from call to call (measured over 8 calls of loss_grad: 0 at 32², this test's size, up to
#: 1.7e-6 relative at 256²); everything else must be bit-identical
REDUCTION_RTOL = 1e-6


def test05_bridge_returns_exactly_what_loss_grad_returns(rng):
    import mitsuba as mi
    from mi_svbrdf.prior.bridge import ROWS
    cam, scene, gb = sphere_setup(32)
    mat = generate_material(HELD_OUT_SEED + 2, res=32)
    lights = grid_lights(3)                   # 9 lights: the last kernel chunk is padded
    r = DeferredRenderer(scene, gb)
    target = r.make_target(render_material(scene, gb, mat, lights))
    P = r.P
    maps = np.concatenate([rng.normal(0, 0.2, (P, 2)), rng.uniform(0.8, 1, (P, 1)), rng.uniform(0.05, 0.8, (P, 3)),
                           rng.uniform(0.05, 0.7, (P, 1)), rng.uniform(0.0, 0.4, (P, 3))], 1).astype(np.float32)
    maps[:, :3] /= np.linalg.norm(maps[:, :3], axis=1, keepdims=True)
    nb = np.ascontiguousarray(gb.normals_np().T, dtype=np.float32)
    Ln = (lights + rng.normal(0, 0.05, lights.shape)).astype(np.float32)
    vis_lanes = r.visibility(Ln)

    def direct(vis):
        """loss_grad on inputs converted the plain way, gradients put back to the torch layouts."""
        c = lambda rows: np.ascontiguousarray(maps.T[rows])
        m = SVBRDFMaps(diffuse=mi.Color3f(c(slice(3, 6))), specular=mi.Color3f(c(slice(7, 10))),
                       roughness=mi.Float(c(6)), detail_normal=mi.Vector3f(c(slice(0, 3))),
                       base_normal=mi.Vector3f(nb))
        wrt = tuple(ROWS) + ("base_normal", "lights", "intensity")
        loss, g = r.loss_grad(m, mi.Point3f(np.ascontiguousarray(Ln.T)), mi.Float(np.float32([5.0])), target,
                              vis, wrt=wrt)
        gm = np.concatenate([np.asarray(g[k], np.float32).reshape(-1, P).T for k in ROWS], 1)
        return (float(loss[0]), gm, np.asarray(g["base_normal"], np.float32), np.asarray(g["lights"], np.float32).T,
                float(np.asarray(g["intensity"])[0]))

    def bridged(f, scale=1.0):
        t = [torch.tensor(maps, requires_grad=True), torch.tensor(nb, requires_grad=True),
             torch.tensor(Ln, requires_grad=True), torch.tensor([5.0], requires_grad=True)]
        loss = f(*t)
        (scale * loss).backward()
        return (float(loss.detach()[0]),) + tuple(x.grad.numpy() for x in t[:3]) + (float(t[3].grad[0]),)

    def check(got, want, scale=1.0):
        assert got[0] == want[0]                                   # the loss, bit for bit
        np.testing.assert_array_equal(got[1], want[1] * np.float32(scale))      # maps
        np.testing.assert_array_equal(got[2], want[2] * np.float32(scale))      # base normal
        np.testing.assert_allclose(got[3], want[3] * scale, rtol=0, atol=REDUCTION_RTOL * np.abs(want[3]).max())
        assert abs(got[4] - want[4] * scale) <= REDUCTION_RTOL * abs(want[4])

    per_light = r.split_lanes(vis_lanes, len(Ln))
    want = direct(per_light)
    assert np.abs(want[1]).max() > 0 and np.abs(want[3]).max() > 0 and want[4] != 0
    holder = VisibilityHolder(per_light)
    f = make_render_loss(r, target, holder)
    check(bridged(f), want)
    check(bridged(f, 2.5), want, 2.5)                              # the incoming gradient scales
    # a width-N·P visibility gives the same, and the bridge follows it when it changes (also in place)
    holder.vis = vis_lanes
    check(bridged(f), want)
    holder.vis = mi.Float(vis_lanes)
    holder.vis *= 0.0
    dark = direct(r.split_lanes(holder.vis, len(Ln)))
    assert dark[0] != want[0]
    check(bridged(f), dark)
    holder.vis = None
    check(bridged(f), direct(None))
    # only the maps asked for: only the maps get a gradient
    m = torch.tensor(maps, requires_grad=True)
    f(m, torch.tensor(nb), torch.tensor(Ln), torch.tensor([5.0])).backward()
    np.testing.assert_array_equal(m.grad.numpy(), direct(None)[1])
