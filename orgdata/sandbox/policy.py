"""What a render worker may read and write, and confining it there (``job.sandbox``; no bpy).

The driver decides once per run (:func:`arrange`): with Landlock available it puts the run's policy — the folders its assets lie in (the *corpus roots*), the
dataset folder, an HDRI folder — into the environment variable :data:`ENV`, which the local pool
forwards to its workers (a changed policy starts fresh workers: rules can never be widened);
Dask and Ray tasks carry it (:func:`for_engine`) to a confined child of their worker
(:func:`engine_call`).
Each worker confines itself before it starts a renderer (:func:`confine_from_env`): reads of
the corpus roots, the Python/bpy installation and the read-only system paths a renderer needs;
writes of the dataset folder and its own scratch folder only. See docs/render.md.
"""
from __future__ import annotations

import atexit
import errno
import json
import os
import shutil
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path
import importlib.util

from ..errors import SetupError, warning
from ..pools import process_pool
from ..tempdirs import _host, process_tmpdir, sweep_stale
from .landlock import LandlockUnavailable, Ruleset, abi_version, restrict

__all__ = ["MODES", "ENV", "SCRATCH_PREFIX", "SandboxPlan", "arrange", "corpus_roots", "for_engine", "engine_call",
           "worker_ruleset", "confine_from_env", "active", "denied_path", "sandbox_reason", "readable", "refused"]

MODES = ("auto", "required", "off")
#: The run's policy for its workers (JSON of :class:`SandboxPlan`); unset: no confinement.
ENV = "ORGDATA_SANDBOX"
#: A run's folder for its confined workers' scratch: ``$TMPDIR/orgdata_run_<host>_<pid>_*``
#: (the driver's pid; removed when the driver exits, or swept by the next run once it is gone).
RUN_PREFIX = "orgdata_run_"
#: A confined worker's scratch folder inside the run's: ``orgdata_worker_<host>_<pid>_*``.
SCRATCH_PREFIX = "orgdata_worker_"
#: The driver's pid: the driver itself (which may also run an object in-process) is never confined.
_DRIVER_ENV = "ORGDATA_SANDBOX_DRIVER"
#: The driver's main-script folder (workers of a spawned pool run another __main__).
_MAIN_DIR_ENV = "ORGDATA_SANDBOX_MAIN_DIR"
#: More corpus roots than this are merged into their parent folders (one rule each).
MAX_ROOTS = 64

#: Read-only system paths a Python + Blender process uses (libraries, fonts, /proc, /sys).
SYSTEM_READ = ("/usr", "/lib", "/lib32", "/lib64", "/libx32", "/bin", "/sbin", "/proc", "/sys",
               "/opt/rocm", "/usr/local/cuda")
#: Files and folders of /etc that the dynamic loader, libc, fonts and GPU drivers read (not
#: ``passwd``, ``shadow``, ``group`` or anything else there).
ETC_READ = ("ld.so.cache", "ld.so.conf", "ld.so.conf.d", "localtime", "timezone", "zoneinfo",
            "fonts", "alternatives", "nsswitch.conf", "host.conf", "hosts", "resolv.conf",
            "gai.conf", "os-release", "machine-id", "mime.types", "OpenCL", "glvnd", "vulkan",
            "nvidia", "ssl", "ca-certificates", "localtime")
#: Device files: read, write and ioctl (``/dev/null``, a GPU's ``/dev/nvidia*``, ``/dev/dri``).
DEVICES = ("/dev",)
#: Shared memory (the pool's semaphores): full access.
SHARED = ("/dev/shm",)


@dataclass(frozen=True)
class SandboxPlan:
    """A run's policy: ``mode`` (``auto``/``required``), ``read`` (corpus roots and other
    read-only folders), ``write`` (the dataset folder) and ``scratch`` (the run's folder the
    workers make their scratch folders in; writable)."""

    mode: str
    read: tuple[str, ...]
    write: tuple[str, ...]
    scratch: str = ""

    def to_env(self) -> str:
        return json.dumps({"mode": self.mode, "read": list(self.read), "write": list(self.write),
                           "scratch": self.scratch})

    @classmethod
    def from_env(cls, raw: str) -> "SandboxPlan":
        d = json.loads(raw)
        return cls(str(d["mode"]), tuple(d["read"]), tuple(d["write"]), str(d.get("scratch", "")))


def _minimal(paths) -> list[str]:
    """The folders of ``paths`` not beneath another one of them."""
    out: list[Path] = []
    for p in sorted({Path(x) for x in paths}, key=lambda q: (len(q.parts), str(q))):
        if not any(p == q or q in p.parents for q in out):
            out.append(p)
    return sorted(str(p) for p in out)


def corpus_roots(sources, max_roots: int = MAX_ROOTS) -> list[str]:
    """The folders a run's workers may read its assets from: the folder of each local source
    and of its symlink target, minimised (a folder inside another is dropped); more than
    ``max_roots`` are replaced by their parents until they fit."""
    dirs = set()
    for s in sources:
        s = str(s)
        if "://" in s:
            continue
        p = Path(os.path.abspath(s))
        dirs.add(p.parent)
        try:
            dirs.add(p.resolve().parent)
        except (OSError, RuntimeError):
            pass
    roots = _minimal(dirs)
    while len(roots) > max_roots:
        roots = _minimal(Path(r).parent for r in roots)
    return roots


def arrange(mode: str, backend: str, sources, write, read=(), say=None) -> str:
    """Decide the run's containment (driver side, once, before any worker starts) and publish
    it to the workers through :data:`ENV`; returns the one-line note said (``""`` when none).

    ``auto``: Landlock when the kernel has it (local pool workers confine themselves; Dask
    and Ray workers run each task in a confined child, :func:`engine_call`), else a note that
    containment rests on the sanitiser alone. ``required``: :class:`SetupError` where it cannot
    be had. ``off``: nothing."""
    if mode not in MODES:
        raise SetupError(f"job.sandbox must be one of {', '.join(MODES)}, got {mode!r}")
    withdraw()
    if mode == "off":
        return ""
    why = ""
    abi = abi_version()
    if abi < 1:
        why = "this kernel offers no Landlock"
    if why:
        if mode == "required":
            raise SetupError(f"job.sandbox = \"required\", but {why}: set job.sandbox = \"auto\" "
                             "(containment then rests on the pre-flight sanitiser) or render on "
                             "a Linux ≥ 5.13 node")
        note = f"render: {why}: containment of the assets rests on the pre-flight sanitiser alone"
        if say is not None:
            say(note)
        return note
    plan = SandboxPlan(mode, tuple(_minimal([*corpus_roots(sources), *map(str, read)])),
                       tuple(_minimal(os.path.abspath(str(w)) for w in write)), str(_run_scratch()))
    os.environ[ENV] = plan.to_env()
    os.environ[_DRIVER_ENV] = str(os.getpid())
    main = getattr(sys.modules.get("__main__"), "__file__", None)
    os.environ[_MAIN_DIR_ENV] = os.path.dirname(os.path.abspath(main)) if main else os.getcwd()
    return ""


def for_engine() -> tuple[str, str] | None:
    """The run's policy as the driver hands it to a Dask/Ray task (:func:`engine_call`): the plan
    and the driver's main-script folder; None when the run has none (``off``, no Landlock)."""
    raw = os.environ.get(ENV, "")
    return (raw, os.environ.get(_MAIN_DIR_ENV, "")) if raw else None


#: An engine worker's confined child: {"key": plan JSON, "pool": loky executor of one process}.
_CHILD: dict = {}


def engine_call(policy: tuple[str, str] | None, fn, *args, die_with_child: bool = False):
    """``fn(*args)`` for a task of a Dask or Ray worker, under the run's ``policy``
    (:func:`for_engine`).

    The engine's worker process is long-lived and has folders and sockets of its own (Dask's
    spill folder, Ray's object store and session folder); Landlock rules would narrow it for
    life. So it is never confined itself (a policy it inherited from the driver's environment
    is removed), and with a policy the call runs in a child process of one warm loky worker
    that confines itself before its renderer starts (:func:`confine_from_env`), kept for the
    next task of the same run and replaced when the policy changes. Its scratch folder lies in
    the driver's run folder when this worker shares the driver's machine (a local cluster: the
    driver removes it), else in this engine worker's own (removed at exit, swept once it is
    dead), so remote workers need nothing of the driver's machine. A child that dies (a crash, the object's
    watchdog, a kill) ends this engine worker too with ``die_with_child`` (a render task: the
    engine then sees what it saw unconfined, a worker the object killed, and reschedules or
    gives up by its own rules); otherwise it raises, and the next call starts a fresh child."""
    if os.environ.get(_DRIVER_ENV) != str(os.getpid()):
        withdraw()
    if not policy:
        return fn(*args)
    raw, main_dir = policy
    plan = SandboxPlan.from_env(raw)
    # the driver's run folder where this worker shares its machine (the driver removes it, also
    # after a kill); else one of this worker's own
    here = plan.scratch if plan.scratch and os.path.isdir(plan.scratch) else str(_run_scratch())
    local = SandboxPlan(plan.mode, plan.read, plan.write, here).to_env()
    pool = _CHILD.get("pool") if _CHILD.get("key") == local else None
    if pool is None:
        _close_child()
        import multiprocessing

        # A Dask worker is a daemonic process, which multiprocessing forbids children. The
        # flag only guards that rule here (the child watches this process and ends with it).
        multiprocessing.current_process()._config["daemon"] = False
        pool = process_pool(1, env={ENV: local, _MAIN_DIR_ENV: main_dir, _DRIVER_ENV: ""},
                            initializer=_end_with_parent, initargs=(os.getpid(),))
        _CHILD.update(key=local, pool=pool)
    try:
        return pool.submit(fn, *args).result()
    except Exception as e:
        from concurrent.futures import BrokenExecutor

        if isinstance(e, BrokenExecutor):
            _close_child()
            if die_with_child:
                sys.stderr.write(f"orgdata: the confined render process died ({type(e).__name__}); "
                                 "this worker ends with it\n")
                sys.stderr.flush()
                os._exit(70)
        raise


def _end_with_parent(parent_pid: int, poll_s: float = 0.25) -> None:
    """Run in the confined child: end it as soon as ``parent_pid`` (its engine worker) is gone.
    A Dask nanny or Ray raylet kills its worker with SIGKILL, which runs no ``atexit``: without
    this the child would live on, orphaned, holding the driver's pipes and its folders."""
    def watch() -> None:
        while os.getppid() == parent_pid:
            time.sleep(poll_s)
        os._exit(0)

    threading.Thread(target=watch, name="orgdata-end-with-parent", daemon=True).start()


def _close_child() -> None:
    pool = _CHILD.pop("pool", None)
    _CHILD.pop("key", None)
    if pool is not None:
        try:
            pool.shutdown(wait=False, kill_workers=True)
        except Exception:  # noqa: BLE001 - a broken pool is gone already
            pass


atexit.register(_close_child)


def withdraw() -> None:
    """Take the run's containment back out of this driver's environment once the run ends, so
    that no later process it starts (a Dask worker, a tool's subprocess) confines itself to an
    old run's folders."""
    for k in (ENV, _MAIN_DIR_ENV, _DRIVER_ENV):
        os.environ.pop(k, None)


def _run_scratch() -> Path:
    """This driver's folder for its workers' scratch folders (made once per process): a confined
    worker cannot remove its own folder from ``$TMPDIR`` (that is outside its rules), so it
    lives in one the driver removes."""
    d = _RUN.get("scratch")
    if d is None or not d.is_dir():
        d = _RUN["scratch"] = process_tmpdir(RUN_PREFIX)
    return d


_RUN: dict = {}


def _python_paths() -> list[str]:
    """The Python installation, its packages and orgdata itself (never the working folder)."""
    cwd, home = os.getcwd(), os.path.expanduser("~")
    # The folder of the driver's main script is on sys.path (and the working folder, with -m or
    # -c): a folder of the user's, not the installation; a worker imports nothing from there.
    main = getattr(sys.modules.get("__main__"), "__file__", None)
    skip = {"/", cwd, home, os.path.dirname(os.path.abspath(main)) if main else cwd}
    for argv0 in (os.environ.get(_MAIN_DIR_ENV, ""),):
        if argv0:
            skip.add(argv0)
    prefixes = {sys.prefix, sys.base_prefix, sys.exec_prefix, sys.base_exec_prefix}
    out = set(prefixes) | {str(Path(__file__).resolve().parents[1])}
    for p in sys.path:
        if p and os.path.exists(p):
            p = os.path.abspath(p)
            if p not in skip or any(p == q or p.startswith(q.rstrip("/") + "/") for q in prefixes):
                out.add(p)
    try:
        spec = importlib.util.find_spec("bpy")
        if spec is not None and spec.origin:
            out.add(str(Path(spec.origin).resolve().parent))
        specs = importlib.util.find_spec("orgdata.specs")  # the built-in specs, installed
        if specs is not None:
            out.update(str(Path(x).resolve()) for x in specs.submodule_search_locations or [])
    except (ImportError, ValueError):
        pass
    checkout_specs = Path(__file__).resolve().parents[2] / "render_specs"  # ... or in a checkout
    if checkout_specs.is_dir():
        out.add(str(checkout_specs))
    exe = os.path.realpath(sys.executable)
    out.add(os.path.dirname(exe))
    return sorted(p for p in out if p not in ("/", cwd, home))


def worker_ruleset(plan: SandboxPlan, scratch: str | Path) -> Ruleset:
    """The Landlock rules of a worker of ``plan`` whose scratch folder is ``scratch``."""
    etc = tuple(f"/etc/{x}" for x in ETC_READ)
    return Ruleset(read=tuple(plan.read) + tuple(_python_paths()) + SYSTEM_READ + etc,
                   write=tuple(plan.write) + (str(scratch),) + ((plan.scratch,) if plan.scratch else ())
                   + SHARED, devices=DEVICES)


_APPLIED: dict = {}


def active() -> SandboxPlan | None:
    """The plan this process is confined by (None: not confined)."""
    return _APPLIED.get("plan")


def confine_from_env() -> SandboxPlan | None:
    """Confine this worker process by the run's policy in :data:`ENV` (once; later calls check
    the policy is the same; never the driver that published it). Its scratch folder (``$TMPDIR`` from then on, also for Blender's
    own temporary files) is made first. Returns the plan, or None when there is none or Landlock
    failed under ``auto``. Raises :class:`SetupError` when ``required`` cannot be had."""
    raw = os.environ.get(ENV, "")
    if not raw or os.environ.get(_DRIVER_ENV) == str(os.getpid()):
        return None
    plan = SandboxPlan.from_env(raw)
    if "plan" in _APPLIED or "failed" in _APPLIED:
        if _APPLIED.get("raw", raw) != raw:
            raise SetupError("this worker was confined for another run's folders (Landlock rules "
                             "cannot be widened): start a new pool")
        return _APPLIED.get("plan")
    if plan.scratch and os.path.isdir(plan.scratch):
        sweep_stale(SCRATCH_PREFIX, plan.scratch)
        scratch = Path(tempfile.mkdtemp(prefix=f"{SCRATCH_PREFIX}{_host()}_{os.getpid()}_", dir=plan.scratch))
        atexit.register(shutil.rmtree, scratch, True)
    else:
        scratch = process_tmpdir(SCRATCH_PREFIX)
    rules = worker_ruleset(plan, scratch)
    try:
        restrict(rules)
    except (LandlockUnavailable, OSError) as e:
        _APPLIED.update(failed=True, raw=raw)
        if plan.mode == "required":
            raise SetupError(f"job.sandbox = \"required\", but this worker could not confine itself "
                             f"({e.strerror or e})") from None
        return None
    os.environ["TMPDIR"] = str(scratch)
    tempfile.tempdir = str(scratch)
    # Blender's user folders (preferences, extensions cache, startup scripts) in the scratch
    # folder: the user's own are outside the rules, and none of them belongs in a render.
    os.environ["BLENDER_USER_RESOURCES"] = str(scratch / "blender_user")
    _APPLIED.update(plan=plan, raw=raw, scratch=str(scratch), rules=rules)
    return plan


def _inside(path: Path, folders) -> bool:
    return any(path == Path(f) or Path(f) in path.parents for f in folders)


def denied_path(exc: BaseException) -> str | None:
    """The path of a permission error in ``exc``'s chain that the sandbox denied: this process
    is confined and the path lies outside the folders it may write (a read the rules refused;
    an unreadable file inside them is the file's own problem too). None otherwise."""
    plan = active()
    if plan is None:
        return None
    seen = set()
    e = exc
    while e is not None and id(e) not in seen:
        seen.add(id(e))
        if isinstance(e, OSError) and e.errno in (errno.EACCES, errno.EPERM) and e.filename:
            p = Path(os.path.abspath(os.fsdecode(e.filename)))
            if not _inside(p, plan.write + (_APPLIED.get("scratch", ""),)):
                return str(p)
        e = e.__cause__ or e.__context__
    return None


def sandbox_reason(path: str) -> str:
    """The ``input`` reason of an object whose import tried to open ``path`` and was refused."""
    return (f"the file names {path}, outside the folders this worker may read (job.sandbox): "
            "the sandbox refused to open it")


def readable(path: str | os.PathLike) -> bool:
    """Whether this (confined) process may read ``path`` (True when not confined)."""
    rules = _APPLIED.get("rules")
    if rules is None:
        return True
    p = Path(os.path.abspath(os.fspath(path)))
    return _inside(p, rules.read + rules.write + rules.devices)


def refused(named) -> list[str]:
    """Warnings (``reference-outside:``) for the files in ``named`` — ``(what, path)`` pairs or
    bare paths — that this confined process was not allowed to read; [] when not confined."""
    if _APPLIED.get("rules") is None:
        return []

    found: dict[str, str] = {}
    for item in named:
        what, path = item if isinstance(item, tuple) else ("file", item)
        p = os.path.abspath(path)
        # only what exists (a log line names source files and prim paths too); stat is allowed
        if p not in found and os.path.lexists(p) and not readable(p):
            found[p] = what
    # a folder is only worth saying when no file in it is named
    keep = [p for p in found if not any(q != p and q.startswith(p.rstrip("/") + "/") for q in found)]
    return [warning("reference-outside", f"{found[p]} {p} not read: outside the folders this "
                                         "worker may read (job.sandbox)") for p in keep]
