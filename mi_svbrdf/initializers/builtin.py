"""Stage 1 of the fit: initial geometry and SVBRDF from the collocated image I_col (Sect. 3.3).

Initializers are pluggable and registered by name in :data:`INITIALIZERS`:

``geometry``
    The scan gives geometry (a mesh traced into a G-buffer, or a depth map): positions and base
    normals come from it, k_d from I_col.
``image``
    The scan gives no geometry. The object mask comes from I_col (threshold + largest connected
    component) unless one is given; a rough depth is built by *inflating the silhouette*; base
    normals are derived from that depth through the camera; k_d comes from I_col.
``learned``
    a network trained on synthetic scans (:mod:`mi_svbrdf.initializers.learned`), registered
    with :func:`register_initializer`.

Every initializer returns an :class:`InitResult` with the maps in the capture camera's image space
(world-space normals, see the scan format). k_d is I_col divided by the collocated shading of the
base normal: with the flash at the camera centre, a Lambertian pixel is
``I_col = k_d/π · I · (n·v) / d²`` (``v`` towards the camera, ``d`` the camera distance of the
point), so ``k_d = π d² I_col / (I · max(n·v, min_cos))``, clipped to [0, 1]. The flash intensity
``I`` is the scan's when known; otherwise it is *estimated by assuming a median albedo*: over the
well-lit, unsaturated mask pixels (``n·v ≥ intensity_min_cos``) the median luminance of
``π d² I_col / (n·v)`` equals ``I · median(k_d)``, and ``median(k_d)`` is taken to be
:attr:`MaterialInitConfig.median_albedo`. α and k_s start as constants.

The inflation. With ``u`` the solution of ``−∇²u = 1`` inside the mask, ``u = 0`` on the
silhouette, the height ``h = sqrt(4u)`` (in pixels) is *exactly* a hemisphere ``sqrt(R² − r²)``
for a disc of radius ``R``; for any silhouette it rises from 0 with an infinite slope, so the
silhouette border is at a grazing angle. Where the mask touches the image frame the object is cut
off, not bounded, so the frame is a zero-flux (Neumann) boundary there. The height becomes a depth
along the view axis ``z = z_b (1 − relief · k · h)`` with ``k = 2 tan(fov/2) / W`` (world size of
a pixel at unit depth), and ``z_b`` (the silhouette's depth) is chosen so the mean depth over the
mask is the camera distance (or a given one).

Example::

    res = initialize("image", InitInputs(collocated, camera, mask=mask))
    res.base_normal, res.diffuse, res.intensity
    v, f = depth_to_mesh_arrays(res.depth, camera, res.mask)   # geometry the renderer can trace
    # (mi_svbrdf.render.geometry.depth_to_mesh_arrays)
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from ..imaging import SaturationRule, luminance
from ..render.camera import Camera
from ..segment import fill_holes, largest_component, mask_from_collocated  # noqa: F401  (re-exported)



# ======================================================================================= configs
@dataclass
class MaterialInitConfig:
    """How every initializer turns I_col into the initial SVBRDF (shared settings).

    The constant defaults are the medians/means of the procedural materials of
    :mod:`mi_svbrdf.synth.materials` (40 materials, seeds 1000-1039, 64²: k_s mean 0.166 and
    median 0.108, α mean 0.43, median k_d luminance 0.27), rounded.
    """

    median_albedo: float = 0.3
    """Assumed median luminance of k_d over the object, used to estimate the flash intensity when
    it is unknown."""
    min_cos: float = 0.1
    """Floor of ``n·v`` in the k_d division (grazing pixels would otherwise explode)."""
    intensity_min_cos: float = 0.5
    """Only pixels with ``n·v`` at least this take part in the intensity estimate."""
    specular: float = 0.1
    """Initial constant k_s (all three channels)."""
    roughness: float = 0.4
    """Initial constant GGX α."""
    saturation_level: float = SaturationRule().collocated_linear
    """A linear I_col value at or above this in any channel counts as saturated
    (:attr:`SaturationRule.collocated_linear`); used when the caller passes no saturation mask
    (a fit passes its rule's :meth:`SaturationRule.collocated_mask`)."""
    inpaint_saturated: bool = True
    """Fill k_d at saturated pixels (flash highlights clipped to white) from their surroundings
    (``cv2.inpaint``) rather than keeping the clipped value."""

    def __post_init__(self):
        if not 0.0 < float(self.median_albedo) <= 1.0:
            raise ValueError(f"median_albedo must be in (0, 1], got {self.median_albedo}")
        if not 0.0 < float(self.min_cos) <= 1.0:
            raise ValueError(f"min_cos must be in (0, 1], got {self.min_cos}")
        if not 0.0 <= float(self.specular) <= 1.0:
            raise ValueError(f"specular must be in [0, 1], got {self.specular}")
        if not 0.0 < float(self.roughness) <= 1.0:
            raise ValueError(f"roughness must be in (0, 1], got {self.roughness}")


@dataclass
class GeometryInitConfig(MaterialInitConfig):
    """Settings of the ``geometry`` initializer (only the shared material settings so far)."""


@dataclass
class ImageInitConfig(MaterialInitConfig):
    """Settings of the ``image`` initializer (mask, inflation, depth) plus the material ones."""

    mask_threshold: float | None = None
    """Linear luminance above which an I_col pixel is object; None: Otsu's threshold, computed
    as ``mask_method`` says."""
    mask_method: str = "otsu_log"
    """Automatic threshold: ``otsu_log`` (Otsu on log luminance) or ``otsu_srgb`` (Otsu on the
    sRGB-encoded luminance)."""
    fill_holes: bool = True
    """Fill holes of the mask (dark spots inside the object), like a hand-drawn mask."""
    relief: float = 1.0
    """Scale of the inflated height (1: a disc inflates to a hemisphere)."""
    depth_anchor: str = "target"
    """What the camera distance (or the given distance) fixes: ``target``, the distance of the
    point the silhouette rays pass closest to (the object is centred on the camera's target, as
    in the synthetic protocol), or ``mean``, the mean depth over the mask."""
    max_relief_fraction: float = 0.8
    """The inflated height may take at most this fraction of the distance along a ray (the
    relief is scaled down for a wide silhouette under a wide fov, so depth stays positive)."""
    open_image_border: bool = True
    """Treat the image frame as a cut (zero-flux boundary), not a silhouette, where the mask
    touches it."""
    solver_tol: float = 1e-4
    """Relative residual at which the conjugate-gradient Poisson solve stops."""
    solver_max_iter: int = 5000
    """Iteration cap of the Poisson solve (per resolution level)."""


# ======================================================================================= results
@dataclass
class InitInputs:
    """What an initializer gets: I_col, the camera, and whatever the scan knows."""

    collocated: np.ndarray
    """``(H, W, 3)`` linear I_col (flash at the camera)."""
    camera: Camera
    """The capture camera (its width × height must match I_col)."""
    mask: np.ndarray | None = None
    """``(H, W)`` bool object mask, or None (the ``image`` initializer then derives one)."""
    positions: np.ndarray | None = None
    """``(H, W, 3)`` world positions (a G-buffer), for ``geometry``."""
    normals: np.ndarray | None = None
    """``(H, W, 3)`` world normals (a G-buffer), for ``geometry``."""
    depth: np.ndarray | None = None
    """``(H, W)`` depth along the view axis (``scan.json``'s ``depth``), for ``geometry`` when no
    G-buffer is given."""
    saturated: np.ndarray | None = None
    """``(H, W)`` bool saturated pixels of I_col, or None (derived with ``saturation_level``)."""
    intensity: float | None = None
    """The flash intensity when known (``scan.json``), else None (estimated)."""
    distance: float | None = None
    """Mean object depth for the ``image`` initializer (``--distance``), else the camera's."""


@dataclass
class InitResult:
    """Initial geometry and SVBRDF, all in the capture camera's image space ``(H, W, ...)``.

    Outside the mask: depth and positions are 0, diffuse is 0, base normals face the camera
    (``−forward``); specular, roughness and detail normals hold their constants everywhere.
    """

    mask: np.ndarray
    """``(H, W)`` bool object pixels."""
    depth: np.ndarray
    """``(H, W)`` float32 distance along the view axis (0 outside the mask)."""
    positions: np.ndarray
    """``(H, W, 3)`` float32 world positions of the pixel centres' surface points."""
    base_normal: np.ndarray
    """``(H, W, 3)`` float32 unit world base normals n_b, facing the camera."""
    diffuse: np.ndarray
    """``(H, W, 3)`` float32 k_d in [0, 1]."""
    specular: np.ndarray
    """``(H, W, 3)`` float32 k_s."""
    roughness: np.ndarray
    """``(H, W)`` float32 GGX α."""
    detail_normal: np.ndarray
    """``(H, W, 3)`` float32 detail normals n_d in C(p): ``(0, 0, 1)``."""
    intensity: float
    """Flash intensity used for k_d (given or estimated)."""
    intensity_estimated: bool = False
    """True when ``intensity`` was estimated from ``median_albedo``."""
    initializer: str = ""
    """Name of the initializer that made this result."""
    info: dict = field(default_factory=dict)
    """Diagnostics (solver iterations, relief used, silhouette depth, ...)."""

    @property
    def normal(self) -> np.ndarray:
        """The composed normal n_b ∘ n_d; with the flat initial n_d it is n_b."""
        return self.base_normal

    def maps(self) -> dict:
        """The six maps under the scan format's ``gt`` names (roughness as 3 channels)."""
        return {"diffuse": self.diffuse, "specular": self.specular,
                "roughness": np.repeat(self.roughness[..., None], 3, axis=-1),
                "normal": self.normal, "base_normal": self.base_normal,
                "detail_normal": self.detail_normal}


# ======================================================================================= helpers
def check_collocated(collocated, camera: Camera) -> np.ndarray:
    """I_col as float64 ``(H, W, 3)``; ValueError unless it matches the camera and is finite."""
    c = np.asarray(collocated)
    if c.ndim != 3 or c.shape[-1] != 3:
        raise ValueError(f"collocated image must be (H, W, 3), got shape {c.shape}")
    if c.shape[:2] != (camera.height, camera.width):
        raise ValueError(f"collocated image is {c.shape[1]}x{c.shape[0]} but the camera is "
                         f"{camera.width}x{camera.height}")
    c = c.astype(np.float64)
    if not np.isfinite(c).all():
        raise ValueError("collocated image contains NaN or infinite values")
    return c


def _check_mask(mask, shape, what="mask") -> np.ndarray:
    m = np.asarray(mask)
    if m.ndim == 3:
        m = m[..., 0]
    if m.shape != tuple(shape):
        raise ValueError(f"{what} is {m.shape[1]}x{m.shape[0]} but the image is "
                         f"{shape[1]}x{shape[0]}")
    m = m > 0 if m.dtype != bool else m
    if not m.any():
        raise ValueError(f"{what} is empty")
    return m


# --------------------------------------------------------------------------------- inflation
def _laplace_apply(u, mask, deg):
    s = np.zeros_like(u)
    s[1:] += u[:-1]
    s[:-1] += u[1:]
    s[:, 1:] += u[:, :-1]
    s[:, :-1] += u[:, 1:]
    return np.where(mask, deg * u - s, 0.0)


def _degree(mask: np.ndarray, open_border: bool) -> np.ndarray:
    h, w = mask.shape
    deg = np.full((h, w), 4.0)
    if open_border:
        deg[0] -= 1
        deg[-1] -= 1
        deg[:, 0] -= 1
        deg[:, -1] -= 1
    return deg


def _cg(mask, deg, b, x0, tol, max_iter):
    x = np.where(mask, x0, 0.0)
    r = np.where(mask, b - _laplace_apply(x, mask, deg), 0.0)
    p = r.copy()
    rr = float((r * r).sum())
    bnorm = float(np.sqrt((b * b * mask).sum())) or 1.0
    it = 0
    while it < max_iter and np.sqrt(rr) > tol * bnorm:
        ap = _laplace_apply(p, mask, deg)
        alpha = rr / float((p * ap).sum())
        x += alpha * p
        r -= alpha * ap
        rr_new = float((r * r).sum())
        p = r + (rr_new / rr) * p
        rr = rr_new
        it += 1
    return x, it


def inflate_silhouette(mask: np.ndarray, open_border: bool = True, tol: float = 1e-6,
                       max_iter: int = 5000) -> tuple[np.ndarray, dict]:
    """Height in pixels ``h = sqrt(4u)``, ``−∇²u = 1`` in the mask, ``u = 0`` on the silhouette.

    ``open_border``: where the mask touches the image frame, the frame is a zero-flux boundary (the
    object is cut off there). Solved by conjugate gradients, coarse to fine (each level starts
    from the upsampled coarser solution). Returns ``(h, info)``; ``h`` is 0 outside the mask.
    """
    import cv2
    mask = np.asarray(mask, dtype=bool)
    if not mask.any():
        raise ValueError("cannot inflate an empty mask")
    # Without any silhouette pixel (mask = whole image) the Neumann problem is singular.
    if open_border and mask.all():
        open_border = False
    levels = [mask]
    while min(levels[-1].shape) >= 64:
        m = levels[-1]
        h2, w2 = m.shape[0] // 2, m.shape[1] // 2
        levels.append(cv2.resize(m.astype(np.float32), (w2, h2),
                                 interpolation=cv2.INTER_AREA) > 0.5)
    u = None
    total = 0
    for lvl in reversed(range(len(levels))):
        m = levels[lvl]
        if not m.any():
            continue
        d = _degree(m, open_border and not m.all())
        if u is None:
            x0 = np.zeros(m.shape)
        else:     # u scales with the square of the pixel size: ×4 per level
            x0 = 4.0 * cv2.resize(u, (m.shape[1], m.shape[0]), interpolation=cv2.INTER_LINEAR)
        u, it = _cg(m, d, np.ones(m.shape), x0, tol, max_iter)
        total += it
    u = np.maximum(u, 0.0)
    return np.where(mask, np.sqrt(4.0 * u), 0.0), {"cg_iterations": total, "levels": len(levels)}


# --------------------------------------------------------------------------------- geometry
def _ray_scale(camera: Camera) -> np.ndarray:
    """Pixel ray directions scaled to unit length along the view axis, ``(H, W, 3)``."""
    _, _, fwd = camera.axes()
    d = camera.pixel_directions()
    return d / (d @ fwd)[..., None]


def depth_to_positions(depth: np.ndarray, camera: Camera) -> np.ndarray:
    """World positions ``origin + dir · depth / (dir·forward)`` of every pixel, ``(H, W, 3)``."""
    depth = np.asarray(depth, dtype=np.float64)
    if depth.shape != (camera.height, camera.width):
        raise ValueError(f"depth map is {depth.shape[1]}x{depth.shape[0]} but the camera is "
                         f"{camera.width}x{camera.height}")
    return np.asarray(camera.origin) + _ray_scale(camera) * depth[..., None]


def _diff(q: np.ndarray, valid: np.ndarray, axis: int) -> tuple[np.ndarray, np.ndarray]:
    """Finite difference of ``q`` (``(H, W, C)``) along image ``axis`` using valid pixels only:
    central where both neighbours are valid, else one-sided. Returns ``(dq, found)``."""
    qp = np.full_like(q, np.nan)
    qm = np.full_like(q, np.nan)
    qv = np.where(valid[..., None], q, np.nan)
    if axis == 1:
        qp[:, :-1], qm[:, 1:] = qv[:, 1:], qv[:, :-1]
    else:
        qp[:-1], qm[1:] = qv[1:], qv[:-1]
    fp, fm = np.isfinite(qp[..., 0]), np.isfinite(qm[..., 0])
    out = np.zeros_like(q)
    both = fp & fm
    out[both] = 0.5 * (qp[both] - qm[both])
    only_p = fp & ~fm
    out[only_p] = qp[only_p] - q[only_p]
    only_m = fm & ~fp
    out[only_m] = q[only_m] - qm[only_m]
    return out, fp | fm


def normals_from_depth(depth: np.ndarray, camera: Camera, mask: np.ndarray | None = None
                       ) -> np.ndarray:
    """Unit world normals of a depth map (along the view axis), facing the camera, ``(H, W, 3)``.

    The positions ``P = origin + r · z`` (``r`` the ray scaled to unit forward length) are
    differenced over pixels of ``mask`` (central, else one-sided); the normal is
    ``∂P/∂row × ∂P/∂col``, the order that faces the camera. Along an axis with no valid
    neighbour the surface is taken as fronto-parallel (``∂P = ∂r · z``). Outside the mask the
    normal is ``−forward``.
    """
    z = np.asarray(depth, dtype=np.float64)
    valid = np.ones(z.shape, dtype=bool) if mask is None else np.asarray(mask, dtype=bool)
    r = _ray_scale(camera)
    pos = np.asarray(camera.origin) + r * z[..., None]
    px, okx = _diff(pos, valid, 1)
    py, oky = _diff(pos, valid, 0)
    px = np.where(okx[..., None], px, np.gradient(r, axis=1) * z[..., None])
    py = np.where(oky[..., None], py, np.gradient(r, axis=0) * z[..., None])
    n = np.cross(py, px)
    norm = np.linalg.norm(n, axis=-1, keepdims=True)
    _, _, fwd = camera.axes()
    n = np.where(norm > 0, n / np.maximum(norm, 1e-300), -fwd)
    return np.where(valid[..., None], n, -fwd)


def depth_from_silhouette(mask: np.ndarray, camera: Camera, distance: float | None = None,
                          config: ImageInitConfig | None = None) -> tuple[np.ndarray, dict]:
    """Depth along the view axis by silhouette inflation (0 outside the mask).

    Along the ray of pixel ``p`` (unit direction ``r``, forward axis ``f``) the surface is at
    distance ``t = D (r·f) − relief · k · D · h(p)``: the silhouette (``h = 0``) lies where its rays
    pass closest to the point at distance ``D`` on the view axis, and the inflated height ``h``
    (pixels, :func:`inflate_silhouette`) rises from there in world units of a pixel at distance
    ``D``. For a sphere centred on the axis this is its visible cap up to a factor ``cos β``
    (``β`` its angular radius) on the height, since its silhouette rays touch it exactly there.

    ``D`` is ``distance`` (default: the camera's distance to its target) with
    ``config.depth_anchor="target"``, or is scaled so the mean depth over the mask is ``distance``
    with ``"mean"``. Returns ``(depth, info)``; ``info["base_depth"]`` is the depth of the
    ``h = 0`` surface over the whole image (for differencing normals across the silhouette).
    """
    cfg = config or ImageInitConfig()
    mask = _check_mask(mask, (camera.height, camera.width))
    dist = float(camera.distance if distance is None else distance)
    if not dist > 0:
        raise ValueError(f"distance must be positive, got {distance}")
    h, info = inflate_silhouette(mask, cfg.open_image_border, cfg.solver_tol,
                                 cfg.solver_max_iter)
    _, _, fwd = camera.axes()
    rf = camera.pixel_directions() @ fwd                    # cos of each ray to the view axis
    k = 2.0 * camera.tan_half_fov / camera.width
    relief = float(cfg.relief)
    worst = float((k * h / rf)[mask].max())
    if relief * worst > cfg.max_relief_fraction:              # keep t > 0 (wide fov, big object)
        relief = cfg.max_relief_fraction / worst
    unit = (rf - relief * k * h) * rf                         # depth for D = 1
    if cfg.depth_anchor == "mean":
        D = dist / float(unit[mask].mean())
    elif cfg.depth_anchor == "target":
        D = dist
    else:
        raise ValueError(f"depth_anchor must be 'target' or 'mean', got {cfg.depth_anchor!r}")
    depth = np.where(mask, D * unit, 0.0)
    info.update({"relief": relief, "distance": D, "base_depth": D * rf * rf})
    return depth, info


# --------------------------------------------------------------------------------- material
def estimate_diffuse(collocated: np.ndarray, positions: np.ndarray, normals: np.ndarray,
                     mask: np.ndarray, camera: Camera, config: MaterialInitConfig | None = None,
                     intensity: float | None = None, saturated: np.ndarray | None = None
                     ) -> tuple[np.ndarray, float, bool]:
    """k_d from I_col and the collocated shading (see the module docstring).

    Returns ``(diffuse (H, W, 3) in [0, 1], intensity, intensity_estimated)``.
    """
    import cv2
    cfg = config or MaterialInitConfig()
    c = check_collocated(collocated, camera)
    mask = _check_mask(mask, c.shape[:2])
    o = np.asarray(camera.origin)
    to_cam = o - np.asarray(positions, dtype=np.float64)
    d2 = (to_cam * to_cam).sum(-1)
    v = to_cam / np.sqrt(np.maximum(d2, 1e-300))[..., None]
    cos = (np.asarray(normals, dtype=np.float64) * v).sum(-1)
    if saturated is None:
        sat = (c >= cfg.saturation_level).any(-1)
    else:
        sat = np.asarray(saturated, dtype=bool)
        if sat.shape != c.shape[:2]:
            raise ValueError(f"saturation mask is {sat.shape[1]}x{sat.shape[0]} but the image is "
                             f"{c.shape[1]}x{c.shape[0]}")
    radiance = np.pi * d2[..., None] * c              # = I · k_d · cos
    estimated = intensity is None
    if estimated:
        lum = luminance(c)
        good = mask & ~sat & (cos >= cfg.intensity_min_cos) & (lum > 0)
        if good.sum() < 10:
            good = mask & ~sat & (cos >= cfg.min_cos) & (lum > 0)
        if good.sum() == 0:
            raise ValueError("collocated image is black or saturated everywhere inside the mask: "
                             "cannot estimate the flash intensity")
        intensity = float(np.median(luminance(radiance[good]) / cos[good])) / cfg.median_albedo
    intensity = float(intensity)
    if not (np.isfinite(intensity) and intensity > 0):
        raise ValueError(f"flash intensity must be positive and finite, got {intensity}")
    kd = radiance / (intensity * np.maximum(cos, cfg.min_cos))[..., None]
    kd = np.clip(np.where(mask[..., None], kd, 0.0), 0.0, 1.0)
    fill = mask & sat
    if cfg.inpaint_saturated and fill.any() and (mask & ~sat).any():
        ref = np.median(kd[mask & ~sat], axis=0)
        base = np.where((mask & ~sat)[..., None], kd, ref).astype(np.float32)
        m8 = fill.astype(np.uint8)
        kd = np.stack([cv2.inpaint(np.ascontiguousarray(base[..., ch]), m8, 3, cv2.INPAINT_TELEA)
                       for ch in range(3)], -1)
        kd = np.clip(np.where(mask[..., None], kd, 0.0), 0.0, 1.0)
    return kd.astype(np.float32), intensity, estimated


def _finish(name, inputs: InitInputs, cfg: MaterialInitConfig, mask, depth, positions, normals,
            info) -> InitResult:
    cam = inputs.camera
    kd, intensity, est = estimate_diffuse(inputs.collocated, positions, normals, mask, cam, cfg,
                                          inputs.intensity, inputs.saturated)
    h, w = mask.shape
    _, _, fwd = cam.axes()
    nb = np.where(mask[..., None], normals, -fwd)
    nd = np.zeros((h, w, 3), dtype=np.float32)
    nd[..., 2] = 1.0
    return InitResult(
        mask=mask, depth=np.where(mask, depth, 0.0).astype(np.float32),
        positions=np.where(mask[..., None], positions, 0.0).astype(np.float32),
        base_normal=nb.astype(np.float32), diffuse=kd,
        specular=np.full((h, w, 3), cfg.specular, dtype=np.float32),
        roughness=np.full((h, w), cfg.roughness, dtype=np.float32), detail_normal=nd,
        intensity=intensity, intensity_estimated=est, initializer=name, info=info)


# ================================================================================== initializers
def object_mask(inputs: InitInputs, image: np.ndarray, cfg) -> tuple:
    """(mask, info): the given mask (checked), or one derived from I_col with ``cfg``'s
    ``mask_threshold``, ``fill_holes`` and ``mask_method``; ``info["mask_source"]`` says which."""
    if inputs.mask is None:
        mask = mask_from_collocated(image, cfg.mask_threshold, cfg.fill_holes, cfg.mask_method)
        return mask, {"mask_source": "collocated"}
    return _check_mask(inputs.mask, image.shape[:2]), {"mask_source": "given"}


def init_image(inputs: InitInputs, config: ImageInitConfig | None = None) -> InitResult:
    """The ``image`` initializer: mask, inflated depth, normals and k_d from I_col alone."""
    cfg = config or ImageInitConfig()
    cam = inputs.camera
    c = check_collocated(inputs.collocated, cam)
    mask, info = object_mask(inputs, c, cfg)
    depth, dinfo = depth_from_silhouette(mask, cam, inputs.distance, cfg)
    info.update(dinfo)
    # Difference against the silhouette depth outside the mask (the Dirichlet boundary of the
    # inflation), so the border normals turn to grazing.
    ext = np.where(mask, depth, dinfo.pop("base_depth"))
    normals = normals_from_depth(ext, cam, None)
    positions = depth_to_positions(depth, cam)
    return _finish("image", inputs, cfg, mask, depth, positions, normals, info)


def init_geometry(inputs: InitInputs, config: GeometryInitConfig | None = None) -> InitResult:
    """The ``geometry`` initializer: positions/normals from a G-buffer, or from a depth map."""
    cfg = config or GeometryInitConfig()
    cam = inputs.camera
    c = check_collocated(inputs.collocated, cam)
    shape = c.shape[:2]
    if inputs.mask is None:
        raise ValueError("the geometry initializer needs a mask (the G-buffer's hit pixels or "
                         "the scan's mask)")
    mask = _check_mask(inputs.mask, shape)
    _, _, fwd = cam.axes()
    if inputs.positions is not None:
        pos = np.asarray(inputs.positions, dtype=np.float64)
        if pos.shape != shape + (3,):
            raise ValueError(f"positions must be {shape + (3,)}, got {pos.shape}")
        if not np.isfinite(pos[mask]).all():
            raise ValueError("positions contain NaN/inf inside the mask")
        depth = np.where(mask, (pos - np.asarray(cam.origin)) @ fwd, 0.0)
        if inputs.normals is not None:
            n = np.asarray(inputs.normals, dtype=np.float64)
            if n.shape != shape + (3,):
                raise ValueError(f"normals must be {shape + (3,)}, got {n.shape}")
            n = n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
        else:
            n = normals_from_depth(depth, cam, mask)
        source = "gbuffer"
    elif inputs.depth is not None:
        depth = np.asarray(inputs.depth, dtype=np.float64)
        if depth.shape != shape:
            raise ValueError(f"depth map is {depth.shape[1]}x{depth.shape[0]} but the image is "
                             f"{shape[1]}x{shape[0]}")
        if not np.isfinite(depth[mask]).all() or (depth[mask] <= 0).any():
            raise ValueError("depth must be finite and positive inside the mask")
        pos = depth_to_positions(np.where(mask, depth, 0.0), cam)
        n = inputs.normals if inputs.normals is not None else normals_from_depth(depth, cam, mask)
        n = np.asarray(n, dtype=np.float64)
        source = "depth"
    else:
        raise ValueError("the geometry initializer needs positions (a G-buffer) or a depth map")
    # Orient towards the camera (an inside-out mesh gives back-facing geometric normals).
    v = np.asarray(cam.origin) - pos
    flip = (n * v).sum(-1) < 0
    n = np.where(flip[..., None], -n, n)
    info = {"geometry_source": source, "flipped_normals": int((flip & mask).sum())}
    return _finish("geometry", inputs, cfg, mask, depth, pos, n, info)


@dataclass
class Initializer:
    """A registered initializer: ``fn(inputs, config) -> InitResult`` and its config class."""

    name: str
    """Registry key (``--init NAME``)."""
    fn: Callable[[InitInputs, object], InitResult]
    """The initializer itself."""
    config_class: type
    """Dataclass of its settings (``config_class()`` gives the defaults)."""
    needs_geometry: bool = False
    """Whether it needs positions or a depth map in :class:`InitInputs`."""
    description: str = ""
    """One line for ``--help`` and the docs."""

    def __call__(self, inputs: InitInputs, config=None) -> InitResult:
        cfg = self.config_class() if config is None else config
        if not isinstance(cfg, self.config_class):
            raise TypeError(f"initializer {self.name!r} takes a {self.config_class.__name__}, "
                            f"got {type(cfg).__name__}")
        return self.fn(inputs, cfg)


INITIALIZERS: dict[str, Initializer] = {
    "geometry": Initializer("geometry", init_geometry, GeometryInitConfig, True,
                            "positions and normals from the scan's mesh (G-buffer) or depth"),
    "image": Initializer("image", init_image, ImageInitConfig, False,
                         "mask, inflated silhouette depth and normals from the collocated image"),
}
"""The initializers by name; :func:`register_initializer` adds more (e.g. ``learned``)."""


def register_initializer(name: str, fn, config_class: type, needs_geometry: bool = False,
                         description: str = "") -> Initializer:
    """Add (or replace, idempotently) an initializer in :data:`INITIALIZERS`."""
    init = Initializer(name, fn, config_class, needs_geometry, description)
    INITIALIZERS[name] = init
    return init


def initialize(name: str, inputs: InitInputs, config=None) -> InitResult:
    """Run the initializer ``name`` (a key of :data:`INITIALIZERS`) on ``inputs``."""
    if name not in INITIALIZERS:
        raise ValueError(f"unknown initializer {name!r}; known: {sorted(INITIALIZERS)}")
    return INITIALIZERS[name](inputs, config)


def init_from_image(collocated, camera: Camera, mask=None, config: ImageInitConfig | None = None,
                    intensity: float | None = None, distance: float | None = None,
                    saturated=None) -> InitResult:
    """Shortcut for ``initialize("image", InitInputs(...), config)``."""
    return init_image(InitInputs(collocated, camera, mask=mask, saturated=saturated,
                                 intensity=intensity, distance=distance), config)


def init_from_geometry(collocated, camera: Camera, positions=None, normals=None, mask=None,
                       depth=None, config: GeometryInitConfig | None = None,
                       intensity: float | None = None, saturated=None) -> InitResult:
    """Shortcut for ``initialize("geometry", InitInputs(...), config)``."""
    return init_geometry(InitInputs(collocated, camera, mask=mask, positions=positions,
                                    normals=normals, depth=depth, saturated=saturated,
                                    intensity=intensity), config)
