"""The renderer interface: what the Embree and Blender renderers offer and what a worker calls.

A worker (:mod:`orgdata.pipeline.worker`) holds one :class:`Renderer` for the life of its
process: :meth:`~Renderer.check` once before any object, then per object
:meth:`~Renderer.load`, :meth:`~Renderer.render` for each view and :meth:`~Renderer.end_object`,
and :meth:`~Renderer.close` when the process gives it up. Implementations subclass it
(:mod:`orgdata.pipeline.renderers`); tests/test_renderer_protocol.py checks that their methods
keep these signatures.
"""
from __future__ import annotations

import abc
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Callable, ClassVar

import numpy as np

from ..errors import ParameterError

if TYPE_CHECKING:  # pragma: no cover
    from ..geometry.camera import Camera
    from ..geometry.tracer import TraceResult, Tracer
    from ..meshes import Limits
    from ..spec import ExposureSpec, RenderSettings, RenderSpec

__all__ = ["Renderer", "LoadedMesh", "Rendered", "check_device"]


def check_device(renderer: str, device: str | None) -> None:
    """The one refusal of a renderer on a device it cannot use: Embree traces on the CPU only,
    so ``renderer="embree"`` with ``device="gpu"`` is a :class:`~orgdata.errors.ParameterError`."""
    if renderer == "embree" and device == "gpu":
        raise ParameterError("$renderer embree runs on the CPU only: $device gpu does not apply "
                             "(use $device auto or cpu, or $renderer blender)", device)


@dataclass
class LoadedMesh:
    """An imported object: ``triangles`` ``(n, 3, 3)`` float64 world coordinates resting on
    z = 0; ``object_to_world`` ``(4, 4)`` the normalisation applied to the file's coordinates;
    ``warnings`` one-line ``kind: detail`` strings (``texture-missing: ...``; the kinds are
    :data:`orgdata.errors.WARNING_KINDS`)."""

    triangles: np.ndarray
    object_to_world: np.ndarray
    warnings: list[str] = field(default_factory=list)
    untextured: bool = False  # no image texture and no vertex colours
    #: Metres per file unit where the file states it (read once, in pre-flight), else None.
    meters_per_unit: float | None = None


@dataclass
class Rendered:
    """One rendered view: ``rgba`` (H, W, 4) uint8 straight alpha; ``shadow_alpha`` (H, W)
    float32 contact shadow (``[render] contact_shadows``) or None; ``exposure_scale`` the light
    scale the exposure rule applied (1: none); ``light_level`` the renderer's albedo-free
    estimate of the light that reached the object (:func:`orgdata.dataset.quality.light_level`;
    NaN: none)."""

    rgba: np.ndarray
    shadow_alpha: np.ndarray | None = None
    exposure_scale: float = 1.0
    light_level: float = float("nan")


class Renderer(abc.ABC):
    """One renderer in one worker process, reused for many objects."""

    #: ``--renderer`` name (``blender``, ``embree``).
    name: ClassVar[str]
    #: :meth:`render` shades the view's traced first hits: the worker traces before it renders
    #: (otherwise tracing overlaps the render on a side thread and ``trace`` is None).
    needs_trace: ClassVar[bool]
    #: Objects loaded by this process so far (the worker recycles after ``job.worker_max_objects``).
    objects_loaded: int

    @abc.abstractmethod
    def check(self, spec: RenderSpec) -> None:
        """Raise :class:`~orgdata.errors.SetupError` if ``spec`` cannot be rendered here (a value
        the renderer refuses, a device that cannot render, missing environment maps)."""

    @abc.abstractmethod
    def execution(self) -> dict[str, str]:
        """What renders, for every row: ``render_device`` and ``blender_version``."""

    @property
    @abc.abstractmethod
    def device_note(self) -> str:
        """One line for the user: what renders (and why, when ``auto`` fell back to the CPU)."""

    @abc.abstractmethod
    def load(self, path: str, log_path: str | None = None, up_axis: str = "y",
             limits: Limits | None = None) -> LoadedMesh:
        """Check, import and normalise the mesh file ``path`` (``up_axis`` ``y``/``z`` of its
        coordinates). ``log_path``: where the renderer's own output of this object goes.
        ``limits``: the budgets and texture downscaling of pre-flight
        (:meth:`orgdata.meshes.Limits.from_job` of the spec; ``None``: the spec's defaults).
        Raises :class:`~orgdata.errors.InputError` with a one-line reason for bad input (a
        budget exceeded included)."""

    @abc.abstractmethod
    def render(self, camera: Camera, lights: list, world_strength: float, settings: RenderSettings,
               trace: TraceResult | None = None, hdri: tuple | None = None,
               exposure: ExposureSpec | None = None) -> Rendered:
        """One view of the loaded object. ``lights``: LightSample list; ``hdri``: ``(map name,
        rotation_deg, hdri_dir)`` of a ``world = "hdri"`` view or None; ``trace``: the view's
        TraceResult when :attr:`needs_trace`."""

    @abc.abstractmethod
    def share_tracer(self, source: Callable[[], Tracer]) -> None:
        """Offer the loaded object's label tracer (``source()`` returns it once the worker's
        side thread has built it) to a renderer that traces the same triangles itself (the
        Blender renderer's ``exact_rim_alpha`` and traced contact shadow), so it builds no second
        Embree scene."""

    @abc.abstractmethod
    def end_object(self) -> None:
        """The object is done (rendered or failed): its log is no longer written to."""

    @abc.abstractmethod
    def close(self) -> None:
        """Free the renderer's scene and scratch files."""
