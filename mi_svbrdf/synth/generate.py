"""Synthetic scans with ground truth, written in the scan folder format (:mod:`mi_svbrdf.io.scan`).

One object is a shape (composed, or a shipped mesh) with a procedural material in the capture
camera's image space (:mod:`mi_svbrdf.synth.protocol`). Its images are rendered with the
deferred renderer, with shadows, then made LDR: the exposure (the flashlight intensity written to
``scan.json``) is fixed per object so that the collocated image is well exposed (its
:attr:`GenerateConfig.exposure_percentile` on the object is :attr:`GenerateConfig.exposure`), and
values are clipped to [0, 1].

Layout of one object of a set (``generate_object``)::

    00_composed/
      gt/          diffuse.exr specular.exr roughness.exr normal.exr base_normal.exr
                   detail_normal.exr mask.png depth.exr object.ply info.json
      uniform25/   scan.json frames/000-024 test/000-015 collocated   (paths to ../gt/)
      dense400/    scan.json frames/000-399 test/000-015 collocated
      video/       scan.json capture.mp4 test/ collocated              (with --video)

A single self-contained scan (``generate_scan``) has ``gt/`` inside its own folder.

Every object or scan folder is built in a temporary folder beside its destination and renamed
into place when complete, so it appears whole or not at all; a set run skips objects that exist
(resumable). Library code: the caller selects the Mitsuba variant.
"""
from __future__ import annotations

import json
import os
import shutil
import tempfile
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from mi_svbrdf.io.guard import honour_umask
from mi_svbrdf.io.scan import Frame, Scan, save_scan
from mi_svbrdf.synth import protocol as P
from mi_svbrdf.synth.shapes import MESHES, ShapeConfig, load_mesh, random_shape

#: Named object sets: name -> (number of composed shapes, shipped meshes).
SETS = {
    "benchmark": (15, MESHES),
    "mini": (2, ("bunny",)),
}
#: Scan folder names of an object.
UNIFORM, DENSE, VIDEO = "uniform25", "dense400", "video"


@dataclass
class GenerateConfig:
    """How synthetic scans are rendered and written."""

    protocol: P.ProtocolConfig = field(default_factory=P.ProtocolConfig)
    """Camera, light grids and base-normal choice."""
    shapes: ShapeConfig = field(default_factory=ShapeConfig)
    """How composed shapes are drawn."""
    material_family: str | None = None
    """Material family (see ``mi_svbrdf.synth.materials.FAMILIES``), None to draw one per object."""
    exposure: float = 0.8
    """Value the collocated image's percentile on the object is exposed to."""
    exposure_percentile: float = 99.0
    """Percentile (over object pixels and channels) of the collocated image set to ``exposure``."""
    frame_format: str = "exr"
    """``"exr"`` (linear float, colorspace linear) or ``"png"`` (8-bit sRGB, colorspace srgb)."""
    shadows: bool = True
    """Render cast shadows."""
    chunk: int = 64
    """Lights rendered per renderer call (bounds memory)."""
    video: bool = False
    """Also write a ``video`` scan: an mp4 of a continuous flashlight sweep."""
    video_frames: int = 180
    """Frames of the sweep video."""
    video_fps: int = 30
    """Frame rate of the sweep video."""
    renderer: object = None
    """Optional ``renderer(obj, lights, intensity=None) -> (N, H, W, 3)`` linear images used
    instead of the deferred renderer (e.g. :func:`mi_svbrdf.synth.wild.path_trace`)."""

    def __post_init__(self):
        if self.frame_format not in ("exr", "png"):
            raise ValueError(f"GenerateConfig.frame_format must be 'exr' or 'png', got {self.frame_format!r}")
        if not 0 < self.exposure <= 1:
            raise ValueError(f"GenerateConfig.exposure must be in (0, 1], got {self.exposure}")
        if not 0 < self.exposure_percentile <= 100:
            raise ValueError("GenerateConfig.exposure_percentile must be in (0, 100], "
                             f"got {self.exposure_percentile}")
        if self.chunk < 1:
            raise ValueError(f"GenerateConfig.chunk must be >= 1, got {self.chunk}")


@dataclass
class SynthObject:
    """An object ready to render: geometry, G-buffer, ground-truth maps and exposure."""

    name: str
    """Folder name, e.g. ``03_composed`` or ``15_bunny``."""
    kind: str
    """``"composed"`` or a shipped mesh name."""
    seed: int
    """Seed of the shape (composed) and the material."""
    family: str
    """Material family."""
    mesh: object
    """The ``trimesh.Trimesh`` in world space."""
    scene: object
    """The ``mi.Scene`` holding the mesh."""
    gb: object
    """The capture view's :class:`~mi_svbrdf.render.GBuffer`."""
    gt: dict
    """Ground-truth image maps (see :func:`mi_svbrdf.synth.protocol.image_space_gt`)."""
    maps: object
    """The :class:`~mi_svbrdf.render.SVBRDFMaps` the images are rendered with."""
    intensity: float
    """Flashlight intensity that exposes the collocated image."""


def object_seeds(seed: int, index: int = 0) -> tuple:
    """(shape seed, material seed) for object ``index`` of a set with ``seed``."""
    s = np.random.SeedSequence([int(seed), int(index), 0x5CA7]).generate_state(2)
    return int(s[0]), int(s[1])


def make_object(seed: int, kind: str = "composed", config: GenerateConfig | None = None,
                name: str | None = None, index: int = 0) -> SynthObject:
    """Build the object of ``(seed, index, kind)`` deterministically (needs an active variant)."""
    from mi_svbrdf.render import SVBRDFMaps, load_geometry, trace_gbuffer
    from mi_svbrdf.render.geometry import mesh_arrays
    from mi_svbrdf.synth.materials import generate_material
    config = config or GenerateConfig()
    shape_seed, mat_seed = object_seeds(seed, index)
    if kind == "composed":
        mesh = random_shape(shape_seed, config.shapes)
    elif kind in MESHES:
        mesh = load_mesh(kind)
    else:
        raise ValueError(f"kind must be 'composed' or one of {', '.join(MESHES)}, got {kind!r}")
    pc = config.protocol
    camera = P.capture_camera(pc)
    scene = load_geometry(mesh=mesh)
    gb = trace_gbuffer(scene, camera)
    if pc.base_normal == "smooth":
        v, f = mesh_arrays(mesh)
        nb = P.smooth_normals(v, f, gb, pc.max_smooth_angle)
    elif pc.base_normal == "geometric":
        nb = gb.normals_np()
    else:
        raise ValueError(f"ProtocolConfig.base_normal must be 'smooth' or 'geometric', got {pc.base_normal!r}")
    material = generate_material(mat_seed, res=pc.res, family=config.material_family)
    gt = P.image_space_gt(gb, material, nb)
    maps = SVBRDFMaps.from_images(gb, diffuse=gt["diffuse"], specular=gt["specular"],
                                  roughness=gt["roughness"], detail_normal=gt["detail_normal"],
                                  base_normal=gt["base_normal"])
    obj = SynthObject(name=name or f"{index:02d}_{kind}", kind=kind, seed=int(seed),
                      family=material.family, mesh=mesh, scene=scene, gb=gb, gt=gt, maps=maps,
                      intensity=1.0)
    col = render(obj, P.collocated_light(camera)[None], intensity=1.0, config=config)[0]
    obj.intensity = exposure_intensity(col, gb.mask, config.exposure, config.exposure_percentile)
    return obj


def exposure_intensity(image: np.ndarray, mask: np.ndarray, target: float = 0.8,
                       percentile: float = 99.0) -> float:
    """Intensity that scales ``image`` (rendered at intensity 1) so that its ``percentile`` over
    the mask's pixels and channels becomes ``target``."""
    vals = np.asarray(image)[np.asarray(mask, bool)]
    q = float(np.percentile(vals, percentile)) if vals.size else 0.0
    if not q > 0:
        raise ValueError("exposure: the collocated image is black on the object")
    return target / q


def render(obj: SynthObject, lights: np.ndarray, intensity: float | None = None,
           config: GenerateConfig | None = None) -> np.ndarray:
    """Linear, unclipped images ``(N, H, W, 3)`` of ``obj`` under point ``lights`` ``(N, 3)``."""
    from mi_svbrdf.render import DeferredRenderer
    config = config or GenerateConfig()
    intensity = obj.intensity if intensity is None else intensity
    if config.renderer is not None:
        return np.asarray(config.renderer(obj, np.asarray(lights, np.float64).reshape(-1, 3), intensity), np.float32)
    r = DeferredRenderer(obj.scene, obj.gb)
    lights = np.asarray(lights, dtype=np.float64).reshape(-1, 3)
    out = [r.render_images(obj.maps, lights[i:i + config.chunk], intensity, config.shadows)
           for i in range(0, len(lights), config.chunk)]
    return np.concatenate(out, axis=0)


def ldr(images: np.ndarray) -> np.ndarray:
    """Clip rendered images to [0, 1] (the LDR capture), float32."""
    return np.clip(images, 0.0, 1.0).astype(np.float32)


# ---------------------------------------------------------------------- writing
def write_gt(obj: SynthObject, folder) -> dict:
    """Write the ground truth of ``obj`` into ``folder``; returns the files by scan.json key."""
    from mi_svbrdf.io.exr import write_exr, write_mask
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    gt = obj.gt
    for name in ("diffuse", "specular", "normal", "base_normal", "detail_normal"):
        write_exr(folder / f"{name}.exr", gt[name])
    write_exr(folder / "roughness.exr", np.repeat(gt["roughness"][..., None], 3, axis=-1))
    write_mask(folder / "mask.png", obj.gb.mask)
    write_exr(folder / "depth.exr", obj.gb.depth_np())
    import trimesh
    (folder / "object.ply").write_bytes(trimesh.exchange.ply.export_ply(obj.mesh, encoding="binary"))
    info = {"name": obj.name, "kind": obj.kind, "seed": obj.seed, "material_family": obj.family,
            "intensity": obj.intensity, "object_pixels": int(obj.gb.count),
            "primitives": obj.mesh.metadata.get("primitives")}
    (folder / "info.json").write_text(json.dumps(info, indent=2) + "\n")
    return {"gt": {k: f"{k}.exr" for k in ("diffuse", "specular", "roughness", "normal",
                                          "base_normal", "detail_normal")},
            "mask": "mask.png", "depth": "depth.exr", "mesh": "object.ply"}


def _write_images(folder: Path, sub: str, images, fmt: str) -> list:
    from mi_svbrdf.io.exr import write_exr, write_png
    files = []
    for i, img in enumerate(images):
        rel = f"{sub}/{i:03d}.{fmt}" if sub else f"collocated.{fmt}"
        (write_exr if fmt == "exr" else write_png)(folder / rel, img)
        files.append(rel)
    return files


def rebase_files(files: dict, prefix: str) -> dict:
    out = {k: prefix + v for k, v in files.items() if k != "gt"}
    out["gt"] = {k: prefix + v for k, v in files["gt"].items()}
    return out


def write_scan(obj: SynthObject, folder, lights: np.ndarray, gt_files: dict,
               config: GenerateConfig | None = None, test: bool = True) -> Path:
    """Render and write one scan of ``obj`` lit by ``lights`` into ``folder``.

    ``gt_files`` are the ground-truth paths as seen from ``folder`` (e.g. ``../gt/...``).
    Writes the frames, the 16 test frames (with ``test``), the collocated image and ``scan.json``
    (last). Returns the folder.
    """
    config = config or GenerateConfig()
    folder = Path(folder)
    camera = obj.gb.camera
    fmt = config.frame_format
    frames = _write_images(folder, "frames", ldr(render(obj, lights, config=config)), fmt)
    test_frames = []
    if test:
        tl = P.lights_test(camera, config.protocol)
        files = _write_images(folder, "test", ldr(render(obj, tl, config=config)), fmt)
        test_frames = [Frame(f, tuple(map(float, l))) for f, l in zip(files, tl)]
    col = P.collocated_light(camera)
    (col_file,) = _write_images(folder, "", ldr(render(obj, col[None], config=config)), fmt)
    scan = Scan(camera=camera, colorspace="linear" if fmt == "exr" else "srgb",
                intensity=obj.intensity,
                frames=[Frame(f, tuple(map(float, l))) for f, l in zip(frames, lights)],
                collocated=Frame(col_file, tuple(map(float, col))), test=test_frames,
                mask=gt_files["mask"], depth=gt_files["depth"], mesh=gt_files["mesh"],
                gt=gt_files["gt"], extra={"synthetic": {"object": obj.name, "seed": obj.seed,
                                                        "kind": obj.kind, "family": obj.family}})
    save_scan(scan, folder)
    return folder


def write_video_scan(obj: SynthObject, folder, gt_files: dict, config: GenerateConfig | None = None) -> Path:
    """Write a video scan: an mp4 of a raster flashlight sweep (8-bit sRGB), its test frames and
    collocated image; the sweep's light positions are kept in ``scan.json`` under
    ``"video_lights"``."""
    from mi_svbrdf.io.video import write_video
    config = config or GenerateConfig()
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    camera = obj.gb.camera
    lights = P.sweep_lights(camera, config.video_frames, config.protocol)

    def frames():  # rendered chunk by chunk, streamed into the encoder
        for i in range(0, len(lights), config.chunk):
            yield from ldr(render(obj, lights[i:i + config.chunk], config=config))
    write_video(frames(), folder / "capture.mp4", fps=config.video_fps)
    tl = P.lights_test(camera, config.protocol)
    files = _write_images(folder, "test", ldr(render(obj, tl, config=config)), "png")
    col = P.collocated_light(camera)
    (col_file,) = _write_images(folder, "", ldr(render(obj, col[None], config=config)), "png")
    scan = Scan(camera=camera, colorspace="srgb", intensity=obj.intensity, video="capture.mp4",
                collocated=Frame(col_file, tuple(map(float, col))),
                test=[Frame(f, tuple(map(float, l))) for f, l in zip(files, tl)],
                mask=gt_files["mask"], depth=gt_files["depth"], mesh=gt_files["mesh"],
                gt=gt_files["gt"],
                extra={"video_lights": lights.tolist(), "video_fps": config.video_fps,
                       "synthetic": {"object": obj.name, "seed": obj.seed, "kind": obj.kind,
                                     "family": obj.family}})
    save_scan(scan, folder)
    return folder


class AtomicFolder:
    """Build a folder in a temp folder beside ``dest``; rename it into place on success."""

    def __init__(self, dest: Path):
        self.dest = Path(dest)

    def __enter__(self) -> Path:
        if self.dest.exists():
            raise FileExistsError(f"{self.dest}: already exists")
        self.dest.parent.mkdir(parents=True, exist_ok=True)
        self.tmp = Path(tempfile.mkdtemp(prefix=f".tmp-{self.dest.name}-", dir=self.dest.parent))
        honour_umask(self.tmp, folder=True)          # mkdtemp made it 0700
        return self.tmp

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:
            os.rename(self.tmp, self.dest)
        else:
            shutil.rmtree(self.tmp, ignore_errors=True)
        return False


def generate_object(obj: SynthObject, out_dir, config: GenerateConfig | None = None) -> Path:
    """Write ``obj`` as an object folder ``out_dir`` (gt/, uniform25/, dense400/ [, video/])."""
    config = config or GenerateConfig()
    camera = obj.gb.camera
    with AtomicFolder(Path(out_dir)) as tmp:
        files = rebase_files(write_gt(obj, tmp / "gt"), "../gt/")
        write_scan(obj, tmp / UNIFORM, P.lights_train(camera, config.protocol), files, config)
        write_scan(obj, tmp / DENSE, P.lights_dense(camera, config.protocol), files, config)
        if config.video:
            write_video_scan(obj, tmp / VIDEO, files, config)
    return Path(out_dir)


def generate_scan(seed: int, out_dir, res: int = 256, kind: str = "composed", dense: bool = False,
                  config: GenerateConfig | None = None, index: int = 0) -> Path:
    """Write one self-contained scan folder (with its own ``gt/``) and return it.

    Args:
        seed, index: select the shape and material (the same pair gives the same scan).
        out_dir: the scan folder to create (must not exist; written atomically).
        res: image resolution (overrides ``config.protocol.res``).
        kind: ``"composed"`` or a shipped mesh name (:data:`~mi_svbrdf.synth.shapes.MESHES`).
        dense: the 400 dense lights instead of the 25 training lights.
        config: everything else.
    """
    config = config or GenerateConfig()
    config = replace(config, protocol=replace(config.protocol, res=int(res)))
    obj = make_object(seed, kind, config, index=index)
    camera = obj.gb.camera
    lights = (P.lights_dense if dense else P.lights_train)(camera, config.protocol)
    with AtomicFolder(Path(out_dir)) as tmp:
        files = rebase_files(write_gt(obj, tmp / "gt"), "gt/")
        write_scan(obj, tmp, lights, files, config)
        from mi_svbrdf.io.guard import write_marker
        write_marker(tmp, "generate", {"seed": int(seed), "index": int(index), "kind": kind})
    return Path(out_dir)


def set_objects(name: str = "benchmark") -> list:
    """``(index, kind)`` of every object of a named set (see :data:`SETS`)."""
    if name not in SETS:
        raise ValueError(f"unknown set {name!r} (have: {', '.join(SETS)})")
    n_composed, meshes = SETS[name]
    return [(i, "composed") for i in range(n_composed)] + \
           [(n_composed + j, m) for j, m in enumerate(meshes)]


def is_set_folder(folder) -> bool:
    """True when ``folder`` holds only object folders of a set (``NN_kind``) and leftovers:
    a set written before result markers existed, which ``generate`` may add to."""
    import re
    entries = [p for p in Path(folder).iterdir() if not p.name.startswith(".")]
    return bool(entries) and all(p.is_dir() and re.fullmatch(r"\d{2,}_[A-Za-z0-9_-]+", p.name)
                                 for p in entries)


#: The flag behind each setting a set's marker records (:func:`set_info`), for messages.
SET_FLAGS = {"set": "--set", "seed": "--seed", "res": "--res", "frames": "--png (frame format)",
             "family": "--family", "video": "--video"}


def set_info(name: str, seed: int, config: GenerateConfig) -> dict:
    """The settings of a set that its objects depend on, recorded in the set folder's marker."""
    return {"set": name, "seed": int(seed), "res": int(config.protocol.res), "frames": config.frame_format,
            "family": config.material_family, "video": bool(config.video)}


def check_set_folder(out, info: dict, folders, scans=(UNIFORM, DENSE), flag: str = "--out",
                     read: bool = False) -> None:
    """Refuse (:class:`mi_svbrdf.io.guard.OutputError`) adding to the set folder ``out`` when it
    was made with other settings than ``info`` (its marker, or its objects' resolution and frame
    format), or when an object folder already there is incomplete or broken: objects already
    there are skipped, so a rerun would otherwise mix settings or keep a broken scan. ``flag``: the
    option that named ``out``, for the messages. ``read``: also read every file of the objects already
    there (a truncated frame is found; slower: ``generate`` does it, ``evaluate``'s cells report
    such a file themselves)."""
    from mi_svbrdf.io import guard
    from mi_svbrdf.io.scan import ScanError, load_scan
    out = Path(out)
    if not out.is_dir():
        return
    old = (guard.read_marker(out) or {}).get("info") or {}
    diff = [f"{SET_FLAGS.get(k, k)} {old[k]!r}, now {v!r}" for k, v in info.items() if k in old and old[k] != v]
    if diff:
        raise guard.OutputError(f"{flag} {out}: holds a set made with other settings ({'; '.join(diff)}); "
                                "objects already there are never regenerated: name a new folder, or "
                                "rerun with the set's settings")
    colorspace = {"exr": "linear", "png": "srgb"}.get(info.get("frames"))
    for f in folders:
        f = Path(f)
        if not f.exists():
            continue
        for s in tuple(scans) + ((VIDEO,) if info.get("video") else ()):
            try:
                scan = load_scan(f / s)
                if read:
                    scan.read_all()
            except ScanError as e:
                raise guard.OutputError(f"{flag} {out}: the object {f.name} is incomplete or broken ({e}); "
                                        f"remove {f} and rerun to regenerate it") from None
            got = {"res": scan.camera.width, "frames": {"linear": "exr", "srgb": "png"}[scan.colorspace]}
            if s != VIDEO:
                for k, v in got.items():
                    if k in info and info[k] != v and not (k == "frames" and colorspace is None):
                        raise guard.OutputError(
                            f"{flag} {out}: the object {f.name} was made with {SET_FLAGS[k]} {v!r}, now "
                            f"{info[k]!r}; objects already there are never regenerated: name a new folder, "
                            "or rerun with the set's settings")


def object_files(seed: int, index: int, kind: str, name: str, config: GenerateConfig | None = None) -> dict:
    """The unit of work of a set: object ``index`` as its folder's contents, ``{relative path:
    bytes}`` (rendered into a scratch folder; needs an active variant)."""
    from mi_svbrdf.cluster.folders import pack_folder, scratch_folder
    obj = make_object(seed, kind, config, name=name, index=index)
    with scratch_folder() as tmp:
        generate_object(obj, tmp / name, config)
        return pack_folder(tmp / name)


def generate_objects(items, seed: int, out, config: GenerateConfig | None, executor,
                     variant: str | None = None, threads: int = 0, progress: bool = True) -> list:
    """Generate the ``(index, kind)`` objects missing from ``out`` as units of ``executor``
    (:mod:`mi_svbrdf.cluster.executor`); each folder is written atomically by this process as it
    arrives. Returns the folders; raises :class:`~mi_svbrdf.cluster.executor.UnitsFailed` after
    the others are written when some fail."""
    import functools
    from mi_svbrdf.cluster.executor import Task, UnitsFailed
    from mi_svbrdf.cluster.folders import WRITTEN, write_folder, write_in_worker
    from mi_svbrdf.cluster.worker import run_unit
    out = Path(out)
    folders = [out / f"{index:02d}_{kind}" for index, kind in items]
    gpu = 1 if (variant or "").startswith("cuda") else 0
    # without shipping (in-process, or a shared file system) the unit writes its folder itself
    unit = (lambda f: object_files) if executor.ships_files else \
        (lambda f: functools.partial(write_in_worker, object_files, str(f), None, False))
    tasks = [Task(f.name, run_unit, (unit(f), variant, threads, seed, index, kind, f.name, config),
                  num_cpus=max(threads, 1), num_gpus=gpu)
             for f, (index, kind) in zip(folders, items) if not f.exists()]

    def store(task, outcome):
        if outcome.ok and WRITTEN not in outcome.value:
            write_folder(outcome.value, out / task.key)
    outs = executor.run(tasks, on_done=store, progress=progress, desc="generate", keep_values=False)
    failed = {o.key: o.error for o in outs if not o.ok}
    if failed:
        raise UnitsFailed("objects", failed, len(items))
    return folders


def generate_set(name: str = "benchmark", seed: int = 0, out="data/synth",
                 config: GenerateConfig | None = None, only: int | None = None,
                 progress: bool = True, executor=None, variant: str | None = None,
                 threads: int = 0) -> list:
    """Generate a named set into ``out``; objects already there are skipped (resumable).

    ``only`` limits the run to the set's first ``only`` objects. Returns the object folders.
    Stale temporary folders of an interrupted run are removed first. With an ``executor``
    (e.g. a Ray one) each object is a unit of work run there (see :func:`generate_objects`,
    ``variant``/``threads`` of each unit).
    """
    from tqdm import tqdm
    from mi_svbrdf.io import guard
    config = config or GenerateConfig()
    items = set_objects(name)
    if only is not None:
        if only < 1:
            raise ValueError(f"--only must be >= 1, got {only}")
        items = items[:only]
    out = guard.check_output(out, command="generate", into=True, recognise=is_set_folder)
    info = set_info(name, seed, config)
    check_set_folder(out, info, [out / f"{index:02d}_{kind}" for index, kind in items], read=True)
    out.mkdir(parents=True, exist_ok=True)
    if not (out / guard.MARKER).is_file():
        guard.write_marker(out, "generate", info)
    for stale in [*out.glob(".tmp-*"), *out.glob(".*.tmp-*")]:   # AtomicFolder's and write_folder's
        if stale.is_dir():
            shutil.rmtree(stale, ignore_errors=True)
    if executor is not None:
        return generate_objects(items, seed, out, config, executor, variant, threads, progress)
    done = []
    bar = tqdm(items, desc=f"generate {name}", unit="object", disable=not progress)
    for index, kind in bar:
        folder = out / f"{index:02d}_{kind}"
        bar.set_postfix_str(folder.name)
        if not folder.exists():
            obj = make_object(seed, kind, config, name=folder.name, index=index)
            generate_object(obj, folder, config)
        done.append(folder)
    return done
