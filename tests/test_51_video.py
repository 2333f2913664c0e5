"""Video and photo-folder input (io/video.py): decoding to linear, streaming, errors, saturation,
the auto-exposure / auto-white-balance check on synthetic sweeps, and the mp4 writer."""
import cv2
import numpy as np
import pytest

from mi_svbrdf.io.exr import ImageError, linear_to_srgb, srgb_to_linear, write_png
from synthetic_sphere import render_sphere
from mi_svbrdf.io.video import (ExposureCheckConfig, VideoError, check_exposure_locked,
                                exposure_statistics, list_photo_folder, read_photo_folder,
                                read_video_frames, saturation_mask, video_codec,
                                video_frame_count, write_video)

LUM = np.array([0.2126, 0.7152, 0.0722])


def _q8(x):
    return srgb_to_linear(np.round(linear_to_srgb(x) * 255) / 255)


def _sweep(n=60, res=64, textured=False, ks=0.0, gain=2.0):
    """A flashlight sweeping a Lissajous path through the 2×2 square of the camera plane over a
    sphere (fov 60°, distance 2), linear, clipped, before any camera processing."""
    s = np.linspace(0.0, 1.0, n)
    lights = np.stack([0.9 * np.cos(2 * np.pi * s), 0.8 * np.sin(4 * np.pi * s),
                       np.full(n, 2.0)], -1)
    imgs, hit = render_sphere(lights, res, 0.6, ks, gain, textured)
    return imgs, hit, s


def _auto_exposure(f, hit, lag=0.5):
    """A camera that meters the frame and moves its gain half-way to the target per frame."""
    g, out = 1.0, []
    for frame in f:
        g = lag * g + (1 - lag) * 0.18 / max(float((frame @ LUM)[hit].mean()), 1e-6)
        out.append(frame * g)
    return np.asarray(out)


def _auto_white_balance(f, hit, s):
    """Grey-world white balance, applied with a strength that drifts over the sweep."""
    out = []
    for frame, si in zip(f, s):
        m = frame[hit].mean(0)
        gains = 1 + (m.mean() / m - 1) * (0.3 + 0.7 * si)
        out.append(frame * gains)
    return np.asarray(out)


def _camera(f):
    return _q8(np.clip(f, 0.0, 1.0)).astype(np.float32)


def test01_write_and_read_back_a_video(tmp_path):
    f, _, _ = _sweep(n=20, res=48)
    frames = _camera(f)
    path = write_video(frames, tmp_path / "clip.mp4", fps=24)
    assert path.is_file() and not list(tmp_path.glob(".clip*"))    # atomic: no temp file left
    back = read_video_frames(path)
    assert back.shape == frames.shape and back.dtype == np.float32
    assert video_frame_count(path) == 20 and video_frame_count(path, exact=True) == 20
    err = np.abs(linear_to_srgb(back) - linear_to_srgb(frames)).mean() * 255
    # measured with mp4v at 48²: about 1 level of 255 (lossy codec + YUV 4:2:0)
    assert err < 4.0, f"mean sRGB error {err:.2f}/255 after the codec"
    cap = cv2.VideoCapture(str(path))
    fourcc = int(cap.get(cv2.CAP_PROP_FOURCC)).to_bytes(4, "little").decode()
    cap.release()
    # FFmpeg reports an mp4v stream as FMP4
    names = {"mp4v": {"mp4v", "FMP4"}, "avc1": {"avc1", "h264", "H264"}}[video_codec()]
    assert fourcc in names, fourcc


def test02_streaming_options(tmp_path):
    f, _, _ = _sweep(n=20, res=32)
    path = write_video(_camera(f), tmp_path / "c.mp4", fps=10)
    full = read_video_frames(path)
    assert len(read_video_frames(path, step=3)) == 7
    assert len(read_video_frames(path, max_frames=5)) == 5
    sel = read_video_frames(path, indices=[2, 5, 7])
    assert np.array_equal(sel, full[[2, 5, 7]])
    assert np.array_equal(read_video_frames(path, step=3, max_frames=2), full[[0, 3]])
    enc = read_video_frames(path, max_frames=1, linearize=False)[0]
    assert np.allclose(srgb_to_linear(enc), full[0], atol=1e-6)
    small = read_video_frames(path, max_frames=1, size=(16, 8))
    assert small.shape == (1, 8, 16, 3)


def test03_unreadable_video_names_the_file(tmp_path):
    junk = tmp_path / "junk.mp4"
    junk.write_bytes(b"this is not a video" * 50)
    with pytest.raises(VideoError, match="junk.mp4"):
        read_video_frames(junk)
    with pytest.raises(VideoError, match="missing.mp4: video file not found"):
        video_frame_count(tmp_path / "missing.mp4")
    assert issubclass(VideoError, ImageError)
    with pytest.raises(ValueError, match="no frames"):
        write_video([], tmp_path / "empty.mp4")
    assert not (tmp_path / "empty.mp4").exists()
    with pytest.raises(ValueError, match="frame 1 is 8x8"):
        write_video([np.zeros((4, 4, 3)), np.zeros((8, 8, 3))], tmp_path / "sizes.mp4")


def test04_photo_folder(tmp_path):
    for name, v in (("10.png", 0.2), ("2.png", 0.5), ("1.png", 0.9)):
        write_png(tmp_path / name, np.full((6, 5, 3), v, np.float32))
    (tmp_path / "notes.txt").write_text("ignored")
    assert [p.name for p in list_photo_folder(tmp_path)] == ["1.png", "2.png", "10.png"]
    frames = read_photo_folder(tmp_path)
    assert frames.shape == (3, 6, 5, 3)
    expect = srgb_to_linear(np.round(linear_to_srgb(np.float32(0.5)) * 255) / 255)
    assert np.allclose(frames[1], expect, atol=1e-6)                # sRGB 8-bit → linear
    write_png(tmp_path / "11.png", np.zeros((7, 5, 3), np.float32))
    with pytest.raises(ImageError, match=r"11.png: size 5x7 differs from 1.png \(5x6\)"):
        read_photo_folder(tmp_path)
    with pytest.raises(ImageError, match="no images"):
        list_photo_folder(_empty(tmp_path))


def _empty(tmp_path):
    d = tmp_path / "empty"
    d.mkdir()
    return d


def test05_saturation_mask():
    u8 = np.zeros((1, 3, 3), np.uint8)
    u8[0, 0] = [253, 0, 0]          # 253/255 = 0.992 ≥ 0.99
    u8[0, 1] = [252, 252, 252]      # 0.988 < 0.99
    assert saturation_mask(u8).tolist() == [[True, False, False]]
    lin = srgb_to_linear(u8.astype(np.float32) / 255)
    assert saturation_mask(lin).tolist() == [[True, False, False]]
    enc = u8.astype(np.float32) / 255
    assert saturation_mask(enc, linear=False).tolist() == [[True, False, False]]
    u16 = (u8.astype(np.uint16) * 257)
    assert saturation_mask(u16).tolist() == [[True, False, False]]
    with pytest.raises(ValueError, match="H, W, 3"):
        saturation_mask(np.zeros((4, 4)))


@pytest.mark.parametrize("textured,ks", [(False, 0.0), (True, 0.5)])
def test06_exposure_check_flags_auto_exposure_and_white_balance(textured, ks):
    f, hit, s = _sweep(textured=textured, ks=ks)
    locked = _camera(f)
    assert check_exposure_locked(locked, name="locked.mp4") == []
    ae = check_exposure_locked(_camera(_auto_exposure(f, hit)), name="ae.mp4")
    assert len(ae) == 1 and "auto-exposure" in ae[0] and ae[0].startswith("ae.mp4")
    awb = check_exposure_locked(_camera(_auto_white_balance(f, hit, s)))
    assert len(awb) == 1 and "white balance" in awb[0]
    drift = f * np.stack([1 + 0.06 * np.sin(2 * np.pi * s), np.ones_like(s),
                          1 - 0.06 * np.sin(2 * np.pi * s)], -1)[:, None, None, :]
    assert any("white balance" in w for w in check_exposure_locked(_camera(drift)))
    step = f * np.where(s > 0.5, 1.3, 1.0)[:, None, None, None]
    w = check_exposure_locked(_camera(step))
    assert len(w) == 1 and "step" in w[0] and "frames 29 and 30" in w[0]
    # the step test needs frames in capture order
    assert check_exposure_locked(_camera(step), ExposureCheckConfig(sequential=False)) == []


def test07_exposure_statistics_margins():
    f, hit, _ = _sweep()
    st = exposure_statistics(_camera(f))
    assert st["valid"].all() and st["chroma"].shape == (60, 2) and len(st["step_gain"]) == 59
    cfg = ExposureCheckConfig()
    p90 = np.percentile(st["pattern"], 90)
    # measured: the locked sweep's brightness std (0.16) is about twice the AE threshold (0.08),
    # the auto-exposed one's (0.05) about two thirds of it
    assert np.std(st["brightness"]) > 1.5 * cfg.regulation_ratio * p90
    ae = exposure_statistics(_camera(_auto_exposure(f, hit)))
    assert np.std(ae["brightness"]) < 0.8 * cfg.regulation_ratio * np.percentile(ae["pattern"], 90)
    assert np.abs(st["chroma"]).max() < 0.3 * cfg.awb_tolerance
    assert check_exposure_locked(_camera(f)[:2]) == []              # too few frames to judge
