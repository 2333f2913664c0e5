"""The deferred multi-light renderer: the optimisation loop's renderer.

Camera rays are traced once into a :class:`GBuffer`. Shading uses the model of
:mod:`mi_svbrdf.model` — the same functions the ``svbrdf`` BSDF evaluates — in two forms:

* :meth:`DeferredRenderer.shade` shades all ``N`` lights for all ``P`` object pixels in one
  computation of width ``N·P`` (light-major: lane ``i`` is light ``i // P``, pixel ``i % P``).
  It returns the lanes, takes ordinary AD, and serves rendering and validation.
* :meth:`DeferredRenderer.loss_grad`, the optimisation loop's path, returns the loss *and* its
  gradients from kernels of width ``P`` with :data:`LIGHTS_PER_KERNEL` lights unrolled in each.
  Map gradients then add up inside the kernel instead of through a scatter over ``N·P`` lanes,
  the forward values are computed in the same kernel as the backward pass, and the whole step is
  a ``dr.freeze`` recording that is replayed without Python tracing.

Light positions and intensity are ordinary differentiable Dr.Jit arrays here (Mitsuba's
``point`` emitter does not differentiate its position). Shadow visibility comes from shadow rays
against the geometry; it is detached from AD and refreshed by the caller on a schedule.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..imaging import SaturationRule
from ..model import compose_normal, shade_point_light
from .gbuffer import GBuffer
from .maps import SVBRDFMaps
from .frozen import call_frozen

#: Offset of shadow-ray origins along the geometric normal, relative to the scene's extent.
SHADOW_EPS = 1e-4
#: The ε of the log-L1 loss |log(x + ε) − log(y + ε)|.
LOG_EPS = 0.01


def as_points(lights):
    """``(N, 3)`` numpy/list or ``mi.Point3f`` → ``mi.Point3f`` of width N."""
    import mitsuba as mi
    if isinstance(lights, mi.Point3f):
        return lights
    a = np.asarray(lights, dtype=np.float32).reshape(-1, 3)
    if not np.isfinite(a).all():
        raise ValueError("lights: positions contain NaN or inf")
    return mi.Point3f(np.ascontiguousarray(a.T))


#: Parameters :meth:`DeferredRenderer.loss_grad` can differentiate.
GRAD_KEYS = ("diffuse", "specular", "roughness", "detail_normal", "base_normal", "lights", "intensity")
#: The map parameters among :data:`GRAD_KEYS`.
MAP_KEYS = GRAD_KEYS[:5]
#: The two normals, whose gradients :func:`_loss_grad_kernel` reaches through the composed normal.
NORMAL_KEYS = ("detail_normal", "base_normal")
#: Lights per kernel in :meth:`DeferredRenderer.loss_grad`: fewer lights per kernel compile
#: faster at about the same time per iteration (docs/defaults.md).
LIGHTS_PER_KERNEL = 5


@dataclass
class Target:
    """Observed images compacted to the renderer's lanes (light-major, width N·P)."""

    images: object
    """``mi.Color3f`` of width N·P: observed linear values."""
    log_images: object
    """``mi.Color3f`` of width N·P: log(images + 0.01), precomputed for the loss."""
    weight: object
    """``mi.Float`` of width N·P: 1 for the lanes in the loss, 0 for the others (saturated
    lanes with ``saturated="drop"``)."""
    norm: object
    """``mi.Float`` (width 1, opaque): 1 / (3 · number of lanes in the loss)."""
    count: int
    """Number of lights N."""
    shifted_per_light: list = None
    """N ``mi.Color3f`` of width P: images + 0.01 split per light (for :meth:`loss_grad`); a
    censored channel holds −(threshold + 0.01), its sign being the censoring flag."""
    weight_per_light: list = None
    """N ``mi.Float`` of width P: :attr:`weight` split per light."""
    censored: object = None
    """``mi.Color3f`` of width N·P: 1 for censored (saturated) channels, whose observed value
    stands for "at least the threshold", else 0; None when nothing is censored."""
    saturated_fraction: float = 0.0
    """Fraction of object lanes with a channel at or above the threshold."""


class DeferredRenderer:
    """Shade N point lights over the object pixels of a G-buffer in one Dr.Jit computation.

    Args:
        scene: the ``mi.Scene`` the G-buffer was traced in (used for shadow rays).
        gbuffer: the traced :class:`GBuffer`.
    """

    def __init__(self, scene, gbuffer: GBuffer):
        import drjit as dr
        import mitsuba as mi
        self.scene = scene
        self.gb = gbuffer
        self.P = gbuffer.count
        o = gbuffer.camera.origin
        self.camera_origin = mi.Point3f(*[dr.opaque(mi.Float, float(x)) for x in o])
        bbox = scene.bbox()
        self._eps = SHADOW_EPS * (1.0 + float(dr.max(dr.abs(mi.ScalarVector3f(bbox.max)))) +
                                  float(dr.max(dr.abs(mi.ScalarVector3f(bbox.min)))))
        self._lanes = {}
        self._frozen = {}
        self._pad = None
        self._chunk_offsets = {}
        self._zero_index = dr.zeros(mi.UInt32, self.P)
        dr.make_opaque(self._zero_index)

    # ------------------------------------------------------------------ lanes
    def lanes(self, n: int):
        """(pixel index, light index) ``mi.UInt32`` arrays of width n·P (cached per n)."""
        import drjit as dr
        import mitsuba as mi
        if n not in self._lanes:
            idx = dr.arange(mi.UInt32, n * self.P)
            light = idx // self.P
            pix = idx - light * self.P
            dr.eval(pix, light)
            self._lanes[n] = (pix, light)
        return self._lanes[n]

    # ------------------------------------------------------------------ shading
    def shade(self, maps: SVBRDFMaps, lights, intensity, visibility=None):
        """Pixel values of every (light, pixel) lane, an ``mi.Color3f`` of width N·P.

        Args:
            maps: the SVBRDF on the object pixels.
            lights: ``mi.Point3f`` of width N (or (N, 3) array).
            intensity: ``mi.Float`` (width 1) or float: the flashlight's radiant intensity.
            visibility: optional ``mi.Float`` of width N·P from :meth:`visibility`.
        """
        import drjit as dr
        import mitsuba as mi
        lights = as_points(lights)
        n = dr.width(lights)
        pix, li = self.lanes(n)
        n_world = compose_normal(maps.base_normal, maps.detail_normal)
        # Reverse mode turns these gathers into scatter-adds, expanded per thread on LLVM (no
        # atomics); Expand is the fastest of the reduce modes here (docs/defaults.md).
        g = lambda T, a: dr.gather(T, a, pix, mode=dr.ReduceMode.Expand)
        value = shade_point_light(
            g(mi.Point3f, self.gb.positions), self.camera_origin,
            dr.gather(mi.Point3f, lights, li, mode=dr.ReduceMode.Expand), g(mi.Vector3f, n_world),
            g(mi.Color3f, maps.diffuse), g(mi.Color3f, maps.specular),
            g(mi.Float, maps.roughness), intensity)
        if visibility is not None:
            value = value * visibility
        return value

    def visibility(self, lights, per_light: bool = False):
        """Shadow-ray visibility (1 lit, 0 shadowed), detached: one ``mi.Float`` of width N·P
        (every lane), or with ``per_light`` a list of N width-P arrays (for :meth:`loss_grad`)."""
        import drjit as dr
        import mitsuba as mi
        with dr.suspend_grad():
            lights = mi.Point3f(dr.detach(as_points(lights)))
            n = dr.width(lights)
            pix, li = self.lanes(n)
            p = dr.gather(mi.Point3f, self.gb.positions, pix)
            ng = dr.gather(mi.Vector3f, self.gb.normals, pix)
            l = dr.gather(mi.Point3f, lights, li)
            d = l - p
            dist = dr.norm(d)
            d = d / dist
            # offset the origin to the side of the surface the light is on
            side = dr.select(dr.dot(ng, d) >= 0, 1.0, -1.0)
            o = p + ng * (side * self._eps)
            ray = mi.Ray3f(o, d, dist * (1.0 - 1e-4) - self._eps, mi.Float(0.0), mi.Color0f())
            occluded = self.scene.ray_test(ray)
            vis = dr.select(occluded, 0.0, 1.0)
            dr.eval(vis)
        return self.split_lanes(vis, n) if per_light else vis

    # ------------------------------------------------------------------ targets and loss
    def make_target(self, images, saturation: SaturationRule | None = None) -> Target:
        """Compact observed images ``(N, H, W, 3)`` to lanes.

        ``saturation`` is the rule (default: :class:`SaturationRule`'s defaults). A channel at
        or above ``saturation.linear`` is clipped by the camera: its true value is only known to
        be at least the threshold. With ``mode="censor"`` (the default) such a
        channel stays in the loss as a one-sided term, ``max(0, log(t + ε) − log(x + ε))``: the
        prediction ``x`` is penalised only where it falls below the threshold ``t``, so highlight
        peaks keep informing k_s and α. ``"drop"`` removes every lane with a saturated channel
        from the loss.
        """
        import drjit as dr
        import mitsuba as mi
        rule = SaturationRule() if saturation is None else saturation
        if not isinstance(rule, SaturationRule):
            raise TypeError(f"saturation: expected a SaturationRule, got {type(rule).__name__}")
        saturation, saturated = rule.linear, rule.mode
        imgs = np.asarray(images, dtype=np.float32)
        if imgs.ndim != 4 or imgs.shape[1:3] != self.gb.mask.shape or imgs.shape[-1] != 3:
            raise ValueError(f"images: expected (N, {self.gb.mask.shape[0]}, {self.gb.mask.shape[1]}, 3), "
                             f"got {imgs.shape}")
        if not np.isfinite(imgs).all():
            raise ValueError("images: contain NaN or inf")
        n = imgs.shape[0]
        flat = imgs.reshape(n, -1, 3)[:, self.gb.index, :].reshape(-1, 3)
        sat = flat >= saturation                       # (N·P, 3) clipped channels
        sat_lane = sat.any(axis=1)
        if saturated == "drop":
            w = (~sat_lane).astype(np.float32)
            cens = None
        else:
            w = np.ones(len(flat), np.float32)
            cens = sat if sat.any() else None
        count = float(w.sum())
        if count == 0:
            raise ValueError("images: every object pixel is saturated (>= %.2f)" % saturation)
        norm = dr.opaque(mi.Float, 1.0 / (3.0 * count))
        if cens is not None:
            flat = np.where(cens, np.float32(saturation), flat)
        images = mi.Color3f(np.ascontiguousarray(flat.T))
        log_images = dr.log(images + LOG_EPS)
        P = self.P
        shifted = (flat + LOG_EPS).astype(np.float32)
        if cens is not None:
            shifted = np.where(cens, -shifted, shifted)
        shifted_per_light = [mi.Color3f(np.ascontiguousarray(shifted[i * P:(i + 1) * P].T)) for i in range(n)]
        weight_per_light = [mi.Float(w[i * P:(i + 1) * P]) for i in range(n)]
        censored = None if cens is None else mi.Color3f(np.ascontiguousarray(cens.T.astype(np.float32)))
        dr.eval(log_images, shifted_per_light, weight_per_light, censored)
        return Target(images=images, log_images=log_images, weight=mi.Float(w), norm=norm, count=n,
                      shifted_per_light=shifted_per_light, weight_per_light=weight_per_light,
                      censored=censored, saturated_fraction=float(sat_lane.mean()))

    def loss(self, value, target: Target):
        """Masked log-L1: mean |log(x + 0.01) − log(y + 0.01)| over the lanes in the loss (a
        width-1 ``mi.Float``); a censored channel counts only where x falls below its threshold."""
        import drjit as dr
        return dr.sum(self._lane_losses(value, target)) * target.norm

    def pixel_losses(self, value, target: Target) -> np.ndarray:
        """``(P,)`` float64: each object pixel's :meth:`loss` terms summed over the lights (not
        normalised; their sum times ``target.norm`` is the loss)."""
        lanes = np.asarray(self._lane_losses(value, target), np.float64)
        return lanes.reshape(target.count, self.P).sum(0)

    @staticmethod
    def _lane_losses(value, target: Target):
        import drjit as dr
        diff = dr.abs(dr.log(value + LOG_EPS) - target.log_images)
        if target.censored is not None:
            over = (target.censored > 0.5) & (value >= target.images)
            diff = dr.select(over, 0.0, diff)
        return (diff[0] + diff[1] + diff[2]) * target.weight

    def split_lanes(self, lanes, n: int) -> list:
        """A width-``n·P`` lane array (e.g. :meth:`visibility`) → ``n`` evaluated width-P arrays."""
        import drjit as dr
        import mitsuba as mi
        idx = dr.arange(mi.UInt32, self.P)
        out = [dr.gather(type(lanes), lanes, idx + i * self.P) for i in range(n)]
        dr.eval(out)
        return out

    # ------------------------------------------------------------------ fused loss and gradient
    def loss_grad(self, maps: SVBRDFMaps, lights, intensity, target: Target, visibility=None,
                  wrt=MAP_KEYS):
        """The masked log-L1 loss and its gradients, without a Dr.Jit AD graph left behind.

        Kernels of width P evaluate the lights (:data:`LIGHTS_PER_KERNEL` unrolled in each), the
        per-pixel loss and the reverse-mode derivatives of the parameters in ``wrt``; the step is
        recorded once with ``dr.freeze`` per (N, ``wrt``, shadows on/off) and then replayed.

        Args:
            maps: the SVBRDF on the object pixels (values are detached).
            lights: ``mi.Point3f`` of width N.
            intensity: ``mi.Float`` of width 1 (or a float).
            target: from :meth:`make_target`, with N lights.
            visibility: None, or N width-P ``mi.Float`` arrays (:meth:`split_lanes` of
                :meth:`visibility`).
            wrt: names from :data:`GRAD_KEYS` to differentiate.

        Returns:
            ``(loss, grads)``: a width-1 ``mi.Float`` and a dict name → gradient (same types as
            the inputs).
        """
        import drjit as dr
        import mitsuba as mi
        bad = set(wrt) - set(GRAD_KEYS)
        if bad:
            raise ValueError(f"wrt: unknown parameters {sorted(bad)} (expected names from {GRAD_KEYS})")
        wrt = tuple(k for k in GRAD_KEYS if k in wrt)
        lights = as_points(lights)
        n = dr.width(lights)
        if target.count != n or target.shifted_per_light is None:
            raise ValueError(f"target: has {target.count} lights, the lights have {n}")
        if visibility is not None and len(visibility) != n:
            raise ValueError(f"visibility: expected {n} per-light arrays, got {len(visibility)}")
        if not isinstance(intensity, mi.Float):
            intensity = dr.opaque(mi.Float, float(intensity))
        key = (n, wrt, visibility is not None)
        fn = self._frozen.get(key)
        if fn is None:
            fn = self._frozen[key] = dr.freeze(_loss_grad_kernel)
        det = lambda x: type(x)(dr.detach(x))
        params = {k: det(v) for k, v in maps.items()}
        params["lights"] = det(lights)
        params["intensity"] = det(intensity)
        dr.make_opaque(params)
        shifted, weight = list(target.shifted_per_light), list(target.weight_per_light)
        vis = None if visibility is None else list(visibility)
        C = LIGHTS_PER_KERNEL
        chunks = -(-n // C)
        if chunks * C > n:                   # pad with weight-0 lights
            pad = self._padding()
            shifted += [pad["one"]] * (chunks * C - n)
            weight += [pad["zero"]] * (chunks * C - n)
            if vis is not None:
                vis += [pad["zero"]] * (chunks * C - n)
        offsets = self._offsets(chunks)
        loss, grads = call_frozen(fn, wrt, params, vis, self.gb.positions, self.camera_origin, self._zero_index,
                                  offsets, shifted, weight, target.norm)
        return loss, grads

    def _padding(self):
        """Opaque width-P ones (target) and zeros (weight, visibility) for the padded lights."""
        import drjit as dr
        import mitsuba as mi
        if self._pad is None:
            one, zero = dr.full(mi.Color3f, 1.0, self.P), dr.zeros(mi.Float, self.P)
            dr.make_opaque(one, zero)
            self._pad = {"one": one, "zero": zero}
        return self._pad

    def _offsets(self, chunks: int) -> list:
        """Opaque width-1 light offsets of the chunks (opaque so every chunk is the same kernel)."""
        import drjit as dr
        import mitsuba as mi
        if chunks not in self._chunk_offsets:
            self._chunk_offsets[chunks] = [dr.opaque(mi.UInt32, c * LIGHTS_PER_KERNEL) for c in range(chunks)]
        return self._chunk_offsets[chunks]

    # ------------------------------------------------------------------ images
    def to_images(self, value, n: int) -> np.ndarray:
        """Lane values (width n·P) → numpy images ``(n, H, W, 3)``, zero off the object."""
        H, W = self.gb.mask.shape
        a = np.asarray(value, dtype=np.float32).T.reshape(n, self.P, 3)
        out = np.zeros((n, H * W, 3), dtype=np.float32)
        out[:, self.gb.index, :] = a
        return out.reshape(n, H, W, 3)

    def render_images(self, maps: SVBRDFMaps, lights, intensity, shadows: bool = True) -> np.ndarray:
        """Render ``(N, H, W, 3)`` linear, unclipped numpy images (no AD)."""
        import drjit as dr
        lights = as_points(lights)
        with dr.suspend_grad():
            vis = self.visibility(lights) if shadows else None
            val = self.shade(maps, lights, float(intensity), vis)
        return self.to_images(val, dr.width(lights))


def _loss_grad_kernel(wrt, params, visibility, positions, camera, zero_index, chunk_offsets,
                      shifted_target, weight, norm):
    """The body :meth:`DeferredRenderer.loss_grad` freezes. Every array comes in as an argument
    (nothing from closures), so a replay sees the current values.

    The (padded) lights are shaded in chunks of :data:`LIGHTS_PER_KERNEL`, one kernel per chunk.
    Every chunk kernel is the same code (its light offset is an opaque input, the gradients and
    the per-pixel loss it adds to are evaluated arrays), so LLVM compiles one small kernel instead
    of one with all N lights unrolled; padded lights have weight 0.

    Per light and pixel the loss term is evaluated with one logarithm instead of three, by
    ``Σ_c |log(x_c + ε) − log(y_c + ε)| = log Π_c max(a_c, 1/a_c)`` with
    ``a_c = (x_c + ε) / (y_c + ε)``: the same value (to float32 rounding) and the same gradient
    ``sign(x_c − y_c) / (x_c + ε)``, at a third of the cost of the logarithms, which dominated the
    kernel. Each factor is at most (x + ε)/ε, so the product of three cannot overflow for pixel
    values below 10⁵."""
    import drjit as dr
    import mitsuba as mi
    P = dr.width(positions)
    n_lights = dr.width(params["lights"])
    # Lights and intensity enter every pixel's lane through per-pixel copies (AD leaves of width
    # P), so their gradients are per-pixel arrays that add up over the chunks in a fixed order and
    # are reduced once, by ``dr.sum``, at the end. (Differentiating a gather from the width-N
    # array instead reduces them with an expanded scatter-add, whose order of summation depends
    # on thread scheduling: the fit would differ from run to run and with the thread count.)
    want_lights, want_intensity = "lights" in wrt, "intensity" in wrt
    map_keys = tuple(k for k in wrt if k in MAP_KEYS)
    for k in map_keys:
        dr.enable_grad(params[k])
        if k in NORMAL_KEYS:
            continue
        zero = dr.zeros(type(params[k]), dr.width(params[k]))
        dr.make_opaque(zero)
        dr.set_grad(params[k], zero)

    def leaf(T, source, index, grad: bool):
        value = dr.gather(T, dr.detach(source), index)
        dr.make_opaque(value)
        if grad:
            dr.enable_grad(value)
            zero = dr.zeros(T, P)
            dr.make_opaque(zero)
            dr.set_grad(value, zero)
        return value

    intensity = leaf(mi.Float, params["intensity"], zero_index, want_intensity)
    lane_loss = dr.zeros(mi.Float, P)
    dr.make_opaque(lane_loss)
    # The composed normal is evaluated once, and the chunks differentiate with respect to that
    # array; one small kernel then carries its gradient back to n_b and n_d.
    n_graph = compose_normal(params["base_normal"], params["detail_normal"])
    n_world = mi.Vector3f(dr.detach(n_graph))
    dr.make_opaque(n_world)
    normal_grad = any(k in wrt for k in NORMAL_KEYS)
    if normal_grad:
        dr.enable_grad(n_world)
        zero = dr.zeros(mi.Vector3f, P)
        dr.make_opaque(zero)
        dr.set_grad(n_world, zero)
    C = LIGHTS_PER_KERNEL
    light_grads = []                                  # Σ_p ∂L/∂light_i, light by light
    for c, offset in enumerate(chunk_offsets):
        acc = mi.Float(0.0)
        leaves = []
        for j in range(C):
            i = c * C + j
            index = dr.minimum(zero_index + offset + j, n_lights - 1)
            light = leaf(mi.Point3f, params["lights"], index, want_lights and i < n_lights)
            leaves.append(light)
            value = shade_point_light(positions, camera, light, n_world, params["diffuse"],
                                      params["specular"], params["roughness"], intensity)
            if visibility is not None:
                value = value * visibility[i]
            x = dr.detach(value) + LOG_EPS
            # a negative target flags a censored channel: |target| is its threshold + ε
            cens = shifted_target[i] < 0.0
            a = x / dr.abs(shifted_target[i])
            free = cens & (a >= 1.0)                 # above a censored threshold: no penalty
            r = dr.select(free, 1.0, dr.maximum(a, dr.rcp(a)))
            term = dr.log(r[0] * r[1] * r[2])
            if wrt:
                # the exact derivative on a zero-valued AD term, instead of differentiating the
                # product, the maximum and the logarithm
                slope = dr.select(free, 0.0, dr.select(a > 1.0, 1.0, -1.0) * dr.rcp(x))
                term = term + dr.sum(type(value)(value - dr.detach(value)) * slope)
            acc = acc + term * weight[i]
        grads = {}
        pending = []
        if wrt:
            dr.set_grad(acc, norm)
            dr.enqueue(dr.ADMode.Backward, acc)
            dr.traverse(dr.ADMode.Backward)
            grads = {k: dr.grad(params[k]) for k in map_keys if k not in NORMAL_KEYS}
            if want_intensity:
                pending.append(dr.grad(intensity))
            if want_lights:
                pending += [dr.grad(l) for j, l in enumerate(leaves) if c * C + j < n_lights]
        lane_loss = lane_loss + dr.detach(acc)
        dr.eval(lane_loss, grads, pending, dr.grad(n_world) if normal_grad else None)
        if want_lights:
            light_grads += [mi.Point3f(dr.sum(g.x), dr.sum(g.y), dr.sum(g.z)) for g in pending[int(want_intensity):]]
    if normal_grad:
        dr.set_grad(n_graph, dr.grad(n_world))
        dr.enqueue(dr.ADMode.Backward, n_graph)
        dr.traverse(dr.ADMode.Backward)
    grads = {k: dr.grad(params[k]) for k in map_keys}
    if want_lights:
        light_index = dr.arange(mi.UInt32, n_lights)
        g_lights = dr.zeros(mi.Point3f, n_lights)
        for i, g in enumerate(light_grads):
            g_lights = dr.select(light_index == i, g, g_lights)
        grads["lights"] = g_lights
    if want_intensity:
        grads["intensity"] = dr.sum(dr.grad(intensity))
    dr.eval(grads)
    return dr.sum(lane_loss) * norm, grads


def render_images(scene, gbuffer: GBuffer, maps: SVBRDFMaps, lights, intensity: float,
                  shadows: bool = True) -> np.ndarray:
    """Render the object under point lights ``(N, 3)``: numpy ``(N, H, W, 3)``, linear, unclipped."""
    return DeferredRenderer(scene, gbuffer).render_images(maps, lights, intensity, shadows)
