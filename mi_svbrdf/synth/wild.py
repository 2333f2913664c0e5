"""The ``wild`` evaluation set: scans unlike the benchmark's, for judging how the method holds up
on data it was not developed on. It is never tuned on.

Every object differs from the benchmark in at least two of:

* **material**: a glossy dielectric (α 0.03–0.1) whose α pattern k_d does not show, a coloured
  metal (k_d ≈ 0.02) with its own α pattern, or a material of the compositional generator
  (:func:`mi_svbrdf.synth.composed.generate_composed`, seeds far from every training seed), none of
  them one of the prior's 8 training families;
* **shape**: a sphere, a torus, or a composed shape of a seed no benchmark object uses;
* **capture geometry**: a long lens with far lights (fov 10°, lights up to 40° off axis, as in
  DiLiGenT), a phone at arm's length (fov 65°, the flashlight within 0.6 of the camera), or a
  small object in a wide frame;
* **light transport**: frames path-traced by Mitsuba's ``path`` integrator (inter-reflections,
  cast shadows, pixel-area sampling) instead of the deferred renderer the fit uses.

Objects are written in the benchmark's folder layout (``gt/``, ``uniform25/``), so
:mod:`mi_svbrdf.evaluation.table1` scores them like any other.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from mi_svbrdf.synth import protocol as P


@dataclass(frozen=True)
class Capture:
    """Camera and light layout of a wild object (the object is normalised as in the benchmark:
    it covers 45% of a 60° frame at distance 2)."""

    fov_deg: float
    """Horizontal field of view in degrees."""
    distance: float
    """Camera-to-object distance."""
    square: float
    """Side of the square of light positions around the camera."""


#: The capture geometries of the set.
CAPTURES = {
    "standard": Capture(60.0, 2.0, 2.0),
    # the object fills the frame as at 60°/2; lights on a 22-wide square 13.2 away: up to 40°
    # off the view axis at the edges' middles, 50° at the corners
    "long_lens": Capture(10.0, 13.2, 22.0),
    "phone": Capture(65.0, 1.5, 1.2),
    "small": Capture(60.0, 5.0, 4.0),
}


@dataclass(frozen=True)
class WildSpec:
    """One object of the set."""

    name: str
    """Folder name."""
    shape: str
    """``sphere``, ``torus`` or ``composed:<seed>``."""
    material: str
    """``glossy:<seed>``, ``metal:<seed>`` or ``composed:<seed>``."""
    capture: str
    """A key of :data:`CAPTURES`."""
    path_traced: bool
    """Render the frames with Mitsuba's ``path`` integrator (else the deferred renderer)."""


#: The objects of the set, in order.
WILD = (
    WildSpec("00_sphere_glossy_longlens", "sphere", "glossy:1", "long_lens", False),
    WildSpec("01_composed_glossy_path", "composed:90101", "glossy:2", "standard", True),
    WildSpec("02_composed_composed_path", "composed:90102", "composed:990102", "standard", True),
    WildSpec("03_composed_metal_phone", "composed:90103", "metal:3", "phone", False),
    WildSpec("04_composed_composed_small", "composed:90104", "composed:990104", "small", False),
    WildSpec("05_torus_metal_path", "torus", "metal:4", "standard", True),
)

#: Samples per pixel of the path-traced frames, and the path length (3: one inter-reflection).
PATH_SPP, PATH_MAX_DEPTH = 64, 3


# ------------------------------------------------------------------------------- materials
def _alpha_pattern(rng, res: int, lo: float, hi: float) -> np.ndarray:
    """An α map in [lo, hi] from its own noise and stripes (independent of k_d)."""
    from mi_svbrdf.synth.materials import fbm, smoothstep
    u, v = np.meshgrid(np.linspace(0, 1, res), np.linspace(0, 1, res))
    theta = rng.uniform(0, np.pi)
    stripes = 0.5 + 0.5 * np.sin(2 * np.pi * rng.uniform(2.0, 4.0) * (np.cos(theta) * u + np.sin(theta) * v))
    t = smoothstep(0.6 * stripes + 0.4 * (0.5 + 0.5 * fbm(rng, res, base=3.0)), 0.3, 0.7)
    return (lo * (hi / lo) ** t).astype(np.float32)            # log-uniform between lo and hi


def wild_material(kind: str, res: int):
    """The :class:`~mi_svbrdf.synth.materials.Material` of a :attr:`WildSpec.material`."""
    from mi_svbrdf.synth.materials import fbm, finish_layer, hsv
    name, _, seed = kind.partition(":")
    seed = int(seed)
    if name == "composed":
        from mi_svbrdf.synth.composed import generate_composed
        return generate_composed(seed, res=res)
    rng = np.random.default_rng([seed, 0x3117D])
    height = fbm(rng, res, base=6.0)
    if name == "glossy":
        t = 0.5 + 0.5 * fbm(rng, res, base=4.0)
        a, b = hsv(rng.random(), 0.7, 0.7), hsv(rng.random(), 0.5, 0.35)
        kd = a + (b - a) * t[..., None]
        ks = np.full((res, res, 3), rng.uniform(0.04, 0.08), np.float32)
        alpha = _alpha_pattern(rng, res, 0.03, 0.1)
        return finish_layer(kd, ks, alpha, height, 0.03, "wild:glossy")
    if name == "metal":
        base = np.asarray([(0.95, 0.64, 0.54), (1.0, 0.78, 0.34), (0.56, 0.57, 0.58)][seed % 3], np.float32)
        t = 0.5 + 0.5 * fbm(rng, res, base=3.0)
        ks = base * (0.75 + 0.2 * t[..., None])
        kd = np.full((res, res, 3), 0.02, np.float32)
        alpha = _alpha_pattern(rng, res, 0.08, 0.4)
        return finish_layer(kd, ks, alpha, height, 0.02, "wild:metal")
    raise ValueError(f"wild material: expected glossy:, metal: or composed:<seed>, got {kind!r}")


def wild_mesh(shape: str):
    """The normalised ``trimesh.Trimesh`` of a :attr:`WildSpec.shape`."""
    import trimesh
    from mi_svbrdf.synth.shapes import normalize_mesh, random_shape
    if shape == "sphere":
        return normalize_mesh(trimesh.creation.icosphere(subdivisions=5))
    if shape == "torus":
        m = trimesh.creation.torus(major_radius=1.0, minor_radius=0.42, major_sections=96, minor_sections=48)
        m.apply_transform(trimesh.transformations.rotation_matrix(np.radians(55.0), [1, 0, 0]))
        return normalize_mesh(m)
    name, _, seed = shape.partition(":")
    if name == "composed":
        return random_shape(int(seed))
    raise ValueError(f"wild shape: expected sphere, torus or composed:<seed>, got {shape!r}")


# ------------------------------------------------------------------------------- objects
def make_wild_object(spec: WildSpec, res: int = 128):
    """The :class:`~mi_svbrdf.synth.generate.SynthObject` of ``spec`` and its generation config."""
    from mi_svbrdf.render import SVBRDFMaps, load_geometry, trace_gbuffer
    from mi_svbrdf.render.geometry import mesh_arrays
    from mi_svbrdf.synth.generate import GenerateConfig, SynthObject, exposure_intensity, render
    cap = CAPTURES[spec.capture]
    config = GenerateConfig(protocol=P.ProtocolConfig(res=int(res), fov_deg=cap.fov_deg, distance=cap.distance,
                                                      square=cap.square))
    mesh = wild_mesh(spec.shape)
    camera = P.capture_camera(config.protocol)
    scene = load_geometry(mesh=mesh)
    gb = trace_gbuffer(scene, camera)
    v, f = mesh_arrays(mesh)
    nb = P.smooth_normals(v, f, gb, config.protocol.max_smooth_angle)
    material = wild_material(spec.material, int(res))
    gt = P.image_space_gt(gb, material, nb)
    maps = SVBRDFMaps.from_images(gb, diffuse=gt["diffuse"], specular=gt["specular"], roughness=gt["roughness"],
                                  detail_normal=gt["detail_normal"], base_normal=gt["base_normal"])
    obj = SynthObject(name=spec.name, kind=spec.shape, seed=0, family=material.family, mesh=mesh, scene=scene,
                      gb=gb, gt=gt, maps=maps, intensity=1.0)
    col = render(obj, P.collocated_light(camera)[None], intensity=1.0, config=config)[0]
    obj.intensity = exposure_intensity(col, gb.mask, config.exposure, config.exposure_percentile)
    return obj, config


def path_trace(obj, lights: np.ndarray, intensity: float | None = None, spp: int = PATH_SPP,
               max_depth: int = PATH_MAX_DEPTH, seed: int = 0) -> np.ndarray:
    """Frames ``(N, H, W, 3)`` of ``obj`` under point ``lights`` by Mitsuba's ``path``
    integrator, with the ``svbrdf`` BSDF reading the true maps through the capture camera."""
    import mitsuba as mi
    from mi_svbrdf.render.geometry import mesh_arrays, mitsuba_mesh
    cam = obj.gb.camera
    intensity = obj.intensity if intensity is None else intensity
    gt = obj.gt
    tex = lambda a: {"type": "bitmap", "bitmap": mi.Bitmap(np.ascontiguousarray(a, np.float32)), "raw": True,
                     "filter_type": "nearest"}
    bsdf = mi.load_dict({
        "type": "svbrdf", "diffuse": tex(gt["diffuse"]), "specular": tex(gt["specular"]),
        "roughness": tex(np.repeat(gt["roughness"][..., None], 3, -1)), "detail_normal": tex(gt["detail_normal"]),
        "base_normal": tex(gt["base_normal"]),
        "camera_to_world": mi.ScalarTransform4f().look_at(origin=list(cam.origin), target=list(cam.target),
                                                          up=list(cam.up)),
        "camera_fov": cam.fov_deg})
    v, f = mesh_arrays(obj.mesh)
    shape = mitsuba_mesh(v, f, "object", bsdf)
    out = []
    for i, light in enumerate(np.asarray(lights, np.float64).reshape(-1, 3)):
        scene = mi.load_dict({"type": "scene", "integrator": {"type": "path", "max_depth": int(max_depth)},
                              "sensor": cam.to_sensor_dict(spp=spp), "object": shape,
                              "light": {"type": "point", "position": [float(x) for x in light],
                                        "intensity": {"type": "rgb", "value": [float(intensity)] * 3}}})
        out.append(np.asarray(mi.render(scene, seed=seed + i), np.float32))
    return np.stack(out)


def generate_wild_object(spec: WildSpec, out_dir, res: int = 128) -> Path:
    """Write the object folder of ``spec`` (``gt/`` and ``uniform25/``) atomically."""
    from mi_svbrdf.synth import generate as G
    obj, config = make_wild_object(spec, res)
    if spec.path_traced:
        config = replace(config, renderer=lambda o, lights, intensity=None: path_trace(o, lights, intensity))
    camera = obj.gb.camera
    with G.AtomicFolder(Path(out_dir)) as tmp:
        files = G.rebase_files(G.write_gt(obj, tmp / "gt"), "../gt/")
        G.write_scan(obj, tmp / G.UNIFORM, P.lights_train(camera, config.protocol), files, config)
    return Path(out_dir)


def _generate_wild_unit(index: int, out_dir: str, res: int) -> str:
    """One unit of :func:`generate_wild_objects` (top level, so that a worker process can run it)."""
    return str(generate_wild_object(WILD[int(index)], out_dir, res))


def generate_wild_objects(out, res: int = 128, objects=None, executor=None, variant: str | None = None,
                          threads: int = 0, progress: bool = True) -> list:
    """Write the objects of :data:`WILD` (``objects``: indices, None: all) missing from ``out``
    (resumable; each folder atomic); returns the chosen folders.

    Each missing object is a unit of ``executor`` (:mod:`mi_svbrdf.cluster.executor`; default
    in-process; a local one, not one that ships files), run with ``variant``/``threads``;
    failures are raised after the others are written."""
    from mi_svbrdf.io import guard
    from mi_svbrdf.synth import generate as G
    out = Path(out)
    G.check_set_folder(out, {"set": "wild", "res": int(res)}, [out / spec.name for spec in WILD],
                       scans=(G.UNIFORM,))
    out.mkdir(parents=True, exist_ok=True)
    if not (out / guard.MARKER).is_file():
        guard.write_marker(out, "generate", {"set": "wild", "res": int(res)})
    chosen = list(range(len(WILD))) if objects is None else [int(i) for i in objects]
    folders = [out / WILD[i].name for i in chosen]
    missing = [(i, f) for i, f in zip(chosen, folders) if not f.exists()]
    from mi_svbrdf.cluster.executor import InProcessExecutor, Task, UnitsFailed
    from mi_svbrdf.cluster.worker import run_unit
    executor = executor or InProcessExecutor()
    if executor.ships_files:
        raise ValueError("generate_wild_objects: the executor must see this machine's files (no Ray)")
    tasks = [Task(f.name, run_unit, (_generate_wild_unit, variant, threads, i, str(f), int(res)),
                  num_cpus=max(threads, 1)) for i, f in missing]
    outs = executor.run(tasks, progress=progress and bool(tasks), desc="generate wild", keep_values=False)
    failed = {o.key: o.error for o in outs if not o.ok}
    if failed:
        raise UnitsFailed("wild objects", failed, len(tasks))
    return folders


def generate_wild(out, res: int = 128, progress: bool = True, executor=None, variant: str | None = None,
                  threads: int = 0) -> list:
    """Write every object of :data:`WILD` missing from ``out`` (:func:`generate_wild_objects`);
    returns the folders."""
    return generate_wild_objects(out, res, None, executor, variant, threads, progress)
