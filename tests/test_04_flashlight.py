"""The flashlight rig: differentiable parameters, export to standard point emitters and XML."""
import numpy as np
import pytest
import trimesh

import drjit as dr
import mitsuba as mi

from mi_svbrdf.emitters import FlashlightRig
from mi_svbrdf.render import Camera, DeferredRenderer, SVBRDFMaps, load_geometry, trace_gbuffer

#: the rig exported as point emitters, rendered by mi.render, against the deferred renderer
MAX_REL = 0.01


def test01_parameters_are_differentiable_and_update(rng):
    rig = FlashlightRig(rng.uniform(-1, 1, (4, 3)) + [0, 0, 2], intensity=3.0)
    p = rig.parameters()
    assert set(p) == {"lights.positions", "lights.intensity"} and len(rig) == 4
    dr.enable_grad(p["lights.positions"], p["lights.intensity"])
    f = dr.sum(dr.squared_norm(p["lights.positions"])) * p["lights.intensity"]
    dr.backward(f)
    np.testing.assert_allclose(np.asarray(dr.grad(p["lights.positions"])).T, 2 * 3.0 * rig.numpy(), rtol=1e-5)
    rig.update({"lights.positions": mi.Point3f(1, 2, 3), "lights.intensity": mi.Float(5.0)})
    assert rig.numpy().tolist() == [[1, 2, 3]] and float(rig.intensity[0]) == 5.0
    with pytest.raises(ValueError, match="intensity"):
        FlashlightRig([[0, 0, 2]], intensity=-1)


def test02_exported_point_emitters_render_like_the_deferred_renderer(rng):
    cam = Camera(width=64, height=64)
    mesh = trimesh.creation.icosphere(subdivisions=4, radius=0.8)
    scene = load_geometry(mesh=mesh)
    gb = trace_gbuffer(scene, cam)
    maps = SVBRDFMaps.constant(gb, diffuse=(0.6, 0.4, 0.3), specular=(0.05, 0.05, 0.05), roughness=0.5)
    rig = FlashlightRig([[0.6, 0.3, 2.0]], intensity=5.0)
    ours = DeferredRenderer(scene, gb).render_images(maps, rig.positions, rig.intensity[0])[0]
    from mi_svbrdf.render.geometry import mesh_arrays, mitsuba_mesh
    v, f = mesh_arrays(mesh)
    bsdf = {"type": "svbrdf", "diffuse": {"type": "rgb", "value": [0.6, 0.4, 0.3]}, "specular": 0.05,
            "roughness": 0.5}
    d = {"type": "scene", "integrator": {"type": "direct"}, "sensor": cam.to_sensor_dict(spp=256),
         "obj": mitsuba_mesh(v, f, "obj", mi.load_dict(bsdf))}
    for i, e in enumerate(rig.to_point_emitters()):
        d[f"light{i}"] = e
    theirs = mi.render(mi.load_dict(d)).numpy()
    import cv2
    inner = cv2.erode(gb.mask.astype(np.uint8), np.ones((3, 3), np.uint8), borderValue=0).astype(bool)
    rel = np.abs(ours - theirs)[inner].sum() / theirs[inner].sum()
    assert rel <= MAX_REL, f"relative difference {rel:.4f}"
    xml = rig.to_xml()
    s = mi.load_string(f'<scene version="3.0.0">{xml}</scene>')
    assert len(s.emitters()) == 1 and 'type="point"' in xml
