"""The OS sandbox of render workers (job.sandbox, orgdata/sandbox): Landlock confines each worker
to the assets' folders, the Python/Blender installation, the system's read-only paths and its
scratch and dataset folders.

With the pre-flight sanitiser switched off (its test switch), hostile files of every format
that name a canary file outside their folder — OBJ ``mtllib``/``map_Kd``, glTF buffer and image
``uri``, PLY ``TextureFile``, a USD reference, an FBX texture, a .blend image and library, and a
.blend whose Geometry Nodes Import OBJ/STL/PLY/CSV/Text/VDB node reads the canary (a real
OpenVDB file for VDB) or ``/etc/passwd``
— render with real Blender: inotify sees nothing in the canary folder opened, no canary byte is
in the dataset, each object names what was refused, and a plain object beside them renders.
The same files without the sandbox do read the canary (the fixtures are real attacks).
"""
from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import psutil
import pytest
import trimesh
from _shards import shard_rows
from _support import imported_modules
from test_containment import MARKER, _gltf, _obj, _OpenWatch, _png

from orgdata.dataset.records import objects_done
from orgdata.sandbox import landlock, policy
from orgdata.spec import builtin_spec_text, load_spec

SPEC = load_spec("test").with_overrides(views=1)
HERE = Path(__file__).parent


def _confined(code: str, read: list[str], write: list[str]) -> subprocess.CompletedProcess:
    """Run ``code`` in a fresh Python confined to the Python installation, the system paths and
    ``read``/``write``."""
    head = ("import sys\nfrom orgdata.sandbox import landlock, policy\n"
            f"plan = policy.SandboxPlan('required', {tuple(read)!r}, {tuple(write)!r})\n"
            f"landlock.restrict(policy.worker_ruleset(plan, {write[0]!r}))\n")
    return subprocess.run([sys.executable, "-c", head + code], capture_output=True, text=True,
                          timeout=120, cwd="/")


def test_this_kernel_has_landlock():
    assert landlock.abi_version() >= 1
    assert landlock.abi_version() == int(os.environ.get("ORGDATA_SANDBOX_FAKE_ABI") or landlock.abi_version())


def test_confined_process_reads_only_what_it_may(tmp_path):
    allowed, other, scratch = tmp_path / "asset", tmp_path / "other", tmp_path / "scratch"
    for d in (allowed, other, scratch):
        d.mkdir()
    (allowed / "a.txt").write_text("inside")
    (other / "b.txt").write_text("canary")
    code = """
import os
def can(f, *a):
    try:
        f(*a)
        return "ok"
    except PermissionError:
        return "denied"
print(open(sys.argv[1] if len(sys.argv) > 1 else %r).read())
print(can(lambda: open(%r).read()))
print(can(lambda: open("/etc/passwd").read()))
print(can(lambda: open(%r, "w").write("x")))
print(can(lambda: open(%r, "w").write("x")))
print(can(lambda: open("/dev/null", "w").write("x")))
import numpy
print("numpy", numpy.__name__)
""" % (str(allowed / "a.txt"), str(other / "b.txt"), str(scratch / "w.txt"), str(allowed / "w.txt"))
    r = _confined(code, [str(allowed)], [str(scratch)])
    assert r.returncode == 0, r.stderr
    assert r.stdout.split("\n")[:7] == ["inside", "denied", "denied", "ok", "denied", "ok", "numpy numpy"]
    assert (scratch / "w.txt").read_text() == "x" and not (allowed / "w.txt").exists()


def test_threads_started_before_are_confined_too(tmp_path):
    """Blender's threads exist before a worker confines itself (ABI ≥ 8 confines them all)."""
    if landlock.abi_version() < 8:
        pytest.skip("this kernel confines the calling thread only (Landlock ABI < 8)")
    (tmp_path / "canary.txt").write_text("canary")
    scratch = tmp_path / "s"
    scratch.mkdir()
    seen: dict = {}
    go = threading.Event()

    def reader():
        go.wait()
        try:
            seen["r"] = open(tmp_path / "canary.txt").read()
        except PermissionError:
            seen["r"] = "denied"

    code = f"""
import threading
seen, go = {{}}, threading.Event()
def reader():
    go.wait()
    try:
        seen["r"] = open({str(tmp_path / 'canary.txt')!r}).read()
    except PermissionError:
        seen["r"] = "denied"
"""
    # the thread must exist before restrict(): start it in the child before the ruleset
    r = subprocess.run([sys.executable, "-c", code + f"""
t = threading.Thread(target=reader); t.start()
from orgdata.sandbox import landlock, policy
plan = policy.SandboxPlan('required', (), ({str(scratch)!r},))
landlock.restrict(policy.worker_ruleset(plan, {str(scratch)!r}))
go.set(); t.join(); print(seen["r"])
"""], capture_output=True, text=True, timeout=120, cwd="/")
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "denied"


def test_corpus_roots_are_the_assets_folders(tmp_path):
    a, b = tmp_path / "c" / "a", tmp_path / "c" / "a" / "sub"
    b.mkdir(parents=True)
    (tmp_path / "elsewhere").mkdir()
    (b / "x.obj").write_text("")
    (a / "y.obj").write_text("")
    (tmp_path / "c" / "link.obj").symlink_to(tmp_path / "elsewhere" / "t.obj")
    roots = policy.corpus_roots([b / "x.obj", a / "y.obj", tmp_path / "c" / "link.obj", "s3://bucket/k.glb"])
    assert roots == sorted([str(tmp_path / "c"), str(tmp_path / "elsewhere")])
    many = [tmp_path / "m" / f"d{i}" / "x.obj" for i in range(10)]
    assert policy.corpus_roots(many, max_roots=4) == [str(tmp_path / "m")]


def _spec_file(tmp_path: Path, mode: str) -> Path:
    text = builtin_spec_text("test").replace('sandbox = "auto"', f'sandbox = "{mode}"')
    assert f'sandbox = "{mode}"' in text
    p = tmp_path / f"spec_{mode}.toml"
    p.write_text(text)
    return p


@pytest.fixture
def one_box(tmp_path):
    src = tmp_path / "in"
    src.mkdir()
    trimesh.creation.box().export(src / "box.obj")
    return src


def test_required_without_landlock_is_a_setup_error(tmp_path, one_box):
    env = {**os.environ, "ORGDATA_SANDBOX_FAKE_ABI": "0"}
    cmd = [sys.executable, "-m", "orgdata", "render", str(one_box), "--out", str(tmp_path / "ds"),
           "--renderer", "embree", "--quiet", "--spec"]
    r = subprocess.run(cmd + [str(_spec_file(tmp_path, "required"))], capture_output=True, text=True,
                       env=env, timeout=300)
    assert r.returncode == 2, r.stderr
    err = [x for x in r.stderr.splitlines() if x.strip()]
    assert err[0].startswith("Error: job.sandbox = \"required\", but this kernel offers no Landlock"), err
    assert "Traceback" not in r.stderr
    assert not (tmp_path / "ds" / "shards").exists() or not list((tmp_path / "ds" / "shards").iterdir())
    # auto on the same kernel: said once, and the run renders
    r = subprocess.run(cmd + [str(_spec_file(tmp_path, "auto"))], capture_output=True, text=True,
                       env=env, timeout=300)
    assert r.returncode == 0, r.stderr
    assert r.stderr.count("containment of the assets rests on the pre-flight sanitiser alone") == 1, r.stderr


# --------------------------------------------------------------------------------------------
_CANARY_USD = f"""#usda 1.0
(
    doc = "{MARKER.decode()}"
)
def Mesh "Canary"
{{
    int[] faceVertexCounts = [3]
    int[] faceVertexIndices = [0, 1, 2]
    point3f[] points = [(0, 0, 0), (4, 0, 0), (0, 4, 4)]
}}
"""

_REF_USD = """#usda 1.0
(
    defaultPrim = "World"
    upAxis = "Z"
)
def Xform "World"
{{
    def Mesh "Box"
    {{
        int[] faceVertexCounts = [4, 4, 4, 4, 4, 4]
        int[] faceVertexIndices = [0, 1, 3, 2, 2, 3, 7, 6, 6, 7, 5, 4, 4, 5, 1, 0, 2, 6, 4, 0, 7, 3, 1, 5]
        point3f[] points = [(-0.5, -0.5, 0), (-0.5, -0.5, 1), (-0.5, 0.5, 0), (-0.5, 0.5, 1), (0.5, -0.5, 0), (0.5, -0.5, 1), (0.5, 0.5, 0), (0.5, 0.5, 1)]
    }}
    def "Ref" (
        prepend references = @{path}@
    )
    {{
    }}
}}
"""

#: Blender-made files (tests/_sandbox_fixtures.py): folder → the canary file each names.
BLENDER_MADE = {"fbx_texture/box.fbx": "canary.png", "blend_image/scene.blend": "canary.png",
                "blend_library/scene.blend": "canary.blend", "gn_obj/scene.blend": "box.obj",
                "gn_stl/scene.blend": "box.stl", "gn_ply/scene.blend": "box.ply",
                "gn_csv/scene.blend": "points.csv", "gn_text/scene.blend": "canary.txt",
                "gn_vdb/scene.blend": "canary.vdb"}


@pytest.fixture(scope="module")
def hostile(tmp_path_factory):
    """(input root, canary folder): one folder per hostile file, plus a plain box."""
    tmp = tmp_path_factory.mktemp("sandbox")
    outside, src = tmp / "outside", tmp / "in"
    outside.mkdir()
    c = outside.resolve()
    _png(c / "canary.png", (0, 255, 0))
    big = trimesh.creation.box(extents=(3, 3, 3))
    (c / "box.obj").write_text(big.export(file_type="obj") + f"# {MARKER.decode()}\n")
    big.export(c / "box.stl")
    (c / "box.ply").write_text(big.export(file_type="ply", encoding="ascii").decode().replace(
        "format ascii 1.0\n", f"format ascii 1.0\ncomment {MARKER.decode()}\n", 1))
    (c / "points.csv").write_text("x,y,z\n" + "".join(f"{i},{i},{i}\n" for i in range(5)))
    (c / "canary.txt").write_text(MARKER.decode() + "\n")
    (c / "canary.mtl").write_text(f"newmtl m\nKd 0 1 0\nmap_Kd {c / 'canary.png'}\n# {MARKER.decode()}\n")
    col = np.tile(np.array([0, 1, 0, 1], np.float32), (8, 1))
    (c / "canary.bin").write_bytes(col.tobytes() + MARKER)
    (c / "canary.usda").write_text(_CANARY_USD)
    _obj(src / "obj_mtllib", "../../outside/canary.mtl")  # (Blender reads mtllib as relative only)
    _obj(src / "obj_map", "box.mtl", f"newmtl m\nKd 0.8 0.8 0.8\nmap_Kd {c / 'canary.png'}\n")
    _gltf(src / "gltf_buffer", color_uri=str(c / "canary.bin"))
    _gltf(src / "gltf_image", image_uri=str(c / "canary.png"))
    (src / "ply_texture").mkdir()
    ply = trimesh.creation.box().export(file_type="ply", encoding="ascii").decode()
    (src / "ply_texture" / "box.ply").write_text(
        ply.replace("format ascii 1.0\n", f"format ascii 1.0\ncomment TextureFile {c / 'canary.png'}\n", 1))
    (src / "usd_reference").mkdir()
    (src / "usd_reference" / "scene.usda").write_text(_REF_USD.format(path=c / "canary.usda"))
    (src / "plain").mkdir()
    trimesh.creation.box().export(src / "plain" / "box.obj")
    r = subprocess.run([sys.executable, str(HERE / "_sandbox_fixtures.py"), str(c), str(src)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    # a Geometry Nodes Import Text node that reads /etc/passwd (the first line became geometry)
    text = (src / "gn_text" / "scene.blend").read_bytes()
    assert text.count(str(c / "canary.txt").encode()) == 1
    (src / "gn_passwd").mkdir()
    pad = str(c / "canary.txt").encode()
    (src / "gn_passwd" / "scene.blend").write_bytes(text.replace(pad, b"/etc/passwd".ljust(len(pad), b"\0")))
    return src, outside


def _run(src: Path, out: Path, sandbox: str, monkeypatch):
    from orgdata.pipeline.run import render_dataset

    monkeypatch.setenv("ORGDATA_TEST_NO_SANITISER", "1")
    spec = dataclasses.replace(SPEC, image=dataclasses.replace(SPEC.image, width=32, height=32),
                               job=dataclasses.replace(SPEC.job, sandbox=sandbox))
    return render_dataset([src], out, spec, seed=0, workers=1, renderer="blender", progress=False)


@pytest.mark.blender
def test_no_format_and_no_node_reads_outside_its_folder(hostile, tmp_path, monkeypatch):
    src, outside = hostile
    watch = _OpenWatch(outside)
    try:
        s = _run(src, tmp_path / "ds", "required", monkeypatch)
        events = watch.events()
    finally:
        watch.close()
    assert events == [], f"files in the canary folder were opened: {events}"
    assert s.exit_code in (0, 1)
    m = json.loads((tmp_path / "ds" / "manifest.json").read_text())
    failures = {f["object_id"]: f for f in m["failures"]}
    rows = shard_rows(tmp_path / "ds")
    warns = {oid: list(r["warnings"] or []) for (oid, _), r in rows.items()}
    assert "plain/box.obj" in objects_done(tmp_path / "ds") and not warns["plain/box.obj"]
    # a glTF buffer is the geometry's own data: refused, the object fails naming the path
    assert failures["gltf_buffer/box.gltf"]["class"] == "input", failures
    assert str(outside.resolve() / "canary.bin") in failures["gltf_buffer/box.gltf"]["reason"]
    assert set(failures) == {"gltf_buffer/box.gltf"}, failures
    # every other object rendered, and says which file it named was not read
    for oid, name in {**BLENDER_MADE, "obj_mtllib/box.obj": "canary.mtl", "obj_map/box.obj": "canary.png",
                      "gltf_image/box.gltf": "canary.png", "usd_reference/scene.usda": "canary.usda"}.items():
        assert oid in objects_done(tmp_path / "ds"), (oid, failures.get(oid))
        refused = [w for w in warns[oid] if w.startswith("reference-outside: ") and "job.sandbox" in w]
        assert any(str(outside.resolve() / name) in w or str(outside.resolve()) in w for w in refused), (oid, warns[oid])
    assert any("/etc/passwd" in w for w in warns["gn_passwd/scene.blend"]), warns["gn_passwd/scene.blend"]
    # what the nodes would have added is not there: each is the file's own unit cube
    for oid in ("gn_obj", "gn_stl", "gn_ply", "gn_csv", "gn_text", "gn_passwd"):
        assert rows[(f"{oid}/scene.blend", 0)]["triangles"] == 12, oid
    for p in (tmp_path / "ds").rglob("*"):
        if p.is_file():
            assert MARKER not in p.read_bytes(), p


@pytest.mark.blender
def test_without_the_sandbox_the_same_files_read_the_canary(hostile, tmp_path, monkeypatch):
    """The control: the fixtures above are real attacks (sanitiser off, sandbox off)."""
    src, outside = hostile
    import shutil

    sub = src.parent / "in_control"  # beside the input root: the same relative paths out
    shutil.rmtree(sub, ignore_errors=True)
    for d in ("gn_obj", "gn_vdb", "blend_library", "obj_mtllib"):
        shutil.copytree(src / d, sub / d)
    watch = _OpenWatch(outside)
    try:
        _run(sub, tmp_path / "ds", "off", monkeypatch)
        events = watch.events()
    finally:
        watch.close()
    opened = {e.split(" ", 1)[1] for e in events if e.startswith("open ")}
    assert {"box.obj", "canary.vdb", "canary.blend", "canary.mtl"} <= opened, events


@pytest.mark.blender
def test_killed_workers_leave_nothing_in_tmpdir(tmp_path):
    """Blender's own blender_XXXXXX folder, the session's and the worker's scratch: all inside
    one run folder the driver removes, also when workers die (SIGSEGV) mid-object; and the
    CUEW/HIPEW warnings Cycles prints on a machine without those drivers stay in the logs."""
    from orgdata.geometry.shapes import write_procedural_assets

    write_procedural_assets(tmp_path / "in", 4, seed=3)
    ids = sorted(p.relative_to(tmp_path / "in").as_posix() for p in (tmp_path / "in").rglob("*.*"))
    tmpdir = tmp_path / "tmp"
    tmpdir.mkdir()
    for mode in ("auto", "off"):
        env = {**os.environ, "TMPDIR": str(tmpdir), "ORGDATA_FAULT_INJECT": f"crash:{ids[0]},crash:{ids[1]}"}
        r = subprocess.run([sys.executable, "-m", "orgdata", "render", str(tmp_path / "in"), "--out",
                            str(tmp_path / f"ds_{mode}"), "--spec", str(_spec_file(tmp_path, mode)),
                            "--views", "1", "--workers", "2", "--quiet"],
                           capture_output=True, text=True, env=env, timeout=600)
        assert r.returncode == 1, r.stderr  # the two crashed objects are failures
        m = json.loads((tmp_path / f"ds_{mode}" / "manifest.json").read_text())
        assert sorted(f["object_id"] for f in m["failures"] if f["class"] == "crash") == ids[:2], m["failures"]
        said = r.stdout + r.stderr  # (Cycles writes to the worker's stdout)
        assert "CUEW" not in said and "HIPEW" not in said, said
        left = sorted(p.relative_to(tmpdir).as_posix() for p in tmpdir.rglob("*"))
        assert left == [], (mode, left)
    # a run without crashes, textured meshes: the worker that did not run the probe renders too
    import shutil

    for name in ("spot.obj", "penguin.obj"):
        (tmp_path / "plain").mkdir(exist_ok=True)
        shutil.copy(HERE / "assets" / name, tmp_path / "plain" / name)
    # (with Python's import log: a Blender worker's start-up loads neither pandas, which pyarrow
    # probes for, nor scipy.ndimage, ~0.3 CPU-s each; orgdata.dataset.quality does the morphology)
    r = subprocess.run([sys.executable, "-m", "orgdata", "render", str(tmp_path / "plain"), "--out",
                        str(tmp_path / "ds_plain"), "--spec", str(_spec_file(tmp_path, "off")),
                        "--views", "1", "--workers", "2", "--quiet"],
                       capture_output=True, text=True, timeout=600,
                       env={**os.environ, "TMPDIR": str(tmpdir), "PYTHONPROFILEIMPORTTIME": "1"})
    assert r.returncode == 0, r.stderr
    said = r.stdout + r.stderr
    assert "CUEW" not in said and "HIPEW" not in said, said
    imported = imported_modules(r.stderr)
    assert "bpy" in imported and "orgdata.pipeline.worker" in imported  # the workers' log is there
    assert not [m for m in imported if m.startswith(("pandas.", "scipy.ndimage"))]


def test_the_driver_never_confines_itself(tmp_path, one_box):
    """A run publishes its policy to its workers; the driver process (which may run an object
    in-process afterwards, as tests and the cluster backends do) stays unconfined."""
    code = f"""
from orgdata.sandbox import policy
policy.arrange("required", "loky", [{str(one_box / 'box.obj')!r}], [{str(tmp_path)!r}])
assert policy.confine_from_env() is None and policy.active() is None
print(len(open("/etc/passwd").read()) > 0)
"""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and r.stdout.strip() == "True", r.stderr


def test_an_engine_workers_confined_child_ends_with_it(tmp_path, one_box):
    """A Dask nanny or Ray raylet ends its worker with SIGKILL (no ``atexit`` runs): the
    worker's confined render child must end too, not live on orphaned (it held the driver's
    pipes, so a killed run's caller waited for ever, and its folders)."""
    code = f"""
import os, sys
from orgdata.sandbox import policy
policy.arrange("required", "dask", [{str(one_box / 'box.obj')!r}], [{str(tmp_path)!r}])
pol = policy.for_engine()
os.environ[policy._DRIVER_ENV] = ""  # from here on this process stands for an engine worker
print(policy.engine_call(pol, os.getpid), flush=True)
sys.stdin.read()
"""
    p = subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        child = int(p.stdout.readline())
        assert psutil.Process(child).ppid() == p.pid
        p.kill()
        p.wait(timeout=30)
        try:
            psutil.Process(child).wait(timeout=10)
        except psutil.NoSuchProcess:
            pass
        assert not psutil.pid_exists(child) or psutil.Process(child).status() == psutil.STATUS_ZOMBIE
    finally:
        p.kill()


def test_a_finished_run_leaves_no_policy_for_later_processes(tmp_path, one_box):
    """The policy reaches the run's own workers only: once ``render_dataset`` returns, nothing
    the driver starts later (a ``dask worker``, a tool's subprocess) inherits it and confines
    itself to an old run's folders (a later Dask run here was refused its own output)."""
    from orgdata.pipeline.run import render_dataset

    s = render_dataset([one_box], tmp_path / "ds", load_spec("test"), renderer="embree", progress=False)
    assert s.failed == 0 and s.done == 1
    left = sorted(k for k in os.environ if k.startswith(policy.ENV))
    assert not left, left
    child = subprocess.run([sys.executable, "-c", "import os; print(os.environ.get('ORGDATA_SANDBOX', ''))"],
                           capture_output=True, text=True, timeout=60)
    assert child.stdout.strip() == ""


@pytest.fixture(scope="module")
def hostile_small(tmp_path_factory):
    """(input root, canary folder): three hostile files that need no Blender to write (an OBJ
    ``mtllib`` up and out, glTF buffer and image URIs at the canary) and a plain box."""
    tmp = tmp_path_factory.mktemp("sandbox_engines")
    outside, src = tmp / "outside", tmp / "in"
    outside.mkdir()
    c = outside.resolve()
    _png(c / "canary.png", (0, 255, 0))
    (c / "canary.mtl").write_text(f"newmtl m\nKd 0 1 0\nmap_Kd {c / 'canary.png'}\n# {MARKER.decode()}\n")
    col = np.tile(np.array([0, 1, 0, 1], np.float32), (8, 1))
    (c / "canary.bin").write_bytes(col.tobytes() + MARKER)
    _obj(src / "obj_mtllib", "../../outside/canary.mtl")
    _gltf(src / "gltf_buffer", color_uri=str(c / "canary.bin"))
    _gltf(src / "gltf_image", image_uri=str(c / "canary.png"))
    (src / "plain").mkdir()
    trimesh.creation.box().export(src / "plain" / "box.obj")
    return src, outside


@pytest.mark.blender
@pytest.mark.cluster
@pytest.mark.parametrize("backend", ["dask", "ray"])
def test_dask_and_ray_workers_render_confined(hostile_small, tmp_path, monkeypatch, backend):
    """``required`` under a local Dask cluster and a local Ray instance (127.0.0.1): each task
    renders in a confined child of the engine's worker, so with the sanitiser off a hostile file
    still opens nothing outside its folder, and the engine's worker itself stays unconfined."""
    pytest.importorskip("distributed" if backend == "dask" else "ray")
    from orgdata.pipeline import backends
    from orgdata.pipeline.run import render_dataset

    src, outside = hostile_small
    monkeypatch.setenv("ORGDATA_TEST_NO_SANITISER", "1")  # (inherited by the engine's workers)
    spec = dataclasses.replace(SPEC, image=dataclasses.replace(SPEC.image, width=32, height=32),
                               job=dataclasses.replace(SPEC.job, sandbox="required"))
    backends.shutdown()
    watch = _OpenWatch(outside)
    try:
        s = render_dataset([src], tmp_path / "ds", spec, seed=0, workers=1, renderer="blender",
                           backend=backend, progress=False)
        events = watch.events()
    finally:
        watch.close()
        if backend == "dask":
            backends.shutdown()
        else:
            import ray

            ray.shutdown()
    assert events == [], f"files in the canary folder were opened: {events}"
    m = json.loads((tmp_path / "ds" / "manifest.json").read_text())
    failures = {f["object_id"]: f for f in m["failures"]}
    assert set(failures) == {"gltf_buffer/box.gltf"}, failures
    assert failures["gltf_buffer/box.gltf"]["class"] == "input"
    assert str(outside.resolve() / "canary.bin") in failures["gltf_buffer/box.gltf"]["reason"]
    warns = {oid: list(r["warnings"] or []) for (oid, _), r in shard_rows(tmp_path / "ds").items()}
    assert sorted(warns) == ["gltf_image/box.gltf", "obj_mtllib/box.obj", "plain/box.obj"]
    assert not warns["plain/box.obj"]
    for oid, name in {"obj_mtllib/box.obj": "canary.mtl", "gltf_image/box.gltf": "canary.png"}.items():
        assert any(str(outside.resolve() / name) in w and "job.sandbox" in w for w in warns[oid]), (oid, warns[oid])
    # the objects rendered in a child process of the engine's worker, never in this driver
    pids = {r.pid for r in s.results}
    assert os.getpid() not in pids and len(pids) >= 1
    for p in (tmp_path / "ds").rglob("*"):
        if p.is_file():
            assert MARKER not in p.read_bytes(), p


@pytest.mark.blender
@pytest.mark.parametrize("named", ["absolute", "relative"])
def test_an_import_text_node_on_a_huge_file_fails_fast_as_input(hostile, tmp_path, named):
    """Import Text → String to Curves → Fill Curve of a huge file inside the asset's folder
    would evaluate until job.timeout_s: its size is judged before evaluation, and the object is
    an ``input`` failure naming the node, the file and the budget (sanitiser on, as users run).
    ``relative``: the node names ``//t.txt``, beside the .blend, which pre-flight's sanitised
    copy does not hold: the file judged is the one the node is pointed at, the asset's own."""
    from orgdata.blender.evaluated import node_file_budget
    from orgdata.meshes import Limits
    from orgdata.pipeline.run import render_dataset

    src, outside = hostile
    import shutil

    top = src.parent / named[0]
    shutil.rmtree(top, ignore_errors=True)
    folder = top / "g"  # (a path no longer than the canary's, which it replaces)
    folder.mkdir(parents=True)
    big = folder / "t.txt"
    with open(big, "wb") as f:  # 256 KB of text, then a sparse GiB
        f.write(b"ORG " * 65536)
        f.truncate(1 << 30)
    text = (src / "gn_text" / "scene.blend").read_bytes()
    old = str(outside.resolve() / "canary.txt").encode()
    assert len(str(big).encode()) <= len(old) and text.count(old) == 1
    path = str(big) if named == "absolute" else "//t.txt"
    (folder / "scene.blend").write_bytes(text.replace(old, path.encode().ljust(len(old), b"\0")))
    spec = dataclasses.replace(SPEC, image=dataclasses.replace(SPEC.image, width=32, height=32),
                               job=dataclasses.replace(SPEC.job, timeout_s=90.0))
    s = render_dataset([top], tmp_path / "ds", spec, seed=0, workers=1, renderer="blender",
                       progress=False)
    assert s.failed == 1
    m = json.loads((tmp_path / "ds" / "manifest.json").read_text())
    [f] = m["failures"]
    budget = node_file_budget("GeometryNodeImportText", Limits.from_job(spec.job))
    assert budget < (1 << 30)
    assert f["class"] == "input", f
    for part in ("GeometryNodeImportText", str(big), f"{1 << 30:,} bytes", f"budget of {budget:,} bytes"):
        assert part in f["reason"], (part, f["reason"])


def _strace_calls(log: Path) -> list[str]:
    """The lines of an ``strace -f`` log with each call whole: a call that another process
    interrupted is printed in two lines (``PID openat(... <unfinished ...>`` and later
    ``PID <... openat resumed>) = 3</path>``), which are joined here by pid, so that a busy
    machine's interleaving hides no open from the checks."""
    import re

    resumed = re.compile(r"^(\d+) +<\.\.\. \w+ resumed>(.*)$")
    heads: dict[str, str] = {}
    out = []
    for line in log.read_text(errors="replace").splitlines():
        if line.endswith(" <unfinished ...>"):
            heads[line.split(" ", 1)[0]] = line[: -len(" <unfinished ...>")]
            continue
        m = resumed.match(line)
        if m and m.group(1) in heads:
            line = heads.pop(m.group(1)) + m.group(2)
        out.append(line)
    return out


def _strace_opens(log: Path) -> list[tuple[bool, str]]:
    """(a folder?, absolute path) of every open/openat/openat2 in an ``strace -f -y`` log that
    returned a file descriptor (a refused or missing file is not a read); the path is the
    kernel's own for the new descriptor (``= 5</abs/path>``), whatever the call's arguments."""
    import re

    pat = re.compile(r'^\d+ +(?:open|openat|openat2)\(.*\) += \d+<(.*)>$')  # (a resumed call is padded)
    out = []
    for line in _strace_calls(log):
        m = pat.match(line)
        if m:
            out.append(("O_DIRECTORY" in line, m.group(1)))
    return out


def test_strace_calls_joins_a_call_another_process_interrupted(tmp_path):
    log = tmp_path / "strace.log"
    log.write_text('11 openat(AT_FDCWD, "/a/x", O_RDONLY|O_CLOEXEC <unfinished ...>\n'
                   '12 openat(AT_FDCWD, "/b/y", O_RDONLY) = 4</b/y>\n'
                   '11 <... openat resumed>) = -1 EACCES (Permission denied)\n'
                   '12 openat(AT_FDCWD, "/c", O_RDONLY|O_DIRECTORY <unfinished ...>\n'
                   '12 <... openat resumed>)             = 5</c>\n')
    assert _strace_calls(log) == ['12 openat(AT_FDCWD, "/b/y", O_RDONLY) = 4</b/y>',
                                  '11 openat(AT_FDCWD, "/a/x", O_RDONLY|O_CLOEXEC) = -1 EACCES (Permission denied)',
                                  '12 openat(AT_FDCWD, "/c", O_RDONLY|O_DIRECTORY)             = 5</c>']
    assert _strace_opens(log) == [(False, "/b/y"), (True, "/c")]


@pytest.mark.blender
@pytest.mark.slow
def test_strace_sees_nothing_opened_outside_the_allowed_roots(hostile, tmp_path):
    """The issue's check, done by the kernel's own record: ``orgdata render`` of a folder of
    hostile and sound files (sanitiser off, ``job.sandbox = required``) under ``strace -f``;
    every file any of its processes (driver, pool, workers) opened lies in an allowed root
    (folders above one may be listed) —
    the asset folders, the Python/bpy installation and orgdata, system libraries and data
    (``/usr``, ``/lib*``, ``/proc``, ``/sys``, ``/dev``, the few ``/etc`` files of
    :data:`orgdata.sandbox.policy.ETC_READ`), the run's TMPDIR (scratch), the output and the
    spec — and the canary folder shows up only as refused (EACCES) opens."""
    import shutil

    strace = shutil.which("strace")
    assert strace, "strace is installed by .ci/run"
    src, outside = hostile
    root = src.parent / "in_strace"  # beside the input root: the same ../.. paths out
    shutil.rmtree(root, ignore_errors=True)
    for d in ("obj_mtllib", "gltf_buffer", "gltf_image", "usd_reference", "blend_library", "gn_obj",
              "gn_vdb", "gn_passwd", "plain"):
        shutil.copytree(src / d, root / d)
    tmpdir, out, log = tmp_path / "tmp", tmp_path / "ds", tmp_path / "strace.log"
    tmpdir.mkdir()
    env = {**os.environ, "TMPDIR": str(tmpdir), "ORGDATA_TEST_NO_SANITISER": "1"}
    cmd = [strace, "-f", "-y", "-qq", "--seccomp-bpf", "-e", "trace=open,openat,openat2", "-o", str(log),
           sys.executable, "-m", "orgdata", "render", str(root), "--out", str(out), "--spec",
           str(_spec_file(tmp_path, "required")), "--views", "1",
           "--workers", "1", "--quiet"]
    r = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600, cwd=str(tmp_path))
    assert r.returncode in (0, 1), r.stderr[-3000:]
    m = json.loads((out / "manifest.json").read_text())
    assert [f["object_id"] for f in m["failures"]] == ["gltf_buffer/box.gltf"], m["failures"]
    assert len(objects_done(out)) == 8 == m["objects_done_count"]
    import site

    import orgdata

    etc = tuple(f"/etc/{x}" for x in policy.ETC_READ)
    allowed = [str(root), str(tmpdir), str(out), str(tmp_path / "spec_required.toml"),
               sys.prefix, sys.base_prefix, *site.getsitepackages(),
               *[p for p in sys.path if p.endswith("site-packages")],  # (a venv on top of another)
               os.path.dirname(os.path.realpath(sys.executable)),
               str(Path(orgdata.__file__).resolve().parents[1]),  # orgdata (and render_specs) itself
               *policy.SYSTEM_READ, "/dev", *etc,
               "/etc/locale.alias"]  # (what /usr/share/locale/locale.alias links to)
    allowed = [os.path.realpath(a) for a in allowed] + [os.path.abspath(a) for a in allowed]

    def inside(p: str) -> bool:
        return any(p == a or p.startswith(a.rstrip("/") + "/") for a in allowed)

    opens = _strace_opens(log)
    assert len(opens) > 1000  # the trace saw the processes' real work

    def ancestor(p: str) -> bool:  # a folder above an allowed root (listed, not read)
        return any(a == p or a.startswith(p.rstrip("/") + "/") for a in allowed)

    outside_roots = sorted({p for is_dir, p in opens if not inside(p) and not (is_dir and ancestor(p))})
    assert outside_roots == [], outside_roots
    canary = str(outside.resolve())
    refused = {ln.split('"')[1] for ln in _strace_calls(log) if "EACCES" in ln and '"' in ln}
    for name in ("canary.blend", "canary.vdb", "canary.mtl", "canary.usda", "canary.png", "box.obj"):
        assert f"{canary}/{name}" in refused, name  # tried, and refused by the kernel
    assert "/etc/passwd" not in {p for _, p in opens}
    assert not any(p.startswith(canary) for _, p in opens)
