"""The shadow-catcher ground plane of the contact-shadow pass (:func:`orgdata.blender.rendering.render_contact_shadow`).

Works inside a :class:`~orgdata.blender.session.BlenderSession` after ``load_object``: a large
plane at ``z = 0`` marked ``is_shadow_catcher``. With a transparent film, Cycles writes the
catcher's shadow density into the alpha channel. ``load_object`` resets the scene, so the
catcher lives until the next object is loaded. (The Cycles ground truths the shadow and compose
benchmarks compare against live beside them, in ``benchmarks/_cycles_truth.py``.)
"""
from __future__ import annotations

__all__ = ["CATCHER_NAME", "add_shadow_catcher"]

CATCHER_NAME = "orgdata_shadow_catcher"


def add_shadow_catcher(half_size: float = 200.0):
    """Add (once per loaded object) the ``z = 0`` shadow-catcher square of side ``2·half_size``."""
    import bpy  # lazy: bpy, worker only

    ob = bpy.data.objects.get(CATCHER_NAME)
    if ob is not None:
        return ob
    s = float(half_size)
    me = bpy.data.meshes.new(CATCHER_NAME)
    me.from_pydata([(-s, -s, 0.0), (s, -s, 0.0), (s, s, 0.0), (-s, s, 0.0)], [], [(0, 1, 2, 3)])
    ob = bpy.data.objects.new(CATCHER_NAME, me)
    bpy.context.scene.collection.objects.link(ob)
    ob.is_shadow_catcher = True
    return ob
