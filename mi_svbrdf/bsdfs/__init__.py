"""Mitsuba BSDF plugins."""
from .svbrdf import SVBRDFBSDF, svbrdf_from_maps

__all__ = ["SVBRDFBSDF", "svbrdf_from_maps"]
