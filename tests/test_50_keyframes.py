"""Key frame selection by k-means (keyframes.py) on a numpy-rendered sphere under a 20×20 light grid
(the paper's Sect. 4.2 key-frame protocol, shrunk to 48² frames)."""
import numpy as np
import pytest

from mi_svbrdf.io.exr import linear_to_srgb, srgb_to_linear, write_png
from synthetic_sphere import render_sphere
from mi_svbrdf.io.video import write_video
from mi_svbrdf.keyframes import (NORMALIZATIONS, KeyframeConfig, frame_feature, plot_keyframes,
                                 select_keyframes)

GRID = np.linspace(-1.0, 1.0, 20)
LIGHTS = np.array([[x, y, 2.0] for y in GRID for x in GRID])      # the camera plane, 2×2 square
SPACING = GRID[1] - GRID[0]


def _render(lights, res=48, radius=0.6, ks=0.6, gain=2.0):
    """Textured sphere at the origin, camera at (0, 0, 2) (fov 60°), point lights, clipped LDR."""
    imgs, _ = render_sphere(lights, res, radius, ks, gain)
    f = np.clip(imgs, 0.0, 1.0).astype(np.float32)
    return srgb_to_linear(np.round(linear_to_srgb(f) * 255) / 255)     # 8-bit quantised


@pytest.fixture(scope="module")
def frames():
    return _render(LIGHTS)


def _spread_stats(result, lights):
    sel = lights[result.indices, :2]
    dd = np.linalg.norm(sel[:, None] - sel[None], axis=-1)
    dd[np.diag_indices(len(sel))] = np.inf
    radius = []
    for j in range(result.k):
        member = lights[result.labels == j, :2]
        radius.append(np.linalg.norm(member - member.mean(0), axis=1))
    cover = np.linalg.norm(lights[:, None, :2] - sel[None], axis=-1).min(1).max()
    return dd.min(), max(r.max() for r in radius), np.mean([r.mean() for r in radius]), cover


def test01_selected_lights_spread_over_the_grid(frames):
    res = select_keyframes(frames, k=25, config=KeyframeConfig(seed=0))
    assert res.indices.shape == (25,) and np.all(np.diff(res.indices) > 0)
    assert res.labels.shape == (400,) and set(res.labels) == set(range(25))
    min_pair, max_radius, mean_radius, cover = _spread_stats(res, LIGHTS)
    # measured (seed 0): min pair 0.32 (3 grid steps), cluster radius max 0.35 / mean 0.16,
    # covering radius 0.33; over seeds 0-3 the min pair was 0.21-0.32
    assert min_pair > 1.5 * SPACING, f"selected lights too close: {min_pair:.3f}"
    assert max_radius < 0.45 and mean_radius < 0.2, (max_radius, mean_radius)
    assert cover < 0.45, f"a grid light is {cover:.3f} away from every key frame's light"
    # a random pick of 25 frames is far worse on the same measures
    rnd = np.random.default_rng(0).choice(400, 25, replace=False)
    sel = LIGHTS[rnd, :2]
    dd = np.linalg.norm(sel[:, None] - sel[None], axis=-1) + np.eye(25) * 9
    assert dd.min() < 0.5 * min_pair


def test02_deterministic_for_a_seed_and_consistent(frames):
    a = select_keyframes(frames, k=25, config=KeyframeConfig(seed=3))
    b = select_keyframes(frames, k=25, config=KeyframeConfig(seed=3))
    assert np.array_equal(a.indices, b.indices) and np.array_equal(a.labels, b.labels)
    # cluster j's key frame is indices[j], and it is the member nearest the centroid
    assert np.array_equal(a.labels[a.indices], np.arange(25))
    assert a.cluster_sizes().sum() == 400 and a.compactness > 0
    for norm in NORMALIZATIONS:
        r = select_keyframes(frames, k=10, config=KeyframeConfig(normalization=norm))
        assert r.k == 10 and len(set(r.indices)) == 10


def test03_fewer_frames_than_k_is_a_clear_error(frames):
    with pytest.raises(ValueError, match=r"k=25 key frames from only 10 frames"):
        select_keyframes(frames[:10], k=25)
    with pytest.raises(ValueError, match="normalization"):
        KeyframeConfig(normalization="zscore")
    with pytest.raises(ValueError, match=r"\(N, H, W, 3\)"):
        select_keyframes(frames[..., 0], k=2)


def test04_folder_and_video_sources(frames, tmp_path):
    # a folder of 8-bit PNGs gives the same key frames as the (8-bit quantised) array
    sub = frames[::8]                                              # 50 frames
    folder = tmp_path / "photos"
    for i, f in enumerate(sub):
        write_png(folder / f"{i}.png", f)
    a = select_keyframes(sub, k=8)
    b = select_keyframes(folder, k=8)
    assert np.array_equal(a.indices, b.indices)
    assert b.key_names == [f"{i}.png" for i in a.indices]           # natural order: 2 before 10
    # a (lossy) video of the 400 frames still spreads the selected lights
    video = write_video(frames, tmp_path / "sweep.mp4", fps=30)
    v = select_keyframes(video, k=25)
    min_pair, max_radius, _, cover = _spread_stats(v, LIGHTS)
    assert min_pair > 1.5 * SPACING and max_radius < 0.5 and cover < 0.5
    half = select_keyframes(video, k=25, step=2)
    assert len(half.labels) == 200 and all(int(n) % 2 == 0 for n in half.names)
    with pytest.raises(ValueError, match=r"sweep.mp4: cannot select k=25 key frames from only 20"):
        select_keyframes(video, k=25, max_frames=20)
    from mi_svbrdf.io.video import VideoError
    with pytest.raises(VideoError, match="gone.mp4"):
        select_keyframes(tmp_path / "gone.mp4", k=2)
    (tmp_path / "notes.txt").write_text("x")
    with pytest.raises(ValueError, match="notes.txt: neither a folder of photos nor a video"):
        select_keyframes(tmp_path / "notes.txt", k=2)


def test05_mask_restricts_the_features(frames):
    import cv2
    cfg = KeyframeConfig(size=16)
    f_full = frame_feature(frames[0], cfg)
    assert f_full.shape == (256,) and np.isclose(np.linalg.norm(f_full), 1.0, atol=1e-5)
    mask = np.zeros((48, 48), bool)
    mask[12:36, 6:30] = True                                      # 8×8 feature pixels at 16²
    small = cv2.resize(mask.astype(np.float32), (16, 16), interpolation=cv2.INTER_AREA) >= 0.5
    assert small.sum() == 64
    f_mask = frame_feature(frames[0], cfg, mask=small)
    assert f_mask.shape == (64,)
    # the masked feature is the normalised restriction of the unnormalised full one
    raw = frame_feature(frames[0], KeyframeConfig(size=16, normalization="none"))
    ref = raw.reshape(16, 16)[small]
    assert np.allclose(f_mask, ref / np.linalg.norm(ref), atol=1e-6)
    r = select_keyframes(frames, k=25, config=cfg, mask=mask)
    assert r.centroids.shape == (25, 64)
    with pytest.raises(ValueError, match="empty"):
        select_keyframes(frames, k=2, config=cfg, mask=np.zeros((48, 48), bool))


def _hue_bins(path) -> int:
    """6°-wide hue bins holding at least 20 saturated, not dark pixels of a PNG."""
    import cv2
    img = cv2.imread(str(path))
    assert img is not None, path
    hsv = cv2.cvtColor(img, cv2.COLOR_BGR2HSV)                        # H in 0..179 (2° steps)
    h = hsv[..., 0][(hsv[..., 1] > 128) & (hsv[..., 2] > 64)].astype(int) // 3
    return int((np.unique(h, return_counts=True)[1] >= 20).sum())


def test06_plot_keyframes(frames, tmp_path):
    import dataclasses
    import warnings

    import cv2
    res = select_keyframes(frames, k=25)
    out = plot_keyframes(res, LIGHTS, tmp_path / "fig7.png")
    img = cv2.imread(str(out))
    assert img is not None and img.shape[0] > 300 and img.shape[1] > 300
    # one colour per cluster: 25 clusters fill >= 20 hue bins (measured 28, 2026-12-15), while
    # the same plot with every frame in one cluster fills <= 2 (measured 1)
    assert _hue_bins(out) >= 20
    one = dataclasses.replace(res, labels=np.zeros_like(res.labels))
    with warnings.catch_warnings():                                  # empty clusters: NaN centres
        warnings.simplefilter("ignore", RuntimeWarning)
        assert _hue_bins(plot_keyframes(one, LIGHTS, tmp_path / "one.png")) <= 2
    with pytest.raises(ValueError, match=r"\(400, 3\)"):
        plot_keyframes(res, LIGHTS[:10], tmp_path / "bad.png")
