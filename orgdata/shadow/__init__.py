"""Ground-touching shadows and reflections from pixel height + perspective fields.

Pure numpy + Embree (no bpy): :mod:`.slab` builds the object's closed 3D slab from the front and
back pixel-height maps (geometry.md §5), :mod:`.casting` traces shadows and reflections on the
ground plane, :mod:`.scene` assembles inputs and the composite. See docs/shadow.md.
"""
from .casting import Light, hard_shadow, light_direction, reflection, soft_shadow
from .scene import (ShadowInput, ShadowResult, cast, composite, input_from_fields, input_from_row,
                    parse_background, read_fields)
from .slab import Slab, build_slab, depth_sheet

__all__ = ["Light", "hard_shadow", "soft_shadow", "reflection", "light_direction", "Slab",
           "build_slab", "depth_sheet", "ShadowInput", "ShadowResult", "cast", "composite",
           "input_from_row", "input_from_fields", "parse_background", "read_fields"]
