"""The suite's own rules (tests/conftest.py): markers say which tests need Blender, and under
``CI=true`` a test skipped for a missing import fails the run instead of passing as skipped."""
from __future__ import annotations

import ast
import shutil
from pathlib import Path

import pytest

from _support import spec_text

HERE = Path(__file__).resolve().parent


def _marks(decorators) -> set[str]:
    """The ``pytest.mark.NAME`` names among ``decorators`` (or a ``pytestmark`` value)."""
    out = set()
    for d in decorators:
        for n in ast.walk(d):
            if isinstance(n, ast.Attribute) and isinstance(n.value, ast.Attribute) and n.value.attr == "mark":
                out.add(n.attr)
    return out


def _skips_bpy(node) -> bool:
    return any(isinstance(n, ast.Call) and getattr(n.func, "attr", None) == "importorskip"
               and n.args and isinstance(n.args[0], ast.Constant) and n.args[0].value == "bpy"
               for n in ast.walk(node))


def _uses_blender_fixture(fn) -> bool:
    return any(a.arg == "blender_session" for a in fn.args.args)


def test_every_test_that_needs_blender_is_marked_blender():
    """``-m "not blender"`` must deselect every test that imports bpy or uses the Blender session."""
    unmarked = []
    for path in sorted(HERE.glob("test_*.py")):
        tree = ast.parse(path.read_text())
        module_marks = set()
        for n in tree.body:
            if isinstance(n, ast.Assign) and any(getattr(t, "id", None) == "pytestmark" for t in n.targets):
                module_marks |= _marks([n.value])
        module_skip = any(_skips_bpy(n) for n in tree.body if not isinstance(n, (ast.FunctionDef, ast.ClassDef)))
        if module_skip and "blender" not in module_marks:
            unmarked.append(path.name)
        for fn in tree.body:
            if isinstance(fn, ast.FunctionDef) and fn.name.startswith("test_") and (
                    _skips_bpy(fn) or _uses_blender_fixture(fn)):
                if "blender" not in module_marks | _marks(fn.decorator_list):
                    unmarked.append(f"{path.name}::{fn.name}")
    assert not unmarked, f"these need Blender but lack @pytest.mark.blender: {unmarked}"


def test_the_marker_check_finds_an_unmarked_blender_test():
    tree = ast.parse("import pytest\ndef test_x():\n    bpy = pytest.importorskip('bpy')\n")
    (_, fn) = tree.body
    assert _skips_bpy(fn) and not _marks(fn.decorator_list)
    marked = ast.parse("@pytest.mark.blender\ndef test_x(blender_session):\n    pass\n").body[0]
    assert _marks(marked.decorator_list) == {"blender"} and _uses_blender_fixture(marked)


def _suite_copy(pytester) -> None:
    for name in ("conftest.py", "_support.py"):
        shutil.copy(HERE / name, pytester.path / name)
    pytester.makepyfile(
        test_missing_module="""
            import pytest
            pytest.importorskip("orgdata_no_such_module")

            def test_never_runs():
                pass
        """,
        test_missing_in_a_test="""
            import pytest

            def test_needs_a_part():
                pytest.importorskip("orgdata_no_such_module_either")

            def test_plain_skip():
                pytest.skip("no GPU on this machine")

            def test_passes():
                pass
        """)


@pytest.mark.parametrize("ci", ["true", "", "false"])
def test_a_skip_for_a_missing_import_fails_under_ci(pytester, monkeypatch, ci):
    """CI installs every extra: a module or test skipped because an import is missing is a
    failure there (a broken install must not hide whole areas); elsewhere it stays a skip.
    A skip for another reason stays a skip everywhere."""
    _suite_copy(pytester)
    monkeypatch.setenv("CI", ci)
    monkeypatch.delenv("PYTEST_XDIST_WORKER", raising=False)
    r = pytester.runpytest_subprocess("-p", "no:cacheprovider", "-p", "no:xdist", "-rA",
                                      "--continue-on-collection-errors")
    text = r.stdout.str()
    if ci == "true":
        r.assert_outcomes(passed=1, skipped=1, failed=1, errors=1)
        assert "could not import 'orgdata_no_such_module'" in text and "CI=true" in text
        assert "could not import 'orgdata_no_such_module_either'" in text
        assert r.ret != 0
    else:
        r.assert_outcomes(passed=1, skipped=3)
        assert r.ret == 0


def test_spec_text_sets_a_setting_and_refuses_an_unknown_one():
    import tomllib

    from orgdata.spec import builtin_spec_text

    text = spec_text(shard_max_bytes=60000, world="hdri", denoise=True)
    data = tomllib.loads(text)
    assert data["job"]["shard_max_bytes"] == 60000 and data["lights"]["world"] == "hdri"
    assert data["render"]["denoise"] is True
    base = tomllib.loads(builtin_spec_text("test"))
    for k in ("shard_max_bytes",):
        data["job"][k] = base["job"][k]
    data["lights"]["world"], data["render"]["denoise"] = base["lights"]["world"], base["render"]["denoise"]
    assert data == base  # nothing else changed
    with pytest.raises(KeyError, match="shard_bytes"):
        spec_text(shard_bytes=1)
    with pytest.raises(KeyError, match="elevation_deg"):  # on two lines: [camera] and [lights]
        spec_text(elevation_deg=[0, 1])
