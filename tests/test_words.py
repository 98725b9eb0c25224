"""The library speaks in its parameters, the CLI in its options (orgdata.errors, cli/_common.OPTIONS).

A library error names the parameters of the call (``$vfov_deg`` in its message): a Python caller
reads ``vfov_deg``, a user of ``orgdata`` reads ``--vfov``. No message raised outside
``orgdata/cli/`` spells an option itself."""
from __future__ import annotations

import ast
import pickle
import re
import subprocess
import sys
from pathlib import Path

import click
import pytest

from orgdata.cli import COMMANDS, main
from orgdata.cli._common import OPTIONS, option_of, say
from orgdata.compose.camera import horizon_angles
from orgdata.errors import ParameterError, SetupError

ROOT = Path(__file__).resolve().parents[1]
PKG = ROOT / "orgdata"
OPTION = re.compile(r"(?<![\w-])--[a-z][\w-]*")
PARAM = re.compile(r"(?<![\w/\\.$~-])\$([a-z_][a-z0-9_]*)")


def _raised_strings():
    """(file:line, string constant) of every ``raise`` outside orgdata/cli/."""
    for p in sorted(PKG.rglob("*.py")):
        if "cli" in p.relative_to(PKG).parts:
            continue
        for n in ast.walk(ast.parse(p.read_text())):
            if isinstance(n, ast.Raise) and n.exc is not None:
                for c in ast.walk(n.exc):
                    if isinstance(c, ast.Constant) and isinstance(c.value, str):
                        yield f"{p.relative_to(ROOT)}:{n.lineno}", c.value


def test_no_library_error_spells_a_command_line_option():
    found = []
    for where, s in _raised_strings():
        s = re.sub(r"`orgdata [^`]*`", "", s)  # a whole command to run, quoted, is advice, not a word
        found += [f"{where}: {m}" for m in OPTION.findall(s)]
    assert not found, "library messages name options; write $parameter instead:\n" + "\n".join(found)


def _all_options() -> set[str]:
    ctx = click.Context(main)
    names = set()
    for name in COMMANDS:
        cmd = main.get_command(ctx, name)
        for prm in cmd.params:
            names.update(o for o in prm.opts if o.startswith("--"))
    return names


def _text_strings():
    """(file:line, string constant) of every string outside orgdata/cli/ that is not a docstring:
    messages raised, returned, logged, echoed or stored (a left-out reason, a summary row)."""
    for p in sorted(PKG.rglob("*.py")):
        if "cli" in p.relative_to(PKG).parts:
            continue
        tree = ast.parse(p.read_text())
        docs = {id(n.value) for n in ast.walk(tree)
                if isinstance(n, ast.Expr) and isinstance(n.value, ast.Constant)}
        for c in ast.walk(tree):
            if isinstance(c, ast.Constant) and isinstance(c.value, str) and id(c) not in docs:
                yield f"{p.relative_to(ROOT)}:{c.lineno}", c.value


def test_no_library_text_spells_a_command_line_option():
    """Not only raised: a summary row ("retried (--retry-failed)"), a device note, a left-out
    reason stored in left_out.json ("FBX needs --renderer blender") or a logged warning. Allowed:
    a whole command quoted in backticks (``orgdata export ...``, ``dask worker --nthreads 1``)
    and a lone option, an argument of another program's command line (torchrun's ``--nnodes``)."""
    found = []
    for where, s in _text_strings():
        if re.fullmatch(r"--[a-z][\w-]*=?", s):
            continue
        s = re.sub(r"`[a-z][\w.-]* [^`]*`", "", s)
        found += [f"{where}: {m}" for m in OPTION.findall(s)]
    assert not found, ("library text names options; write $parameter (errors.in_words, "
                       "cli/_common.say_text) or neutral words:\n" + "\n".join(found))


def test_text_the_library_returns_reads_parameters_and_the_cli_reads_options():
    from orgdata.cli._common import say_text
    from orgdata.meshes.discovery import renderer_problem
    from orgdata.pipeline.run import RenderSummary

    s = RenderSummary(out="ds", planned=2, retried=1, complete=True,
                      device_note="Cycles on the CPU ($device cpu)")
    assert "retried (retry_failed)" in s.table() and "Cycles on the CPU (device cpu)" in s.table()
    assert "retried (--retry-failed)" in s.table(option_of)
    assert "Cycles on the CPU (--device cpu)" in s.table(option_of)
    assert say_text("12 left out by $licenses (cc-by 12)") == "12 left out by --license (cc-by 12)"
    # a reason stored in left_out.json is neutral: no option, no $parameter
    assert renderer_problem("a/b.fbx", "embree") == "FBX needs the blender renderer"


def test_every_parameter_a_library_message_names_is_an_option():
    options = _all_options()
    assert set(OPTIONS.values()) <= options, set(OPTIONS.values()) - options
    named = {m for _, s in _text_strings() for m in PARAM.findall(s)}
    assert len(named) >= 20, named
    unknown = sorted(f"${n} -> {option_of(n)}" for n in named if option_of(n) not in options)
    assert not unknown, "no command has these options (add the parameter to cli/_common.OPTIONS):\n" + "\n".join(unknown)


def test_python_caller_reads_parameters_and_the_cli_reads_options():
    with pytest.raises(ParameterError) as ei:
        horizon_angles(640, 480, 200.0, (0, 240), (639, 240))
    e = ei.value
    assert str(e) == "vfov_deg must be in (0, 180) degrees, got 200.0"
    assert e.parameters == ("vfov_deg",) and e.value == 200.0
    assert say(e) == "--vfov must be in (0, 180) degrees, got 200.0"
    back = pickle.loads(pickle.dumps(e))  # from a worker process: the same error, the same words
    assert type(back) is ParameterError and back.value == 200.0 and say(back) == say(e)
    # a '$' inside a path is the path's, not a parameter
    s = SetupError("/data/$x/a.obj: $device gpu, but no GPU")
    assert str(s) == "/data/$x/a.obj: device gpu, but no GPU"
    assert say(s) == "/data/$x/a.obj: --device gpu, but no GPU"


def test_embree_on_gpu_is_refused_once_in_the_same_words(tmp_path):
    """The refusal lives in one place (pipeline/renderer.check_device): the plan check and the
    renderer itself say it alike; the CLI says it with its options, the library with parameters."""
    from orgdata.pipeline.renderers import EmbreeRenderer
    from orgdata.pipeline.run import render_dataset
    from orgdata.spec import load_spec

    src = tmp_path / "in"
    src.mkdir()
    (src / "tet.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 2 3\nf 1 2 4\nf 1 3 4\nf 2 3 4\n")
    with pytest.raises(ParameterError) as a:
        EmbreeRenderer("gpu")
    with pytest.raises(ParameterError) as b:
        render_dataset([src], tmp_path / "ds", load_spec("test"), renderer="embree", device="gpu",
                       progress=False)
    assert str(a.value) == str(b.value)
    assert str(a.value).startswith("renderer embree runs on the CPU only: device gpu does not apply")
    assert "--" not in str(a.value)
    r = subprocess.run([sys.executable, "-m", "orgdata", "render", str(src), "--out", str(tmp_path / "ds"),
                        "--renderer", "embree", "--device", "gpu"], capture_output=True, text=True)
    assert r.returncode == 2 and not (tmp_path / "ds").exists()
    assert ("--renderer embree runs on the CPU only: --device gpu does not apply (use --device auto or "
            "cpu, or --renderer blender)") in r.stderr, r.stderr
    assert r.stderr.count("\n") == 1, r.stderr
