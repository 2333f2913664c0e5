"""Pixel arithmetic shared by every layer: luminance, the sRGB transfer function, area
downsampling, and the saturation rule (:class:`SaturationRule`).

Pure numpy; nothing here imports Mitsuba, torch or the rest of the package.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# ------------------------------------------------------------------------------ saturation
#: Values of :attr:`SaturationRule.mode`.
SATURATION_MODES = ("censor", "drop")


@dataclass(frozen=True)
class SaturationRule:
    """When a pixel counts as saturated (clipped by the camera) and what the fit does with it.

    The one home of the rule: the fit's loss, its light search, the initializers and the
    capture and video readers all take their thresholds from an instance of this class
    (``FitConfig.saturation_rule`` in a fit, the default instance elsewhere).
    """

    linear: float = 0.99
    """A channel of a linear frame at or above this is saturated: its true value is only known
    to be at least this. The loss (see ``mode``), the light search and the frame checks use it."""
    level_8bit: float = 0.99
    """A channel of an 8-bit sRGB capture at or above this fraction of the 8-bit scale is
    clipped (0.99: levels 253-255). The capture writes such pixels as white."""
    mode: str = "censor"
    """What the loss does with saturated channels: ``censor`` keeps them as one-sided terms
    (the prediction is penalised only below :attr:`linear`), ``drop`` removes their pixels."""

    def __post_init__(self):
        if not (np.isfinite(self.linear) and float(self.linear) > 0.0):
            raise ValueError(f"SaturationRule.linear: expected a positive threshold, got {self.linear!r}")
        if not 0.0 < float(self.level_8bit) <= 1.0:
            raise ValueError(f"SaturationRule.level_8bit: expected a value in (0, 1], got {self.level_8bit!r}")
        if self.mode not in SATURATION_MODES:
            raise ValueError(f"SaturationRule.mode: expected one of {SATURATION_MODES}, got {self.mode!r}")

    @property
    def level_8bit_linear(self) -> float:
        """:attr:`level_8bit` in linear units (``srgb_to_linear``, computed in float32)."""
        return float(srgb_to_linear(np.float32(self.level_8bit)))

    @property
    def collocated_linear(self) -> float:
        """The initializers' threshold on the linear collocated image: :attr:`level_8bit_linear`
        rounded to three decimals (0.977 for the default 0.99)."""
        return round(self.level_8bit_linear, 3)

    def clipped_8bit(self, img) -> np.ndarray:
        """``(..., H, W)`` bool: any channel of the 8-bit image ``(..., H, W, 3)`` at or above
        :attr:`level_8bit` of 255."""
        return (np.asarray(img) >= self.level_8bit * 255.0 - 1e-6).any(axis=-1)

    def collocated_mask(self, collocated) -> np.ndarray:
        """``(H, W)`` bool: pixels of the linear collocated image with a channel at or above
        :attr:`collocated_linear` (compared in float64)."""
        return (np.asarray(collocated, dtype=np.float64) >= self.collocated_linear).any(-1)


#: Rec. 709 luminance weights of linear RGB.
LUMINANCE = (0.2126, 0.7152, 0.0722)


def luminance(img, dtype=np.float64) -> np.ndarray:
    """Rec. 709 luminance of linear RGB ``(..., 3)``, computed in ``dtype``."""
    return np.asarray(img, dtype=dtype) @ np.asarray(LUMINANCE, dtype=dtype)


def srgb_to_linear(x: np.ndarray) -> np.ndarray:
    """The sRGB transfer function's inverse, for values in [0, 1]."""
    x = np.asarray(x, dtype=np.float32)
    return np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4).astype(np.float32)


def linear_to_srgb(x: np.ndarray) -> np.ndarray:
    """The sRGB transfer function, clipping to [0, 1] first."""
    x = np.clip(np.asarray(x, dtype=np.float32), 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055).astype(np.float32)


def area_downsample(images: np.ndarray, factor: int) -> np.ndarray:
    """Average-pool ``(..., H, W, C)`` images by an integer factor."""
    if factor == 1:
        return images
    *lead, H, W, C = images.shape
    h, w = H // factor, W // factor
    x = images[..., :h * factor, :w * factor, :].reshape(*lead, h, factor, w, factor, C)
    return x.mean(axis=(-4, -2))
