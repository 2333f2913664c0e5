"""Emitters: the hand-held flashlight as a rig of point lights with optimisable positions."""
from .flashlight import FlashlightRig

__all__ = ["FlashlightRig"]
