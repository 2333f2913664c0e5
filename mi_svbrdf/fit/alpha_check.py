"""Which pixels' roughness the frames support: a second refinement from narrow lobes, compared.

Where no frame catches a pixel's highlight, a broad faint lobe and a narrow unseen one give
nearly the same images, and the prior decides α (docs/accuracy.md, section 20: on the wild set's
glossy dielectric the fit ends near α 0.6, the same refinement started from α 0.05 ends near the
true 0.03–0.1, and their losses differ by 3%, the same margin as on benchmark objects where the
broad fit is the right one). Coverage cannot single
those pixels out, since a broad lobe is covered by many frames.

This check asks the frames. After the refinement it runs the same refinement again, from the
same start but with every pixel's α set to :attr:`AlphaCheckConfig.alpha`, and compares the two
fits pixel by pixel. A pixel's α is *unsupported* where the two fits' α differ by more than
:attr:`AlphaCheckConfig.ratio` and the narrow fit explains that pixel's frames as well or better
(its summed loss at most :attr:`AlphaCheckConfig.loss_margin` above the fit's, plus
:attr:`AlphaCheckConfig.loss_floor` per observation). The fit's maps are not changed;
``confidence.exr``'s B channel is 0 on unsupported pixels.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from ..model import ALPHA_MAX, ALPHA_MIN
from ..render import as_points
from .common import StageResult


@dataclass(frozen=True)
class AlphaCheckConfig:
    """Settings of :func:`check_alpha`."""

    enabled: bool = True
    """Run the check after the refinement of a latent fit (it costs one more refinement). Off:
    ``confidence.exr`` rests on lobe coverage alone."""
    alpha: float = 0.05
    """The α every pixel starts from in the second refinement: a lobe narrow enough to show as a
    highlight wherever a frame covers it."""
    ratio: float = 2.0
    """The two fits' α count as different where one is more than this factor of the other."""
    loss_margin: float = 0.25
    """The narrow fit explains a pixel as well where its summed loss over the frames is at most
    this fraction above the fit's own at that pixel (plus :attr:`loss_floor`)."""
    loss_floor: float = 0.002
    """An absolute allowance per frame and channel, in the loss's units (|Δ log|): differences
    below 0.2% of a pixel's value, which no camera resolves, never count as evidence."""

    def __post_init__(self):
        if not ALPHA_MIN <= float(self.alpha) <= ALPHA_MAX:
            raise ValueError(f"AlphaCheckConfig.alpha: expected a value in [{ALPHA_MIN}, {ALPHA_MAX}], "
                             f"got {self.alpha!r}")
        if not float(self.ratio) > 1.0:
            raise ValueError(f"AlphaCheckConfig.ratio: expected a factor > 1, got {self.ratio!r}")
        for name in ("loss_margin", "loss_floor"):
            if not float(getattr(self, name)) >= 0.0:
                raise ValueError(f"AlphaCheckConfig.{name}: expected a value >= 0, got {getattr(self, name)!r}")


def pixel_loss(problem, maps, lights, intensity) -> np.ndarray:
    """``(P,)`` each object pixel's loss terms summed over the frames (the lane terms of
    :meth:`~mi_svbrdf.render.DeferredRenderer.loss`, with shadows as the fit casts them)."""
    import drjit as dr
    L = as_points(lights)
    with dr.suspend_grad():
        vis = problem.visibility(L, per_light=False)
        value = problem.renderer.shade(maps, L, float(intensity), vis)
        return problem.renderer.pixel_losses(value, problem.target)


def unsupported(alpha_fit, alpha_narrow, loss_fit, loss_narrow, observations: int,
                config: AlphaCheckConfig) -> np.ndarray:
    """``(P,)`` bool: pixels whose fitted α the frames do not support (module docstring);
    ``observations``: the loss terms summed into each pixel's loss (frames × 3 channels)."""
    a, b = np.asarray(alpha_fit, np.float64), np.asarray(alpha_narrow, np.float64)
    differ = np.abs(np.log(b / a)) > np.log(config.ratio)
    allowed = (1.0 + config.loss_margin) * np.asarray(loss_fit, np.float64) + config.loss_floor * observations
    return differ & (np.asarray(loss_narrow, np.float64) <= allowed)


def narrow_start(maps, alpha: float):
    """``maps`` with every pixel's α set to ``alpha``."""
    import mitsuba as mi
    return replace(maps, roughness=mi.Float(np.full(len(np.asarray(maps.roughness)), alpha, np.float32)))


def check_alpha(problem, fit: StageResult, narrow: StageResult, config: AlphaCheckConfig) -> tuple:
    """``(unsupported (P,) bool, summary dict)`` from the refined ``fit`` and the ``narrow`` one
    (the same refinement from :func:`narrow_start`)."""
    lf = pixel_loss(problem, fit.maps, fit.lights, fit.intensity)
    ln = pixel_loss(problem, narrow.maps, narrow.lights, narrow.intensity)
    out = unsupported(np.asarray(fit.maps.roughness), np.asarray(narrow.maps.roughness), lf, ln,
                      3 * problem.target.count, config)
    summary = {"alpha": float(config.alpha), "unsupported": round(float(out.mean()), 4),
               "loss_fit": round(float(lf.sum()), 6), "loss_narrow": round(float(ln.sum()), 6)}
    return out, summary
