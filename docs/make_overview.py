"""Draw docs/overview.png (the README's picture) from a real fit: input frames → maps → relit renders.

    make demo                                   # writes out/scan and out/result
    .venv/bin/python docs/make_overview.py out  # writes docs/overview.png
"""
import sys
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from mi_svbrdf.io.exr import linear_to_srgb, read_ldr
from mi_svbrdf.io.result import load_result
from mi_svbrdf.io.scan import load_scan


DEST = Path(__file__).resolve().parent / "overview.png"


def main(out_dir="out", dest=DEST):
    out_dir = Path(out_dir)
    scan = load_scan(out_dir / "scan")
    res = load_result(out_dir / "result")
    mask = res["mask"]
    frames = scan.load_frames([0, 12, 24])
    maps = [("diffuse", linear_to_srgb(res["diffuse"])), ("specular", linear_to_srgb(res["specular"])),
            ("roughness", np.clip(res["roughness"], 0, 1)), ("normal", np.clip(res["normal"] * 0.5 + 0.5, 0, 1))]
    relit = sorted((out_dir / "result" / "relit").glob("*.png"))[:3]
    panels = [(f"input {i}", linear_to_srgb(f)) for i, f in zip((0, 12, 24), frames)]
    panels += [(n, m * mask[..., None]) for n, m in maps]
    panels += [(f"relit {i}", linear_to_srgb(read_ldr(p))) for i, p in enumerate(relit)]
    gap = 0.4                                   # width of an arrow slot, in panel widths
    units = len(panels) + 2 * gap
    fig = Figure(figsize=(units * 1.25, 1.55), dpi=100)
    x = 0.0
    for j, (title, img) in enumerate(panels):
        if j in (3, 7):                         # inputs → maps → relit
            fig.text((x + gap / 2) / units, 0.42, "→", ha="center", va="center", fontsize=14, color="0.3")
            x += gap
        ax = fig.add_axes([x / units + 0.002, 0.0, 1 / units - 0.004, 0.84])
        ax.imshow(np.clip(img, 0, 1))
        ax.set_axis_off()
        ax.set_title(title, fontsize=7, pad=2)
        x += 1
    fig.savefig(dest, facecolor="white")
    print(f"wrote {dest} ({Path(dest).stat().st_size / 1024:.0f} KiB)")


if __name__ == "__main__":
    main(*sys.argv[1:2])
