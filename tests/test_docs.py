"""Docs as tests: every ```bash block of README.md and docs/*.md runs, as written, in order.

Each file's blocks run one after the other in a sandbox folder of their own (so a block may use
what an earlier block of the same file made), each block as one ``bash -euo pipefail`` script:
any failing command fails the test with the block's text and output, and so does a Python
traceback in any block's output (no command prints one for an expected condition). The sandbox
holds what the examples name:

- ``path/to/meshes/``: for the README, the licensed OBJ and glTF test meshes of ``tests/assets`` (a user's own
  meshes, not the demo's: the quick start must not depend on the demo's ids or sizes); for the
  other pages, and ``/data/objaverse`` everywhere, a copy of the bundled demo assets; ``.venv``:
  this interpreter's environment;
- absolute example paths ``/data``, ``/scratch``, ``/shared`` are mapped into the sandbox;
- for the pages other than the README (whose quick start makes them itself) the quick start's
  outputs: ``my-dataset/`` (the demo assets plus 14 procedural shapes, test spec, Embree, 2 views),
  ``run/`` (a tiny network trained a few steps on it), ``pred/`` (a prediction folder of
  ``my-dataset`` written by orgdata's own prediction writer with the ground-truth labels, i.e. what
  a perfect network predicts: the examples downstream of predictions need usable fields);
- a background ``photo.jpg`` (1024×768) with its camera ``photo_camera.json``;
- ``--spec paper`` runs as ``--spec test`` (64², 4 spp): the paper spec's 512² / 128 spp renders
  take minutes per view on this machine. Nothing else is rewritten.

A block that cannot run on one machine (a Slurm submission, servers on cluster nodes, an external
estimator) carries ``<!-- docs-test: skip (reason) -->`` on the line before it; the reason must
name the test that covers it instead. A ```python block runs too (in the same order and sandbox,
as its own ``python`` process) when the line before it says ``<!-- docs-test: python -->``;
``<!-- docs-test: python without orgdata OpenEXR -->`` runs it with those top-level modules
unimportable, proving a reader snippet needs neither. ``docs/benchmarks.md`` is generated from benchmark results
and not run here.
"""
from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path
from typing import NamedTuple

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md"] + sorted(p for p in (ROOT / "docs").glob("*.md") if p.name != "benchmarks.md")
BLOCK = re.compile(r"(?P<pre>(?:<!--[^\n]*?-->\s*\n)?)```(?P<lang>bash|python)[^\n]*\n(?P<body>.*?)```", re.S)
SKIP = re.compile(r"<!--\s*docs-test:\s*skip\s*\((?P<why>.+?)\)\s*-->", re.S)
PYTHON = re.compile(r"<!--\s*docs-test:\s*python(?:\s+without\s+(?P<without>[\w .-]+?))?\s*-->")


class Block(NamedTuple):
    line: int
    body: str
    skip: str | None  # the reason, for a skipped block
    lang: str = "bash"
    without: tuple[str, ...] = ()  # python blocks: top-level modules they must not import


def blocks(path: Path) -> list[Block]:
    """Every ```bash block of ``path``, and every ```python block marked to run (module docstring)."""
    text = path.read_text()
    out = []
    for m in BLOCK.finditer(text):
        pre = m.group("pre") or ""
        skip = SKIP.search(pre)
        py = PYTHON.search(pre)
        if m.group("lang") == "python" and not py:
            continue  # an illustration, not run
        without = tuple(py.group("without").split()) if py and py.group("without") else ()
        out.append(Block(text[:m.start("body")].count("\n"), m.group("body"), skip.group("why") if skip else None,
                         m.group("lang"), without))
    return out


#: Put before a python block that must run without some modules: importing one fails as if it
#: were not installed.
_WITHOUT = """import sys
class _Without:
    def find_spec(self, name, path=None, target=None):
        if name.partition(".")[0] in {names!r}:
            raise ModuleNotFoundError(f"No module named {{name!r}} (docs-test: this block runs without it)",
                                      name=name)
sys.meta_path.insert(0, _Without())
del sys, _Without
"""


def _command(block: Block, script: str, where: Path) -> list[str]:
    """The command that runs one block (its text already rewritten) from folder ``where``."""
    if block.lang == "bash":
        return ["bash", "-c", "set -euo pipefail\n" + script.replace("python ", f"{sys.executable} ")]
    path = where / f".docs-block-{block.line}.py"
    path.write_text((_WITHOUT.format(names=set(block.without)) if block.without else "") + script)
    return [sys.executable, str(path)]


def _sandbox(base: Path, quickstart: Path | None, meshes: Path | None = None) -> dict[str, str]:
    import json

    import numpy as np
    from PIL import Image

    from orgdata.meshes import SUPPORTED_SUFFIXES

    demo = ROOT / "orgdata" / "assets" / "demo"
    # the README's own meshes: tests/assets' OBJ and glTF files (the other formats' test files
    # have their own tests; rendering them all at the preview spec would triple this test)
    def other_formats(folder, names):
        return [n for n in names if Path(n).suffix.lower() in SUPPORTED_SUFFIXES
                and Path(n).suffix.lower() not in (".obj", ".glb", ".gltf") or n in ("fbx", "abc")]

    shutil.copytree(meshes or demo, base / "path" / "to" / "meshes", ignore=other_formats if meshes else None)
    shutil.copytree(demo, base / "data" / "objaverse")
    for d in ("scratch", "shared"):
        (base / d).mkdir()
    (base / ".venv").symlink_to(Path(sys.prefix))  # `. .venv/bin/activate` as in a checkout
    v, u = np.mgrid[0:768, 0:1024]
    photo = np.stack([80 + u // 8, 110 + v // 6, 140 + 0 * u], -1).astype(np.uint8)
    Image.fromarray(photo).save(base / "photo.jpg", quality=92)
    (base / "photo_camera.json").write_text(json.dumps({"vfov_deg": 55, "pitch_deg": -12, "roll_deg": 1}))
    if quickstart is not None:
        for p in quickstart.iterdir():
            (shutil.copytree if p.is_dir() else shutil.copy2)(p, base / p.name)
    return {"/data/": f"{base}/data/", "/scratch/": f"{base}/scratch/", "/shared/": f"{base}/shared/"}


def _rewrite(body: str, paths: dict[str, str]) -> str:
    for a, b in paths.items():
        body = re.sub(rf"(?<![\w./]){re.escape(a)}", b, body)
    body = re.sub(r"--spec paper\b", "--spec test", body)
    return body.replace("docs/recipes/", f"{ROOT}/docs/recipes/")


@pytest.mark.slow
@pytest.mark.timeout(3600)
@pytest.mark.parametrize("doc", DOCS, ids=[p.relative_to(ROOT).as_posix() for p in DOCS])
def test_doc_commands_run_as_written(doc, tmp_path, request):
    bs = blocks(doc)
    if not bs:
        return  # a page without shell examples
    for line, body, why, *_ in bs:
        if why is not None:
            assert re.search(r"tests/test_\w+\.py", why), \
                f"{doc.name}:{line}: a skipped block must name the test that covers it ({why!r})"
    readme = doc.name == "README.md"
    qs = None if readme else request.getfixturevalue("quickstart")
    paths = _sandbox(tmp_path, qs, ROOT / "tests" / "assets" if readme else None)
    bindir = Path(sys.executable).parent
    env = {**os.environ, "PATH": f"{bindir}{os.pathsep}{os.environ['PATH']}", "PYTHONUNBUFFERED": "1",
           "MPLBACKEND": "Agg"}
    for b in bs:
        line, body, why = b.line, b.body, b.skip
        if why is not None:
            continue
        r = subprocess.run(_command(b, _rewrite(body, paths), tmp_path), cwd=tmp_path, env=env,
                           capture_output=True, text=True, timeout=1200)
        assert r.returncode == 0, (f"{doc.relative_to(ROOT)}:{line}: block failed (exit {r.returncode})\n"
                                   f"{body}\n--- stdout ---\n{r.stdout[-3000:]}\n--- stderr ---\n{r.stderr[-3000:]}")
        assert not tracebacks(r.stdout + r.stderr), \
            f"{doc.relative_to(ROOT)}:{line}: a traceback in the output\n{body}\n{r.stderr[-3000:]}"


#: The prefix Ray puts on a line its worker process forwards to the driver: ``(Name pid=N)``,
#: coloured or not, optionally with ``, ip=...``.
_RAY_FORWARDED = re.compile(r"^(?:\x1b\[\d+m)?\(([\w:.-]+ )?pid=(\d+)(?:, ip=[\d.]+)?\)(?:\x1b\[0m)? ?")


def tracebacks(text: str) -> list[str]:
    """The tracebacks in ``text`` a reader of the docs must never see: every one, except one
    that a Ray worker forwards from Ray's own code (its lines carry Ray's ``(Name pid=N)``
    prefix and no frame is orgdata's), e.g. Ray Data's ``InterruptedError`` from a ListFiles
    actor's thread when a dataset read ends while it is still signalling (Ray's race, seen
    under load). A block's own error still fails it by its exit status."""
    lines, out, i = text.splitlines(), [], 0
    while i < len(lines):
        if "Traceback (most recent call last)" not in lines[i]:
            i += 1
            continue
        m = _RAY_FORWARDED.match(lines[i])
        block = [lines[i]]
        i += 1
        while i < len(lines):
            rest = _RAY_FORWARDED.sub("", lines[i]) if m else lines[i]
            if m and (_RAY_FORWARDED.match(lines[i]) or [None, None, None])[2] != m.group(2):
                break  # another process's line: this traceback's lines have ended
            block.append(lines[i])
            i += 1
            if rest and not rest.startswith((" ", "\t")):
                break  # the exception line ends a traceback
        if not (m and not any("orgdata" in b for b in block)):
            out.append("\n".join(block))
    return out


def test_tracebacks_ignores_only_rays_own_forwarded_ones():
    ray_own = ("\x1b[36m(ListFiles pid=32194)\x1b[0m Traceback (most recent call last):\n"
               "\x1b[36m(ListFiles pid=32194)\x1b[0m   File \"/x/site-packages/ray/data/util.py\", line 1097, in put\n"
               "\x1b[36m(ListFiles pid=32194)\x1b[0m     raise InterruptedError()\n"
               "\x1b[36m(ListFiles pid=32194)\x1b[0m InterruptedError\n")
    ours = ("(MapBatches pid=7) Traceback (most recent call last):\n"
            "(MapBatches pid=7)   File \"/x/orgdata/dataset/reader.py\", line 3, in get\n"
            "(MapBatches pid=7) KeyError: 'rgb'\n")
    driver = "Traceback (most recent call last):\n  File \"/x/ray/data/util.py\", line 1\nValueError: x\n"
    assert tracebacks("ok\n" + ray_own + "done\n") == []
    assert len(tracebacks(ray_own + ours)) == 1 and "orgdata" in tracebacks(ray_own + ours)[0]
    assert len(tracebacks(driver)) == 1 and len(tracebacks(ray_own + driver)) == 1


def test_skip_markers_are_parsed():
    text = "x\n<!-- docs-test: skip (needs Slurm; tests/test_cluster.py covers it) -->\n```bash\nsbatch x\n```\n"
    p = ROOT / ".pytest_cache" / "doc_probe.md"
    p.parent.mkdir(exist_ok=True)
    p.write_text(text + "```bash\necho hi\n```\n```python\nshown only\n```\n"
                 "<!-- docs-test: python without orgdata OpenEXR -->\n```python\nimport json\n```\n")
    (l1, b1, w1, *_), (l2, b2, w2, *_), py = blocks(p)
    assert b1 == "sbatch x\n" and "tests/test_cluster.py" in w1
    assert b2 == "echo hi\n" and w2 is None
    assert py.lang == "python" and py.body == "import json\n" and py.without == ("orgdata", "OpenEXR")


def test_a_python_block_without_a_module_cannot_import_it(tmp_path):
    """The guard of ``docs-test: python without ...`` blocks: importing orgdata (importable
    here) fails inside such a block, other imports work."""
    b = Block(1, "", None, "python", ("orgdata", "OpenEXR"))
    env = {**os.environ, "PYTHONPATH": f"{ROOT}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    ok = subprocess.run(_command(b, "import json, numpy\n", tmp_path), capture_output=True, text=True, env=env)
    assert ok.returncode == 0, ok.stderr
    bad = subprocess.run(_command(b, "import orgdata.dataset.format\n", tmp_path), capture_output=True, text=True,
                         env=env)
    assert bad.returncode != 0 and "No module named 'orgdata' (docs-test" in bad.stderr, bad.stderr


@pytest.mark.slow
@pytest.mark.timeout(3600)
def test_make_demo(tmp_path):
    """`make demo` as the README promises (the install step is this suite's environment)."""
    out = tmp_path / "demo-out"
    r = subprocess.run(["make", "-o", "install", "demo", f"BIN={Path(sys.executable).parent}", f"DEMO_OUT={out}"],
                       cwd=ROOT, capture_output=True, text=True, timeout=1800,
                       env={**os.environ, "MPLBACKEND": "Agg"})
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    assert (out / "preview.png").stat().st_size > 10_000
    assert "OK" in r.stdout  # validate's verdict


def test_cluster_doc_plan_numbers_come_from_the_code():
    from orgdata.bulk import gc_paused
    from orgdata.meshes import Asset
    from orgdata.pipeline.run import make_plan
    from orgdata.spec import load_spec

    text = (ROOT / "docs" / "cluster.md").read_text()
    m = re.search(r"for ([\d,]+) objects with the paper spec: ([\d,]+) shards of (\d+) objects, ([\d,]+) rows", text)
    assert m, "docs/cluster.md no longer states the plan of the paper spec"
    n, shards, per, rows = (int(g.replace(",", "")) for g in m.groups())
    with gc_paused():  # 800,000 assets, as discover makes them
        assets = [Asset(f"{i:07d}.glb", f"/d/{i:07d}.glb") for i in range(n)]
    p = make_plan(assets, load_spec("paper"), 0)
    assert (p.num_shards, p.objects_per_shard, n * p.views) == (shards, per, rows)


def test_submitit_recipe_refuses_without_slurm(tmp_path):
    if shutil.which("sbatch"):
        pytest.skip("this machine has Slurm")  # never on CI: the recipe would submit for real
    r = subprocess.run([sys.executable, str(ROOT / "docs" / "recipes" / "submitit_render.py"),
                        str(ROOT / "orgdata" / "assets" / "demo"), str(tmp_path / "ds")],
                       capture_output=True, text=True, cwd=tmp_path, timeout=120)
    assert r.returncode != 0 and "no Slurm here" in r.stderr and "--local" in r.stderr
    assert not (tmp_path / "ds").exists()
