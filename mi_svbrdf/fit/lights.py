"""Light initialisation (paper Sect. 3.3): a coarse-to-fine try-and-compare grid search.

For every frame, candidate light positions on a grid in a cuboid centred at the camera are
scored by the RMSE between the frame and its render under the initial SVBRDF; the best vertex
becomes the centre of a smaller cuboid, and so on until the best stops moving or the cell falls
below a threshold. All frames and all candidates of a round are scored in one Dr.Jit
computation, at a reduced resolution.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..imaging import SaturationRule, area_downsample
from ..render import Camera, DeferredRenderer, SVBRDFMaps, trace_gbuffer


@dataclass
class LightSearchConfig:
    """Settings of the coarse-to-fine light search."""

    w_h: float = 2.5
    """Cuboid height (along the camera's up axis) in units of the mean depth d̄."""
    w_l: float = 2.5
    """Cuboid length (along the camera's left axis) in units of d̄."""
    w_d: float = 0.25
    """Cuboid depth (along the viewing axis) in units of d̄. A hand-held flashlight stays near
    the camera plane, and depth trades off against brightness in the metric, so the cuboid is
    thin along the view axis."""
    steps: tuple = (9, 9, 5)
    """Grid vertices along (length, height, depth) in each round (odd, so the centre is one)."""
    shrink: float = 0.35
    """Each round's cuboid is this fraction of the previous one, centred at the best vertex."""
    min_cell: float = 0.005
    """Stop when the grid cell (length axis) falls below this, in units of d̄."""
    max_rounds: int = 12
    """Upper bound on the number of rounds."""
    resolution: int = 64
    """Width in pixels at which candidates are scored (the frames are area-downsampled)."""
    metric: str = "rmse"
    """Score of a candidate: ``rmse`` (the paper: RMSE of the linear images) or ``log`` (mean
    |log(x + 0.01) − log(y + 0.01)|, the fit's loss, less dominated by highlights)."""
    shadows: bool = False
    """Trace shadow rays for the candidates (slower; self-shadowing matters little at this
    stage)."""

    def __post_init__(self):
        if self.metric not in ("rmse", "log"):
            raise ValueError(f"LightSearchConfig.metric must be 'rmse' or 'log', got {self.metric!r}")
        self.steps = tuple(int(s) for s in self.steps)
        if len(self.steps) != 3 or any(s < 1 or s % 2 == 0 for s in self.steps):
            raise ValueError(f"LightSearchConfig.steps must be 3 odd positive ints, got {self.steps}")
        if not 0 < self.shrink < 1:
            raise ValueError(f"LightSearchConfig.shrink must be in (0, 1), got {self.shrink}")


@dataclass
class LightSearchResult:
    """Outcome of :func:`search_lights`."""

    lights: np.ndarray
    """``(N, 3)`` best light position per frame."""
    rmse: np.ndarray
    """``(N,)`` RMSE of each frame's best candidate."""
    rounds: int
    """Rounds run."""
    history: list = field(default_factory=list)
    """``(N, 3)`` best positions after each round."""


def _grid_offsets(steps, size):
    axes = [np.linspace(-0.5, 0.5, s) * sz if s > 1 else np.zeros(1) for s, sz in zip(steps, size)]
    g = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    return g   # in (left, up, forward) camera coordinates


def search_lights(scene, camera: Camera, images: np.ndarray, maps_img: dict, intensity: float,
                  config: LightSearchConfig | None = None, mean_depth: float | None = None,
                  progress=None, saturation: SaturationRule | None = None) -> LightSearchResult:
    """Coarse-to-fine search of one light position per frame.

    Args:
        scene: geometry (``mi.Scene``).
        camera: the capture camera (full resolution).
        images: ``(N, H, W, 3)`` linear frames.
        maps_img: initial SVBRDF as image-space maps (``diffuse``, ``specular``, ``roughness``,
            ``base_normal``, optionally ``detail_normal``).
        intensity: flash intensity.
        mean_depth: d̄; default the mean G-buffer depth.
        progress: optional callable(round, cell) for progress reporting.
        saturation: the rule; pixels with a channel at or above ``saturation.linear`` are left
            out of the score (default: :class:`SaturationRule`'s defaults).
    """
    import drjit as dr
    import mitsuba as mi
    cfg = config or LightSearchConfig()
    rule = saturation or SaturationRule()
    factor = max(1, camera.width // cfg.resolution)
    cam = camera.scaled(camera.width // factor, camera.height // factor)
    imgs = area_downsample(np.asarray(images, np.float32), factor)
    maps_lo = {}
    for k, v in maps_img.items():
        if v is None:
            continue
        v = np.asarray(v, np.float32)
        maps_lo[k] = area_downsample(v if v.ndim == 3 else v[..., None], factor)
    gb = trace_gbuffer(scene, cam)
    for k in ("base_normal", "detail_normal"):
        if k in maps_lo:
            n = maps_lo[k]
            maps_lo[k] = n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-8)
            bad = np.linalg.norm(maps_lo[k], axis=-1) < 0.5
            if k == "base_normal":
                maps_lo[k][bad] = gb.scatter(gb.normals_np())[bad]
            else:
                maps_lo[k][bad] = [0, 0, 1]
    rough = maps_lo["roughness"][..., 0] if maps_lo["roughness"].ndim == 3 else maps_lo["roughness"]
    maps = SVBRDFMaps.from_images(gb, maps_lo["diffuse"], maps_lo["specular"], rough,
                                  maps_lo.get("detail_normal"), maps_lo.get("base_normal"))
    r = DeferredRenderer(scene, gb)
    N, P = imgs.shape[0], gb.count
    obs = imgs.reshape(N, -1, 3)[:, gb.index, :]                       # (N, P, 3)
    weight = (obs.max(-1) < rule.linear).astype(np.float32)          # unsaturated
    dbar = float(mean_depth if mean_depth is not None else gb.depth_np()[gb.mask].mean())
    left, up, fwd = camera.axes()
    basis = np.stack([left, up, fwd])                                 # rows
    size = np.array([cfg.w_l, cfg.w_h, cfg.w_d]) * dbar
    centres = np.tile(np.asarray(camera.origin, np.float64), (N, 1))
    offsets = _grid_offsets(cfg.steps, size)
    C = len(offsets)
    # lanes: (frame, candidate, pixel), pixel fastest
    lane = dr.arange(mi.UInt32, N * C * P)
    pix = lane % P
    fc = lane // P                                                    # frame * C + candidate
    frame = fc // C
    obs_dr = mi.Color3f(np.ascontiguousarray(obs.reshape(-1, 3).T))
    w_dr = mi.Float(weight.reshape(-1))
    from ..model import compose_normal, shade_point_light
    with dr.suspend_grad():
        n_world = compose_normal(maps.base_normal, maps.detail_normal)
        dr.eval(n_world)
    counts = np.maximum(weight.sum(1), 1.0) * 3.0                     # (N,)
    history, rounds = [], 0
    best_err = np.full(N, np.inf)
    for rounds in range(1, cfg.max_rounds + 1):
        cand = centres[:, None, :] + (offsets @ basis)[None, :, :]    # (N, C, 3)
        with dr.suspend_grad():
            L = mi.Point3f(np.ascontiguousarray(cand.reshape(-1, 3).T.astype(np.float32)))
            # lane gathers stay lazy: they fuse into the one scoring kernel
            g = lambda T, a, i: dr.gather(T, a, i)
            p_l, n_l = g(mi.Point3f, gb.positions, pix), g(mi.Vector3f, n_world, pix)
            kd_l, ks_l = g(mi.Color3f, maps.diffuse, pix), g(mi.Color3f, maps.specular, pix)
            a_l = g(mi.Float, maps.roughness, pix)
            o_l, w_l = g(mi.Color3f, obs_dr, frame * P + pix), g(mi.Float, w_dr, frame * P + pix)
            l_l = dr.gather(mi.Point3f, L, fc)
            val = shade_point_light(p_l, r.camera_origin, l_l, n_l, kd_l, ks_l, a_l, float(intensity))
            if cfg.shadows:
                vis = r.visibility(cand.reshape(-1, 3))
                val = val * dr.gather(mi.Float, vis, lane)
            if cfg.metric == "log":
                e = dr.abs(dr.log(val + 0.01) - dr.log(o_l + 0.01))
                sq = (e[0] + e[1] + e[2]) * w_l
            else:
                e = val - o_l
                sq = (e[0] * e[0] + e[1] * e[1] + e[2] * e[2]) * w_l
            sse = np.asarray(dr.block_sum(sq, P)).reshape(N, C)
        rmse = sse / counts[:, None] if cfg.metric == "log" else np.sqrt(sse / counts[:, None])
        best = rmse.argmin(1)
        moved = ~np.all(np.isclose(offsets[best], 0.0), axis=1)
        centres = cand[np.arange(N), best]
        best_err = rmse[np.arange(N), best]
        history.append(centres.copy())
        cell = size[0] / max(cfg.steps[0] - 1, 1)
        if progress is not None:
            progress(rounds, cell)
        if (not moved.any() and rounds > 1) or cell < cfg.min_cell * dbar:
            break
        size = size * cfg.shrink
        offsets = _grid_offsets(cfg.steps, size)
    return LightSearchResult(lights=centres, rmse=best_err, rounds=rounds, history=history)
