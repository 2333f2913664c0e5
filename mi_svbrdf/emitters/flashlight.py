"""The flashlight rig: N point-light positions (one per frame) and one shared intensity.

Mitsuba's built-in ``point`` emitter marks its position ``NonDifferentiable`` (and ``prb`` gives
no light-position gradients), so during a fit the rig's positions and intensity are plain Dr.Jit
arrays that the deferred renderer (:mod:`mi_svbrdf.render.deferred`) differentiates. For final
renders and scene XML the rig exports standard ``point`` emitters.

Example::

    rig = FlashlightRig(positions=np.array([[0.5, 0.2, 2.0], [-0.5, 0.1, 2.0]]), intensity=8.0)
    opt = mi.ad.Adam(lr=1e-2)
    opt["lights.positions"] = rig.positions          # Dr.Jit arrays, differentiable
    loss = renderer.loss(renderer.shade(maps, opt["lights.positions"], rig.intensity), target)
    dr.backward(loss); opt.step(); rig.positions = opt["lights.positions"]
    scene_dict["light0"] = rig.to_point_emitters()[0]
"""
from __future__ import annotations

import numpy as np


class FlashlightRig:
    """Point lights of one flashlight at N unknown positions, sharing one intensity.

    Args:
        positions: ``(N, 3)`` array-like (world space) or an ``mi.Point3f`` of width N.
        intensity: radiant intensity I (a float or a width-1 ``mi.Float``).
    """

    def __init__(self, positions, intensity: float = 1.0):
        import mitsuba as mi
        from ..render.deferred import as_points
        self.positions = as_points(positions)
        I = intensity if isinstance(intensity, mi.Float) else mi.Float(float(intensity))
        if not float(I[0]) > 0:
            raise ValueError(f"FlashlightRig: intensity must be positive, got {float(I[0])}")
        self.intensity = I

    def __len__(self) -> int:
        import drjit as dr
        return dr.width(self.positions)

    # ------------------------------------------------------------------ parameters
    def parameters(self, prefix: str = "lights") -> dict:
        """The differentiable parameters, ``{prefix.positions, prefix.intensity}``, for an
        optimiser (``mi.ad.Adam``, :class:`mi_svbrdf.fit.optim.Adam`) or ``dr.enable_grad``."""
        return {f"{prefix}.positions": self.positions, f"{prefix}.intensity": self.intensity}

    def update(self, params: dict, prefix: str = "lights"):
        """Take new values from a parameter dict (e.g. an optimiser after a step)."""
        import mitsuba as mi
        if f"{prefix}.positions" in params:
            self.positions = mi.Point3f(params[f"{prefix}.positions"])
        if f"{prefix}.intensity" in params:
            self.intensity = mi.Float(params[f"{prefix}.intensity"])

    def numpy(self) -> np.ndarray:
        """Positions as an ``(N, 3)`` float64 array."""
        return np.asarray(self.positions, dtype=np.float64).T.copy()

    # ------------------------------------------------------------------ export
    def to_point_emitters(self) -> list:
        """Standard Mitsuba ``point`` emitter dicts, one per light (for ``mi.load_dict``)."""
        I = float(self.intensity[0])
        return [{"type": "point", "position": [float(x) for x in p],
                 "intensity": {"type": "uniform", "value": I}} for p in self.numpy()]

    def to_xml(self) -> str:
        """The lights as ``<emitter type="point">`` elements of a Mitsuba scene XML."""
        I = float(self.intensity[0])
        return "\n".join(
            f'<emitter type="point" id="light_{i:03d}">\n'
            f'    <point name="position" x="{p[0]:.6g}" y="{p[1]:.6g}" z="{p[2]:.6g}"/>\n'
            f'    <rgb name="intensity" value="{I:.6g}"/>\n</emitter>' for i, p in enumerate(self.numpy()))
