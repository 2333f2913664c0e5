"""Write BENCHMARKS.md's section on the exported .glb in current viewers (issue 27) from the
reports of ``blender5_roundtrip.py`` and ``web_roundtrip.py`` (their ``--out``/report.json).

    .venv/bin/python benchmarks/export_viewers_md.py BLENDER5_REPORT.json WEB_REPORT.json [WEB_NGR_REPORT.json]

(the optional third: ``web_roundtrip.py --no-geometry-roughness``, a diagnostic column)
"""
from __future__ import annotations

import json
import os
import sys
from pathlib import Path

SECTION = "glTF export in Blender 5.0 and three.js (`benchmarks/blender5_roundtrip.py`, `benchmarks/web_roundtrip.py`)"
MACHINE = "2-core AMD EPYC VM, llvm_ad_rgb"


def _ratio(r):
    return " / ".join(f"{x:.3f}" for x in r["ratio_rgb"])


def body(b5: dict, web: dict, ngr: dict | None = None) -> str:
    lines = [
        "Cases: `copper (demo)` is `mi-svbrdf demo --out /work/h27out/demo` (128², the default fit; "
        "mean k_s 0.62 / 0.30 / 0.19, k_d 0.05 / 0.03 / 0.05, α 0.19); `dielectric` is a `paint`-family "
        "scan (`mi-svbrdf generate --set mini --only 1 --family paint --res 128`) fitted with "
        "`mi-svbrdf fit ... --iters 500,300 --known-lights` (its fitted k_s is coloured: 0.10 / 0.42 / "
        "0.30, k_d 0.33 / 0.16 / 0.13); `constant` is that mesh with k_d 0.5, k_s 0.04, α 0.3 and the "
        "geometric normals. Each is exported with `--light` (and the camera), rendered from the glb's "
        "camera under the glb's point light, and compared with `mi-svbrdf render --light <camera origin> "
        "--spp 16` over the mask eroded by 1 px where the viewer drew the object: relative L1 Σ|B − M| / ΣM "
        "over pixels and channels, and per channel ΣB / ΣM. Each row is `profile, --layering`: how the "
        "base colour undoes glTF's (1 − F) on the diffuse at normal incidence: `rgb` (the default) divides "
        "k_d by 1 − F0 per channel, `max` by 1 − the largest channel of F0, `none` writes k_d (on the core "
        "profile F0 is 0.04 and max = rgb). Targets: rel L1 ≤ 0.08, ratio 0.92–1.08.",
        "",
        f"Blender: `nice -n 10 .venv/bin/python benchmarks/blender5_roundtrip.py --demo /work/h27out/demo/result "
        f"--dielectric /work/h27out/paint_result --out /work/h27out/b5final --sheet docs/blender5_roundtrip.png "
        f"--json` — {b5['date']}, {MACHINE}, bpy "
        f"{next(iter(next(iter(b5['results'].values()))['profiles'].values()))['blender']['blender']} "
        f"(PyPI, in .tools/venv-blender), glTF importer with lighting mode COMPAT (P = 4π·I W), Cycles CPU, "
        f"{b5['samples']} spp, max bounces 0, Standard view transform, black world, Gaussian filter 0.01 px. "
        "`import`: the material as imported (Principled distribution Multiscatter GGX); `ggx`: the same "
        "with the distribution set to GGX (ours is single-scatter).",
        "",
        "| case | profile | Blender 5.0 import: rel L1 | ratio R / G / B | ggx: rel L1 | ratio R / G / B |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for kind, e in b5["results"].items():
        for tag, rec in e["profiles"].items():
            lines.append(f"| {kind} | {tag} | {rec['import']['rel_l1']:.3f} | {_ratio(rec['import'])} | "
                         f"{rec['ggx']['rel_l1']:.3f} | {_ratio(rec['ggx'])} |")
    first = next(iter(next(iter(b5["results"].values()))["profiles"].values()))["blender"]
    d = first["default_import"]
    lines += ["", f"What Blender 5.0's importer leaves with its defaults (lighting mode SPEC): active camera "
              f"{d['active_camera']}, resolution {d['resolution'][0]}×{d['resolution'][1]}, view transform "
              f"{d['view_transform']}, world {d['world']}, the glb's light at {d['light_energy_W'][0]:.4f} W "
              f"(I / 683 · 4π; COMPAT gives {first['light']['energy_W']:.2f} W = 4π · I). The script sets the "
              "camera, the resolution (the camera's `mi_svbrdf_resolution` extras), Standard and a black world.",
              ""]
    if "obj_import" in b5:
        links = next(iter(b5["obj_import"]["materials"].values()))
        lines += ["Blender " + b5["obj_import"]["blender"] + "'s OBJ importer on the copper's texture set "
                  "(`mesh.obj` with `mesh.mtl`), what feeds the Principled BSDF: "
                  + "; ".join(f"{k} ← {v[0]}" + (f" ({v[1]})" if v[1] else "")
                              for k, v in links.items()) + ".", ""]
    w = next(iter(next(iter(web["results"].values()))["profiles"].values()))
    lines += [
        f"three.js: `nice -n 10 .venv/bin/python benchmarks/web_roundtrip.py --demo /work/h27out/demo/result "
        f"--dielectric /work/h27out/paint_result --out /work/h27out/webfinal --shot docs/web_roundtrip.png --json` "
        f"— {web['date']}, {MACHINE}, three.js r{w['three']} (npm) GLTFLoader in Debian's Chromium (headless, "
        "--disable-gpu: SwiftShader WebGL), float render target, no tone mapping, no antialiasing, served on "
        "127.0.0.1. `specular ext. off`: the specular profile with KHR_materials_specular and "
        "KHR_materials_ior removed from the file (a viewer that reads no extension)."
        + ("" if ngr is None else " Diagnostic columns: `nice -n 10 .venv/bin/python benchmarks/web_roundtrip.py "
           "--demo /work/h27out/demo/result --dielectric /work/h27out/paint_result --out /work/h27out/webngr "
           f"--no-geometry-roughness` ({ngr['date']}, same machine), "
           "three.js's `material.roughness += geometryRoughness` (specular anti-aliasing from the "
           "screen-space change of the geometric normal) removed from its shader."),
        "",
        "| case | profile | three.js rel L1 | ratio R / G / B | material |"
        + ("" if ngr is None else " without geometryRoughness: rel L1 | ratio R / G / B |"),
        "| --- | --- | --- | --- | --- |" + ("" if ngr is None else " --- | --- |"),
    ]
    for kind, e in web["results"].items():
        for tag, rec in e["profiles"].items():
            row = f"| {kind} | {tag} | {rec['rel_l1']:.3f} | {_ratio(rec)} | {rec['materials'][0]} |"
            if ngr is not None:
                r2 = ngr["results"][kind]["profiles"][tag]
                row += f" {r2['rel_l1']:.3f} | {_ratio(r2)} |"
            lines.append(row)
    lines += ["", WEIGHTS]
    return "\n".join(lines) + "\n"


#: measured once (2026-12-20, same machine) while choosing ``CORE_DIFFUSE_WEIGHT``: the core
#: profile of the demo's copper, base colour = k_d's fit without the layering compensation, with
#: the weight overridden by a temporary environment variable (since removed) in
#: ``blender5_roundtrip.py --demo ... --profiles core``
WEIGHTS = ("The core profile's diffuse weight (`mi_svbrdf.io.export.CORE_DIFFUSE_WEIGHT`, now 16), chosen "
           "on the demo's copper in Blender 5.0 (import, `--layering none`; measured 2026-12-20 "
           "with the weight overridden for the run, an override since removed):\n"
           """

| diffuse weight | rel L1 | ratio R / G / B |
| --- | --- | --- |
| 1 | 0.077 | 1.054 / 1.013 / 0.802 |
| 4 | 0.073 | 1.050 / 1.014 / 0.836 |
| 16 | 0.069 | 1.036 / 1.014 / 0.947 |
| 64 | 0.088 | 0.987 / 0.997 / 1.230 |""")


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    b5, web = (json.loads(Path(p).read_text()) for p in argv[:2])
    ngr = json.loads(Path(argv[2]).read_text()) if len(argv) > 2 else None
    sys.path.insert(0, os.path.dirname(__file__))
    import common
    common.update_benchmarks_md(SECTION, body(b5, web, ngr))


if __name__ == "__main__":
    main()
