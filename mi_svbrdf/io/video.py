"""Real-capture input: videos and photo folders (8-bit sRGB) as linear float32 frames.

Frames are ``(H, W, 3)`` float32 RGB in [0, 1], linearised from sRGB (the paper captures with a
phone, Sect. 4.3). Videos are decoded with OpenCV and can be streamed (:func:`iter_video_frames`) so
that a long capture never sits in memory at full resolution.

Also here:

* :func:`saturation_mask`: pixels where any channel reached the 8-bit level of the saturation
  rule (:class:`mi_svbrdf.imaging.SaturationRule`);
* :func:`check_exposure_locked`: warnings when the frame statistics suggest auto-exposure (AE) or
  auto white balance (AWB), see :class:`ExposureCheckConfig` for the tests and their reasoning;
* :func:`write_video`: an 8-bit sRGB ``.mp4``. H.264 (``avc1``) is used when the OpenCV build can
  encode it; otherwise MPEG-4 Part 2 (``mp4v``). The pip wheel of OpenCV 5.1 used here only offers a
  V4L2 hardware H.264 encoder, which fails on machines without one, so ``mp4v`` is what gets written
  on a plain Linux box (:func:`video_codec` tells which one works).

Errors name the file.
"""
from __future__ import annotations

import os
import re
import tempfile
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Iterator, Sequence

import numpy as np

from ..imaging import SaturationRule, linear_to_srgb, luminance, srgb_to_linear
from .exr import ImageError, quiet_native_output, read_image

VIDEO_EXTENSIONS = (".mp4", ".mov", ".m4v", ".avi", ".mkv", ".webm")
"""File suffixes treated as videos (case-insensitive)."""
PHOTO_EXTENSIONS = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp", ".exr")
"""File suffixes read from a photo folder (case-insensitive)."""


class VideoError(ImageError):
    """A missing or unreadable video; the message names the file."""


def is_video_path(path) -> bool:
    """Whether ``path`` has a video suffix (:data:`VIDEO_EXTENSIONS`)."""
    return Path(path).suffix.lower() in VIDEO_EXTENSIONS


# ---------------------------------------------------------------------------------------- reading
def _open_capture(path):
    import cv2
    path = Path(path)
    if not path.is_file():
        raise VideoError(f"{path}: video file not found")
    with quiet_native_output():               # FFmpeg's "moov atom not found": our line says it
        cap = cv2.VideoCapture(str(path))
        if not cap.isOpened():
            cap.release()
            raise VideoError(f"{path}: not a readable video (OpenCV could not open it)")
    return cap


def _decode(bgr: np.ndarray, linearize: bool, size=None) -> np.ndarray:
    """BGR 8/16-bit → RGB float32 (linear via a lookup table), then the optional resize."""
    import cv2
    if bgr.ndim == 2:
        bgr = np.repeat(bgr[..., None], 3, axis=-1)
    rgb = bgr[..., 2::-1]
    levels = 65536 if rgb.dtype == np.uint16 else 256
    lut = np.arange(levels, dtype=np.float32) / (levels - 1)
    if linearize:
        lut = srgb_to_linear(lut)
    out = lut[rgb]
    if size is not None:
        out = cv2.resize(out, tuple(int(s) for s in size), interpolation=cv2.INTER_AREA)
    return out


def video_frame_count(path, exact: bool = False) -> int:
    """Number of frames of a video.

    ``exact=False`` trusts the container's frame count when it gives one (fast); ``exact=True``
    (or a container without a count) decodes nothing but grabs every frame to count them.
    """
    cap = _open_capture(path)
    try:
        import cv2
        n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
        if exact or n <= 0:
            n = 0
            while cap.grab():
                n += 1
        return n
    finally:
        cap.release()


def iter_video_frames(path, step: int = 1, max_frames: int | None = None,
                      indices: Iterable[int] | None = None, linearize: bool = True,
                      size: tuple[int, int] | None = None) -> Iterator[tuple[int, np.ndarray]]:
    """Stream ``(frame_number, frame)`` pairs from a video, frame float32 ``(H, W, 3)``.

    Args:
        path: the video file.
        step: keep every ``step``-th frame (frame numbers 0, step, 2·step, ...).
        max_frames: stop after this many kept frames (None: all).
        indices: keep exactly these frame numbers instead (``step`` and ``max_frames`` then only
            apply on top of them); frames are still read in order, in one pass.
        linearize: convert 8-bit sRGB to linear (default) or keep the encoded values.
        size: ``(width, height)`` to resize each frame to (area filter, after linearisation).
    """
    if int(step) < 1:
        raise ValueError(f"step must be >= 1, got {step}")
    if max_frames is not None and int(max_frames) < 1:
        raise ValueError(f"max_frames must be >= 1 or None, got {max_frames}")
    wanted = None if indices is None else sorted({int(i) for i in indices})
    last = None if wanted is None else (wanted[-1] if wanted else -1)
    wanted_set = None if wanted is None else set(wanted)
    cap = _open_capture(path)
    try:
        n_kept = n_selected = 0
        number = -1
        while True:
            number += 1
            if last is not None and number > last:
                break
            selected = (wanted_set is None or number in wanted_set)
            keep = selected and (n_selected % int(step) == 0)
            if not keep:
                if not cap.grab():
                    break
                n_selected += selected
                continue
            ok, bgr = cap.read()
            if not ok:
                break
            n_selected += 1
            yield number, _decode(bgr, linearize, size)
            n_kept += 1
            if max_frames is not None and n_kept >= int(max_frames):
                break
        if n_kept == 0 and number == 0:
            raise VideoError(f"{Path(path)}: the video has no decodable frames")
    finally:
        cap.release()


def read_video_frames(path, max_frames: int | None = None, step: int = 1,
                      indices: Iterable[int] | None = None, linearize: bool = True,
                      size: tuple[int, int] | None = None) -> np.ndarray:
    """All kept frames of a video as float32 ``(N, H, W, 3)``, linear by default.

    See :func:`iter_video_frames` for the arguments. Raises :class:`VideoError` when the file is
    missing, unreadable, or yields no frame.
    """
    frames = [f for _, f in iter_video_frames(path, step=step, max_frames=max_frames,
                                               indices=indices, linearize=linearize, size=size)]
    if not frames:
        raise VideoError(f"{Path(path)}: no frames could be read")
    return np.stack(frames)


def _natural_key(p: Path):
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", p.name)]


def list_photo_folder(folder) -> list[Path]:
    """The image files of ``folder`` (:data:`PHOTO_EXTENSIONS`), in natural order (2 before 10)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise ImageError(f"{folder}: photo folder not found")
    files = [p for p in folder.iterdir()
             if p.is_file() and p.suffix.lower() in PHOTO_EXTENSIONS and not p.name.startswith(".")]
    if not files:
        raise ImageError(f"{folder}: no images ({', '.join(PHOTO_EXTENSIONS)}) in the folder")
    return sorted(files, key=_natural_key)


def iter_photo_folder(folder, linearize: bool = True, size: tuple[int, int] | None = None
                      ) -> Iterator[tuple[Path, np.ndarray]]:
    """Stream ``(file, frame)`` pairs from a photo folder; all photos must share one size.

    8-bit images are linearised from sRGB when ``linearize``; EXR files are read as linear.
    ``size=(width, height)`` downsamples each photo (area filter).
    """
    import cv2
    first_shape = first = None
    for f in list_photo_folder(folder):
        img = read_image(f, linearize_ldr=linearize)
        if first_shape is None:
            first_shape, first = img.shape, f
        elif img.shape != first_shape:
            raise ImageError(f"{f}: size {img.shape[1]}x{img.shape[0]} differs from "
                             f"{first.name} ({first_shape[1]}x{first_shape[0]})")
        if size is not None:
            img = cv2.resize(img, tuple(int(s) for s in size), interpolation=cv2.INTER_AREA)
        yield f, img


def read_photo_folder(folder, linearize: bool = True) -> np.ndarray:
    """All photos of a folder as float32 ``(N, H, W, 3)`` (natural file order, linear)."""
    return np.stack([img for _, img in iter_photo_folder(folder, linearize=linearize)])


# ------------------------------------------------------------------------------------ saturation
def saturation_mask(frames, level: float = SaturationRule.level_8bit, linear: bool = True) -> np.ndarray:
    """Pixels where any channel reached ``level`` of the 8-bit scale, bool ``(..., H, W)``
    (:attr:`SaturationRule.level_8bit`).

    ``frames`` is ``(..., H, W, 3)``: uint8 values are tested with
    :meth:`SaturationRule.clipped_8bit`, uint16 values on their own scale; float values are taken
    as linear (``linear=True``, as the readers here return them, so the threshold is
    :attr:`SaturationRule.level_8bit_linear`, ≈ 0.9774 for 0.99) or as sRGB-encoded in [0, 1].
    """
    a = np.asarray(frames)
    if a.shape[-1] != 3:
        raise ValueError(f"saturation_mask expects (..., H, W, 3) frames, got shape {a.shape}")
    rule = SaturationRule(level_8bit=level)
    if a.dtype == np.uint8:
        return rule.clipped_8bit(a)
    if a.dtype == np.uint16:
        return (a.astype(np.float32) / 65535.0 >= level).any(axis=-1)
    thr = rule.level_8bit_linear if linear else float(level)
    return (a >= thr).any(axis=-1)


# ---------------------------------------------------------------------------------------- exposure
@dataclass
class ExposureCheckConfig:
    """Thresholds of :func:`check_exposure_locked`.

    The reasoning. With the camera, the object and the flash colour fixed, a frame is
    ``I_i(p) = ρ(p) · S_i(p)`` where the shading ``S_i`` of the moving light is grey for diffuse
    reflection. Hence:

    * **white balance**: the chromaticity ``log(R/G), log(B/G)`` of a diffusely reflecting pixel is
      ``ρ``'s and does not depend on the light. AWB multiplies the channels by per-frame gains, so
      the median over pixels of the per-pixel chroma change (relative to the temporal median frame)
      drifts. Moving highlights touch few pixels and do not move the median.
    * **exposure**: a global gain is indistinguishable from a change of the flash distance in a
      single frame, so AE is judged by its behaviour instead. (a) *Regulation*: AE holds the frame
      brightness at a target, so when the light clearly moves (the spatial pattern of the frames
      changes a lot) but the mean brightness hardly changes, that is suspicious; a freely moving
      flash makes the mean rise and fall with its distance and angle. (b) *Steps* (for frames in
      video order): between consecutive frames the light moves a little, so the spatial pattern
      changes a little; a jump of the global gain with almost no pattern change is an exposure step.

    The statistics are robust (medians over the well-exposed pixels of a downsampled copy).
    """

    stat_size: int = 64
    """Frames are downsampled (area filter) so their longer side has this many pixels."""
    dark_floor: float = 0.02
    """Linear luminance below which a pixel is too dark to use (8-bit noise dominates its log)."""
    saturation_level: float = SaturationRule.level_8bit
    """Pixels with a channel at this fraction of the 8-bit scale (in sRGB) are excluded
    (:attr:`SaturationRule.level_8bit`)."""
    min_pixels: int = 50
    """A frame with fewer usable pixels is skipped by the statistics."""
    awb_tolerance: float = 0.03
    """Largest allowed deviation of a frame's median chroma shift (natural-log units ≈ fraction)."""
    motion_min: float = 0.15
    """The regulation test applies only when the spatial pattern change reaches this (log units,
    90th percentile over frames): the light must clearly have moved."""
    regulation_ratio: float = 0.2
    """Warn of AE when std(mean log-brightness) < ratio × the pattern change (90th percentile)."""
    step_tolerance: float = 0.08
    """A consecutive-frame gain change that exceeds the median of its 4 neighbouring changes by
    more than this (log units) ..."""
    step_pattern_ratio: float = 0.35
    """... while its pattern change exceeds its neighbours' median by less than ``ratio × excess``
    is an exposure step (a moving light changes the gain smoothly, and a sudden light jump also
    changes the pattern)."""
    sequential: bool = True
    """Frames are in capture (video) order, so the step test applies."""


def _frame_stats_input(frames, size: int) -> np.ndarray:
    import cv2
    out = []
    for f in frames:
        f = np.asarray(f, dtype=np.float32)
        if f.ndim != 3 or f.shape[-1] != 3:
            raise ValueError(f"check_exposure_locked expects (N, H, W, 3) frames, got {f.shape}")
        h, w = f.shape[:2]
        s = size / max(h, w)
        if s < 1.0:
            f = cv2.resize(f, (max(1, round(w * s)), max(1, round(h * s))),
                           interpolation=cv2.INTER_AREA)
        out.append(f)
    return np.stack(out)


def exposure_statistics(frames, config: ExposureCheckConfig | None = None) -> dict:
    """Per-frame statistics behind :func:`check_exposure_locked` (numpy arrays, one per frame).

    ``gain``: median log-luminance change relative to the temporal median frame; ``pattern``:
    median absolute deviation of that change from ``gain`` (how much the light moved);
    ``brightness``: log of the mean luminance of the whole frame (what an AE meters);
    ``chroma``: ``(N, 2)`` median change of ``log(R/G), log(B/G)``; ``step_gain`` / ``step_pattern``: the same between
    consecutive frames (length N−1); ``valid``: frames with enough usable pixels.
    """
    cfg = config or ExposureCheckConfig()
    f = _frame_stats_input(frames, cfg.stat_size)
    n = f.shape[0]
    sat = saturation_mask(f, cfg.saturation_level, linear=True)
    lum = luminance(f, np.float32)
    ok = (~sat) & (f.min(axis=-1) > cfg.dark_floor * 0.25) & (lum > cfg.dark_floor)
    eps = 1e-6
    loglum = np.log(np.maximum(lum, eps))
    chroma = np.stack([np.log(np.maximum(f[..., 0], eps) / np.maximum(f[..., 1], eps)),
                       np.log(np.maximum(f[..., 2], eps) / np.maximum(f[..., 1], eps))], axis=-1)
    with warnings.catch_warnings():  # pixels never usable give all-NaN slices: they stay NaN
        warnings.simplefilter("ignore", RuntimeWarning)
        ref = np.nanmedian(np.where(ok, loglum, np.nan), axis=0)
        ref_chroma = np.stack([np.nanmedian(np.where(ok, chroma[..., c], np.nan), axis=0)
                               for c in range(2)], axis=-1)
    ref_ok = np.isfinite(ref)
    gain = np.full(n, np.nan)
    pattern = np.full(n, np.nan)
    bright = np.full(n, np.nan)
    chr_ = np.full((n, 2), np.nan)
    valid = np.zeros(n, dtype=bool)
    for i in range(n):
        m = ok[i] & ref_ok
        if m.sum() < cfg.min_pixels:
            continue
        valid[i] = True
        d = loglum[i][m] - ref[m]
        gain[i] = np.median(d)
        pattern[i] = np.median(np.abs(d - gain[i]))
        bright[i] = np.log(max(float(lum[i].mean()), eps))
        chr_[i] = np.median(chroma[i][m] - ref_chroma[m], axis=0)
    step_gain = np.full(max(n - 1, 0), np.nan)
    step_pattern = np.full(max(n - 1, 0), np.nan)
    for i in range(n - 1):
        m = ok[i] & ok[i + 1]
        if m.sum() < cfg.min_pixels:
            continue
        d = loglum[i + 1][m] - loglum[i][m]
        step_gain[i] = np.median(d)
        step_pattern[i] = np.median(np.abs(d - step_gain[i]))
    return {"gain": gain, "pattern": pattern, "brightness": bright, "chroma": chr_,
            "step_gain": step_gain, "step_pattern": step_pattern, "valid": valid}


def check_exposure_locked(frames, config: ExposureCheckConfig | None = None,
                          name: str = "frames") -> list[str]:
    """Warnings (possibly none) that the capture used auto-exposure or auto white balance.

    ``frames``: ``(N, H, W, 3)`` linear frames (or a sequence of them) of a fixed camera under a
    moving flash. ``name`` (e.g. the video file) starts every message. Fewer than 3 usable frames
    cannot be judged and give no warning. See :class:`ExposureCheckConfig` for the tests.
    """
    cfg = config or ExposureCheckConfig()
    frames = list(frames) if not isinstance(frames, np.ndarray) else frames
    if len(frames) < 3:
        return []
    st = exposure_statistics(frames, cfg)
    v = st["valid"]
    if v.sum() < 3:
        return []
    out = []
    ch = st["chroma"][v]
    dev = np.abs(ch - np.median(ch, axis=0)).max(axis=0)
    if dev.max() > cfg.awb_tolerance:
        worst = int(np.flatnonzero(v)[np.abs(ch - np.median(ch, axis=0)).max(axis=1).argmax()])
        out.append(
            f"{name}: the colour balance changes between frames (median chroma shift up to "
            f"{dev.max():.3f} in log R/G, B/G, worst at frame {worst}); the camera seems to use "
            f"auto white balance. Lock the white balance (the paper fixes it, Sect. 4.3).")
    pattern90 = float(np.percentile(st["pattern"][v], 90))
    bstd = float(np.std(st["brightness"][v]))
    if pattern90 >= cfg.motion_min and bstd < cfg.regulation_ratio * pattern90:
        out.append(
            f"{name}: the mean brightness stays nearly constant (std {bstd:.3f} in log units) "
            f"while the lighting pattern changes strongly ({pattern90:.3f}); the camera seems to "
            f"use auto-exposure. Lock ISO and shutter speed.")
    if cfg.sequential:
        sg, sp = st["step_gain"], st["step_pattern"]
        idx = []
        for i in range(len(sg)):
            nb = [j for j in range(i - 2, i + 3) if j != i and 0 <= j < len(sg)
                  and np.isfinite(sg[j])]
            if not np.isfinite(sg[i]) or len(nb) < 2:
                continue
            excess = abs(sg[i] - np.median(sg[nb]))
            if excess > cfg.step_tolerance and \
                    sp[i] - np.median(sp[nb]) < cfg.step_pattern_ratio * excess:
                idx.append(i)
        if idx:
            out.append(
                f"{name}: {len(idx)} sudden global brightness step(s) between consecutive frames "
                f"with almost no change of the lighting pattern (first between frames {idx[0]} and "
                f"{idx[0] + 1}: {sg[idx[0]]:+.3f} log units); the camera seems to change its "
                f"exposure. Lock ISO and shutter speed.")
    return out


# ---------------------------------------------------------------------------------------- writing
def _writer(path: Path, fourcc: str, fps: float, size: tuple[int, int]):
    import cv2
    from .exr import quiet_native_output
    with quiet_native_output(keep=False):   # FFmpeg/OpenCV report each encoder they try and drop
        w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), float(fps), size)
    if w.isOpened():
        return w
    w.release()
    return None


def video_codec(codecs: Sequence[str] = ("avc1", "mp4v")) -> str:
    """The first FourCC of ``codecs`` this OpenCV build can write an ``.mp4`` with (probed)."""
    with tempfile.TemporaryDirectory() as d:
        for c in codecs:
            w = _writer(Path(d) / "probe.mp4", c, 10.0, (16, 16))
            if w is not None:
                w.release()
                return c
    raise VideoError(f"none of the codecs {list(codecs)} can write .mp4 with this OpenCV build")


def write_video(frames, path, fps: float = 30.0, srgb: bool = True,
                codecs: Sequence[str] = ("avc1", "mp4v")) -> Path:
    """Write frames as an 8-bit sRGB video (``.mp4``), atomically; returns the path.

    ``frames``: an iterable of ``(H, W, 3)`` arrays, all one size: floats are linear and get the
    sRGB curve when ``srgb`` (else they are taken as encoded), uint8 are written as they are. The
    first FourCC of ``codecs`` that the OpenCV build can encode is used (H.264 ``avc1`` if
    available, else MPEG-4 Part 2 ``mp4v``). Odd sizes are fine for ``mp4v``; H.264 needs even ones.
    """
    if float(fps) <= 0:
        raise ValueError(f"fps must be positive, got {fps}")

    def open_writer(tmp, size):
        for c in codecs:
            w = _writer(tmp, c, fps, size)
            if w is not None:
                return (lambda a: w.write(np.ascontiguousarray(a[..., ::-1]))), w.release
        raise VideoError(f"{path}: no codec of {list(codecs)} can write this video")
    return encode_frames(frames, path, open_writer, srgb=srgb)


def encode_frames(frames, path, open_writer, srgb: bool = True) -> Path:
    """The loop every video writer shares: check each ``(H, W, 3)`` frame (one size for all),
    convert floats to 8-bit (sRGB-encoded when ``srgb``), and write to a temporary file beside
    ``path`` that is renamed into place only when complete.

    ``open_writer(tmp_path, (W, H)) -> (write(rgb_uint8), close)`` is called on the first frame.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix="." + path.stem + ".", suffix=path.suffix or ".mp4",
                               dir=path.parent)
    os.close(fd)
    tmp = Path(tmp)
    write = close = size = None
    n = 0
    try:
        for i, f in enumerate(frames):
            a = np.asarray(f)
            if a.ndim != 3 or a.shape[-1] != 3:
                raise ValueError(f"{path}: frame {i} has shape {a.shape}, expected (H, W, 3)")
            if a.dtype != np.uint8:
                a = linear_to_srgb(a) if srgb else np.clip(a.astype(np.float32), 0, 1)
                a = np.round(a * 255.0).astype(np.uint8)
            if write is None:
                size = (a.shape[1], a.shape[0])
                write, close = open_writer(tmp, size)
            elif (a.shape[1], a.shape[0]) != size:
                raise ValueError(f"{path}: frame {i} is {a.shape[1]}x{a.shape[0]}, "
                                 f"the first frame {size[0]}x{size[1]}")
            write(a)
            n += 1
        if n == 0:
            raise ValueError(f"{path}: no frames to write")
        close()
        close = None
        from .guard import honour_umask
        honour_umask(tmp, folder=False)              # mkstemp made it 0600
        os.replace(tmp, path)
    finally:
        if close is not None:
            close()
        if tmp.exists():
            tmp.unlink()
    return path
