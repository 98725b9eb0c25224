"""One rule for every command's exit status (orgdata/cli/_common.py EXIT_STATUS): 0 success, 1 the
command ran and found problems, 2 a usage or setup error, said in one line, before any expensive
work, and never as a Python traceback. Real `orgdata` processes."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import click
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": f"{ROOT}{os.pathsep}{os.environ.get('PYTHONPATH', '')}", "MPLBACKEND": "Agg"}


def _cli(*args, cwd=None, timeout=300):
    return subprocess.run([sys.executable, "-m", "orgdata", *map(str, args)], capture_output=True, text=True,
                          env=ENV, cwd=cwd, timeout=timeout)


def _commands() -> list[str]:
    from orgdata.cli import main

    with click.Context(main) as ctx:
        return main.list_commands(ctx)


def assert_usage_error(r, *words):
    """Exit 2, one line on stderr naming the problem, nothing on stdout, no traceback."""
    out = r.stdout + r.stderr
    assert "Traceback" not in out, out
    assert r.returncode == 2, out
    lines = [line for line in r.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("Error: "), r.stderr
    assert r.stdout == "", r.stdout
    for w in words:
        assert w in lines[0], lines[0]


def test_the_walk_enumerates_the_click_group():
    cmds = _commands()
    # a command registered later is walked without editing this file
    assert {"render", "compose", "predict", "shadow", "validate", "spec"} <= set(cmds) and len(cmds) >= 16


@pytest.mark.parametrize("cmd", _commands())
def test_every_command_answers_a_usage_error_with_2_and_one_line(cmd):
    r = _cli(cmd, "--no-such-option-anywhere")
    assert_usage_error(r, "--no-such-option-anywhere", f"orgdata {cmd} --help")
    h = _cli(cmd, "--help")
    assert h.returncode == 0 and "Usage:" in h.stdout and "Traceback" not in h.stderr, h.stderr


def test_top_level_help_states_the_rule():
    r = _cli("--help")
    assert r.returncode == 0 and "1  the command ran and found problems" in r.stdout


@pytest.fixture(scope="module")
def photo(tmp_path_factory):
    from PIL import Image

    p = tmp_path_factory.mktemp("photo") / "photo.png"
    Image.fromarray(np.full((96, 128, 3), 120, np.uint8)).save(p)
    return p


def test_row_references_are_checked_when_the_line_is_parsed(embree_dataset, photo, tmp_path):
    ds = embree_dataset
    cases = [
        ("reconstruct", ds, "--row", "box.obj", "--out", tmp_path / "r"),
        ("shadow", ds, "--row", "box.obj:x", "--light-azimuth", "0", "--light-elevation", "40",
         "--out", tmp_path / "s.png"),
        ("compose", ds, "--row", "nope", "--background", photo, "--horizon", "0,40,127,40", "--vfov", "50",
         "--at", "64,80", "--out", tmp_path / "c.png"),
        ("export", ds, "--row", ":3", "--out", tmp_path / "e"),
        ("preview", ds, "--row", "box", "--out", tmp_path / "p.png"),
    ]
    for args in cases:
        assert_usage_error(_cli(*args), "--row", "OBJECT_ID:VIEW")
    assert not any(tmp_path.iterdir())


def test_usage_and_setup_errors_exit_2(embree_dataset, photo, tmp_path):
    ds = embree_dataset
    (tmp_path / "empty").mkdir()
    junk = tmp_path / "junk.safetensors"
    junk.write_bytes(b"not weights")
    cases = [
        (("reconstruct", ds, "--row", "nosuch.obj:0", "--out", tmp_path / "r"), "nosuch.obj"),
        (("shadow", ds, "--row", "box.obj:0", "--light-elevation", "40", "--out", tmp_path / "s.png"),
         "--light-azimuth"),
        (("compose", ds, "--row", "box.obj:0", "--background", photo, "--at", "64,80",
          "--out", tmp_path / "c.png"), "exactly one of --camera"),
        (("export", ds, "--row", "nosuch.obj:0", "--out", tmp_path / "e"), "nosuch.obj"),
        (("export", ds, "--format", "arrays", "--out", ds), "is not empty"),
        (("export", tmp_path / "empty", "--format", "arrays", "--out", tmp_path / "a"), "not an orgdata dataset"),
        (("export", ds, "--format", "arrays"), "--out"),
        (("stats", tmp_path / "empty"), "not an orgdata dataset"),
        (("merge", tmp_path / "empty"), str(tmp_path / "empty")),
        (("spec", "nosuch"), "nosuch"),
        (("render", ds, "--out", tmp_path / "o", "--spec", "nosuch"), "nosuch"),
        (("plan", ds, "--out", tmp_path / "o", "--spec", "test", "--views", "3", "--renderer", "embree"),
         "no .obj"),
        (("qc", ds, "--out", tmp_path / "i.parquet", "--no-default-rules"), "--rules"),
        (("credits", tmp_path / "empty", "--out", tmp_path / "C.md"), "empty"),
        (("eval", ds), "--depth"),
        (("train", "--data", ds, "--out", tmp_path / "run", "--config", "nosuch"), "nosuch"),
        (("predict", "--checkpoint", junk, "--images", photo, "--out", tmp_path / "pred"), "no alpha channel"),
        (("preview", ds, "--objects", "nosuch.obj", "--out", tmp_path / "p.png"), "nosuch.obj"),
    ]
    for args, word in cases:
        assert_usage_error(_cli(*args), word)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["empty", "junk.safetensors"]  # nothing written


def test_compose_checks_at_against_the_photo_before_loading_anything(embree_dataset, photo, tmp_path):
    """--at outside the photo is refused before the checkpoint loads: the junk checkpoint would
    fail to load, so the message proves the order."""
    junk = tmp_path / "junk.safetensors"
    junk.write_bytes(b"not weights")
    for at in ("500,10", "64,-3", "101%,50%"):
        r = _cli("compose", embree_dataset, "--row", "box.obj:0", "--background", photo, "--checkpoint", junk,
                 "--at", at, "--out", tmp_path / "c.png")
        assert_usage_error(r, f"--at", "lies outside", "128x96")
    assert not (tmp_path / "c.png").exists()


def test_a_refused_render_exits_2_and_problems_exit_1(embree_dataset, tmp_path):
    import shutil

    ds = tmp_path / "ds"
    shutil.copytree(embree_dataset, ds)
    assets = tmp_path / "assets"
    assets.mkdir()
    import trimesh

    trimesh.creation.box().export(assets / "other.obj")
    r = _cli("render", assets, "--out", ds, "--spec", "test", "--renderer", "embree", "--quiet")
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    # validate found a problem: 1, with its report
    (ds / "manifest.json").write_text("{}")
    v = _cli("validate", ds)
    assert v.returncode == 1 and "Traceback" not in v.stdout + v.stderr, v.stdout + v.stderr


def test_a_missing_extra_is_a_setup_error(tmp_path):
    """A missing optional dependency is one line naming the extra, exit 2 (here: torch hidden)."""
    hide = tmp_path / "hide"
    hide.mkdir()
    (hide / "torch.py").write_text("raise ModuleNotFoundError(\"No module named 'torch'\", name='torch')\n")
    env = {**ENV, "PYTHONPATH": f"{hide}{os.pathsep}{ENV['PYTHONPATH']}"}
    (tmp_path / "d").mkdir()
    r = subprocess.run([sys.executable, "-m", "orgdata", "train", "--data", str(tmp_path / "d"), "--out",
                        str(tmp_path / "run")], capture_output=True, text=True, env=env, timeout=120)
    assert r.returncode == 2 and "train" in r.stderr and "Traceback" not in r.stderr, r.stderr


def test_a_file_system_that_refuses_is_one_line_not_a_traceback(embree_dataset, tmp_path):
    (tmp_path / "afile").write_text("x")
    r = _cli("stats", embree_dataset, "--out-dir", tmp_path / "afile" / "stats")
    assert r.returncode == 1 and "Traceback" not in r.stderr, r.stderr
    assert [line for line in r.stderr.splitlines() if line.strip()] == [r.stderr.strip()]
    assert "afile" in r.stderr
