"""Pixel arithmetic shared by every layer: luminance, the sRGB transfer function, area
downsampling, and the saturation thresholds with their meaning.

Pure numpy; nothing here imports Mitsuba, torch or the rest of the package.
"""
from __future__ import annotations

import numpy as np

# ------------------------------------------------------------------------------ saturation
#: A linear pixel value at or above this (any channel) is saturated for the fit: such pixels are
#: left out of the loss and of the light search.
SATURATION_LINEAR = 0.99
#: A captured 8-bit (sRGB-encoded) value at or above this fraction of the scale (any channel) is
#: clipped: 0.99 of 255 is levels 253-255.
SATURATION_8BIT = 0.99
#: :data:`SATURATION_8BIT` in linear units, for images already linearised:
#: ``srgb_to_linear(0.99)`` = 0.97720, used as 0.977 by the initializers since they were written.
SATURATION_8BIT_LINEAR = 0.977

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
