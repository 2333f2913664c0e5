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


def held_back_loss(problem, held, maps, intensity: float, known_lights: bool, lights) -> np.ndarray:
    """The fit's loss on each of the frames ``held`` under ``maps`` (an array, one per frame):
    their lights are searched for these maps (the paper's light search), or taken from
    ``lights`` when the lights are known."""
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
    out = []
    with dr.suspend_grad():
        for i in range(len(held)):
            target = r.make_target(images[i:i + 1], problem.saturation)
            vis = problem.visibility(lh[i:i + 1], per_light=False)
            out.append(float(r.loss(r.shade(maps, lh[i:i + 1], float(intensity), vis), target)[0]))
    return np.asarray(out)
