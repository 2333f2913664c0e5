"""Composed shapes and the shipped meshes: determinism, closedness, normalisation, coverage."""
import os
import re

import numpy as np
import pytest
import trimesh

from mi_svbrdf.synth import shapes as S
from mi_svbrdf.synth.protocol import ProtocolConfig, capture_camera

from conftest import SHARED


def test01_same_seed_same_shape():
    a, b, c = S.random_shape(3), S.random_shape(3), S.random_shape(4)
    assert np.array_equal(a.vertices, b.vertices) and np.array_equal(a.faces, b.faces)
    assert a.metadata["primitives"] == b.metadata["primitives"]
    assert a.vertices.shape != c.vertices.shape or not np.allclose(a.vertices, c.vertices)


def test02_primitives_are_closed_and_displaced_smoothly():
    cfg = S.ShapeConfig()
    flat = S.ShapeConfig(displacement=0.0)
    for kind in S.PRIMITIVES:
        m = S.make_primitive(kind, np.random.default_rng(7), cfg)
        assert m.is_watertight and m.is_winding_consistent, kind
        assert m.volume > 0, f"{kind}: faces must wind outwards"
        m0 = S.make_primitive(kind, np.random.default_rng(7), flat)
        d = np.linalg.norm(m.vertices - m0.vertices, axis=1)
        size = np.linalg.norm(np.ptp(m0.vertices, axis=0)) / 2
        # displaced, by at most a few times the amplitude, and smoothly: the displacements of
        # the two ends of an edge differ by well under the peak (white noise: about the peak)
        assert 0.3 * cfg.displacement * size < d.max() < 4 * cfg.displacement * size, kind
        e = m.edges_unique
        assert np.abs(d[e[:, 0]] - d[e[:, 1]]).max() < 0.5 * d.max(), kind
    with pytest.raises(ValueError, match="kind must be one of"):
        S.make_primitive("cone", np.random.default_rng(0), cfg)


def test03_compositions_are_normalised():
    counts, kinds = set(), set()
    for seed in range(12):
        m = S.random_shape(seed)
        prims = m.metadata["primitives"]
        counts.add(len(prims))
        kinds.update(prims)
        assert 1 <= len(prims) <= 5
        assert m.is_watertight, seed
        r = np.linalg.norm(m.vertices, axis=1)
        assert r.max() <= 1.0 + 1e-9, seed
        centre = (m.vertices.min(axis=0) + m.vertices.max(axis=0)) / 2
        assert np.abs(centre).max() < 1e-9, seed
    assert len(counts) >= 3 and kinds == set(S.PRIMITIVES)


def test04_coverage_matches_a_ray_traced_mask():
    from mi_svbrdf.render import load_geometry, trace_gbuffer
    cam = capture_camera(ProtocolConfig(res=64))
    covs = []
    for seed in range(4):
        m = S.random_shape(seed)
        traced = trace_gbuffer(load_geometry(mesh=m), cam).mask
        raster = S.silhouette(m, cam)
        iou = (traced & raster).sum() / (traced | raster).sum()
        assert iou > 0.9, f"seed {seed}: rasterised silhouette IoU {iou:.3f}"
        assert not (traced[0].any() or traced[-1].any() or traced[:, 0].any() or traced[:, -1].any())
        covs.append(traced.mean())
    # the target is 45 % of the frame; the unit-sphere bound keeps elongated shapes smaller
    assert 0.25 < min(covs) and max(covs) < 0.55 and np.mean(covs) > 0.35, covs


def test05_normalize_mesh():
    box = trimesh.creation.box(extents=(4.0, 1.0, 1.0))
    box.apply_translation((5.0, -2.0, 1.0))
    n = S.normalize_mesh(box, coverage=None)
    assert np.linalg.norm(n.vertices, axis=1).max() == pytest.approx(1.0, abs=1e-12)
    small = S.normalize_mesh(trimesh.creation.icosphere(3), coverage=0.2)
    assert S.frame_coverage(small) == pytest.approx(0.2, abs=0.01)
    with pytest.raises(ValueError, match="coverage must be in"):
        S.normalize_mesh(box, coverage=1.5)


def test06_shipped_meshes():
    text = (S.MESH_DIR / "ATTRIBUTION.md").read_text()
    for name in S.MESHES:
        path = S.MESH_DIR / f"{name}.ply"
        assert path.stat().st_size < 200_000, name
        assert f"{name}.ply" in text and S.MESH_SOURCES[name][0] in text
        m = S.load_mesh(name)
        assert 2000 <= len(m.faces) <= 8000, name
        assert np.linalg.norm(m.vertices, axis=1).max() <= 1.0 + 1e-6, name
        assert 0.15 < S.frame_coverage(m) < 0.55, name
    assert "Stanford 3D Scanning Repository" in text
    with pytest.raises(ValueError, match="unknown mesh 'dragon'"):
        S.load_mesh("dragon")


@pytest.mark.skipif(not os.path.isdir(os.path.join(SHARED, "data", "meshes")),
                    reason="needs ../shared/data/meshes (the originals)")
@pytest.mark.slow
def test07_prepare_meshes_reproduces_the_shipped_copies(tmp_path):
    pytest.importorskip("fast_simplification")
    written = S.prepare_meshes(os.path.join(SHARED, "data", "meshes"), tmp_path)
    assert len(written) == len(S.MESHES) + 1
    for name in S.MESHES:
        new, old = S.load_mesh(str(tmp_path / f"{name}.ply")), S.load_mesh(name)
        assert len(new.faces) == len(old.faces), name
        # nearest-vertex distance both ways (brute force; a few thousand vertices)
        d = np.linalg.norm(new.vertices[:, None, :] - old.vertices[None, :, :], axis=-1)
        assert max(d.min(axis=0).max(), d.min(axis=1).max()) < 1e-4, name
    assert re.search(r"bunny\.ply \| Stanford Bunny", (tmp_path / "ATTRIBUTION.md").read_text())
