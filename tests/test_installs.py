"""The package installs where its users are, from the registry, the way they install it:

- a trainer's machine: Python 3.11, numpy 2, ``orgdata[train]`` without bpy (its own torch already
  there, which the range keeps; no transformers: the encoder is orgdata's own) trains a few steps,
  predicts and evaluates a dataset rendered by the main environment;
- an analysis machine: Python 3.12, numpy 2, neither bpy nor torch, runs validate, stats, qc,
  reconstruct, shadow, compose and export on it, and `render` says in one line why Blender is
  not there (exit 2) while ``--renderer embree`` renders.

Both environments install the wheel that ``pip wheel`` builds once from a clean copy of the
checkout (``pip install WHEEL[extras]``, non-editable: what a registry serves), side by side; the
install times are printed (``pytest -s``) for the docs. pip runs with ``--no-compile``: byte-compiling
torch, scipy and pyarrow was half of the install's CPU time, and Python compiles what it imports —
and caches it, as on a user's machine: the environments' processes run without
``PYTHONDONTWRITEBYTECODE`` (which a container image may set), so the first import of numpy,
pyarrow or orgdata writes their bytecode and the later processes read it (a 2-step training took 12
CPU-s without the cache, 4.5 with it)."""
from __future__ import annotations

import json
import os
import re
import shlex
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from _support import clean_copy

ROOT = Path(__file__).resolve().parents[1]


def interpreter(version: str) -> str | None:
    """A working ``python<version>``: on PATH, or a pyenv build (its shim may not be active)."""
    import glob

    cands = [shutil.which(f"python{version}")] + sorted(glob.glob(
        os.path.expanduser(f"~/.pyenv/versions/{version}.*/bin/python{version}")), reverse=True)
    for c in filter(None, cands):
        r = subprocess.run([c, "-c", "import sys, venv; print('%d.%d' % sys.version_info[:2])"],
                           capture_output=True, text=True)
        if r.returncode == 0 and r.stdout.strip() == version:
            return c
    return None


#: The trainer's own torch: the CPU build of this suite's environment; `orgdata[train]` must keep it.
TORCH = "2.13.0+cpu"
#: A row of the quick-start dataset (the demo's textured cow).
ROW = "spot/spot.obj:0"

pytestmark = [pytest.mark.slow, pytest.mark.timeout(1800)]


def _venv_env() -> dict[str, str]:
    """The environment of the venvs' processes: no ``PYTHONPATH`` (a checkout there reads as
    installed) and bytecode cached as a user's machine caches it (see the module docstring)."""
    return {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONDONTWRITEBYTECODE")}


def _run(args, **kw):
    return subprocess.run([str(a) for a in args], capture_output=True, text=True, **kw)


def _preinstalled_torch(where: Path) -> str:
    """A shell command that gives the venv at ``where`` a torch of its own before pip runs, as a
    trainer's image has one: this environment's torch (its packages and metadata), linked in.
    Unpacking the 0.7 GB wheel again (and byte-compiling it at the first import) tested nothing
    of orgdata; what the test needs is pip finding a torch that satisfies the range and keeping it."""
    import importlib.metadata
    import importlib.util

    assert importlib.metadata.version("torch") == TORCH  # (found, not imported: seconds)
    site = Path(importlib.util.find_spec("torch").origin).parents[1]
    parts = [site / n for n in ("torch", "torchgen", "functorch", f"torch-{TORCH}.dist-info")]
    assert all(p.exists() for p in parts), parts
    return f"ln -s {' '.join(map(str, parts))} {where}/lib/python3.11/site-packages/"


def _pip(where: Path) -> list[str]:
    """The pip command that works on the venv at ``where``: this environment's pip, run by the
    venv's interpreter (``pip --python``: the resolver and installer of the pip a user would
    have there). The venvs are made without pip of their own: ensurepip installing pip into
    each took ~5 CPU-s a venv and tested nothing of orgdata."""
    return [sys.executable, "-m", "pip", "--python", f"{where}/bin/python"]


def _make_venv(python: str, where: Path, steps: list[list[str]], before=None) -> subprocess.Popen:
    """Start creating a venv at ``where`` and running ``pip install`` steps in it (a shell chain);
    ``before(where)``: a shell command run between the two."""
    pip = shlex.join([*_pip(where), "install", "-q", "--no-input", "--no-compile"])
    chain = ([f"{python} -m venv --without-pip {where}"] + ([before(where)] if before else [])
             + [f"{pip} {' '.join(s)}" for s in steps])
    return subprocess.Popen(["bash", "-c", " && ".join(chain)], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, env=_venv_env())


def _wheel(src: Path, out: Path) -> Path:
    """The orgdata wheel of checkout copy ``src``, built once for both environments."""
    r = _run([sys.executable, "-m", "pip", "wheel", "-q", "--no-input", "--no-deps", "-w", out, src], env=_venv_env(),
             timeout=600)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    (wheel,) = out.glob("orgdata-*.whl")
    return wheel


@pytest.fixture(scope="module")
def envs(tmp_path_factory):
    py311, py312 = interpreter("3.11"), interpreter("3.12")
    assert py311 and py312, "these tests need Python 3.11 and 3.12 interpreters (with venv)"
    base = tmp_path_factory.mktemp("installs")
    src = clean_copy(base / "src")
    t0 = time.monotonic()
    wheel = _wheel(src, base / "wheel")
    jobs = {
        "py311": _make_venv(py311, base / "py311", [["'numpy>=2'", f"'{wheel}[train]'"]], before=_preinstalled_torch),
        "py312": _make_venv(py312, base / "py312", [["'numpy>=2'", f"'{wheel}'"]]),
    }
    took, logs = {}, {}
    threads = [threading.Thread(target=lambda n=n, p=p: (logs.__setitem__(n, p.communicate(timeout=1500)[0]),
                                                        took.__setitem__(n, time.monotonic() - t0)))
               for n, p in jobs.items()]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for name, p in jobs.items():
        assert p.returncode == 0, f"{name} install failed:\n{logs[name][-4000:]}"
    print(f"\ninstall times (side by side, load {os.getloadavg()[0]:.1f}): "
          + ", ".join(f"{k} {v:.0f} s" for k, v in took.items()) + f", both {max(took.values()):.0f} s")
    return base


def _versions(venv: Path, *mods: str) -> dict:
    code = ("import importlib, json, sys\nout = {'python': '%d.%d' % sys.version_info[:2]}\n"
            f"for m in {list(mods)!r}:\n"
            "    try:\n        out[m] = importlib.import_module(m).__version__\n"
            "    except ImportError:\n        out[m] = None\nprint(json.dumps(out))")
    r = _run([venv / "bin" / "python", "-c", code], check=True, env=_venv_env())
    return json.loads(r.stdout)


@pytest.fixture(scope="module")
def dataset(quickstart):
    """A small embree dataset from the main environment: conftest's README quick-start dataset
    (the demo assets and procedural shapes, 2 views each; every split has objects)."""
    return quickstart / "my-dataset"


def _test_views(ds) -> int:
    from orgdata.dataset.reader import Dataset
    from orgdata.dataset.splits import split_of

    return sum(split_of(o) == "test" for o, _ in Dataset(ds).keys())


def _orgdata(venv: Path, *args, cwd):
    env = {**_venv_env(), "MPLBACKEND": "Agg"}
    return _run([venv / "bin" / "orgdata", *args], cwd=cwd, env=env, timeout=900)


def test_trainer_env_py311_numpy2_trains_predicts_evaluates(envs, dataset, tmp_path):
    venv = envs / "py311"
    v = _versions(venv, "numpy", "torch", "transformers", "pyarrow", "bpy", "orgdata")
    assert v["python"] == "3.11" and int(v["numpy"].split(".")[0]) >= 2 and v["bpy"] is None, v
    assert v["torch"] == TORCH, v  # the image's torch stayed: the range pulled no other build
    assert v["transformers"] is None, v  # training needs no transformers (orgdata/model/pvt.py)
    pipl = _run([*_pip(venv), "list", "--format=json"], check=True).stdout
    assert not [p["name"] for p in json.loads(pipl) if p["name"].startswith("nvidia-")]
    where = _run([venv / "bin" / "python", "-c", "import orgdata; print(orgdata.__file__)"], cwd=tmp_path,
                 env=_venv_env()).stdout
    assert where.startswith(str(venv)), where  # the installed copy, not the checkout

    r = _orgdata(venv, "train", "--data", dataset, "--config", "tiny", "--out", "run", "--steps", "2",
                 "--size", "32", "--json", cwd=tmp_path)
    assert r.returncode == 0 and json.loads(r.stdout.splitlines()[-1])["step"] == 2, r.stderr[-3000:]
    r = _orgdata(venv, "predict", "--checkpoint", "run", "--dataset", dataset, "--split", "test", "--out", "pred",
                 "--quiet", "--no-pictures", cwd=tmp_path)
    # a 2-step net may recover no camera for a view: that view is a failure (exit 1), the run goes on
    n = _test_views(dataset)
    assert n > 0
    m = re.search(rf"predicted {n} view\(s\) into pred: (\d+) ok, (\d+) failed", r.stdout)
    assert m and r.returncode == (1 if int(m[2]) else 0), r.stdout + r.stderr[-3000:]
    assert "Traceback" not in r.stderr
    r = _orgdata(venv, "eval", "pred", dataset, "--split", "test", "--quiet", "--json", cwd=tmp_path)
    assert r.returncode == (1 if int(m[2]) else 0), r.stderr[-3000:]  # 1: a method missed views
    assert "Traceback" not in r.stderr


def test_analysis_env_py312_numpy2_without_bpy_or_torch(envs, dataset, tmp_path):
    from PIL import Image
    import numpy as np

    venv = envs / "py312"
    v = _versions(venv, "numpy", "torch", "bpy", "pyarrow", "embreex", "OpenEXR", "trimesh")
    assert v["python"] == "3.12" and int(v["numpy"].split(".")[0]) >= 2, v
    assert v["torch"] is None and v["bpy"] is None and v["embreex"] and v["OpenEXR"], v
    Image.fromarray(np.full((120, 160, 3), 128, np.uint8)).save(tmp_path / "photo.png")
    runs = {
        "validate": ["validate", dataset],
        "stats": ["stats", dataset, "--out-dir", "stats"],
        "qc": ["qc", dataset, "--out", "index.parquet"],
        "reconstruct": ["reconstruct", dataset, "--row", ROW, "--out", "rec"],
        "shadow": ["shadow", dataset, "--row", ROW, "--light-azimuth", "30", "--light-elevation", "40",
                   "--out", "shadow.png"],
        "compose": ["compose", dataset, "--row", ROW, "--background", "photo.png", "--horizon",
                    "0%,30%,100%,30%", "--vfov", "50", "--at", "50%,85%", "--height-px", "30%",
                    "--light-azimuth", "30", "--light-elevation", "40", "--out", "comp.png"],
        "export": ["export", dataset, "--row", ROW, "--out", "exp"],
        "export images": ["export", dataset, "--images", "imgs", "--split", "test"],
    }
    for name, args in runs.items():
        r = _orgdata(venv, *args, cwd=tmp_path)
        assert r.returncode == 0 and "Traceback" not in r.stderr, (name, r.stdout[-2000:], r.stderr[-2000:])
    for f in ("stats/stats.json", "index.parquet", "rec/cloud.ply", "shadow.png", "comp.png", "exp/labels.exr"):
        assert (tmp_path / f).stat().st_size > 0, f
    # no Blender on 3.12: one clear line, exit 2, nothing recorded; the embree renderer works
    r = _orgdata(venv, "render", ROOT / "tests" / "assets" / "spot.obj", "--out", "blender", "--spec", "test",
                 "--quiet", cwd=tmp_path)
    assert r.returncode == 2 and "Python 3.11" in r.stderr and "Traceback" not in r.stderr, r.stderr
    r = _orgdata(venv, "render", ROOT / "tests" / "assets" / "spot.obj", "--out", "embree", "--spec", "test",
                 "--renderer", "embree", "--quiet", cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-2000:]
    # torch-only commands say which extra they need
    r = _orgdata(venv, "train", "--data", dataset, "--out", "run", cwd=tmp_path)
    assert r.returncode == 2 and "orgdata[train]" in r.stderr and "Traceback" not in r.stderr, r.stderr
