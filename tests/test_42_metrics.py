"""Metrics against values computed by hand."""
import math

import numpy as np
import pytest

from mi_svbrdf.evaluation import metrics


def _mask():
    m = np.zeros((2, 3), bool)
    m[0, 0] = m[0, 1] = m[1, 2] = True  # 3 object pixels
    return m


def test01_map_rmse_by_hand():
    gt = np.zeros((2, 3))
    est = np.zeros((2, 3))
    est[0, 0], est[0, 1], est[1, 2] = 0.3, 0.0, 0.4
    est[1, 0] = 0.9  # off the mask: ignored
    # sqrt((0.09 + 0 + 0.16) / 3)
    assert metrics.map_rmse(est, gt, _mask()) == pytest.approx(math.sqrt(0.25 / 3), abs=1e-12)


def test02_map_rmse_clips_to_unit_range_and_pools_channels():
    gt = np.zeros((2, 3, 3))
    est = np.zeros((2, 3, 3))
    est[0, 0] = [1.5, 0.0, 0.0]   # clipped to 1
    est[1, 2] = [0.0, -2.0, 0.5]  # -2 clipped to 0
    # squared errors: 1 + 0.25 over 9 values
    assert metrics.map_rmse(est, gt, _mask()) == pytest.approx(math.sqrt(1.25 / 9), abs=1e-12)


def test03_normal_error_by_hand():
    gt = np.zeros((2, 3, 3))
    gt[..., 2] = 1.0
    est = gt.copy()
    est[0, 0] = [1.0, 0.0, 1.0]           # 45 degrees (unnormalised on purpose)
    est[0, 1] = [0.0, 1.0, 0.0]           # 90 degrees
    est[1, 2] = [0.0, 0.0, 2.0]           # 0 degrees
    est[1, 1] = [0.0, 0.0, -1.0]          # off the mask
    assert metrics.normal_error_deg(est, gt, _mask()) == pytest.approx(45.0, abs=1e-9)
    est[1, 2] = [0.0, 0.0, -1.0]          # 180 degrees
    assert metrics.normal_error_deg(est, gt, _mask()) == pytest.approx(105.0, abs=1e-9)


def test04_render_rmse_by_hand():
    gt = np.full((2, 2, 3, 3), 0.5)
    est = gt.copy()
    est[0, 0, 0] = [2.0, 2.0, 2.0]        # clipped to 1: error 0.5 on 3 values
    est[1, 1, 2, 0] = 0.1                 # error 0.4 on 1 value
    est[1, 1, 1] = 5.0                    # off the mask
    # 2 images x 3 pixels x 3 channels = 18 values
    want = math.sqrt((3 * 0.25 + 0.16) / 18)
    assert metrics.render_rmse(est, gt, _mask()) == pytest.approx(want, abs=1e-12)


def test05_light_error_by_hand():
    gt = np.array([[0.0, 0.0, 2.0], [1.0, 1.0, 2.0]])
    est = np.array([[3.0, 4.0, 2.0], [1.0, 1.0, 3.0]])
    assert metrics.light_error(est, gt) == pytest.approx((5.0 + 1.0) / 2, abs=1e-12)


def test06_svbrdf_metrics_row():
    m = _mask()
    gt = {"diffuse": np.zeros((2, 3, 3)), "specular": np.zeros((2, 3, 3)),
          "roughness": np.full((2, 3), 0.5), "normal": np.dstack([np.zeros((2, 3, 2)), np.ones((2, 3))])}
    est = {"diffuse": np.full((2, 3, 3), 0.1), "specular": np.zeros((2, 3, 3)),
           "roughness": np.full((2, 3, 3), 0.7), "normal": gt["normal"].copy()}
    row = metrics.svbrdf_metrics(est, gt, m, lights_est=np.zeros((1, 3)), lights_gt=np.ones((1, 3)))
    assert set(row) == {"diffuse_rmse", "specular_rmse", "roughness_rmse", "normal_deg", "light_dist"}
    assert row["diffuse_rmse"] == pytest.approx(0.1, abs=1e-12)
    assert row["specular_rmse"] == pytest.approx(0.0, abs=1e-12)
    assert row["roughness_rmse"] == pytest.approx(0.2, abs=1e-12)
    assert row["normal_deg"] == pytest.approx(0.0, abs=1e-6)
    assert row["light_dist"] == pytest.approx(math.sqrt(3), abs=1e-12)


def test07_bad_input_is_named():
    with pytest.raises(ValueError, match="diffuse: estimate has shape"):
        metrics.map_rmse(np.zeros((2, 3)), np.zeros((3, 2)), _mask(), "diffuse")
    with pytest.raises(ValueError, match="selects no pixel"):
        metrics.map_rmse(np.zeros((2, 3)), np.zeros((2, 3)), np.zeros((2, 3), bool))
    with pytest.raises(ValueError, match="zero-length normal"):
        metrics.normal_error_deg(np.zeros((2, 3, 3)), np.ones((2, 3, 3)), _mask())
