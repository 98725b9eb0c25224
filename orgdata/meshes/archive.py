"""``.zip`` archives: checked extraction into the import folder, then the archive's one mesh
through the same pre-flight as a plain file (no bpy here).

**Which member is the object.** An archive is one object, as a row of an object table is one
file: exactly one member of a supported format (hidden members and macOS ``__MACOSX/``
resource forks aside) is the object; the rest are its sidecars (textures, MTL, buffers). An
archive with several meshes is an ``input`` failure naming them, not one object per member:
Objaverse-XL's GitHub and Thingiverse archives that hold several meshes are mostly the same
model in several formats or levels of detail, and rendering each would put one object into
several ids (and across the train/test split). An archive with none names what it holds.

**Containment** (the rules of :mod:`orgdata.meshes.refs`, applied to member names): a member
whose name is absolute (``/x``, ``C:\\x``), climbs out (``..``), holds a NUL byte, or is a
symlink fails the archive; names are normalised (``\\`` → ``/``, Unicode NFC) before the
check.

**One bomb policy for every container** (a ``.zip``, a ``.usdz`` package, a 3MF package:
:func:`safe_members` is the only place that judges a zip's sizes): at most
:data:`MAX_MEMBERS` members, :data:`MAX_UNCOMPRESSED_BYTES` in all, no member over
:data:`MAX_RATIO` × its compressed size, and the whole archive not over :data:`MAX_RATIO` × its
size on disk (so a thousand 1 MiB members of zeros are one bomb, not a thousand small files;
an archive that unpacks to under 1 MiB is not held to a ratio). The sizes are checked from
the central directory before anything is written, then again while each member is
decompressed (no member past what it declared), since a directory can lie. The mesh member then goes through its own format's pre-flight:
its triangle budget, its references (inside its own folder of the extracted tree), its
textures.
"""
from __future__ import annotations

import os
import stat
import unicodedata
import zipfile
from dataclasses import dataclass
from pathlib import Path, PurePosixPath

from .base import AssetError, Container, MeshFormat, fixed_fact

__all__ = ["MAX_MEMBERS", "MAX_UNCOMPRESSED_BYTES", "MAX_RATIO", "Member", "open_zip", "safe_members",
           "extract_members", "archive_mesh", "extract_zip", "extract_zip_mesh", "zip_mesh_name", "ENTRIES"]

#: Members an archive may hold (an Objaverse-XL archive holds a mesh and its textures).
MAX_MEMBERS = 10_000
#: Uncompressed bytes of all members together.
MAX_UNCOMPRESSED_BYTES = 4 << 30
#: Uncompressed / compressed size above which a member, or the whole archive against its size
#: on disk, is a zip bomb (deflate's own limit is ~1032; text meshes compress 3-20×).
MAX_RATIO = 200
#: Uncompressed bytes (of a member, or of the whole archive) up to which no ratio is checked.
_RATIO_FLOOR = 1 << 20
_CHUNK = 1 << 20


@dataclass(frozen=True)
class Member:
    """One file of an archive: ``name`` (normalised, ``/``-separated, relative) and its
    ``ZipInfo``."""

    name: str
    info: zipfile.ZipInfo

    @property
    def hidden(self) -> bool:
        """A dot-file or folder, or macOS's ``__MACOSX/`` resource forks: never the object."""
        parts = self.name.split("/")
        return parts[0] == "__MACOSX" or any(p.startswith(".") for p in parts)


def _normalise(raw: str) -> str | None:
    """The member's normalised name, or None when it is not a safe relative name."""
    if "\x00" in raw:
        return None
    name = unicodedata.normalize("NFC", raw.replace("\\", "/"))
    if name.startswith("/") or (len(name) >= 2 and name[1] == ":" and name[0].isalpha()):
        return None
    parts = [p for p in PurePosixPath(name).parts if p not in ("", ".")]
    if not parts or any(p == ".." for p in parts):
        return None
    return "/".join(parts)


def open_zip(path: Path, what: str = "zip archive") -> zipfile.ZipFile:
    try:
        return zipfile.ZipFile(path)
    except zipfile.BadZipFile as e:
        raise AssetError(f"not a valid {what} ({e})", path) from None
    except (OSError, EOFError, ValueError, NotImplementedError) as e:
        raise AssetError(f"not a valid {what} ({type(e).__name__}: {e})", path) from None


def safe_members(zf: zipfile.ZipFile, path: Path, what: str = "archive") -> list[Member]:
    """The file members of ``zf`` after the containment and bomb checks of the module docstring
    (folders dropped); :class:`AssetError` naming the first member that breaks a rule. Nothing
    is decompressed: the central directory and the archive's size on disk are all it reads."""
    infos = zf.infolist()
    if len(infos) > MAX_MEMBERS:
        raise AssetError(f"{what} holds {len(infos)} members, more than {MAX_MEMBERS} (zip bomb guard)", path)
    members, seen, total = [], {}, 0
    for info in infos:
        name = _normalise(info.filename)
        if name is None:
            raise AssetError(f"{what} member {info.filename!r} is not a relative path inside the archive "
                             "(absolute, '..' or NUL): refused", path)
        mode = info.external_attr >> 16
        if info.create_system == 3 and stat.S_ISLNK(mode):
            raise AssetError(f"{what} member {name!r} is a symlink: refused", path)
        if info.is_dir():
            continue
        if info.flag_bits & 0x1:
            raise AssetError(f"{what} member {name!r} is encrypted", path)
        if name in seen:  # a zip may list one name twice: which one is the file is anyone's guess
            raise AssetError(f"{what} holds {name!r} twice ({seen[name]!r} and {info.filename!r}): "
                             "ambiguous", path)
        seen[name] = info.filename
        total += info.file_size
        if total > MAX_UNCOMPRESSED_BYTES:
            raise AssetError(f"{what} members exceed {MAX_UNCOMPRESSED_BYTES:,} bytes uncompressed "
                             "(zip bomb guard)", path)
        if info.file_size > _RATIO_FLOOR and info.file_size > MAX_RATIO * max(info.compress_size, 1):
            raise AssetError(f"{what} member {name!r} expands {info.file_size / max(info.compress_size, 1):.0f}× "
                             f"({info.compress_size} → {info.file_size} bytes), over {MAX_RATIO}× (zip bomb guard)", path)
        members.append(Member(name, info))
    on_disk = _archive_bytes(zf, path)
    if total > _RATIO_FLOOR and total > MAX_RATIO * max(on_disk, 1):
        raise AssetError(f"{what} expands {total / max(on_disk, 1):.0f}× as a whole ({on_disk:,} → {total:,} "
                         f"bytes in {len(members)} members), over {MAX_RATIO}× (zip bomb guard)", path)
    return members


def _archive_bytes(zf: zipfile.ZipFile, path: Path) -> int:
    """The archive's size on disk (what its members were compressed into)."""
    fp = getattr(zf, "fp", None)
    try:
        if fp is not None and hasattr(fp, "seek"):
            pos = fp.tell()
            end = fp.seek(0, os.SEEK_END)
            fp.seek(pos)
            return end
        return os.path.getsize(path)
    except (OSError, ValueError):
        return sum(i.compress_size for i in zf.infolist())


def _extract_one(zf: zipfile.ZipFile, m: Member, dest: Path, path: Path, what: str) -> Path:
    """Write member ``m`` (one of :func:`safe_members`) under ``dest`` at its normalised name;
    :class:`AssetError` when it decompresses past its declared size or does not extract."""
    target = dest.joinpath(*m.name.split("/"))
    limit = m.info.file_size
    if limit > _RATIO_FLOOR:
        limit = min(limit, MAX_RATIO * max(m.info.compress_size, 1))
    n = 0
    try:
        target.parent.mkdir(parents=True, exist_ok=True)  # a name another member made a file: OSError
        with zf.open(m.info) as src, open(target, "xb") as dst:
            while True:
                chunk = src.read(_CHUNK)
                if not chunk:
                    break
                n += len(chunk)
                if n > limit:  # zipfile stops at the declared size; this guards a lie below it
                    raise AssetError(f"{what} member {m.name!r} decompresses past its declared size", path)
                dst.write(chunk)
    except (zipfile.BadZipFile, EOFError, OSError, NotImplementedError, RuntimeError) as e:
        msg = " ".join(str(e).split())[:160] or type(e).__name__
        raise AssetError(f"{what} member {m.name!r} does not extract ({msg})", path) from None
    return target


def extract_members(path: Path, dest: Path, *, what: str = "zip archive") -> list[Member]:
    """Check the archive ``path`` (:func:`safe_members`) and extract every file member under
    ``dest`` (created; hidden members are not written). Returns the members written."""
    with open_zip(path, f"{what}") as zf:
        members = [m for m in safe_members(zf, path, what) if not m.hidden]
        dest.mkdir(parents=True, exist_ok=True)
        for m in members:
            _extract_one(zf, m, dest, path, what)
    return members


def archive_mesh(members: list[Member], path: Path, is_mesh, supported: tuple = ()) -> Member:
    """The archive's object: its one member whose name ``is_mesh`` (rule: module docstring);
    ``supported``: the suffixes the message lists."""
    meshes = [m for m in members if not m.hidden and is_mesh(m.name)]
    if len(meshes) == 1:
        return meshes[0]
    if not meshes:
        held = sorted({os.path.splitext(m.name)[1].lower() or "(no suffix)" for m in members if not m.hidden})
        raise AssetError(f"archive holds no mesh file of a supported type (it holds {', '.join(held) or 'nothing'}; "
                         f"supported: {', '.join(supported)})", path)
    names = ", ".join(m.name for m in meshes[:6]) + (", ..." if len(meshes) > 6 else "")
    raise AssetError(f"archive holds {len(meshes)} mesh files ({names}): one object per archive, "
                     "unpack it to render each", path)


def _mesh_member(path: Path, is_mesh, supported: tuple) -> tuple[zipfile.ZipFile, Member]:
    zf = open_zip(path)
    try:
        return zf, archive_mesh(safe_members(zf, path), path, is_mesh, supported)
    except BaseException:
        zf.close()
        raise


def zip_mesh_name(path: Path, is_mesh, supported: tuple) -> str | None:
    """The name of the archive's mesh member (read from the central directory, after the
    checks), or None when the archive breaks a rule or has no single mesh."""
    try:
        zf, m = _mesh_member(path, is_mesh, supported)
    except AssetError:
        return None
    with zf:
        return m.name


def extract_zip_mesh(path: Path, dest: Path, is_mesh, supported: tuple) -> Path | None:
    """The archive's mesh member alone, extracted under ``dest`` (bounded by the checks), to read
    a fact its file states; None when the archive breaks a rule or has no single mesh."""
    try:
        zf, m = _mesh_member(path, is_mesh, supported)
    except AssetError:
        return None
    with zf:
        try:
            return _extract_one(zf, m, dest, path, "zip archive")
        except AssetError:
            return None


def extract_zip(path: Path, dest: Path, is_mesh, supported: tuple) -> tuple[Path, str]:
    """Extract ``path`` into ``dest`` (checks: module docstring) and return its mesh member's
    path and name; pre-flight then checks that member like a plain file (its own triangle
    budget, references and textures)."""
    members = extract_members(path, dest)
    mesh = archive_mesh(members, path, is_mesh, supported)
    return dest.joinpath(*mesh.name.split("/")), mesh.name


#: The registry entry (orgdata.meshes.formats): one mesh member per archive; its own entry does
#: the rest (the registry reads the member's up axis and units).
ENTRIES = (MeshFormat("zip archive", (".zip",), "archive", None, fixed_fact(None), fixed_fact(None),
                      container=Container(extract_zip, extract_zip_mesh, zip_mesh_name)),)
