"""The appearance scan end to end (paper Sect. 3): key frames → initialisation → light search →
latent stage → per-pixel refinement, and the classic baseline on the same inputs.

:func:`fit_scan` is what ``mi-svbrdf fit`` and the notebooks call. Every stage takes its inputs
explicitly; with a ``state_dir`` each finished stage is saved and the running one checkpointed,
so an interrupted fit resumes where it stopped.
"""
from __future__ import annotations

import sys
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from .. import interrupts
from ..imaging import SaturationRule, area_downsample
from ..io.scan import Scan, ScanError
from ..keyframes import KeyframeConfig
from ..render import Camera, SVBRDFMaps, load_geometry, trace_gbuffer
from ..render.geometry import inside_bounding_box, mesh_arrays, silhouette
from .alpha_check import AlphaCheckConfig
from .common import Checkpoint, CheckpointError, StageRecord, StageResult
from .latent import LatentConfig
from .lights import LightSearchConfig
from .refine import ClassicConfig, RefineConfig
from .specular_search import SpecularSearchConfig


#: Values of :attr:`FitConfig.shadows`.
SHADOW_POLICIES = ("auto", "on", "off")


@dataclass
class FitConfig:
    """Settings of a whole fit (written into ``summary.json``)."""

    init: str = "auto"
    """Initializer: ``geometry`` (the scan's mesh/depth), ``learned`` (the single-image network
    of :mod:`mi_svbrdf.initializers.learned`), ``image`` (the silhouette heuristic), or ``auto`` (geometry when
    the scan has any, else learned)."""
    geometry_from_scan: bool = True
    """When the scan gives a mesh or depth, the renderer traces it even with an initializer that
    estimates its own depth (``learned``, ``image``); False traces the initializer's depth."""
    frames: int | None = None
    """Number of key frames k picked by k-means; None uses every frame."""
    known_lights: bool = False
    """Use the scan's light positions and keep them fixed (Opt_1)."""
    resolution: int | None = None
    """Fit at this width (frames area-downsampled by an integer factor); None: native."""
    distance: float | None = None
    """Camera-to-object distance for the ``image`` initializer (default: the camera's)."""
    prior: str | None = None
    """Auto-encoder weights (default: the shipped ones)."""
    keyframes: KeyframeConfig = field(default_factory=KeyframeConfig)
    """Key-frame selection settings."""
    lights: LightSearchConfig = field(default_factory=LightSearchConfig)
    """Light search settings."""
    latent: LatentConfig = field(default_factory=LatentConfig)
    """Latent stage settings (``iterations=0`` skips it)."""
    refine: RefineConfig = field(default_factory=RefineConfig)
    """Refinement settings (``iterations=0`` skips it)."""
    classic: ClassicConfig = field(default_factory=ClassicConfig)
    """Classic baseline settings (used by ``fit_scan(..., method="classic")``)."""
    collocated_frame: bool = True
    """Also fit the collocated image I_col, as one more frame whose light is known and fixed at
    the camera centre. The paper uses I_col for the initialisation only; in the loss it pins the
    overall brightness of the maps, which otherwise trades off against the distance of the
    unknown lights (I/d²)."""
    specular_search: SpecularSearchConfig = field(default_factory=SpecularSearchConfig)
    """The search of the starting k_s, α and normals after the light search
    (:mod:`mi_svbrdf.fit.specular_search`; ``iterations=0`` keeps the initializer's). Its probes
    and its polish run at most as many iterations as the longest stage of the fit."""
    saturation: float = SaturationRule.linear
    """A frame channel at or above this (linear) value is saturated: clipped by the camera, so
    its true value is only known to be at least this (see ``saturated``);
    :attr:`SaturationRule.linear` of :attr:`saturation_rule`."""
    saturated: str = SaturationRule.mode
    """What the loss does with saturated channels: ``censor`` keeps them as one-sided terms
    (the prediction is penalised only below the threshold), ``drop`` removes their pixels;
    :attr:`SaturationRule.mode` of :attr:`saturation_rule`."""
    shadows: str = "auto"
    """Which geometry casts shadows: ``auto`` (the default) traces shadow rays only against
    geometry the scan gives (its mesh or depth map); a surface that an initializer estimated
    from the image (the silhouette inflation of ``image``, the depth of ``learned``) casts
    none, because its unseen back and its depth errors would invent occluders. ``on``: always;
    ``off``: never."""
    alpha_check: AlphaCheckConfig = field(default_factory=AlphaCheckConfig)
    """The check of which pixels' α the frames decided, after a latent fit's refinement
    (:mod:`mi_svbrdf.fit.alpha_check`; one more refinement, from narrow lobes). It changes no
    map: ``confidence.exr``'s B is 0 where the check found the fitted α unsupported by the frames."""
    torch_threads: int = 1
    """torch intra-op threads of the fit's torch work (the initializer network, the encoder and
    the decoder), restored afterwards. With 1 the maps do not depend on the thread count: oneDNN
    and MKL choose their summation order by the number of threads, so torch with 2 threads gives
    other bytes than with 1. 0 leaves torch's setting (faster on some machines, not repeatable
    across thread counts)."""

    def __post_init__(self):
        if self.shadows not in SHADOW_POLICIES:
            raise ValueError(f"FitConfig.shadows: expected one of {SHADOW_POLICIES}, got {self.shadows!r}")
        try:
            SaturationRule(linear=self.saturation, mode=self.saturated)
        except ValueError as e:
            raise ValueError(f"FitConfig.saturation / FitConfig.saturated: {e}") from None
        r = self.refine
        if r.light_trial < 0 or r.light_trial_polish < 0 or not r.light_trial_z >= 0:
            raise ValueError(f"FitConfig.refine: light_trial and light_trial_polish must be iterations >= 0 and "
                             f"light_trial_z >= 0; got {r.light_trial}, {r.light_trial_polish}, {r.light_trial_z}")
        lat = self.latent
        if lat.coarse_iterations < 0 or int(lat.coarse_factor) != lat.coarse_factor or lat.coarse_factor < 2:
            raise ValueError(f"FitConfig.latent: coarse_iterations must be >= 0 and coarse_factor an integer >= 2; "
                             f"got {lat.coarse_iterations}, {lat.coarse_factor}")
        if lat.decode_bands < 1 or lat.decode_workers < 0:
            raise ValueError(f"FitConfig.latent: decode_bands must be >= 1 and decode_workers >= 0; "
                             f"got {lat.decode_bands}, {lat.decode_workers}")

    @property
    def saturation_rule(self) -> SaturationRule:
        """The saturation rule of this fit (:attr:`saturation`, :attr:`saturated`); the loss, the
        light search, the frame checks and the initializers' saturation mask all use it."""
        return SaturationRule(linear=self.saturation, mode=self.saturated)

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class FitInputs:
    """A scan prepared for fitting: the chosen frames at the fitting resolution."""

    scan: Scan
    """The scan."""
    camera: Camera
    """Capture camera at the fitting resolution."""
    frames: np.ndarray
    """``(N, H, W, 3)`` linear frames."""
    frame_indices: list
    """Indices of the chosen frames in the scan."""
    frame_files: list
    """Their file names (or ``video#i``)."""
    lights_gt: np.ndarray | None
    """Their light positions when the scan knows them."""
    collocated: np.ndarray
    """``(H, W, 3)`` linear I_col."""
    mask: np.ndarray | None
    """Object mask from the scan, if any."""
    factor: int
    """Downsampling factor from the scan's resolution."""
    keyframe_labels: np.ndarray | None = None
    """k-means labels of every scan frame (when key frames were picked)."""


@dataclass
class FitResult:
    """The outcome of a fit, in the capture camera's image space at the fitting resolution."""

    camera: Camera
    """Capture camera at the fitting resolution."""
    mask: np.ndarray
    """``(H, W)`` bool object pixels."""
    maps: dict
    """``diffuse``, ``specular``, ``roughness`` (H, W, 3, replicated), ``normal``,
    ``base_normal``, ``detail_normal``."""
    init_maps: dict
    """The initial maps (same keys), for the Init row."""
    lights: np.ndarray
    """``(N, 3)`` fitted light positions, in frame order."""
    lights_init: np.ndarray
    """``(N, 3)`` light positions after the search (or the known ones)."""
    intensity: float
    """Flash intensity."""
    frame_files: list
    """Files of the fitted frames."""
    frame_indices: list
    """Indices of the fitted frames in the scan."""
    records: list
    """:class:`StageRecord` per optimisation stage."""
    seconds: dict
    """Wall time per stage."""
    geometry: tuple
    """(vertices, faces) of the geometry the renderer traced."""
    frames: np.ndarray
    """``(N, H, W, 3)`` the fitted frames."""
    config: dict
    """The :class:`FitConfig` used."""
    specular_search: dict | None = None
    """The starting-specular search: chosen k_s and α, every candidate's score, and whether it was
    ``reused`` from a stored search with the same inputs (or None without a search)."""
    confidence: np.ndarray | None = None
    """``(H, W, 3)`` how well k_s and α were observed (:func:`mi_svbrdf.fit.confidence.confidence_map`)."""
    alpha_unsupported: np.ndarray | None = None
    """``(H, W)`` bool: the object pixels whose α the check found unsupported (B is 0 there in
    :attr:`confidence`), or None when it did not run."""
    alpha_check: dict | None = None
    """The check of which pixels' α the frames decided (:func:`mi_svbrdf.fit.alpha_check.check_alpha`:
    its narrow start α, the share of unsupported pixels, both fits' summed losses), or None when
    it did not run."""


# ------------------------------------------------------------------------------ inputs
def _check_frames(frames: np.ndarray, files: list, saturation: SaturationRule):
    for i, f in enumerate(frames):
        if not np.isfinite(f).all():
            raise ScanError(f"frame {files[i]}: contains NaN or inf")
        if f.max() <= 1e-6:
            raise ScanError(f"frame {files[i]}: is all black")
        if (f.max(-1) >= saturation.linear).mean() > 0.98:
            raise ScanError(f"frame {files[i]}: is saturated everywhere")


def _check_images(scan: Scan, col, mask):
    """The collocated image is finite and not black; the mask (when the scan has one) holds
    object pixels; the depth (when the scan has one) is finite."""
    name = getattr(scan.collocated, "file", scan.collocated)
    if not np.isfinite(col).all():
        n = int((~np.isfinite(col)).any(-1).sum())
        raise ScanError(f"collocated image {name}: {n} pixels are NaN or inf")
    if float(np.max(col)) <= 1e-6:
        raise ScanError(f"collocated image {name}: is all black")
    if mask is not None and not np.asarray(mask).any():
        raise ScanError(f"mask {scan.mask}: is empty (no object pixel)")
    depth = scan.load_depth()
    if depth is not None and not np.isfinite(depth).all():
        n = int((~np.isfinite(depth)).sum())
        raise ScanError(f"depth {scan.depth}: {n} pixels are NaN or inf")


def resolve_init(scan: Scan, config: FitConfig) -> str:
    """The initializer a fit of ``scan`` runs (``auto`` resolved)."""
    has_geo = scan.mesh is not None or scan.depth is not None
    return ("geometry" if has_geo else "learned") if config.init == "auto" else config.init


def check_init(name: str):
    """The registered initializer ``name`` (:data:`mi_svbrdf.initializers.INITIALIZERS`); an
    unknown name is refused."""
    from ..initializers import INITIALIZERS
    if name not in INITIALIZERS:
        raise ValueError(f"--init {name!r}: unknown initializer; known: auto, {', '.join(sorted(INITIALIZERS))}")
    return INITIALIZERS[name]


def load_weights(scan: Scan, config: FitConfig, method: str = "latent") -> dict:
    """Load every network the fit will use, before its first stage (and in ``fit --check``):
    the prior (``config.prior``) when the latent stage runs, the learned initializer's weights
    when it initialises. Returns ``{"prior": model or None}``; an unreadable file is refused
    naming it."""
    out = {"prior": None}
    if resolve_init(scan, config) == "learned":
        from ..initializers.learned.initializer import get_model
        from ..initializers.learned.model import DEFAULT_WEIGHTS
        try:
            get_model(None)
        except (FileNotFoundError, ValueError):
            raise
        except Exception as e:  # noqa: BLE001 - truncated or foreign weights: name the file
            raise ValueError(f"{DEFAULT_WEIGHTS}: not a readable mi_svbrdf checkpoint of the learned "
                             f"initializer ({type(e).__name__}); reinstall the package or retrain it") from None
    if method == "latent" and config.latent.iterations > 0:
        from ..prior.autoencoder import load_prior
        if config.prior is not None and Path(config.prior).is_dir():
            raise FileNotFoundError(f"--prior {config.prior}: is a folder, not a weights file (.pt)")
        if config.prior is not None and not Path(config.prior).is_file():
            raise FileNotFoundError(f"--prior {config.prior}: file not found")
        out["prior"] = load_prior(config.prior)
    return out


def _check_known_lights(scan: Scan, inputs: FitInputs, mesh=None):
    """Refuse known lights (``--known-lights``) no fit can use: all at one position (the frames
    then differ by nothing the lights explain), or one inside the bounding box of the scan's mesh
    (a flash inside the object lights nothing the camera sees). Names scan.json and the frame."""
    L = np.asarray(inputs.lights_gt, np.float64).reshape(-1, 3)
    if len(L) > 1 and np.ptp(L, axis=0).max() <= 1e-9 * max(1.0, float(np.abs(L).max())):
        raise ScanError(f"{scan.json_path}: --known-lights: every frame's 'light' is at the same position "
                        f"{L[0].tolist()}; the lights of a scan move with the camera: fix the 'light' "
                        "entries or fit without --known-lights")
    v = np.asarray(mesh.vertices, np.float64).reshape(-1, 3) if mesh is not None else np.zeros((0, 3))
    usable = len(v) > 0 and np.isfinite(v).all()
    _warn_lights_behind(scan, L, (v.min(0) + v.max(0)) / 2 if usable else None)
    if not usable:
        return                                          # no mesh, or the mesh's own check names it
    inside = inside_bounding_box(L, v)
    if inside.any():
        i = int(np.flatnonzero(inside)[0])
        frame = inputs.frame_indices[i]
        raise ScanError(f"{scan.json_path}: --known-lights: frames[{frame}].light {L[i].tolist()} lies inside "
                        f"the bounding box of the mesh ({int(inside.sum())} of {len(L)} frames' lights do); a "
                        "flash inside the object lights nothing the camera sees: fix the 'light' entries or "
                        "fit without --known-lights")


#: The least overlap (intersection over union) of a scan's mask with its mesh's silhouette
#: that a fit accepts: the fit starts where both agree and writes the silhouette as the result's
#: mask, so a mask far from the mesh is a mask or a mesh of something else.
MASK_MESH_MIN_IOU = 0.5


def _check_mask_matches_mesh(scan: Scan, inputs: FitInputs, v: np.ndarray, f: np.ndarray):
    """Refuse a scan whose mask and mesh (vertices ``v``, faces ``f``, already checked finite
    and non-empty) describe different objects (their overlap is below :data:`MASK_MESH_MIN_IOU`),
    naming both files and their pixel counts."""
    sil = silhouette(v, f, inputs.camera)
    m = np.asarray(inputs.mask, bool)
    both, either = int((sil & m).sum()), int((sil | m).sum())
    if either and both < MASK_MESH_MIN_IOU * either:
        raise ScanError(f"mask {scan.mask}: {int(m.sum())} object pixels, the silhouette of mesh {scan.mesh} "
                        f"{int(sil.sum())}, {both} in both (overlap {both / either:.0%}, at least "
                        f"{MASK_MESH_MIN_IOU:.0%} needed): the mask and the mesh are of different objects or "
                        "views: fix one of them")


def _warn_lights_behind(scan: Scan, L: np.ndarray, centre=None):
    """Warn (on stderr) about known lights behind the object as the camera sees it: beyond the
    plane through the object's centre (the mesh's bounding-box centre, else the camera's target)
    perpendicular to the view direction. Side and back lights can be meant, so this is no refusal."""
    cam = scan.camera
    origin = np.asarray(cam.origin, np.float64)
    centre = np.asarray(cam.target if centre is None else centre, np.float64)
    view = np.asarray(cam.target, np.float64) - origin
    view /= np.linalg.norm(view)
    behind = (L - centre) @ view > 0
    if behind.any():
        print(f"warning: {scan.json_path}: --known-lights: {int(behind.sum())} of {len(L)} frames' lights lie "
              "behind the object as the camera sees it (they light little of the visible surface); check "
              "the sign of the 'light' entries", file=sys.stderr)


def _warn_distance(scan: Scan, distance):
    """Warn (on stderr) about a ``--distance`` far from the camera's own distance to its target
    (more than 10 times either way): the ``image`` initializer puts the object there, and lights
    found for an object at the wrong scale make the whole fit wrong, not only its scale."""
    if distance is None:
        return
    cam = scan.camera
    own = float(np.linalg.norm(np.asarray(cam.target, np.float64) - np.asarray(cam.origin, np.float64)))
    if own > 0 and not 0.1 <= float(distance) / own <= 10.0:
        print(f"warning: --distance {distance:g} is {float(distance) / own:.3g} times the camera's distance to its "
              f"target in {scan.json_path} ({own:.3g}): the initializer puts the object there, and the fit's maps "
              "and lights follow that scale; check the units", file=sys.stderr)


def preflight(scan: Scan, config: FitConfig, method: str = "latent"):
    """Every check a fit makes before its long work, in the fit's order: the frames (NaN,
    negative, black, saturated; sizes), the collocated image, mask and depth, the mesh, the
    initializer, and the weights it loads. ``fit_scan`` runs it first; ``fit --check`` runs it
    alone. Returns ``(FitInputs, weights)``."""
    inputs = prepare_inputs(scan, config)
    if config.collocated_frame and inputs.collocated.shape != inputs.frames.shape[1:]:
        raise ScanError(f"collocated image: size {inputs.collocated.shape[:2]} does not match the "
                        f"frames' {inputs.frames.shape[1:3]}")
    mesh = scan.load_mesh() if scan.mesh is not None else None
    if mesh is not None:                                 # NaN vertices, no faces: named up front
        v, f = mesh_arrays(mesh, name=f"{scan.json_path}: mesh {scan.path(scan.mesh)}")
    if config.known_lights:
        _check_known_lights(scan, inputs, mesh)
    if mesh is not None and inputs.mask is not None:
        _check_mask_matches_mesh(scan, inputs, v, f)
    if method == "latent" and config.latent.coarse_iterations > 0:
        from .coarse import coarse_resolution
        coarse_resolution(inputs.camera.width, inputs.camera.height, config.latent.coarse_factor)
    name = resolve_init(scan, config)
    _warn_distance(scan, config.distance)
    if check_init(name).needs_geometry and scan.mesh is None and scan.depth is None:
        raise ScanError(f"{scan.json_path}: --init {name} needs a 'mesh' or 'depth' in the scan")
    return inputs, load_weights(scan, config, method)


def prepare_inputs(scan: Scan, config: FitConfig) -> FitInputs:
    """Pick the frames (key frames when ``config.frames`` is set), load and downsample them.

    Raises :class:`ScanError` before any long work for: fewer frames than k, a missing
    collocated image, unreadable frames, all-black or all-saturated frames, known lights asked
    for but absent.
    """
    from ..keyframes import select_keyframes
    if scan.collocated is None:
        raise ScanError(f"{scan.json_path}: the scan has no 'collocated' image (needed to initialise)")
    n = scan.num_frames
    if n == 0:
        raise ScanError(f"{scan.json_path}: the scan has no frames")
    labels = None
    if config.frames is not None and config.frames != n:
        k = int(config.frames)
        if n < k:
            raise ScanError(f"{scan.json_path}: {n} frames, fewer than the k = {k} key frames asked for")
        all_frames = scan.load_frames()
        sel = select_keyframes(all_frames, k=k, config=config.keyframes, mask=scan.load_mask())
        idx = [int(i) for i in sel.indices]
        labels = sel.labels
        frames = all_frames[idx]
        del all_frames
    else:
        idx = list(range(n))
        frames = scan.load_frames()
    files = [scan.frames[i].file if scan.frames else f"{scan.video}#{i}" for i in idx]
    _check_frames(frames, [str(Path(scan.root) / f) if scan.frames else f for f in files], config.saturation_rule)
    lights = scan.lights()
    lights = lights[idx] if lights is not None else None
    if config.known_lights and lights is None:
        raise ScanError(f"{scan.json_path}: --known-lights needs a 'light' for every frame")
    col = scan.load_collocated()
    mask = scan.load_mask()
    _check_images(scan, col, mask)
    factor = 1
    cam = scan.camera
    if config.resolution is not None and config.resolution < cam.width:
        factor = cam.width // int(config.resolution)
        if cam.width % factor or cam.height % factor:
            raise ValueError(f"--res {config.resolution}: the scan's {cam.width}x{cam.height} is not "
                             "an integer multiple")
        frames = area_downsample(frames, factor)
        col = area_downsample(col[None], factor)[0]
        if mask is not None:
            mask = area_downsample(mask[None, ..., None].astype(np.float32), factor)[0, ..., 0] > 0.5
        cam = cam.scaled(cam.width // factor, cam.height // factor)
    return FitInputs(scan=scan, camera=cam, frames=frames.astype(np.float32), frame_indices=idx,
                     frame_files=files, lights_gt=lights, collocated=col, mask=mask, factor=factor,
                     keyframe_labels=labels)


def initialise(inputs: FitInputs, config: FitConfig):
    """(scene, InitResult, geometry arrays, whether the geometry came from the scan) for the
    chosen initializer."""
    from ..render.geometry import depth_to_mesh_arrays
    from ..initializers import INITIALIZERS, InitInputs
    scan, cam = inputs.scan, inputs.camera
    name = resolve_init(scan, config)
    has_geo = scan.mesh is not None or scan.depth is not None
    check_init(name)
    ii = InitInputs(collocated=inputs.collocated, camera=cam, mask=inputs.mask,
                    intensity=scan.intensity, distance=config.distance,
                    saturated=config.saturation_rule.collocated_mask(inputs.collocated))
    if name == "geometry":
        if not has_geo:
            raise ScanError(f"{scan.json_path}: --init geometry needs a 'mesh' or 'depth' in the scan")
        v, f = _scan_geometry(inputs)
        scene = load_geometry(vertices=v, faces=f)
        gb = trace_gbuffer(scene, cam)
        ii.positions = gb.scatter(gb.positions_np())
        ii.normals = gb.scatter(gb.normals_np())
        ii.mask = gb.mask if inputs.mask is None else (gb.mask & inputs.mask)
        res = INITIALIZERS[name](ii)
        from_scan = True
    else:
        res = INITIALIZERS[name](ii)
        from_scan = has_geo and config.geometry_from_scan
        if from_scan:
            v, f = _scan_geometry(inputs)
        else:
            v, f = depth_to_mesh_arrays(res.depth, cam, res.mask)
        scene = load_geometry(vertices=v, faces=f)
    return scene, res, (v, f), from_scan


def _scan_geometry(inputs: FitInputs):
    """(vertices, faces) of the scan's mesh, or of its depth map triangulated."""
    from ..render.geometry import depth_to_mesh_arrays, mesh_arrays
    scan = inputs.scan
    if scan.mesh is not None:
        return mesh_arrays(scan.load_mesh())
    depth = scan.load_depth()
    if inputs.factor > 1:
        depth = area_downsample(depth[None, ..., None], inputs.factor)[0, ..., 0]
    return depth_to_mesh_arrays(depth, inputs.camera, inputs.mask)


def _maps_dict(gb, m: SVBRDFMaps) -> dict:
    from ..model import compose_normal
    import mitsuba as mi
    out = m.to_images(gb)
    n = np.asarray(compose_normal(mi.Vector3f(m.base_normal), mi.Vector3f(m.detail_normal)), np.float32).T
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    out["normal"] = gb.scatter(n)
    return out


def initial_maps(gb, init) -> dict:
    """The image-space maps (plus the composed ``normal``) of an InitResult on the G-buffer."""
    m = SVBRDFMaps.from_images(gb, init.diffuse, init.specular, init.roughness, init.detail_normal,
                               np.where(gb.mask[..., None], init.base_normal, [0, 0, 1.0]))
    return _maps_dict(gb, m)


# ------------------------------------------------------------------------------ stages
def _save_stage(state_dir, name, gb, maps: SVBRDFMaps, lights, intensity, rec: StageRecord | None):
    if state_dir is None:
        return
    arrays = {f"map_{k}": v for k, v in maps.to_arrays().items()}
    arrays.update(lights=np.asarray(lights), intensity=np.float64(intensity))
    if rec is not None:
        arrays.update(losses=np.asarray(rec.losses), rec_lights=np.asarray(rec.lights),
                      seconds=np.float64(rec.seconds))
        if rec.blend is not None:
            import json
            arrays.update(blend=rec.blend, sharing=np.frombuffer(json.dumps(rec.sharing).encode(), np.uint8))
        if rec.light_decision is not None:
            import json
            arrays.update(light_decision=np.frombuffer(json.dumps(rec.light_decision).encode(), np.uint8))
    Checkpoint(Path(state_dir) / f"stage_{name}.npz").save(0, arrays, [])


def _load_stage(state_dir, name):
    if state_dir is None:
        return None
    ck = Checkpoint(Path(state_dir) / f"stage_{name}.npz").load()
    if ck is None:
        return None
    _, a, _ = ck
    try:
        maps = SVBRDFMaps.from_arrays({k[4:]: v for k, v in a.items() if k.startswith("map_")})
        rec = None
        if "losses" in a:
            rec = StageRecord(name, list(a["losses"]), list(a["rec_lights"]), float(a["seconds"]),
                              len(a["losses"]))
            if "blend" in a:
                import json
                rec.blend, rec.sharing = a["blend"], json.loads(a["sharing"].tobytes().decode())
            if "light_decision" in a:
                import json
                rec.light_decision = json.loads(a["light_decision"].tobytes().decode())
        return StageResult(maps, a["lights"], float(a["intensity"]), rec)
    except (KeyError, ValueError, TypeError, RuntimeError) as e:
        raise CheckpointError(f"{Path(state_dir) / f'stage_{name}.npz'}: not a mi_svbrdf checkpoint of this "
                              f"stage ({type(e).__name__}: {e}); pass --restart to start over") from None


def fit_scan(scan: Scan, config: FitConfig | None = None, progress: bool = True,
             state_dir=None, method: str = "latent", start_cache=None) -> FitResult:
    """Fit a scan. ``method`` is ``latent`` (the paper's pipeline) or ``classic`` (eq. 6).

    With ``state_dir``, finished stages and checkpoints are kept there and reused on a rerun
    (the specular start search too). ``start_cache``: a folder of specular start searches shared
    between fits (:mod:`mi_svbrdf.fit.start_cache`): a fit whose search has exactly the inputs of
    one stored there reuses it, bit for bit, and stores its own otherwise (default: ``state_dir``).
    """
    from ..threads import torch_threads
    cfg = config or FitConfig()
    with torch_threads(cfg.torch_threads):
        return _fit_scan(scan, cfg, progress, state_dir, method,
                         start_cache if start_cache is not None else state_dir)


def _fit_scan(scan: Scan, cfg: FitConfig, progress: bool, state_dir, method: str, start_cache) -> FitResult:
    from .problem import build_problem
    from .lights import search_lights
    from .refine import classic, refine
    if method not in ("latent", "classic"):
        raise ValueError(f"method must be 'latent' or 'classic', got {method!r}")
    seconds = {}
    t = time.time()
    inputs, weights = preflight(scan, cfg, method)     # every check and every network, first
    seconds["load"] = time.time() - t
    t = time.time()
    scene, init, geometry, from_scan = initialise(inputs, cfg)
    shadows = cfg.shadows == "on" or (cfg.shadows == "auto" and from_scan)
    seconds["init"] = time.time() - t
    interrupts.check()                  # a Ctrl-C that an import swallowed (between stages)
    n_frames = len(inputs.frames)
    images, fixed = inputs.frames, None
    if cfg.collocated_frame:
        if inputs.collocated.shape != inputs.frames.shape[1:]:
            raise ScanError(f"collocated image: size {inputs.collocated.shape[:2]} does not match the "
                            f"frames' {inputs.frames.shape[1:3]}")
        images = np.concatenate([inputs.frames, inputs.collocated[None]], 0)
        fixed = np.arange(n_frames + 1) == n_frames
    problem = build_problem(scene, inputs.camera, images, init.intensity,
                            intensity_known=scan.intensity is not None, fixed_lights=fixed,
                            saturation=cfg.saturation_rule, cast_shadows=shadows)
    gb = problem.gbuffer
    init_maps = initial_maps(gb, init)
    maps0 = problem.maps_from_images(init_maps)
    coarse = None
    if method == "latent" and cfg.latent.coarse_iterations > 0:
        coarse = _coarse_fit(scan, cfg, inputs, progress, state_dir, start_cache)
    # ---- lights
    t = time.time()
    if coarse is not None:
        lights0 = coarse.lights_init                 # the coarse fit searched them
    elif cfg.known_lights:
        lights0 = np.asarray(inputs.lights_gt, np.float64)
    else:
        st = _load_stage(state_dir, "lights")
        if st is not None:
            lights0 = st.lights
        else:
            lights0 = search_lights(scene, inputs.camera, inputs.frames, init_maps, init.intensity,
                                    replace(cfg.lights, shadows=cfg.lights.shadows and shadows),
                                    saturation=cfg.saturation_rule).lights
            _save_stage(state_dir, "lights", gb, maps0, lights0, init.intensity, None)
    if coarse is None:
        seconds["light_search"] = time.time() - t
    interrupts.check()
    records = []
    maps, lights, intensity = maps0, lights0, init.intensity
    if coarse is not None:                           # the coarse fit's lights, intensity and records
        lights, intensity = coarse.lights, coarse.intensity
        for rec in coarse.records:
            rec.name = f"{rec.name}_coarse"
            records.append(rec)
        seconds.update({f"coarse_{k}": v for k, v in coarse.seconds.items()})
    if cfg.collocated_frame:
        lights = np.concatenate([np.asarray(lights, np.float64),
                                 np.asarray(inputs.camera.origin, np.float64)[None]], 0)
    # ---- the starting k_s and α (a try-and-compare search, like the lights')
    start_maps, search, after_latent = init_maps, None, None
    unsupported, alpha_check = None, None
    # a probe never runs longer than the stages it prepares
    stages = (cfg.latent.iterations, cfg.refine.iterations) if method == "latent" else (cfg.classic.iterations,)
    probe = 0 if coarse is not None else min(cfg.specular_search.iterations, max(stages))
    reused = False
    if coarse is not None:                           # its maps, upsampled, are the start
        from .coarse import upsample_maps
        start_maps = upsample_maps(coarse.maps, coarse.init_maps, coarse.mask, init_maps, gb.mask)
        maps = problem.maps_from_images(start_maps)
    if probe > 0:
        from .specular_search import search_specular
        t = time.time()
        sc = replace(cfg.specular_search, iterations=probe,
                     polish=min(cfg.specular_search.polish, max(stages)),
                     decision_polish=min(cfg.specular_search.decision_polish, max(stages)),
                     all_frames_polish=min(cfg.specular_search.all_frames_polish, max(stages)))
        from .start_cache import StartCache, load_search, save_search, search_key
        cache = key = None
        own = None if state_dir is None else Path(state_dir) / "stage_specular_search.npz"
        if own is not None:             # this fit's own search: reused as its other stages are,
            search = load_search(own)   # whatever code saved it (a resume checks the settings)
        if search is None and start_cache is not None:
            cache = StartCache(start_cache)
            key = search_key(problem, maps0, lights, init.intensity, sc, cfg.known_lights, geometry)
            search = cache.load(key)
        reused = search is not None
        if search is None:
            search = search_specular(problem, maps0, lights, init.intensity, sc, known_lights=cfg.known_lights)
            if cache is not None:
                try:                    # a store that cannot be written (a Ray node without the
                    cache.store(key, search)        # driver's folder) costs only the reuse
                except OSError as e:
                    print(f"warning: the specular start search was not stored in {start_cache} "
                          f"({type(e).__name__}: {e}); later fits compute it again", file=sys.stderr)
        if own is not None and not own.is_file():
            save_search(own, search, key or "")
        maps = search.maps
        kept = ("diffuse", "specular", "roughness") + \
            (("base_normal", "detail_normal") if cfg.specular_search.keep_normals else ())
        start_maps = dict(init_maps, **{k: v for k, v in maps.to_images(gb).items() if k in kept})
        seconds["specular_search"] = time.time() - t
        interrupts.check()
    opt_lights = not cfg.known_lights
    opt_I = scan.intensity is None
    ck = lambda name: Checkpoint(Path(state_dir) / f"ckpt_{name}.npz") if state_dir is not None else None
    # a stage's settings as it runs them: lights and intensity free only where they are unknown
    effective = lambda settings: replace(settings, optimize_lights=opt_lights and settings.optimize_lights,
                                         optimize_intensity=opt_I)

    def stage(name, run, settings):
        """Run one stage, or reuse its result from ``state_dir``; ``settings`` is its config."""
        nonlocal maps, lights, intensity
        t = time.time()
        st = _load_stage(state_dir, name)
        if st is None:
            st = run(effective(settings), ck(name))
            _save_stage(state_dir, name, gb, st.maps, st.lights, st.intensity, st.record)
        maps, lights, intensity = st.maps, st.lights, st.intensity
        records.append(st.record)
        seconds[name] = time.time() - t

    if method == "latent":
        if cfg.latent.iterations > 0:
            from .latent import latent_stage

            def run_latent(c, checkpoint):
                return latent_stage(problem, weights["prior"], start_maps, lights, c, progress, checkpoint)
            stage("latent", run_latent, cfg.latent)
        sc = cfg.specular_search
        if sc.scale_after_latent and sc.scale_trials and cfg.refine.iterations > 0 and search is not None:
            from .specular_search import scale_after_latent
            t = time.time()
            maps, after_latent = scale_after_latent(problem, maps, lights, intensity, effective(cfg.refine), sc,
                                                    cfg.known_lights)
            seconds["scale_trials"] = time.time() - t
            interrupts.check()
        if cfg.refine.iterations > 0:
            rc, decision = cfg.refine, None
            saved = state_dir is not None and (Path(state_dir) / "stage_refine.npz").is_file()
            if rc.light_trial > 0 and opt_lights and rc.optimize_lights and not saved:   # a saved stage has it
                from .refine import decide_light_motion
                t = time.time()
                # (a trial never runs longer than the refinement it decides)
                trial = replace(rc, optimize_intensity=opt_I, light_trial=min(rc.light_trial, rc.iterations))
                move, decision = decide_light_motion(problem, maps, lights, trial, sc.held_back, intensity=intensity)
                rc = replace(rc, optimize_lights=move)
                seconds["light_decision"] = time.time() - t
                interrupts.check()

            def run_refine(c, checkpoint):
                st = refine(problem, maps, lights, c, progress, checkpoint, intensity=intensity)
                st.record.light_decision = decision
                return st
            start = (maps, lights, intensity)
            stage("refine", run_refine, rc)
            if cfg.alpha_check.enabled:
                t = time.time()
                fitted = StageResult(maps, lights, intensity, records[-1])
                unsupported, alpha_check = _alpha_check(problem, start, fitted, effective(rc), cfg.alpha_check,
                                                        progress, state_dir, gb)
                seconds["alpha_check"] = time.time() - t
                interrupts.check()
    else:
        stage("classic", lambda c, checkpoint: classic(problem, maps, lights, c, progress, checkpoint),
              cfg.classic)
    from .confidence import confidence_map
    blend = next((r.blend for r in reversed(records) if r.blend is not None), None)
    confidence = confidence_map(problem.renderer, maps, lights, blend, shadows=shadows, unsupported=unsupported)
    lights = np.asarray(lights, np.float64)[:n_frames]          # without the collocated flash
    for rec in records:
        rec.lights = [np.asarray(x)[:n_frames] for x in rec.lights]
    return FitResult(camera=inputs.camera, mask=gb.mask.copy(), maps=_maps_dict(gb, maps),
                     init_maps=init_maps, lights=np.asarray(lights, np.float64),
                     lights_init=np.asarray(lights0, np.float64), intensity=float(intensity),
                     frame_files=inputs.frame_files, frame_indices=inputs.frame_indices,
                     records=records, seconds=seconds, geometry=geometry, frames=inputs.frames,
                     config=cfg.to_dict(), confidence=confidence,
                     specular_search=_search_summary(search, reused, after_latent, coarse), alpha_check=alpha_check,
                     alpha_unsupported=None if unsupported is None else gb.scatter(unsupported, fill=False))


def _alpha_check(problem, start: tuple, fit: StageResult, rc, config: AlphaCheckConfig, progress: bool, state_dir, gb):
    """:func:`mi_svbrdf.fit.alpha_check.check_alpha` after the refinement ``fit``: the refinement
    ``rc`` (with the light motion the fit's refinement had) run again from ``start`` (maps,
    lights, intensity) with narrow lobes; its result is a stage of ``state_dir``, so a resumed fit
    reuses it."""
    from .alpha_check import check_alpha, narrow_start
    from .refine import refine
    dec = fit.record.light_decision if fit.record is not None else None
    rc = replace(rc, optimize_lights=rc.optimize_lights and (dec is None or dec.get("lights") != "held"))
    narrow = _load_stage(state_dir, "alpha_check")
    if narrow is None:
        maps, lights, intensity = start
        ck = Checkpoint(Path(state_dir) / "ckpt_alpha_check.npz") if state_dir is not None else None
        narrow = refine(problem, narrow_start(maps, config.alpha), lights, rc, progress, ck, intensity=intensity,
                        name="alpha_check")
        _save_stage(state_dir, "alpha_check", gb, narrow.maps, narrow.lights, narrow.intensity, None)
    return check_alpha(problem, fit, narrow, config)


def _search_summary(search, reused: bool, after_latent, coarse) -> dict | None:
    """:attr:`FitResult.specular_search`: the search's summary, or the coarse fit's (marked with
    its resolution) when a coarse fit ran it."""
    if coarse is not None:
        return None if coarse.specular_search is None else dict(coarse.specular_search,
                                                                 resolution=int(coarse.camera.width))
    if search is None:
        return None
    extra = {} if after_latent is None else {"scale_after_latent": after_latent}
    return dict(search.summary(), reused=reused, **extra)


def _coarse_fit(scan: Scan, cfg: FitConfig, inputs: FitInputs, progress: bool, state_dir, start_cache) -> FitResult:
    """The coarse fit of ``cfg.latent.coarse_iterations`` (:mod:`mi_svbrdf.fit.coarse`), at
    1/``coarse_factor`` of ``inputs``' width; its stages are kept in ``state_dir/coarse``."""
    from .coarse import coarse_config, coarse_resolution
    width = coarse_resolution(inputs.camera.width, inputs.camera.height, cfg.latent.coarse_factor)
    sub = None if state_dir is None else Path(state_dir) / "coarse"
    if sub is not None:
        sub.mkdir(parents=True, exist_ok=True)
    # a start cache of its own unless the caller shares one between fits (not just the state folder)
    own = start_cache is None or (state_dir is not None and Path(start_cache) == Path(state_dir))
    return _fit_scan(scan, coarse_config(cfg, width), progress, sub, "latent", sub if own else start_cache)
