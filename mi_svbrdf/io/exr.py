"""Image I/O: float32 EXR (via OpenEXR) and 8-bit PNG/JPG (via OpenCV), written atomically.

All arrays are ``(H, W, C)`` numpy arrays; EXR maps are float32, 3 channels unless stated.
Errors name the file.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..imaging import linear_to_srgb, srgb_to_linear  # noqa: F401  (re-exported: the old home)
from .atomic import atomic_write, swap_in_dir  # noqa: F401  (re-exported: the old home)


class ImageError(ValueError):
    """A missing, unreadable or malformed image; the message names the file."""


def read_exr(path, channels: int | None = 3) -> np.ndarray:
    """Read an EXR as float32 ``(H, W, C)``. ``channels=3`` replicates a 1-channel image."""
    import OpenEXR
    path = Path(path)
    if not path.is_file():
        raise ImageError(f"{path}: file not found")
    try:
        with OpenEXR.File(str(path)) as f:
            chans = f.channels()
            if "RGB" in chans:
                arr = np.asarray(chans["RGB"].pixels, dtype=np.float32)
            elif "RGBA" in chans:
                arr = np.asarray(chans["RGBA"].pixels, dtype=np.float32)[..., :3]
            else:
                names = sorted(chans.keys())
                planes = [np.asarray(chans[n].pixels, dtype=np.float32) for n in names]
                arr = np.stack([p if p.ndim == 2 else p[..., 0] for p in planes], axis=-1)
    except ImageError:
        raise
    except Exception as e:  # OpenEXR raises generic errors for corrupt files
        raise ImageError(f"{path}: not a readable EXR file ({e})") from None
    if arr.ndim == 2:
        arr = arr[..., None]
    if channels is not None and arr.shape[-1] != channels:
        if arr.shape[-1] == 1:
            arr = np.repeat(arr, channels, axis=-1)
        else:
            raise ImageError(f"{path}: expected {channels} channels, found {arr.shape[-1]}")
    return np.ascontiguousarray(arr)


def _as_rgb(arr) -> np.ndarray:
    """float32 ``(H, W, C)`` from ``(H, W)``, one channel replicated to three."""
    a = np.asarray(arr, dtype=np.float32)
    if a.ndim == 2:
        a = a[..., None]
    if a.shape[-1] == 1:
        a = np.repeat(a, 3, axis=-1)
    return a


def write_exr(path, arr) -> Path:
    """Write ``arr`` ((H, W), (H, W, 1) or (H, W, 3)) as a float32 RGB EXR, atomically."""
    import OpenEXR
    path = Path(path)
    a = _as_rgb(arr)
    if a.ndim != 3 or a.shape[-1] != 3:
        raise ImageError(f"{path}: cannot write array of shape {a.shape} as RGB EXR")
    def write(tmp):
        hdr = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
        with OpenEXR.File(hdr, {"RGB": np.ascontiguousarray(a)}) as f:
            f.write(str(tmp))
    return atomic_write(path, write)


def _imread(path, what: str = "image"):
    """(path, the array OpenCV reads unchanged); ImageError naming the file when it cannot."""
    import cv2
    path = Path(path)
    if not path.is_file():
        raise ImageError(f"{path}: file not found")
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ImageError(f"{path}: not a readable {what}")
    return path, img


def read_ldr(path, linearize: bool = True) -> np.ndarray:
    """Read an 8/16-bit PNG/JPG as float32 RGB in [0, 1] (linearised from sRGB by default)."""
    path, img = _imread(path)
    scale = 65535.0 if img.dtype == np.uint16 else 255.0
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=-1)
    img = img[..., :3][..., ::-1].astype(np.float32) / scale
    return srgb_to_linear(img) if linearize else img


def read_image(path, linearize_ldr: bool = True) -> np.ndarray:
    """Read an EXR (linear) or an 8-bit image (sRGB, linearised) as float32 RGB."""
    p = Path(path)
    if p.suffix.lower() == ".exr":
        return read_exr(p)
    return read_ldr(p, linearize=linearize_ldr)


def write_png(path, arr, srgb: bool = True) -> Path:
    """Write a float image in [0, 1] as an 8-bit PNG (sRGB-encoded by default), atomically."""
    path = Path(path)
    a = _as_rgb(arr)
    a = linear_to_srgb(a) if srgb else np.clip(a, 0, 1)
    u8 = np.round(a[..., :3] * 255.0).astype(np.uint8)[..., ::-1]
    return atomic_write(path, lambda tmp: _imwrite(tmp, u8, path))


def read_mask(path) -> np.ndarray:
    """Read an 8-bit mask; returns a bool ``(H, W)`` array, nonzero meaning object."""
    path, m = _imread(path, "mask image")
    if m.ndim == 3:
        m = m[..., :3].max(axis=-1)
    return m > 0


def write_mask(path, mask) -> Path:
    """Write a bool mask as an 8-bit PNG (255 = object), atomically."""
    path = Path(path)
    return atomic_write(path, lambda tmp: _imwrite(tmp, (np.asarray(mask) > 0).astype(np.uint8) * 255, path))


def _imwrite(tmp, img, path):
    import cv2
    if not cv2.imwrite(str(tmp), img):
        raise ImageError(f"{path}: could not write image")
