"""Held-back frames: a split of the frames that lets the data decide between two fits.

A decision that the training loss cannot make (it always prefers the fit that had more freedom)
is made on frames that neither candidate saw: every ``step``-th frame whose light is unknown is
left out of the candidates' loss (:func:`with_frames_held_back`), each candidate's maps are
scored on those frames, their lights searched anew for that candidate's maps
(:func:`held_back_loss`), and the two candidates' per-frame losses are compared as pairs
(:func:`paired_gain`). The specular start search (:mod:`.specular_search`) and the refinement's
light decision (:func:`mi_svbrdf.fit.refine.decide_light_motion`) use it.
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np


def held_back_frames(problem, step: int):
    """Indices of the frames held back (every ``step``-th frame whose light is not fixed, from
    the middle of the first step), or None when ``step`` is 0 or too few frames remain."""
    if step <= 0:
        return None
    free = [i for i in range(problem.count)
            if problem.fixed_lights is None or not bool(problem.fixed_lights[i])]
    held = free[step // 2::step]
    if not held or len(free) - len(held) < 2:
        return None
    return np.asarray(held, np.int64)


def with_frames_held_back(problem, held):
    """A copy of ``problem`` whose loss leaves out the frames ``held`` (weight 0)."""
    import drjit as dr
    import mitsuba as mi
    t = problem.target
    w = [np.asarray(x, np.float32) for x in t.weight_per_light]
    for i in held:
        w[int(i)] = np.zeros_like(w[int(i)])
    lanes = np.concatenate(w)
    target = replace(t, weight=mi.Float(lanes), weight_per_light=[mi.Float(x) for x in w],
                     norm=dr.opaque(mi.Float, 1.0 / (3.0 * float(lanes.sum()))))
    return replace(problem, target=target)


def paired_gain(search, plain) -> tuple:
    """``(mean of search − plain, its standard error)`` over the paired per-frame losses."""
    d = np.asarray(search, np.float64) - np.asarray(plain, np.float64)
    se = float(d.std(ddof=1) / np.sqrt(len(d))) if len(d) > 1 else float("inf")
    return float(d.mean()), se


#: Adam step of :func:`polish_lights`, in units of the mean G-buffer depth d̄.
POLISH_STEP = 1e-3


def polish_lights(problem, held, maps, lights, intensity: float, iterations: int) -> np.ndarray:
    """``lights`` (``(len(held), 3)``, one per frame of ``held``) refined by ``iterations`` Adam
    steps (:data:`POLISH_STEP` · d̄ each) on those frames' loss under ``maps``, which stay fixed.

    The paper's grid search scores candidates at 64 pixels across with an RMSE; on a
    full-protocol fit of benchmark object 00 it leaves the held-back frames' lights 0.042 from
    the truth (the fitted frames': 0.009), and that error, not the maps, then dominates their
    loss. 150 light-only steps brought it to 0.010–0.015 there (docs/accuracy.md, section 16)."""
    import drjit as dr
    import mitsuba as mi
    from ..render import as_points
    from .optim import Adam
    r = problem.renderer
    lh = np.asarray(lights, np.float64)
    if iterations <= 0 or len(lh) == 0:
        return lh
    gb = problem.gbuffer
    dbar = float(gb.depth_np()[gb.mask].mean())
    target = r.make_target(problem.images[held], problem.saturation)
    vis = problem.visibility(lh)
    opt = Adam({"lights": as_points(lh)}, lr=POLISH_STEP * dbar)
    I = dr.opaque(mi.Float, float(intensity))
    for _ in range(int(iterations)):
        _, g = r.loss_grad(maps, opt["lights"], I, target, vis, wrt=("lights",))
        opt.step(grads={"lights": g["lights"]})
    return np.asarray(opt["lights"]).T.astype(np.float64)


def held_back_loss(problem, held, maps, intensity: float, known_lights: bool, lights,
                   light_polish: int = 0) -> np.ndarray:
    """The fit's loss on each of the frames ``held`` under ``maps`` (an array, one per frame):
    their lights are searched for these maps (the paper's light search), then refined for
    ``light_polish`` steps with the maps fixed (:func:`polish_lights`), or taken from ``lights``
    when the lights are known."""
    import drjit as dr
    from .lights import LightSearchConfig, search_lights
    r = problem.renderer
    images = problem.images[held]
    if known_lights:
        lh = np.asarray(lights, np.float64)[held]
    else:
        img = {k: v for k, v in maps.to_images(problem.gbuffer).items()}
        lh = search_lights(problem.scene, problem.camera, images, img, float(intensity),
                           LightSearchConfig(), saturation=problem.saturation).lights
        lh = polish_lights(problem, held, maps, lh, intensity, light_polish)
    out = []
    with dr.suspend_grad():
        for i in range(len(held)):
            target = r.make_target(images[i:i + 1], problem.saturation)
            vis = problem.visibility(lh[i:i + 1], per_light=False)
            out.append(float(r.loss(r.shade(maps, lh[i:i + 1], float(intensity), vis), target)[0]))
    return np.asarray(out)
