"""The three kinds of trouble a run can meet, kept apart because users act on them differently.

- :class:`InputError`: one object is bad (a broken file, a mesh no valid view can frame). It is
  recorded as that object's ``input`` failure and the run goes on; retrying it changes nothing.
- :class:`SetupError`: the run itself cannot work (no bpy, ``--device gpu`` without a GPU, a spec
  value Blender refuses). It is said once, nothing is recorded against any object, and the
  command exits with status 2.
- Anything else raised while rendering an object is our bug: an ``internal`` failure.

Messages name the parameters of the call that went wrong, never a command-line option: a
message written with ``$name`` (``"$vfov_deg must be in (0, 180) degrees, got 200"``, on any
:class:`NamesParameters` error) reads ``vfov_deg must be ...`` to a Python caller (``str(e)``) and
``--vfov must be ...`` to a user of ``orgdata`` (the CLI's one table of option names,
:func:`orgdata.cli._common.say`). :class:`ParameterError` is the error of one bad argument.

Failure classes in the manifest (:data:`FAILURE_CLASSES`): ``input``, ``timeout`` (the object
ran past ``job.timeout_s``), ``crash`` (its worker process died, twice), ``internal``.
"""
from __future__ import annotations

import re
from typing import Callable

__all__ = ["in_words", "NamesParameters", "ParameterError", "BackendUnavailable", "InputError", "SetupError", "FAILURE_CLASSES", "RETRY_DEFAULT_CLASSES", "WARNING_KINDS",
           "warning", "warning_kind"]

FAILURE_CLASSES = ("input", "timeout", "crash", "internal")
#: What ``orgdata render --retry-failed`` re-attempts unless ``--class`` names others.
RETRY_DEFAULT_CLASSES = ("timeout", "crash", "internal")


#: ``$name`` at the start of a word (a ``$`` inside a path, ``/data/$x``, is left as it is)
_PARAMETER = re.compile(r"(?<![\w/\\.$~-])\$([a-z_][a-z0-9_]*)")


def in_words(text: str, name_of: Callable[[str], str] | None = None) -> str:
    """Library text that names parameters as ``$name`` (a message returned or handed to a
    callback, not raised), with each name as ``name_of(name)``: the Python name by default, an
    option in the CLI's words (:func:`orgdata.cli._common.say_text`)."""
    return _PARAMETER.sub(lambda m: (name_of or (lambda n: n))(m.group(1)), text)


class NamesParameters:
    """Mixin of an error whose message (``args[0]``) names parameters as ``$name``: ``str(e)``
    shows each as the Python name, :meth:`say` as whatever ``name_of`` makes of it (the CLI: its
    option). Pickles like any exception (the message keeps its ``$names``)."""

    @property
    def parameters(self) -> tuple[str, ...]:
        """The parameters the message names, in order of first mention."""
        return tuple(dict.fromkeys(_PARAMETER.findall(self._text())))

    def _text(self) -> str:
        return str(self.args[0]) if self.args else ""

    @property
    def template(self) -> str:
        """The message with its ``$names`` kept: what a worker sends back, so that the error raised
        again from it in the parent still names its parameters to the CLI."""
        return self._text()

    def say(self, name_of: Callable[[str], str]) -> str:
        """The message with every ``$name`` replaced by ``name_of(name)``."""
        return in_words(self._text(), name_of)

    def __str__(self) -> str:
        return self.say(lambda name: name)


class ParameterError(NamesParameters, ValueError):
    """An argument the function refuses: out of range, or a combination that does not go
    together. The message names the parameters (``$name``), the value and what is allowed;
    ``value`` (None when several parameters are at fault) is the refused value."""

    def __init__(self, message: str, value=None):
        super().__init__(message)
        self.value = value

    def __reduce__(self):
        return type(self), (self._text(), self.value)


class BackendUnavailable(ParameterError):
    """The requested engine (``$backend``: Dask, Ray) is not installed or its cluster cannot be
    reached. Here, not in :mod:`orgdata.pipeline.backends`, so that catching it costs a local run
    no engine imports."""


class InputError(Exception):
    """One object's input is bad; ``str(e)`` is a one-line reason."""


class SetupError(NamesParameters, RuntimeError):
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
    "gltf-repaired": "a glTF member of the wrong JSON type (a name, a material factor, an extension) removed: its default applies",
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
