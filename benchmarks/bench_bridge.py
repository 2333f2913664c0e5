"""Bridge benchmark (issue 14): where a latent iteration's loss time goes, at 256², 25 lights.

The latent loop of ``bench_latent`` (decode z → bridge → fused render + loss → backward → Adam),
timed per phase: ``decode_ms`` (decoder forward and the pixel gather), ``loss_ms`` (the bridge's
forward: maps into Dr.Jit, ``DeferredRenderer.loss_grad``, gradients back to torch),
``backward_ms`` (torch's backward, the decoder's included), ``step_ms`` (Adam). Iterations
alternate between variants, so each sees the same machine load:

  bridge    ``mi_svbrdf.prior.bridge.make_render_loss`` as checked out
  baseline  the same file at ``--baseline REV`` (optional), loaded from git
  direct    only ``loss_grad`` + reading the loss, on inputs converted before the clock starts:
            the renderer's own share of ``loss_ms`` in the same conditions (after a decode)

``bridge_overhead_ms`` = ``loss_ms`` − ``direct kernel_ms``. ``convert_ms`` / ``assemble_ms``
time the bridge's two transfers alone (maps → Dr.Jit, map gradients → numpy). With
``--baseline``, ``identical`` says whether both bridges gave bit-identical losses and gradients
of z and n_b on the same inputs; the light gradient, a reduction that Dr.Jit splits between
threads and that varies in its last bits between calls, is compared relative to the baseline's
own call-to-call difference. ``--json`` prints one object.

    .venv/bin/python benchmarks/bench_bridge.py [--json] [--baseline REV] [--iters N]
"""
from __future__ import annotations

import argparse
import importlib.util
import json
import os
import subprocess
import sys
import time

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
sys.path.insert(0, os.path.dirname(__file__))

import numpy as np

import common  # noqa: E402


def load_bridge_at(rev: str):
    """``mi_svbrdf/prior/bridge.py`` at git revision ``rev``, as a module of the package."""
    src = subprocess.run(["git", "show", f"{rev}:mi_svbrdf/prior/bridge.py"], cwd=common.ROOT,
                         check=True, capture_output=True, text=True).stdout
    name = "mi_svbrdf.prior._bridge_baseline"
    spec = importlib.util.spec_from_loader(name, loader=None)
    mod = importlib.util.module_from_spec(spec)
    mod.__package__ = "mi_svbrdf.prior"
    exec(compile(src, f"{rev}:mi_svbrdf/prior/bridge.py", "exec"), mod.__dict__)
    return mod


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--iters", type=int, default=24, help="timed iterations per variant")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--prior", default=None)
    ap.add_argument("--baseline", default=None, help="git revision of the bridge to compare with")
    a = ap.parse_args(argv)
    common.setup(a.threads)
    import drjit as dr
    import torch
    from bench_render import scene_setup
    from mi_svbrdf.fit.latent import encode_maps
    from mi_svbrdf.prior import bridge
    from mi_svbrdf.prior.autoencoder import load_prior
    from mi_svbrdf.render import DeferredRenderer
    import mitsuba as mi
    cam, mesh, scene, gb, maps, lights, (kd, ks, al) = scene_setup()
    model = load_prior(a.prior)
    r = DeferredRenderer(scene, gb)
    target = r.make_target(np.clip(r.render_images(maps, lights, 8.0), 0, 1))
    vis = bridge.VisibilityHolder(r.visibility(lights, per_light=True))
    losses = {"bridge": bridge.make_render_loss(r, target, vis)}
    if a.baseline:
        old = load_bridge_at(a.baseline)
        losses["baseline"] = old.make_render_loss(r, target, old.VisibilityHolder(vis.vis))
    img = {"diffuse": kd, "specular": ks, "roughness": al, "detail_normal": np.broadcast_to([0, 0, 1.0], kd.shape)}
    z0, _ = encode_maps(model, img, gb.mask)
    z = z0.clone().requires_grad_()
    nb = torch.tensor(gb.normals_np().T.copy(), requires_grad=True)
    L = torch.tensor(lights + 0.05, dtype=torch.float32, requires_grad=True)
    I = torch.tensor([8.0])
    idx = torch.from_numpy(gb.index)
    wrt = tuple(bridge.ROWS) + ("base_normal", "lights")

    def decode():
        m = model.decode(z).permute(0, 2, 3, 1).reshape(-1, 10).index_select(0, idx)
        return m, nb * torch.rsqrt((nb * nb).sum(0, keepdim=True))

    res = {}
    if a.baseline:                     # the same inputs through both bridges
        out = []
        for name in ("bridge", "baseline", "baseline"):
            z.grad = nb.grad = L.grad = None
            m, n = decode()
            loss = losses[name](m, n, L, I)
            loss.backward()
            out.append([loss.detach().clone(), z.grad.clone(), nb.grad.clone(), L.grad.clone()])
        # the light gradient is a reduction over pixels that Dr.Jit splits between threads: it
        # varies in the last bits from call to call, so it is compared with the baseline's own
        # call-to-call difference
        res["identical"] = all(torch.equal(x, y) for x, y in zip(out[0][:3], out[1][:3]))
        rel = lambda x, y: float((x - y).abs().max() / y.abs().max())
        res["lights_grad_rel_diff"] = rel(out[0][3], out[1][3])
        res["lights_grad_rel_diff_baseline_repeat"] = rel(out[2][3], out[1][3])
        z.grad = nb.grad = L.grad = None
    opt = torch.optim.Adam([z, nb, L], lr=1e-3, betas=(0.5, 0.999))
    variants = list(losses) + ["direct"]
    phases = {v: {k: [] for k in ("decode_ms", "loss_ms", "backward_ms", "step_ms", "iter_ms")} for v in losses}
    phases["direct"] = {"decode_ms": [], "kernel_ms": []}
    warm = 3
    for it in range((a.iters + warm) * len(variants)):
        v = variants[it % len(variants)]
        ph = phases[v]
        t0 = time.perf_counter()
        opt.zero_grad(set_to_none=True)
        m, n = decode()
        t1 = time.perf_counter()
        if v == "direct":
            with torch.no_grad():
                dm = bridge.maps_to_dr(m.numpy(), n.numpy())
                dL = mi.Point3f(np.ascontiguousarray(L.detach().numpy().T))
                dI = mi.Float(I.numpy())
            t1 = time.perf_counter()
            loss, g = r.loss_grad(dm, dL, dI, target, vis.vis, wrt=wrt)
            float(loss[0])
            t2 = time.perf_counter()
            if it >= warm * len(variants):
                ph["decode_ms"].append(1e3 * (t1 - t0))
                ph["kernel_ms"].append(1e3 * (t2 - t1))
            continue
        loss = losses[v](m, n, L, I)
        t2 = time.perf_counter()
        loss.backward()
        t3 = time.perf_counter()
        opt.step()
        dr.sync_thread()
        t4 = time.perf_counter()
        if it >= warm * len(variants):
            for k, dt in zip(("decode_ms", "loss_ms", "backward_ms", "step_ms", "iter_ms"),
                             (t1 - t0, t2 - t1, t3 - t2, t4 - t3, t4 - t0)):
                ph[k].append(1e3 * dt)
    for v, ph in phases.items():
        for k, vals in ph.items():
            res[f"{v}_{k}"] = float(np.median(vals))
    res["bridge_overhead_ms"] = res["bridge_loss_ms"] - res["direct_kernel_ms"]
    if a.baseline:
        res["baseline_overhead_ms"] = res["baseline_loss_ms"] - res["direct_kernel_ms"]
        res["loss_ms_ratio"] = res["bridge_loss_ms"] / res["baseline_loss_ms"]
    # the two transfers alone
    with torch.no_grad():
        m, n = decode()
    m, n = m.numpy(), n.numpy()
    loss, g = r.loss_grad(bridge.maps_to_dr(m, n), mi.Point3f(np.ascontiguousarray(L.detach().numpy().T)),
                          mi.Float(I.numpy()), target, vis.vis, wrt=wrt)
    float(loss[0])
    conv, asm = [], []
    for _ in range(30):
        t0 = time.perf_counter()
        dm = bridge.maps_to_dr(m, n)
        dr.eval(dm.diffuse, dm.specular, dm.roughness, dm.detail_normal, dm.base_normal)
        t1 = time.perf_counter()
        bridge.map_grads_to_rows(g, r.P)
        t2 = time.perf_counter()
        conv.append(t1 - t0)
        asm.append(t2 - t1)
    res.update(convert_ms=1e3 * float(np.median(conv[5:])), assemble_ms=1e3 * float(np.median(asm[5:])),
               iters_per_variant=a.iters, baseline=a.baseline, machine=common.machine(),
               load_average=common.load_average(), date=common.today(), threads=a.threads, pixels=gb.count)
    if a.json:
        print(json.dumps(res))
    else:
        for k, v in res.items():
            print(f"{k:38s} {v:.4g}" if isinstance(v, float) else f"{k:38s} {v}")
    return res


if __name__ == "__main__":
    main()
