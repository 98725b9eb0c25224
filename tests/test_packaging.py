"""A normal (non-editable) install works: the wheel carries the built-in specs (from the top-level
render_specs/, the one copy), the QC rules and the demo assets, and its `orgdata` command renders
with a built-in spec from any directory. An editable install finds the same specs."""
from __future__ import annotations

import os
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest
from _support import clean_copy

ROOT = Path(__file__).resolve().parents[1]
NO_PYTHONPATH = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}


def venv_with_deps(venv: Path) -> Path:
    """A fresh venv whose dependencies come from this interpreter's site-packages through a .pth
    file (no network); .pth files inside that folder are not run, so the checkout's editable
    orgdata is not visible. Without its own pip and setuptools: this interpreter's (new enough for
    pyproject.toml) serve through the same .pth. Returns its python."""
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True)
    py = venv / "bin" / "python"
    site = Path(subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                               capture_output=True, text=True, check=True).stdout.strip())
    (site / "zz_deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    return py


@pytest.fixture(scope="module")
def wheel(tmp_path_factory):
    """The wheel built from a clean copy of the tracked sources (no build/ or egg-info in the checkout)."""
    base = tmp_path_factory.mktemp("wheel")
    src = clean_copy(base / "src")
    dist = base / "dist"
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
                    "-w", str(dist), str(src)], check=True, capture_output=True)
    (whl,) = dist.glob("orgdata-*.whl")
    return whl


def test_package_list_names_every_package_on_disk(wheel):
    """pyproject.toml lists the packages by hand (render_specs/ is mapped in): a new subpackage
    missing from that list would be left out of the wheel."""
    import tomllib

    listed = set(tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    on_disk = {".".join(p.parent.relative_to(ROOT).parts) for p in (ROOT / "orgdata").rglob("__init__.py")}
    assert listed == on_disk | {"orgdata.specs"}, sorted(listed ^ (on_disk | {"orgdata.specs"}))
    names = zipfile.ZipFile(wheel).namelist()
    assert all(f"{p.replace('.', '/')}/__init__.py" in names for p in on_disk)


def test_wheel_has_specs_and_assets(wheel):
    z = zipfile.ZipFile(wheel)
    names = z.namelist()
    assert not (ROOT / "orgdata" / "specs").exists()  # one copy: render_specs/
    for n in ("paper", "preview", "test"):
        assert z.read(f"orgdata/specs/{n}.toml") == (ROOT / "render_specs" / f"{n}.toml").read_bytes()
    assert z.read("orgdata/tools/qc_rules.toml") == (ROOT / "orgdata" / "tools" / "qc_rules.toml").read_bytes()
    assert not any(n.startswith("render_specs/") for n in names)
    assert "orgdata/assets/demo/LICENSES.md" in names and "orgdata/assets/demo/spot/spot.obj" in names
    assert not any(n.startswith(("tests/", "benchmarks/")) for n in names)


def test_non_editable_install_renders_with_a_builtin_spec(wheel, tmp_path):
    venv = tmp_path / "venv"
    py = venv_with_deps(venv)
    subprocess.run([str(py), "-m", "pip", "install", "-q", "--no-deps", "--no-index", str(wheel)],
                   check=True, capture_output=True, env=NO_PYTHONPATH)  # a checkout there reads as installed
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    (elsewhere / "preview").mkdir()  # a folder named like a spec in the working directory
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    where = subprocess.run([str(py), "-c", "import orgdata; print(orgdata.__file__)"], cwd=elsewhere,
                           capture_output=True, text=True, env=env, check=True).stdout.strip()
    assert where.startswith(str(venv)), where  # the installed copy, not the checkout
    assets = ROOT / "orgdata" / "assets" / "demo" / "procedural"
    out = tmp_path / "ds"
    r = subprocess.run([str(venv / "bin" / "orgdata"), "render", str(assets), "--out", str(out), "--spec", "test",
                        "--renderer", "embree", "--quiet"], cwd=elsewhere, capture_output=True, text=True,
                       env=env, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    r = subprocess.run([str(venv / "bin" / "orgdata"), "render", str(assets), "--out", str(tmp_path / "ds2"),
                        "--spec", "preview", "--views", "1", "--renderer", "embree", "--quiet", "--limit", "1"],
                       cwd=elsewhere, capture_output=True, text=True, env=env, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr  # the folder ./preview did not shadow the built-in
    v = subprocess.run([str(venv / "bin" / "orgdata"), "validate", str(out)], cwd=elsewhere,
                       capture_output=True, text=True, env=env)
    assert v.returncode == 0, v.stdout
    sp = subprocess.run([str(venv / "bin" / "orgdata"), "spec", "paper"], cwd=elsewhere, capture_output=True,
                        text=True, env=env)
    assert sp.returncode == 0 and sp.stdout == (ROOT / "render_specs" / "paper.toml").read_text()
    qc = subprocess.run([str(venv / "bin" / "orgdata"), "qc", "--show-rules"], cwd=elsewhere, capture_output=True,
                        text=True, env=env)
    assert qc.returncode == 0 and qc.stdout == (ROOT / "orgdata" / "tools" / "qc_rules.toml").read_text()


def test_editable_install_reads_render_specs(tmp_path):
    """`pip install -e` of a checkout: `orgdata spec` and bare spec names read that checkout's
    render_specs/ (an edit there shows at once)."""
    src = clean_copy(tmp_path / "src")
    py = venv_with_deps(tmp_path / "venv")
    r = subprocess.run([str(py), "-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation", "-e", str(src)],
                       capture_output=True, text=True, env=NO_PYTHONPATH)
    assert r.returncode == 0, r.stderr
    spec = src / "render_specs" / "test.toml"
    spec.write_text(spec.read_text().replace("views = 2", "views = 3"))
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    code = ("import orgdata, orgdata.spec as s; print(orgdata.__file__); print(s.load_spec('test').job.views); "
            "print(s.builtin_specs_dir())")
    out = subprocess.run([str(py), "-c", code], cwd=elsewhere, capture_output=True, text=True, env=env, check=True)
    where, views, d = out.stdout.split()
    assert where.startswith(str(src)) and views == "3" and Path(d) == src / "render_specs", out.stdout
    sp = subprocess.run([str(tmp_path / "venv" / "bin" / "orgdata"), "spec", "test"], cwd=elsewhere,
                        capture_output=True, text=True, env=env)
    assert sp.returncode == 0 and sp.stdout == spec.read_text()
