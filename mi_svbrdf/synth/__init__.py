"""Synthetic data: procedural SVBRDF materials (and, from other modules, shapes and scans)."""
from mi_svbrdf.synth.composed import COMPONENTS, generate_composed, generate_training_material
from mi_svbrdf.synth.materials import (FAMILIES, Material, generate_material, height_to_normal,
                                        material_sheet, random_family, write_material_maps)

__all__ = ["COMPONENTS", "FAMILIES", "Material", "generate_composed", "generate_material",
           "generate_training_material", "height_to_normal", "material_sheet", "random_family",
           "write_material_maps"]
