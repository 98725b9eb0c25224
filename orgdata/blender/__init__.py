"""The only package that imports ``bpy`` (lazily, inside :class:`BlenderSession`).

``import orgdata.blender`` does not import bpy; see docs/blender.md.
"""
from .session import AssetError, BlenderSession, LoadedObject, RenderOutput, blender_camera_matrix

__all__ = ["AssetError", "BlenderSession", "LoadedObject", "RenderOutput", "blender_camera_matrix"]
