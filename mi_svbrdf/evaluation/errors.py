"""The errors of one fit against its scan's ground truth: the Table 1 columns.

:func:`result_errors` is what ``mi-svbrdf fit`` writes into ``summary.json`` and what every row of
the benchmark (:mod:`.table1`) averages.
"""
from __future__ import annotations

import numpy as np

from ..imaging import area_downsample
from . import metrics


def result_errors(res, scan) -> dict:
    """Table 1 metrics of a fit against the scan's ground truth (at the fit resolution).

    Works on whatever ground truth the scan has: a metric whose map is absent is None (a scan
    with only ``gt.normal``, as photometric-stereo data sets give, gets ``nrm`` alone)."""
    gt = scan.load_gt()
    f = scan.camera.width // res.camera.width
    g = {}
    for k, v in gt.items():
        v = np.asarray(v, np.float32)
        v = v if v.ndim == 3 else v[..., None]
        v = area_downsample(v[None], f)[0] if f > 1 else v
        if "normal" in k:
            v = v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-8)
        g[k] = v
    mask = res.mask.copy()
    if "normal" in g:
        mask &= np.linalg.norm(g["normal"], axis=-1) > 0.5
    if scan.mask is not None:
        m = scan.load_mask()
        if f > 1:
            m = area_downsample(m[None, ..., None].astype(np.float32), f)[0, ..., 0] > 0.99
        mask &= m
    out = {"diff": None, "rou": None, "spe": None, "nrm": None, "render": None, "light": None}
    if "diffuse" in g:
        out["diff"] = metrics.map_rmse(res.maps["diffuse"], g["diffuse"], mask)
    if "roughness" in g:
        out["rou"] = metrics.map_rmse(res.maps["roughness"][..., 0], g["roughness"][..., 0], mask)
    if "specular" in g:
        out["spe"] = metrics.map_rmse(res.maps["specular"], g["specular"], mask)
    if "normal" in g:
        out["nrm"] = metrics.normal_error_deg(res.maps["normal"], g["normal"], mask)
    gl = scan.lights()
    if gl is not None:
        out["light"] = metrics.light_error(res.lights, gl[res.frame_indices])
    if scan.test:
        out["render"] = test_render_error(res, scan, mask, f)
    return out


def test_render_error(res, scan, mask, factor, maps=None) -> float:
    """Render RMSE of the fitted model under the scan's test lights (images clipped to [0, 1])."""
    from ..render import SVBRDFMaps, load_geometry, render_images, trace_gbuffer
    imgs, lights = scan.load_test()
    if factor > 1:
        imgs = area_downsample(imgs, factor)
    m = maps if maps is not None else res.maps
    v, f = res.geometry
    scene = load_geometry(vertices=v, faces=f)
    gb = trace_gbuffer(scene, res.camera)
    sv = SVBRDFMaps.from_images(gb, m["diffuse"], m["specular"], m["roughness"][..., 0],
                                m["detail_normal"], np.where(gb.mask[..., None], m["base_normal"], [0, 0, 1.0]))
    est = np.clip(render_images(scene, gb, sv, lights, res.intensity, True), 0, 1)
    return metrics.render_rmse(est, np.clip(imgs, 0, 1), mask)
