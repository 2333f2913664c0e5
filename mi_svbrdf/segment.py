"""Object masks from the collocated image: threshold (Otsu by default), largest connected
component, holes filled. Used by the initializers and by the capture (video → scan)."""
from __future__ import annotations

import numpy as np

from .imaging import linear_to_srgb, luminance


def largest_component(mask: np.ndarray) -> np.ndarray:
    """The largest 8-connected component of a bool mask."""
    import cv2
    n, lab, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    if n <= 1:
        return np.zeros_like(mask, dtype=bool)
    return lab == (1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA])))


def fill_holes(mask: np.ndarray) -> np.ndarray:
    """Fill the holes of a bool mask: background regions that do not touch the image frame."""
    import cv2
    bg = (~mask).astype(np.uint8)
    n, lab = cv2.connectedComponents(bg, connectivity=4)
    border = np.unique(np.concatenate([lab[0], lab[-1], lab[:, 0], lab[:, -1]]))
    holes = bg.astype(bool) & ~np.isin(lab, border)
    return mask | holes


def mask_from_collocated(collocated: np.ndarray, threshold: float | None = None,
                         holes: bool = True, method: str = "otsu_log") -> np.ndarray:
    """Object mask from I_col: threshold, largest connected component, holes filled.

    ``threshold`` is on linear luminance; None picks Otsu's threshold on the log luminance
    (``method="otsu_log"``: in a dark room the background sits near the black level while the
    flash-lit object spans a decade or two, dark rim included) or on the sRGB-encoded luminance
    (``"otsu_srgb"``). Raises ``ValueError`` when nothing is left (an all-black image).
    """
    import cv2
    lum = luminance(collocated)
    if threshold is None:
        if method == "otsu_srgb":
            enc = linear_to_srgb(lum.astype(np.float32))
        elif method == "otsu_log":
            lo = 1.0 / (255.0 * 12.92)       # the first non-zero 8-bit sRGB level, linear
            enc = np.log(np.maximum(lum, lo))
            enc = (enc - np.log(lo)) / (np.log(max(lum.max(), lo * 2)) - np.log(lo))
        else:
            raise ValueError(f"mask method must be 'otsu_log' or 'otsu_srgb', got {method!r}")
        enc = np.round(np.clip(enc, 0, 1) * 255).astype(np.uint8)
        if enc.max() == enc.min():
            raise ValueError("collocated image is uniform (all black or all saturated): "
                             "no object to mask")
        t, _ = cv2.threshold(enc, 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
        m = enc > t
    else:
        m = lum > float(threshold)
    m = largest_component(m)
    if holes:
        m = fill_holes(m)
    if not m.any():
        raise ValueError("no object found in the collocated image (mask is empty); "
                         "give a mask or a lower mask_threshold")
    return m
