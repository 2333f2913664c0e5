"""mi_svbrdf: object appearance scan (SVBRDF + normals) under an uncalibrated flashlight.

A Mitsuba 3 / Dr.Jit implementation of Zhang et al., "Deep Inverse Rendering for Practical Object
Appearance Scan with Uncalibrated Illumination". Pick a variant yourself, then register::

    import mitsuba as mi, mi_svbrdf
    mi.set_variant("llvm_ad_rgb")      # or cuda_ad_rgb
    mi_svbrdf.register()               # adds the "svbrdf" BSDF plugin

The library never calls ``mi.set_variant``.
"""
from __future__ import annotations

from .version import __version__

_registered_variants: set = set()


def register() -> None:
    """Register the plugins (``svbrdf`` BSDF) for the active Mitsuba variant. Idempotent.

    Raises ``RuntimeError`` when no variant is set, or when the variant is not a vectorised AD
    variant (``llvm_ad_*`` / ``cuda_ad_*``).
    """
    import mitsuba as mi
    variant = mi.variant()
    if variant is None:
        raise RuntimeError("mi_svbrdf.register(): call mi.set_variant('llvm_ad_rgb') (or another "
                           "*_ad_rgb variant) first")
    if not (variant.startswith("llvm_ad") or variant.startswith("cuda_ad")):
        raise RuntimeError(f"mi_svbrdf.register(): variant {variant!r} is not a vectorised AD "
                           "variant; use llvm_ad_rgb or cuda_ad_rgb")
    if variant in _registered_variants:
        return
    from .bsdfs.svbrdf import SVBRDFBSDF
    mi.register_bsdf("svbrdf", lambda props: SVBRDFBSDF(props))
    _registered_variants.add(variant)


__all__ = ["register", "__version__"]
