"""docs/architecture.md names real things: every path, ``module.name`` and identifier it quotes
exists in the tree as it is, so a newcomer who follows its recipes finds what they name.

Read with ``ast`` (nothing is imported): a quoted name is defined where the page says when it
is a function, class, method, assignment or re-export there."""
from __future__ import annotations

import ast
import re
from functools import lru_cache
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PKG = ROOT / "orgdata"
PAGE = ROOT / "docs" / "architecture.md"


def _quoted(text: str) -> list[str]:
    """The page's inline code, templates (``<format>``), wildcards and commands left out."""
    out = []
    for t in re.findall(r"`([^`\n]+)`", text):
        t = re.sub(r"\(.*\)$", "", t.strip())
        if not t or re.search(r"[\s<>*$=]|--|://", t):
            continue
        out.append(t)
    return out


def _module_file(dotted: str) -> Path | None:
    """orgdata's module ``dotted`` (without the ``orgdata.`` prefix) as a file, or None."""
    base = PKG.joinpath(*dotted.split(".")) if dotted else PKG
    for p in (base.with_suffix(".py"), base / "__init__.py"):
        if p.is_file():
            return p
    return None


@lru_cache(maxsize=None)
def _tree(path: Path) -> ast.Module:
    return ast.parse(path.read_text(), str(path))


def _bindings(body) -> dict[str, ast.AST]:
    """name → the statement that binds it in ``body`` (defs, classes, assignments, imports)."""
    out: dict[str, ast.AST] = {}
    for n in body:
        if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            out[n.name] = n
        elif isinstance(n, ast.Assign):
            for t in n.targets:
                for x in ast.walk(t):
                    if isinstance(x, ast.Name):
                        out[x.id] = n
        elif isinstance(n, ast.AnnAssign) and isinstance(n.target, ast.Name):
            out[n.target.id] = n
        elif isinstance(n, (ast.Import, ast.ImportFrom)):
            for a in n.names:
                out[a.asname or a.name.split(".")[0]] = n
        elif isinstance(n, (ast.If, ast.Try)):
            out.update(_bindings(n.body))
    return out


def _resolves(module: str, names: list[str]) -> bool:
    """Whether ``names`` (an attribute chain) is defined in orgdata's ``module``."""
    path = _module_file(module)
    if path is None:
        return False
    if not names:
        return True
    node = _bindings(_tree(path).body).get(names[0])
    if node is None:  # a submodule of a package
        return _resolves(f"{module}.{names[0]}".strip("."), names[1:])
    rest = names[1:]
    if isinstance(node, ast.ImportFrom):
        package = module if path.name == "__init__.py" else module.rpartition(".")[0]
        if node.level:
            parts = package.split(".") if package else []
            parts = parts[: len(parts) - node.level + 1]
            src = ".".join(parts + ([node.module] if node.module else []))
        else:
            src = (node.module or "").removeprefix("orgdata").lstrip(".")
        original = next(a.name for a in node.names if (a.asname or a.name) == names[0])
        return _resolves(src, [original, *rest]) or _resolves(f"{src}.{original}".strip("."), rest)
    for attr in rest:
        if not isinstance(node, ast.ClassDef):
            return False
        node = _bindings(node.body).get(attr)
        if node is None:
            return False
    return True


def _definitions() -> set[str]:
    """Every name a module or class of the package defines (the bare names the page quotes)."""
    out = set(_bindings(_tree(ROOT / "tests" / "test_layering.py").body))  # LAYERS
    for p in PKG.rglob("*.py"):
        for n in ast.walk(_tree(p)):
            if isinstance(n, (ast.Module, ast.ClassDef)):
                out |= set(_bindings(n.body))
    return out


def _problem(t: str, defined: set[str]) -> str | None:
    path, _, name = t.partition(":")
    if "/" in path or path.endswith(".py"):
        name = name.lstrip(":")  # tests/x.py::test_y
        for base in (ROOT, PKG):
            if (base / path).exists():
                break
        else:
            return f"no file or folder {path}"
        if not name:
            return None
        if path.startswith("tests/"):
            return None if _bindings(_tree(ROOT / path).body).get(name) else f"{path} has no {name}"
        mod = path.removesuffix(".py").removesuffix("/__init__").replace("/", ".")
        return None if _resolves(mod, name.split(".")) else f"{path} defines no {name}"
    if "/" in t:
        return None
    parts = t.split(".")
    if parts[0] == "orgdata":
        parts = parts[1:]
    if parts and _module_file(parts[0]) is not None and parts[0] not in defined:
        # a module path: the longest importable prefix, then names defined in it
        for k in range(len(parts), 0, -1):
            if _module_file(".".join(parts[:k])) is not None:
                ok = _resolves(".".join(parts[:k]), parts[k:])
                return None if ok else f"{t}: {'.'.join(parts[:k])} defines no {'.'.join(parts[k:])}"
    if re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*)?", t) and (
            "_" in t or any(c.isupper() for c in t)):
        head = parts[0]
        if head not in defined:
            return f"{t}: no module or class of the package defines {head}"
        if len(parts) == 2:  # Class.attr
            classes = [n for p in PKG.rglob("*.py") for n in ast.walk(_tree(p))
                       if isinstance(n, ast.ClassDef) and n.name == head]
            if not any(parts[1] in _bindings(c.body) for c in classes):
                return f"{t}: class {head} has no {parts[1]}"
    return None


#: Quoted words that name data or a parameter, not a definition: channels, spec keys, files.
NOT_CODE = {"shadow_alpha", "job.sandbox", "manifest.json", "plan.json", "on_result", "out.up_axis"}


def test_the_checker_catches_a_wrong_name():
    defined = _definitions()
    assert _problem("pipeline/run.py:make_plan", defined) is None
    assert _problem("dataset.store.DatasetStore.write_or_check_plan", defined) is None
    assert _problem("meshes.discover", defined) is None  # a re-export of meshes/__init__.py
    assert _problem("DatasetStore.stage_rows", defined) is None
    assert _problem("pipeline/run.py:make_plans", defined)
    assert _problem("dataset/stor.py", defined)
    assert _problem("meshes.base.Limitz", defined)
    assert _problem("DatasetStore.stage_row", defined)
    assert _problem("NO_SUCH_TABLE", defined)


def test_every_name_the_page_quotes_exists():
    defined = _definitions()
    bad = [f"`{t}`: {why}" for t in sorted(set(_quoted(PAGE.read_text())) - NOT_CODE)
           if (why := _problem(t, defined))]
    assert not bad, "docs/architecture.md names what the tree does not have:\n" + "\n".join(bad)


def test_the_render_page_lists_every_format():
    """The recipe for a new format says to list it in docs/render.md: the list there is typed."""
    from orgdata.meshes import SUPPORTED_SUFFIXES

    text = (ROOT / "docs" / "render.md").read_text()
    step = text[text.index("1. **Discover.**"):text.index("2. ", text.index("1. **Discover.**"))]
    missing = [s for s in SUPPORTED_SUFFIXES if f"`{s}`" not in step]
    assert not missing, f"docs/render.md's list of suffixes (step 1, Discover) lacks {missing}"
