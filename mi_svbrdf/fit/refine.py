"""Image-space refinement (paper eq. 5) and the classic inverse-rendering baseline (eq. 6).

Both optimise per-pixel parameters directly in Dr.Jit with the fused Adam of :mod:`.optim`:

* **refine**: k_d, α, k_s, the detail normal n_d, the base normal n_b and the lights;
* **classic**: k_d, α, k_s and one normal n per pixel (n_d fixed flat, so n = n_b) and the
  lights, run until the loss stops improving.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from ..model import ALPHA_MAX, ALPHA_MIN, clamp_alpha
from ..render import SVBRDFMaps, as_points
from .common import (Checkpoint, StageConfig, StageRecord, StageResult, clamp01, clamp_positive, cosine_factor,
                     loss_stalled, run_loop, unit, unit_up)
from .optim import Adam
from .confidence import own_lobe_coverage
from .problem import FitProblem
from .sharing import SharedSpecular, SharingConfig

#: Offset inside the log of k_s in :func:`specular_chroma_term`.
_CHROMA_EPS = 1e-3

#: Parameters the shared basis' warm-up holds (:attr:`SharingConfig.warmup`).
HELD_IN_WARMUP = ("detail_normal", "base_normal", "normal", "lights", "intensity")


@dataclass
class RefineConfig(StageConfig):
    """Settings of the per-pixel refinement, eq. 5 (see :class:`StageConfig`)."""

    iterations: int = 1000
    """Adam iterations (the paper: 1000)."""
    sharing: SharingConfig = field(default_factory=SharingConfig)
    """k_s and α shared between the pixels of a material through a basis
    (:mod:`mi_svbrdf.fit.sharing`); ``sharing.materials = 0`` keeps them per pixel."""
    lr_final: float = 1.0
    """Learning rate of the last iteration as a fraction of ``lr``, reached by a cosine decay over
    ``iterations``, for every parameter and the shared basis alike (1: constant, the paper's Adam).
    A constant rate leaves the last iterate jittering by about one step around the minimum, the
    light positions by ``lr · light_lr_scale``; at the quick protocol a decay to 0.05 had no
    effect beyond the fits' own spread (docs/accuracy.md, section 15)."""
    light_trial: int = 0
    """Let the data decide whether the refinement moves the unknown lights
    (:func:`decide_light_motion`): two trial refinements of this many iterations from the latent
    stage's result, one with the lights free and one with them held, are fitted to the frames
    that are not held back (every ``SpecularSearchConfig.held_back``-th is) and scored on the
    held-back ones; the refinement then runs on every frame, with the lights held when the
    held-back frames prefer that by more than :attr:`light_trial_z` standard errors. 0: off, the
    lights move (the paper)."""
    light_trial_z: float = 2.0
    """How many standard errors of the paired held-back losses the held lights must win by."""
    light_trial_polish: int = 150
    """Adam steps that refine the held-back frames' searched lights for each trial's maps before
    they are scored (:func:`mi_svbrdf.fit.held_back.polish_lights`; 0: the search's lights)."""
    specular_chroma: float = 0.0
    """Weight of a grey-specular prior (:func:`specular_chroma_term`): the chroma of log k_s,
    weighted per pixel by how dielectric it looks (k_d's share of the albedo), is added to the
    loss, so that colour the frames cannot place goes into k_d, as for real dielectrics (and
    glTF's metallic-roughness model), rather than into k_s. 0: off."""


@dataclass
class ClassicConfig(RefineConfig):
    """Settings of the classic baseline (eq. 6): per-pixel k_d, α, k_s, a global normal n."""

    iterations: int = 4000
    """Upper bound on Adam iterations."""
    lr: float = 1e-3
    """Learning rate."""
    sharing: SharingConfig = field(default_factory=lambda: SharingConfig(materials=0))
    """The baseline keeps per-pixel k_s and α (eq. 6)."""
    patience: int = 200
    """Stop when the mean loss of the last ``patience`` iterations improved by less than
    ``min_improvement`` (relative) over the window before."""
    min_improvement: float = 1e-3
    """Relative improvement below which the loss counts as stalled."""
    specular_chroma: float = 0.0
    """The baseline has no grey-specular prior (eq. 6)."""


def specular_chroma_term(maps: SVBRDFMaps, g_specular, weight):
    """The grey-specular prior of :attr:`RefineConfig.specular_chroma`: its value (a float)
    and ``g_specular`` plus its gradient w.r.t. k_s.

    ``weight · mean_p w(p) Σ_c (log k_s,c − mean_c log k_s)²`` with ``w = kd / (kd + ks)`` (the
    luminances' ratio, held constant): dielectrics, whose specular reflectance is achromatic,
    are pulled towards grey k_s; metals (k_d near 0) keep their coloured k_s."""
    import drjit as dr
    ks, kd = maps.specular, maps.diffuse
    ls = dr.log(ks + _CHROMA_EPS)
    d = ls - (ls[0] + ls[1] + ls[2]) / 3.0
    lum_d, lum_s = (kd[0] + kd[1] + kd[2]) / 3.0, (ks[0] + ks[1] + ks[2]) / 3.0
    w = dr.detach(lum_d / (lum_d + lum_s + 1e-6))
    P = dr.width(w)
    scale = weight * w * (2.0 / P)
    value = dr.sum(weight * w * (d[0] * d[0] + d[1] * d[1] + d[2] * d[2])) / P
    g = g_specular + type(g_specular)(scale * d[0] / (ks[0] + _CHROMA_EPS), scale * d[1] / (ks[1] + _CHROMA_EPS),
                                      scale * d[2] / (ks[2] + _CHROMA_EPS))
    dr.eval(g, value)
    return float(value[0]), g


def _run(problem: FitProblem, params: dict, project: dict, lr_scale: dict, make_maps, cfg,
         name: str, lights_key_known, progress: bool, checkpoint: Checkpoint | None,
         stop=None, renames: dict | None = None, intensity: float | None = None,
         shared: SharedSpecular | None = None) -> tuple:
    """The Adam loop both stages share. ``renames`` maps a parameter name to the renderer
    parameter (:data:`mi_svbrdf.render.deferred.GRAD_KEYS`) that carries its gradient;
    ``intensity`` is the flash intensity when it is not optimised (default the problem's). With
    ``shared``, k_s and α come from its basis, which steps on their gradients."""
    import drjit as dr
    import mitsuba as mi
    r, target = problem.renderer, problem.target
    opt = Adam(params, lr=cfg.lr, beta1=cfg.beta1, lr_scale=lr_scale, project=project)
    rec = StageRecord(name)
    start, vis_lights = 0, None
    if checkpoint is not None and (ck := checkpoint.load()) is not None:
        start, arrays, rec.losses = ck
        vis_lights = arrays.get("vis_lights")     # the lights of the visibility in use (older files: none)
        opt.load_state_dict({"t": int(arrays["t"]),
                             "params": {k[2:]: v for k, v in arrays.items() if k.startswith("p_")},
                             "m": {k[2:]: v for k, v in arrays.items() if k.startswith("m_")},
                             "v": {k[2:]: v for k, v in arrays.items() if k.startswith("v_")}})
        if shared is not None:
            shared.load_state_dict(arrays)
    lights_of = lambda: opt["lights"] if "lights" in opt.params else lights_key_known
    known_intensity = dr.opaque(mi.Float, problem.intensity if intensity is None else intensity)
    intensity_of = lambda: opt["intensity"] if "intensity" in opt.params else known_intensity
    # shadows of the lights they were last computed for, and the gate a checkpoint restored, so
    # that a resumed stage goes on exactly as an uninterrupted one
    vis_at = [np.asarray(lights_of()).T.copy() if vis_lights is None else np.array(vis_lights)]
    vis = problem.visibility(vis_at[0])
    gate_kept = shared is not None and vis_lights is not None
    renames = dict(renames or {})
    wrt = {renames.get(k, k): k for k in opt.params}
    if shared is not None:
        wrt.update(specular="specular", roughness="roughness")
    light_mask = problem.light_grad_mask()
    warm = int(round(shared.cfg.warmup * cfg.iterations)) if shared is not None else 0
    chroma = dr.opaque(mi.Float, cfg.specular_chroma) if cfg.specular_chroma > 0 else None
    it = [start]                                  # the iteration the next step() runs

    def step():
        if cfg.lr_final != 1.0:
            f = cosine_factor(it[0], cfg.iterations, cfg.lr_final)
            opt.lr = cfg.lr * f
            if shared is not None:
                shared.set_lr(cfg.lr * f)
        if shared is not None and (it[0] % cfg.shadow_every == 0 or (it[0] == start and not gate_kept)):
            shared.set_gate(own_lobe_coverage(r, make_maps(opt), np.asarray(lights_of()).T, vis,
                                              level=shared.cfg.gate_level))
        maps_now = make_maps(opt)
        loss, g = r.loss_grad(maps_now, lights_of(), intensity_of(), target, vis, wrt=tuple(wrt))
        penalty = 0.0
        if chroma is not None and "specular" in g:
            penalty, g["specular"] = specular_chroma_term(maps_now, g["specular"], chroma)
        if light_mask is not None and "lights" in g:
            g["lights"] = g["lights"] * light_mask     # fixed lights get no step
        if shared is not None:
            shared.step(g.pop("specular"), g.pop("roughness"))
        grads = {wrt[k]: v for k, v in g.items()}
        if shared is not None and it[0] < warm:
            grads = {k: v for k, v in grads.items() if k not in HELD_IN_WARMUP}
        opt.step(grads=grads)
        it[0] += 1
        return float(loss[0]) + penalty

    def refresh_shadows():
        nonlocal vis
        vis_at[0] = np.asarray(opt["lights"]).T.copy()
        vis = problem.visibility(vis_at[0])

    def state():
        st = opt.state_dict()
        arrays = {"t": np.int64(st["t"]), "vis_lights": vis_at[0]}
        for kind in ("params", "m", "v"):
            arrays.update({f"{kind[0]}_{k}": v for k, v in st[kind].items()})
        if shared is not None:
            arrays.update(shared.state_dict())
        return arrays

    run_loop(rec, cfg, start, step, lambda: np.asarray(lights_of()).T.copy(),
             refresh_shadows if "lights" in opt.params else None, checkpoint, state, progress, stop)
    return opt, rec


def refine(problem: FitProblem, maps: SVBRDFMaps, lights: np.ndarray, config: RefineConfig | None = None,
           progress: bool = True, checkpoint: Checkpoint | None = None, intensity: float | None = None,
           name: str = "refine"):
    """Per-pixel refinement. Returns a :class:`~mi_svbrdf.fit.common.StageResult`; its record's
    ``sharing`` holds the basis materials when k_s and α are shared. ``name``: the stage's name in
    its record and progress bar."""
    import mitsuba as mi
    cfg = config or RefineConfig()
    I0 = problem.intensity if intensity is None else float(intensity)     # the problem is not changed
    params = dict(maps.items())
    shared = None
    if cfg.sharing.materials > 0:
        shared = SharedSpecular(np.asarray(maps.diffuse).T, np.asarray(maps.specular).T,
                                np.asarray(maps.roughness), cfg.sharing, cfg.lr, cfg.beta1,
                                (ALPHA_MIN, ALPHA_MAX))
        del params["specular"], params["roughness"]
    L = as_points(lights)
    if cfg.optimize_lights:
        params["lights"] = L
    if cfg.optimize_intensity:
        params["intensity"] = mi.Float(I0)
    project = {"diffuse": clamp01, "specular": clamp01, "roughness": clamp_alpha,
               "detail_normal": unit_up, "base_normal": unit, "intensity": clamp_positive}
    lr_scale = {"lights": cfg.light_lr_scale}

    def make(o):
        if shared is None:
            ks, al = o["specular"], o["roughness"]
        else:
            ks, al = shared.maps_dr()
        return SVBRDFMaps(o["diffuse"], ks, al, o["detail_normal"], o["base_normal"])
    opt, rec = _run(problem, params, project, lr_scale, make, cfg, name, L, progress, checkpoint,
                    intensity=I0, shared=shared)
    out_lights = np.asarray(opt["lights"]).T.copy() if cfg.optimize_lights else np.asarray(lights)
    I = float(opt["intensity"][0]) if cfg.optimize_intensity else I0
    if shared is not None:
        rec.sharing = shared.summary()
        rec.blend = shared.weights().astype(np.float32)
    return StageResult(make(opt), out_lights, I, rec)


def decide_light_motion(problem: FitProblem, maps: SVBRDFMaps, lights: np.ndarray, config: RefineConfig,
                        step: int, intensity: float | None = None) -> tuple:
    """``(move, record)``: whether the refinement ``config`` should move the unknown lights
    (:attr:`RefineConfig.light_trial`), decided on held-back frames (:mod:`.held_back`, every
    ``step``-th frame whose light is not fixed), and the decision's record (None, and ``move``
    True, when too few frames are left to hold any back).

    Both trials refine ``maps`` for ``config.light_trial`` iterations on the other frames, one
    with the lights free and one with them held; each trial's maps are then scored on the
    held-back frames, whose lights are searched for those maps and refined with the maps fixed
    (``config.light_trial_polish``). Moving the lights is the default;
    they are held only when the held-back losses are lower with them held by more than
    ``config.light_trial_z`` standard errors of the paired differences."""
    from .held_back import held_back_frames, held_back_loss, paired_gain, with_frames_held_back
    if config.light_trial < 1:
        raise ValueError(f"RefineConfig.light_trial: expected iterations >= 1, got {config.light_trial}")
    if not config.light_trial_z >= 0:
        raise ValueError(f"RefineConfig.light_trial_z: expected >= 0, got {config.light_trial_z}")
    held = held_back_frames(problem, step)
    if held is None:
        return True, None
    I0 = problem.intensity if intensity is None else float(intensity)
    train = with_frames_held_back(problem, held)
    trial = replace(config, iterations=config.light_trial, light_trial=0)
    losses = {}
    for name, move in (("free", True), ("held", False)):
        r = refine(train, maps, lights, replace(trial, optimize_lights=move), progress=False, intensity=I0)
        losses[name] = held_back_loss(problem, held, r.maps, r.intensity, False, lights, config.light_trial_polish)
    gain, noise = paired_gain(losses["free"], losses["held"])       # > 0: lower with the lights held
    hold = gain > config.light_trial_z * noise
    record = {"frames": [int(i) for i in held], "iterations": int(config.light_trial),
              "polish": int(config.light_trial_polish),
              "free": round(float(np.mean(losses["free"])), 6), "held": round(float(np.mean(losses["held"])), 6),
              "gain": round(gain, 6), "noise": round(noise, 6), "lights": "held" if hold else "free"}
    return not hold, record


def classic(problem: FitProblem, maps: SVBRDFMaps, lights: np.ndarray, config: ClassicConfig | None = None,
            progress: bool = True, checkpoint: Checkpoint | None = None):
    """The classic baseline (eq. 6). Returns a :class:`~mi_svbrdf.fit.common.StageResult`; the
    maps' base normal holds the fitted normal n and the detail normal is flat."""
    import drjit as dr
    import mitsuba as mi
    from ..model import compose_normal
    cfg = config or ClassicConfig()
    n0 = compose_normal(maps.base_normal, maps.detail_normal)
    flat = dr.zeros(mi.Vector3f, dr.width(n0))
    flat.z = 1.0
    params = {"diffuse": maps.diffuse, "specular": maps.specular, "roughness": maps.roughness,
              "normal": dr.normalize(n0)}
    L = as_points(lights)
    if cfg.optimize_lights:
        params["lights"] = L
    if cfg.optimize_intensity:
        params["intensity"] = mi.Float(problem.intensity)
    project = {"diffuse": clamp01, "specular": clamp01, "roughness": clamp_alpha, "normal": unit,
               "intensity": clamp_positive}
    make = lambda o: SVBRDFMaps(o["diffuse"], o["specular"], o["roughness"], flat, o["normal"])

    def stalled(losses):
        return loss_stalled(losses, cfg.patience, cfg.min_improvement)

    opt, rec = _run(problem, params, project, {"lights": cfg.light_lr_scale}, make, cfg, "classic",
                    L, progress, checkpoint, stop=stalled, renames={"normal": "base_normal"})
    out_lights = np.asarray(opt["lights"]).T.copy() if cfg.optimize_lights else np.asarray(lights)
    I = float(opt["intensity"][0]) if cfg.optimize_intensity else problem.intensity
    return StageResult(make(opt), out_lights, I, rec)
