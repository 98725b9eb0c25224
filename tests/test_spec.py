"""Render specs: built-ins load, bad files raise SpecError naming the file and key, stable hash."""
import dataclasses
import json
import re
from pathlib import Path

import pytest

from orgdata.spec import (BUILTIN_SPECS, EXECUTION_KEYS, RenderSettings, RenderSpec, SpecError, constraint_text, iter_schema,
                          load_spec, spec_diff)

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
    ("[lights]\ntypes = [\"LASER\"]\n", "lights.types", "unknown values 'LASER'; allowed: one of 'AREA'"),
    ("[render]\nengine = \"EEVEE\"\n", "render.engine", "allowed: one of 'CYCLES', 'BLENDER_WORKBENCH'"),
    ("[render]\nview_transform = \"Bogus\"\n", "render.view_transform", "allowed: one of 'Standard', 'ACES 1.3'"),
    ("[job]\nshard_max_bytes = -5\n", "job.shard_max_bytes", "must lie in [1024,"),
    ("[render]\nmax_bounces = -1\n", "render.max_bounces", "must lie in [0, 1024]"),
    ("[job]\nworker_max_objects = 0\n", "job.worker_max_objects", "must lie in [1,"),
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
    # Execution settings (device, timeouts, recycling) do not change the data ...
    c = dataclasses.replace(a, job=dataclasses.replace(a.job, timeout_s=5.0, worker_max_objects=3,
                                                       worker_max_rss_mb=500))
    assert c.hash == a.hash
    assert a.with_overrides(device="gpu").hash == a.with_overrides(device="cpu").hash == a.hash
    assert EXECUTION_KEYS == {"render.device", "job.timeout_s", "job.worker_max_objects", "job.worker_max_rss_mb",
                              "job.max_triangles", "job.max_texture_px", "job.sandbox"}
    # ... but every render-relevant value does.
    changed = [
        BASE.replace("height = 48", "height = 50"),
        BASE.replace("fill = [0.5, 0.8]", "fill = [0.5, 0.81]"),
        BASE.replace("views = 3", "views = 4"),
        BASE + "[render]\nsamples = 7\n",
        BASE + "[lights]\ncount = [2, 2]\n",
        BASE + "[exposure]\nmode = \"median\"\n",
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


def _bad_values(f):
    """(wrong type, out of range) TOML literals for one schema key."""
    d = f.default
    m = f.metadata
    if isinstance(d, bool):
        return ["1"], []
    if isinstance(d, tuple) and d and isinstance(d[0], str):
        return ["\"x\"", "[1]"], ['["NOT_A_CHOICE"]']
    if isinstance(d, tuple):
        lo, hi = m["lo"], m["hi"]
        kind = int if isinstance(d[0], int) else float
        below = kind(lo - 1) if not m.get("lo_open") else kind(lo)
        return ["5", '["a", "b"]'], [f"[{below}, {kind(hi)}]", f"[{kind(lo) if not m.get('lo_open') else kind(hi)}, {kind(hi * 2 + 1)}]"]
    if isinstance(d, str) and m.get("path"):
        return ["3"], ['"bad\\u0000path"', '"   "']
    if isinstance(d, str):
        return ["3"], ['"NOT_A_CHOICE"']
    lo, hi = m["lo"], m["hi"]
    kind = int if isinstance(d, int) else float
    wrong = ['"5"'] + (["1.5"] if kind is int else [])
    below = kind(lo) - 1 if not m.get("lo_open") else kind(lo)
    return wrong, [str(below), str(kind(hi) * 2 + 1)]


SCHEMA = [(sec, f) for sec, f in iter_schema()]


@pytest.mark.parametrize("sec,f", SCHEMA, ids=[f"{s}.{f.name}" for s, f in SCHEMA])
def test_every_key_is_type_and_range_checked(tmp_path, sec, f):
    key = f"{sec}.{f.name}"
    m = f.metadata
    assert isinstance(f.default, bool) or m.get("choices") or m.get("lo") is not None or m.get("path"), \
        f"{key} has no constraint: give it a range or choices in orgdata/spec.py"
    wrong, out_of_range = _bad_values(f)
    for lit in wrong + out_of_range:
        p = _write(tmp_path, f"[{sec}]\n{f.name} = {lit}\n", "bad.toml")
        with pytest.raises(SpecError) as e:
            load_spec(p)
        msg = str(e.value)
        assert str(p) in msg and f"'{key}'" in msg, msg
        if lit in out_of_range:  # the error says what is allowed
            allowed = constraint_text(f)
            assert ("allowed: " + allowed) in msg or "must lie in" in msg, msg
    # the default itself is valid
    RenderSpec()


@pytest.mark.blender
def test_view_transforms_match_blender():
    bpy = pytest.importorskip("bpy")
    from orgdata.spec import BLENDER_VIEW_TRANSFORMS
    s = bpy.context.scene
    with pytest.raises(TypeError) as e:
        s.view_settings.view_transform = "NOT_A_TRANSFORM"
    allowed = e.value.args[0].split(" not found in ")[1]
    assert tuple(eval(allowed)) == BLENDER_VIEW_TRANSFORMS


def test_builtins_are_package_data_and_folders_are_not_specs(tmp_path, monkeypatch):
    from orgdata.spec import builtin_specs_dir

    root = Path(__file__).resolve().parents[1]
    # a checkout reads its one copy, render_specs/ (tests/test_packaging.py: the wheel's orgdata/specs)
    assert Path(str(builtin_specs_dir())) == root / "render_specs" and not (root / "orgdata" / "specs").exists()
    assert all((builtin_specs_dir() / f"{n}.toml").is_file() for n in BUILTIN_SPECS)
    monkeypatch.chdir(tmp_path)
    (tmp_path / "preview").mkdir()  # a folder named like a built-in spec does not shadow it
    assert load_spec("preview").image.width == 256
    (tmp_path / "myspec").mkdir()
    with pytest.raises(SpecError, match="myspec: is a directory, not a spec file"):
        load_spec("myspec")
    # an existing file wins over a built-in name
    (tmp_path / "test").write_text('[image]\nwidth = 32\nheight = 32\n')
    assert load_spec("test").image.width == 32


def test_spec_diff_names_identity_keys_only():
    a = load_spec("paper").to_dict()
    b = json.loads(json.dumps(a))
    b["render"]["samples"] = 2 * a["render"]["samples"]
    b["render"]["device"] = "gpu"
    b["job"]["timeout_s"] = 5.0
    b["camera"]["fill"] = [0.5, 0.8]
    assert spec_diff(a, b) == [("camera.fill", [0.6, 0.85], [0.5, 0.8]), ("render.samples", a["render"]["samples"], 2 * a["render"]["samples"])]


def test_relative_folder_keys_resolve_against_the_spec_file(tmp_path, monkeypatch):
    """``hdri_dir = "maps"`` in a spec means the folder beside the spec, wherever the command runs."""
    d = tmp_path / "specs"
    d.mkdir()
    p = _write(d, '[lights]\nworld = "hdri"\nhdri_dir = "maps"\n')
    monkeypatch.chdir(tmp_path)
    assert load_spec(p).lights.hdri_dir == str(d / "maps")
    q = _write(d, f'[lights]\nhdri_dir = "{tmp_path / "abs"}"\n', "abs.toml")
    assert load_spec(q).lights.hdri_dir == str(tmp_path / "abs")
    assert load_spec("paper").lights.hdri_dir == ""


def test_paper_settings_before_issue_27_are_spec_keys(tmp_path):
    """The paper spec's render settings before issue 27 (whole frame, 32 spp, light tree, half-size
    shadow render) are reproducible by spec keys, and crop_to_object is part of the identity."""
    paper = load_spec("paper")
    assert paper.render.crop_to_object  # what the paper spec ships
    text = (Path(__file__).parents[1] / "render_specs" / "paper.toml").read_text()
    old = re.sub(r"(?m)^crop_to_object = true", "crop_to_object = false", text)
    old = re.sub(r"(?m)^samples = \d+", "samples = 32", old)
    old = re.sub(r"(?m)^light_tree = \w+", "light_tree = true", old)
    old = re.sub(r"(?m)^shadow_scale = [\d.]+", "shadow_scale = 0.5", old)
    old = re.sub(r"(?m)^exact_rim_alpha = true", "exact_rim_alpha = false", old)
    old = re.sub(r'(?m)^shadow_method = "\w+"', 'shadow_method = "cycles"', old)
    before = load_spec(_write(tmp_path, old, "before.toml")).render
    assert before.exact_rim_alpha is False and before.shadow_method == "cycles"
    assert (before.crop_to_object, before.samples, before.light_tree, before.shadow_scale) == (False, 32, True, 0.5)
    assert before.denoise_prefilter == "NONE" and before.shadow_samples == 8 and before.contact_shadows
    assert RenderSettings().crop_to_object is False  # a spec without the key renders the whole frame
    a = load_spec(_write(tmp_path, BASE + "[render]\ncrop_to_object = true\n", "a.toml"))
    b = load_spec(_write(tmp_path, BASE + "[render]\ncrop_to_object = false\n", "b.toml"))
    assert a.hash != b.hash
    with pytest.raises(Exception, match="crop_to_object"):
        load_spec(_write(tmp_path, BASE + "[render]\ncrop_to_object = \"yes\"\n", "c.toml"))


def test_exact_rim_alpha_is_an_added_spec_key(tmp_path):
    """``[render] exact_rim_alpha`` (issue 27): off by default, so a spec without it renders
    Cycles' own alpha and keeps the hash it had before the key existed; on, it is part of the
    identity; the paper spec ships it on; a non-boolean is refused naming the key."""
    assert RenderSettings().exact_rim_alpha is False
    assert load_spec("paper").render.exact_rim_alpha is True
    plain = load_spec(_write(tmp_path, BASE, "plain.toml"))
    off = load_spec(_write(tmp_path, BASE + "[render]\nexact_rim_alpha = false\n", "off.toml"))
    on = load_spec(_write(tmp_path, BASE + "[render]\nexact_rim_alpha = true\n", "on.toml"))
    assert plain.hash == off.hash != on.hash
    assert "exact_rim_alpha" not in json.dumps(plain.identity())
    with pytest.raises(Exception, match="exact_rim_alpha"):
        load_spec(_write(tmp_path, BASE + "[render]\nexact_rim_alpha = 1\n", "bad.toml"))


#: The Cycles sampling keys of the quality floor (issue 27): key, Blender's default (what every
#: render got before the key existed), another valid value, a refused value.
FLOOR_KEYS = [("sample_clamp_indirect", 10.0, "2.0", "-1.0"), ("sample_clamp_direct", 0.0, "4.0", "\"high\""),
              ("blur_glossy", 1.0, "0.0", "11.0"),
              ("path_guiding", False, "true", "1"), ("guiding_training_samples", 128, "32", "-1"),
              ("adaptive_min_samples", 0, "16", "-4")]


@pytest.mark.parametrize("key,default,other,bad", FLOOR_KEYS, ids=[k[0] for k in FLOOR_KEYS])
def test_floor_sampling_keys_are_added_spec_keys(tmp_path, key, default, other, bad):
    """Each new ``[render]`` sampling key defaults to Blender's own value, so a spec without it
    keeps its hash and its pixels; written at that default it still keeps the hash; another
    value is identity (a new hash, named in the identity); an out-of-range or mistyped value is
    refused naming the key."""
    assert getattr(RenderSettings(), key) == default
    plain = load_spec(_write(tmp_path, BASE, "plain.toml"))
    lit = str(default).lower() if isinstance(default, bool) else repr(default)
    same = load_spec(_write(tmp_path, BASE + f"[render]\n{key} = {lit}\n", "same.toml"))
    changed = load_spec(_write(tmp_path, BASE + f"[render]\n{key} = {other}\n", "other.toml"))
    assert plain.hash == same.hash != changed.hash
    assert key not in json.dumps(plain.identity()) and key in json.dumps(changed.identity())
    with pytest.raises(SpecError, match=key):
        load_spec(_write(tmp_path, BASE + f"[render]\n{key} = {bad}\n", "bad.toml"))


def test_contact_shadow_method_defaults_to_the_cycles_render(tmp_path):
    """``[render] shadow_method``: a spec without it (every spec before issue 27) makes the
    contact shadow with the Cycles shadow-catcher render and keeps its hash; ``traced`` is
    identity (another hash, as is another ``shadow_rays``); anything else is refused by name."""
    assert RenderSettings().shadow_method == "cycles"
    plain = load_spec(_write(tmp_path, BASE + "[render]\ncontact_shadows = true\n", "p.toml"))
    assert plain.render.shadow_method == "cycles"
    cyc = load_spec(_write(tmp_path, BASE + "[render]\ncontact_shadows = true\nshadow_method = \"cycles\"\n",
                           "c.toml"))
    assert cyc.hash == plain.hash and "shadow_method" not in cyc.identity()["render"]
    tr = load_spec(_write(tmp_path, BASE + "[render]\ncontact_shadows = true\nshadow_method = \"traced\"\n",
                          "t.toml"))
    assert tr.render.shadow_method == "traced" and tr.hash != plain.hash
    more = load_spec(_write(tmp_path, BASE + "[render]\ncontact_shadows = true\nshadow_method = \"traced\"\n"
                            "shadow_rays = 128\n", "m.toml"))
    assert more.hash != tr.hash
    with pytest.raises(SpecError, match="shadow_method"):
        load_spec(_write(tmp_path, BASE + "[render]\nshadow_method = \"raytraced\"\n", "b.toml"))
    for name in ("preview", "test"):
        assert load_spec(name).render.shadow_method == "cycles"
