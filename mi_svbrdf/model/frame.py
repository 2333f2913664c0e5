"""The local frame C(p) built from the base normal, and the composition n = n_b ∘ n_d.

Pure Dr.Jit functions over the active Mitsuba variant's types; they work on any width and
propagate AD.
"""
import drjit as dr
import mitsuba as mi

#: Below this squared length of (1,0,0) projected onto the tangent plane, the frame falls back
#: to (0,1,0) as its reference direction (n_b is then parallel to the x axis).
FALLBACK_EPS2 = 1e-8


def local_frame(nb):
    """Return the axes ``(x, y, z)`` of the frame C(p) for unit base normals ``nb``.

    ``z = nb``; ``x = normalize(e - (e·z) z)`` with ``e = (1,0,0)``, or ``e = (0,1,0)`` when
    ``nb`` is parallel to ``(1,0,0)``; ``y = z × x``. Every axis is an ``mi.Vector3f`` of the
    width of ``nb``. ``y`` is orthogonal to ``(1,0,0)`` in both branches.
    """
    z = mi.Vector3f(nb)
    # (1,0,0) - ((1,0,0)·z) z, written component-wise
    tx = mi.Vector3f(1.0 - z.x * z.x, -z.x * z.y, -z.x * z.z)
    # fallback reference (0,1,0) - ((0,1,0)·z) z
    ty = mi.Vector3f(-z.y * z.x, 1.0 - z.y * z.y, -z.y * z.z)
    use_fallback = dr.squared_norm(tx) < FALLBACK_EPS2
    x = dr.normalize(dr.select(use_fallback, ty, tx))
    y = dr.cross(z, x)
    return x, y, z


def compose_normal(nb, nd):
    """n = n_b ∘ n_d: the detail normal ``nd`` (given in C(p)) expressed in world space."""
    x, y, z = local_frame(nb)
    nd = mi.Vector3f(nd)
    return nd.x * x + nd.y * y + nd.z * z
