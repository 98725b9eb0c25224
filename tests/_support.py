"""Plain helpers for tests (no fixtures: those are in conftest.py, whose docstring lists both).

- :func:`spec_text` / :func:`write_spec`: a built-in spec with some of its ``key = value`` lines
  changed (e.g. small shards: ``write_spec(d / "spec.toml", shard_max_bytes=60000)``).
- :func:`write_shapes`: procedural OBJ assets with known dimensions, built by
  :mod:`orgdata.geometry.shapes` (the one implementation of procedural shapes).
- :func:`build_once`: a costly folder built once per test session, shared by xdist workers.
- :func:`clean_copy`: the checkout's tracked files, as a clean clone has them.
- :func:`train_env`: the environment of an ``orgdata train`` process a test starts.
- :data:`BUCKET`: the bucket of conftest's moto S3 server.
"""
from __future__ import annotations

import os
import shutil
import subprocess
from collections import Counter
from collections.abc import Callable
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
#: The bucket conftest's ``s3`` fixture creates on its moto server.
BUCKET = "orgdata-test"


def spec_text(name: str = "test", **values) -> str:
    """The TOML text of built-in spec ``name`` with the line of each key in ``values`` set to
    ``key = value`` (``value``: an int, float, bool or str, written as TOML). A key that is not on
    exactly one line of the spec is a ``KeyError``: a renamed setting fails the test that relies
    on it instead of leaving the spec silently unchanged."""
    from orgdata.spec import builtin_spec_text

    lines = builtin_spec_text(name).splitlines()
    for key, value in values.items():
        at = [i for i, ln in enumerate(lines) if "=" in ln and not ln.lstrip().startswith("#")
              and ln.split("=")[0].strip() == key]
        if len(at) != 1:
            raise KeyError(f"spec {name!r} has {len(at)} lines setting {key!r}, expected one")
        lines[at[0]] = f"{key} = {_toml(value)}"
    return "\n".join(lines) + "\n"


def write_spec(path: str | Path, name: str = "test", **values) -> Path:
    """:func:`spec_text` written to ``path``; returns ``path``."""
    path = Path(path)
    path.write_text(spec_text(name, **values), encoding="utf-8")
    return path


def _toml(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    raise TypeError(f"no TOML form for {value!r}")


#: The named shapes of :func:`write_shapes` (Z-up world frame, resting on z = 0, extents in metres):
#: ``box`` 1.0 × 0.6 × 0.4, ``cylinder`` r 0.3 h 1.0, ``tower`` 0.3 × 0.3 × 1.0, ``sphere`` r 0.5.
SHAPES = ("box", "cylinder", "tower", "sphere")


def shape(name: str):
    """One of :data:`SHAPES` as a trimesh mesh (Z-up world frame, resting on z = 0)."""
    import trimesh

    from orgdata.geometry import shapes

    if name == "box":
        return shapes.box((1.0, 0.6, 0.4))
    if name == "cylinder":
        return shapes.cylinder(radius=0.3, height=1.0, sections=32)
    if name == "tower":
        return shapes.box((0.3, 0.3, 1.0))
    if name == "sphere":
        m = trimesh.creation.icosphere(subdivisions=2, radius=0.5)
        m.apply_translation((0.0, 0.0, 0.5))
        return m
    raise KeyError(f"no shape {name!r} (shapes: {', '.join(SHAPES)})")


def write_shapes(folder: str | Path, names=SHAPES, y_up: bool = True) -> list[Path]:
    """Write each of ``names`` (:data:`SHAPES`) as ``folder/NAME.obj`` (Y-up like ordinary OBJ
    exports unless ``y_up`` is False); returns the paths."""
    from orgdata.geometry.shapes import write_obj

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    return [write_obj(shape(n), folder / f"{n}.obj", y_up=y_up) for n in names]


#: The DDP tests' training config (conftest's ``ddp_reference``; tests/test_model_ddp.py and
#: tests/test_train_signals.py): one global batch of 4, checkpoints every 4 steps.
DDP_STEPS = 16
DDP_CONFIG = {"base": "tiny", "steps": DDP_STEPS, "batch_size": 4, "size": 32, "workers": 0, "log_every": 1,
              "val_every": 8, "val_batches": 1, "ckpt_every": 4, "seed": 3, "device": "cpu", "lr": 1e-3}


def train_env() -> dict[str, str]:
    """The environment of an ``orgdata train`` process a test starts: one OpenMP thread, and no
    ``WORLD_SIZE`` from an outer launcher (the run decides its own processes)."""
    env = dict(os.environ, OMP_NUM_THREADS="1")
    env.pop("WORLD_SIZE", None)
    return env


def import_counts(stderr: str) -> Counter[str]:
    """How many times each module is named in Python's import log (``PYTHONPROFILEIMPORTTIME=1``)
    in ``stderr``: once per process that shared it and imported the module. A refused import (a
    probe) is logged too, bare."""
    return Counter(ln.rsplit("|", 1)[1].strip() for ln in stderr.splitlines() if ln.startswith("import time:"))


def imported_modules(stderr: str) -> set[str]:
    """The modules named in Python's import log in ``stderr`` (:func:`import_counts`), of every
    process that shared it."""
    return set(import_counts(stderr))


def build_once(tmp_path_factory, name: str, build: Callable[[Path], object]) -> Path:
    """``build(folder)`` once per test session, also when pytest-xdist runs it in several worker
    processes: the first worker to ask builds it under a file lock in the session's shared
    temporary folder, the others wait for it and reuse it. Returns the folder (treat it as read
    only: copy it before changing anything). A build that raised is retried by the next caller."""
    from filelock import FileLock

    root = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        root = root.parent  # the controller's basetemp, shared by its workers
    folder, done = root / f"shared-{name}", root / f"shared-{name}.done"
    with FileLock(str(root / f"shared-{name}.lock")):
        if not done.exists():
            shutil.rmtree(folder, ignore_errors=True)
            folder.mkdir()
            build(folder)
            done.touch()
    return folder


def clean_copy(dst: Path) -> Path:
    """The tracked (and not ignored) files of the checkout, copied to ``dst``."""
    files = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"],
                           cwd=ROOT, capture_output=True, check=True).stdout.decode().split("\0")
    for f in filter(None, files):
        if (ROOT / f).is_file():
            (dst / f).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(ROOT / f, dst / f)
    return dst
