"""Image I/O: float32 EXR (via OpenEXR) and 8-bit PNG/JPG (via OpenCV), written atomically.

All arrays are ``(H, W, C)`` numpy arrays; EXR maps are float32, 3 channels unless stated.
Errors name the file.

Finite or refused: :func:`write_exr` and :func:`write_png` refuse an array holding NaN or Inf
(:func:`check_finite`, naming the file and the count of bad pixels) instead of writing it as
data. Every image they write carries the tool's mark (:data:`IMAGE_KEY`: an EXR header attribute,
a PNG ``tEXt`` chunk), so that :func:`is_tool_image` tells an image this tool wrote, which
``--overwrite`` may replace, from a user's file, which is never replaced.
"""
from __future__ import annotations

import contextlib
import os
import struct
import zlib
from pathlib import Path

import numpy as np

from ..imaging import linear_to_srgb, srgb_to_linear  # noqa: F401  (re-exported: the old home)
from .atomic import atomic_write, swap_in_dir  # noqa: F401  (re-exported: the old home)


class ImageError(ValueError):
    """A missing, unreadable or malformed image; the message names the file."""


def _flush_all():
    import sys
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (AttributeError, OSError, ValueError):
            pass
    try:
        import ctypes
        ctypes.CDLL(None).fflush(None)        # C stdio buffers (C++ iostreams write through them)
    except (OSError, AttributeError):
        pass


@contextlib.contextmanager
def quiet_native_output(keep: bool = True):
    """Catch what C and C++ libraries (OpenEXR, FFmpeg) print on the process's stdout and stderr
    (file descriptors 1 and 2) during the block: dropped when the block raises, since the
    caller's one-line error says what went wrong; written to stderr when it succeeds, so that
    nothing is lost, unless ``keep`` is False (a probe whose failure the caller handles)."""
    import tempfile
    _flush_all()
    try:
        saved = (os.dup(1), os.dup(2))
    except OSError:                           # no stdout or stderr to silence
        yield
        return
    ok = False
    with tempfile.TemporaryFile() as cap:
        os.dup2(cap.fileno(), 1)
        os.dup2(cap.fileno(), 2)
        try:
            yield
            ok = True
        finally:
            _flush_all()
            os.dup2(saved[0], 1)
            os.dup2(saved[1], 2)
            os.close(saved[0])
            os.close(saved[1])
            if ok and keep:
                cap.seek(0)
                text = cap.read()
                if text:
                    os.write(2, text)


def read_exr(path, channels: int | None = 3) -> np.ndarray:
    """Read an EXR as float32 ``(H, W, C)``. ``channels=3`` replicates a 1-channel image."""
    import OpenEXR
    path = Path(path)
    if not path.is_file():
        raise ImageError(f"{path}: file not found")
    try:
        with quiet_native_output(), OpenEXR.File(str(path)) as f:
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


#: Key of the EXR header attribute and of the PNG text chunk that mark an image as this tool's.
IMAGE_KEY = "mi_svbrdf"


def mark_text(command: str = "") -> str:
    """The value of the mark (:data:`IMAGE_KEY`): ``"written by mi_svbrdf"``, followed by
    ``" command=NAME"`` when a command writes the image to a path the user named (``render``,
    ``render-scene``, ``materials``): ``--overwrite`` of that command replaces only its own images."""
    return "written by mi_svbrdf" + (f" command={command}" if command else "")


def bad_pixels(bad) -> int:
    """How many pixels (texels) of the ``(H, W[, C])`` bool array ``bad`` have any channel set."""
    bad = np.asarray(bad)
    return int(bad.reshape(bad.shape[0], bad.shape[1], -1).any(-1).sum()) if bad.ndim >= 2 else int(bad.sum())


def check_finite(path, arr, what: str = "image") -> np.ndarray:
    """Raise :class:`ImageError` naming ``path`` and the count of bad pixels when ``arr`` holds
    NaN or Inf (nothing non-finite is ever written as data)."""
    a = np.asarray(arr)
    if a.dtype.kind == "f" and not np.isfinite(a).all():
        n = bad_pixels(~np.isfinite(a))
        total = int(np.prod(a.shape[:2])) if a.ndim >= 2 else a.size
        raise ImageError(f"{path}: refused to write the {what}: {n} of {total} pixels are NaN or Inf "
                         "(a failed computation upstream; nothing was written)")
    return a


def check_render(path, img, command: str, emitter: str) -> np.ndarray:
    """Refuse to write a render (``render``, ``render-scene``) that cannot be what was asked for:
    NaN or Inf pixels (an emitter too strong for float32), negative radiance (a negative
    emitter), or an all-black image (a light inside or behind the object lights nothing the camera
    sees). ``emitter`` names the flag that sets the light (``--intensity``, ``--param``); the
    :class:`ImageError` names ``path``, which is not written."""
    a = np.asarray(img)
    n = int(np.prod(a.shape[:2])) if a.ndim >= 2 else a.size
    png = Path(path).suffix.lower() == ".png"
    if not np.isfinite(a).all():
        why = f"{bad_pixels(~np.isfinite(a))} of {n} pixels are NaN or Inf (is {emitter} beyond float32's range?)"
    elif (a < 0).any():
        why = f"{bad_pixels(a < 0)} of {n} pixels have negative radiance (a negative emitter: check {emitter})"
    elif not (a > 0).any():
        why = (f"the image is black (the light lights nothing the camera sees: is it inside or behind the object, "
               f"or {emitter} too low for float32?)")
    elif png and not png_levels(a).any():
        why = (f"the image is black as an 8-bit PNG (its brightest pixel is {float(a.max()):.3g}: is the light too "
               f"far or {emitter} too low?); write .exr to keep it")
    elif png and (clipped := png_clipped(a)) >= PNG_CLIPPED_MAX:
        rgb = _as_rgb(a)[..., :3]
        darkest = float(rgb.max(-1)[(rgb > 0).any(-1)].min())
        why = (f"the image is white as an 8-bit PNG ({clipped:.0%} of its lit pixels clip at 255; the "
               f"darkest is {darkest:.3g}: is {emitter} too high?); lower it, or write .exr to keep the radiance")
    else:
        return a
    raise ImageError(f"{command}: {why}; {path} not written")


def write_exr(path, arr, finite: bool = True, command: str = "") -> Path:
    """Write ``arr`` ((H, W), (H, W, 1) or (H, W, 3)) as a float32 RGB EXR, atomically.

    NaN or Inf are refused (:func:`check_finite`) unless ``finite=False`` (tests that make bad
    scans on purpose). The header carries :data:`IMAGE_KEY` (:func:`mark_text` of ``command``)."""
    import OpenEXR
    path = Path(path)
    a = _as_rgb(arr)
    if a.ndim != 3 or a.shape[-1] != 3:
        raise ImageError(f"{path}: cannot write array of shape {a.shape} as RGB EXR")
    if finite:
        check_finite(path, a)
    def write(tmp):
        hdr = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage,
               IMAGE_KEY: mark_text(command)}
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


def ldr_bits(path) -> int:
    """The bits per channel of a PNG/JPG/TIFF (8 or 16)."""
    _, img = _imread(path)
    return 16 if img.dtype == np.uint16 else 8


def read_image(path, linearize_ldr: bool = True) -> np.ndarray:
    """Read an EXR (linear) or an 8-bit image (sRGB, linearised) as float32 RGB."""
    p = Path(path)
    if p.suffix.lower() == ".exr":
        return read_exr(p)
    return read_ldr(p, linearize=linearize_ldr)


def write_png(path, arr, srgb: bool = True, command: str = "") -> Path:
    """Write a float image in [0, 1] as an 8-bit PNG (sRGB-encoded by default), atomically.
    NaN or Inf are refused (:func:`check_finite`); the file carries :data:`IMAGE_KEY`
    (:func:`mark_text` of ``command``)."""
    path = Path(path)
    a = _as_rgb(arr)
    check_finite(path, a)
    u8 = png_levels(a, srgb)[..., ::-1]
    return atomic_write(path, lambda tmp: _imwrite(tmp, u8, path, mark_text(command)))


#: The share of a render's lit pixels that may clip to white in every channel of an 8-bit PNG
#: before ``render`` and ``render-scene`` refuse it (:func:`check_render`): such an image shows a
#: silhouette, not the object.
PNG_CLIPPED_MAX = 0.99


def png_clipped(arr) -> float:
    """The share of ``arr``'s lit pixels (any channel above 0) that an 8-bit PNG writes as
    (255, 255, 255); 0 when nothing is lit."""
    lv = png_levels(arr)
    a = _as_rgb(arr)
    lit = (a[..., :3] > 0).any(-1)
    n = int(lit.sum())
    return float(((lv == 255).all(-1) & lit).sum()) / n if n else 0.0


def png_levels(arr, srgb: bool = True) -> np.ndarray:
    """The 8-bit RGB levels :func:`write_png` writes for the float image ``arr``."""
    a = _as_rgb(arr)
    a = linear_to_srgb(a) if srgb else np.clip(a, 0, 1)
    return np.round(a[..., :3] * 255.0).astype(np.uint8)


# ------------------------------------------------------------------------------ the tool's mark
def png_with_text(data: bytes, key: str = IMAGE_KEY, text: str = "written by mi_svbrdf") -> bytes:
    """PNG bytes ``data`` with a ``tEXt`` chunk ``key: text`` after the header chunk."""
    if data[:8] != b"\x89PNG\r\n\x1a\n":
        return data
    n = struct.unpack(">I", data[8:12])[0]
    end = 8 + 12 + n                                   # signature + the IHDR chunk
    body = key.encode("latin-1") + b"\0" + text.encode("latin-1")
    chunk = struct.pack(">I", len(body)) + b"tEXt" + body + struct.pack(">I", zlib.crc32(b"tEXt" + body))
    return data[:end] + chunk + data[end:]


def png_text(path) -> dict:
    """The ``tEXt`` chunks of a PNG file (before its image data), ``{}`` when unreadable."""
    out = {}
    try:
        with open(path, "rb") as f:
            if f.read(8) != b"\x89PNG\r\n\x1a\n":
                return {}
            while True:
                head = f.read(8)
                if len(head) < 8:
                    break
                n, kind = struct.unpack(">I", head[:4])[0], head[4:]
                if kind in (b"IDAT", b"IEND") or n > 1 << 20:
                    break
                body = f.read(n)
                f.read(4)
                if kind == b"tEXt" and b"\0" in body:
                    k, v = body.split(b"\0", 1)
                    out[k.decode("latin-1")] = v.decode("latin-1")
    except OSError:
        return {}
    return out


def image_mark(path) -> str | None:
    """The mark (:data:`IMAGE_KEY`) of the image file ``path``, or None when it has none."""
    p = Path(path)
    if not p.is_file():
        return None
    if p.suffix.lower() == ".png":
        return png_text(p).get(IMAGE_KEY)
    if p.suffix.lower() == ".exr":
        try:
            import OpenEXR
            with quiet_native_output(), OpenEXR.File(str(p), header_only=True) as f:
                v = f.header().get(IMAGE_KEY)
        except Exception:  # noqa: BLE001 - any unreadable file is not ours
            return None
        return None if v is None else (v.decode("latin-1") if isinstance(v, bytes) else str(v))
    return None


def is_tool_image(path) -> bool:
    """True when the image file ``path`` was written by this tool (its :data:`IMAGE_KEY`)."""
    return image_mark(path) is not None


def image_command(path) -> str:
    """The command named by the mark of the image ``path`` (:func:`mark_text`): ``"render"``,
    ``"render-scene"``, ``"materials"``; ``""`` for an image written as part of a folder (a
    scan's frames, a result's maps) or before marks named their command."""
    mark = image_mark(path) or ""
    return mark.partition(" command=")[2].strip()


def check_image_output(out, inputs=(), overwrite: bool = False, flag: str = "--out",
                       command: str = "", suffixes=(".exr", ".png")) -> Path:
    """The output guard (:func:`mi_svbrdf.io.guard.check_output_file`) for one image: not an
    input, not inside another command's output folder, an existing file replaced only with
    ``overwrite`` and only when ``command`` itself wrote it (:func:`image_command`): ``render
    --overwrite`` never replaces a copied scan's frame or a ``gt/`` map, nor ``materials``' sheet."""
    from . import guard
    guard.check_output_file(out, inputs=inputs, flag=flag, suffixes=suffixes, command=command)
    p = Path(out)
    if p.is_symlink() and not p.exists():
        raise guard.OutputError(f"{flag} {out}: is a broken symbolic link; remove it or name another file")
    if p.exists():
        if not is_tool_image(p):
            raise guard.OutputError(f"{flag} {out}: exists and was not written by mi-svbrdf; it is never "
                                    "replaced, even with --overwrite: name a new file")
        who = image_command(p)
        if command and who != command:
            raise guard.OutputError(f"{flag} {out}: was written by mi-svbrdf "
                                    + (f"'{who}'" if who else "as part of a scan, result or older output")
                                    + f", not by '{command}'; it is never replaced, even with --overwrite: "
                                      "name a new file")
        if not overwrite:
            raise guard.OutputError(f"{flag} {out}: already exists; pass --overwrite to replace it, or name "
                                    "a new file")
    return p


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


def _imwrite(tmp, img, path, mark: str = "written by mi_svbrdf"):
    import cv2
    tmp = Path(tmp)
    if tmp.suffix.lower() == ".png":
        ok, buf = cv2.imencode(".png", img)
        if not ok:
            raise ImageError(f"{path}: could not write image")
        tmp.write_bytes(png_with_text(buf.tobytes(), text=mark))
        return
    if not cv2.imwrite(str(tmp), img):
        raise ImageError(f"{path}: could not write image")
