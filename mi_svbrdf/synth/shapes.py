"""Shapes for synthetic scans: random compositions of distorted primitives, and shipped meshes.

Composed shapes follow Xu et al. 2018 ("Deep image-based relighting from optimal sparse
samples"): 1 to 5 primitives (ellipsoids, rounded boxes, cylinders, tori), each randomly
stretched, tapered and bent, with a smooth random displacement along its normals, then rotated
and placed so that they overlap. Every primitive is a closed mesh, so the union of their
surfaces is watertight (primitives interpenetrate; the outer surface is what a camera sees).

Every shape is normalised by :func:`normalize_mesh`: centred on the origin, inside the unit
sphere, and scaled so that the capture camera of the protocol (distance 2, fov 60°) sees it fill
about :attr:`ShapeConfig.coverage` of the frame.

The test meshes (Stanford bunny, Spot, ...) ship decimated and normalised in ``scenes/meshes``
(see ``ATTRIBUTION.md`` there); :func:`load_mesh` reads one, :func:`prepare_meshes` rebuilds
them from the originals.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh

from mi_svbrdf.render.camera import Camera

#: Primitive kinds of composed shapes.
PRIMITIVES = ("ellipsoid", "rounded_box", "cylinder", "torus")
#: How often each primitive kind is drawn (tori are rarer: thin rings cover little of the frame).
PRIMITIVE_WEIGHTS = (0.3, 0.3, 0.25, 0.15)
#: Folder of the shipped meshes (repository checkout).
MESH_DIR = Path(__file__).resolve().parents[2] / "scenes" / "meshes"


@dataclass
class ShapeConfig:
    """How composed shapes are drawn."""

    min_primitives: int = 1
    """Fewest primitives in a composition."""
    max_primitives: int = 5
    """Most primitives in a composition."""
    subdivisions: int = 4
    """Icosphere subdivision level of sphere-like primitives (4: 5120 faces each)."""
    torus_sections: tuple = (96, 48)
    """(major, minor) sections of a torus."""
    displacement: float = 0.06
    """Amplitude of the smooth displacement, relative to the primitive's size."""
    waves: int = 10
    """Number of random plane waves summed into the displacement field."""
    frequency: tuple = (0.5, 2.0)
    """Band of spatial frequencies of the displacement (cycles per primitive size)."""
    distortion: float = 0.25
    """Strength of the random taper and bend of each primitive."""
    coverage: float = 0.45
    """Target fraction of the frame covered by the normalised shape."""
    max_radius: float = 1.0
    """Bounding-sphere radius the normalised shape may not exceed."""


@dataclass
class CoverageCamera:
    """The camera used to measure frame coverage (the protocol's capture camera)."""

    distance: float = 2.0
    """Camera distance from the origin along +z."""
    fov_deg: float = 60.0
    """Horizontal field of view."""
    res: int = 128
    """Rasterisation resolution of the coverage estimate."""

    def camera(self) -> Camera:
        return Camera(self.fov_deg, self.res, self.res, (0.0, 0.0, self.distance))


# ---------------------------------------------------------------------- primitives
def _smooth_field(rng, n_waves, freq_band):
    """A smooth random scalar field on R^3, in [-1, 1] roughly: a sum of random plane waves."""
    dirs = rng.normal(size=(n_waves, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    freqs = rng.uniform(*freq_band, size=n_waves)
    amps = 1.0 / freqs                      # lower frequencies dominate (smooth, 1/f)
    amps /= np.sqrt(np.sum(amps ** 2) / 2)  # unit RMS
    phases = rng.uniform(0, 2 * np.pi, size=n_waves)
    k = dirs * (2 * np.pi * freqs)[:, None]

    def f(p):
        return np.sin(p @ k.T + phases) @ amps
    return f


def _superquadric(d, exponent, axial_only=False):
    """Project unit directions ``d`` onto a superquadric ``|x|^e + |y|^e + |z|^e = 1``.

    With ``axial_only`` the cross-section is round: ``(x² + y²)^(e/2) + |z|^e = 1``.
    """
    a = np.abs(d)
    if axial_only:
        r = np.hypot(a[:, 0], a[:, 1]) ** exponent + a[:, 2] ** exponent
    else:
        r = np.sum(a ** exponent, axis=1)
    return d / r[:, None] ** (1.0 / exponent)


def make_primitive(kind: str, rng: np.random.Generator, config: ShapeConfig) -> trimesh.Trimesh:
    """One distorted, displaced primitive of size about 1 around the origin (before placement).

    ``kind`` is one of :data:`PRIMITIVES`.
    """
    if kind == "torus":
        major = 0.6
        minor = rng.uniform(0.15, 0.3)
        m = trimesh.creation.torus(major, minor, major_sections=config.torus_sections[0],
                                   minor_sections=config.torus_sections[1])
        v = m.vertices * np.array([1.0, rng.uniform(0.6, 1.0), 1.0])
    else:
        m = trimesh.creation.icosphere(subdivisions=config.subdivisions)
        d = m.vertices / np.linalg.norm(m.vertices, axis=1, keepdims=True)
        if kind == "ellipsoid":
            v = d
        elif kind == "rounded_box":
            v = _superquadric(d, rng.uniform(4.0, 10.0))
        elif kind == "cylinder":
            v = _superquadric(d, rng.uniform(5.0, 10.0), axial_only=True)
        else:
            raise ValueError(f"make_primitive: kind must be one of {PRIMITIVES}, got {kind!r}")
        v = v * rng.uniform(0.5, 1.0, size=3)
    # distortion: taper along z and a bend of x over z
    taper = 1.0 + config.distortion * rng.uniform(-1, 1) * v[:, 2:3]
    v = v * np.concatenate([taper, taper, np.ones_like(taper)], axis=1)
    v[:, 0] += config.distortion * rng.uniform(-1, 1) * v[:, 2] ** 2
    # smooth displacement along the (smooth) vertex normals
    size = float(np.linalg.norm(np.ptp(v, axis=0))) / 2
    field_ = _smooth_field(rng, config.waves, config.frequency)
    h = config.displacement * size * field_(v / size)
    v = v + vertex_normals(v, m.faces) * h[:, None]
    return trimesh.Trimesh(v, m.faces, process=False)


def vertex_normals(v: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals ``(V, 3)`` of a triangle mesh (numpy only)."""
    fn = np.cross(v[faces[:, 1]] - v[faces[:, 0]], v[faces[:, 2]] - v[faces[:, 0]])
    n = np.zeros_like(v)
    for k in range(3):
        np.add.at(n, faces[:, k], fn)
    length = np.linalg.norm(n, axis=1, keepdims=True)
    return n / np.where(length > 0, length, 1.0)


def random_rotation(rng) -> np.ndarray:
    """A uniformly random 3x3 rotation matrix."""
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def random_shape(seed: int, config: ShapeConfig | None = None) -> trimesh.Trimesh:
    """A composed shape, normalised (:func:`normalize_mesh`); the same seed gives the same mesh.

    Returns a ``trimesh.Trimesh`` whose ``metadata["primitives"]`` lists the primitive kinds.
    """
    config = config or ShapeConfig()
    if not 1 <= config.min_primitives <= config.max_primitives:
        raise ValueError(f"ShapeConfig: need 1 <= min_primitives <= max_primitives, got "
                         f"{config.min_primitives}, {config.max_primitives}")
    rng = np.random.default_rng(seed)
    n = int(rng.integers(config.min_primitives, config.max_primitives + 1))
    kinds = [PRIMITIVES[i] for i in rng.choice(len(PRIMITIVES), size=n, p=PRIMITIVE_WEIGHTS)]
    parts, centres = [], []
    for i, kind in enumerate(kinds):
        prim = make_primitive(kind, rng, config)
        scale = 1.0 if i == 0 else rng.uniform(0.5, 0.85)
        centre = np.zeros(3)
        if i:  # attach near a random earlier primitive, so that the parts overlap
            offset = rng.normal(size=3)
            centre = centres[rng.integers(0, i)] + offset * (rng.uniform(0.25, 0.5) / np.linalg.norm(offset))
        v = (prim.vertices * scale) @ random_rotation(rng).T + centre
        parts.append(trimesh.Trimesh(v, prim.faces, process=False))
        centres.append(centre)
    mesh = trimesh.util.concatenate(parts)
    mesh = normalize_mesh(mesh, coverage=config.coverage, max_radius=config.max_radius)
    mesh.metadata["primitives"] = kinds
    mesh.metadata["seed"] = int(seed)
    return mesh


# ---------------------------------------------------------------------- normalisation
def silhouette(mesh: trimesh.Trimesh, camera: Camera) -> np.ndarray:
    """The mesh's silhouette in ``camera`` as a bool ``(H, W)`` array (triangle rasterisation)."""
    import cv2
    uv = camera.project_np(mesh.vertices)
    xy = np.round(uv * np.array([camera.width, camera.height]) * 16.0 - 8.0).astype(np.int32)
    img = np.zeros((camera.height, camera.width), np.uint8)
    for tri in xy[mesh.faces]:
        cv2.fillConvexPoly(img, tri, 1, lineType=cv2.LINE_8, shift=4)
    return img > 0


def frame_coverage(mesh: trimesh.Trimesh, camera: Camera | None = None) -> float:
    """Fraction of the frame of ``camera`` (default: the protocol's at 128²) covered by ``mesh``."""
    return float(silhouette(mesh, camera or CoverageCamera().camera()).mean())


def normalize_mesh(mesh: trimesh.Trimesh, coverage: float | None = 0.45, max_radius: float = 1.0,
                   camera: Camera | None = None) -> trimesh.Trimesh:
    """Centre ``mesh`` on the origin (bounding-box centre) and scale it.

    The scale makes the mesh cover ``coverage`` of the frame of ``camera`` (default: distance 2,
    fov 60°), but never lets its bounding sphere exceed ``max_radius``. With ``coverage=None``
    the bounding sphere radius is ``max_radius``. Returns a new mesh.
    """
    v = np.asarray(mesh.vertices, dtype=np.float64)
    if len(v) == 0:
        raise ValueError("normalize_mesh: the mesh has no vertices")
    v = v - (v.min(axis=0) + v.max(axis=0)) / 2
    r = float(np.linalg.norm(v, axis=1).max())
    if r == 0:
        raise ValueError("normalize_mesh: the mesh is a single point")
    out = trimesh.Trimesh(v * (max_radius / r), mesh.faces, process=False)
    if coverage is not None:
        if not 0 < coverage < 1:
            raise ValueError(f"normalize_mesh: coverage must be in (0, 1), got {coverage}")
        camera = camera or CoverageCamera().camera()
        s = 1.0
        for _ in range(4):  # perspective makes coverage slightly super-quadratic in the scale
            c = frame_coverage(out, camera)
            if c <= 0:
                raise ValueError("normalize_mesh: the mesh is not visible from the camera")
            step = math.sqrt(coverage / c)
            s_new = min(s * step, 1.0)
            if abs(s_new - s) < 1e-3 * s:
                break
            out = trimesh.Trimesh(out.vertices * (s_new / s), out.faces, process=False)
            s = s_new
    return out


# ---------------------------------------------------------------------- shipped meshes
#: Shipped meshes: name -> (original file, rotation applied before normalising, as
#: (axis, degrees) pairs in order), chosen so that the camera at +z sees a familiar view.
MESH_SOURCES = {
    "bunny": ("stanford-bunny.obj", [("y", 20.0)]),
    "spot": ("spot.obj", [("y", 60.0)]),
    "cow": ("cow.obj", [("y", -25.0)]),
    "teapot": ("teapot.obj", [("x", 15.0), ("y", -20.0)]),
    "cheburashka": ("cheburashka.obj", [("y", 0.0)]),
    "fandisk": ("fandisk.obj", [("x", 30.0), ("y", -30.0)]),
}
#: Names of the shipped meshes (``alligator`` of the originals is flat and left out).
MESHES = tuple(MESH_SOURCES)


def load_mesh(name: str, mesh_dir=None) -> trimesh.Trimesh:
    """A shipped, normalised mesh by name (one of :data:`MESHES`) or a path to a mesh file."""
    p = Path(name)
    if p.suffix == "":
        if name not in MESH_SOURCES:
            raise ValueError(f"load_mesh: unknown mesh {name!r} (have: {', '.join(MESHES)})")
        p = Path(mesh_dir or MESH_DIR) / f"{name}.ply"
    if not p.is_file():
        raise FileNotFoundError(f"{p}: mesh file not found")
    m = trimesh.load(str(p), force="mesh", process=False)
    if len(m.faces) == 0:
        raise ValueError(f"{p}: mesh has no faces")
    return m


def _axis_rotation(axis: str, deg: float) -> np.ndarray:
    i = "xyz".index(axis)
    return trimesh.transformations.rotation_matrix(math.radians(deg), np.eye(3)[i])[:3, :3]


def prepare_meshes(src_dir, dst_dir=None, target_faces: int = 5000, coverage: float = 0.45) -> list:
    """Rebuild the shipped meshes from the originals in ``src_dir`` (``../shared/data/meshes``).

    Each is welded, decimated to about ``target_faces`` faces (quadric decimation, needs the
    ``fast-simplification`` package), rotated as in :data:`MESH_SOURCES`, normalised like the
    composed shapes and written as binary PLY; ``ATTRIBUTION.md`` is written from the
    originals' ``SOURCES.md``. Returns the written paths.
    """
    try:
        import fast_simplification
    except ImportError:
        raise RuntimeError("prepare_meshes needs the 'fast-simplification' package "
                           "(pip install fast-simplification)") from None
    src_dir, dst_dir = Path(src_dir), Path(dst_dir or MESH_DIR)
    dst_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for name, (fname, rots) in MESH_SOURCES.items():
        src = src_dir / fname
        if not src.is_file():
            raise FileNotFoundError(f"{src}: original mesh not found")
        m = trimesh.load(str(src), force="mesh", process=False)
        m = trimesh.Trimesh(m.vertices, m.faces, process=True)  # weld UV-seam duplicates
        m.remove_unreferenced_vertices()
        if len(m.faces) > target_faces:
            v, f = fast_simplification.simplify(np.asarray(m.vertices, np.float32),
                                                np.asarray(m.faces, np.int32),
                                                target_reduction=1.0 - target_faces / len(m.faces))
            m = trimesh.Trimesh(v, f, process=True)
        v = m.vertices - (m.vertices.min(axis=0) + m.vertices.max(axis=0)) / 2
        for axis, deg in rots:
            v = v @ _axis_rotation(axis, deg).T
        m = normalize_mesh(trimesh.Trimesh(v, m.faces, process=False), coverage=coverage)
        out = dst_dir / f"{name}.ply"
        out.write_bytes(trimesh.exchange.ply.export_ply(m, encoding="binary"))
        written.append(out)
    written.append(_write_attribution(src_dir / "SOURCES.md", dst_dir / "ATTRIBUTION.md", target_faces))
    return written


def _write_attribution(sources: Path, out: Path, target_faces: int) -> Path:
    if not sources.is_file():
        raise FileNotFoundError(f"{sources}: attribution table of the original meshes not found")
    rows = {}
    for line in sources.read_text().splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) == 3 and cells[0].endswith(".obj"):
            rows[cells[0]] = cells[1:]
    lines = ["# Shipped meshes: attribution", "",
             "Decimated (quadric, about %d faces) and normalised (centred, rotated, scaled to the "
             "protocol's camera) copies of common graphics test models, as collected in the "
             "public repository alecjacobson/common-3d-test-models (file `data/NAME`). "
             "Rebuilt by `mi_svbrdf.synth.shapes.prepare_meshes` (`python -m "
             "mi_svbrdf.synth.shapes ../shared/data/meshes`, needs `fast-simplification`)." % target_faces, "",
             "| file | model | original source | original file |", "| --- | --- | --- | --- |"]
    for name, (fname, _) in MESH_SOURCES.items():
        model, origin = rows.get(fname, ("?", "?"))
        lines.append(f"| {name}.ply | {model} | {origin} | {fname} |")
    out.write_text("\n".join(lines) + "\n")
    return out


if __name__ == "__main__":  # rebuild scenes/meshes from the originals
    import sys
    if len(sys.argv) != 2:
        raise SystemExit("usage: python -m mi_svbrdf.synth.shapes ORIGINALS_DIR  (../shared/data/meshes)")
    for path in prepare_meshes(sys.argv[1]):
        print(path)
