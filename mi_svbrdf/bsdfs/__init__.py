"""Mitsuba BSDF plugins."""
from .svbrdf import SVBRDFBSDF

__all__ = ["SVBRDFBSDF"]
