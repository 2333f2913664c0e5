"""Renderer benchmark (issue 2): ms per optimisation iteration (forward + backward + Adam step).

Scene: 256², fov 60°, camera at distance 2, a sphere filling ~45% of the frame, 25 lights on a
5×5 grid spanning a 2×2 square in the camera plane. Measured in one run:

  (i)   maps_ms         this renderer, per-pixel maps only
  (ii)  maps_lights_ms  this renderer, maps + light positions + intensity
  (iii) torch_ms        a plain-PyTorch deferred implementation of the same model and loss
  (iv)  mi_render_ms    mi.render once per light (svbrdf plugin, prb, 1 spp) + backward

plus the first-iteration (JIT) time of (ii) — in this process, and in a fresh one with an empty
Dr.Jit kernel cache — and the peak RSS. (i) and (ii) run the fitting loop's path:
``DeferredRenderer.loss_grad`` (one frozen kernel, lights unrolled) and the fused Adam.
``--json`` prints one JSON object; ``--write`` updates BENCHMARKS.md.

    .venv/bin/python benchmarks/bench_render.py [--json] [--write] [--iters N]
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
sys.path.insert(0, os.path.dirname(__file__))

import numpy as np

import common  # noqa: E402


def scene_setup(res=256):
    import trimesh
    from mi_svbrdf.render import Camera, SVBRDFMaps, load_geometry, trace_gbuffer
    cam = Camera(fov_deg=60, width=res, height=res)
    mesh = trimesh.creation.icosphere(subdivisions=5, radius=0.8)
    scene = load_geometry(mesh=mesh)
    gb = trace_gbuffer(scene, cam)
    rng = np.random.default_rng(0)
    kd = rng.uniform(0.05, 0.6, (res, res, 3))
    ks = rng.uniform(0.0, 0.3, (res, res, 3))
    a = rng.uniform(0.1, 0.6, (res, res))
    maps = SVBRDFMaps.from_images(gb, kd, ks, a)
    g = np.linspace(-1, 1, 5)
    lights = np.array([[x, y, 2.0] for y in g for x in g])
    return cam, mesh, scene, gb, maps, lights, (kd, ks, a)


def bench_ours(scene, gb, maps, lights, iters, with_lights):
    """The fitting loop's path: DeferredRenderer.loss_grad (fused, frozen) + the fused Adam."""
    import drjit as dr
    import mitsuba as mi
    from mi_svbrdf.fit.optim import Adam
    from mi_svbrdf.render import DeferredRenderer, SVBRDFMaps, as_points
    r = DeferredRenderer(scene, gb)
    target = r.make_target(np.clip(r.render_images(maps, lights, 8.0) * 1.1, 0, 1))
    L = as_points(lights)
    vis = r.visibility(L, per_light=True)
    params = dict(maps.items())
    if with_lights:
        params["lights"] = as_points(lights + 0.05)
        params["intensity"] = mi.Float(7.5)
    opt = Adam(params, lr=1e-3, beta1=0.5)
    I = dr.opaque(mi.Float, 8.0)
    times = []
    for _ in range(iters):
        t = time.perf_counter()
        m = SVBRDFMaps(opt["diffuse"], opt["specular"], opt["roughness"], opt["detail_normal"], opt["base_normal"])
        loss, g = r.loss_grad(m, opt["lights"] if with_lights else L, opt["intensity"] if with_lights else I,
                              target, vis, wrt=tuple(params))
        opt.step(grads=g)
        float(loss[0])                       # the loop reads the loss every iteration
        times.append(time.perf_counter() - t)
    return times


def bench_torch(gb, maps, lights, iters, threads=2):
    """A competent plain-PyTorch version: all lights vectorised, autograd, torch.optim.Adam."""
    import torch
    torch.set_num_threads(threads)
    T = lambda a: torch.tensor(np.asarray(a, np.float32).T.copy())
    pos = T(gb.positions)                       # (P, 3)
    kd = T(maps.diffuse).requires_grad_()
    ks = T(maps.specular).requires_grad_()
    a = torch.tensor(np.asarray(maps.roughness, np.float32)).requires_grad_()
    nd = T(maps.detail_normal).requires_grad_()
    nb = T(maps.base_normal).requires_grad_()
    L = torch.tensor(lights + 0.05, dtype=torch.float32).requires_grad_()
    I = torch.tensor([7.5]).requires_grad_()
    cam = torch.tensor([0.0, 0.0, 2.0])

    def render(kd, ks, a, nd, nb, L, I):
        z = nb / nb.norm(dim=-1, keepdim=True)
        e = torch.tensor([1.0, 0, 0]).expand_as(z)
        x = e - (e * z).sum(-1, keepdim=True) * z
        x = x / x.norm(dim=-1, keepdim=True).clamp_min(1e-8)
        y = torch.cross(z, x, dim=-1)
        n = nd[:, :1] * x + nd[:, 1:2] * y + nd[:, 2:3] * z
        v = cam - pos
        v = v / v.norm(dim=-1, keepdim=True)
        tl = L[:, None, :] - pos[None]                      # (N, P, 3)
        d2 = (tl * tl).sum(-1, keepdim=True)
        w = tl / d2.sqrt()
        h = w + v[None]
        h = h / h.norm(dim=-1, keepdim=True)
        nw = (n[None] * w).sum(-1, keepdim=True).clamp_min(0)
        nv = (n * v).sum(-1, keepdim=True).clamp_min(1e-7)[None]
        nh = (n[None] * h).sum(-1, keepdim=True)
        vh = (v[None] * h).sum(-1, keepdim=True)
        al = a.clamp(0.02, 1)[None, :, None]
        a2 = al * al
        D = a2 / (np.pi * (nh * nh * (a2 - 1) + 1) ** 2)
        g1 = lambda c: 2 / (c + torch.sqrt(a2 + (1 - a2) * c * c))
        F = ks[None] + (1 - ks[None]) * (1 - vh).clamp(0, 1) ** 5
        val = kd[None] * nw / np.pi + F * D * g1(nw) * g1(nv) * nw / 4
        return val * I / d2

    with torch.no_grad():
        target = render(kd, ks, a, nd, nb, torch.tensor(lights, dtype=torch.float32), torch.tensor([8.0])).clamp(0, 1)
    w = (target.max(-1).values < 0.99).float()
    logt = torch.log(target + 0.01)
    opt = torch.optim.Adam([kd, ks, a, nd, nb, L, I], lr=1e-3, betas=(0.5, 0.999))
    times = []
    for _ in range(iters):
        t = time.perf_counter()
        opt.zero_grad(set_to_none=True)
        val = render(kd, ks, a, nd, nb, L, I)
        loss = ((torch.log(val + 0.01) - logt).abs().sum(-1) * w).sum() / (3 * w.sum())
        loss.backward()
        opt.step()
        times.append(time.perf_counter() - t)
    return times


def bench_mi_render(cam, mesh, gb, maps, lights, iters):
    """One iteration = 25 × mi.render (prb, 1 spp) of the plugin + log-L1 loss + backward + Adam."""
    import drjit as dr
    import mitsuba as mi
    from mi_svbrdf.bsdfs import svbrdf_from_maps
    from mi_svbrdf.render.geometry import mesh_arrays, mitsuba_mesh
    img = maps.to_images(gb)
    b = svbrdf_from_maps(cam, img)
    v, f = mesh_arrays(mesh)
    scenes = [mi.load_dict({"type": "scene", "integrator": {"type": "prb", "max_depth": 2},
                            "sensor": cam.to_sensor_dict(spp=1), "obj": mitsuba_mesh(v, f, "obj", b),
                            "light": {"type": "point", "position": l.tolist(),
                                      "intensity": {"type": "uniform", "value": 8.0}}}) for l in lights]
    with dr.suspend_grad():
        targets = [dr.log(dr.clip(mi.render(s, spp=1), 0, 1) * 1.1 + 0.01) for s in scenes]
    params = mi.traverse(scenes[0])
    keys = [k for k in params.keys() if k.endswith(("diffuse", "specular", "roughness"))]
    opt = mi.ad.Adam(lr=1e-3, beta_1=0.5)
    for k in keys:
        opt[k] = params[k]
    params.update(opt)
    times = []
    for _ in range(iters):
        t = time.perf_counter()
        loss = 0.0
        for s, tg in zip(scenes, targets):
            img = mi.render(s, params, spp=1)
            loss = loss + dr.mean(dr.abs(dr.log(img + 0.01) - tg), axis=None)
        dr.backward(loss)
        opt.step()
        params.update(opt)
        dr.sync_thread()
        times.append(time.perf_counter() - t)
    return times


def first_iteration_cold(threads: int) -> float:
    """First iteration of (ii) in a fresh process with an empty Dr.Jit kernel cache (a new HOME),
    i.e. including every LLVM compilation."""
    import subprocess
    import tempfile
    with tempfile.TemporaryDirectory() as home:
        env = dict(os.environ, HOME=home)
        out = subprocess.run([sys.executable, __file__, "--first-only", "--threads", str(threads)],
                             env=env, capture_output=True, text=True, check=True).stdout
    return float(json.loads(out.strip().splitlines()[-1])["first_iter_s"])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--write", action="store_true", help="update BENCHMARKS.md")
    ap.add_argument("--iters", type=int, default=30)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--first-only", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    common.setup(a.threads, torch_threads=False)       # (iii) sets torch's threads itself
    cam, mesh, scene, gb, maps, lights, _ = scene_setup()
    if a.first_only:
        print(json.dumps({"first_iter_s": bench_ours(scene, gb, maps, lights, 1, True)[0]}))
        return None
    med = lambda t: float(np.median(t[3:])) * 1000
    t_maps = bench_ours(scene, gb, maps, lights, a.iters, False)
    t_ml = bench_ours(scene, gb, maps, lights, a.iters, True)
    first = t_ml[0]
    rss_ours = common.peak_rss_mb()          # before the torch and mi.render comparisons run
    t_torch = bench_torch(gb, maps, lights, max(8, a.iters // 3), a.threads)
    t_mi = bench_mi_render(cam, mesh, gb, maps, lights, 4)
    res = {"maps_ms": med(t_maps), "maps_lights_ms": med(t_ml), "torch_ms": med(t_torch),
           "mi_render_ms": float(np.median(t_mi[1:])) * 1000, "first_iter_s": first,
           "peak_rss_mb": rss_ours, "peak_rss_all_mb": common.peak_rss_mb(), "object_fraction": gb.count / (256 * 256),
           "lights": len(lights), "pixels": gb.count, "machine": common.machine(),
           "load_average": common.load_average(), "date": common.today(), "threads": a.threads}
    res["first_iter_cold_s"] = first_iteration_cold(a.threads)
    res["torch_over_ours"] = res["torch_ms"] / res["maps_lights_ms"]
    res["mi_render_over_ours"] = res["mi_render_ms"] / res["maps_lights_ms"]
    if a.json:
        print(json.dumps(res))
    else:
        for k, v in res.items():
            print(f"{k:22s} {v:.3f}" if isinstance(v, float) else f"{k:22s} {v}")
    if a.write:
        body = f"""Command: `.venv/bin/python benchmarks/bench_render.py --write` — {res['date']}, {res['machine']},
`llvm_ad_rgb`, {a.threads} threads, load average at the end {res['load_average']}.
256², fov 60°, sphere covering {res['object_fraction']:.0%} of the frame ({res['pixels']} pixels), 25 lights.
Median ms per iteration (forward + backward + Adam step). (i) and (ii) run the fitting loop's path,
`DeferredRenderer.loss_grad`: the lights unrolled 5 per kernel, one logarithm per light and pixel,
the step recorded once with `dr.freeze`, then the frozen fused Adam. The earlier form (one gather
kernel over N·P lanes, reverse mode through scatter-adds) measured 49.7 / 67.7 ms on 2026-12-13.

| measure | value | target |
|---|---|---|
| (i) this renderer, maps only | {res['maps_ms']:.1f} ms | ≤ 12 ms |
| (ii) this renderer, maps + lights + intensity | {res['maps_lights_ms']:.1f} ms | ≤ 25 ms |
| (iii) plain PyTorch, same model and loss | {res['torch_ms']:.1f} ms | (iii)/(ii) ≥ 4: {res['torch_over_ours']:.1f} |
| (iv) mi.render per light (prb, 1 spp) | {res['mi_render_ms']:.0f} ms | \
(iv)/(ii) ≥ 15: {res['mi_render_over_ours']:.1f} |
| first iteration of (ii) (JIT), kernel cache warm | {res['first_iter_s']:.2f} s | ≤ 2 s |
| first iteration of (ii), empty kernel cache (fresh process) | {res['first_iter_cold_s']:.2f} s | ≤ 2 s |
| peak RSS after (i) + (ii) | {res['peak_rss_mb']:.0f} MB | ≤ 400 MB |
| peak RSS of the whole script (with torch and mi.render) | {res['peak_rss_all_mb']:.0f} MB | |
"""
        common.update_benchmarks_md("Deferred renderer (`benchmarks/bench_render.py`)", body)
    return res


if __name__ == "__main__":
    main()
