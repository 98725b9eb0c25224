"""Shared fixtures and suite rules. Use these rather than building your own copy in a test file,
and never import a fixture from another test file (it would start its own copy there).

Fixtures (session-scoped ones are built once per pytest process, i.e. once per xdist worker;
those marked *shared* once per whole run, across workers, through ``_support.build_once``):

- ``embree_dataset`` (session, shared): a finished 64² dataset, 4 procedural objects
  (``_support.SHAPES``: box, cylinder, tower, sphere) × 2 views, Embree renderer, spec ``test``.
  Read only; ``embree_dataset_copy`` (function) is a private copy to corrupt.
- ``quickstart`` (session, shared): the README quick start's outputs, ``my-dataset/`` (the demo
  assets plus 14 procedural shapes, spec ``test``, Embree, 2 views; every split has objects),
  ``run/`` (the tiny network trained 4 steps on it) and ``pred/`` (a prediction folder of
  ``my-dataset`` holding its ground-truth labels). Read only. The docs and install tests use it.
- ``blender_session`` (session): one CPU :class:`orgdata.blender.BlenderSession` per worker.
- ``s3`` (module): the AWS environment pointing at one moto S3 server per worker (``s3_server``,
  session) with bucket ``_support.BUCKET``; yields a pyarrow S3 filesystem. The environment is
  restored after the module; keys written by one module stay in the bucket (use your own prefix).
- ``one_torch_thread`` (module): one torch intra-op thread for a module.
- ``ddp_reference`` (session, shared): training shards, a config and the uninterrupted
  ``orgdata train --nproc 2`` run on them, for the DDP tests. Read only.

Helpers (``from _support import ...``): ``write_spec(path, shard_max_bytes=60000)`` /
``spec_text(...)`` (a built-in spec with some settings changed), ``write_shapes(folder)``
(procedural OBJ assets), ``build_once(tmp_path_factory, name, build)`` (a costly folder built once
per run, shared by xdist workers), ``BUCKET``.

Rules enforced here:

- Markers tell the truth: a test that uses a fixture needing Blender gets the ``blender`` marker.
- Under ``CI=true`` every extra is installed, so a test or module skipped because an import is
  missing (``pytest.importorskip``) fails instead of passing as "skipped" (:func:`required_skip`).
- ``make test-fast`` (``-m "not slow"``) is the inner loop; ``make test`` runs everything.
- One OpenMP/BLAS thread per test process and per process a test starts (:data:`THREAD_CAPS`,
  unless the caller's environment sets them): xdist already runs a worker per core, and a
  second torch thread on a busy core spin-waits (a 10-step tiny training took 47 CPU-s with two
  threads beside another worker, 14 CPU-s with one). Results do not depend on it.

To rebalance :data:`SLOW_FIRST`, run with ``PYTEST_TIMELINE=FILE``: each test process appends one
JSON line per test to FILE (worker, its pid, test id, start and end time, CPU seconds of the
process and of its finished children), which shows the CPU each test costs and when each worker
sat idle (the pid ties the processes a test started, in process accounting, to the test).
"""
from __future__ import annotations

import json
import os
import resource
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from _support import BUCKET, DDP_CONFIG, build_once, train_env, write_shapes

ROOT = Path(__file__).resolve().parents[1]

pytest_plugins = ["pytester"]  # tests/test_suite_rules.py runs the rules above on a small suite

# --- the CI rule: a missing required part is a failure, not a skip -------------------------------

#: The start of pytest.importorskip's skip reason.
IMPORT_SKIP = "could not import "


def required_skip(reason: str, environ=os.environ) -> bool:
    """True when a skip with ``reason`` must fail the run: under ``CI=true`` (CI installs every
    extra, ``make install``) a skip for a module that cannot be imported means a broken install,
    which would otherwise hide whole areas of the suite behind one line of "skipped"."""
    return environ.get("CI", "").lower() == "true" and IMPORT_SKIP in str(reason)


def _skip_reason(longrepr) -> str:
    if isinstance(longrepr, tuple) and len(longrepr) == 3:
        return str(longrepr[2])
    return str(longrepr)


def _fail_required_skip(rep) -> None:
    if rep.skipped and not hasattr(rep, "wasxfail") and required_skip(_skip_reason(rep.longrepr)):
        rep.outcome = "failed"
        rep.longrepr = (f"CI=true: {_skip_reason(rep.longrepr)} - a required part of the install is "
                        "missing (make install puts every extra in; run outside CI to skip it)")


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    _fail_required_skip(outcome.get_result())


@pytest.hookimpl(hookwrapper=True)
def pytest_make_collect_report(collector):
    outcome = yield
    _fail_required_skip(outcome.get_result())


# --- one thread per process: xdist's workers keep every core busy ------------------------------

#: Thread-pool sizes every test process (and what it starts) gets, unless already set.
THREAD_CAPS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


#: Dask's housekeeping cadence in every Dask process a test starts (unless the caller's
#: environment sets it): a module's scheduler and workers idle for minutes between its tests,
#: and by default each wakes 50 times a second (the event-loop tick) and samples memory 10 times
#: a second; an idle scheduler, nanny and worker took 2.2 CPU-s per 30 s with the defaults and
#: 0.24 with these. Only monitoring changes: heartbeats, retries and worker deaths do not.
DASK_CALM = {
    "DASK_DISTRIBUTED__ADMIN__TICK__INTERVAL": "1s",
    "DASK_DISTRIBUTED__ADMIN__SYSTEM_MONITOR__INTERVAL": "5s",
    "DASK_DISTRIBUTED__WORKER__MEMORY__MONITOR_INTERVAL": "1s",
    "DASK_DISTRIBUTED__WORKER__PROFILE__ENABLED": "False",
}


def pytest_configure(config):
    for name in THREAD_CAPS:
        os.environ.setdefault(name, "1")
    for name, value in DASK_CALM.items():
        os.environ.setdefault(name, value)
    if not os.environ.get("PYTEST_XDIST_WORKER"):
        _compile_package()
        _rewrite_tests_once(config)


def _compile_package() -> None:
    """Write the package's bytecode once, before any test process starts: the suite starts
    hundreds of ``python -m orgdata`` processes and render workers, and where the environment
    sets ``PYTHONDONTWRITEBYTECODE`` (container images do) none of them would cache what it
    compiles, so each would compile the package again (0.2 CPU-s a process)."""
    import compileall

    compileall.compile_dir(str(ROOT / "orgdata"), quiet=1, workers=1)


def _rewrite_tests_once(config) -> None:
    """Cache pytest's assertion rewriting of the test files once, before any worker starts.

    Every xdist worker imports every test file to collect it, and rewriting their asserts was
    ~7 of the ~13 CPU-s of a worker's collection. pytest reads a cached rewrite (keyed by the
    source's hash) even where ``PYTHONDONTWRITEBYTECODE`` (container images set it) stops it
    from writing one, so the controller writes them. pytest has no public call for this; where
    its private functions have moved, the workers rewrite for themselves, as before."""
    try:
        from _pytest.assertion import assertstate_key
        from _pytest.assertion.rewrite import (PYC_TAIL, _read_pyc, _rewrite_test, _write_pyc, get_cache_dir,
                                               try_makedirs)
    except ImportError:
        return
    if config.getoption("assertmode") != "rewrite" or assertstate_key not in config.stash:
        return
    state = config.stash[assertstate_key]
    here = Path(__file__)  # (a copy of this file that a test runs elsewhere: that folder's files)
    for fn in sorted(here.parent.glob("test_*.py")) + [here]:
        pyc = get_cache_dir(fn) / (fn.name[:-3] + PYC_TAIL)
        if _read_pyc(fn, pyc, state.trace) is None and try_makedirs(pyc.parent):
            source_hash, code = _rewrite_test(fn, config)
            _write_pyc(state, code, source_hash, pyc)


# --- a timeline of the run, for balancing (PYTEST_TIMELINE) -----------------------------------

def _cpu_s() -> float:
    own, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    path = os.environ.get("PYTEST_TIMELINE")
    t0, c0 = time.time(), _cpu_s()
    yield
    if path:
        line = {"worker": os.environ.get("PYTEST_XDIST_WORKER", "main"), "pid": os.getpid(), "test": item.nodeid,
                "start": round(t0, 3), "end": round(time.time(), 3), "cpu_s": round(_cpu_s() - c0, 3)}
        with open(path, "a", encoding="utf-8") as f:
            f.write(json.dumps(line) + "\n")


# --- markers, xdist groups and order ------------------------------------------------------------

#: Fixtures that run Blender: a test using one is a ``blender`` test whatever its file says.
BLENDER_FIXTURES = {"blender_session"}

#: Files whose tests may run on different xdist workers at once: their costly fixtures are
#: session-wide and shared (``build_once``) or per test. Every other file runs on one worker
#: (``xdist_group`` = its name), so its module-scoped fixtures are built once.
SPLIT_FILES = {"test_docs.py"}

#: Files that run on one worker together, in one xdist group: they share a session fixture
#: that ``build_once`` makes, which on two workers at once would keep one of them waiting for
#: the other's build (``ddp_reference``: ~30 s of three torch processes).
SHARED_GROUPS = {"test_train_signals.py": "ddp", "test_model_ddp.py": "ddp"}

#: The slowest work units first, longest first (a grouped file or group is one unit; a test of a
#: file in :data:`SPLIT_FILES` is one unit), so that no long unit starts last and keeps one worker
#: busy after the other has finished (``--no-loadscope-reorder`` keeps this order). The order is
#: the per-unit sums of a 2-worker run's ``--durations`` (``PYTEST_TIMELINE`` gives all of them).
#: An entry is a file name, or a test id's start inside a file of :data:`SPLIT_FILES`. The
#: ``cluster`` group (test_cluster and test_signals_engines) takes the place of its first file.
SLOW_FIRST = [
    "test_installs.py",  # two venvs built side by side: the longest single group
    "test_cluster.py",  # with test_signals_engines.py: the xdist group "cluster"
    "test_docs.py::test_doc_commands_run_as_written[README.md]",
    "test_docs.py::test_doc_commands_run_as_written[docs/format.md]",
    "test_pipeline.py", "test_train_signals.py", "test_model_ddp.py", "test_seams.py", "test_signals.py",
    "test_sandbox.py", "test_s3_write.py", "test_view.py",
    "test_docs.py::test_make_demo",
    "test_disk_full.py", "test_stream.py", "test_s3.py", "test_memcap.py", "test_e2e_objaverse.py",
    "test_containment.py",
    "test_docs.py::test_doc_commands_run_as_written[docs/compose.md]",
    "test_docs.py::test_cluster_doc_plan_numbers_come_from_the_code",
    "test_exit_codes.py", "test_packaging.py", "test_model_train.py", "test_repair.py",
    "test_docs.py::test_doc_commands_run_as_written[docs/cluster.md]",
    "test_user_view.py", "test_lock.py", "test_signals_engines.py",
]


def _slow_rank(item) -> int:
    tid = f"{item.path.name}::{item.name}"
    for i, entry in enumerate(SLOW_FIRST):
        if tid == entry or tid.startswith(entry if "::" in entry else entry + "::"):
            return i
    return len(SLOW_FIRST)


def pytest_collection_modifyitems(config, items):
    for item in items:
        if BLENDER_FIXTURES & set(getattr(item, "fixturenames", ())) and not item.get_closest_marker("blender"):
            item.add_marker(pytest.mark.blender)
        if item.get_closest_marker("xdist_group"):
            continue
        if item.get_closest_marker("cluster"):
            # Local Dask/Ray clusters two at a time would fight for the same cores and Ray's
            # per-machine session folder: one worker runs them all.
            item.add_marker(pytest.mark.xdist_group("cluster"))
        elif item.path.name in SHARED_GROUPS:
            item.add_marker(pytest.mark.xdist_group(SHARED_GROUPS[item.path.name]))
        elif item.path.name not in SPLIT_FILES:
            item.add_marker(pytest.mark.xdist_group(item.path.name))
    items.sort(key=_slow_rank)  # stable: a grouped file stays whole and in order


# --- fixtures -----------------------------------------------------------------------------------

def _build_embree_dataset(base):
    from orgdata.pipeline.run import render_dataset
    from orgdata.spec import load_spec

    write_shapes(base / "assets")
    summary = render_dataset([base / "assets"], base / "ds", load_spec("test"), seed=0, workers=1,
                             renderer="embree", progress=False)
    assert summary.failed == 0 and summary.views == 8


@pytest.fixture(scope="session")
def embree_dataset(tmp_path_factory):
    """A finished 64² dataset (4 procedural objects × 2 views, embree renderer, spec ``test``).

    Session-scoped and shared: copy it (``shutil.copytree``) before changing anything."""
    return build_once(tmp_path_factory, "embree_dataset", _build_embree_dataset) / "ds"


def _build_quickstart(base):
    from orgdata.dataset.reader import Dataset
    from orgdata.dataset.splits import split_of
    from orgdata.geometry.shapes import write_procedural_assets
    from orgdata.pipeline.run import render_dataset
    from orgdata.spec import load_spec
    from orgdata.tools.predictions import PredictionFolder

    meshes = base / "meshes"
    shutil.copytree(ROOT / "orgdata" / "assets" / "demo", meshes)
    write_procedural_assets(meshes / "shapes", 14, seed=3)
    out = base / "out"
    ds = out / "my-dataset"
    s = render_dataset([meshes], ds, load_spec("test").with_overrides(views=2), renderer="embree",
                       progress=False)
    assert s.exit_code == 0
    d = Dataset(ds)
    objs = sorted({o for o, _ in d.keys()})
    assert {split_of(o) for o in objs} == {"train", "val", "test"}  # every split has objects
    r = subprocess.run([sys.executable, "-m", "orgdata", "train", "--data", str(ds), "--config", "tiny",
                        "--out", str(out / "run"), "--steps", "4"],
                       capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stdout + r.stderr
    folder = PredictionFolder(out / "pred", {"path": "ground truth", "sha256": "0" * 64, "step": 0}, 64)
    keys = d.keys()
    with folder.writing(keys):
        for k in keys:
            row = d.get(*k)
            folder.add(k, row.source, row.rgba, row.labels, pictures=False)


@pytest.fixture(scope="session")
def quickstart(tmp_path_factory) -> Path:
    """The README quick start's outputs (``my-dataset/``, ``run/``, ``pred/``; module docstring),
    made once per run."""
    return build_once(tmp_path_factory, "quickstart", _build_quickstart) / "out"


def _build_ddp_reference(base):
    from orgdata.model._testdata import write_shards

    write_shards(base / "data", [f"d-{i}" for i in range(8)], views=2, size=32, row_group_size=4)
    (base / "c.json").write_text(json.dumps(DDP_CONFIG))
    r = subprocess.run([sys.executable, "-m", "orgdata", "train", "--data", str(base / "data"), "--config",
                        str(base / "c.json"), "--out", str(base / "ddp"), "--nproc", "2"], env=train_env(),
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr


@pytest.fixture(scope="session")
def ddp_reference(tmp_path_factory) -> Path:
    """``data/`` (8 objects × 2 views of 32² shards), ``c.json`` (``_support.DDP_CONFIG``) and ``ddp/``,
    the run of ``orgdata train --nproc 2`` (which launches torchrun) to the end: the
    uninterrupted job the DDP tests compare with, made once per run (three torch processes
    each importing torch and transformers: ~28 CPU-s). Read only."""
    return build_once(tmp_path_factory, "ddp_reference", _build_ddp_reference)


@pytest.fixture
def embree_dataset_copy(embree_dataset, tmp_path):
    """A private copy of :func:`embree_dataset` to corrupt."""
    dst = tmp_path / "ds"
    shutil.copytree(embree_dataset, dst)
    return dst


@pytest.fixture(scope="module")
def one_torch_thread():
    """One torch intra-op thread for a module (``pytestmark = pytest.mark.usefixtures(...)``): on a
    shared machine OpenMP threads spin-wait for each other and a tiny training step gets many
    times slower; results do not depend on it."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="session")
def blender_session(tmp_path_factory):
    """One CPU BlenderSession per test process (xdist worker), its log in a temporary folder."""
    pytest.importorskip("bpy")
    from orgdata.blender import BlenderSession

    s = BlenderSession(device="cpu", log_path=str(tmp_path_factory.mktemp("blog") / "blender.log"))
    yield s
    s.close()


@pytest.fixture(scope="session")
def s3_server(tmp_path_factory):
    """A moto S3 server on 127.0.0.1 (a free port) with bucket :data:`BUCKET`, for this process:
    ``{"AWS_...": value}``, the environment that points at it."""
    moto_server = pytest.importorskip("moto.server")
    srv = moto_server.ThreadedMotoServer(ip_address="127.0.0.1", port=0, verbose=False)
    srv.start()
    host, port = srv.get_host_and_port()
    home = tmp_path_factory.mktemp("aws-home")
    env = {"AWS_ENDPOINT_URL": f"http://{host}:{port}", "AWS_ACCESS_KEY_ID": "testing",
           "AWS_SECRET_ACCESS_KEY": "testing", "AWS_DEFAULT_REGION": "us-east-1",
           "AWS_CONFIG_FILE": str(home / "config"), "AWS_SHARED_CREDENTIALS_FILE": str(home / "credentials")}
    import boto3  # (moto's own dependency) creates the bucket

    boto3.client("s3", endpoint_url=env["AWS_ENDPOINT_URL"], aws_access_key_id="testing",
                 aws_secret_access_key="testing", region_name="us-east-1").create_bucket(Bucket=BUCKET)
    try:
        yield env
    finally:
        srv.stop()


@pytest.fixture(scope="module")
def s3(s3_server):
    """The AWS environment of :func:`s3_server` for one module (restored after); yields the
    pyarrow filesystem of ``s3://`` :data:`BUCKET`."""
    from orgdata.dataset import remote

    cleared = ("AWS_ENDPOINT_URL_S3", "AWS_PROFILE")
    saved = {k: os.environ.get(k) for k in list(s3_server) + list(cleared)}
    os.environ.update(s3_server)
    for k in cleared:
        os.environ.pop(k, None)
    try:
        fs, _ = remote.open_location(f"s3://{BUCKET}")
        yield fs
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
