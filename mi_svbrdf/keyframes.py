"""Key frame selection by k-means (paper Sect. 3.4 and Fig. 7).

Frames that look alike were lit from nearby flash positions, so clustering the frames and keeping
one frame per cluster picks a set of well-spread lighting directions. Each frame is reduced to a
small feature vector (downsampled, luminance, per-frame normalised, see
:class:`KeyframeConfig`), the vectors are clustered with OpenCV's ``cv2.kmeans`` (k-means++ seeding,
several attempts, seeded so the result is deterministic), and the frame nearest each centroid is the
cluster's key frame.

Frames may come as an array, a folder of photos, a list of image files or a video; folders and
videos are streamed, so only the small features are kept in memory.

Example::

    res = select_keyframes("capture.mp4", k=25, config=KeyframeConfig(seed=0))
    res.indices          # sorted frame indices (into the analysed sequence)
    res.names            # their names: video frame numbers or file names
    plot_keyframes(res, lights, "clusters.png")   # when the light positions are known
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from .imaging import luminance
from .io.atomic import atomic_write

NORMALIZATIONS = ("none", "l2", "log", "log_mean", "log_l2")
"""Feature normalisations of :class:`KeyframeConfig` (see its ``normalization`` field)."""


@dataclass
class KeyframeConfig:
    """Settings of :func:`select_keyframes`."""

    size: int = 32
    """Frames are downsampled (area filter) to ``size × size`` pixels before clustering."""
    color: bool = False
    """Cluster RGB features; the default uses luminance only (the flash colour is fixed, so the
    light position shows in the shading, not in the colour)."""
    normalization: str = "l2"
    """How a downsampled frame becomes a feature: ``none`` (linear values), ``l2`` (linear, unit
    L2 norm), ``log`` (``log(x + log_eps)``), ``log_mean`` (log, per-frame mean removed) or
    ``log_l2`` (log, mean removed, unit L2 norm). ``l2`` is the default (docs/defaults.md)."""
    log_eps: float = 0.01
    """Offset inside the log (the same as the fit loss's ``log(x + 0.01)``)."""
    attempts: int = 5
    """k-means restarts (k-means++ seeding each); the most compact clustering is kept."""
    max_iter: int = 100
    """Maximum Lloyd iterations per attempt."""
    eps: float = 1e-5
    """Stop an attempt when the centroids move less than this."""
    seed: int = 0
    """Seed of OpenCV's RNG (``cv2.setRNGSeed``): the same seed gives the same key frames."""

    def __post_init__(self):
        if self.normalization not in NORMALIZATIONS:
            raise ValueError(f"KeyframeConfig.normalization must be one of {NORMALIZATIONS}, "
                             f"got {self.normalization!r}")
        if int(self.size) < 2:
            raise ValueError(f"KeyframeConfig.size must be >= 2, got {self.size}")
        if int(self.attempts) < 1 or int(self.max_iter) < 1:
            raise ValueError("KeyframeConfig.attempts and max_iter must be >= 1")
        if float(self.log_eps) <= 0:
            raise ValueError(f"KeyframeConfig.log_eps must be positive, got {self.log_eps}")


@dataclass
class KeyframeResult:
    """The outcome of :func:`select_keyframes`.

    Clusters are numbered in the order of ``indices``: cluster ``j``'s key frame is
    ``indices[j]``, and frame ``i`` belongs to cluster ``labels[i]``.
    """

    indices: np.ndarray
    """``(k,)`` int: the key frames, sorted, as indices into the analysed frame sequence."""
    labels: np.ndarray
    """``(N,)`` int: the cluster of every analysed frame."""
    centroids: np.ndarray
    """``(k, D)`` float32: the cluster centroids in feature space."""
    distances: np.ndarray
    """``(k,)`` float: feature distance of each key frame to its centroid."""
    compactness: float
    """Sum of squared feature distances of all frames to their centroids (OpenCV's measure)."""
    names: list = field(default_factory=list)
    """``(N,)`` names of the analysed frames: file names, video frame numbers, or ``0..N-1``."""
    config: KeyframeConfig | None = None
    """The settings used."""

    @property
    def k(self) -> int:
        return int(len(self.indices))

    @property
    def key_names(self) -> list:
        """Names of the key frames, in the order of ``indices``."""
        return [self.names[i] for i in self.indices] if self.names else list(self.indices)

    def cluster_sizes(self) -> np.ndarray:
        """``(k,)`` number of frames in each cluster."""
        return np.bincount(self.labels, minlength=self.k)

    def to_dict(self) -> dict:
        """A JSON-ready summary (indices, names, labels, cluster sizes, compactness)."""
        return {"indices": [int(i) for i in self.indices],
                "names": [str(n) for n in self.key_names],
                "labels": [int(x) for x in self.labels],
                "cluster_sizes": [int(x) for x in self.cluster_sizes()],
                "compactness": float(self.compactness)}


# ------------------------------------------------------------------------------------ features
def frame_feature(frame: np.ndarray, config: KeyframeConfig, mask: np.ndarray | None = None
                  ) -> np.ndarray:
    """The clustering feature of one linear frame ``(H, W, 3)`` (or an already small one).

    ``mask`` (bool ``(size, size)``, already downsampled) restricts the feature to object pixels.
    """
    import cv2
    f = np.asarray(frame, dtype=np.float32)
    if f.ndim != 3 or f.shape[-1] != 3:
        raise ValueError(f"a frame must be (H, W, 3), got shape {f.shape}")
    s = int(config.size)
    if f.shape[:2] != (s, s):
        f = cv2.resize(f, (s, s), interpolation=cv2.INTER_AREA)
    f = np.clip(f, 0.0, None)
    x = f if config.color else luminance(f, np.float32)[..., None]
    if mask is not None:
        x = x[mask]
    x = x.reshape(-1).astype(np.float64)
    norm = config.normalization
    if norm.startswith("log"):
        x = np.log(x + float(config.log_eps))
    if norm in ("log_mean", "log_l2"):
        x = x - x.mean()
    if norm in ("l2", "log_l2"):
        x = x / max(float(np.linalg.norm(x)), 1e-12)
    return x.astype(np.float32)


def _downsampled_mask(mask, size: int) -> np.ndarray:
    import cv2
    m = np.asarray(mask, dtype=np.float32)
    if m.ndim != 2:
        raise ValueError(f"the key-frame mask must be (H, W), got shape {m.shape}")
    m = cv2.resize(m, (size, size), interpolation=cv2.INTER_AREA) >= 0.5
    if not m.any():
        raise ValueError("the key-frame mask is empty at the feature resolution")
    return m


def frame_features(source, config: KeyframeConfig | None = None, mask=None, step: int = 1,
                   max_frames: int | None = None) -> tuple[np.ndarray, list]:
    """Features ``(N, D)`` and names of every frame of ``source``, streamed.

    ``source``: an ``(N, H, W, 3)`` array (or a sequence of frames), a folder of photos, a list of
    image files, or a video file. ``step``/``max_frames`` thin a video or a folder out.
    """
    from .io.exr import read_image
    from .io.video import VIDEO_EXTENSIONS, iter_photo_folder, iter_video_frames, is_video_path
    cfg = config or KeyframeConfig()
    s = int(cfg.size)
    m = None if mask is None else _downsampled_mask(mask, s)
    feats, names = [], []
    if isinstance(source, (str, os.PathLike)):
        p = Path(source)
        if p.is_dir():
            it = ((f.name, img) for f, img in iter_photo_folder(p, size=(s, s)))
        elif is_video_path(p):      # a missing or unreadable video raises VideoError (named)
            # the video reader applies step and max_frames itself, and downsamples while decoding
            it = iter_video_frames(p, step=step, max_frames=max_frames, size=(s, s))
            step, max_frames = 1, None
        elif p.exists():
            raise ValueError(f"{p}: neither a folder of photos nor a video "
                             f"({', '.join(VIDEO_EXTENSIONS)})")
        else:
            raise FileNotFoundError(f"{p}: no such frame folder or video")
    elif isinstance(source, np.ndarray):
        if source.ndim != 4 or source.shape[-1] != 3:
            raise ValueError(f"frames must be an (N, H, W, 3) array, got shape {source.shape}")
        it = ((i, source[i]) for i in range(source.shape[0]))
    else:
        items = list(source)
        if items and isinstance(items[0], (str, os.PathLike)):
            it = ((Path(f).name, read_image(f)) for f in items)
        else:
            it = ((i, np.asarray(f)) for i, f in enumerate(items))
    for j, (name, img) in enumerate(it):
        if j % int(step):
            continue
        feats.append(frame_feature(img, cfg, m))
        names.append(name)
        if max_frames is not None and len(feats) >= int(max_frames):
            break
    if not feats:
        raise ValueError(f"{source if not isinstance(source, np.ndarray) else 'frames'}: "
                         f"no frames to select key frames from")
    return np.stack(feats), names


# ------------------------------------------------------------------------------------ selection
def cluster_features(features: np.ndarray, k: int, config: KeyframeConfig | None = None,
                     names: Sequence | None = None) -> KeyframeResult:
    """k-means over feature vectors ``(N, D)``; see :func:`select_keyframes`."""
    import cv2
    cfg = config or KeyframeConfig()
    x = np.ascontiguousarray(features, dtype=np.float32)
    n = x.shape[0]
    k = int(k)
    if k < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    if n < k:
        raise ValueError(f"cannot select k={k} key frames from only {n} frames "
                         f"(give at least {k} frames or a smaller k)")
    cv2.setRNGSeed(int(cfg.seed))
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, int(cfg.max_iter), float(cfg.eps))
    compactness, labels, centers = cv2.kmeans(x, k, None, crit, int(cfg.attempts),
                                              cv2.KMEANS_PP_CENTERS)
    labels = labels.reshape(-1).astype(np.int64)
    d2 = ((x[:, None, :] - centers[None, :, :]) ** 2).sum(-1)        # (N, k)
    chosen = np.full(k, -1, dtype=np.int64)
    for j in range(k):
        members = np.flatnonzero(labels == j)
        if members.size:
            chosen[j] = members[np.argmin(d2[members, j])]
    # An empty cluster (possible with duplicate frames): take the unused frame farthest from the
    # key frames chosen so far, which adds the most coverage.
    for j in np.flatnonzero(chosen < 0):
        used = chosen[chosen >= 0]
        far = ((x[:, None, :] - x[used][None, :, :]) ** 2).sum(-1).min(axis=1)
        far[used] = -1.0
        chosen[j] = int(np.argmax(far))
        centers[j] = x[chosen[j]]
        labels[chosen[j]] = j
    order = np.argsort(chosen)
    relabel = np.empty(k, dtype=np.int64)
    relabel[order] = np.arange(k)
    indices = chosen[order]
    return KeyframeResult(indices=indices, labels=relabel[labels], centroids=centers[order],
                          distances=np.sqrt(d2[indices, order]), compactness=float(compactness),
                          names=list(names) if names is not None else list(range(n)), config=cfg)


def select_keyframes(frames, k: int = 25, config: KeyframeConfig | None = None, mask=None,
                     step: int = 1, max_frames: int | None = None) -> KeyframeResult:
    """Pick ``k`` key frames by k-means (paper Sect. 3.4).

    Args:
        frames: linear frames ``(N, H, W, 3)`` (float), a sequence of such frames, a folder of
            photos, a list of image files, or a video file (folders and videos are streamed).
        k: the number of key frames (25 in the paper).
        config: feature and clustering settings (:class:`KeyframeConfig`).
        mask: optional bool ``(H, W)`` object mask; the features then use object pixels only.
        step, max_frames: analyse every ``step``-th frame, at most ``max_frames`` of them.

    Returns:
        A :class:`KeyframeResult`; its ``indices`` are sorted and index the analysed frames.

    Raises:
        ValueError: fewer analysed frames than ``k``, or malformed frames.
    """
    cfg = config or KeyframeConfig()
    feats, names = frame_features(frames, cfg, mask=mask, step=step, max_frames=max_frames)
    if len(feats) < int(k):
        what = f"{frames}: " if isinstance(frames, (str, os.PathLike)) else ""
        raise ValueError(f"{what}cannot select k={int(k)} key frames from only {len(feats)} "
                         f"frames (give at least {int(k)} frames or a smaller k)")
    return cluster_features(feats, k, cfg, names)


# ------------------------------------------------------------------------------------ plotting
def plot_keyframes(result: KeyframeResult, lights, path, title: str | None = None) -> Path:
    """Draw a Fig. 7-style scatter of the clusters; returns the written path (PNG, atomic).

    Every frame is a dot at the ``(x, y)`` of its light position ``lights[i]`` (``(N, 3)`` world,
    or ``(N, 2)``), coloured by cluster; key frames are ringed, and each cluster id is written at
    the mean light position of its members.
    """
    import matplotlib
    from matplotlib.figure import Figure      # no pyplot: no global backend or figure state
    path = Path(path)
    L = np.asarray(lights, dtype=np.float64)
    n = len(result.labels)
    if L.ndim != 2 or L.shape[0] != n or L.shape[1] not in (2, 3):
        raise ValueError(f"lights must be ({n}, 3) (one per analysed frame), got shape {L.shape}")
    k = result.k
    if k <= 20:
        colors = [matplotlib.colormaps["tab20"](j) for j in range(k)]
    else:   # hues spread by the golden ratio, so that neighbouring cluster ids differ in colour
        hsv = matplotlib.colormaps["hsv"]
        colors = [hsv((j * 0.618034) % 1.0) for j in range(k)]
    fig = Figure(figsize=(6, 6), dpi=110)
    ax = fig.subplots()
    ax.scatter(L[:, 0], L[:, 1], c=[colors[j] for j in result.labels], s=18, linewidths=0)
    key = L[result.indices]
    ax.scatter(key[:, 0], key[:, 1], facecolors="none", edgecolors="black", s=70, linewidths=1.2,
               label="key frame", zorder=4)
    for j in range(k):
        c = L[result.labels == j, :2].mean(axis=0)
        ax.annotate(str(j), c, ha="center", va="center", fontsize=8, weight="bold",
                    bbox={"boxstyle": "round,pad=0.15", "fc": "white", "ec": colors[j],
                          "alpha": 0.7},
                    zorder=3)
    ax.set_xlabel("light x")
    ax.set_ylabel("light y")
    ax.set_aspect("equal")
    ax.set_title(title or f"{n} frames clustered into {k} groups")
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    return atomic_write(path, lambda tmp: fig.savefig(tmp, format="png"))
