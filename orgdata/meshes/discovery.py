"""Find the objects to render: every mesh file under the inputs, each with a stable id, and
every other file with the reason it is left out (nothing is skipped silently).

**The symlink rule** (the same for mesh files and folders here, and for every reference a mesh
makes, :mod:`orgdata.meshes.refs`): a symlink is followed only when its resolved target lies
inside the boundary — the input root for what discovery finds, the asset's folder for
references. Inputs named on the command line are the roots themselves and are always read.
A folder reached twice (a symlink to a folder already listed) and a file reached twice are
listed once, the second path left out with the reason.
"""
from __future__ import annotations

import functools
import os
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

from ..bulk import gc_paused
from ..errors import ParameterError, SetupError
from .formats import SIDECAR_SUFFIXES, SUPPORTED_SUFFIXES, format_of, suffixes_read_by
from .usd import usd_layer_dependencies

__all__ = ["Asset", "ObjectMeta", "LeftOut", "Discovery", "discover", "discover_assets",
           "left_out_lines", "UP_AXES", "UP_AXIS_CHOICES", "AUTO_UP_AXIS", "resolve_up_axis",
           "planned_up_axis", "renderer_problem"]

#: Up axes a file may declare (``--up-axis``, a table's ``up_axis``); ``y`` is the importers' default.
UP_AXES = ("y", "z")
#: What ``--up-axis`` accepts: ``auto`` (the default) is the file's own axis where it states one.
AUTO_UP_AXIS = "auto"
UP_AXIS_CHOICES = (AUTO_UP_AXIS,) + UP_AXES


@dataclass(frozen=True)
class ObjectMeta:
    """What a row says about an object's origin (from an object table; empty for folders).

    Not part of the dataset's identity: a resume with a changed licence column is not refused
    (see docs/render.md)."""

    license: str = "unknown"  # normalised id (orgdata.dataset.licenses)
    attribution: str = ""
    source_url: str = ""
    meta_json: str = "{}"  # every other column of the table row, as a JSON object


@dataclass(frozen=True)
class Asset:
    object_id: str  # path relative to its input root, '/'-separated, with extension
    source: str  # absolute path
    #: Up axis of the file's coordinates (``y`` or ``z``), resolved per format (identity), or
    #: ``auto``: the file's header says, read by the worker (:func:`planned_up_axis`).
    up_axis: str = "y"
    meta: ObjectMeta = field(default_factory=ObjectMeta, compare=False)
    #: A problem found while reading the object table (bad up_axis, ...): the object fails as
    #: ``input`` with this reason when it is rendered.
    problem: str = ""


def resolve_up_axis(source: str, requested: str | None) -> tuple[str, str]:
    """``(up axis used, warning)`` for a file and the run's request (``auto``/None, ``y``, ``z``).

    ``auto``: the axis the file states (the registry's ``up_axis``: FBX GlobalSettings, USD
    ``upAxis``, Collada ``<up_axis>``), else ``y``. An explicit ``y``/``z`` wins over what the
    file states, except where the stated axis is always applied (``MeshFormat.up_axis_by_spec``:
    glTF, 3MF, .blend, USD, Collada): a request for another axis is then ignored, with a warning."""
    fmt = format_of(source)
    stated = None
    if fmt is not None:
        try:
            stated = fmt.up_axis(Path(source))
        except (OSError, ValueError):  # unreadable here: the file fails in pre-flight
            stated = None
    req = (requested or "auto").lower()
    if fmt is not None and fmt.up_axis_by_spec and stated is not None:
        warn = (f"up_axis {req} ignored: this {fmt.name} file is +{stated.upper()} up, and that is applied"
                if req not in ("auto", stated) else "")
        return stated, warn
    if req == "auto":
        return stated or "y", ""
    return req, ""


def planned_up_axis(source: str, requested: str | None) -> str:
    """The up axis a plan records for a file, found without reading it where that is possible:
    under ``auto`` a file whose format states its axis in a header gets :data:`AUTO_UP_AXIS`
    (the worker reads the header: :func:`resolve_up_axis`, and the row carries what it found);
    every other case is :func:`resolve_up_axis` (which reads only for an explicit axis asked of
    a format whose stated axis is always applied: USD, Collada)."""
    fmt = format_of(source)
    if (requested or "auto").lower() == AUTO_UP_AXIS and fmt is not None and fmt.up_axis_in_file:
        return AUTO_UP_AXIS
    return resolve_up_axis(source, requested)[0]


def renderer_problem(source: str, renderer: str | None) -> str:
    """Why ``renderer`` cannot render the file (``"FBX needs the blender renderer"``), or ''.
    Stored as the file's left-out reason, so it names no command-line option."""
    fmt = format_of(source)
    if renderer is None or fmt is None or renderer in fmt.renderers:
        return ""
    return f"{fmt.name} needs the {' or '.join(sorted(fmt.renderers))} renderer"


@dataclass(frozen=True)
class LeftOut:
    """A file (or hidden folder) under the inputs that is not rendered: ``path`` in the ids'
    form (relative to its input root), ``kind`` (``unsupported``, ``sidecar``, ``hidden``,
    ``symlink``, ``duplicate``, ``renderer``: a format the run's renderer does not read) and a
    one-line ``reason``."""

    path: str
    kind: str
    reason: str

    @property
    def suffix(self) -> str:
        return Path(self.path.rstrip("/")).suffix.lower()

    def record(self) -> dict:
        return {"path": self.path, "reason": self.reason}


@dataclass
class Discovery:
    assets: list[Asset]
    left_out: list[LeftOut] = field(default_factory=list)


def _inside(p: Path, root: Path) -> bool:
    try:
        p.relative_to(root)
        return True
    except ValueError:
        return False


def _walk(root: Path, show, left_out: list, meshes: list, others: list) -> None:
    """Walk ``root`` (resolved) applying the symlink rule; ``show(rel)`` turns a path relative
    to the root into its id form. Mesh files go to ``meshes``, other files to ``others``, as
    (rel path, path under the root). A symlink to a folder inside the root is not walked (the
    folder is, at its own path); a file reached twice is listed at its real path when that is
    a mesh, else at the first symlink (a ``model.glb`` link to a content-addressed blob)."""
    files: list[tuple[str, Path, Path, bool]] = []  # (rel, path, resolved, is a symlink)
    stack = [(root, "")]
    while stack:
        d, rel_d = stack.pop()
        try:
            entries = sorted(os.scandir(d), key=lambda e: e.name)
        except OSError as e:
            left_out.append(LeftOut(show(rel_d) + "/", "unsupported", f"unreadable folder ({e.strerror})"))
            continue
        subdirs = []
        for e in entries:
            rel = f"{rel_d}/{e.name}" if rel_d else e.name
            path = Path(e.path)
            if e.name.startswith("."):
                left_out.append(LeftOut(show(rel) + ("/" if e.is_dir() else ""), "hidden", "hidden"))
                continue
            link = e.is_symlink()
            try:
                real = path.resolve(strict=True) if link else path
            except (OSError, RuntimeError):
                left_out.append(LeftOut(show(rel), "symlink", "broken symlink"))
                continue
            if link and not _inside(real, root):
                left_out.append(LeftOut(show(rel), "symlink", "symlink to outside the input folder"))
                continue
            is_dir = real.is_dir() if link else e.is_dir(follow_symlinks=False)
            if is_dir:
                if link:
                    left_out.append(LeftOut(show(rel) + "/", "duplicate",
                                            f"symlink to the folder {show(real.relative_to(root).as_posix()) or '.'}/, "
                                            "listed at its own path"))
                else:
                    subdirs.append((path, rel))
            elif real.is_file() if link else e.is_file(follow_symlinks=False):
                files.append((rel, path, real, link))
            else:
                left_out.append(LeftOut(show(rel), "unsupported", "not a regular file"))
        stack.extend(reversed(subdirs))
    # paths under the resolved root through real folders only are canonical already
    by_real: dict[Path, list] = defaultdict(list)
    for f in files:
        by_real[f[2]].append(f)
    for group in by_real.values():
        # the mesh among the paths, its real (non-symlink) path first
        group.sort(key=lambda f: (format_of(f[0]) is None, f[3], f[0]))
        rel, path, _, _ = group[0]
        (meshes if format_of(rel) is not None else others).append((rel, path))
        for other in group[1:]:
            left_out.append(LeftOut(show(other[0]), "duplicate", f"same file as {show(rel)}"))
    meshes.sort()
    others.sort()


#: OBJ / MTL statements whose last token names a file the mesh needs (``mtllib`` names several)
_REFERENCE_KEYS = ("mtllib", "bump", "disp", "decal", "refl", "norm")
_HEAD_BYTES = 1 << 16


@functools.lru_cache(maxsize=4096)
def _named_files(path: str) -> frozenset[str]:
    """Lower-case base names an OBJ (``mtllib``) or MTL (``map_*``, ``bump``, ...) file names in its
    first 64 KiB: the sidecars it reads."""
    try:
        with open(path, "rb") as f:
            head = f.read(_HEAD_BYTES).decode("utf-8", "replace")
    except OSError:
        return frozenset()
    out = set()
    for line in head.splitlines():
        t = line.split()
        if len(t) < 2:
            continue
        key = t[0].lower()
        if key == "mtllib" or key in _REFERENCE_KEYS or key.startswith("map_"):
            for name in (t[1:] if key == "mtllib" else t[-1:]):
                out.add(name.replace("\\", "/").rsplit("/", 1)[-1].lower())
    return frozenset(out)


def _referencing(root: Path, folder: str, name: str, meshes: list[str]) -> str | None:
    """The OBJ of ``meshes`` (rel paths in ``folder``) that names the file ``name`` (lower case), or
    names a material file of ``folder`` that names it."""
    for mesh in meshes:
        if not mesh.lower().endswith(".obj"):
            continue
        named = _named_files(str(root / mesh))
        if name in named:
            return mesh
        for mtl in (n for n in named if n.endswith(".mtl")):
            if name in _named_files(str(root / folder / mtl if folder else root / mtl)):
                return mesh
    return None


def _sidecar_of(rel: str, by_dir: dict[str, dict[str, list[str]]], root: Path | None = None) -> str | None:
    """The mesh (rel path) a sidecar belongs to: an OBJ in its folder that names it (``mtllib``,
    or through its material file's texture maps; read under ``root``), else one with the same
    stem in its folder, else the meshes of its folder or the nearest folder above it; None when
    no mesh is near. ``by_dir``: folder → {lower-case stem → meshes, "": every mesh of the folder}."""
    parts = rel.split("/")
    stem = os.path.splitext(parts[-1])[0].lower()
    for k in range(len(parts) - 1, -1, -1):
        folder = "/".join(parts[:k])
        cands = by_dir.get(folder)
        if cands:
            if root is not None:
                owner = _referencing(root, folder, parts[-1].lower(), cands[""])
                if owner is not None:
                    return owner
            pick = cands.get(stem) if stem else None
            pick = pick or cands[""]
            return pick[0] if len(pick) == 1 else f"{pick[0]} (and {len(pick) - 1} more)"
    return None


_USD_LAYERS = (".usd", ".usda", ".usdc")


def _without_usd_parts(found: list, root: Path, show, left_out: list) -> list:
    """``found`` without the USD layers that another USD file found composes (a sublayer,
    reference or payload of a root layer is part of that asset, not an object of its own),
    each left out as its root's ``sidecar``. Layers that only compose each other (a cycle, no
    root) stay objects. Only read where a walk found two USD layers or more."""
    usd = [(rel, f) for rel, f in found if os.path.splitext(rel)[1].lower() in _USD_LAYERS]
    if len(usd) < 2:
        return found
    rel_of = {Path(f).resolve(): rel for rel, f in usd}
    deps: dict[str, list[str]] = {}
    for rel, f in usd:
        try:
            named = usd_layer_dependencies(Path(f), root)
        except SetupError:
            return found
        deps[rel] = [rel_of[d] for d in named if d in rel_of and rel_of[d] != rel]
    named_by = {d: rel for rel in sorted(deps) for d in deps[rel]}
    roots = [rel for rel in sorted(deps) if rel not in named_by]
    part_of: dict[str, str] = {}
    for top in roots:
        todo = list(deps[top])
        while todo:
            d = todo.pop()
            if d not in part_of and d not in roots:
                part_of[d] = top
                todo.extend(deps.get(d, ()))
    for rel, top in sorted(part_of.items()):
        left_out.append(LeftOut(show(rel), "sidecar", f"USD layer composed by {show(top)}"))
    return [(rel, f) for rel, f in found if rel not in part_of]


@gc_paused()  # one Asset per file of a corpus (orgdata.bulk)
def discover(inputs: list[str | Path], up_axis: str | None = None, renderer: str | None = None,
             read_headers: bool = True) -> Discovery:
    """Every mesh file of a registered format (:data:`~orgdata.meshes.formats.FORMATS`) under
    ``inputs`` (recursively), sorted by id, and every other file, each with its reason.

    The id is the path relative to its input root (``chairs/0001.glb``); with several input
    roots it is prefixed with the root's folder name so ids stay unique. A file given directly
    is its own root (id = file name); one of an unsupported type is a ``ValueError`` naming the
    supported suffixes. Hidden files and folders are left out, symlinks follow the rule in the
    module docstring. ``up_axis`` (``auto``/None, ``y``, ``z``): :func:`resolve_up_axis`.
    ``renderer``: files of formats it does not read are left out with the reason (kind
    ``renderer``); one given directly is a ``ValueError`` naming it (None: no renderer rule).
    ``read_headers=False`` (planning a run): no file is opened; an axis only a header states is
    ``auto``, read by the worker (:func:`planned_up_axis`)."""
    if up_axis is not None and up_axis not in UP_AXIS_CHOICES:
        raise ValueError(f"up axis must be one of {', '.join(UP_AXIS_CHOICES)}, got {up_axis!r}")
    roots = [Path(p) for p in inputs]
    for r in roots:
        if not r.exists():
            raise FileNotFoundError(f"{r}: input does not exist")
    prefix = len(roots) > 1
    assets: dict[str, Asset] = {}
    left_out: list[LeftOut] = []
    for r in roots:
        r_abs = r.resolve()
        if r_abs.is_file():
            if format_of(r_abs) is None:
                raise ValueError(f"{r}: unsupported suffix {r_abs.suffix.lower() or '(none)'}: "
                                 f"orgdata renders {', '.join(SUPPORTED_SUFFIXES)} files")
            why = renderer_problem(str(r_abs), renderer)
            if why:
                raise ParameterError(f"{r}: {why} ($renderer {renderer} reads "
                                     f"{', '.join(suffixes_read_by(renderer))})")
            found = [(r_abs.name, r_abs)]
            others: list = []

            def show(rel):
                return rel
        else:
            found, others = [], []

            def show(rel, _name=r_abs.name):
                return f"{_name}/{rel}" if prefix else rel

            _walk(r_abs, show, left_out, found, others)
            found = _without_usd_parts(found, r_abs, show, left_out)
        by_dir: dict[str, dict[str, list[str]]] = defaultdict(lambda: defaultdict(list))
        for rel, f in found:
            oid = show(rel)
            why = renderer_problem(rel, renderer)
            if why:  # not an object of this run: its sidecars belong to the meshes that are
                left_out.append(LeftOut(oid, "renderer", why))
                continue
            folder, _, name = rel.rpartition("/")
            by_dir[folder][""].append(rel)
            by_dir[folder][os.path.splitext(name)[0].lower()].append(rel)
            if oid in assets:
                raise ValueError(f"two inputs give the same object id {oid!r}: "
                                 f"{assets[oid].source} and {f}")
            axis = resolve_up_axis(str(f), up_axis)[0] if read_headers else planned_up_axis(str(f), up_axis)
            assets[oid] = Asset(oid, str(f), axis)
        for rel, f in others:
            suffix = os.path.splitext(rel.rpartition("/")[2])[1].lower()
            owner = _sidecar_of(rel, by_dir, r_abs if r_abs.is_dir() else None) if suffix in SIDECAR_SUFFIXES else None
            if owner is not None:
                left_out.append(LeftOut(show(rel), "sidecar", f"sidecar of {show(owner)}"))
            elif not suffix:
                left_out.append(LeftOut(show(rel), "unsupported", "no suffix"))
            else:
                left_out.append(LeftOut(show(rel), "unsupported", f"unsupported suffix {suffix}"))
    left_out.sort(key=lambda x: x.path)
    return Discovery([assets[k] for k in sorted(assets)], left_out)


def discover_assets(inputs: list[str | Path], up_axis: str | None = None,
                    renderer: str | None = None) -> list[Asset]:
    """The assets of :func:`discover` (the files left out dropped)."""
    return discover(inputs, up_axis, renderer).assets


def left_out_lines(left_out: list[LeftOut], examples: int = 3) -> list[str]:
    """The files left out, grouped by suffix and kind: one line each, with a count, the reason
    (when all share it) and a few example paths; [] when nothing was left out."""
    groups: dict[tuple[str, str], list[LeftOut]] = defaultdict(list)
    for x in left_out:
        groups[(x.suffix, x.kind)].append(x)
    lines = []
    for (suffix, kind), items in sorted(groups.items()):
        reasons = {x.reason for x in items}
        reason = items[0].reason if len(reasons) == 1 else {"sidecar": "sidecar of a mesh"}.get(kind, kind)
        shown = ", ".join(x.path for x in items[:examples]) + (", ..." if len(items) > examples else "")
        n = len(items)
        lines.append(f"{suffix or '(no suffix)'}: {n} file{'s' if n != 1 else ''}, {reason} ({shown})")
    return lines
