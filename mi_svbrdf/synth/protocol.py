"""The capture protocol of the paper's synthetic experiments (Sect. 4.1 and 4.2).

- Camera: 256², horizontal fov 60°, at distance 2 from the object centre O (the origin), on +z
  looking at O, up +y.
- Lights lie in the plane through the camera C perpendicular to CO, inside the 2×2 square
  centred at C. With ``right``/``up`` the camera's image axes, a light is
  ``C + a·right + b·up`` with grid coordinates ``(a, b)``:

  ======== ======= ==========================================================
  set      lights  ``a`` and ``b`` take
  ======== ======= ==========================================================
  train    25      the 5 grid vertices −1, −0.5, 0, 0.5, 1
  test     16      the 4 cell centres −0.75, −0.25, 0.25, 0.75 (interleaved)
  dense    400     the 20 vertices ``linspace(−1, 1, 20)``
  ======== ======= ==========================================================

  plus the collocated light at C. Lights are ordered row by row from the bottom-left:
  index ``j·n + i`` has ``a = values[i]``, ``b = values[j]``. For the default camera
  ``right = +x`` and ``up = +y``, so light 0 of the training grid is ``(−1, −1, 2)``.
- Materials are applied in the capture camera's image space (the material's pixel (row, col) is
  the image's), like the ``svbrdf`` BSDF does. The base normal is the mesh's smooth normal
  (interpolated vertex normals) at the pixel's hit point, or the geometric normal, and the detail
  normal comes from the material, in the frame C(p).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mi_svbrdf.render.camera import Camera


@dataclass
class ProtocolConfig:
    """Camera and light layout of a synthetic scan."""

    res: int = 256
    """Image width and height in pixels."""
    fov_deg: float = 60.0
    """Horizontal field of view in degrees."""
    distance: float = 2.0
    """Distance from the camera to the object centre (the origin)."""
    square: float = 2.0
    """Side of the square of light positions, centred on the camera."""
    train_grid: int = 5
    """Training lights per side (on the square's grid vertices)."""
    test_grid: int = 4
    """Test lights per side (at the training grid's cell centres)."""
    dense_grid: int = 20
    """Dense lights per side (grid vertices spanning the square)."""
    base_normal: str = "smooth"
    """``"smooth"`` (interpolated vertex normals) or ``"geometric"`` (the G-buffer's)."""
    max_smooth_angle: float = 60.0
    """Where the smooth normal is further than this (degrees) from the geometric one (a
    badly wound mesh), the geometric normal is used instead."""


def capture_camera(config: ProtocolConfig | None = None, center=(0.0, 0.0, 0.0)) -> Camera:
    """The capture camera: on +z at ``config.distance`` from ``center``, looking at it, up +y."""
    config = config or ProtocolConfig()
    c = np.asarray(center, dtype=np.float64)
    return Camera(config.fov_deg, config.res, config.res, tuple(c + [0.0, 0.0, config.distance]),
                  tuple(c), (0.0, 1.0, 0.0))


def light_plane_axes(camera: Camera) -> tuple:
    """``(right, up)``: unit vectors spanning the light plane (the camera's image axes)."""
    left, up, _ = camera.axes()
    return -left, up


def grid_values(n: int, square: float = 2.0, centres: bool = False) -> np.ndarray:
    """Grid coordinates along one side: ``n`` vertices spanning ``[-square/2, square/2]``, or
    with ``centres`` the ``n`` centres of the cells of an ``n + 1`` vertex grid."""
    if n < 1 or (n < 2 and not centres):
        raise ValueError(f"grid_values: need n >= 2 vertices (or >= 1 centres), got {n}")
    h = square / 2.0
    if centres:
        v = np.linspace(-h, h, n + 1)
        return (v[:-1] + v[1:]) / 2.0
    return np.linspace(-h, h, n)


def grid_lights(camera: Camera, values: np.ndarray) -> np.ndarray:
    """Lights ``(n², 3)`` at ``C + a·right + b·up`` for ``a, b`` in ``values`` (row-major, ``b``
    outer, from the bottom-left)."""
    right, up = light_plane_axes(camera)
    b, a = np.meshgrid(values, values, indexing="ij")
    return (np.asarray(camera.origin) + a.reshape(-1, 1) * right + b.reshape(-1, 1) * up)


def lights_train(camera: Camera, config: ProtocolConfig | None = None) -> np.ndarray:
    """The 5×5 training grid on the square's vertices, ``(25, 3)``."""
    config = config or ProtocolConfig()
    return grid_lights(camera, grid_values(config.train_grid, config.square))


def lights_test(camera: Camera, config: ProtocolConfig | None = None) -> np.ndarray:
    """The 4×4 test grid at the training grid's cell centres, ``(16, 3)``."""
    config = config or ProtocolConfig()
    return grid_lights(camera, grid_values(config.test_grid, config.square, centres=True))


def lights_dense(camera: Camera, config: ProtocolConfig | None = None) -> np.ndarray:
    """The 20×20 dense grid spanning the square, ``(400, 3)``."""
    config = config or ProtocolConfig()
    return grid_lights(camera, grid_values(config.dense_grid, config.square))


def collocated_light(camera: Camera) -> np.ndarray:
    """The light at the camera centre, ``(3,)``."""
    return np.asarray(camera.origin, dtype=np.float64)


def sweep_lights(camera: Camera, n_frames: int, config: ProtocolConfig | None = None,
                 passes: int = 6) -> np.ndarray:
    """A continuous flashlight sweep through the square, ``(n_frames, 3)``.

    A boustrophedon raster of ``passes`` horizontal passes from the bottom-left corner, moving
    at constant speed along the path (for the video workflow).
    """
    config = config or ProtocolConfig()
    if n_frames < 2 or passes < 1:
        raise ValueError(f"sweep_lights: need n_frames >= 2 and passes >= 1, got {n_frames}, {passes}")
    h = config.square / 2.0
    rows = np.linspace(-h, h, passes)
    pts = []  # polyline vertices of the raster
    for k, b in enumerate(rows):
        xs = (-h, h) if k % 2 == 0 else (h, -h)
        pts += [(xs[0], b), (xs[1], b)]
    pts = np.asarray(pts)
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    s = np.linspace(0.0, cum[-1], n_frames)
    a = np.interp(s, cum, pts[:, 0])
    b = np.interp(s, cum, pts[:, 1])
    right, up = light_plane_axes(camera)
    return np.asarray(camera.origin) + a[:, None] * right + b[:, None] * up


# ---------------------------------------------------------------------- normals (numpy)
def local_frame_np(nb: np.ndarray) -> tuple:
    """The frame C(p) ``(x, y, z)`` of unit base normals ``(..., 3)`` (numpy twin of
    :func:`mi_svbrdf.model.frame.local_frame`)."""
    from mi_svbrdf.model.frame import FALLBACK_EPS2
    z = np.asarray(nb, dtype=np.float64)
    e = np.zeros_like(z)
    e[..., 0] = 1.0
    tx = e - z[..., :1] * z
    f = np.zeros_like(z)
    f[..., 1] = 1.0
    ty = f - z[..., 1:2] * z
    fallback = np.sum(tx * tx, axis=-1, keepdims=True) < FALLBACK_EPS2
    x = np.where(fallback, ty, tx)
    x = x / np.linalg.norm(x, axis=-1, keepdims=True)
    return x, np.cross(z, x), z


def compose_normal_np(nb: np.ndarray, nd: np.ndarray) -> np.ndarray:
    """n = n_b ∘ n_d in numpy: detail normals ``nd`` (in C(p)) to world space, ``(..., 3)``."""
    x, y, z = local_frame_np(nb)
    nd = np.asarray(nd, dtype=np.float64)
    return nd[..., :1] * x + nd[..., 1:2] * y + nd[..., 2:3] * z


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Angle-weighted vertex normals ``(V, 3)`` float32 (as Mitsuba's
    ``recompute_vertex_normals``), summed in a fixed order so that the result is bit-identical
    from run to run. Vertices on no face get ``(0, 0, 1)``."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    p = v[f]                                                   # (F, 3 corners, 3)
    n = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)
    acc = np.zeros_like(v)
    for c in range(3):
        e1 = p[:, (c + 1) % 3] - p[:, c]
        e2 = p[:, (c + 2) % 3] - p[:, c]
        cos = np.sum(e1 * e2, axis=1) / np.maximum(np.linalg.norm(e1, axis=1) * np.linalg.norm(e2, axis=1), 1e-30)
        angle = np.arccos(np.clip(cos, -1.0, 1.0))
        np.add.at(acc, f[:, c], n * angle[:, None])
    length = np.linalg.norm(acc, axis=1, keepdims=True)
    out = np.where(length > 0, acc / np.where(length > 0, length, 1.0), [0.0, 0.0, 1.0])
    return out.astype(np.float32)


def smooth_normals(vertices: np.ndarray, faces: np.ndarray, gb, max_angle: float = 60.0) -> np.ndarray:
    """Interpolated vertex normals ``(P, 3)`` at the object pixels of the G-buffer ``gb``.

    The mesh (the same arrays the G-buffer's scene was built from) is traced again with vertex
    normals through the same pixel centres. Each normal is oriented like the G-buffer's
    geometric normal; where it deviates by more than ``max_angle`` degrees the geometric normal
    is kept. Needs an active Mitsuba variant.
    """
    import drjit as dr
    import mitsuba as mi
    v = np.asarray(vertices, dtype=np.float32)
    f = np.asarray(faces, dtype=np.uint32)
    mesh = mi.Mesh("smooth", len(v), len(f), has_vertex_normals=True, has_vertex_texcoords=False)
    params = mi.traverse(mesh)
    params["vertex_positions"] = dr.ravel(mi.Point3f(np.ascontiguousarray(v.T)))
    params["faces"] = dr.ravel(mi.Vector3u(np.ascontiguousarray(f.T)))
    # Not mesh.recompute_vertex_normals(): on LLVM it sums face normals with parallel atomic
    # adds, whose order (and so the last bit) changes from run to run.
    params["vertex_normals"] = dr.ravel(mi.Normal3f(np.ascontiguousarray(vertex_normals(v, f).T)))
    params.update()
    scene = mi.load_dict({"type": "scene", "object": mesh})
    cam = gb.camera
    d = cam.pixel_directions().reshape(-1, 3).astype(np.float32)[gb.index]
    o = np.asarray(cam.origin, dtype=np.float32)
    ray = mi.Ray3f(mi.Point3f(*[dr.full(mi.Float, float(x), len(d)) for x in o]),
                   mi.Vector3f(np.ascontiguousarray(d.T)))
    si = scene.ray_intersect(ray)
    ok = np.asarray(si.is_valid(), dtype=bool)
    ns = np.asarray(si.sh_frame.n, dtype=np.float64).T
    ng = gb.normals_np().astype(np.float64)
    ns = np.where(np.sum(ns * ng, axis=1, keepdims=True) < 0, -ns, ns)
    length = np.linalg.norm(ns, axis=1, keepdims=True)
    ns = ns / np.where(length > 0, length, 1.0)
    bad = ~ok | (length[:, 0] < 0.5) | (np.sum(ns * ng, axis=1) < np.cos(np.radians(max_angle)))
    ns[bad] = ng[bad]
    return ns.astype(np.float32)


# ---------------------------------------------------------------------- materials on the image
def image_space_gt(gb, material, base_normal_px: np.ndarray) -> dict:
    """Ground-truth maps of an object: the material's maps on the capture image.

    Args:
        gb: the G-buffer of the capture view (its mask selects the object).
        material: a :class:`~mi_svbrdf.synth.materials.Material` at the image's resolution.
        base_normal_px: ``(P, 3)`` unit base normals at the object pixels.

    Returns:
        ``diffuse``, ``specular`` (H, W, 3), ``roughness`` (H, W), ``detail_normal`` (H, W, 3)
        (the material's maps, over the whole image) and ``base_normal``, ``normal`` (H, W, 3),
        unit on the object and zero off it; all float32.
    """
    H, W = gb.camera.height, gb.camera.width
    if material.diffuse.shape[:2] != (H, W):
        raise ValueError(f"material: maps are {material.diffuse.shape[1]}x{material.diffuse.shape[0]}, "
                         f"the camera is {W}x{H}")
    nb = np.asarray(base_normal_px, dtype=np.float64)
    nd = gb.gather(material.detail_normal, "detail_normal").astype(np.float64)
    n = compose_normal_np(nb, nd)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    return {"diffuse": material.diffuse.astype(np.float32),
            "specular": material.specular.astype(np.float32),
            "roughness": material.roughness.astype(np.float32),
            "detail_normal": material.detail_normal.astype(np.float32),
            "base_normal": gb.scatter(nb.astype(np.float32)),
            "normal": gb.scatter(n.astype(np.float32))}
