"""Dask and Ray: the same tasks, the same on-disk commits, other machines.

Nothing here schedules anything itself: the tasks go to Dask's distributed scheduler (its
futures) or to Ray's (its tasks). Every task (:func:`orgdata.pipeline.worker.render_object`)
stages its object on the shared dataset directory before it returns, so a lost result costs
nothing but a redo, and the driver's shard commits need no answer from the worker beyond "done".

- **Dask**: ``address`` is a scheduler (``tcp://host:8786`` or a scheduler file); without it a
  ``LocalCluster`` of ``workers`` processes is started once per driver process and reused.
  Tasks go through the client's futures (``as_completed``), not joblib's Dask backend, which
  hangs on ``KilledWorker`` (see :func:`_execute_dask`).
  bpy is not thread-safe, so every Dask worker must run one thread (``--nthreads 1``); the
  local cluster is built that way. A killed worker's tasks are rescheduled by Dask itself;
  a task that keeps killing workers ends as ``KilledWorker``, which is reported as a broken
  pool so the driver's crash attribution (isolation, then quarantine) takes over.
- **Ray**: ``ray.init(address=...)`` (or a local instance of ``workers`` CPUs). One Ray task per
  object, one CPU each, never retried by Ray: a worker that dies fails its own object's task
  only, reported as a broken pool like Dask's ``KilledWorker``. Ray keeps its task workers (and
  the renderer each started) for later tasks of the same driver.
"""
from __future__ import annotations

import atexit
import json
import logging
import os
from pathlib import Path
import uuid
import signal
import threading
import time

from ..errors import BackendUnavailable
from ..dataset.store import DatasetStore, object_key
from ..sandbox.policy import engine_call, for_engine
from ..tempdirs import process_tmpdir
from .worker import ObjectResult, ObjectTask, ProbeResult, probe_renderer, render_object

__all__ = ["execute_on_engine", "BackendUnavailable", "run_task", "shutdown", "probe"]

log = logging.getLogger(__name__)

#: Prefix of the folder holding a local Dask cluster's own scratch (see :mod:`orgdata.tempdirs`).
DASK_TMP_PREFIX = "orgdata_dask_"

#: The local Dask cluster of this driver process: (workers, LocalCluster, Client).
_LOCAL_DASK: dict = {}


def run_task(task: ObjectTask, sandbox: tuple[str, str] | None = None) -> ObjectResult:
    """:func:`render_object` behind one guard for engines that retry on their own, run in
    this engine worker's confined child when the run has a ``sandbox`` policy
    (:func:`orgdata.sandbox.policy.engine_call`; the engine worker itself is never confined).

    Dask reschedules the task of a dead worker. If that worker died because the object's own
    watchdog fired (``timed_out`` in its run marker), running it again would only time out
    again: the failure is staged at once instead."""
    store = DatasetStore(task.root)
    marker = store.run_marker_path(task.object_id)
    if marker.exists():
        try:
            info = json.loads(marker.read_text())
        except (OSError, ValueError):
            info = {}
        if info.get("timed_out"):
            reason = store.stage_timeout(task.object_id, task.source, info,
                                         "; the engine retried it, the failure is recorded instead")
            marker.unlink(missing_ok=True)
            return ObjectResult(task.object_id, "failed", reason=reason, failure_class="timeout",
                                pid=os.getpid())
    return engine_call(sandbox, render_object, task, die_with_child=True)


def probe_task(renderer: str, spec: dict, sandbox: tuple[str, str] | None = None) -> ProbeResult:
    """:func:`probe_renderer` where the run's objects will render (the confined child under a
    ``sandbox`` policy, which stays warm for them)."""
    try:
        return engine_call(sandbox, probe_renderer, renderer, spec)
    except Exception as e:  # noqa: BLE001 - the child could not start or died
        return ProbeResult(False, message=f"the confined render process could not start: {type(e).__name__}: {e}")


def shutdown() -> None:
    """Close the local Dask cluster started by this process (also run at exit)."""
    entry = _LOCAL_DASK.pop("cluster", None)
    if entry is not None:
        _, cluster, client = entry
        for c in (client, cluster):
            try:
                c.close()
            except Exception:  # pragma: no cover - best effort at exit
                pass


atexit.register(shutdown)


def stop_local_restarts() -> None:
    """Tell the local Dask cluster's nannies not to replace a worker that dies: a stopped run
    kills its workers, and a nanny (an object in this process, not a process of its own that a
    stop could freeze) would spawn a replacement that outlives the stop."""
    entry = _LOCAL_DASK.get("cluster")
    if entry is None:
        return
    for nanny in list(entry[1].workers.values()):
        try:
            nanny.close_gracefully(reason="orgdata-stop")
        except Exception:  # noqa: BLE001 - best effort: the worker is killed either way
            pass


def forget_local_cluster() -> None:
    """Drop the local Dask cluster whose processes were killed (a stopped run): closing it
    would only wait on their timeouts. Its client is closed without waiting."""
    entry = _LOCAL_DASK.pop("cluster", None)
    if entry is not None:
        try:
            entry[2].close(timeout=1)
        except Exception:  # noqa: BLE001 - the scheduler is gone already
            pass


def _dask_client(workers: int, address: str | None):
    """(client, owned): a client of the scheduler at ``address``, or of this process's local
    cluster (``owned`` = False: it is kept for the next call)."""
    try:
        from distributed import Client, LocalCluster  # lazy: dask, the cluster extra
    except ImportError as e:  # pragma: no cover - the cluster extra is installed in CI
        raise BackendUnavailable("$backend dask needs the cluster extra: "
                                 "pip install '.[cluster]'") from e
    if address:
        try:
            if Path(address).is_file():  # a scheduler file (dask scheduler --scheduler-file)
                return Client(scheduler_file=address, timeout="30s", set_as_default=False), True
            return Client(address, timeout="30s", set_as_default=False), True
        except OSError as e:
            raise BackendUnavailable(f"cannot reach the Dask scheduler at {address}: {e}") from None
    entry = _LOCAL_DASK.get("cluster")
    if entry is not None and entry[0] >= workers and entry[2].status == "running":
        return entry[2], False
    shutdown()
    # processes=True, one thread each: bpy may only ever run on one thread per process.
    # Dask's own scratch (dask-scratch-space: worker folders, spill, locks) goes into a folder
    # named for this driver, so a killed driver's is swept by the next run instead of staying.
    import dask  # lazy: dask, the cluster extra

    scratch = _LOCAL_DASK.get("scratch")
    if scratch is None or not os.path.isdir(scratch):  # one per driver, whatever clusters it starts
        scratch = _LOCAL_DASK["scratch"] = str(process_tmpdir(DASK_TMP_PREFIX))
    dask.config.set({"temporary-directory": scratch})  # the scheduler's and nannies' too
    cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                           dashboard_address=None, host="127.0.0.1", local_directory=scratch)
    client = Client(cluster, set_as_default=False)
    _LOCAL_DASK["cluster"] = (workers, cluster, client)
    return client, False


def _check_one_thread(client) -> None:
    threads = {addr: w.get("nthreads", 1) for addr, w in client.scheduler_info().get("workers", {}).items()}
    many = {a: n for a, n in threads.items() if n != 1}
    if many:
        log.warning("Dask workers with more than one thread (%s): bpy is not thread-safe, "
                    "start workers with `dask worker --nthreads 1 --nworkers K`", many)


def _execute_dask(tasks, workers, on_result, address) -> bool:
    """One Dask future per object through the client's own ``as_completed``.

    Not joblib's Dask backend: with distributed 2026.11 / joblib 1.6 a ``KilledWorker`` (a task
    that killed ``allowed-failures + 1`` workers) leaves ``Parallel`` waiting forever, in every
    ``return_as`` mode. Futures fail one by one instead, so the other objects go on."""
    from distributed import as_completed  # lazy: dask, the cluster extra

    client, owned = _dask_client(workers, address)
    broken = False
    sandbox = for_engine()
    call = uuid.uuid4().hex[:8]  # unique keys: a retry round never aliases an older future
    try:
        _check_one_thread(client)
        threads = max(1, sum(client.nthreads().values()))
        window = max(4, 2 * threads)  # bounded in flight: millions of objects, few futures
        todo = iter(tasks)

        def submit(t):
            return client.submit(run_task, t, sandbox, pure=False, key=f"orgdata-{object_key(t.object_id)}-{call}")

        def submit_next(ac) -> None:
            t = next(todo, None)
            if t is not None:
                ac.add(submit(t))

        ac = as_completed([submit(t) for _, t in zip(range(window), todo)], loop=client.loop)
        stop = False
        for fut in ac:
            try:
                r = fut.result()
            except Exception as e:  # KilledWorker, a lost scheduler, ...: nothing is lost on disk
                log.warning("Dask task %s failed (%s: %s); unfinished objects are retried",
                            fut.key, type(e).__name__, str(e).splitlines()[0] if str(e) else "")
                broken = True
            else:
                if on_result(r) is False:  # a setup error: stop, cancel what has not run
                    stop = True
            # Forget the result at once: a key still wanted when its worker dies is recomputed,
            # which would render a committed object again.
            fut.release()
            if stop:
                for f in list(ac.futures):
                    f.cancel()
                break
            submit_next(ac)
    except OSError as e:  # the scheduler went away mid-run
        log.warning("Dask run interrupted (%s: %s); unfinished objects are retried", type(e).__name__, e)
        broken = True
    finally:
        if owned:
            client.close()
    return broken


def _ray_init(workers: int, address: str | None) -> None:
    try:
        import ray  # lazy: ray, the cluster extra
    except ImportError as e:  # pragma: no cover
        raise BackendUnavailable("$backend ray needs the cluster extra: pip install '.[cluster]'") from e
    if not ray.is_initialized():
        # ray.init() puts its own SIGTERM handler (sys.exit) in place of the driver's, which
        # must stop the run cleanly instead (pipeline/interrupt.py): keep the driver's.

        main = threading.current_thread() is threading.main_thread()
        own = signal.getsignal(signal.SIGTERM) if main else None
        try:
            _ray_start(ray, workers, address)
        finally:
            if main and own is not None:
                signal.signal(signal.SIGTERM, own)


def _ray_start(ray, workers: int, address: str | None) -> None:
    try:
        if address:
            ray.init(address=address, log_to_driver=False)
        else:
            # Ray (2.61) binds its GCS and raylet ports on every interface whatever the node
            # address, and has no authentication: say so rather than pretend it is local.
            log.warning("starting a local Ray instance: Ray listens on all network interfaces and "
                        "has no authentication (anyone who reaches its ports can run code); "
                        "on a machine reachable from untrusted networks firewall it, or use "
                        "the loky backend (docs/cluster.md)")
            ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False,
                     _node_ip_address="127.0.0.1")
    except (ConnectionError, RuntimeError) as e:
        raise BackendUnavailable(f"cannot start or reach Ray at {address or 'local'}: {e}") from None


def _execute_ray(tasks, workers, on_result, address) -> bool:
    """One Ray task per object, results handed to ``on_result`` as they finish, at most two per
    CPU in flight (millions of objects, few references).

    Not Ray's joblib backend: it starts a pool of actors (new worker processes, Blender imported
    again) for every call and returns the results only once the whole list is done."""
    _ray_init(workers, address)
    import ray  # lazy: ray, the cluster extra

    sandbox = for_engine()
    # max_retries=0: a task whose worker died is the driver's to retry (after it reads the run
    # markers), not Ray's, which would render an object that crashes its worker again at once
    remote = ray.remote(num_cpus=1, max_retries=0)(run_task)
    cpus = int(ray.cluster_resources().get("CPU", workers) or workers)
    todo = iter(tasks)
    pending = [remote.remote(t, sandbox) for _, t in zip(range(max(4, 2 * cpus)), todo)]
    broken = False
    while pending:
        done, pending = _ray_ready(ray, pending)
        try:
            r = _ray_call(ray.get, done[0])
        except Exception as e:  # noqa: BLE001 - WorkerCrashedError, a lost node, ...: nothing is lost on disk
            log.warning("Ray task failed (%s: %s); unfinished objects are retried",
                        type(e).__name__, str(e).splitlines()[0] if str(e) else "")
            broken = True
        else:
            if on_result(r) is False:  # a setup error: stop, cancel what has not run
                for ref in pending:
                    ray.cancel(ref)
                break
        t = next(todo, None)
        if t is not None:
            pending.append(remote.remote(t, sandbox))
    return broken


def _ray_ready(ray, refs: list) -> tuple[list, list]:
    """``([one finished ref], the others)``, waited for in Python: a ``ray.wait`` that does not
    wait (``timeout=0``) between short sleeps, so that a stop signal's handler raises in this
    frame and not inside Ray's C code (see :func:`_ray_call`)."""
    while True:
        done, rest = _ray_call(ray.wait, refs, num_returns=1, timeout=0)
        if done:
            return done, rest
        time.sleep(0.05)


def _ray_call(fn, *args, **kwargs):
    """``fn(*args, **kwargs)``, a Ray call (``ray.wait``, ``ray.get``) that returns at once.

    A blocking Ray call runs a stop signal's handler inside Ray's C code, which turns the
    :class:`~orgdata.pipeline.interrupt.RunInterrupted` it raises into a ``SystemError``, and a
    driver stopped that way hung on its way out; :func:`_ray_ready` therefore waits in Python.
    Should a handler still run inside a call, the stop is raised as itself."""
    try:
        return fn(*args, **kwargs)
    except SystemError as e:
        if e.__cause__ is not None:
            raise e.__cause__ from None
        raise


def probe(renderer: str, spec: dict, workers: int, backend: str, address: str | None) -> ProbeResult:
    """:func:`~orgdata.pipeline.worker.probe_renderer` on one worker of ``backend`` (``"dask"``
    or ``"ray"``): the renderer starts where the objects will render, not on the driver."""
    if backend == "dask":
        client, owned = _dask_client(workers, address)
        try:
            return client.submit(probe_task, renderer, spec, for_engine(), pure=False).result()
        except Exception as e:  # KilledWorker, a lost scheduler ...
            return ProbeResult(False, message=f"Dask could not run the renderer check: {type(e).__name__}: {e}")
        finally:
            if owned:
                client.close()
    if backend == "ray":
        _ray_init(workers, address)
        import ray  # lazy: ray, the cluster extra

        try:
            ref = ray.remote(num_cpus=1)(probe_task).remote(renderer, spec, for_engine())
            return _ray_call(ray.get, _ray_ready(ray, [ref])[0][0])
        except Exception as e:  # noqa: BLE001
            return ProbeResult(False, message=f"Ray could not run the renderer check: {type(e).__name__}: {e}")
    raise ValueError(f"unknown backend {backend!r}")


def execute_on_engine(tasks: list[ObjectTask], workers: int, on_result, backend: str,
                      address: str | None) -> bool:
    """Run ``tasks`` on ``backend`` (``"dask"`` or ``"ray"``), calling ``on_result`` for each
    :class:`ObjectResult`. Returns True if workers died and some tasks may be unfinished
    (the driver then looks at the run markers on disk)."""
    if not tasks:
        return False
    if backend == "dask":
        return _execute_dask(tasks, workers, on_result, address)
    if backend == "ray":
        return _execute_ray(tasks, workers, on_result, address)
    raise ValueError(f"unknown engine backend {backend!r} (dask or ray)")
