"""The scan folder format: round trip, lazy loaders, and clear errors for bad input."""
import json
import shutil

import numpy as np
import pytest

from mi_svbrdf.io.exr import linear_to_srgb, write_exr, write_mask, write_png
from mi_svbrdf.io.scan import Frame, Scan, ScanError, load_scan, save_scan
from mi_svbrdf.render.camera import Camera

H, W = 8, 12


def _write_scan(root, colorspace="linear"):
    """A tiny scan in root/scan_a that shares root/gt via ../ paths; returns (folder, images)."""
    rng = np.random.default_rng(0)
    folder = root / "scan_a"
    ext = "exr" if colorspace == "linear" else "png"
    imgs = rng.uniform(0.0, 1.0, (3, H, W, 3)).astype(np.float32)
    frames = []
    for i, img in enumerate(imgs):
        rel = f"frames/{i:03d}.{ext}"
        (write_exr if ext == "exr" else write_png)(folder / rel, img)
        frames.append(Frame(rel, (-1.0 + i, -1.0, 2.0)))
    write_exr(folder / "collocated.exr", imgs[0])
    write_exr(folder / "test/000.exr", imgs[1])
    mask = np.zeros((H, W), bool)
    mask[2:6, 3:9] = True
    write_mask(root / "gt/mask.png", mask)
    gt = {}
    for name in ("diffuse", "specular", "roughness", "normal", "base_normal", "detail_normal"):
        write_exr(root / f"gt/{name}.exr", rng.uniform(0, 1, (H, W, 3)))
        gt[name] = f"../gt/{name}.exr"
    scan = Scan(camera=Camera(60.0, W, H), colorspace=colorspace, intensity=8.5, frames=frames,
                collocated=Frame("collocated.exr"), mask="../gt/mask.png",
                test=[Frame("test/000.exr", (-0.75, -0.75, 2.0))], gt=gt,
                extra={"note": {"made_by": "test"}})
    save_scan(scan, folder)
    return folder, imgs, mask


def test01_round_trip(tmp_path):
    folder, _, _ = _write_scan(tmp_path)
    scan = load_scan(folder)
    assert scan.root == folder
    assert scan.intensity == 8.5 and scan.colorspace == "linear"
    assert scan.frames[1] == Frame("frames/001.exr", (0.0, -1.0, 2.0))
    assert scan.extra == {"note": {"made_by": "test"}}
    # save again elsewhere and reload: identical description and identical json
    d1 = json.loads((folder / "scan.json").read_text())
    save_scan(scan, folder)
    d2 = json.loads((folder / "scan.json").read_text())
    assert d1 == d2
    assert load_scan(folder / "scan.json") == scan
    assert not list(folder.glob(".scan.*")), "temp file left behind"


def test02_lazy_loaders(tmp_path):
    folder, imgs, mask = _write_scan(tmp_path)
    scan = load_scan(folder)
    fr = scan.load_frames()
    assert fr.shape == (3, H, W, 3) and fr.dtype == np.float32
    assert np.abs(fr - imgs).max() < 1e-6
    assert np.abs(scan.load_frames([2, 0]) - imgs[[2, 0]]).max() < 1e-6
    assert np.abs(scan.load_collocated() - imgs[0]).max() < 1e-6
    test, lights = scan.load_test()
    assert np.abs(test[0] - imgs[1]).max() < 1e-6 and lights.tolist() == [[-0.75, -0.75, 2.0]]
    assert np.array_equal(scan.load_mask(), mask)
    gt = scan.load_gt()
    assert gt["roughness"].shape == (H, W) and gt["normal"].shape == (H, W, 3)
    assert scan.lights().shape == (3, 3)
    assert scan.load_depth() is None


def test03_srgb_frames_are_linearised(tmp_path):
    folder, imgs, _ = _write_scan(tmp_path, colorspace="srgb")
    scan = load_scan(folder)
    fr = scan.load_frames()
    # 8-bit quantisation: one code step in sRGB is at most ~0.0052 in linear values near 1
    err = np.abs(fr - imgs)
    assert err.max() < 6e-3 and err.mean() < 2e-3
    assert not np.allclose(fr, linear_to_srgb(imgs), atol=1e-2)  # really linear, not sRGB codes


def test04_missing_file_is_named(tmp_path):
    folder, _, _ = _write_scan(tmp_path)
    (folder / "frames/001.exr").unlink()
    with pytest.raises(ScanError, match=r"frames\[1\]\.file.*file not found.*001\.exr"):
        load_scan(folder)
    shutil.rmtree(tmp_path / "gt")
    scan = load_scan(folder, check_files=False)
    with pytest.raises(ScanError, match=r"gt\.diffuse.*file not found"):
        scan.load_gt()
    with pytest.raises(ScanError, match=r"frames\[1\]\.file.*file not found"):
        scan.load_frames()


def _expect(folder, edit, pattern):
    d = json.loads((folder / "scan.json").read_text())
    edit(d)
    (folder / "scan.json").write_text(json.dumps(d))
    with pytest.raises(ScanError, match=pattern) as e:
        load_scan(folder)
    assert "scan.json" in str(e.value)


def test05_malformed_keys_are_named(tmp_path):
    folder, _, _ = _write_scan(tmp_path)
    good = (folder / "scan.json").read_text()
    cases = [
        (lambda d: d.pop("camera"), r"'camera': missing"),
        (lambda d: d["camera"].pop("fov_deg"), r"'camera\.fov_deg': missing"),
        (lambda d: d["camera"].update(width=-3), r"'camera\.width': must be a positive integer"),
        (lambda d: d["camera"].update(fov_deg=200), r"'camera\.fov_deg'"),
        (lambda d: d["camera"].update(up=[0, 0, 1]), r"'camera'.*parallel"),
        (lambda d: d.update(colorspace="rec2020"), r"'colorspace': must be one of"),
        (lambda d: d.pop("colorspace"), r"'colorspace': missing"),
        (lambda d: d.update(intensity="bright"), r"'intensity'"),
        (lambda d: d.update(version=7), r"'version'"),
        (lambda d: d["frames"][2].update(light=[1, 2]), r"'frames\[2\]\.light': must be a list of 3"),
        (lambda d: d["frames"][0].pop("file"), r"'frames\[0\]\.file': missing"),
        (lambda d: d.update(frames="frames/*.exr"), r"'frames': must be a list"),
        (lambda d: d.update(frames=[]), r"'frames': missing or empty"),
        (lambda d: d["test"][0].update(file="/abs/x.exr"), r"'test\[0\]\.file'.*absolute"),
        (lambda d: d.update(gt=["a"]), r"'gt': must be an object"),
        (lambda d: d["gt"].update(normal=3), r"'gt\.normal'"),
    ]
    for edit, pattern in cases:
        (folder / "scan.json").write_text(good)
        _expect(folder, edit, pattern)


def test06_not_json_and_wrong_shape(tmp_path):
    folder, _, _ = _write_scan(tmp_path)
    (folder / "scan.json").write_text('{"camera": ')
    with pytest.raises(ScanError, match=r"scan\.json: not valid JSON \(line 1"):
        load_scan(folder)
    with pytest.raises(ScanError, match="file not found"):
        load_scan(tmp_path / "nowhere")
    # a frame whose size does not match the camera
    folder2, _, _ = _write_scan(tmp_path / "b")
    write_exr(folder2 / "frames/000.exr", np.zeros((H + 1, W, 3)))
    with pytest.raises(ScanError, match=r"frames\[0\]\.file.*is 12x9, the camera is 12x8"):
        load_scan(folder2).load_frames()


def test07_video_scan(tmp_path):
    import cv2
    folder = tmp_path / "v"
    folder.mkdir()
    vals = [0.2, 0.5, 0.8]
    vw = cv2.VideoWriter(str(folder / "capture.avi"), cv2.VideoWriter_fourcc(*"MJPG"), 10, (W * 2, H * 2))
    assert vw.isOpened()
    for v in vals:
        vw.write(np.full((H * 2, W * 2, 3), round(v * 255), np.uint8))
    vw.release()
    scan = Scan(camera=Camera(60.0, W * 2, H * 2), colorspace="srgb", video="capture.avi")
    save_scan(scan, folder)
    scan = load_scan(folder)
    assert scan.num_frames == 3
    fr = scan.load_frames([2, 0])
    from mi_svbrdf.io.exr import srgb_to_linear
    want = srgb_to_linear(np.array([0.8, 0.2]))
    assert fr.shape == (2, H * 2, W * 2, 3)
    assert np.abs(fr.mean(axis=(1, 2, 3)) - want).max() < 0.02
    with pytest.raises(ScanError, match="asked for frame 5"):
        scan.load_frames([5])
