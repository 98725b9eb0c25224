"""Render specs: built-ins load, bad files raise SpecError naming the file and key, stable hash."""
import dataclasses

import pytest

from orgdata.spec import BUILTIN_SPECS, RenderSpec, SpecError, load_spec

BASE = """\
name = "t"
[image]
width = 64
height = 48
[camera]
vfov_deg = [30.0, 60.0]
fill = [0.5, 0.8]
[job]
views = 3
"""


def _write(tmp_path, text, name="s.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


@pytest.mark.parametrize("name", BUILTIN_SPECS)
def test_builtins_load(name):
    spec = load_spec(name)
    assert isinstance(spec, RenderSpec) and spec.name == name
    assert len(spec.hash) == 64
    assert spec.camera.fill[1] <= 1.0
    assert load_spec(name).hash == spec.hash


def test_builtin_values():
    t = load_spec("test")
    assert (t.image.width, t.image.height) == (64, 64)
    assert t.camera.vfov_deg == (30.0, 60.0) and t.job.views == 2
    p = load_spec("paper")
    assert (p.image.width, p.image.height) == (512, 512)
    assert len({load_spec(n).hash for n in BUILTIN_SPECS}) == 3


def test_file_values_and_defaults(tmp_path):
    spec = load_spec(_write(tmp_path, BASE))
    assert spec.name == "t" and spec.image.height == 48 and spec.job.views == 3
    assert spec.camera.fill == (0.5, 0.8)
    assert spec.camera.roll_deg == RenderSpec().camera.roll_deg  # untouched key keeps default
    assert isinstance(spec.camera.vfov_deg[0], float)


@pytest.mark.parametrize("text,key,msg", [
    ("[bogus]\nx = 1\n", "[bogus]", "unknown section"),
    ("[camera]\nvfov = [30.0, 60.0]\n", "camera.vfov", "unknown key"),
    ("[image]\nwidth = \"64\"\n", "image.width", "must be an integer"),
    ("[image]\nwidth = 64.5\n", "image.width", "must be an integer"),
    ("[render]\ndenoise = 1\n", "render.denoise", "true or false"),
    ("[camera]\nroll_deg = 5.0\n", "camera.roll_deg", "must be a list"),
    ("[camera]\nroll_deg = [1.0, 2.0, 3.0]\n", "camera.roll_deg", "[low, high]"),
    ("[camera]\nvfov_deg = [60.0, 30.0]\n", "camera.vfov_deg", "above high"),
    ("[camera]\nvfov_deg = [0.5, 30.0]\n", "camera.vfov_deg", "must lie in"),
    ("[camera]\nvfov_deg = [30.0, 179.0]\n", "camera.vfov_deg", "must lie in"),
    ("[camera]\nfill = [0.5, 1.2]\n", "camera.fill", "must lie in"),
    ("[camera]\nfill = [0.0, 0.5]\n", "camera.fill", "must lie in"),
    ("[camera]\nelevation_deg = [-95.0, 10.0]\n", "camera.elevation_deg", "must lie in"),
    ("[lights]\ntypes = [\"LASER\"]\n", "lights.types", "unknown light types"),
    ("[render]\nengine = \"EEVEE\"\n", "render.engine", "CYCLES"),
    ("[job]\nrow_group_rows = 100\n", "job.row_group_rows", "[1, 64]"),
    ("[image]\nwidth = 4\n", "image.width", "[8, 8192]"),
    ("camera = 3\n", "[camera]", "must be a table"),
])
def test_bad_spec_names_file_and_key(tmp_path, text, key, msg):
    p = _write(tmp_path, text, "bad.toml")
    with pytest.raises(SpecError) as e:
        load_spec(p)
    s = str(e.value)
    assert str(p) in s and key in s and msg in s, s


def test_invalid_toml_and_missing_file(tmp_path):
    p = _write(tmp_path, "[camera\nx=", "broken.toml")
    with pytest.raises(SpecError, match="not valid TOML") as e:
        load_spec(p)
    assert str(p) in str(e.value)
    with pytest.raises(SpecError, match="no such spec file"):
        load_spec(tmp_path / "missing.toml")
    with pytest.raises(SpecError, match="no such spec file"):
        load_spec("nonexistent_builtin")


def test_hash_stable_and_sensitive(tmp_path):
    a = load_spec(_write(tmp_path, BASE, "a.toml"))
    b = load_spec(_write(tmp_path, BASE.replace('name = "t"', 'name = "other"'), "b.toml"))
    assert a.hash == b.hash  # the name is not render-relevant
    # Limits of the job runner do not change the data ...
    c = dataclasses.replace(a, job=dataclasses.replace(a.job, timeout_s=5.0, worker_max_objects=3))
    assert c.hash == a.hash
    # ... but every render-relevant value does.
    changed = [
        BASE.replace("height = 48", "height = 50"),
        BASE.replace("fill = [0.5, 0.8]", "fill = [0.5, 0.81]"),
        BASE.replace("views = 3", "views = 4"),
        BASE + "[render]\nsamples = 7\n",
        BASE + "[lights]\ncount = [2, 2]\n",
    ]
    hashes = {a.hash}
    for i, text in enumerate(changed):
        h = load_spec(_write(tmp_path, text, f"c{i}.toml")).hash
        assert h != a.hash
        hashes.add(h)
    assert len(hashes) == len(changed) + 1
    assert a.with_overrides(views=9).hash != a.hash
    assert a.with_overrides(views=3).hash == a.hash
    with pytest.raises(SpecError, match="job.views"):
        a.with_overrides(views=0)
