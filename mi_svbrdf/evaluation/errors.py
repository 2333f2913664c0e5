"""The errors of one fit against its scan's ground truth: the Table 1 columns.

:func:`result_errors` is what ``mi-svbrdf fit`` writes into ``summary.json`` and what every row of
the benchmark (:mod:`.table1`) averages.
"""
from __future__ import annotations

import numpy as np

from ..imaging import area_downsample
from . import metrics


def gt_at_fit_resolution(res, scan) -> dict:
    """The scan's ground-truth maps area-downsampled to the fit's resolution (normals
    renormalised; every map ``(H, W, C)``); only the maps the scan has."""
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
    return g


#: The relight_wide light grid: 13 × 13 point lights over a 4 × 4 square in the camera plane,
#: centred on the camera (twice the capture protocol's 2 × 2 extent, 8× finer than its 5 × 5 grid).
RELIGHT_WIDE_GRID = (13, 4.0)


def relight_wide_lights(camera, grid: tuple = RELIGHT_WIDE_GRID) -> np.ndarray:
    """``(n², 3)`` light positions of :data:`RELIGHT_WIDE_GRID` for ``camera``."""
    n, side = grid
    left, up, _ = camera.axes()
    v = np.linspace(-side / 2, side / 2, int(n))
    a, b = np.meshgrid(v, v)
    return (np.asarray(camera.origin, np.float64)[None] + a.reshape(-1, 1) * (-np.asarray(left)) +
            b.reshape(-1, 1) * np.asarray(up))


def _fit_scene(res):
    """(scene, G-buffer, renderer, SVBRDFMaps of the fit) on the geometry the fit traced; traced
    once per :func:`result_errors` and shared by its render metrics."""
    from ..render import DeferredRenderer, SVBRDFMaps, load_geometry, trace_gbuffer
    v, f = res.geometry
    scene = load_geometry(vertices=v, faces=f)
    gb = trace_gbuffer(scene, res.camera)
    m = res.maps
    sv = SVBRDFMaps.from_images(gb, m["diffuse"], m["specular"], m["roughness"][..., 0],
                                m["detail_normal"], np.where(gb.mask[..., None], m["base_normal"], [0, 0, 1.0]))
    return scene, gb, DeferredRenderer(scene, gb), sv


def _has_truth_maps(g: dict) -> bool:
    """Whether the ground truth ``g`` has every map a render needs: k_d, k_s, α and normals."""
    return all(k in g for k in ("diffuse", "specular", "roughness")) and \
        g.get("base_normal", g.get("normal")) is not None


def _truth_maps(g: dict, gb):
    """The ground-truth maps ``g`` (:func:`_has_truth_maps`) as ``SVBRDFMaps`` on the G-buffer ``gb``."""
    from ..render import SVBRDFMaps
    nb = g.get("base_normal", g.get("normal"))
    nd = g.get("detail_normal") if "base_normal" in g else None
    return SVBRDFMaps.from_images(gb, g["diffuse"], g["specular"], g["roughness"][..., 0], nd,
                                  np.where(gb.mask[..., None], nb, [0, 0, 1.0]))


def relight_wide_error(res, g: dict, mask, intensity_gt: float | None = None, chunk: int = 32,
                       fit=None) -> float | None:
    """``relight_wide``: RMSE (images clipped to [0, 1], mask pixels) between renders of the fit
    and of the ground-truth maps ``g``, with the same renderer and geometry and shadows, under
    :func:`relight_wide_lights`. The truth uses the scan's intensity when known, else the fit's.
    None when the ground truth lacks k_d, k_s, α or the normals. ``fit``: :func:`_fit_scene`'s
    tuple when the caller has it."""
    if not _has_truth_maps(g):
        return None
    _, gb, r, sv = fit if fit is not None else _fit_scene(res)
    true = _truth_maps(g, gb)
    lights = relight_wide_lights(res.camera)
    I_gt = res.intensity if intensity_gt is None else float(intensity_gt)
    se, count = 0.0, 0
    m2 = np.asarray(mask, bool) & gb.mask
    for i in range(0, len(lights), chunk):
        L = lights[i:i + chunk]
        a = np.clip(r.render_images(sv, L, res.intensity, True), 0, 1)[:, m2]
        b = np.clip(r.render_images(true, L, I_gt, True), 0, 1)[:, m2]
        se += float(np.square(a.astype(np.float64) - b).sum())
        count += a.size
    return float(np.sqrt(se / max(count, 1)))


def result_errors(res, scan, honesty: bool = False) -> dict:
    """Table 1 metrics of a fit against the scan's ground truth (at the fit resolution), plus
    ``rou_corr`` (Pearson correlation of α with the truth, :func:`.metrics.pearson`) and
    ``relight_wide`` (:func:`relight_wide_error`); with ``honesty`` also ``conf_unobs`` and
    ``conf_gap`` (:func:`confidence_honesty`, on the same ground truth and traced geometry).

    Works on whatever ground truth the scan has: a metric whose map is absent is None (a scan
    with only ``gt.normal``, as photometric-stereo data sets give, gets ``nrm`` alone)."""
    g = gt_at_fit_resolution(res, scan)
    f = scan.camera.width // res.camera.width
    mask = res.mask.copy()
    if "normal" in g:
        mask &= np.linalg.norm(g["normal"], axis=-1) > 0.5
    if scan.mask is not None:
        m = scan.load_mask()
        if f > 1:
            m = area_downsample(m[None, ..., None].astype(np.float32), f)[0, ..., 0] > 0.99
        mask &= m
    out = {"diff": None, "rou": None, "spe": None, "nrm": None, "render": None, "light": None,
           "rou_corr": None, "relight_wide": None}
    if "diffuse" in g:
        out["diff"] = metrics.map_rmse(res.maps["diffuse"], g["diffuse"], mask)
    if "roughness" in g:
        out["rou"] = metrics.map_rmse(res.maps["roughness"][..., 0], g["roughness"][..., 0], mask)
        out["rou_corr"] = metrics.pearson(res.maps["roughness"][..., 0], g["roughness"][..., 0], mask,
                                          "roughness")
    if "specular" in g:
        out["spe"] = metrics.map_rmse(res.maps["specular"], g["specular"], mask)
    if "normal" in g:
        out["nrm"] = metrics.normal_error_deg(res.maps["normal"], g["normal"], mask)
    gl = scan.lights()
    if gl is not None:
        out["light"] = metrics.light_error(res.lights, gl[res.frame_indices])
    fit = _fit_scene(res)
    if scan.test:
        out["render"] = test_render_error(res, scan, mask, f, fit=fit)
    out["relight_wide"] = relight_wide_error(res, g, mask, scan.intensity, fit=fit)
    if honesty:
        out.update(confidence_honesty(res, scan, fit=fit, g=g))
    return out


def confidence_honesty(res, scan, fit=None, g: dict | None = None, detail: bool = False) -> dict:
    """How honest the fit's ``confidence.exr`` B is about α, against the ground truth:

    - ``conf_unobs``: the share of the pixels whose true lobe no light covers
      (:func:`~mi_svbrdf.fit.confidence.own_lobe_coverage` on the true maps under the scan's
      lights) that B calls measured or inferred; lower is more honest;
    - ``conf_gap``: the α RMSE where B is 0 minus the α RMSE where B is 1; positive when B keeps
      the better pixels.

    Each is None where the fit has no confidence, the truth lacks k_d, k_s, α, normals or the
    lights, or a side it compares is empty. ``fit``: :func:`_fit_scene`'s tuple and ``g``:
    :func:`gt_at_fit_resolution`'s maps, when the caller has them. ``detail``: also ``B`` (the
    share of pixels B keeps), ``unobserved`` (the share whose true lobe no light covers) and
    ``alpha_rmse_B1`` / ``alpha_rmse_B0``."""
    out = {"conf_unobs": None, "conf_gap": None}
    if detail:
        out.update(B=None, unobserved=None, alpha_rmse_B1=None, alpha_rmse_B0=None)
    g = gt_at_fit_resolution(res, scan) if g is None else g
    lights = scan.lights()
    if res.confidence is None or lights is None or not _has_truth_maps(g):
        return out
    from ..fit.confidence import own_lobe_coverage
    _, gb, r, _ = fit if fit is not None else _fit_scene(res)
    unobserved = own_lobe_coverage(r, _truth_maps(g, gb), np.asarray(lights)[res.frame_indices]) < 1
    kept = np.asarray(res.confidence)[..., 2][gb.mask] > 0.5
    err2 = (res.maps["roughness"][..., 0][gb.mask] - g["roughness"][..., 0][gb.mask]).astype(np.float64) ** 2
    if unobserved.any():
        out["conf_unobs"] = float(kept[unobserved].mean())
    rmse = lambda sel: float(np.sqrt(err2[sel].mean())) if sel.any() else None  # noqa: E731
    if kept.any() and (~kept).any():
        out["conf_gap"] = rmse(~kept) - rmse(kept)
    if detail:
        out.update(B=float(kept.mean()), unobserved=float(unobserved.mean()), alpha_rmse_B1=rmse(kept),
                   alpha_rmse_B0=rmse(~kept))
    return out


def test_render_error(res, scan, mask, factor, fit=None) -> float:
    """Render RMSE of the fitted model under the scan's test lights (images clipped to [0, 1]);
    ``fit``: :func:`_fit_scene`'s tuple when the caller has it."""
    imgs, lights = scan.load_test()
    if factor > 1:
        imgs = area_downsample(imgs, factor)
    _, _, r, sv = fit if fit is not None else _fit_scene(res)
    est = np.clip(r.render_images(sv, lights, res.intensity, True), 0, 1)
    return metrics.render_rmse(est, np.clip(imgs, 0, 1), mask)
