"""Latent-stage benchmark (issue 4): ms per iteration at 256² with 25 lights on 2 cores —
decode z (torch) → bridge → deferred render + loss (Dr.Jit) → backward → Adam over z, n_b and the
lights. Also reports the decoder's share. ``--json`` prints one object (key ``latent_iter_ms``);
``--write`` updates BENCHMARKS.md.

    .venv/bin/python benchmarks/bench_latent.py [--json] [--write] [--prior FILE] [--res 256]
        [--torch-threads N]

``--res 128`` times the resolution the quick protocol fits at; ``--torch-threads`` sets torch's
threads apart from Dr.Jit's (``--threads``), as ``LatentConfig.threads`` does in a fit.
``--compare-bands`` times the fit's decoder (:class:`mi_svbrdf.prior.banded.BandedDecoder`: the
object's box only, in two bands side by side, one torch thread each, ``--threads`` at once, and in
one band) against the whole z on one torch thread, iteration by iteration in turn, and adds their
medians and the medians of the paired ratios (keys ``banded_*``).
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


def latent_setup(prior=None, res=256):
    """The latent-stage problem both this bench and ``bench_bridge`` time: the scene of
    ``bench_render.scene_setup`` at ``res``² (default 256²) with 25 lights, its target, per-light visibility, the
    prior, and the leaves of one iteration (z encoded from the constant start maps, n_b, lights
    off by 0.05, intensity) with the gather rows of the object pixels (as the latent stage has)."""
    import torch
    from types import SimpleNamespace
    from bench_render import scene_setup
    from mi_svbrdf.fit.latent import encode_maps
    from mi_svbrdf.prior.autoencoder import load_prior
    from mi_svbrdf.prior.bridge import VisibilityHolder
    from mi_svbrdf.render import DeferredRenderer
    cam, mesh, scene, gb, maps, lights, (kd, ks, al) = scene_setup(res)
    model = load_prior(prior)
    r = DeferredRenderer(scene, gb)
    target = r.make_target(np.clip(r.render_images(maps, lights, 8.0), 0, 1))
    vis = VisibilityHolder(r.visibility(lights, per_light=True))
    img = {"diffuse": kd, "specular": ks, "roughness": al, "detail_normal": np.broadcast_to([0, 0, 1.0], kd.shape)}
    z0, _ = encode_maps(model, img, gb.mask)
    return SimpleNamespace(
        model=model, gb=gb, renderer=r, target=target, vis=vis, z=z0.clone().requires_grad_(),
        nb=torch.tensor(gb.normals_np().T.copy(), requires_grad=True),
        L=torch.tensor(lights + 0.05, dtype=torch.float32, requires_grad=True), I=torch.tensor([8.0]),
        rows=model.pixel_rows(gb.index, gb.mask.shape[1]))


def _compare_bands(ls, f, a) -> dict:
    """Latent iterations with the fit's decoder (:class:`~mi_svbrdf.prior.banded.BandedDecoder`) in
    two bands (``a.threads`` at once) and in one band, both on the object's box only, and with the
    whole z (``model.decode_rows``), in turn, torch on one thread for all three: their medians and
    the median paired ratios to the whole z."""
    import drjit as dr
    import torch
    from mi_svbrdf.prior.banded import BandedDecoder
    from mi_svbrdf.threads import torch_threads
    z, nb, L, I = ls.z, ls.nb, ls.L, ls.I
    opt = torch.optim.Adam([z, nb, L], lr=1e-3, betas=(0.5, 0.999))
    kinds = ("banded", "box", "whole")
    times = {k: [] for k in kinds}
    with torch_threads(1), BandedDecoder(ls.model, z.shape[2:], ls.gb.index, 2, a.threads) as bd, \
            BandedDecoder(ls.model, z.shape[2:], ls.gb.index, 1, 1) as box:
        decode = {"banded": bd.decode_rows, "box": box.decode_rows,
                  "whole": lambda x: ls.model.decode_rows(x, ls.rows)}
        for i in range(len(kinds) * a.iters):
            kind = kinds[i % len(kinds)]
            t0 = time.perf_counter()
            opt.zero_grad(set_to_none=True)
            loss = f(decode[kind](z), nb * torch.rsqrt((nb * nb).sum(0, keepdim=True)), L, I)
            loss.backward()
            opt.step()
            dr.sync_thread()
            times[kind].append(time.perf_counter() - t0)
        bands, cells = bd.bands, (box.box[1] - box.box[0]) * (box.box[3] - box.box[2])
    t = {k: np.array(v[3:]) for k, v in times.items()}
    return {"banded_bands": bands, "banded_box_cells": cells, "banded_latent_cells": int(z.shape[2] * z.shape[3]),
            "banded_iter_ms": float(np.median(t["banded"])) * 1000,
            "banded_one_band_iter_ms": float(np.median(t["box"])) * 1000,
            "banded_whole_iter_ms": float(np.median(t["whole"])) * 1000,
            "banded_over_whole": float(np.median(t["banded"] / t["whole"])),
            "banded_one_band_over_whole": float(np.median(t["box"] / t["whole"]))}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--write", action="store_true")
    ap.add_argument("--iters", type=int, default=20)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--prior", default=None)
    ap.add_argument("--res", type=int, default=256, help="image side (a multiple of 8; default 256)")
    ap.add_argument("--torch-threads", type=int, default=0, help="torch threads (0: as --threads)")
    ap.add_argument("--compare-bands", action="store_true",
                    help="also time the fit's decoder (2 bands, 1 band) against the whole z, one torch thread each")
    a = ap.parse_args(argv)
    if a.res < 8 or a.res % 8:
        ap.error(f"--res must be a positive multiple of 8, got {a.res}")
    if a.write and (a.res != 256 or a.torch_threads or a.compare_bands):
        ap.error("--write records the default run only (256², torch threads as --threads)")
    common.setup(a.threads)
    if a.torch_threads:
        import torch
        torch.set_num_threads(a.torch_threads)
    import drjit as dr
    import torch
    from mi_svbrdf.prior.bridge import make_render_loss
    ls = latent_setup(a.prior, a.res)
    model, gb, z, nb, L, I, rows = ls.model, ls.gb, ls.z, ls.nb, ls.L, ls.I, ls.rows
    f = make_render_loss(ls.renderer, ls.target, ls.vis)
    opt = torch.optim.Adam([z, nb, L], lr=1e-3, betas=(0.5, 0.999))
    total, dec = [], []
    for _ in range(a.iters):
        t0 = time.perf_counter()
        opt.zero_grad(set_to_none=True)
        m = model.decode_rows(z, rows)
        t1 = time.perf_counter()
        loss = f(m, nb * torch.rsqrt((nb * nb).sum(0, keepdim=True)), L, I)
        loss.backward()
        opt.step()
        dr.sync_thread()
        total.append(time.perf_counter() - t0)
        dec.append(t1 - t0)
    # decoder forward + backward alone: the object pixels (as in a fit), and the whole maps
    db, dfull = [], []
    for _ in range(7):
        t0 = time.perf_counter()
        model.decode_rows(z, rows).sum().backward()
        db.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        model.decode(z).sum().backward()
        dfull.append(time.perf_counter() - t0)
    banded = _compare_bands(ls, f, a) if a.compare_bands else {}
    res = {"latent_iter_ms": float(np.median(total[3:])) * 1000,
           "decoder_fwd_bwd_ms": float(np.median(db[1:])) * 1000,
           "decoder_full_maps_fwd_bwd_ms": float(np.median(dfull[1:])) * 1000,
           "decoder": model.config.arch,
           "first_iter_s": total[0], "peak_rss_mb": common.peak_rss_mb(),
           "machine": common.machine(), "load_average": common.load_average(), "date": common.today(),
           "threads": a.threads, "torch_threads": a.torch_threads or a.threads, "res": a.res,
           "pixels": gb.count, **banded}
    if a.json:
        print(json.dumps(res))
    else:
        for k, v in res.items():
            print(f"{k:20s} {v:.3f}" if isinstance(v, float) else f"{k:20s} {v}")
    if a.write:
        prior = f" --prior {a.prior}" if a.prior else ""
        cmd = f".venv/bin/python benchmarks/bench_latent.py{prior} --write"
        body = f"""Command: `{cmd}` — {res['date']}, {res['machine']},
`llvm_ad_rgb`, {a.threads} threads, load average at the end {res['load_average']}. Decoder `{res['decoder']}`.
256², 25 lights, {res['pixels']} object pixels; decode → bridge → render + loss → backward → Adam (z, n_b, lights).

| measure | value | target (issue 14) |
|---|---|---|
| latent iteration | {res['latent_iter_ms']:.1f} ms | ≤ 30 ms |
| decoder forward + backward, the object pixels (as in a fit) | {res['decoder_fwd_bwd_ms']:.1f} ms | ≤ 20 ms |
| decoder forward + backward, the whole 256² maps | {res['decoder_full_maps_fwd_bwd_ms']:.1f} ms | |
| first iteration | {res['first_iter_s']:.2f} s | |
| peak RSS | {res['peak_rss_mb']:.0f} MB | |
"""
        common.update_benchmarks_md("Latent stage (`benchmarks/bench_latent.py`)", body)
    return res


if __name__ == "__main__":
    main()
