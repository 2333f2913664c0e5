"""Training data of the learned initializer: collocated images with ground truth, and their cache.

A sample is one synthetic object (a composed shape, or a shipped mesh under a random rotation)
with a procedural material, seen by a camera at a random distance (±20% around the protocol's 2)
with a random horizontal fov (40-70°). Only the collocated image is rendered (the deferred
renderer, no shadows: with the flash at the camera centre no shadow is visible), at intensity 1,
linear and unclipped; exposure, clipping and 8-bit sRGB quantisation are applied when a batch is
drawn (:func:`augment_batch`), so every epoch sees each sample under another exposure.

Ground truth is stored in the form the network predicts:

- ``normal``: the base normal n_b in the camera frame ``(right, up, towards the camera)``;
- ``depth``: depth along the view axis divided by the camera distance (the relative depth);
- ``diffuse``, ``specular`` (3 channels), ``roughness``; plus the ``mask`` and the full
  ``normal_full`` (n_b ∘ n_d, camera frame) for the normal metric.

Seeds. Sample ``i`` of a pool with ``pool_seed`` uses the generator's own
``object_seeds(pool_seed, i)`` for (shape, material), so pools with ``pool_seed >= 1000`` never meet
the ``benchmark`` set (``generate_set("benchmark", seed=0)`` uses ``object_seeds(0, 0..20)``); see
:func:`benchmark_seed_pairs`. Library code: the caller selects the Mitsuba variant.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mi_svbrdf.io.atomic import atomic_write
from mi_svbrdf.render.camera import Camera

TRAIN_POOL_SEED = 1000
"""Pool seed of the shipped weights' training samples."""
VAL_POOL_SEED = 2000
"""Pool seed of the held-out validation samples (sheets, tests, the model card)."""
#: Keys of a sample's arrays.
KEYS = ("image", "mask", "normal", "normal_full", "depth", "diffuse", "specular", "roughness")


@dataclass
class SampleConfig:
    """How one training sample is drawn and rendered."""

    res: int = 128
    """Image width and height in pixels."""
    distance: float = 2.0
    """Nominal camera distance to the object centre."""
    distance_jitter: float = 0.2
    """Relative jitter of the camera distance (uniform in ``distance · (1 ± jitter)``)."""
    fov_range: tuple = (40.0, 70.0)
    """Range of the horizontal field of view in degrees (uniform)."""
    mesh_prob: float = 0.2
    """Probability that the shape is a shipped mesh (randomly rotated) rather than composed."""
    offset: float = 0.08
    """Random offset of the object centre across the view (scene units, per axis)."""
    subdivisions: int = 4
    """Icosphere subdivision level of the composed shapes' primitives (the generator's 4; 3 is
    4x fewer faces, for quick held-out sets in tests)."""


def benchmark_seed_pairs(n: int = 21, seed: int = 0) -> set:
    """The (shape, material) seed pairs of the ``benchmark`` set's ``n`` objects."""
    from mi_svbrdf.synth.generate import object_seeds
    return {object_seeds(seed, i) for i in range(n)}


def pool_seed_pairs(pool_seed: int, count: int) -> set:
    """The (shape, material) seed pairs of the first ``count`` samples of a pool."""
    from mi_svbrdf.synth.generate import object_seeds
    return {object_seeds(pool_seed, i) for i in range(count)}


def camera_frame(camera: Camera) -> np.ndarray:
    """Rows ``(right, up, towards the camera)`` in world space, a ``(3, 3)`` matrix: ``R @ n_world``
    is the camera-frame normal."""
    left, up, fwd = camera.axes()
    return np.stack([-left, up, -fwd])


def make_sample(pool_seed: int, index: int, config: SampleConfig | None = None) -> dict:
    """Render sample ``index`` of the pool ``pool_seed`` (deterministic; needs a variant).

    Returns a dict of ``float32`` arrays (see the module docstring) plus ``fov`` and
    ``distance`` floats, ``kind`` and ``family`` strings.
    """
    from mi_svbrdf.render import SVBRDFMaps, load_geometry, trace_gbuffer
    from mi_svbrdf.render.geometry import mesh_arrays
    from mi_svbrdf.synth import protocol as P
    from mi_svbrdf.synth.generate import object_seeds
    from mi_svbrdf.synth.materials import generate_material
    from mi_svbrdf.synth.shapes import MESHES, ShapeConfig, random_rotation, load_mesh, random_shape
    import trimesh
    cfg = config or SampleConfig()
    shape_seed, mat_seed = object_seeds(pool_seed, index)
    rng = np.random.default_rng([shape_seed, mat_seed, 0x1A17])
    if rng.random() < cfg.mesh_prob:
        kind = MESHES[int(rng.integers(len(MESHES)))]
        m = load_mesh(kind)
        mesh = trimesh.Trimesh(np.asarray(m.vertices) @ random_rotation(rng).T, m.faces, process=False)
    else:
        kind = "composed"
        mesh = random_shape(shape_seed, ShapeConfig(subdivisions=cfg.subdivisions))
    fov = float(rng.uniform(*cfg.fov_range))
    dist = float(cfg.distance * rng.uniform(1 - cfg.distance_jitter, 1 + cfg.distance_jitter))
    # Keep the apparent size in the protocol's range: the shapes are normalised for fov 60° at
    # distance 2, so a narrower fov or a shorter distance would crop most of them.
    scale = (dist * math.tan(math.radians(fov) / 2)) / (2.0 * math.tan(math.radians(30.0)))
    scale *= float(rng.uniform(0.75, 1.4))
    off = rng.uniform(-cfg.offset, cfg.offset, size=3) * np.array([1.0, 1.0, 0.0])
    mesh = trimesh.Trimesh(np.asarray(mesh.vertices) * scale + off, mesh.faces, process=False)
    camera = Camera(fov, cfg.res, cfg.res, (0.0, 0.0, dist), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0))
    scene = load_geometry(mesh=mesh)
    gb = trace_gbuffer(scene, camera)
    v, f = mesh_arrays(mesh)
    nb = P.smooth_normals(v, f, gb, 60.0)
    material = generate_material(mat_seed, res=cfg.res)
    gt = P.image_space_gt(gb, material, nb)
    maps = SVBRDFMaps.from_images(gb, diffuse=gt["diffuse"], specular=gt["specular"],
                                  roughness=gt["roughness"], detail_normal=gt["detail_normal"],
                                  base_normal=gt["base_normal"])
    from mi_svbrdf.render import DeferredRenderer
    img = DeferredRenderer(scene, gb).render_images(maps, P.collocated_light(camera)[None], 1.0,
                                                    False)[0]
    R = camera_frame(camera)
    mask = gb.mask
    to_cam = lambda n: np.where(mask[..., None], n @ R.T, np.array([0.0, 0.0, 1.0]))
    depth = gb.depth_np() / dist
    return {"image": np.asarray(img, np.float32), "mask": mask.astype(np.float32),
            "normal": to_cam(gt["base_normal"]).astype(np.float32),
            "normal_full": to_cam(gt["normal"]).astype(np.float32),
            "depth": depth.astype(np.float32), "diffuse": gt["diffuse"],
            "specular": gt["specular"], "roughness": gt["roughness"],
            "fov": fov, "distance": dist, "kind": kind, "family": material.family}


# ------------------------------------------------------------------------------------ the cache
def shard_path(cache_dir, pool_seed: int, shard: int) -> Path:
    return Path(cache_dir) / f"pool{pool_seed}_{shard:04d}.npz"


def write_shard(cache_dir, pool_seed: int, shard: int, shard_size: int = 50,
                config: SampleConfig | None = None) -> Path:
    """Render samples ``shard·shard_size …`` of a pool into one ``.npz`` (atomically).

    Arrays are stored as float16 (the image after division by its maximum, kept in ``scale``).
    """
    out = shard_path(cache_dir, pool_seed, shard)
    if out.exists():
        return out
    out.parent.mkdir(parents=True, exist_ok=True)
    samples = [make_sample(pool_seed, shard * shard_size + i, config) for i in range(shard_size)]
    arrays = {}
    for k in KEYS:
        a = np.stack([s[k] for s in samples])
        if k == "image":
            scale = a.reshape(len(a), -1).max(axis=1).astype(np.float32)
            scale = np.maximum(scale, 1e-12)
            a = a / scale[:, None, None, None]
            arrays["scale"] = scale
        arrays[k] = a.astype(np.float16) if k != "mask" else a.astype(np.uint8)
    arrays["fov"] = np.array([s["fov"] for s in samples], np.float32)
    arrays["distance"] = np.array([s["distance"] for s in samples], np.float32)
    arrays["index"] = np.arange(shard * shard_size, (shard + 1) * shard_size)
    return atomic_write(out, lambda tmp: np.savez(tmp, **arrays))


def pool_files(cache_dir, pool_seed: int, check: bool = False) -> list:
    """The cached shard files of a pool, sorted; with ``check``, ``FileNotFoundError`` naming
    the folder when there are none."""
    files = sorted(Path(cache_dir).glob(f"pool{pool_seed}_*.npz"))
    files = [f for f in files if not f.name.endswith(".tmp.npz")]
    if check and not files:
        raise FileNotFoundError(f"{cache_dir}: no cached samples of pool {pool_seed} "
                                f"(run `python -m mi_svbrdf.cli.init_cache` or `mi-svbrdf train-init`)")
    return files


class CacheError(ValueError):
    """A cached shard that cannot be read; the message names the file and what to do."""


def _shard_error(path, why) -> CacheError:
    return CacheError(f"{path}: not a readable sample shard ({why}); delete it and rerun "
                      "`mi-svbrdf train-init` without --no-generate to render it again")


def read_shard(path, arrays: bool = True) -> dict:
    """The arrays of one cached shard (``arrays=False``: only open it and list its arrays, a
    cheap check of a whole cache before any work). Raises :class:`CacheError` naming the file
    when it is truncated, not an ``.npz`` or lacks an array."""
    import zipfile
    import zlib
    try:
        with np.load(path) as z:
            names = set(z.files)
            missing = [k for k in (*KEYS, "index") if k not in names]
            if missing:
                raise _shard_error(path, f"no {', '.join(missing)}")
            return {k: z[k] for k in z.files} if arrays else dict.fromkeys(z.files)
    except CacheError:
        raise
    except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile, zlib.error) as e:
        raise _shard_error(path, " ".join(str(e).split()) or type(e).__name__) from None


def load_pool(cache_dir, pool_seed: int, max_samples: int | None = None) -> dict:
    """All cached shards of a pool, concatenated (``image`` rescaled to linear at intensity 1)."""
    files = pool_files(cache_dir, pool_seed, check=True)
    parts = [read_shard(f) for f in files]
    out = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    if max_samples is not None:
        out = {k: v[:max_samples] for k, v in out.items()}
    return out


# ------------------------------------------------------------------------------- augmentation
def srgb_quantise(x: np.ndarray) -> np.ndarray:
    """Linear [0, 1] → 8-bit sRGB → linear (the round trip of a phone JPEG/PNG, minus JPEG)."""
    from mi_svbrdf.io.exr import linear_to_srgb, srgb_to_linear
    q = np.round(np.clip(linear_to_srgb(np.clip(x, 0, 1).astype(np.float32)), 0, 1) * 255) / 255
    return srgb_to_linear(q.astype(np.float32))


@dataclass
class AugmentConfig:
    """Exposure and quantisation applied to the linear images when a batch is drawn."""

    exposure_range: tuple = (0.35, 1.3)
    """Range (log-uniform) of the object's 99th-percentile value after exposure; above 1 the
    brightest pixels clip."""
    quantise_prob: float = 0.5
    """Probability of the 8-bit sRGB round trip."""
    noise: float = 0.004
    """Standard deviation of additive Gaussian noise (linear) before quantisation."""


def expose(image: np.ndarray, mask: np.ndarray, rng: np.random.Generator,
           config: AugmentConfig, return_intensity: bool = False):
    """One exposed LDR capture ``(H, W, 3)`` of a linear render at intensity 1 (and, with
    ``return_intensity``, the flash intensity it corresponds to)."""
    vals = image[mask > 0.5]
    q = float(np.percentile(vals, 99)) if vals.size else 1.0
    lo, hi = np.log(config.exposure_range[0]), np.log(config.exposure_range[1])
    gain = math.exp(rng.uniform(lo, hi)) / max(q, 1e-12)
    x = image * gain
    if config.noise > 0:
        x = x + rng.normal(0, config.noise * rng.uniform(0, 1), x.shape).astype(np.float32)
    x = np.clip(x, 0, 1)
    if rng.random() < config.quantise_prob:
        x = srgb_quantise(x)
    x = x.astype(np.float32)
    return (x, float(gain)) if return_intensity else x
