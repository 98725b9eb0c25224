"""The package's layout is one-way (docs/architecture.md): each room imports only rooms of lower
layers, never a room of its own layer or above, and no modules import each other in a circle.

Read from the source with ``ast``: every import counts, at module level or inside a function (a
lazy import is still a dependency)."""
from __future__ import annotations

import ast
from collections import defaultdict
from pathlib import Path

PKG = Path(__file__).resolve().parents[1] / "orgdata"

#: Lowest first. A room may import the rooms of lower layers only. "." is the top-level modules
#: (errors, spec, signals, tempdirs, the package's __init__), which import nothing above them.
LAYERS = [
    {"."},
    {"geometry", "sandbox"},
    {"dataset", "meshes"},
    {"blender"},
    {"pipeline", "model", "shadow"},
    {"compose", "tools"},
    {"view"},
    {"cli"},
    {"__main__"},
]
LAYER = {room: i for i, rooms in enumerate(LAYERS) for room in rooms}

#: Circles the issue 26 work removes on other branches; each entry is to be deleted with its fix.
KNOWN_CIRCLES = [
]


def _modules() -> dict[str, Path]:
    mods = {}
    for p in sorted(PKG.rglob("*.py")):
        parts = ["orgdata", *p.relative_to(PKG).with_suffix("").parts]
        if parts[-1] == "__init__":
            parts = parts[:-1]
        mods[".".join(parts)] = p
    return mods


def _imports(mods: dict[str, Path]) -> dict[str, set[str]]:
    """module → the package's modules it imports (``from . import x`` of a submodule: that module)."""
    edges: dict[str, set[str]] = defaultdict(set)
    for m, p in mods.items():
        package = m if p.name == "__init__.py" else m.rsplit(".", 1)[0]
        for n in ast.walk(ast.parse(p.read_text(), str(p))):
            if isinstance(n, ast.ImportFrom):
                if n.level:
                    base = package.split(".")[: len(package.split(".")) - n.level + 1]
                    target = ".".join(base + ([n.module] if n.module else []))
                else:
                    target = n.module or ""
                found = {f"{target}.{a.name}" for a in n.names if f"{target}.{a.name}" in mods}
                if len(found) < len(n.names) and target in mods:
                    found.add(target)
            elif isinstance(n, ast.Import):
                found = {a.name for a in n.names if a.name in mods}
            else:
                continue
            edges[m] |= {t for t in found if t != m}
    return edges


def _room(module: str) -> str:
    parts = module.split(".")
    if len(parts) == 1:
        return "."
    if (PKG / parts[1]).is_dir():
        return parts[1]
    return "__main__" if parts[1] == "__main__" else "."


def test_the_reader_sees_imports():
    edges = _imports(_modules())
    assert "orgdata.geometry.camera" in edges["orgdata.compose.camera"]  # module level
    assert "orgdata.model.predict" in edges["orgdata.compose.camera"]  # inside a function
    assert "orgdata.blender.world" in edges["orgdata.blender.rendering"]  # from . import world


def test_every_room_has_a_layer():
    rooms = {_room(m) for m in _modules()}
    missing = sorted(rooms - set(LAYER))
    assert not missing, (f"rooms {missing} have no layer: add each to LAYERS in tests/test_layering.py "
                         "(and to the table in docs/architecture.md)")


def test_no_upward_or_sideways_imports():
    bad = []
    for m, targets in sorted(_imports(_modules()).items()):
        a = _room(m)
        for t in sorted(targets):
            b = _room(t)
            if a != b and a in LAYER and b in LAYER and LAYER[b] >= LAYER[a]:
                bad.append(f"{m} (layer {LAYER[a]}, {a}) imports {t} (layer {LAYER[b]}, {b})")
    assert not bad, "imports against the layering:\n" + "\n".join(bad)


def _circles(edges: dict[str, set[str]]) -> list[set[str]]:
    """Strongly connected components with more than one module (Tarjan, iterative)."""
    index, low, stack, on, out, counter = {}, {}, [], set(), [], [0]
    for root in list(edges):
        if root in index:
            continue
        work = [(root, iter(sorted(edges.get(root, ()))))]
        index[root] = low[root] = counter[0]
        counter[0] += 1
        stack.append(root)
        on.add(root)
        while work:
            v, it = work[-1]
            w = next(it, None)
            if w is not None:
                if w not in index:
                    index[w] = low[w] = counter[0]
                    counter[0] += 1
                    stack.append(w)
                    on.add(w)
                    work.append((w, iter(sorted(edges.get(w, ())))))
                elif w in on:
                    low[v] = min(low[v], index[w])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[v])
            if low[v] == index[v]:
                comp = set()
                while True:
                    x = stack.pop()
                    on.discard(x)
                    comp.add(x)
                    if x == v:
                        break
                if len(comp) > 1:
                    out.append(comp)
    return out


def test_circle_finder_finds_a_circle():
    assert _circles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [{"a", "b", "c"}]
    assert _circles({"a": {"b"}, "b": set()}) == []


def test_no_import_circles():
    new = [sorted(c) for c in _circles(_imports(_modules())) if c not in KNOWN_CIRCLES]
    assert not new, f"modules that import each other in a circle: {new}"


#: The optional extras (and what only some installs have): an import of one inside a function
#: must say why it is lazy, in a trailing ``# lazy: …`` comment.
OPTIONAL = ("bpy", "bmesh", "mathutils", "torch", "transformers", "safetensors", "rembg", "tensorboardX",
            "pxr", "zstandard", "dask", "distributed", "ray", "submitit", "boto3", "botocore", "flask",
            "werkzeug")

#: Rooms whose imports are lazy by design: ``orgdata CMD --help`` loads no library module
#: (orgdata/cli/__init__.py says so), so every command imports the library inside its function.
LAZY_ROOMS = {"cli"}


def _lazy_imports_without_reason(path: Path) -> list[str]:
    """``path:line: statement`` for each import inside a function, of the package's own modules
    or of an optional extra, without a ``# lazy:`` comment on its lines."""
    src = path.read_text()
    lines = src.splitlines()
    out = []
    for fn in ast.walk(ast.parse(src, str(path))):
        if not isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)):
            continue
        for n in ast.walk(fn):
            if isinstance(n, ast.ImportFrom):
                own = n.level > 0 or (n.module or "").split(".")[0] == "orgdata"
                names = [n.module or ""]
            elif isinstance(n, ast.Import):
                names = [a.name for a in n.names]
                own = any(x.split(".")[0] == "orgdata" for x in names)
            else:
                continue
            extra = any(x.split(".")[0] in OPTIONAL for x in names)
            if (own or extra) and not any("# lazy:" in line for line in lines[n.lineno - 1:n.end_lineno]):
                out.append(f"{path}:{n.lineno}: {lines[n.lineno - 1].strip()}")
    return out


def test_the_lazy_import_finder_finds_one(tmp_path):
    m = tmp_path / "m.py"
    m.write_text("import os\n\ndef f():\n    from .errors import SetupError\n    import torch  # lazy: torch\n"
                 "    import bpy\n    import json\n    from orgdata import spec\n")
    found = [x.split(": ", 1)[1] for x in _lazy_imports_without_reason(m)]
    assert found == ["from .errors import SetupError", "import bpy", "from orgdata import spec"]


def test_every_lazy_import_says_why():
    """An import inside a function, of the package's own modules or of an optional extra, sits at
    its module's top unless a trailing ``# lazy: <why>`` says why not (an optional extra, bpy in
    workers only, start-up time); docs/architecture.md lists the reasons."""
    bad = []
    for m, p in _modules().items():
        if _room(m) not in LAZY_ROOMS:
            bad += _lazy_imports_without_reason(p)
    assert not bad, ("imports inside functions without a '# lazy: <why>' comment: move each to its "
                     "module's top, or say why it must stay lazy:\n" + "\n".join(bad))
