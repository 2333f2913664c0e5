"""Rendering: the capture camera, geometry, the G-buffer and the deferred multi-light renderer."""
from .camera import FOV_MAX_DEG, Camera
from .geometry import GeometryError, load_geometry, depth_to_mesh_arrays, mesh_arrays
from .gbuffer import GBuffer, trace_gbuffer
from .maps import MAP_NAMES, MapError, SVBRDFMaps
from .deferred import DeferredRenderer, Target, render_images, as_points

__all__ = ["Camera", "FOV_MAX_DEG", "GeometryError", "load_geometry", "depth_to_mesh_arrays", "mesh_arrays",
           "GBuffer", "trace_gbuffer", "MAP_NAMES", "MapError", "SVBRDFMaps", "DeferredRenderer",
           "Target", "render_images", "as_points"]
