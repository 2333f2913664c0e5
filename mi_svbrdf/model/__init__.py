"""The reflectance model: one implementation shared by the BSDF plugin and the deferred renderer."""
from .frame import local_frame, compose_normal
from .ggx import (ALPHA_MIN, ALPHA_MAX, ALBEDO_MAPS, ALBEDO_TOLERANCE, NON_NEGATIVE_MAPS,
                  clamp_alpha, ggx_D, smith_G1_over_cos, fresnel_schlick,
                  brdf_cos, brdf_cos_from_cosines, shade_point_light)

__all__ = ["local_frame", "compose_normal", "ALPHA_MIN", "ALPHA_MAX", "ALBEDO_MAPS", "ALBEDO_TOLERANCE",
           "NON_NEGATIVE_MAPS", "clamp_alpha", "ggx_D",
           "smith_G1_over_cos", "fresnel_schlick", "brdf_cos", "brdf_cos_from_cosines",
           "shade_point_light"]
