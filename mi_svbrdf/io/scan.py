"""The scan folder: ``scan.json`` plus the images it names, the one input of ``fit`` and ``evaluate``.

Every path in ``scan.json`` is relative to the folder that holds it; ``../`` is allowed, so that
frame sets can share one ``gt/`` folder. A minimal file::

    {
      "version": 1,
      "camera": {"fov_deg": 60.0, "width": 256, "height": 256,
                 "origin": [0, 0, 2], "target": [0, 0, 0], "up": [0, 1, 0]},
      "colorspace": "linear",
      "intensity": 8.0,
      "frames": [{"file": "frames/000.exr", "light": [-1.0, -1.0, 2.0]}],
      "collocated": {"file": "collocated.exr"}
    }

=============  ==========================================================================
key            meaning
=============  ==========================================================================
version        format version, ``1`` (optional, default 1)
camera         the capture camera (:class:`~mi_svbrdf.render.camera.Camera`); ``fov_deg``
               is horizontal
colorspace     ``"linear"`` (float EXR frames) or ``"srgb"`` (8-bit PNG/JPG frames, linearised
               on load)
intensity      flashlight intensity, or ``null`` when unknown
frames         list of ``{"file", "light"}``; ``light`` is ``[x, y, z]`` or ``null``
video          instead of (or besides) ``frames``: a video file, frames extracted on demand
collocated     ``{"file"}``: the image lit by a light at the camera (optional)
mask           8-bit image, nonzero = object (optional)
depth          EXR, distance along the view axis, 0 off the object (optional)
mesh           the object's mesh in world space (optional)
test           held-out frames, same form as ``frames`` (optional)
gt             ground-truth maps: ``diffuse``, ``specular``, ``roughness``, ``normal``,
               ``base_normal``, ``detail_normal`` (optional; 3-channel float EXRs in image
               space, roughness replicated, normals unit xyz in world space except
               ``detail_normal``, which is in the frame C(p))
=============  ==========================================================================

Other top-level keys are kept (:attr:`Scan.extra`) and written back by :func:`save_scan`, but a
key close to a known one (``"colorspce"``) is refused as a misspelling, naming it and the key it
resembles; so is any unknown key of ``camera`` or of a frame. NaN, Infinity and numbers beyond
float range are refused anywhere in the file. A malformed file raises :class:`ScanError` naming
the file and the key.

Images (frames, test frames, the collocated image) are light: a pixel value below
:data:`NEGATIVE_FLOOR` (-1e-3) is refused on load, naming the file and the fraction of such
pixels; values in [-1e-3, 0), the noise floor of a denoiser or a dark-frame subtraction, are
clipped to 0.
"""
from __future__ import annotations

import json
import math
import os
import re
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np

from mi_svbrdf.render.camera import FOV_MAX_DEG, Camera

FORMAT_VERSION = 1
#: Allowed values of ``colorspace``.
COLORSPACES = ("linear", "srgb")
#: Ground-truth map names understood by :meth:`Scan.load_gt` (other ``gt`` keys are kept).
GT_MAPS = ("diffuse", "specular", "roughness", "normal", "base_normal", "detail_normal")
_KNOWN_KEYS = {"version", "camera", "colorspace", "intensity", "frames", "video", "collocated",
               "mask", "depth", "mesh", "test", "gt"}
_CAMERA_KEYS = ("fov_deg", "width", "height", "origin", "target", "up")
#: Positions (camera, lights) beyond this many scene units are refused (float32 renders them).
MAX_COORDINATE = 1e6
#: Image values below this are refused; values in [NEGATIVE_FLOOR, 0) are clipped to 0 (noise).
NEGATIVE_FLOOR = -1e-3


class ScanError(ValueError):
    """A malformed ``scan.json`` or a file it names that is missing; the message names both."""


class Frame(NamedTuple):
    """One image of a scan: its path (relative to the scan folder) and its light (or None)."""

    file: str
    """Path of the image, relative to the folder of ``scan.json``."""
    light: tuple | None = None
    """Light position ``(x, y, z)`` in world space, or None when unknown (a real capture)."""


@dataclass
class Scan:
    """A scan folder's description (``scan.json``) with lazy loaders for what it names.

    Paths are kept exactly as written (relative to :attr:`root`); :meth:`path` resolves one.
    """

    camera: Camera
    """The fixed capture camera."""
    colorspace: str = "linear"
    """``"linear"`` (EXR frames) or ``"srgb"`` (8-bit frames, linearised on load)."""
    intensity: float | None = None
    """Flashlight intensity, None when unknown."""
    frames: list = field(default_factory=list)
    """The input images, a list of :class:`Frame`."""
    collocated: Frame | None = None
    """The image lit by the light at the camera, or None."""
    mask: str | None = None
    """8-bit object mask image (nonzero = object), or None."""
    depth: str | None = None
    """Depth EXR (distance along the view axis), or None."""
    mesh: str | None = None
    """Mesh of the object in world space, or None."""
    test: list = field(default_factory=list)
    """Held-out images under test lights, a list of :class:`Frame`."""
    gt: dict | None = None
    """Ground-truth map paths by name (see :data:`GT_MAPS`), or None."""
    video: str | None = None
    """A video whose frames are the input images, or None."""
    version: int = FORMAT_VERSION
    """Format version of ``scan.json``."""
    extra: dict = field(default_factory=dict)
    """Unknown top-level keys, kept as read and written back on save."""
    root: Path | None = field(default=None, compare=False)
    """Folder that holds ``scan.json`` (paths are relative to it); None for an unsaved scan."""

    # ------------------------------------------------------------------ paths
    def path(self, rel: str) -> Path:
        """Absolute path of a file named in ``scan.json`` (relative to :attr:`root`)."""
        if self.root is None:
            raise ScanError("scan has no root folder: save it or load it from a folder first")
        return (Path(self.root) / rel).resolve()

    @property
    def resolution(self) -> tuple:
        """``(H, W)`` of every image of the scan."""
        return self.camera.height, self.camera.width

    def lights(self, which: str = "frames") -> np.ndarray | None:
        """Light positions ``(N, 3)`` float64 of ``frames`` or ``test``; None if any is unknown."""
        frames = {"frames": self.frames, "test": self.test}.get(which)
        if frames is None:
            raise ValueError(f"lights(which=...) must be 'frames' or 'test', got {which!r}")
        if not frames or any(f.light is None for f in frames):
            return None
        return np.array([f.light for f in frames], dtype=np.float64)

    @property
    def num_frames(self) -> int:
        """Number of input images (listed frames, else the video's frame count)."""
        if self.frames:
            return len(self.frames)
        if self.video is not None:
            return _video_frame_count(self.path(self.video))
        return 0

    # ------------------------------------------------------------------ loaders
    def _load_image(self, rel: str, what: str) -> np.ndarray:
        from mi_svbrdf.io.exr import ImageError, ldr_bits, read_exr, read_ldr
        p = self.path(rel)
        if p.is_dir():
            raise ScanError(f"{self._json()}: {what}: {p} is a folder, not an image file")
        if not p.is_file():
            raise ScanError(f"{self._json()}: {what}: file not found: {p}")
        try:
            if self.colorspace == "linear" and p.suffix.lower() != ".exr" and ldr_bits(p) == 8:
                raise ScanError(f"{self._json()}: {what}: {p} is an 8-bit image, but the scan's colorspace is "
                                "'linear' (float EXR frames): 8-bit frames hold sRGB-encoded values; set "
                                "\"colorspace\": \"srgb\" in scan.json (or give EXR frames)")
            if self.colorspace == "linear" or p.suffix.lower() == ".exr":
                img = read_exr(p) if p.suffix.lower() == ".exr" else read_ldr(p, linearize=False)
            else:
                img = read_ldr(p, linearize=True)
        except ImageError as e:
            raise ScanError(f"{self._json()}: {what}: {e}") from None
        self._check_shape(img, p, what)
        return self._check_negative(img, p, what).astype(np.float32, copy=False)

    def _check_finite(self, img, rel: str, what: str):
        bad = ~np.isfinite(img)
        if bad.any():
            n = int(bad.reshape(bad.shape[0], bad.shape[1], -1).any(-1).sum()) if bad.ndim >= 2 else int(bad.sum())
            raise ScanError(f"{self._json()}: {what}: {self.path(rel)}: {n} pixels are NaN or Inf")

    def _check_negative(self, img, p, what):
        """Refuse values below :data:`NEGATIVE_FLOOR`; clip the noise floor above it to 0."""
        with np.errstate(invalid="ignore"):
            neg = img < 0
            if not neg.any():
                return img
            bad = (img < NEGATIVE_FLOOR).any(axis=-1)
        if bad.any():
            frac = float(bad.mean())
            raise ScanError(f"{self._json()}: {what}: {p} has negative values in {100 * frac:.3g}% of its "
                            f"pixels (min {float(np.nanmin(img)):.3g}); light cannot be negative: values "
                            f"below {NEGATIVE_FLOOR:g} are refused, the noise above it is clipped to 0")
        return np.where(neg, np.float32(0), img)

    def _check_shape(self, img, p, what):
        if img.shape[:2] != self.resolution:
            raise ScanError(f"{self._json()}: {what}: {p} is {img.shape[1]}x{img.shape[0]}, "
                            f"the camera is {self.camera.width}x{self.camera.height}")

    @property
    def json_path(self) -> str:
        """The scan's ``scan.json`` (``"scan"`` when it has no folder): what error messages name."""
        return str(Path(self.root) / "scan.json") if self.root is not None else "scan"

    def _json(self) -> str:
        return self.json_path

    def load_frames(self, indices=None) -> np.ndarray:
        """The input images ``(N, H, W, 3)`` float32, linear (sRGB frames are linearised).

        ``indices`` selects frames (a sequence of ints, default all). Frames come from the
        ``frames`` list, or from ``video`` when the scan has no list.
        """
        if self.frames:
            idx = range(len(self.frames)) if indices is None else list(indices)
            out = [self._load_image(self.frames[i].file, f"frames[{i}].file") for i in idx]
        elif self.video is not None:
            out = _read_video_frames(self.path(self.video), indices, f"{self._json()}: video")
            for i, img in enumerate(out):
                self._check_shape(img, self.path(self.video), f"video frame {i}")
        else:
            raise ScanError(f"{self._json()}: the scan has neither 'frames' nor 'video'")
        H, W = self.resolution
        return np.stack(out).astype(np.float32) if out else np.zeros((0, H, W, 3), np.float32)

    def load_test(self) -> tuple:
        """``(images (N, H, W, 3) float32 linear, lights (N, 3) or None)`` of the test frames."""
        if not self.test:
            raise ScanError(f"{self._json()}: the scan has no 'test' frames")
        imgs = np.stack([self._load_image(f.file, f"test[{i}].file") for i, f in enumerate(self.test)])
        return imgs, self.lights("test")

    def load_collocated(self) -> np.ndarray:
        """The collocated image ``(H, W, 3)`` float32, linear."""
        if self.collocated is None:
            raise ScanError(f"{self._json()}: the scan has no 'collocated' image")
        return self._load_image(self.collocated.file, "collocated.file")

    def load_mask(self) -> np.ndarray | None:
        """The object mask ``(H, W)`` bool, or None when the scan has none."""
        from mi_svbrdf.io.exr import ImageError, read_mask
        if self.mask is None:
            return None
        p = self.path(self.mask)
        try:
            m = read_mask(p)
        except ImageError as e:
            raise ScanError(f"{self._json()}: mask: {e}") from None
        self._check_shape(m, p, "mask")
        return m

    def load_depth(self) -> np.ndarray | None:
        """Depth along the view axis ``(H, W)`` float32 (0 off the object), or None."""
        from mi_svbrdf.io.exr import ImageError, read_exr
        if self.depth is None:
            return None
        p = self.path(self.depth)
        try:
            d = read_exr(p)[..., 0]
        except ImageError as e:
            raise ScanError(f"{self._json()}: depth: {e}") from None
        self._check_shape(d, p, "depth")
        return d

    def load_gt(self) -> dict:
        """Ground-truth maps by name: ``(H, W, 3)`` float32, except ``roughness`` ``(H, W)``.

        Only the maps listed in :data:`GT_MAPS` that the scan names are loaded.
        """
        from mi_svbrdf.io.exr import ImageError, read_exr
        if not self.gt:
            raise ScanError(f"{self._json()}: the scan has no 'gt' maps")
        out = {}
        for name in GT_MAPS:
            if name not in self.gt:
                continue
            p = self.path(self.gt[name])
            try:
                arr = read_exr(p)
            except ImageError as e:
                raise ScanError(f"{self._json()}: gt.{name}: {e}") from None
            self._check_shape(arr, p, f"gt.{name}")
            out[name] = arr[..., 0].copy() if name == "roughness" else arr
        return out

    def load_mesh(self):
        """The object's mesh as a ``trimesh.Trimesh``."""
        import trimesh
        if self.mesh is None:
            raise ScanError(f"{self._json()}: the scan has no 'mesh'")
        p = self.path(self.mesh)
        if not p.is_file():
            raise ScanError(f"{self._json()}: mesh: file not found: {p}")
        try:
            return trimesh.load(str(p), force="mesh", process=False)
        except Exception as e:  # trimesh raises many kinds for a bad file
            raise ScanError(f"{self._json()}: mesh: {p}: not a readable mesh ({e})") from None

    # ------------------------------------------------------------------ (de)serialisation
    def read_all(self) -> None:
        """Read every file the scan names (frames, test frames, the collocated image, mask, depth,
        ground-truth maps, mesh) and discard them: a truncated or unreadable file, and a frame or
        ground-truth map with NaN or Inf pixels, raise :class:`ScanError` naming its key and path."""
        images = (".exr", ".png", ".jpg", ".jpeg", ".tif", ".tiff")
        for key, rel in self.files():
            if key.startswith(("frames[", "test[", "collocated")) and Path(rel).suffix.lower() in images:
                self._check_finite(self._load_image(rel, key), rel, key)
        self.load_mask()
        self.load_depth()
        if self.gt:
            for name, img in self.load_gt().items():
                self._check_finite(img, self.gt[name], f"gt.{name}")
        if self.mesh is not None:
            self.load_mesh()

    def files(self) -> list:
        """``(key, relative path)`` of every file the scan names, in ``scan.json`` order."""
        out = [(f"frames[{i}].file", f.file) for i, f in enumerate(self.frames)]
        if self.video is not None:
            out.append(("video", self.video))
        if self.collocated is not None:
            out.append(("collocated.file", self.collocated.file))
        for key in ("mask", "depth", "mesh"):
            if getattr(self, key) is not None:
                out.append((key, getattr(self, key)))
        out += [(f"test[{i}].file", f.file) for i, f in enumerate(self.test)]
        for name, rel in (self.gt or {}).items():
            out.append((f"gt.{name}", rel))
        return out

    def to_dict(self) -> dict:
        """The ``scan.json`` content (unknown keys of the file it came from included)."""
        def frame(f: Frame) -> dict:
            return {"file": f.file, "light": None if f.light is None else [float(x) for x in f.light]}
        d = {"version": self.version, "camera": self.camera.to_dict(), "colorspace": self.colorspace,
             "intensity": None if self.intensity is None else float(self.intensity)}
        if self.frames:
            d["frames"] = [frame(f) for f in self.frames]
        if self.video is not None:
            d["video"] = self.video
        if self.collocated is not None:
            d["collocated"] = {"file": self.collocated.file}
            if self.collocated.light is not None:
                d["collocated"]["light"] = [float(x) for x in self.collocated.light]
        for key in ("mask", "depth", "mesh"):
            if getattr(self, key) is not None:
                d[key] = getattr(self, key)
        if self.test:
            d["test"] = [frame(f) for f in self.test]
        if self.gt is not None:
            d["gt"] = dict(self.gt)
        for k, v in self.extra.items():
            d.setdefault(k, v)
        return d

    @classmethod
    def from_dict(cls, d: dict, root=None, source: str = "scan.json") -> "Scan":
        """Validate and parse a ``scan.json`` dict; errors name ``source`` and the key."""
        return _parse(d, root, source)


# ---------------------------------------------------------------------- validation
def _fail(source, key, msg):
    raise ScanError(f"{source}: key '{key}': {msg}")


def _vec3(v, source, key) -> tuple:
    if (not isinstance(v, (list, tuple)) or len(v) != 3
            or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v)):
        _fail(source, key, f"must be a list of 3 numbers, got {v!r}")
    if not all(math.isfinite(x) and abs(x) <= MAX_COORDINATE for x in v):
        _fail(source, key, f"must be finite and within ±{MAX_COORDINATE:g} scene units, got {v!r}")
    return tuple(float(x) for x in v)


def _relpath(v, source, key) -> str:
    if not isinstance(v, str) or not v:
        _fail(source, key, f"must be a non-empty path string, got {v!r}")
    if os.path.isabs(v):
        _fail(source, key, f"must be relative to the scan folder, got absolute path {v!r}")
    return v


def _frame(v, source, key, light_allowed=True) -> Frame:
    if not isinstance(v, dict):
        _fail(source, key, f"must be an object {{\"file\": ..., \"light\": ...}}, got {v!r}")
    _check_keys(v, ("file", "light"), source, key + ".")
    if "file" not in v:
        _fail(source, key + ".file", "missing")
    light = v.get("light")
    if light is not None:
        light = _vec3(light, source, key + ".light")
    return Frame(_relpath(v["file"], source, key + ".file"), light)


def _frames(v, source, key) -> list:
    if not isinstance(v, list):
        _fail(source, key, f"must be a list of frames, got {type(v).__name__}")
    return [_frame(f, source, f"{key}[{i}]") for i, f in enumerate(v)]


def _camera(v, source) -> Camera:
    if not isinstance(v, dict):
        _fail(source, "camera", f"must be an object, got {v!r}")
    _check_keys(v, _CAMERA_KEYS, source, "camera.")
    for k in _CAMERA_KEYS:
        if k not in v:
            _fail(source, f"camera.{k}", "missing")
    for k in ("width", "height"):
        if not isinstance(v[k], int) or isinstance(v[k], bool) or v[k] <= 0:
            _fail(source, f"camera.{k}", f"must be a positive integer, got {v[k]!r}")
    fov = v["fov_deg"]
    if not isinstance(fov, (int, float)) or isinstance(fov, bool) or not 0 < fov <= FOV_MAX_DEG:
        _fail(source, "camera.fov_deg", f"must be a number in (0, {FOV_MAX_DEG:g}] (a pinhole camera), got {fov!r}")
    vecs = {k: _vec3(v[k], source, f"camera.{k}") for k in ("origin", "target", "up")}
    try:
        cam = Camera(float(fov), v["width"], v["height"], **vecs)
        cam.axes()
    except ValueError as e:
        _fail(source, "camera", str(e))
    return cam


def _parse(d, root, source) -> Scan:
    if not isinstance(d, dict):
        raise ScanError(f"{source}: must hold a JSON object, got {type(d).__name__}")
    _check_keys(d, _KNOWN_KEYS, source, strict=False)
    version = d.get("version", FORMAT_VERSION)
    if version != FORMAT_VERSION or isinstance(version, bool):
        _fail(source, "version", f"unsupported version {version!r} (this reader knows {FORMAT_VERSION})")
    if "camera" not in d:
        _fail(source, "camera", "missing")
    camera = _camera(d["camera"], source)
    if "colorspace" not in d:
        _fail(source, "colorspace", f"missing (one of {', '.join(COLORSPACES)})")
    if d["colorspace"] not in COLORSPACES:
        _fail(source, "colorspace", f"must be one of {', '.join(COLORSPACES)}, got {d['colorspace']!r}")
    intensity = d.get("intensity")
    if intensity is not None:
        if (not isinstance(intensity, (int, float)) or isinstance(intensity, bool)
                or not math.isfinite(intensity) or intensity <= 0):
            _fail(source, "intensity", f"must be a positive number or null, got {intensity!r}")
        intensity = float(intensity)
    frames = _frames(d["frames"], source, "frames") if "frames" in d else []
    video = _relpath(d["video"], source, "video") if d.get("video") is not None else None
    if not frames and video is None:
        _fail(source, "frames", "missing or empty, and no 'video' is given")
    collocated = None
    if d.get("collocated") is not None:
        collocated = _frame(d["collocated"], source, "collocated")
    opt = {k: _relpath(d[k], source, k) if d.get(k) is not None else None
           for k in ("mask", "depth", "mesh")}
    test = _frames(d["test"], source, "test") if d.get("test") is not None else []
    gt = None
    if d.get("gt") is not None:
        if not isinstance(d["gt"], dict):
            _fail(source, "gt", f"must be an object of map paths, got {d['gt']!r}")
        _check_keys(d["gt"], GT_MAPS + ("mask", "depth", "mesh"), source, "gt.", strict=False)
        gt = {k: _relpath(v, source, f"gt.{k}") for k, v in d["gt"].items()}
    extra = {k: v for k, v in d.items() if k not in _KNOWN_KEYS}
    return Scan(camera=camera, colorspace=d["colorspace"], intensity=intensity, frames=frames,
                collocated=collocated, test=test, gt=gt, video=video, version=version,
                extra=extra, root=None if root is None else Path(root), **opt)


class _NonFinite(ValueError):
    pass


def _no_constant(name):
    raise _NonFinite(name)


def _finite_float(text):
    v = float(text)
    if not math.isfinite(v):
        raise _NonFinite(text)
    return v


def _check_keys(v: dict, allowed, source, where: str = "", strict: bool = True):
    """Refuse a key of ``v`` that is not in ``allowed``, naming it and the closest valid key.
    ``strict=False`` (the top level, where other keys are kept as metadata) refuses only keys
    close to a valid one: a misspelling (``"colorspce"``) is an error, ``"note"`` is kept."""
    import difflib
    for k in v:
        if k in allowed:
            continue
        close = difflib.get_close_matches(str(k), list(allowed), n=1, cutoff=0.75)
        if strict or close:
            hint = f"; did you mean '{close[0]}'?" if close else f" (valid: {', '.join(sorted(allowed))})"
            raise ScanError(f"{source}: unknown key '{where}{k}'{hint}")


# ---------------------------------------------------------------------- files
def load_scan(path, check_files: bool = True) -> Scan:
    """Read and validate a scan: ``path`` is ``scan.json`` or the folder that holds it.

    With ``check_files`` every file the scan names must exist; the error names the key and the
    resolved path. Images themselves are read lazily by the ``Scan.load_*`` methods.
    """
    p = Path(path)
    if p.is_dir():
        p = p / "scan.json"
    if p.is_dir():
        raise ScanError(f"{p}: is a folder, not the scan's JSON file")
    if not p.is_file():
        raise ScanError(f"{p}: file not found")
    text = None
    try:
        text = p.read_text()
        d = json.loads(text, parse_constant=_no_constant, parse_float=_finite_float)
    except _NonFinite as e:
        line = text.count("\n", 0, max(text.find(str(e)), 0)) + 1
        raise ScanError(f"{p}: line {line}: {e} is not a number JSON allows (a NaN or infinite "
                        "value); write a finite number or null") from None
    except json.JSONDecodeError as e:
        raise ScanError(f"{p}: not valid JSON (line {e.lineno}, column {e.colno}: {e.msg})") from None
    except UnicodeDecodeError as e:
        raise ScanError(f"{p}: not a UTF-8 text file ({e})") from None
    scan = _parse(d, p.parent, str(p))
    if check_files:
        for key, rel in scan.files():
            f = scan.path(rel)
            if f.is_dir():
                raise ScanError(f"{p}: key '{key}': {f} is a folder, not a file")
            if not f.is_file():
                raise ScanError(f"{p}: key '{key}': file not found: {f}")
    return scan


def save_scan(scan: Scan, folder) -> Path:
    """Write ``scan.json`` into ``folder`` atomically (paths are written as they are).

    Returns the path of ``scan.json``; ``scan.root`` becomes ``folder``. The images are not
    touched: write them first, so that a ``scan.json`` only appears for a complete scan.
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    target = folder / "scan.json"
    text = _dumps(scan.to_dict())
    fd, tmp = tempfile.mkstemp(prefix=".scan.", suffix=".json", dir=folder)
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
        from .guard import honour_umask
        honour_umask(tmp, folder=False)              # mkstemp made it 0600
        os.replace(tmp, target)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    scan.root = folder
    return target


def _dumps(d: dict) -> str:
    """JSON with 2-space indent, lists of numbers kept on one line."""
    text = json.dumps(d, indent=2)
    flat = re.compile(r"\[\s*((?:-?[0-9.eE+]+,\s*)*-?[0-9.eE+]+)\s*\]")
    return flat.sub(lambda m: "[" + ", ".join(x.strip() for x in m.group(1).split(",")) + "]", text) + "\n"


# ---------------------------------------------------------------------- video
def _video_frame_count(path) -> int:
    from mi_svbrdf.io.video import VideoError, video_frame_count
    try:
        return video_frame_count(path)
    except VideoError as e:
        raise ScanError(f"video: {e}") from None


def _read_video_frames(path, indices, what) -> list:
    """Decode frames (all, or ``indices`` in that order) of an sRGB video as linear float32."""
    from mi_svbrdf.io.video import VideoError, iter_video_frames
    want = None if indices is None else [int(i) for i in indices]
    try:
        frames = dict(iter_video_frames(path, indices=want))
    except VideoError as e:
        raise ScanError(f"{what}: {e}") from None
    order = sorted(frames) if want is None else want
    missing = [j for j in order if j not in frames]
    if missing:
        raise ScanError(f"{what}: {path} has {len(frames) if want is None else 'fewer'} frames, "
                        f"asked for frame {missing[0]}")
    return [frames[j] for j in order]


def scan_inputs(scan) -> list:
    """Every path a fit reads: the scan folder, ``scan.json`` and each file it names."""
    return [scan.root, scan.root / "scan.json"] + [scan.path(rel) for _, rel in scan.files()]


def check_resolution(scan, res) -> None:
    """Refuse ``--res`` unless it divides the scan's width (and the factor divides its height)."""
    if res is None:
        return
    W, H = scan.camera.width, scan.camera.height
    res = int(res)
    if res > W or W % res or H % (W // res):
        divs = [d for d in range(8, W + 1) if W % d == 0 and H % (W // d) == 0]
        raise ValueError(f"--res {res}: must divide the scan's width {W} (scan {W}x{H}: "
                         f"--res one of {', '.join(map(str, divs)) or 'none'}); it is never rounded")
