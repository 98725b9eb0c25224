"""The import seam: every mesh file goes through here before a renderer imports it.

- :mod:`~orgdata.meshes.formats`: the format registry (suffix → pre-flight, importer kind,
  triangle count, up axis);
- :mod:`~orgdata.meshes.discovery`: the objects under the inputs, and the files left out;
- :mod:`~orgdata.meshes.preflight`: checks and sanitised copies (containment, budgets);
- :mod:`~orgdata.meshes.refs` / :mod:`~orgdata.meshes.images`: reference containment and
  texture checks, each in one place;
- :mod:`~orgdata.meshes.convert` (with :mod:`~orgdata.meshes.collada`,
  :mod:`~orgdata.meshes.threemf`, :mod:`~orgdata.meshes.off`): formats Blender cannot read,
  turned into a +Y-up GLB; :mod:`~orgdata.meshes.xmlsafe`: their XML, never expanded;
- :mod:`~orgdata.meshes.archive`: ``.zip`` archives of one mesh, extracted under the checks.

No bpy here (or anywhere below): the Embree renderer and the Blender session both call it.
"""
from .base import AssetError, Limits, PreparedInput, check_triangle_budget
from .discovery import (UP_AXES, UP_AXIS_CHOICES, Asset, Discovery, LeftOut, ObjectMeta, discover,
                        discover_assets, left_out_lines, renderer_problem, resolve_up_axis, planned_up_axis, AUTO_UP_AXIS)
from .formats import FORMATS, SUPPORTED_SUFFIXES, MeshFormat, format_of
from .preflight import file_meters_per_unit, prepare_input, triangle_lower_bound
from .refs import WARNING_KINDS, warning, warning_kind

__all__ = ["AssetError", "Limits", "PreparedInput", "check_triangle_budget", "UP_AXES", "UP_AXIS_CHOICES",
           "renderer_problem", "file_meters_per_unit", "Asset",
           "Discovery", "LeftOut", "ObjectMeta", "discover", "discover_assets", "left_out_lines",
           "resolve_up_axis", "planned_up_axis", "AUTO_UP_AXIS", "FORMATS", "SUPPORTED_SUFFIXES", "MeshFormat", "format_of",
           "prepare_input", "triangle_lower_bound", "WARNING_KINDS", "warning", "warning_kind"]
