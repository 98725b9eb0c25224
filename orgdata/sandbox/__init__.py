"""OS containment of render workers: Landlock through ctypes (:mod:`.landlock`) and the policy
of what a worker may read and write (:mod:`.policy`). No bpy; see docs/render.md."""
