"""The real-capture path: a phone video (or a folder of photos) plus a collocated shot → a scan folder.

This is how the paper captures (Sect. 4.3): a fixed camera films the object in a dark room while a
hand-held flashlight moves; one extra shot is lit by a flash at the camera (``collocated``).
:func:`scan_from_capture` (``mi-svbrdf scan-from-video``) turns that into the scan folder format of
:mod:`mi_svbrdf.io.scan`, ready for ``mi-svbrdf fit``:

* frames come from a video (OpenCV, streamed) or a folder of photos (natural file order);
* they stay 8-bit sRGB in the folder (``colorspace: "srgb"``): the scan reader linearises them;
* **saturation**: a pixel with any channel at or above :attr:`CaptureConfig.saturation_level` of
  the 8-bit scale (0.99: levels 253-255) is written as pure white (255, 255, 255). It reads back as
  linear 1.0, so the fit's loss threshold (linear 0.99, :attr:`mi_svbrdf.imaging.SaturationRule.linear`)
  excludes exactly the pixels that clipped in the camera. Without this, levels 253 (linear 0.982)
  would stay in the loss, since linear 0.99 is the 8-bit level 254;
* **exposure lock**: :func:`mi_svbrdf.io.video.check_exposure_locked` runs on small copies of the
  frames; its warnings (auto-exposure, auto white balance) are returned, printed by the CLI and
  kept in ``scan.json`` under ``capture.warnings``;
* **mask**: from the collocated image (:func:`mi_svbrdf.segment.mask_from_collocated`: Otsu
  threshold on log luminance, largest component, holes filled) unless one is given;
* **camera**: the horizontal field of view is required (``--fov``); the camera sits at
  ``(0, 0, distance)`` looking at the origin, up +y. The scale of the scene is arbitrary (the
  flash intensity is unknown, so light positions and intensity scale together); the default
  distance 2 is the synthetic protocol's, for which the fit's settings were tuned.

The folder is assembled in a temporary folder beside ``out`` and renamed into place, and an
existing ``out`` is never replaced without ``overwrite``. Layout::

    SCAN/
      scan.json        colorspace "srgb", intensity null, frames with "light": null
      frames/0000.png  8-bit sRGB, saturated pixels white (or: capture.mp4 with store="video")
      collocated.png   the collocated shot, treated the same way
      mask.png         object mask (255 = object)

Bad input raises :class:`CaptureError`, naming the file or parameter, before anything is written.
"""
from __future__ import annotations

import shutil
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from ..imaging import SaturationRule
from . import guard
from .exr import ImageError, linear_to_srgb, srgb_to_linear, swap_in_dir
from .video import (VIDEO_EXTENSIONS, ExposureCheckConfig, VideoError, check_exposure_locked,
                    encode_frames,
                    is_video_path, iter_video_frames, list_photo_folder)

STORES = ("frames", "video")
"""How the frames are kept in the scan folder (:attr:`CaptureConfig.store`)."""


class CaptureError(ValueError):
    """Bad capture input (unreadable video or image, size mismatch, missing fov, too few frames)."""


@dataclass
class CaptureConfig:
    """Settings of :func:`scan_from_capture` (the flags of ``mi-svbrdf scan-from-video``)."""

    fov_deg: float | None = None
    """Horizontal field of view of the capture camera in degrees (required: a phone's main camera
    is about 65-70° horizontally in landscape; check your phone's specifications)."""
    distance: float = 2.0
    """Camera-to-object distance in scene units (the fit's depth is scaled to it)."""
    k: int | None = None
    """Key frames the fit will pick (``fit --frames K``): the capture must have at least this many
    frames. None: no check."""
    width: int | None = None
    """Resize the frames, the collocated shot and the mask to this width (area filter, in linear
    space; the height keeps the aspect ratio). None: keep the capture's size."""
    step: int = 1
    """Keep every ``step``-th frame of the video or folder."""
    max_frames: int | None = None
    """Keep at most this many frames (after ``step``). None: all."""
    saturation_level: float = SaturationRule.level_8bit
    """A pixel with any channel at or above this fraction of the 8-bit scale is saturated
    (:attr:`SaturationRule.level_8bit`); it is written as white so that the fit excludes it (see
    the module docstring)."""
    mask_threshold: float | None = None
    """Linear-luminance threshold of the collocated image for the mask; None: Otsu's."""
    check_exposure: bool = True
    """Run the auto-exposure / auto-white-balance checks."""
    exposure: ExposureCheckConfig | None = None
    """Thresholds of those checks (None: the defaults)."""
    store: str = "frames"
    """``"frames"``: 8-bit PNG frames with saturated pixels snapped to white (default);
    ``"video"``: a copy of the video file (no resizing or snapping, so the fit then only excludes
    8-bit levels 254-255: prefer ``frames``)."""

    def validate(self) -> None:
        """Raise :class:`CaptureError` naming the bad parameter."""
        if self.fov_deg is None:
            raise CaptureError("missing fov: give the camera's horizontal field of view in degrees "
                               "(--fov F, e.g. --fov 65 for a typical phone main camera)")
        if not 0.0 < float(self.fov_deg) < 180.0:
            raise CaptureError(f"--fov must be in (0, 180) degrees, got {self.fov_deg}")
        if not float(self.distance) > 0.0 or not np.isfinite(float(self.distance)):
            raise CaptureError(f"--distance must be a positive number, got {self.distance}")
        if self.k is not None and int(self.k) < 1:
            raise CaptureError(f"--k must be >= 1, got {self.k}")
        if self.width is not None and int(self.width) < 16:
            raise CaptureError(f"--width must be >= 16, got {self.width}")
        if int(self.step) < 1:
            raise CaptureError(f"--step must be >= 1, got {self.step}")
        if self.max_frames is not None and int(self.max_frames) < 1:
            raise CaptureError(f"--max-frames must be >= 1, got {self.max_frames}")
        if not 0.0 < float(self.saturation_level) <= 1.0:
            raise CaptureError(f"saturation_level must be in (0, 1], got {self.saturation_level}")
        if self.store not in STORES:
            raise CaptureError(f"store must be one of {', '.join(STORES)}, got {self.store!r}")
        if self.store == "video" and self.width is not None:
            raise CaptureError("store='video' keeps the video as it is: it cannot be combined "
                               "with --width")
        if self.store == "video" and (int(self.step) != 1 or self.max_frames is not None):
            raise CaptureError("store='video' keeps every frame of the video: it cannot be "
                               "combined with --step or --max-frames")


@dataclass
class CaptureReport:
    """What :func:`scan_from_capture` wrote."""

    scan_dir: Path
    """The scan folder."""
    frames: int
    """Number of frames in the scan."""
    width: int
    """Frame width in pixels."""
    height: int
    """Frame height in pixels."""
    saturated_fraction: float
    """Fraction of frame pixels (all frames) marked saturated."""
    mask_pixels: int
    """Object pixels in the mask."""
    mask_source: str
    """``"collocated"`` (derived) or the given mask file."""
    warnings: list
    """Exposure-lock warnings (possibly none)."""


# ------------------------------------------------------------------------------ 8-bit images
def read_ldr8(path, what: str = "image") -> np.ndarray:
    """An 8-bit image as ``(H, W, 3)`` uint8 RGB, EXIF-rotated; 16-bit images are reduced to 8 bits.

    Raises :class:`CaptureError` naming ``what`` and the file when it is missing or unreadable.
    """
    import cv2
    p = Path(path)
    if p.is_dir():
        raise CaptureError(f"{what} {p}: is a folder, not an image file")
    if not p.is_file():
        raise CaptureError(f"{what} {p}: file not found")
    if p.suffix.lower() == ".exr":
        raise CaptureError(f"{what} {p}: an EXR is not a camera capture; give the 8-bit "
                           "JPEG/PNG photos (or build the scan.json by hand for linear data)")
    # IMREAD_COLOR applies the EXIF orientation of phone photos (IMREAD_UNCHANGED would not),
    # the way OpenCV's video reader applies a video's rotation, so photos and videos agree.
    img = cv2.imread(str(p), cv2.IMREAD_COLOR | cv2.IMREAD_ANYDEPTH)
    if img is None:
        raise CaptureError(f"{what} {p}: not a readable image")
    if img.dtype == np.uint16:
        img = (img.astype(np.float32) / 257.0 + 0.5).astype(np.uint8)
    elif img.dtype != np.uint8:
        raise CaptureError(f"{what} {p}: unsupported pixel type {img.dtype} (need 8-bit)")
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=-1)
    return np.ascontiguousarray(img[..., :3][..., ::-1])


def prepare_8bit(img: np.ndarray, level: float = SaturationRule.level_8bit, size: tuple | None = None) -> tuple:
    """``(encoded uint8 (H', W', 3), saturated (H', W') bool)`` of one uint8 sRGB image.

    With ``size=(width, height)`` the image is resized in linear space (area filter); a resized
    pixel is saturated when any capture pixel under it was (:meth:`SaturationRule.clipped_8bit`
    with ``level``). Saturated pixels become 255.
    """
    import cv2
    sat = SaturationRule(level_8bit=level).clipped_8bit(img)
    out = np.asarray(img, np.uint8)
    if size is not None and tuple(size) != (img.shape[1], img.shape[0]):
        lin = srgb_to_linear(img.astype(np.float32) / 255.0)
        lin = cv2.resize(lin, tuple(int(s) for s in size), interpolation=cv2.INTER_AREA)
        out = np.round(linear_to_srgb(lin) * 255.0).astype(np.uint8)
        sat = cv2.resize(sat.astype(np.float32), tuple(int(s) for s in size),
                         interpolation=cv2.INTER_AREA) > 0
    out = out.copy()
    out[sat] = 255
    return out, sat


def linearize_8bit(img: np.ndarray) -> np.ndarray:
    """uint8 sRGB → float32 linear in [0, 1]."""
    return srgb_to_linear(np.asarray(img, np.float32) / 255.0)


def _write_png8(path: Path, rgb: np.ndarray) -> None:
    import cv2
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), np.ascontiguousarray(rgb[..., ::-1])):
        raise CaptureError(f"{path}: could not write image")


# ------------------------------------------------------------------------------ frame sources
def _check_video(source: Path):
    """CaptureError unless ``source`` is an existing file with a video suffix."""
    if not source.exists():
        raise CaptureError(f"video {source}: file not found")
    if not is_video_path(source):
        raise CaptureError(f"{source}: neither a folder of photos nor a video "
                           f"({', '.join(VIDEO_EXTENSIONS)})")


def _iter_source(source: Path, step: int, max_frames: int | None):
    """``(name, uint8 (H, W, 3))`` of the kept frames of a video or photo folder."""
    if source.is_dir():
        try:
            files = list_photo_folder(source)
        except ImageError as e:
            raise CaptureError(f"frames: {e}") from None
        files = files[::int(step)]
        if max_frames is not None:
            files = files[:int(max_frames)]
        for f in files:
            yield f.name, read_ldr8(f, "frame")
        return
    _check_video(source)
    try:
        for number, enc in iter_video_frames(source, step=step, max_frames=max_frames,
                                             linearize=False):
            yield f"{source.name}#{number}", np.round(enc * 255.0).astype(np.uint8)
    except VideoError as e:
        raise CaptureError(f"video {e}") from None


def count_frames(source, step: int = 1, max_frames: int | None = None) -> int:
    """Frames :func:`scan_from_capture` would keep from ``source`` (decodes nothing for a folder;
    grabs every frame of a video, since container counts can be wrong)."""
    from .video import video_frame_count
    source = Path(source)
    if source.is_dir():
        try:
            n = len(list_photo_folder(source))
        except ImageError as e:
            raise CaptureError(f"frames: {e}") from None
    else:
        _check_video(source)
        try:
            n = video_frame_count(source, exact=True)
        except VideoError as e:
            raise CaptureError(f"video {e}") from None
    n = (n + int(step) - 1) // int(step)
    return n if max_frames is None else min(n, int(max_frames))


def _target_size(width: int, height: int, new_width: int | None) -> tuple:
    if new_width is None or int(new_width) == width:
        return width, height
    w = int(new_width)
    return w, max(1, int(round(height * w / width)))


# ------------------------------------------------------------------------------ the scan
def scan_from_capture(source, collocated, out, config: CaptureConfig | None = None, mask=None,
                      overwrite: bool = False, progress: bool = False) -> CaptureReport:
    """Write a scan folder ``out`` from a capture.

    Args:
        source: a video file or a folder of photos (8-bit sRGB, one size).
        collocated: the photo lit by a flash at the camera, the size of the frames.
        out: the scan folder to create.
        config: :class:`CaptureConfig` (``fov_deg`` is required).
        mask: an object mask image (nonzero = object) the size of the frames; None derives it
            from the collocated image.
        overwrite: replace an existing ``out``.
        progress: show a progress bar while the frames are written.

    Raises:
        CaptureError: a missing fov; an unreadable video, photo or mask; a collocated image or mask
            of a different size; fewer frames than ``config.k``; an existing ``out``. Nothing is
            written before every check that does not need the frames has passed, and nothing is
            left behind when a later one fails.
    """
    from tqdm import tqdm
    from ..segment import mask_from_collocated
    from ..render.camera import Camera
    from .exr import read_mask, write_mask
    from .scan import Frame, Scan, save_scan
    cfg = config or CaptureConfig()
    cfg.validate()
    source, out = Path(source), Path(out)
    try:
        guard.check_output(out, inputs=[source, collocated, mask], overwrite=overwrite,
                           command="scan-from-video")
    except guard.OutputError as e:
        raise CaptureError(str(e)) from None
    guard.clean_leftovers(out)
    if cfg.store == "video" and source.is_dir():
        raise CaptureError("store='video' needs a video source, got a folder of photos")
    # ---- cheap checks first: the collocated shot, the mask, the frame count
    col8 = read_ldr8(collocated, "collocated image")
    n = count_frames(source, cfg.step, cfg.max_frames)
    if n == 0:
        raise CaptureError(f"{source}: no frames could be read")
    if cfg.k is not None and n < int(cfg.k):
        raise CaptureError(f"{source}: {n} frames, fewer than the k = {int(cfg.k)} key frames "
                           f"asked for (record longer, lower --step, or use a smaller --k)")
    first_name, first = next(iter(_iter_source(source, cfg.step, 1)))
    H, W = first.shape[:2]
    if col8.shape[:2] != (H, W):
        raise CaptureError(f"collocated image {collocated} is {col8.shape[1]}x{col8.shape[0]}, "
                           f"the frames ({first_name}) are {W}x{H}: shoot it with the same camera "
                           "settings and orientation")
    given_mask = None
    if mask is not None:
        try:
            given_mask = read_mask(mask)
        except ImageError as e:
            raise CaptureError(f"mask: {e}") from None
        if given_mask.shape != (H, W):
            raise CaptureError(f"mask {mask} is {given_mask.shape[1]}x{given_mask.shape[0]}, "
                               f"the frames are {W}x{H}")
        if not given_mask.any():
            raise CaptureError(f"mask {mask} is empty (no nonzero pixel)")
    size = _target_size(W, H, cfg.width)
    # ---- assemble in a temporary folder beside out
    tmp = guard.staging_dir(out)
    try:
        col_enc, col_sat = prepare_8bit(col8, cfg.saturation_level, size)
        _write_png8(tmp / "collocated.png", col_enc)
        if given_mask is not None:
            import cv2
            m = given_mask
            if size != (W, H):
                m = cv2.resize(m.astype(np.float32), size, interpolation=cv2.INTER_AREA) >= 0.5
            mask_source = str(mask)
        else:
            try:
                m = mask_from_collocated(linearize_8bit(col_enc), threshold=cfg.mask_threshold)
            except ValueError as e:
                raise CaptureError(f"collocated image {collocated}: {e}") from None
            mask_source = "collocated"
        write_mask(tmp / "mask.png", m)
        # ---- frames, streamed: only small copies stay in memory for the exposure check
        small, files, sat_px, names = [], [], 0, []
        stat = (cfg.exposure or ExposureCheckConfig()).stat_size
        s = stat / max(size)
        small_size = (max(1, round(size[0] * s)), max(1, round(size[1] * s))) if s < 1 else size
        it = _iter_source(source, cfg.step, cfg.max_frames)
        bar = tqdm(it, total=n, desc="frames", unit="frame", disable=not progress)
        import cv2
        for i, (name, img) in enumerate(bar):
            if img.shape[:2] != (H, W):
                raise CaptureError(f"frame {name} is {img.shape[1]}x{img.shape[0]}, the first "
                                   f"frame ({first_name}) is {W}x{H}")
            enc, sat = prepare_8bit(img, cfg.saturation_level, size)
            sat_px += int(sat.sum())
            if cfg.store == "frames":
                rel = f"frames/{i:04d}.png"
                _write_png8(tmp / rel, enc)
                files.append(rel)
            names.append(name)
            if cfg.check_exposure:
                small.append(cv2.resize(linearize_8bit(enc), small_size, interpolation=cv2.INTER_AREA))
        n = len(names)
        if cfg.k is not None and n < int(cfg.k):   # a container that over-reported its frames
            raise CaptureError(f"{source}: {n} decodable frames, fewer than the k = {int(cfg.k)} "
                               "key frames asked for")
        warns = check_exposure_locked(np.stack(small), cfg.exposure, name=str(source)) \
            if cfg.check_exposure and small else []
        cam = Camera(fov_deg=float(cfg.fov_deg), width=size[0], height=size[1],
                     origin=(0.0, 0.0, float(cfg.distance)), target=(0.0, 0.0, 0.0),
                     up=(0.0, 1.0, 0.0))
        video = None
        if cfg.store == "video":
            video = "capture" + source.suffix.lower()
            shutil.copyfile(source, tmp / video)
        sat_frac = sat_px / float(max(n, 1) * size[0] * size[1])
        info = {"source": str(source), "collocated": str(collocated), "mask": mask_source,
                "frame_names": names, "saturated_fraction": round(sat_frac, 6),
                "warnings": warns,
                "config": {k: v for k, v in asdict(cfg).items() if k != "exposure"}}
        scan = Scan(camera=cam, colorspace="srgb", intensity=None,
                    frames=[Frame(f, None) for f in files], video=video,
                    collocated=Frame("collocated.png", None), mask="mask.png",
                    extra={"capture": info})
        save_scan(scan, tmp)
        guard.write_marker(tmp, "scan-from-video", {"source": str(source), "collocated": str(collocated)})
        swap_in_dir(tmp, out)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return CaptureReport(scan_dir=out, frames=n, width=size[0], height=size[1],
                         saturated_fraction=sat_frac, mask_pixels=int(np.count_nonzero(m)),
                         mask_source=mask_source, warnings=warns)


# ------------------------------------------------------------------------------ writing captures
def write_h264(frames, path, fps: float = 30.0, crf: int = 18) -> Path:
    """Write ``(H, W, 3)`` frames as an 8-bit sRGB H.264 ``.mp4`` (yuv420p), atomically.

    Floats are linear in [0, 1] (sRGB-encoded here); uint8 are taken as encoded. Uses the ffmpeg
    binary bundled with the ``imageio-ffmpeg`` package (``pip install imageio-ffmpeg``; it needs no
    network), since the OpenCV wheel cannot encode H.264 (see :mod:`mi_svbrdf.io.video`). Even
    sizes only (4:2:0 chroma). ``crf``: x264 quality, 0 (lossless luma) to 51; 18 is visually
    lossless, a phone records at roughly 20-25.
    """
    try:
        import imageio_ffmpeg
    except ImportError:
        raise CaptureError("writing H.264 needs the imageio-ffmpeg package "
                           "(pip install imageio-ffmpeg); or use mi_svbrdf.io.video.write_video "
                           "(MPEG-4 Part 2)") from None

    def open_writer(tmp, size):
        if size[0] % 2 or size[1] % 2:
            raise ValueError(f"{path}: H.264 (4:2:0) needs even sizes, got {size[0]}x{size[1]}")
        w = imageio_ffmpeg.write_frames(
            str(tmp), size, fps=float(fps), codec="libx264", pix_fmt_in="rgb24",
            pix_fmt_out="yuv420p", quality=None, macro_block_size=1,
            output_params=["-crf", str(int(crf))], ffmpeg_log_level="error")
        w.send(None)
        return (lambda a: w.send(np.ascontiguousarray(a))), w.close
    return encode_frames(frames, Path(path), open_writer, srgb=True)


def write_jpeg(path, image, quality: int = 95) -> Path:
    """Write a linear float (sRGB-encoded here) or uint8 image as a JPEG (like a phone photo)."""
    import cv2
    path = Path(path)
    a = np.asarray(image)
    if a.dtype != np.uint8:
        a = np.round(linear_to_srgb(a) * 255.0).astype(np.uint8)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), np.ascontiguousarray(a[..., ::-1]),
                       [cv2.IMWRITE_JPEG_QUALITY, int(quality)]):
        raise CaptureError(f"{path}: could not write JPEG")
    return path
