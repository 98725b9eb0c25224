"""Containment of file references and the import folder (no bpy here).

Every reference a mesh file makes (OBJ ``mtllib``, MTL ``map_*``, glTF buffer and image
``uri``, PLY ``TextureFile``) goes through :func:`resolve_reference`, once: it is followed only
when it names a file inside the asset's folder (after percent-decoding a URI and following
symlinks). What is followed is copied into the import folder under a generated name
(:class:`ImportDir`) and the reference rewritten to that name, so an importer given the
sanitised copy can open nothing but what was checked.

Warnings are one line with a kind prefix (:data:`WARNING_KINDS`), e.g.
``reference-outside: image ../../secret.png not followed (outside the asset folder)``.
"""
from __future__ import annotations

import os
import re
import shutil
import urllib.parse
from dataclasses import dataclass, field
from pathlib import Path

from ..errors import WARNING_KINDS, warning, warning_kind

__all__ = ["WARNING_KINDS", "warning", "warning_kind", "resolve_reference", "Reference", "ImportDir",
           "TILE_TOKENS", "resolve_tile_set", "sanitiser_off", "NO_SANITISER_ENV"]

#: Tokens of a UDIM tile-set path (``tex.<UDIM>.png`` → ``tex.1001.png``, ``tex.1002.png``, ...):
#: what each stands for in a tile's file name.
TILE_TOKENS = {"<UDIM>": r"1\d{3}", "<UVTILE>": r"u\d+_v\d+"}

#: Test switch: ``ORGDATA_TEST_NO_SANITISER=1`` hands every file to its importer as it is (no
#: sanitised copy, no second-line image check), so the tests of the OS sandbox (job.sandbox)
#: see what an importer opens when nothing but the kernel stands in its way. Never for real runs.
NO_SANITISER_ENV = "ORGDATA_TEST_NO_SANITISER"


def sanitiser_off() -> bool:
    """True when :data:`NO_SANITISER_ENV` switches the pre-flight sanitiser off (tests only)."""
    return os.environ.get(NO_SANITISER_ENV, "") == "1"


_SCHEME = re.compile(r"^([A-Za-z][A-Za-z0-9+.-]*):")
_DRIVE = re.compile(r"^[A-Za-z]:([\\/]|$)")


@dataclass(frozen=True)
class Reference:
    """What :func:`resolve_reference` decided: ``target`` (resolved, inside the folder, an
    existing file) or ``None`` with ``problem`` = ``"outside"`` / ``"missing"`` and ``why``."""

    ref: str
    target: Path | None
    problem: str = ""
    why: str = ""


def resolve_reference(folder: Path, ref: str, *, uri: bool, boundary: Path | None = None) -> Reference:
    """Resolve ``ref`` relative to ``folder`` and decide whether it may be followed: only when
    it names an existing file inside ``boundary`` (the asset's folder; default ``folder``; an
    MTL's maps resolve against the MTL's own folder, inside the asset's).

    ``uri``: a glTF URI (percent-decoded first, as the importers do; any scheme such as
    ``file:`` or ``http:`` is refused — ``data:`` URIs are the caller's business). Absolute
    paths (POSIX, Windows drive or UNC), NUL bytes and anything that resolves (``..``,
    symlinks) outside ``boundary`` are ``outside``; a file that does not exist is ``missing``."""
    raw = ref
    ref = ref.strip()
    if not uri:
        ref = ref.strip('"')
    if uri:
        m = _SCHEME.match(ref)
        if m and not _DRIVE.match(ref):
            return Reference(raw, None, "outside", f"URI scheme {m.group(1)}: is not followed")
        ref = urllib.parse.unquote(ref)
    if not ref:
        return Reference(raw, None, "missing", "empty reference")
    if "\x00" in ref:
        return Reference(raw, None, "outside", "NUL byte in the path")
    norm = ref.replace("\\", "/")
    if norm.startswith("/") or _DRIVE.match(norm) or os.path.isabs(ref):
        return Reference(raw, None, "outside", "absolute path")
    try:
        target = (folder.resolve() / norm).resolve()
    except (OSError, RuntimeError):  # a symlink loop
        return Reference(raw, None, "outside", "unresolvable path (symlink loop)")
    try:
        target.relative_to((boundary or folder).resolve())
    except ValueError:
        return Reference(raw, None, "outside", "outside the asset folder")
    if not target.is_file():
        return Reference(raw, None, "missing", "no such file")
    return Reference(raw, target)


def resolve_tile_set(folder: Path, ref: str, *, boundary: Path | None = None) -> tuple[list[tuple[str, Path]], Reference]:
    """The tiles of a tile-set reference (a file name holding a :data:`TILE_TOKENS` token, as
    Blender's UDIM images name theirs): ``([(tile, target)], Reference)`` with every existing
    tile file that :func:`resolve_reference` lets be followed, in tile order; no tiles: the
    Reference says why (``missing`` / ``outside``)."""
    norm = ref.strip().replace("\\", "/")
    head_dir, _, name = norm.rpartition("/")
    token = next((t for t in TILE_TOKENS if t in name), None)
    if token is None:
        return [], Reference(ref, None, "missing", "not a tile-set path")
    before, _, after = name.partition(token)
    pattern = re.compile(re.escape(before) + f"({TILE_TOKENS[token]})" + re.escape(after) + "$")
    probe = resolve_reference(folder, f"{head_dir}/{before}x{after}" if head_dir else f"{before}x{after}",
                              uri=False, boundary=boundary)
    if probe.problem == "outside":
        return [], Reference(ref, None, "outside", probe.why)
    try:
        entries = sorted(os.listdir((folder / head_dir) if head_dir else folder))
    except OSError:
        return [], Reference(ref, None, "missing", "no such folder")
    tiles = []
    for entry in entries:
        m = pattern.match(entry)
        if not m:
            continue
        r = resolve_reference(folder, f"{head_dir}/{entry}" if head_dir else entry, uri=False, boundary=boundary)
        if r.target is not None:
            tiles.append((m.group(1), r.target))
    if not tiles:
        return [], Reference(ref, None, "missing", "no tile files")
    return tiles, Reference(ref, tiles[0][1])


@dataclass
class ImportDir:
    """The folder an importer reads: the sanitised main file plus copies (hard links where the
    filesystem allows) of the checked files it references, each under a generated name
    (``r000_name.png``) that needs no quoting. Importers only read them."""

    root: Path
    #: The suffix the main file is known by (a symlinked ``model.glb`` may point to a blob).
    suffix: str = ""
    #: The run's up axis for the file (``y``/``z``; None: ``y``): a converter of a format that
    #: states none (OFF) bakes it into the +Y-up glTF it writes.
    up_axis: str | None = None
    _names: dict[Path, str] = field(default_factory=dict)
    #: Checked files imported as a derived copy (a downscaled texture): source → its name.
    derived: dict[Path, str] = field(default_factory=dict)
    _written: list[str] = field(default_factory=list)

    def name_for(self, target: Path) -> str:
        """The name of ``target``'s copy in :attr:`root` (copied on first use)."""
        if target not in self._names:
            stem = re.sub(r"[^A-Za-z0-9._-]", "_", target.name)[-80:] or "file"
            name = f"r{len(self._names):03d}_{stem}"
            try:  # a hard link costs nothing for a large buffer; a copy where links cannot be made
                os.link(target, self.root / name)
            except OSError:
                shutil.copyfile(target, self.root / name)
            self._names[target] = name
        return self._names[target]

    def tile_set(self, tiles: list[tuple[str, Path]], name: str) -> str:
        """Copy a tile set (:func:`resolve_tile_set`'s tiles of the tile-set file ``name``,
        e.g. ``tex.<UDIM>.png``) under one generated prefix; returns the copy's tile-set name
        (``t000_tex.<UDIM>.png``, its tiles ``t000_tex.1001.png`` ...)."""
        token = next(t for t in TILE_TOKENS if t in name)
        before, _, after = name.partition(token)
        clean = lambda x: re.sub(r"[^A-Za-z0-9._-]", "_", x)[-60:]  # noqa: E731
        prefix = f"t{len(self._names):03d}_"
        for tile, target in tiles:
            copy = f"{prefix}{clean(before)}{tile}{clean(after)}"
            try:
                os.link(target, self.root / copy)
            except OSError:
                shutil.copyfile(target, self.root / copy)
            self._names.setdefault(target, copy)
        return f"{prefix}{clean(before)}{token}{clean(after)}"

    def add_bytes(self, hint: str, data: bytes) -> str:
        """Write ``data`` (a sanitised sidecar, e.g. an MTL) under a generated name; returns it."""
        stem = re.sub(r"[^A-Za-z0-9._-]", "_", hint)[-80:] or "file"
        name = f"s{len(self._written):03d}_{stem}"
        (self.root / name).write_bytes(data)
        self._written.append(name)
        return name

    def main_path(self, source: Path) -> Path:
        """Where the sanitised copy of the main file goes."""
        stem = re.sub(r"[^A-Za-z0-9._-]", "_", source.stem)[-80:] or "mesh"
        return self.root / f"{stem}{self.suffix or source.suffix.lower()}"
