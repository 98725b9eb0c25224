"""One long-lived in-process Blender (bpy) per worker: the session's lifecycle and device.

``bpy`` is imported lazily (in :class:`BlenderSession`), so ``import orgdata.blender`` is cheap
and works without the render extra. What a session does to an object lives beside it:
:mod:`orgdata.blender.importing` (import, checks, normalisation) and
:mod:`orgdata.blender.rendering` (render setup and one view). See docs/blender.md.
"""
from __future__ import annotations

import contextlib
import os
import shutil
import sys
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING, Callable

import numpy as np
import dataclasses

from ..errors import SetupError
from ..geometry.camera import image_bbox_px
from ..geometry.tracer import Tracer
from ..tempdirs import process_tmpdir
from . import rendering
from ._bpy import capture_fds as _capture_fds
from ._bpy import import_bpy as _import_bpy
from .importing import AssetError, LoadedObject, import_object, prepare_input
from .rendering import RenderEnv, RenderOutput, blender_camera_matrix
from ..geometry.camera import Camera
from .world import check_hdris
from ..sandbox.policy import active, refused
from .reads import log_paths, scene_file_paths

if TYPE_CHECKING:  # pragma: no cover
    from ..geometry.camera import Camera
    from ..meshes import Limits
    from ..spec import ExposureSpec, LightSpec, RenderSettings

__all__ = ["AssetError", "LoadedObject", "RenderOutput", "BlenderSession", "blender_camera_matrix"]

#: Scratch folders of Blender sessions: ``$TMPDIR/orgdata_blender_<host>_<pid>_*``.
TMP_PREFIX = "orgdata_blender_"
#: Cycles GPU backends in order of preference (``auto`` takes the first that has a device).
GPU_BACKENDS = ("OPTIX", "CUDA", "HIP", "ONEAPI", "METAL")


class BlenderSession:
    """A Blender scene reused for many objects and views in one process.

    ``device``: ``"cpu"``, ``"gpu"`` (:class:`SetupError` if Cycles finds no GPU) or ``"auto"``
    (the best of :data:`GPU_BACKENDS` with a device, else the CPU). A missing bpy is a
    :class:`SetupError` too.
    ``log_path``: where Blender's C-level output goes during import and render (None: untouched).
    """

    def __init__(self, device: str = "cpu", log_path: str | None = None):
        if device not in ("cpu", "gpu", "auto"):
            raise ValueError(f"device must be cpu, gpu or auto, got {device!r}")
        self.log_path = log_path
        self.objects_loaded = 0
        self._tmp = process_tmpdir(TMP_PREFIX)
        # Blender makes its own session folder (blender_XXXXXX) under $TMPDIR and leaves it
        # behind when the process is killed: put it inside this session's scratch folder, which
        # the next worker or run removes once this process is gone.
        self._saved_tmpdir = os.environ.get("TMPDIR")
        os.environ["TMPDIR"] = str(self._tmp)
        self._loaded: LoadedObject | None = None
        self._job_tmp: Path | None = None
        self._views_of_object = 0
        #: Embree scene of the loaded object's triangles for ``exact_rim_alpha`` and the traced
        #: contact shadow: the one :meth:`share_tracer` offers, or built at the object's first
        #: view that needs it.
        self._tracer: Tracer | None = None
        self._tracer_source: Callable[[], Tracer] | None = None
        #: Keep Cycles' synced scene between views of one object (benchmarks switch it off).
        self.use_persistent_data = True
        try:
            with _capture_fds(log_path):
                bpy = _import_bpy()  # heavy: 0.5–2 s
                self._reset_scene()
        except ImportError as e:
            self.close()
            here = f"{sys.version_info[0]}.{sys.version_info[1]}"
            where = ("pip install 'orgdata[render]'" if here == "3.11" else
                     f"bpy 5.0.1 exists for Python 3.11 only and this is Python {here}: render in "
                     "a Python 3.11 environment with pip install 'orgdata[render]'")
            raise SetupError(f"cannot import bpy ({e}): {where}; or use $renderer embree "
                             "for label-only datasets") from None
        self.blender_version = bpy.app.version_string
        self.gpu_backend: str | None = None  # "OPTIX" | "CUDA" | "HIP" | "ONEAPI" | "METAL"
        self.gpu_devices: list[str] = []
        self.probed: tuple[str, ...] = ()
        self._probe_log = ""
        if device != "cpu":
            self.gpu_backend, self.gpu_devices = self._probe_gpu()
            if device == "gpu" and self.gpu_backend is None:
                said = self._probe_log.strip().splitlines()[-3:] if self._probe_log else []
                self.close()
                raise SetupError("$device gpu, but Cycles finds no GPU (probed "
                                 f"{', '.join(self.probed) or 'no GPU backends'})"
                                 + (f"; Cycles said: {' | '.join(' '.join(x.split()) for x in said)}" if said else "")
                                 + ". Check the driver (nvidia-smi) and that this node has a GPU, or "
                                 "render with $device cpu / auto")

    # ---------------------------------------------------------------------------------------
    @property
    def device(self) -> str:
        return "gpu" if self.gpu_backend else "cpu"

    @property
    def render_device(self) -> str:
        """What renders: ``cpu`` or ``backend:first device`` (``optix:NVIDIA H100``)."""
        if not self.gpu_backend:
            return "cpu"
        more = f" (+{len(self.gpu_devices) - 1})" if len(self.gpu_devices) > 1 else ""
        return f"{self.gpu_backend.lower()}:{self.gpu_devices[0]}{more}"

    def _env(self) -> RenderEnv:
        return RenderEnv(self._tmp, self.log_path, self.gpu_backend, self.use_persistent_data)

    def _probe_gpu(self) -> tuple[str | None, list[str]]:
        """The best GPU backend Cycles can use here and its devices, probing
        :data:`GPU_BACKENDS` in order (those this Blender build knows)."""
        import bpy  # lazy: bpy, worker only
        prefs = bpy.context.preferences.addons["cycles"].preferences
        probed = []
        # Cycles prints why a backend failed (a missing driver library ...): keep it for the
        # error message instead of the terminal.
        probe_log = self.log_path or str(self._tmp / "gpu_probe.log")
        with _capture_fds(probe_log):
            for backend in GPU_BACKENDS:
                try:
                    prefs.compute_device_type = backend
                except TypeError:  # not in this build (e.g. METAL on Linux)
                    continue
                probed.append(backend)
                try:
                    prefs.refresh_devices()
                    devs = [d.name for d in prefs.get_devices_for_type(backend) if d.type != "CPU"]
                except Exception:
                    continue
                if devs:
                    self.probed = tuple(probed)
                    return backend, devs
            prefs.compute_device_type = "NONE"
        self.probed = tuple(probed)
        if not self.log_path:
            with contextlib.suppress(OSError):
                self._probe_log = Path(probe_log).read_text(errors="replace")
        return None, []

    def check(self, settings: RenderSettings, width: int = 8, height: int = 8,
              exposure: ExposureSpec | None = None) -> None:
        """Build a scene from ``settings`` (a spec's RenderSettings) and render one tiny frame:
        a value Blender refuses or a device that cannot render is a :class:`SetupError` now,
        before any object is attempted. ``exposure`` (mode ``median``): the linear EXR the rule
        measures is written and read back too."""
        import bpy  # lazy: bpy, worker only

        # The check's own log, in this session's scratch folder: never an object's log (which may
        # belong to another, finished or deleted, dataset of this long-lived worker).
        check_log = self._tmp / "check.log"
        check_log.unlink(missing_ok=True)
        try:
            with _capture_fds(str(check_log)):
                self._reset_scene()
                scene = bpy.context.scene
                probe = dataclasses.replace(settings, samples=1, denoise=False)
                env = self._env()
                rendering.setup_render(scene, Camera.from_angles(width, height, 50.0, 0.0, 0.0, 0.0), probe,
                                       False, env)
                rendering.setup_camera(scene, Camera.from_angles(width, height, 50.0, 0.0, 0.0, 0.0,
                                                                 position=(0.0, -3.0, 1.0)))
                rendering.setup_lights(scene, [], 1.0)
                bpy.ops.render.render(write_still=False)
                expose = exposure is not None and exposure.mode == "median"
                if settings.engine == "CYCLES" or expose:  # the light passes and the exposure rule read this EXR
                    passes = rendering.save_passes(scene, bpy.data.images["Render Result"], self._tmp / "check.exr")
                    if expose:
                        rendering.exposure_gain(passes["Combined"], exposure)
                if settings.denoise:  # OIDN is a separate library: check it loads too
                    scene.cycles.use_denoising = True
                    bpy.ops.render.render(write_still=False)
                if settings.engine == "CYCLES" and settings.contact_shadows and settings.shadow_method == "cycles":
                    rendering.render_contact_shadow(scene, probe, np.zeros((height, width, 4), np.uint8), env)
        except Exception as e:
            msg = " ".join(str(e).split())[:400]
            said = ""
            with contextlib.suppress(OSError):
                tail = [" ".join(x.split()) for x in check_log.read_text(errors="replace").splitlines()
                        if x.strip()][-3:]
                said = f"; Blender said: {' | '.join(tail)}" if tail else ""
            raise SetupError(f"Blender refused the render settings or the device "
                             f"({self.render_device}): {type(e).__name__}: {msg}{said}") from None
        finally:
            with contextlib.suppress(Exception):
                self._reset_scene()

    def check_world(self, light_spec: LightSpec) -> None:
        """With ``world = "hdri"``: every map of ``light_spec`` exists and Blender reads it
        (:class:`SetupError` naming the file otherwise)."""
        if light_spec.world != "hdri":
            return
        try:
            with _capture_fds(str(self._tmp / "check.log")):
                check_hdris(light_spec)
        finally:
            with contextlib.suppress(Exception):
                self._reset_scene()

    def _reset_scene(self) -> None:
        """Empty factory scene; frees every mesh/material/image of the previous object."""
        import bpy  # lazy: bpy, worker only
        bpy.ops.wm.read_factory_settings(use_empty=True)
        bpy.data.orphans_purge(do_local_ids=True, do_linked_ids=True, do_recursive=True)
        self._loaded = None
        self._views_of_object = 0
        self._tracer = None
        self._tracer_source = None

    # ---------------------------------------------------------------------------------------
    def load_object(self, path, up_axis: str = "y", limits: Limits | None = None) -> LoadedObject:
        """Reset the scene, import ``path``, check it and normalise it onto the ground
        (:func:`orgdata.blender.importing.import_object`).

        ``up_axis`` (``y``/``z``): the up axis of an OBJ/PLY/STL file's coordinates (glTF is
        always Y-up, a USD stage says its own, a .blend is Z-up). ``limits`` (:class:`~orgdata.meshes.Limits`; None: the spec's defaults, no
        triangle budget): a mesh with more than ``max_triangles`` fails (checked from the file
        before import where the format says, and after import); ``max_texture_px``: the pixel
        budget of one texture (checked from its header before import); ``texture_max_side_px``:
        larger textures are imported downscaled. Raises :class:`AssetError` (one-line reason)
        for bad input."""
        path = Path(path)
        # The import copy stays until the next load: Blender reads image files lazily.
        if self._job_tmp is not None:
            shutil.rmtree(self._job_tmp, ignore_errors=True)
        job_tmp = self._job_tmp = Path(tempfile.mkdtemp(dir=self._tmp))
        try:
            with _capture_fds(self.log_path):
                self._reset_scene()
                prep = prepare_input(path, job_tmp, limits, up_axis=up_axis)
                loaded = import_object(path, prep, up_axis, limits and limits.max_triangles)
            loaded.warnings.extend(self._refused_reads())
        except AssetError as e:
            e.path = e.path or str(path)
            raise
        finally:
            self.objects_loaded += 1
        self._loaded = loaded
        return loaded

    def _refused_reads(self) -> list[str]:
        """``reference-outside`` warnings for the files the scene names (or Blender's log says
        it could not open) that this worker's sandbox does not let it read: Blender reports a
        refused open as a missing image, an empty node output or not at all."""
        if active() is None:
            return []

        named = scene_file_paths()
        if self.log_path:
            with contextlib.suppress(OSError):
                named += log_paths(Path(self.log_path).read_text(errors="replace"))
        return refused(named)

    def render_view(self, camera: Camera, lights, world_strength: float, settings: RenderSettings,
                    want_depth: bool = False, hdri=None, exposure: ExposureSpec | None = None) -> RenderOutput:
        """Render the loaded object from ``camera`` (orgdata Camera, uncropped) with ``lights``
        (LightSample list), a world of ``world_strength`` and ``settings``
        (orgdata.spec.RenderSettings). ``hdri``: ``(path, rotation_deg)`` of an environment map
        for the world (None: a uniform white world). With ``settings.contact_shadows`` the
        output also has ``shadow_alpha`` (a second, shadow-catcher render; with ``shadow_method =
        "traced"`` occlusion rays through the object's triangles instead). ``exposure`` (a
        spec's ExposureSpec, mode ``median``): develop the image as if every light and the world
        were scaled by the factor that puts the object's median luminance in range
        (orgdata.geometry.exposure; one render)."""
        import bpy  # lazy: bpy, worker only

        if self._loaded is None:
            raise RuntimeError("render_view: no object loaded (call load_object first)")
        box = None
        if settings.crop_to_object and settings.engine == "CYCLES":
            box = image_bbox_px(camera, self._loaded.triangles)
        rim = settings.exact_rim_alpha and settings.engine == "CYCLES"
        traced = settings.contact_shadows and settings.shadow_method == "traced" and settings.engine == "CYCLES"
        out = rendering.render_view(bpy.context.scene, camera, lights, world_strength, settings, self._env(),
                                    want_depth=want_depth, hdri=hdri, exposure=exposure, box=box,
                                    tracer=self._object_tracer if rim or traced else None)
        self._views_of_object += 1
        return out

    def share_tracer(self, source: Callable[[], Tracer]) -> None:
        """Use the tracer ``source()`` returns (a :class:`~orgdata.geometry.tracer.Tracer` of
        the loaded object's triangles, e.g. the labels' one, being built on another thread) for
        ``exact_rim_alpha`` and ``shadow_method = "traced"`` instead of building a second one; called after :meth:`load_object`,
        it holds until the next load. ``source`` is called only once a render needs it."""
        self._tracer_source = source

    def _object_tracer(self) -> Tracer:
        """The loaded object's tracer for the exact rim alpha and the traced contact shadow (see
        :meth:`share_tracer`)."""
        if self._tracer is None:
            self._tracer = (self._tracer_source() if self._tracer_source is not None
                            else Tracer(self._loaded.triangles))
        return self._tracer

    def close(self) -> None:
        """Free the scene and temporary files (the bpy module itself stays loaded)."""
        if self._tmp is None:
            return
        try:
            import bpy  # lazy: bpy, worker only
            with _capture_fds(self.log_path):
                bpy.ops.wm.read_factory_settings(use_empty=True)
        except Exception:
            pass
        shutil.rmtree(self._tmp, ignore_errors=True)
        self._tmp = None
        if self._saved_tmpdir is None:
            os.environ.pop("TMPDIR", None)
        else:
            os.environ["TMPDIR"] = self._saved_tmpdir
        self._loaded = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
