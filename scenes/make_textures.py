"""Regenerate the small maps the bundled scenes use (run once; the outputs are committed).

    .venv/bin/python scenes/make_textures.py

Writes ``scenes/textures/{diffuse,specular,roughness,detail_normal}.exr`` (128², a procedural
``tiles+paint`` material, seed 7, from :mod:`mi_svbrdf.synth.materials`) and ``sky.exr`` (a 64×32
latitude-longitude environment map: a warm sun spot over a blue-grey gradient). Half-float EXR
keeps them small; the svbrdf BSDF reads them as float32. No Mitsuba variant is needed.
"""
from pathlib import Path

import numpy as np
import OpenEXR

from mi_svbrdf.synth.materials import generate_material

OUT = Path(__file__).resolve().parent / "textures"
RES = 128
SEED = 7
FAMILY = "tiles+paint"


def write_half(path: Path, arr: np.ndarray) -> None:
    a = np.asarray(arr, np.float32)
    if a.ndim == 2:
        a = np.repeat(a[..., None], 3, -1)
    hdr = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with OpenEXR.File(hdr, {"RGB": np.ascontiguousarray(a.astype(np.float16))}) as f:
        f.write(str(path))


def sky(width: int = 64, height: int = 32) -> np.ndarray:
    theta = (np.arange(height) + 0.5) / height * np.pi              # 0 at the zenith
    phi = (np.arange(width) + 0.5) / width * 2 * np.pi
    t, p = np.meshgrid(theta, phi, indexing="ij")
    d = np.stack([np.sin(t) * np.cos(p), np.cos(t), np.sin(t) * np.sin(p)], -1)
    up = np.clip(d[..., 1], 0, 1)[..., None]
    img = (0.15 + 0.5 * up) * np.array([0.55, 0.65, 0.85]) + 0.05
    sun = np.array([0.5, 0.6, 0.62])
    img += 40.0 * (np.clip(d @ (sun / np.linalg.norm(sun)), 0, 1) ** 200)[..., None] * np.array([1.0, 0.9, 0.75])
    return img.astype(np.float32)


def main():
    OUT.mkdir(exist_ok=True)
    m = generate_material(SEED, RES, FAMILY)
    write_half(OUT / "diffuse.exr", m.diffuse)
    write_half(OUT / "specular.exr", m.specular)
    write_half(OUT / "roughness.exr", m.roughness)
    write_half(OUT / "detail_normal.exr", m.detail_normal)
    write_half(OUT / "sky.exr", sky())
    for p in sorted(OUT.glob("*.exr")):
        print(f"{p.relative_to(OUT.parent.parent)}  {p.stat().st_size / 1024:.0f} KiB")


if __name__ == "__main__":
    main()
