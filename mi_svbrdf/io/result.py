"""The result folder of a fit, written atomically.

Layout (maps in the scan format's ``gt/`` conventions, image space, float32 RGB EXR)::

    diffuse.exr specular.exr roughness.exr normal.exr base_normal.exr detail_normal.exr
    confidence.exr      how well k_s and α were observed: R frames covering the pixel's own
                        lobe, G covered share of its material, B measured-or-inferred flag
    mask.png            object pixels
    object.ply          the geometry the renderer traced (world space)
    lights.json         {"positions": [[x,y,z], ...], "intensity": I, "frames": [...]}
    lights.xml          the fitted lights as standard Mitsuba ``point`` emitters
    renders/NNN.png     the fit rendered under the input lights (sRGB)
    relit/NNN.png       the fit under novel lights (listed in summary.json)
    previews/*.png      8-bit previews of the maps
    sheet.png           one-page contact sheet: inputs, maps, renders, relit
    loss.png            loss per stage
    scene.xml           a Mitsuba scene of the result (svbrdf BSDF + a point emitter)
    summary.json        seconds per stage, final losses, the full config

    .mi_svbrdf.json     the marker: which command wrote the folder (:mod:`mi_svbrdf.io.guard`)

The folder is assembled next to its destination and renamed into place; an existing result is
replaced only with ``overwrite=True``, and only when this tool wrote it.
"""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np

from . import guard
from .atomic import json_text
from .exr import bad_pixels, linear_to_srgb, swap_in_dir, write_exr, write_mask, write_png

MAP_FILES = ("diffuse", "specular", "roughness", "normal", "base_normal", "detail_normal")


def novel_lights(camera, count: int = 4, radius: float = 0.75) -> np.ndarray:
    """Novel light positions on a circle in the camera plane (for relit renders)."""
    left, up, fwd = camera.axes()
    a = np.linspace(0, 2 * np.pi, count, endpoint=False) + np.pi / 4
    return np.asarray(camera.origin) + radius * (np.cos(a)[:, None] * left + np.sin(a)[:, None] * up)


def _normal_preview(n):
    return np.clip(n * 0.5 + 0.5, 0, 1)


def scene_xml(camera, intensity: float, light, maps_dir: str = ".", mesh: str = "object.ply") -> str:
    """A Mitsuba 3 scene XML of a result: its mesh with the ``svbrdf`` BSDF, the capture camera,
    and one ``point`` emitter (position and intensity are ``<default>`` parameters)."""
    o, t, u = camera.origin, camera.target, camera.up
    f = lambda v: ",".join(f"{x:.6g}" for x in v)
    m = lambda name: f"{maps_dir}/{name}.exr" if maps_dir != "." else f"{name}.exr"
    # the film follows "res" on both sides: the same value when square; otherwise "res_h" is the
    # height, which `mi-svbrdf render-scene --param res=N` sets to keep the aspect ratio
    square = camera.width == camera.height
    height = "$res" if square else "$res_h"
    res_h = "" if square else f'\n    <default name="res_h" value="{camera.height}"/>'
    return f"""<scene version="3.0.0">
    <!-- mi_svbrdf fit result. Load with mi_svbrdf.register(); mi.load_file("scene.xml", lx=..., ...) -->
    <default name="res" value="{camera.width}"/>{res_h}
    <default name="spp" value="64"/>
    <default name="lx" value="{light[0]:.6g}"/>
    <default name="ly" value="{light[1]:.6g}"/>
    <default name="lz" value="{light[2]:.6g}"/>
    <default name="intensity" value="{intensity:.6g}"/>
    <integrator type="direct"/>
    <sensor type="perspective">
        <float name="fov" value="{camera.fov_deg:.6g}"/>
        <string name="fov_axis" value="x"/>
        <transform name="to_world"><lookat origin="{f(o)}" target="{f(t)}" up="{f(u)}"/></transform>
        <film type="hdrfilm">
            <integer name="width" value="$res"/>
            <integer name="height" value="{height}"/>
            <rfilter type="box"/>
        </film>
        <sampler type="independent"><integer name="sample_count" value="$spp"/></sampler>
    </sensor>
    <shape type="ply">
        <string name="filename" value="{mesh}"/>
        <boolean name="face_normals" value="true"/>
        <bsdf type="svbrdf">
            <string name="diffuse" value="{m('diffuse')}"/>
            <string name="specular" value="{m('specular')}"/>
            <string name="roughness" value="{m('roughness')}"/>
            <string name="detail_normal" value="{m('detail_normal')}"/>
            <string name="base_normal" value="{m('base_normal')}"/>
            <transform name="camera_to_world"><lookat origin="{f(o)}" target="{f(t)}" up="{f(u)}"/></transform>
            <float name="camera_fov" value="{camera.fov_deg:.6g}"/>
        </bsdf>
    </shape>
    <emitter type="point">
        <point name="position" x="$lx" y="$ly" z="$lz"/>
        <rgb name="intensity" value="$intensity"/>
    </emitter>
</scene>
"""


def _loss_plot(records, path):
    from matplotlib.figure import Figure
    fig = Figure(figsize=(7, 3.2), dpi=100)
    ax = fig.add_subplot(1, 1, 1)
    off = 0
    for rec in records:
        if not rec.losses:
            continue
        x = np.arange(off, off + len(rec.losses))
        ax.plot(x, rec.losses, lw=0.8, label=f"{rec.name} ({len(rec.losses)} it, {rec.seconds:.0f} s)")
        off += len(rec.losses)
    ax.set_xlabel("iteration")
    ax.set_ylabel("log-L1 loss")
    if off:
        ax.set_yscale("log")
        ax.legend(fontsize=8)
    else:                               # --iters 0,0: no optimisation ran
        ax.text(0.5, 0.5, "no iterations ran", ha="center", va="center", transform=ax.transAxes)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)


def _map_previews(maps: dict) -> list:
    prev = []
    for k in ("diffuse", "specular", "roughness", "normal", "detail_normal"):
        if k in maps:
            v = np.asarray(maps[k])
            v = np.repeat(v[..., :1], 3, -1) if k == "roughness" and v.ndim == 3 else v
            v = np.repeat(v[..., None], 3, -1) if v.ndim == 2 else v
            prev.append((k, _normal_preview(v) if "normal" in k else (np.clip(v, 0, 1) if k == "roughness"
                                                                      else linear_to_srgb(v))))
    return prev


def _heat(x, vmax: float):
    """A scalar map ``(H, W)`` as an RGB heat image in [0, vmax] (matplotlib's magma)."""
    from matplotlib import colormaps
    return colormaps["magma"](np.clip(np.asarray(x, np.float64) / max(vmax, 1e-12), 0, 1))[..., :3]


def contact_sheet(path, inputs, maps: dict, renders, relit, mask=None, max_cols: int = 6,
                  confidence=None, gt: dict | None = None):
    """One-page PNG: a row of inputs, a row of maps, a row of renders, a row of relit images;
    with ``confidence`` a row of the confidence channels, and with ground truth ``gt`` (maps of
    the same keys and size) a row of the true maps and one of the per-pixel errors."""
    from matplotlib.figure import Figure
    rows = [("input", [(f"input {j}", linear_to_srgb(x)) for j, x in enumerate(inputs[:max_cols])])]
    rows.append(("maps", _map_previews(maps)))
    if gt:
        inside = np.ones(next(iter(gt.values())).shape[:2], bool) if mask is None else np.asarray(mask, bool)
        rows.append(("truth", [(f"true {k}", np.where(inside[..., None], v, 0.0)) for k, v in _map_previews(gt)]))
        err = []
        m = np.ones(next(iter(gt.values())).shape[:2], bool) if mask is None else np.asarray(mask, bool)
        for k in ("diffuse", "specular", "roughness", "normal"):
            if k in maps and k in gt:
                a, b = np.asarray(maps[k], np.float64), np.asarray(gt[k], np.float64)
                if k == "normal":
                    na = a / np.maximum(np.linalg.norm(a, axis=-1, keepdims=True), 1e-12)
                    nb = b / np.maximum(np.linalg.norm(b, axis=-1, keepdims=True), 1e-12)
                    e, vmax, unit = np.degrees(np.arccos(np.clip((na * nb).sum(-1), -1, 1))), 20.0, "°"
                else:
                    a = a[..., 0] if a.ndim == 3 and k == "roughness" else a
                    b = b[..., 0] if b.ndim == 3 and k == "roughness" else b
                    e = np.abs(np.clip(a, 0, 1) - np.clip(b, 0, 1))
                    e, vmax, unit = (e.mean(-1) if e.ndim == 3 else e), 0.3, ""
                err.append((f"|err| {k} (0–{vmax:g}{unit})", _heat(np.where(m, e, 0), vmax)))
        rows.append(("error", err))
    if confidence is not None:
        c = np.asarray(confidence)
        rows.append(("confidence", [(f"own lobe coverage (0–{max(float(c[..., 0].max()), 1):.0f} frames)",
                                     _heat(c[..., 0], max(float(c[..., 0].max()), 1.0))),
                                    ("material coverage (0–1)", _heat(c[..., 1], 1.0)),
                                    ("measured or inferred, α supported", _heat(c[..., 2], 1.0))]))
    rows.append(("render", [(f"render {j}", linear_to_srgb(x)) for j, x in enumerate(renders[:max_cols])]))
    rows.append(("relit", [(f"relit {j}", linear_to_srgb(x)) for j, x in enumerate(relit[:max_cols])]))
    ncol = max(len(r[1]) for r in rows)
    fig = Figure(figsize=(2 * ncol, 2.1 * len(rows)), dpi=90)
    for i, (_, imgs) in enumerate(rows):
        for j in range(ncol):
            ax = fig.add_subplot(len(rows), ncol, i * ncol + j + 1)
            ax.axis("off")
            if j < len(imgs):
                title, img = imgs[j]
                ax.imshow(np.clip(img, 0, 1))
                ax.set_title(title, fontsize=7)
    fig.tight_layout()
    fig.savefig(path)


#: Every name a result folder holds (what :func:`write_result` writes, and the files of versions
#: that wrote no marker yet).
RESULT_NAMES = frozenset({f"{k}.exr" for k in MAP_FILES} | {
    "confidence.exr", "mask.png", "object.ply", "lights.json", "lights.xml", "renders", "relit",
    "previews", "sheet.png", "loss.png", "scene.xml", "summary.json", "fingerprint.json"})


def is_legacy_result(folder) -> bool:
    """A result folder written before markers existed: ``lights.json`` and ``summary.json``,
    and nothing but the names of :data:`RESULT_NAMES` (one file of the user's makes it False,
    so that ``--overwrite`` never replaces a folder holding anything else)."""
    names = {p.name for p in Path(folder).iterdir()}
    return {"lights.json", "summary.json"} <= names and names <= RESULT_NAMES


def write_result(result, out, overwrite: bool = False, renders=None, relit=None,
                 relit_lights=None, extra_summary: dict | None = None, command: str = "fit",
                 marker_info: dict | None = None, gt: dict | None = None) -> Path:
    """Write a :class:`mi_svbrdf.fit.pipeline.FitResult` to the folder ``out`` atomically.

    ``out`` passes :func:`mi_svbrdf.io.guard.check_output` (an existing folder is replaced only
    with ``overwrite`` and only when this tool wrote it); the folder gets the guard's marker,
    naming ``command`` (and ``marker_info``, e.g. the scan).

    ``renders``/``relit``: precomputed ``(N, H, W, 3)`` images under the input / novel lights
    (computed here when None; needs an active Mitsuba variant). ``gt``: ground-truth maps at
    the fit's resolution, shown with the error maps in sheet.png.
    """
    import trimesh
    out = guard.check_output(out, overwrite=overwrite, command=command, flag="result folder",
                             recognise=is_legacy_result)
    if renders is None or relit is None:
        renders, relit, relit_lights = render_result(result, relit_lights)
    tmp = guard.staging_dir(out)
    try:
        for k in MAP_FILES:
            write_exr(tmp / f"{k}.exr", result.maps[k])
        write_mask(tmp / "mask.png", result.mask)
        confidence = getattr(result, "confidence", None)
        if confidence is not None:
            write_exr(tmp / "confidence.exr", confidence)
        v, f = result.geometry
        trimesh.Trimesh(np.asarray(v), np.asarray(f), process=False).export(tmp / "object.ply")
        lights = {"positions": np.asarray(result.lights).tolist(), "intensity": result.intensity,
                  "frames": list(result.frame_files), "frame_indices": list(map(int, result.frame_indices)),
                  "initial_positions": np.asarray(result.lights_init).tolist()}
        if not (np.isfinite(np.asarray(result.lights, np.float64)).all() and np.isfinite(result.intensity)):
            raise ValueError(f"{out}: refused to write lights.json: the fitted lights or intensity are "
                             "NaN or Inf (nothing was written)")
        (tmp / "lights.json").write_text(json_text(lights, indent=1))
        from ..emitters import FlashlightRig
        rig = FlashlightRig(np.asarray(result.lights), result.intensity)
        (tmp / "lights.xml").write_text('<scene version="3.0.0">\n' + rig.to_xml() + "\n</scene>\n")
        for i, img in enumerate(renders):
            write_png(tmp / "renders" / f"{i:03d}.png", img)
        for i, img in enumerate(relit):
            write_png(tmp / "relit" / f"{i:03d}.png", img)
        for k in MAP_FILES:
            m = result.maps[k]
            write_png(tmp / "previews" / f"{k}.png", _normal_preview(m) if "normal" in k else m,
                      srgb=k in ("diffuse", "specular"))
        _loss_plot(result.records, tmp / "loss.png")
        contact_sheet(tmp / "sheet.png", result.frames, result.maps, renders, relit, mask=result.mask,
                      confidence=confidence, gt=gt)
        light0 = np.asarray(result.lights)[0] if len(result.lights) else np.asarray(result.camera.origin)
        (tmp / "scene.xml").write_text(scene_xml(result.camera, result.intensity, light0))
        summary = {
            "seconds": {k: round(float(s), 3) for k, s in result.seconds.items()},
            "seconds_total": round(float(sum(result.seconds.values())), 3),
            "stages": [{"name": r.name, "iterations": r.iterations, "seconds": round(r.seconds, 3),
                        "final_loss": (float(r.losses[-1]) if r.losses else None),
                        **({"light_decision": r.light_decision} if getattr(r, "light_decision", None) else {})}
                       for r in result.records],
            "final_loss": (float(result.records[-1].losses[-1])
                           if result.records and result.records[-1].losses else None),
            "camera": result.camera.to_dict(),
            "relit_lights": np.asarray(relit_lights).tolist(),
            "specular_search": getattr(result, "specular_search", None),
            "alpha_check": getattr(result, "alpha_check", None),
            "sharing": next((r.sharing for r in reversed(result.records) if getattr(r, "sharing", None)), None),
            "config": result.config,
        }
        summary.update(extra_summary or {})
        (tmp / "summary.json").write_text(json_text(summary, indent=1, default=str))
        guard.write_marker(tmp, command, marker_info)
        swap_in_dir(tmp, out)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return out


def render_result(result, relit_lights=None, shadows: bool = True):
    """(renders under the fitted lights, relit under novel lights, the novel lights)."""
    from ..render import SVBRDFMaps, load_geometry, render_images, trace_gbuffer
    v, f = result.geometry
    scene = load_geometry(vertices=v, faces=f)
    gb = trace_gbuffer(scene, result.camera)
    m = result.maps
    maps = SVBRDFMaps.from_images(gb, m["diffuse"], m["specular"], m["roughness"][..., 0],
                                  m["detail_normal"], m["base_normal"])
    if relit_lights is None:
        relit_lights = novel_lights(result.camera)
    renders = render_images(scene, gb, maps, result.lights, result.intensity, shadows)
    relit = render_images(scene, gb, maps, relit_lights, result.intensity, shadows)
    return np.clip(renders, 0, 1), np.clip(relit, 0, 1), np.asarray(relit_lights)


def check_result_folder(folder, needs: str = "lights.json") -> Path:
    """``folder`` as a Path, or FileNotFoundError saying what it is instead of a result folder
    holding ``needs``: missing, a file, or a folder without it."""
    folder = Path(folder)
    if not folder.exists():
        raise FileNotFoundError(f"{folder}: folder not found")
    if not folder.is_dir():
        raise FileNotFoundError(f"{folder}: is a file, not a result folder")
    if not (folder / needs).is_file():
        raise FileNotFoundError(f"{folder}: not a mi_svbrdf result (no {needs})")
    return folder


def load_result(folder) -> dict:
    """Read a result folder: maps, mask, lights.json and summary.json (no variant needed)."""
    from .exr import read_exr, read_mask
    folder = check_result_folder(folder)
    out = {k: read_exr(folder / f"{k}.exr") for k in MAP_FILES}
    out["mask"] = read_mask(folder / "mask.png")
    out["lights"] = read_lights(folder)
    out["summary"] = read_json_file(folder / "summary.json") if (folder / "summary.json").is_file() else {}
    return out


def read_json_file(path) -> dict:
    """A JSON object file of a result; ``ValueError`` naming the file when it is unreadable,
    not JSON, holds NaN or Inf, or is not an object."""
    path = Path(path)

    def constant(name):
        raise ValueError(f"{name} is not a JSON number")
    try:
        d = json.loads(path.read_text(), parse_constant=constant)
    except OSError as e:
        raise ValueError(f"{path}: cannot read it ({e.strerror})") from None
    except (ValueError, UnicodeDecodeError) as e:
        raise ValueError(f"{path}: not valid JSON ({e})") from None
    if not isinstance(d, dict):
        raise ValueError(f"{path}: must hold a JSON object, got {type(d).__name__}")
    return d


def read_lights(folder) -> dict:
    """The ``lights.json`` of a result folder (:func:`read_json_file`: errors name the file),
    checked by :func:`check_lights`."""
    path = Path(folder) / "lights.json"
    return check_lights(path, read_json_file(path))


def check_lights(path, lights: dict, need_intensity: bool = False) -> dict:
    """Refuse (``ValueError`` naming ``path``) the content ``lights`` of a ``lights.json`` whose
    ``intensity`` is not a finite positive number (a zero or negative one renders black) or
    whose ``positions`` are not a list of finite ``[x, y, z]``; a missing entry is refused only
    for ``intensity`` with ``need_intensity``. Returns ``lights``."""
    import math
    if "intensity" in lights or need_intensity:
        v = lights.get("intensity")
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and v > 0):
            raise ValueError(f"{path}: 'intensity' must be a finite positive number, got {v!r} "
                             "(refit the scan: fit --overwrite)")
    if "positions" in lights:
        try:
            p = np.asarray(lights["positions"], dtype=np.float64)
        except (TypeError, ValueError):
            p = np.zeros((0,))
        if p.ndim != 2 or p.shape[1:] != (3,) or not np.isfinite(p).all():
            raise ValueError(f"{path}: 'positions' must be a list of finite [x, y, z] positions")
    return lights


def check_envmap(path):
    """Refuse an environment map for :func:`relight` that is missing, not a readable EXR/HDR
    image, or holds a negative, NaN or infinite pixel value (light is never negative; such a map
    renders negative or NaN radiance)."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"--envmap {p}: file not found")
    if p.suffix.lower() not in (".exr", ".hdr", ".rgbe", ".pfm", ".png", ".jpg", ".jpeg"):
        raise ValueError(f"--envmap {p}: expected an .exr or .hdr image")
    if p.suffix.lower() == ".exr":
        from .exr import read_exr
        img = read_exr(p)
    else:
        import cv2
        img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise ValueError(f"--envmap {p}: not a readable image")
    a = np.asarray(img)
    if a.dtype.kind == "f":
        a = a.reshape(a.shape[0], a.shape[1], -1) if a.ndim >= 2 else a.reshape(1, -1, 1)
        finite = np.isfinite(a)
        n_total = a.shape[0] * a.shape[1]
        if not finite.all():
            n = int((~finite).any(-1).sum())
            raise ValueError(f"--envmap {p}: {n} of {n_total} pixels are NaN or Inf; an environment "
                             "map holds finite light values")
        if (a < 0).any():
            n = int((a < 0).any(-1).sum())
            raise ValueError(f"--envmap {p}: {n} of {n_total} pixels are negative (down to "
                             f"{float(a.min()):.3g}); light cannot be negative")


def map_value_problem(maps: dict, mask=None) -> tuple | None:
    """The first map of ``maps`` (``{name: (H, W, C) array}``, :data:`MAP_FILES` order) whose
    values no renderer or exporter can use, as ``(name, texels, what)``, or None: NaN or Inf
    anywhere, a negative albedo or roughness anywhere, an albedo above 1 anywhere (it reflects
    more light than it receives), a zero roughness on an object texel of
    ``mask`` (``(H, W)`` bool; a fit writes zeros outside the object). A texel counts once,
    whichever of its channels is bad (the valid ranges: :data:`mi_svbrdf.model.ALBEDO_MAPS`)."""
    from ..model import ALBEDO_MAPS, ALBEDO_TOLERANCE, NON_NEGATIVE_MAPS

    for k in MAP_FILES:
        if k not in maps:
            continue
        a = np.asarray(maps[k])
        finite = np.isfinite(a)
        if not finite.all():
            return k, bad_pixels(~finite), "NaN or Inf"
        if k in NON_NEGATIVE_MAPS and (a < 0).any():
            return k, bad_pixels(a < 0), f"negative (down to {float(a.min()):.3g})"
        above = a > 1.0 + ALBEDO_TOLERANCE
        if k in ALBEDO_MAPS and above.any():
            return k, bad_pixels(above), f"above 1 (up to {float(a.max()):.3g}; an albedo is at most 1)"
        if k == "roughness" and mask is not None:
            m = np.asarray(mask, bool)
            if m.shape == a.shape[:2]:
                zero = (a <= 0) & m.reshape(m.shape + (1,) * (a.ndim - 2))
                if zero.any():
                    return k, bad_pixels(zero), "object texels with a zero roughness"
    return None


def check_map_values(result_dir, maps: dict, mask=None, doing: str = "render", error=ValueError):
    """Raise ``error`` naming the map file and its count of bad texels when
    :func:`map_value_problem` finds one: NaN, a negative roughness or albedo, an albedo above 1
    never turns into black or white texels (``doing``: what is refused, for the message)."""
    if mask is not None:
        sizes = [np.asarray(maps[k]).shape[:2] for k in MAP_FILES if k in maps]
        m = np.asarray(mask).shape[:2]
        if sizes and m != sizes[0]:
            k = next(k for k in MAP_FILES if k in maps)
            raise error(f"{Path(result_dir) / 'mask.png'}: {m[1]}x{m[0]} does not match {k}.exr's "
                        f"{sizes[0][1]}x{sizes[0][0]}; refusing to {doing} the result (refit the scan: "
                        "fit --overwrite)")
    bad = map_value_problem(maps, mask)
    if bad is not None:
        k, n, what = bad
        what = f"{n} {what}" if what.startswith("object") else f"{n} texels are {what}"
        raise error(f"{Path(result_dir) / (k + '.exr')}: {what}; refusing to {doing} them "
                    "(refit the scan: fit --overwrite)")


def check_render_light(result_dir, light):
    """Refuse a point light (``render --light``) inside the bounding box of the result's mesh
    (``object.ply``): a light there lights nothing the camera sees, and the render would be black.
    The rule is :func:`mi_svbrdf.render.geometry.inside_bounding_box`, as for ``fit --known-lights``."""
    from ..render.geometry import inside_bounding_box, mesh_arrays
    path = Path(result_dir) / "object.ply"
    v = mesh_arrays(path)[0]                   # GeometryError names the file
    if inside_bounding_box(light, v).any():
        lo, hi = v.min(0), v.max(0)
        raise ValueError(f"--light {list(map(float, light))}: lies inside the object ({path}'s bounding box "
                         f"is {np.round(lo, 4).tolist()} to {np.round(hi, 4).tolist()}); a light there lights "
                         "nothing the camera sees: put it outside, for example where lights.json's lights are")


def check_result_files(result_dir):
    """Refuse a result folder with a missing or unreadable map, mesh or lights.json (naming it)."""
    from .exr import read_exr, read_mask
    d = Path(result_dir)
    maps = {k: read_exr(d / f"{k}.exr") for k in MAP_FILES}      # ImageError names the file
    mask = read_mask(d / "mask.png") if (d / "mask.png").is_file() else None
    check_map_values(d, maps, mask, doing="render")
    for k in ("base_normal", "detail_normal"):     # the plugin's shading frame is built from them
        n = np.linalg.norm(np.asarray(maps[k], np.float64).reshape(maps[k].shape[:2] + (-1,)), axis=-1)
        zero = n < 1e-6
        if mask is not None and mask.shape == zero.shape:
            zero &= mask
        if zero.any():
            raise ValueError(f"{d / (k + '.exr')}: {bad_pixels(zero)} object texels have a zero-length normal (no "
                             "direction to shade with); refusing to render the result (refit the scan, or restore "
                             "the file)")
    lj = d / "lights.json"
    if not lj.is_file():
        raise FileNotFoundError(f"{lj}: file not found (not a complete fit result)")
    check_lights(lj, read_json_file(lj), need_intensity=True)
    if not (d / "object.ply").is_file():
        raise FileNotFoundError(f"{d / 'object.ply'}: file not found (not a complete fit result)")


def relight(result_dir, light=None, envmap=None, intensity=None, spp=64):
    """Render a result folder with Mitsuba (``direct`` + point light, or ``path`` + envmap)."""
    import mitsuba as mi
    from ..render.scene_file import load_scene_file
    result_dir = Path(result_dir)
    lj = json.loads((result_dir / "lights.json").read_text())
    I = float(intensity if intensity is not None else lj["intensity"])
    if envmap is None:
        scene = load_scene_file(mi, result_dir / "scene.xml", lx=float(light[0]), ly=float(light[1]),
                                lz=float(light[2]), intensity=I, spp=spp)
        return mi.render(scene).numpy()
    scene = load_scene_file(mi, result_dir / "scene.xml", spp=spp)
    params = {"type": "scene", "integrator": {"type": "path", "max_depth": 4},
              "sensor": scene.sensors()[0], "emitter": {"type": "envmap", "filename": str(envmap)}}
    for i, s in enumerate(scene.shapes()):
        params[f"shape{i}"] = s
    try:
        scene = mi.load_dict(params)
    except Exception as e:
        raise ValueError(f"--envmap {envmap}: Mitsuba cannot load it: {' '.join(str(e).split())}") from None
    return mi.render(scene, spp=spp).numpy()
