"""Bridge benchmark (issue 14): where a latent iteration's loss time goes, at 256², 25 lights.

The latent loop of ``bench_latent`` (decode z → bridge → fused render + loss → backward → Adam),
timed per phase: ``decode_ms`` (decoder forward and the pixel gather), ``loss_ms`` (the bridge's
forward: maps into Dr.Jit, ``DeferredRenderer.loss_grad``, gradients back to torch), of it
``kernel_ms`` (``loss_grad`` until its loss is read: the frozen kernels and their replay) and
``overhead_ms`` (the rest: the bridge's own cost, medians of per-iteration differences),
``backward_ms`` (torch's backward, the decoder's and the pixel gather's included), ``step_ms``
(Adam). Iterations alternate between the variants, so both see the same machine load:

  bridge    ``mi_svbrdf.prior.bridge.make_render_loss`` as checked out
  baseline  the same file at ``--baseline REV`` (optional), loaded from git

``hot_*``: the bridge alone, called back to back on fixed leaf tensors (3× as many calls; its
torch backward is then only the gradients' hand-over). ``convert_ms`` / ``assemble_ms``
time the bridge's two transfers alone (maps → Dr.Jit, map gradients → numpy). With
``--baseline``, ``identical`` says whether both bridges gave bit-identical losses and gradients
of z and n_b on the same inputs; the light gradient, a reduction that Dr.Jit splits between
threads and that varies in its last bits between calls, is compared relative to the baseline's
own call-to-call difference. ``--json`` prints one object; ``--write`` updates BENCHMARKS.md.

    .venv/bin/python benchmarks/bench_bridge.py [--json] [--write] [--baseline REV] [--repeat N] [--iters N]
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
    ap.add_argument("--repeat", type=int, default=1,
                    help="independent runs (fresh processes, one after another); figures are their medians")
    ap.add_argument("--write", action="store_true", help="update BENCHMARKS.md")
    a = ap.parse_args(argv)
    if a.repeat > 1:
        return repeated(a)
    common.setup(a.threads)
    import drjit as dr
    import torch
    from bench_latent import latent_setup
    from mi_svbrdf.prior import bridge
    import mitsuba as mi
    ls = latent_setup(a.prior)
    model, gb, r, target, vis = ls.model, ls.gb, ls.renderer, ls.target, ls.vis
    z, nb, L, I, rows = ls.z, ls.nb, ls.L, ls.I, ls.rows
    losses = {"bridge": bridge.make_render_loss(r, target, vis)}
    if a.baseline:
        old = load_bridge_at(a.baseline)
        losses["baseline"] = old.make_render_loss(r, target, old.VisibilityHolder(vis.vis))
    wrt = tuple(bridge.ROWS) + ("base_normal", "lights")

    def decode():
        m = model.decode_rows(z, rows)                  # the object pixels, as the latent stage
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
    # the renderer's share of loss_ms: loss_grad until its loss is read (the bridge reads it next)
    inner, loss_grad = [], r.loss_grad

    def timed_loss_grad(*args, **kw):
        t = time.perf_counter()
        out = loss_grad(*args, **kw)
        float(out[0][0])
        inner.append(1e3 * (time.perf_counter() - t))
        return out
    r.loss_grad = timed_loss_grad
    variants = list(losses)
    keys = ("decode_ms", "loss_ms", "backward_ms", "step_ms", "iter_ms", "kernel_ms", "overhead_ms")
    phases = {v: {k: [] for k in keys} for v in variants}
    warm = 3
    for it in range((a.iters + warm) * len(variants)):
        v = variants[it % len(variants)]
        t0 = time.perf_counter()
        opt.zero_grad(set_to_none=True)
        m, n = decode()
        t1 = time.perf_counter()
        loss = losses[v](m, n, L, I)
        t2 = time.perf_counter()
        loss.backward()
        t3 = time.perf_counter()
        opt.step()
        dr.sync_thread()
        t4 = time.perf_counter()
        if it >= warm * len(variants):
            k_ms = inner[-1]
            for k, ms in zip(keys, (1e3 * (t1 - t0), 1e3 * (t2 - t1), 1e3 * (t3 - t2), 1e3 * (t4 - t3),
                                    1e3 * (t4 - t0), k_ms, 1e3 * (t2 - t1) - k_ms)):
                phases[v][k].append(ms)
    # "hot": the bridge alone, called back to back on fixed leaf tensors (no decoder in between)
    with torch.no_grad():
        m, n = decode()
    leaves = [m.clone().requires_grad_(), n.clone().requires_grad_(), L]
    hot = {v: {k: [] for k in ("hot_loss_ms", "hot_kernel_ms", "hot_overhead_ms", "hot_backward_ms")}
           for v in variants}
    for it in range((3 * a.iters + warm) * len(variants)):
        v = variants[it % len(variants)]
        for t in leaves:
            t.grad = None
        t0 = time.perf_counter()
        loss = losses[v](*leaves, I)
        t1 = time.perf_counter()
        loss.backward()
        t2 = time.perf_counter()
        if it >= warm * len(variants):
            for k, ms in zip(hot[v], (1e3 * (t1 - t0), inner[-1], 1e3 * (t1 - t0) - inner[-1], 1e3 * (t2 - t1))):
                hot[v][k].append(ms)
    r.loss_grad = loss_grad
    for v in variants:
        phases[v].update(hot[v])
    for v, ph in phases.items():
        for k, vals in ph.items():
            res[f"{v}_{k}"] = float(np.median(vals))
    if a.baseline:
        res["loss_ms_ratio"] = res["bridge_loss_ms"] / res["baseline_loss_ms"]
        res["overhead_ms_ratio"] = res["bridge_overhead_ms"] / res["baseline_overhead_ms"]
        res["hot_overhead_ms_ratio"] = res["bridge_hot_overhead_ms"] / res["baseline_hot_overhead_ms"]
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
    report(res, a)
    return res


def repeated(a):
    """``--repeat N``: N runs in fresh processes; each number is the median over the runs (the
    per-run values are kept under ``runs``)."""
    args = [sys.executable, __file__, "--json", "--iters", str(a.iters), "--threads", str(a.threads)]
    args += (["--prior", a.prior] if a.prior else []) + (["--baseline", a.baseline] if a.baseline else [])
    runs = [json.loads(subprocess.run(args, check=True, capture_output=True, text=True).stdout.splitlines()[-1])
            for _ in range(a.repeat)]
    res = {}
    for k, v in runs[0].items():
        vals = [r[k] for r in runs]
        res[k] = (float(np.median(vals)) if isinstance(v, float) and not isinstance(v, bool)
                  else all(vals) if isinstance(v, bool) else runs[-1][k])
    res["repeat"] = a.repeat
    res["runs"] = {k: [r[k] for r in runs] for k in runs[0] if "ms" in k}
    report(res, a)
    return res


def report(res, a):
    if a.json:
        print(json.dumps(res))
    else:
        for k, v in res.items():
            if k != "runs":
                print(f"{k:38s} {v:.4g}" if isinstance(v, float) else f"{k:38s} {v}")
    if a.write:
        rows = [("latent iteration", "iter_ms"), ("decode (forward + pixel gather)", "decode_ms"),
                ("loss (bridge forward)", "loss_ms"), ("of which loss_grad (kernels + replay)", "kernel_ms"),
                ("of which bridge overhead", "overhead_ms"), ("backward (decoder's included)", "backward_ms"),
                ("Adam step", "step_ms"), ("bridge alone, back to back: overhead", "hot_overhead_ms")]
        base = bool(a.baseline)
        table = "\n".join(f"| {name} | {res['bridge_' + k]:.2f} ms |" +
                          (f" {res['baseline_' + k]:.2f} ms |" if base else "") for name, k in rows)
        cmd = "benchmarks/bench_bridge.py --write" + (f" --baseline {a.baseline}" if base else "") + \
              (f" --repeat {res.get('repeat', 1)}" if res.get("repeat", 1) > 1 else "")
        rep = f", then the median of {res['repeat']} runs" if res.get("repeat", 1) > 1 else ""
        body = f"""Command: `.venv/bin/python {cmd}` — {res['date']}, {res['machine']},
`llvm_ad_rgb`, {a.threads} threads, load average at the end {res['load_average']}; medians of
{res['iters_per_variant']} iterations per variant{rep}.
256², 25 lights, {res['pixels']} object pixels; iterations alternate between the variants.

| phase | bridge |{f" baseline ({a.baseline}) |" if base else ""}
|---|---|{"---|" if base else ""}
{table}

Transfers alone: maps → Dr.Jit {res['convert_ms']:.2f} ms, map gradients → numpy {res['assemble_ms']:.2f} ms.
""" + (f"Bit-identical loss and z, n_b gradients: {res['identical']}; light gradient "
       f"{res['lights_grad_rel_diff']:.1e} relative (the baseline against itself: "
       f"{res['lights_grad_rel_diff_baseline_repeat']:.1e}).\n" if base else "")
        common.update_benchmarks_md("Torch ↔ Dr.Jit bridge (`benchmarks/bench_bridge.py`)", body)


if __name__ == "__main__":
    main()
