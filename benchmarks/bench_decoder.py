"""Decoder candidates (issue 14): forward + backward (to z) of the decoder at 256², median ms on
this machine, measured in one run so the ratios are comparable. Each candidate is an untrained
network of the given layout (speed does not depend on the weights).

    .venv/bin/python benchmarks/bench_decoder.py [--json] [--threads 2] [--reps 15]

Rows: the first prior's decoder (v1); v1 with depthwise-separable residual convolutions; the
v2 layouts (no level at 1/2, 4x4 sub-pixel output, object pixels gathered without forming the
full maps) at several widths; v2 with a level at 1/2 (``widths[0] > 0``, 2x2 sub-pixel output) at
16, 24 and 32 channels; v2 under ``torch.compile`` and under bf16 autocast. "object
pixels" decodes the 45% of pixels a typical scan covers (as the latent stage does); "full maps"
decodes every pixel.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
sys.path.insert(0, os.path.dirname(__file__))

import common  # noqa: E402


def _separable(model):
    """Replace every 3x3 convolution of the decoder's residual blocks by a depthwise 3x3 and a
    pointwise 1x1 (same channels)."""
    import torch
    from torch import nn
    for m in model.dec.modules():
        for name in ("c1", "c2"):
            c = getattr(m, name, None)
            if isinstance(c, nn.Conv2d) and c.kernel_size == (3, 3):
                setattr(m, name, nn.Sequential(nn.Conv2d(c.in_channels, c.in_channels, 3, padding=1,
                                                         groups=c.in_channels),
                                               nn.Conv2d(c.in_channels, c.out_channels, 1)))
    return model.to(memory_format=torch.channels_last)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--reps", type=int, default=15)
    ap.add_argument("--no-compile", action="store_true", help="skip the torch.compile row (about 40 s)")
    a = ap.parse_args(argv)
    common.setup(a.threads)
    import torch
    from mi_svbrdf.prior.autoencoder import V2_CONFIG, AEConfig, SVBRDFAutoencoder
    torch.manual_seed(0)
    res = 256
    idx = torch.randperm(res * res)[: int(0.45 * res * res)].sort().values

    def timed(fn, z):
        ts = []
        for _ in range(a.reps):
            t0 = time.perf_counter()
            fn(z).float().sum().backward()
            ts.append(time.perf_counter() - t0)
        ts = sorted(ts[2:])
        return 1000 * ts[len(ts) // 2]

    def candidate(cfg, transform=None):
        m = SVBRDFAutoencoder(AEConfig(**cfg)).eval()
        if transform:
            m = transform(m)
        for p in m.parameters():
            p.requires_grad_(False)
        return m

    v2 = dict(V2_CONFIG)
    rows = {
        "v1 (first prior: 32/64/128, 1/2 level, 3x3 out)": (dict(), None),
        "v1, depthwise-separable residual convs": (dict(), _separable),
        "v2 shipped (48/96, 1 block per level, 1x1 out)": (v2, None),
        "v2, 2 blocks at 1/8": ({**v2, "decoder_blocks8": 2}, None),
        "v2, 3x3 out": ({**v2, "out_kernel": 3}, None),
        "v2, 64/128": ({**v2, "widths": (0, 64, 128)}, None),
        "v2, 32/96": ({**v2, "widths": (0, 32, 96)}, None),
        "v2 + 1/2 level (16 ch, 2x2 out)": ({**v2, "widths": (16, 48, 96)}, None),
        "v2 + 1/2 level (24 ch, 2x2 out)": ({**v2, "widths": (24, 48, 96)}, None),
        "v2 + 1/2 level (32 ch, 2x2 out)": ({**v2, "widths": (32, 48, 96)}, None),
    }
    out = {"rows": {}, "threads": a.threads, "machine": common.machine(), "date": common.today()}
    for name, (cfg, tf) in rows.items():
        m = candidate(cfg, tf)
        z = torch.randn(1, m.config.latent_channels, res // 8, res // 8, requires_grad=True)
        g = m.pixel_rows(idx, res)
        out["rows"][name] = {"object_pixels_ms": timed(lambda t: m.decode_rows(t, g), z),
                             "full_maps_ms": timed(m.decode, z),
                             "params": sum(p.numel() for part in (m.dec, m.dec_lin)
                                               for p in part.parameters())}
    m = candidate(v2)
    z = torch.randn(1, m.config.latent_channels, res // 8, res // 8, requires_grad=True)
    g = m.pixel_rows(idx, res)

    def bf16(t):
        with torch.autocast("cpu", dtype=torch.bfloat16):
            return m.decode_rows(t, g)
    out["rows"]["v2 shipped, bf16 autocast"] = {"object_pixels_ms": timed(bf16, z), "params": None}
    out["cpu_capability"] = torch.backends.cpu.get_cpu_capability()
    if not a.no_compile:
        t0 = time.perf_counter()
        comp = torch.compile(lambda t: m.decode_rows(t, g))
        comp(z).sum().backward()
        out["rows"]["v2 shipped, torch.compile"] = {"object_pixels_ms": timed(comp, z), "params": None,
                                                    "compile_s": time.perf_counter() - t0}
    out["load_average"] = common.load_average()
    if a.json:
        print(json.dumps(out))
        return out
    print(f"{a.threads} threads, {out['machine']} ({out['cpu_capability']}), load {out['load_average']}")
    print("| decoder | object pixels fwd+bwd | full maps fwd+bwd | decoder parameters |\n|---|---|---|---|")
    for name, r in out["rows"].items():
        full = f"{r['full_maps_ms']:.1f} ms" if "full_maps_ms" in r else "–"
        extra = f" (compile {r['compile_s']:.0f} s)" if "compile_s" in r else ""
        print(f"| {name} | {r['object_pixels_ms']:.1f} ms{extra} | {full} | {r['params'] or '–'} |")
    return out


if __name__ == "__main__":
    main()
