"""A try-and-compare search of the starting k_s and α (after the light search).

The initializers start every pixel at one constant k_s and α. docs/accuracy.md shows that the
fit then stays in the basin of that start: on the bundled demo object (copper, k_s ≈ 0.41 on
average, α 0.19) the default start (0.1, 0.4) ends at k_s 0.22 / α 0.26 with a loss of 0.039,
while the truth scores 0.000, and the loss rises in every direction of k_s and α alone around
the fit, because the normals, k_d and lights have adapted to the wrong specular. Started at
(0.4, 0.2), the same fit ends at spe 0.067 and rou 0.052.

Like the paper's light search, this stage tries a small grid of constant (k_s, α) starts. Each
candidate runs a short refinement (the shared basis, so that the highlights of all pixels of a
material vote together; the unknown lights move as in the fit) and is scored by its mean loss
over the last iterations. Probes with the lights held scored every start within 20% of each
other on the demo object and picked a wrong one; with the lights free they reach the losses of
whole fits. The best probe is then continued alone (``polish``), and its k_d, k_s, α and
normals are what the latent stage (or the baseline) starts from: its normals are composed into
n_b with a flat n_d, so that the encoder's n_d does not have to reproduce them. Returning the
initializer's normals instead made the latent stage start at 8× the probe's loss
(docs/accuracy.md, section 7).
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from .held_back import held_back_frames, held_back_loss, paired_gain, with_frames_held_back


@dataclass
class SpecularSearchConfig:
    """Settings of :func:`search_specular`."""

    specular: tuple = (0.04, 0.15, 0.4)
    """Candidate constant k_s (all three channels): a dielectric's, a middle and a metal's."""
    roughness: tuple = (0.03, 0.1, 0.25, 0.5)
    """Candidate constant α, down to a narrow lobe (0.03, near the model's minimum of 0.02) so
    that a small, sharp highlight has a start that can hold it."""
    iterations: int = 150
    """Refinement iterations per candidate (0: no search, the initializer's constants stay)."""
    optimize_lights: bool = True
    """Let the probes move the (unknown) lights, as the fit will."""
    lr: float = 5e-3
    """Adam learning rate of the probes (higher than the refinement's, so that k_d and the
    basis can move in few iterations)."""
    score_last: int = 10
    """A candidate's score is its mean loss over this many last iterations."""
    materials: int = 6
    """Basis materials of the probes' shared k_s and α (0: per pixel)."""
    specular_chroma: float = 0.0
    """The probes' grey-specular prior (:attr:`RefineConfig.specular_chroma`)."""
    metal_regions: int = 0
    """After the polish, the number of k-means regions (:attr:`metal_features`) of the start in
    which the metal hypothesis is tried (0, the default: none; docs/accuracy.md section 11
    measured 8: diff better in every row of the quick Table 1, roughness and lights worse, so it
    is not on by default). Under lights near the camera a broad lobe looks like a
    diffuse term, so a metal is easily fitted as a coloured diffuse albedo with a weak
    specular: each region that looks dielectric gets its albedo moved into k_s (k_d to
    ``metal_diffuse`` of itself), and the region keeps that start when a short refinement from
    it ends below the same refinement from the unchanged start. When several regions pass,
    their union is tried too and kept only if it ends below the best single region."""
    metal_iterations: int = 300
    """Refinement iterations of each metal trial (and of the reference it is compared with)."""
    metal_diffuse: float = 0.05
    """The fraction of k_d that a metal trial leaves in k_d."""
    metal_features: tuple = (1.0, 0.0, 0.5)
    """Weights of the k_d, α and k_s features of the metal trials' regions
    (:func:`mi_svbrdf.fit.sharing.material_features`). Quick benchmark, Opt_2, a driver
    (docs/accuracy.md section 11): with (1, 0, 0.5) trials were kept on 00, 03 and 17, and diff
    fell from 0.026 / 0.081 / 0.111 to 0.022 / 0.041 / 0.096; (1, 0, 0) kept none on 17 and made
    00 worse."""
    metal_min_share: float = 0.03
    """Regions smaller than this share of the object's pixels are not tried."""
    linear_starts: bool = False
    """Besides the constant (k_s, α) grid, try one start per candidate α whose k_d and k_s are
    solved per pixel from the frames (:func:`linear_albedo`): with α and the normals held, the
    image is linear in k_d and k_s, so the split between the two is read from how each pixel's
    brightness changes from frame to frame, not from the initializer's diffuse-only reading of
    the collocated image. Off by default: such a start can win a probe on a lower loss and still
    end with worse k_s (docs/accuracy.md, section 12)."""
    linear_ridge: float = 0.05
    """Ridge weight of :func:`linear_albedo`'s per-pixel solve, towards the plain start's k_d and
    k_s (relative to each pixel's own normal-equation diagonal), for pixels whose frames cannot
    tell the two terms apart."""
    keep_normals: bool = True
    """The start the search returns carries its best probe's normals (composed into n_b, n_d
    flat), which moved with its maps, instead of the initializer's. On the quick benchmark
    (Opt_2, 6 objects, docs/accuracy.md) this lowered every mean error: nrm 4.80° → 3.75°,
    diff 0.083 → 0.072, spe 0.105 → 0.088, rou 0.147 → 0.126, light 0.058 → 0.044."""
    held_back: int = 4
    """Every ``held_back``-th frame (of the frames whose light is not fixed) is held back from
    the probes and the polishes and decides between the best probe and the plain start (the
    initializer's constant k_s and α, polished the same way): each is scored on the held-back
    frames, with their lights searched for its maps (:func:`mi_svbrdf.fit.lights.search_lights`),
    and the plain start is kept when the data prefers it clearly (:attr:`held_back_z`). So the
    search never returns a start the data likes less than the one it replaces. 0: no frames
    held back, the best probe is always kept."""
    held_back_z: float = 2.0
    """The plain start replaces the search's pick only when its held-back loss is lower by more
    than this many standard errors of the per-frame differences (a paired test over the
    held-back frames), so that a tie, where the held-back lights' own error decides, keeps the
    search."""
    decision_light_polish: int = 150
    """Light-only refinement steps (:func:`mi_svbrdf.fit.held_back.polish_lights`) of the held-back
    frames' searched lights before each candidate is scored on them, in every held-back decision
    of the search (the pick against the plain start, the metal and scale trials); 0: the searched
    lights as they are. The paper's grid search leaves those lights several times further from the
    truth than the fitted frames' (docs/accuracy.md, section 16), and that error then weighs in the
    score as much as the maps do: on the wild set's glossy sphere the search found the narrow lobe
    and the decision, scored under those lights, threw it away. Quick protocol, three fits per
    object (``benchmarks/perturbation_floor.py``, docs/accuracy.md section 18): on the benchmark's six
    objects no decision changes (every fit the same to the bit); on the wild set, which was not
    tuned on, 7 of 18 decisions change, the mean α error falls 27% (0.204 → 0.149) and the α
    correlation rises from 0.42 to 0.57, the lights 14% better; the glossy sphere's α error goes
    0.35 → 0.03, at the cost of normals (0.57° → 1.04°) and renders (relight_wide +19% in the mean,
    almost all of it the sphere's sharper highlights)."""
    polish: int = 1000
    """Further refinement iterations of the best probe alone, from where it ended (its maps,
    normals and lights), before its start is returned (the fit caps it at its longest stage).
    Quick benchmark, Opt_2 means (docs/accuracy.md): polish 0 / 150 / 300 / 1000 gave nrm 3.75° /
    3.22° / 2.76° / 2.57°, spe 0.088 / 0.081 / 0.074 / 0.070, diff 0.072 / 0.064 / 0.060 / 0.056."""
    all_frames_polish: int = 0
    """After the held-back decision, the kept start is refined this many more iterations on every
    frame, the held-back ones included (0: none). The probes and both polishes see only the frames
    that are not held back, so without it the start is fitted to a quarter fewer frames (fewer
    highlights) than the stages after it (docs/accuracy.md, section 12)."""
    refit: bool = True
    """Decide on the held-back split, then fit the winner on every frame: the best probe and the
    plain start are polished only :attr:`decision_polish` iterations on the frames not held back,
    the held-back frames decide between them, and the winner's own probe (from its constant start)
    and its :attr:`polish` are then run again on all frames, from the light search's lights. So
    the start that the later stages get has seen every frame's highlights, as with no held-back
    frames, and the decision still guards against a search that the data likes less than the plain
    start. Off: the decision's polishes (on three quarters of the frames) are the start. Quick
    protocol, Opt_2, 2026-12-20 (docs/accuracy.md, section 12c): on the benchmark's 6 quick objects
    every mean error is lower (diff 0.0675 → 0.0582, nrm 3.49° → 2.58°, light 0.042 → 0.024); on
    the wild set, which was not tuned on, 5 of 8 means are lower (nrm 1.87° → 1.71°, relight_wide
    0.0274 → 0.0246, light 6 of 6 objects) and diff and rou are 3.5% higher. It also costs 250
    iterations less than the polishes it replaces. With :attr:`metal_regions`, the metal trials run
    on the split too, from the decision's maps, before the refit (where the held-back frames are
    still unseen), and the region they keep is converted in the winner's all-frame probe before
    its polish."""
    decision_polish: int = 300
    """With :attr:`refit`, the iterations of the two polishes that the held-back decision compares."""
    scale_trials: tuple = ()
    """With :attr:`refit` and held-back frames: ``(k_s factor, α factor)`` pairs tried on the
    decision's maps before the refit (empty, the default: none). Each scales k_s and α of every
    pixel (a narrower lobe, a higher specular level), is refined :attr:`metal_iterations` on the
    frames not held back, and is kept when it beats the same refinement of the unscaled maps on
    the held-back frames by more than :attr:`held_back_z` standard errors (the best such pair
    when several do); the refit's all-frame probe is then scaled the same way before its polish.
    A broad lobe fitted to a glossy surface, or a metal's k_s left at two thirds of its level, are
    the local minima these reach (docs/accuracy.md, section 13)."""
    scale_after_latent: bool = False
    """Run :attr:`scale_trials` after the latent stage instead (on its maps and lights, with the
    refinement's settings, before the refinement; :func:`scale_after_latent`), not in the search.
    By then the lights and normals are those of the latent stage, closer to the truth than the
    search's; the latent stage has seen the held-back frames too, which favours the unscaled maps,
    so a scaling kept there is one the data prefers despite that bias. Off by default."""


@dataclass
class SpecularSearchResult:
    """Outcome of :func:`search_specular`."""

    specular: float
    """The chosen constant k_s (the plain start's mean k_s when the held-back frames kept it)."""
    roughness: float
    """The chosen constant α (the plain start's mean α when the held-back frames kept it)."""
    scores: list = field(default_factory=list)
    """``(k_s, α, score)`` of every candidate, in the order tried."""
    maps: object = None
    """The best probe's ``SVBRDFMaps``: its k_d, k_s and α, the initial normals."""
    mean_specular: float = 0.0
    """Mean k_s of :attr:`maps` over the object."""
    mean_roughness: float = 0.0
    """Mean α of :attr:`maps` over the object."""
    metal: list = field(default_factory=list)
    """One dict per metal trial (:attr:`SpecularSearchConfig.metal_regions`): the region's
    ``share`` of the pixels, the training ``score`` of the trial and of its ``reference``, their
    mean held-back losses (``held_back``, ``held_back_reference``; None without held-back
    frames), the ``gain`` of the trial over the reference with its ``noise`` (standard error),
    and whether it was ``kept``. When several regions passed, the last entry is their union,
    whose reference is the best single region."""
    held_back: dict | None = None
    """The held-back decision (:attr:`SpecularSearchConfig.held_back`): the frames, the
    held-back losses of the search's pick and of the plain start, and which was kept; None
    without held-back frames."""

    def summary(self) -> dict:
        """For summary.json."""
        return {"start_specular": self.specular, "start_roughness": self.roughness,
                "mean_specular": round(self.mean_specular, 5), "mean_roughness": round(self.mean_roughness, 5),
                "scores": [[k, a, round(s, 6)] for k, a, s in self.scores],
                "metal": list(self.metal),
                "held_back": self.held_back}


def search_specular(problem, maps, lights, intensity: float,
                    config: SpecularSearchConfig | None = None, known_lights: bool = False) -> SpecularSearchResult:
    """Pick the constant (k_s, α) start whose short refinement reaches the lowest loss.

    Args:
        problem: the :class:`~mi_svbrdf.fit.problem.FitProblem`.
        maps: the initial ``SVBRDFMaps`` (their k_d and normals are kept for every candidate).
        lights: ``(N, 3)`` light positions of every frame of the problem.
        intensity: the flash intensity.
        config: :class:`SpecularSearchConfig`.
        known_lights: the lights are known: the probes never move them.
    """
    import drjit as dr
    import mitsuba as mi
    from ..model import compose_normal
    from ..render import SVBRDFMaps
    from .refine import RefineConfig, refine
    from .sharing import SharingConfig
    cfg = config or SpecularSearchConfig()
    if not cfg.specular or not cfg.roughness:
        raise ValueError("SpecularSearchConfig: specular and roughness need at least one candidate each")
    if min(cfg.polish, cfg.all_frames_polish, cfg.decision_polish, cfg.decision_light_polish) < 0:
        raise ValueError(f"SpecularSearchConfig.polish / all_frames_polish / decision_polish / decision_light_polish: "
                         f"expected iterations >= 0, got {cfg.polish} / {cfg.all_frames_polish} / "
                         f"{cfg.decision_polish} / {cfg.decision_light_polish}")
    if cfg.metal_regions < 0 or (cfg.metal_regions > 0 and cfg.metal_iterations < 1):
        raise ValueError(f"SpecularSearchConfig.metal_regions / metal_iterations: expected regions >= 0 and, "
                         f"with regions, iterations >= 1; got {cfg.metal_regions} / {cfg.metal_iterations}")
    if not 0.0 <= cfg.metal_diffuse < 1.0:
        raise ValueError(f"SpecularSearchConfig.metal_diffuse: expected a fraction in [0, 1), got {cfg.metal_diffuse}")
    if not cfg.held_back_z >= 0:
        raise ValueError(f"SpecularSearchConfig.held_back_z: expected >= 0, got {cfg.held_back_z}")
    if cfg.held_back < 0 or cfg.held_back == 1:
        raise ValueError(f"SpecularSearchConfig.held_back: expected 0 or a step >= 2, got {cfg.held_back}")
    P = problem.renderer.P
    rc = RefineConfig(iterations=cfg.iterations, lr=cfg.lr, optimize_lights=cfg.optimize_lights and not known_lights,
                      sharing=SharingConfig(materials=cfg.materials), specular_chroma=cfg.specular_chroma)
    held = held_back_frames(problem, cfg.held_back)
    train = problem if held is None else with_frames_held_back(problem, held)
    scores, best = [], None

    def constant(ks, a, on=None):
        return SVBRDFMaps(maps.diffuse, mi.Color3f(np.full((3, P), ks, np.float32)),
                          mi.Float(np.full(P, a, np.float32)), maps.detail_normal, maps.base_normal)

    def linear(ks, a, on=None):
        return linear_albedo(on or train, maps, lights, intensity, a, cfg.linear_ridge)
    for ks in cfg.specular:
        for a in cfg.roughness:
            r = refine(train, constant(ks, a), lights, rc, progress=False, intensity=intensity)
            scores.append((float(ks), float(a), _score(r.record.losses, cfg.score_last)))
            if best is None or scores[-1][2] < best[0][2]:
                best = (scores[-1], r.maps, r.lights, r.intensity, float(ks), constant)
    if cfg.linear_starts:
        for a in cfg.roughness:
            cand = linear(None, a)
            r = refine(train, cand, lights, rc, progress=False, intensity=intensity)
            scores.append(("linear", float(a), _score(r.record.losses, cfg.score_last)))
            if scores[-1][2] < best[0][2]:
                best = (scores[-1], r.maps, r.lights, r.intensity, float(np.mean(np.asarray(cand.specular))), linear)
    (best_ks, a, _), m, best_lights, best_I, ks, start_of = best
    refit = held is not None and cfg.refit
    flat = dr.zeros(mi.Vector3f, P)
    flat.z = 1.0
    # the probe's composed normal as n_b, with a flat n_d (the polish starts from it too)
    composed = lambda x: SVBRDFMaps(x.diffuse, x.specular, x.roughness, flat,
                                    dr.normalize(compose_normal(x.base_normal, x.detail_normal)))
    polish = replace(rc, iterations=cfg.decision_polish if refit else cfg.polish)
    if polish.iterations > 0:                            # the best probe goes on alone, from where it ended
        r = refine(train, composed(m), best_lights, polish, progress=False, intensity=intensity)
        m, best_lights, best_I = r.maps, r.lights, r.intensity
    decision = None
    if held is not None:
        # the plain start, polished the same way, against the search's pick, on frames neither saw
        plain, plain_lights, plain_I = maps, lights, intensity
        if polish.iterations > 0:
            r = refine(train, maps, lights, polish, progress=False, intensity=intensity)
            plain, plain_lights, plain_I = r.maps, r.lights, r.intensity
        f_search = held_back_loss(problem, held, m, best_I, known_lights, lights, cfg.decision_light_polish)
        f_plain = held_back_loss(problem, held, plain, plain_I, known_lights, lights, cfg.decision_light_polish)
        gain, noise = paired_gain(f_search, f_plain)
        keep_plain = gain > cfg.held_back_z * noise
        decision = {"frames": [int(i) for i in held], "search": round(float(np.mean(f_search)), 6),
                    "plain": round(float(np.mean(f_plain)), 6), "gain": round(gain, 6), "noise": round(noise, 6),
                    "kept": "plain" if keep_plain else "search"}
        if keep_plain:                # the start is the plain one: report its constants
            m, best_lights, best_I = plain, plain_lights, plain_I
            ks, a = float(np.mean(np.asarray(maps.specular))), float(np.mean(np.asarray(maps.roughness)))
    metal, metal_region, scaling, scale_record = [], None, None, []
    if refit and cfg.metal_regions > 0:    # decided on the split, where the held-back frames are unseen
        _, metal, metal_region = _metal_trials(problem, train, held, composed(m), best_lights, rc, cfg, best_I,
                                               known_lights)
    if refit and cfg.scale_trials and not cfg.scale_after_latent:
        start = composed(m) if metal_region is None else metal_converted(composed(m), metal_region, cfg.metal_diffuse)
        scaling, scale_record = _scale_trials(problem, train, held, start, best_lights, rc, cfg, best_I, known_lights)
    if refit:                      # the winner again, on every frame: its probe (the search's), its polish
        m, best_lights, best_I = maps, lights, intensity
        if not keep_plain:
            r = refine(problem, start_of(best_ks, a, problem), lights, rc, progress=False, intensity=intensity)
            m, best_lights, best_I = composed(r.maps), r.lights, r.intensity
        if metal_region is not None:          # the kept metal region, converted in the winner's maps
            m = metal_converted(composed(m), metal_region, cfg.metal_diffuse)
        if scaling is not None:               # the kept scaling, in the winner's maps
            m = scaled_maps(composed(m), *scaling)
        if cfg.polish > 0:
            r = refine(problem, m, best_lights, replace(rc, iterations=cfg.polish), progress=False,
                       intensity=best_I)
            m, best_lights, best_I = r.maps, r.lights, r.intensity
    if held is not None and cfg.all_frames_polish > 0:      # the kept start, on every frame
        r = refine(problem, composed(m), best_lights, replace(rc, iterations=cfg.all_frames_polish), progress=False,
                   intensity=best_I)
        m, best_lights, best_I = r.maps, r.lights, r.intensity
    if cfg.metal_regions > 0 and not refit:
        m, metal, _ = _metal_trials(problem, train, held, composed(m), best_lights, rc, cfg, best_I, known_lights)
    m = composed(m) if cfg.keep_normals else \
        SVBRDFMaps(m.diffuse, m.specular, m.roughness, maps.detail_normal, maps.base_normal)
    if decision is not None and cfg.scale_trials and not cfg.scale_after_latent:
        decision = dict(decision, scale_trials=scale_record)
    return SpecularSearchResult(specular=ks, roughness=a, scores=scores, maps=m, metal=metal, held_back=decision,
                                mean_specular=float(np.mean(np.asarray(m.specular))),
                                mean_roughness=float(np.mean(np.asarray(m.roughness))))


def linear_albedo(problem, maps, lights, intensity: float, alpha: float, ridge: float = 0.05):
    """``maps`` with α set to ``alpha`` and k_d, k_s solved per pixel and channel from the frames.

    With the normals, lights and α held, a pixel's value under frame i is
    ``M_i + k_d D_i + k_s S_i`` (``M`` the Schlick term's share of the specular at k_s = 0), so
    k_d and k_s follow from a 2×2 weighted least-squares solve over the frames, weighted by
    ``1 / (y + ε)²`` as the fit's log loss weighs relative errors. Lanes out of the loss (weight 0:
    held-back or dropped frames) and censored (saturated) channels do not count. A ridge of
    ``ridge`` times each diagonal term pulls towards ``maps``' own k_d and k_s, where the frames
    cannot tell the terms apart; a negative solution is re-solved with that term at 0. The
    result is clipped to [0, 1]."""
    import drjit as dr
    import mitsuba as mi
    from ..render import SVBRDFMaps
    from ..render.deferred import LOG_EPS
    r, t = problem.renderer, problem.target
    P, N = r.P, problem.count
    al = mi.Float(np.full(P, alpha, np.float32))
    const = lambda v: mi.Color3f(np.full((3, P), v, np.float32))
    start = lambda kd, ks: SVBRDFMaps(kd, ks, al, maps.detail_normal, maps.base_normal)
    pts = np.asarray(lights, np.float32)
    with dr.suspend_grad():
        vis = problem.visibility(pts, per_light=False)
        lanes = lambda kd, ks: np.asarray(r.shade(start(const(kd), const(ks)), pts, float(intensity), vis),
                                          np.float64)[0].reshape(N, P)
        m0 = lanes(0.0, 0.0)
        d = lanes(1.0, 0.0) - m0
        sp = lanes(0.0, 1.0) - m0
    y = np.asarray(t.images, np.float64).reshape(3, N, P)
    w = np.asarray(t.weight, np.float64).reshape(N, P)[None] / (y + LOG_EPS) ** 2
    if t.censored is not None:
        w = np.where(np.asarray(t.censored).reshape(3, N, P) > 0.5, 0.0, w)
    res = y - m0[None]
    a, b, c = (w * d * d).sum(1), (w * d * sp).sum(1), (w * sp * sp).sum(1)
    u, v = (w * d * res).sum(1), (w * sp * res).sum(1)
    kd0, ks0 = np.asarray(maps.diffuse, np.float64), np.asarray(maps.specular, np.float64)
    ld, ls = ridge * a + 1e-12, ridge * c + 1e-12
    u, v, a, c = u + ld * kd0, v + ls * ks0, a + ld, c + ls
    det = a * c - b * b
    kd = (c * u - b * v) / det
    ks = (a * v - b * u) / det
    kd, ks = np.where(ks < 0, u / a, kd), np.where(ks < 0, 0.0, ks)
    ks, kd = np.where(kd < 0, v / c, ks), np.where(kd < 0, 0.0, kd)
    kd, ks = np.clip(kd, 0.0, 1.0).astype(np.float32), np.clip(ks, 0.0, 1.0).astype(np.float32)
    return start(mi.Color3f(np.ascontiguousarray(kd)), mi.Color3f(np.ascontiguousarray(ks)))


def _score(losses: list, last: int) -> float:
    """A short refinement's score: its mean loss over the ``last`` iterations
    (:attr:`SpecularSearchConfig.score_last`)."""
    return float(np.mean(losses[-max(1, min(last, len(losses))):]))


def metal_converted(m, sel, metal_diffuse: float):
    """``m`` with the metal hypothesis in the pixels ``sel`` (``(P,)`` bool): their k_d moved into
    k_s (capped at 0.95) but for ``metal_diffuse`` of it (:attr:`SpecularSearchConfig.metal_diffuse`)."""
    import mitsuba as mi
    from ..render import SVBRDFMaps
    kd, ks = np.asarray(m.diffuse).T, np.asarray(m.specular).T
    kd2, ks2 = kd.copy(), ks.copy()
    ks2[sel] = np.minimum(ks[sel] + (1.0 - metal_diffuse) * kd[sel], 0.95)
    kd2[sel] = metal_diffuse * kd[sel]
    return SVBRDFMaps(mi.Color3f(np.ascontiguousarray(kd2.T)), mi.Color3f(np.ascontiguousarray(ks2.T)),
                      m.roughness, m.detail_normal, m.base_normal)


def scaled_maps(m, specular: float, roughness: float):
    """``m`` with k_s × ``specular`` (clipped to [0, 0.95]) and α × ``roughness`` (clipped to
    the model's range) in every pixel."""
    import mitsuba as mi
    from ..model import ALPHA_MAX, ALPHA_MIN
    from ..render import SVBRDFMaps
    ks = np.clip(np.asarray(m.specular) * float(specular), 0.0, 0.95).astype(np.float32)
    al = np.clip(np.asarray(m.roughness) * float(roughness), ALPHA_MIN, ALPHA_MAX).astype(np.float32)
    return SVBRDFMaps(m.diffuse, mi.Color3f(np.ascontiguousarray(ks)), mi.Float(al), m.detail_normal, m.base_normal)


def scale_after_latent(problem, maps, lights, intensity: float, refine_config, cfg: SpecularSearchConfig,
                       known_lights: bool) -> tuple:
    """``(maps, record)``: the latent stage's ``maps`` scaled by the :attr:`~SpecularSearchConfig.scale_trials`
    pair that the held-back frames prefer (:attr:`~SpecularSearchConfig.scale_after_latent`), or
    unchanged; ``record`` lists every trial (None without held-back frames or trials). The
    trials refine with ``refine_config`` for :attr:`~SpecularSearchConfig.metal_iterations`."""
    held = held_back_frames(problem, cfg.held_back)
    if held is None or not cfg.scale_trials:
        return maps, None
    train = with_frames_held_back(problem, held)
    scaling, record = _scale_trials(problem, train, held, maps, lights, refine_config, cfg, intensity, known_lights)
    return (maps if scaling is None else scaled_maps(maps, *scaling)), record


def _scale_trials(problem, train, held, m, lights, rc, cfg: SpecularSearchConfig, intensity,
                  known_lights: bool) -> tuple:
    """(the kept ``(k_s factor, α factor)`` of :attr:`SpecularSearchConfig.scale_trials`, or
    None; the trials' records): each scaled start and the unscaled one are refined alike on the
    frames of ``train`` and compared on the held-back frames ``held`` (paired test)."""
    from .refine import refine
    trial_cfg = replace(rc, iterations=cfg.metal_iterations)

    def run(start):
        r = refine(train, start, lights, trial_cfg, progress=False, intensity=intensity)
        return held_back_loss(problem, held, r.maps, r.intensity, known_lights, lights, cfg.decision_light_polish)
    reference = run(m)
    records, best = [], None
    for fs, fa in cfg.scale_trials:
        f = run(scaled_maps(m, fs, fa))
        gain, noise = paired_gain(reference, f)          # > 0: the scaled start is lower on held-back frames
        kept = gain > cfg.held_back_z * noise
        records.append({"specular": float(fs), "roughness": float(fa), "held_back": round(float(np.mean(f)), 6),
                        "held_back_reference": round(float(np.mean(reference)), 6), "gain": round(gain, 6),
                        "noise": round(noise, 6), "kept": False})
        if kept and (best is None or gain > best[0]):
            best = (gain, (float(fs), float(fa)), len(records) - 1)
    if best is None:
        return None, records
    records[best[2]]["kept"] = True
    return best[1], records


#: A region whose mean k_d is below this is a metal already: no metal trial.
METAL_DIFFUSE_MIN = 0.03


def _metal_trials(problem, train, held, m, lights, rc, cfg: SpecularSearchConfig, intensity,
                  known_lights: bool) -> tuple:
    """The metal hypothesis per region of ``m`` (:attr:`SpecularSearchConfig.metal_regions`):
    (the maps with the accepted region converted, the trials' records, the accepted region as a
    ``(P,)`` bool array or None).

    Each trial and its reference (the same short refinement from ``m`` unconverted) run on the
    frames of ``train``. With held-back frames (``held``), a trial is kept only when it is better
    on them by more than :attr:`SpecularSearchConfig.held_back_z` standard errors of the paired
    per-frame differences; without them, when its training loss is lower."""
    from .refine import refine
    from .sharing import kmeans, material_features
    kd, ks, al = np.asarray(m.diffuse).T, np.asarray(m.specular).T, np.asarray(m.roughness)
    _, labels = kmeans(material_features(kd, ks, al, cfg.metal_features), cfg.metal_regions, seed=0)
    trial_cfg = replace(rc, iterations=cfg.metal_iterations)

    def run(start):
        """(training score, held-back losses per frame or None) of a short refinement."""
        r = refine(train, start, lights, trial_cfg, progress=False, intensity=intensity)
        score = _score(r.record.losses, cfg.score_last)
        return score, None if held is None else held_back_loss(problem, held, r.maps, r.intensity, known_lights,
                                                               lights, cfg.decision_light_polish)

    def better(trial, ref) -> tuple:
        """(kept, gain, noise): ``trial`` beats ``ref`` (held-back paired test, or training loss)."""
        if held is None:
            return trial[0] < ref[0], ref[0] - trial[0], 0.0
        gain, noise = paired_gain(ref[1], trial[1])          # > 0: the trial is lower on held-back frames
        return gain > cfg.held_back_z * noise, gain, noise

    def converted(sel):
        return metal_converted(m, sel, cfg.metal_diffuse)

    def record(share, t, r, verdict):
        held_mean = (lambda x: None if x[1] is None else round(float(np.mean(x[1])), 6))
        return {"share": round(share, 4), "score": round(t[0], 6), "reference": round(r[0], 6),
                "held_back": held_mean(t), "held_back_reference": held_mean(r),
                "gain": round(float(verdict[1]), 6), "noise": round(float(verdict[2]), 6), "kept": bool(verdict[0])}
    reference, trials, kept = None, [], []
    for j in range(int(labels.max()) + 1):
        sel = labels == j
        share = float(sel.mean())
        if share < cfg.metal_min_share or kd[sel].mean() < METAL_DIFFUSE_MIN:    # small, or already metal
            continue
        if reference is None:
            reference = run(m)
        t = run(converted(sel))
        verdict = better(t, reference)
        trials.append(record(share, t, reference, verdict))
        if verdict[0]:
            kept.append((-verdict[1], j, t))
    if not kept:
        return m, trials, None
    _, best_j, best_t = min(kept, key=lambda x: (x[0], x[1]))
    chosen = labels == best_j
    if len(kept) > 1:
        # the regions were tried one at a time: their union must beat the best of them
        union = np.isin(labels, [j for _, j, _ in kept])
        t = run(converted(union))
        verdict = better(t, best_t)
        trials.append(record(float(union.mean()), t, best_t, verdict))
        if verdict[0]:
            chosen = union
    return converted(chosen), trials, chosen
