"""``mi-svbrdf export``: a fit result as glTF 2.0 (.glb), a PNG texture set, or a Mitsuba folder.

The work is :mod:`mi_svbrdf.io.export`; this module only declares the sub-command.
"""
from __future__ import annotations

from pathlib import Path


def cmd_export(sub):
    p = sub.add_parser("export", help="export a fit result: glTF 2.0 .glb, PNG texture set, or Mitsuba folder")
    p.add_argument("result", help="result folder written by 'fit'")
    p.add_argument("--format", default="glb", choices=("glb", "textures", "mitsuba"),
                   help="glb: one .glb file (default); textures: PNG maps + mesh.obj + material.json "
                        "in a folder; mitsuba: scene.xml + maps + mesh in a folder")
    p.add_argument("--out", required=True, help="output .glb file (glb) or folder (textures, mitsuba)")
    from ..io.export import IOR_RANGE
    from .common import number_arg
    number_arg(p, "--ior", kind=float, lo=IOR_RANGE[0], hi=IOR_RANGE[1], default=1.5,
               help="ior written in KHR_materials_ior; the specular factors keep F0 = k_s (default 1.5)")
    p.add_argument("--no-camera", action="store_true", help="glb: leave out the capture camera node")
    p.add_argument("--profile", default="specular", choices=("specular", "core"),
                   help="glb material: specular (default): k_s in KHR_materials_specular, exact where "
                        "the extension is read; core: k_d and k_s encoded into metallic-roughness with a "
                        "per-texel metallic, for viewers and engines without glTF extensions")
    p.add_argument("--light", action="store_true",
                   help="glb: add a KHR_lights_punctual point light at the capture camera with the fitted "
                        "intensity (candela)")
    p.add_argument("--layering", default="rgb", choices=("rgb", "max", "none"),
                   help="glb: how the base colour undoes glTF's (1 - F) on the diffuse at normal incidence: "
                        "rgb (default): k_d / (1 - F0) per channel, as three.js layers; max: k_d / (1 - the "
                        "largest channel of F0), as Blender 5 / Cycles layers; none: k_d itself")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output")
    p.add_argument("--variant", default="llvm_ad_rgb", help="Mitsuba variant (default llvm_ad_rgb)")

    def run(a):
        from ..io import guard
        from ..io.export import ExportConfig, check_glb_output, export
        from ..io.result import check_result_folder
        res, out = check_result_folder(a.result), Path(a.out)
        if not a.ior > 1.0:
            raise ValueError(f"--ior must be > 1, got {a.ior}")
        # the output rules, before any work
        if a.format == "glb":
            check_glb_output(out, res, a.overwrite)
        else:
            guard.check_output(out, inputs=[res], overwrite=a.overwrite, command="export")
        if a.format != "glb" and (a.profile != "specular" or a.light or a.layering != "rgb"):
            raise ValueError("--profile, --light and --layering apply to --format glb only")
        cfg = ExportConfig(ior=a.ior, camera=not a.no_camera, profile=a.profile, light=a.light,
                           layering=a.layering)
        if a.format != "mitsuba":
            from .common import set_variant
            set_variant(a.variant)
        info = export(res, out, a.format, cfg, overwrite=a.overwrite)
        extra = "" if a.format == "mitsuba" else f": {info['faces']} faces, {info['vertices']} vertices"
        if info.get("texels_zero_normal"):
            import sys
            print(f"warning: {res / 'normal.exr'}: {info['texels_zero_normal']} object texels have a zero "
                  "normal; exported as the mesh's own normal ((0, 0, 1) in tangent space)", file=sys.stderr)
        if info.get("texels_roughness_clamped"):
            import sys
            from ..model import ALPHA_MAX, ALPHA_MIN
            print(f"warning: {res / 'roughness.exr'}: {info['texels_roughness_clamped']} object texels have an "
                  f"alpha outside the model's [{ALPHA_MIN:g}, {ALPHA_MAX:g}]; "
                  + ("copied as they are (the svbrdf plugin renders them at the nearest bound; other "
                     "readers do not)" if a.format == "mitsuba" else
                     "exported as the nearest bound, as mi-svbrdf renders them"), file=sys.stderr)
        print(f"wrote {out} ({a.format}){extra}")
    p.set_defaults(func=run)


COMMANDS = [cmd_export]
