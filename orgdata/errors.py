"""The three kinds of trouble a run can meet, kept apart because users act on them differently.

- :class:`InputError`: one object is bad (a broken file, a mesh no valid view can frame). It is
  recorded as that object's ``input`` failure and the run goes on; retrying it changes nothing.
- :class:`SetupError`: the run itself cannot work (no bpy, ``--device gpu`` without a GPU, a spec
  value Blender refuses). It is said once, nothing is recorded against any object, and the
  command exits with status 2.
- Anything else raised while rendering an object is our bug: an ``internal`` failure.

Failure classes in the manifest (:data:`FAILURE_CLASSES`): ``input``, ``timeout`` (the object
ran past ``job.timeout_s``), ``crash`` (its worker process died, twice), ``internal``.
"""
from __future__ import annotations

__all__ = ["InputError", "SetupError", "FAILURE_CLASSES", "RETRY_DEFAULT_CLASSES", "WARNING_KINDS",
           "warning", "warning_kind"]

FAILURE_CLASSES = ("input", "timeout", "crash", "internal")
#: What ``orgdata render --retry-failed`` re-attempts unless ``--class`` names others.
RETRY_DEFAULT_CLASSES = ("timeout", "crash", "internal")


class InputError(Exception):
    """One object's input is bad; ``str(e)`` is a one-line reason."""


class SetupError(RuntimeError):
    """The run cannot start or go on (missing package, device, a spec the renderer refuses).
    ``str(e)`` says what failed and what to change."""


#: Kinds of import warning: the object rendered, but not entirely as its file says. Every warning
#: is one line ``"{kind}: {detail}"`` (made by :func:`warning`), kept on the object's rows.
WARNING_KINDS = {
    "texture-missing": "a texture file is not there: the material shows its base colour",
    "texture-undecodable": "a texture that cannot be decoded (corrupt image, bad data URI): base colour instead",
    "texture-too-large": "a texture above the pixel budget (job.max_texture_px): base colour instead",
    # not a failure: the spec asked for it, the texture renders (qc's texture_failed ignores it)
    "texture-downscaled": "a texture imported downscaled to job.texture_max_side_px, as the spec asks",
    "texture-unmapped": "a texture the file names but gives no texture coordinates for: not rendered",
    "colors-unread": "columns or sets the file may hold colours in that are not rendered (not colours after all)",
    "reference-outside": "a reference outside the asset's folder, not followed",
    "vertex-colors": "vertex colours dropped or clamped (NaN or out of range)",
    "animation-dropped": "a malformed animation removed before import (its meshes render as without it)",
    "script-blocked": "Python in the file (a driver expression) removed, never run: the stored value shows",
}


def warning(kind: str, text: str) -> str:
    """One warning line ``"{kind}: {text}"`` (whitespace folded); ``kind`` is one of
    :data:`WARNING_KINDS`."""
    if kind not in WARNING_KINDS:
        raise ValueError(f"unknown warning kind {kind!r} (known: {', '.join(WARNING_KINDS)})")
    return f"{kind}: {' '.join(str(text).split())}"


def warning_kind(line: str) -> str:
    """The kind of a warning line: its prefix when it is one of :data:`WARNING_KINDS`, else
    ``other``."""
    head = line.split(":", 1)[0].strip()
    return head if head in WARNING_KINDS else "other"
