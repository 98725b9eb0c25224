"""``.blend`` files without bpy: the block structure, the paths they reference, a sanitised copy.

A .blend file is a header, then blocks (a BHead: code, SDNA struct index, old address, length,
count; then the data), one of them (``DNA1``) describing every struct's fields. Files may be
gzip- or zstd-compressed as a whole. :class:`BlendFile` reads the blocks and the SDNA of any
version Blender writes (4- or 8-byte pointers, either byte order, the 12-byte header of
Blender < 5 and the 17-byte one of Blender 5 with 64-bit block lengths).

What Blender would read from outside the file is a path in a fixed-size ``char`` field:
``Library.filepath`` (a linked .blend, read while appending), ``Image.filepath``, sounds,
fonts, movie clips, Alembic/USD caches, OpenVDB volumes, mesh-cache modifiers, IES lights,
point caches and fluid caches (:data:`PATH_FIELDS`). :func:`prepare_blend` decides each through
:func:`~orgdata.meshes.refs.resolve_reference` (``//`` is the file's folder), copies what is
inside the asset's folder into the import folder (linked libraries as sanitised copies, in
turn) and rewrites the field to the copy's ``//name``; every other path is zeroed in the
copy, with a warning. Packed files are used from the file and need no path; packed images are
held to the pixel budget of every format's textures (``job.max_texture_px``, from their
headers): over it, the object is an ``input`` failure.
"""
from __future__ import annotations

import gzip
import os
import re
import struct
from dataclasses import dataclass
from pathlib import Path

from .base import AssetError, Limits, MeshFormat, PreparedInput, fixed_fact
from .refs import TILE_TOKENS, ImportDir, resolve_reference, resolve_tile_set
from ..errors import warning
from .images import check_image, check_texture_budget

__all__ = ["BlendFile", "PATH_FIELDS", "blend_triangles", "blend_meters_per_unit", "prepare_blend",
           "blend_scene_name", "packed_images"]

_GZIP = b"\x1f\x8b"
_ZSTD = b"\x28\xb5\x2f\xfd"
_OLD_HEADER = re.compile(rb"^BLENDER([_-])([vV])(\d{3})")
_NEW_HEADER = re.compile(rb"^BLENDER(\d\d)([_-])(\d\d)([vV])(\d{4})")

#: (struct, fields): char-array fields that name a file Blender may read. Older files name
#: some ``name`` (Library, Image in 2.4x-2.7x); both are checked where the struct has them.
PATH_FIELDS: dict[str, tuple[str, ...]] = {
    "Library": ("filepath", "name"),
    "Image": ("filepath", "name"),
    "bSound": ("filepath", "name"),
    "VFont": ("filepath", "name"),
    "MovieClip": ("filepath", "name"),
    "CacheFile": ("filepath",),
    "Volume": ("filepath",),
    "MeshCacheModifierData": ("filepath",),
    "NodeShaderTexIES": ("filepath",),
    "NodeShaderScript": ("filepath",),
    "PointCache": ("path",),
    "FluidDomainSettings": ("cache_directory",),
    "OceanModifierData": ("cachepath",),
}
#: Structs whose path is followed as a linked library (sanitised in turn, not copied as is).
_LIBRARY = "Library"
#: Fields whose struct may hold its file packed (then the path is never read).
_PACKED = {"Image": ("packedfile", "packedfiles"), "bSound": ("packedfile",), "VFont": ("packedfile",),
           "Volume": ("packedfile",)}
#: Decompressed size past which a compressed .blend is refused (a zstd bomb).
MAX_DECOMPRESSED = 4 << 30


@dataclass
class _Field:
    type: str
    name: str  # without pointer/array decoration
    offset: int
    size: int
    pointer: bool
    array: int  # element count (1 for scalars)


@dataclass
class Block:
    code: bytes
    sdna: int
    old: int
    nr: int
    #: where the block's data starts in the (decompressed) file, and its length
    offset: int
    length: int


class BlendFile:
    """The blocks and SDNA of a .blend file (``data``: the decompressed bytes)."""

    def __init__(self, data: bytes | bytearray, path: Path | None = None):
        self.data = data
        self.path = path
        m = _NEW_HEADER.match(data[:17])
        if m:
            self.header = int(m.group(1))
            self.psize = 8 if m.group(2) == b"-" else 4
            self.endian = "<" if m.group(4) == b"v" else ">"
            self.version = int(m.group(5))
            self.large = int(m.group(3)) >= 1
        else:
            m = _OLD_HEADER.match(data[:12])
            if not m:
                raise AssetError("not a .blend file (no BLENDER header)", path)
            self.header = 12
            self.psize = 8 if m.group(1) == b"-" else 4
            self.endian = "<" if m.group(2) == b"v" else ">"
            self.version = int(m.group(3))
            self.large = False
        if self.endian == ">":
            raise AssetError("big-endian .blend file (Blender 5 no longer reads them; re-save it "
                             "with Blender 4.x)", path)
        self.blocks = self._blocks()
        dna = next((b for b in self.blocks if b.code == b"DNA1"), None)
        if dna is None:
            raise AssetError("truncated .blend file (no DNA1 block)", path)
        self._parse_sdna(dna)
        self.by_old = {b.old: b for b in self.blocks if b.old}

    # --- structure ------------------------------------------------------------------------
    def _blocks(self) -> list[Block]:
        e, p, data = self.endian, self.psize, self.data
        if self.large:
            fmt = f"{e}4siQqq"  # code, SDNAnr, old, len, nr
        else:
            fmt = f"{e}4si{'Q' if p == 8 else 'I'}ii"  # code, len, old, SDNAnr, nr
        size = struct.calcsize(fmt)
        out, pos, n = [], self.header, len(data)
        while True:
            if pos + 4 <= n and data[pos:pos + 4] == b"ENDB":
                return out
            if pos + size > n:
                raise AssetError("truncated .blend file (no ENDB block)", self.path)
            if self.large:
                code, sdna, old, length, nr = struct.unpack_from(fmt, data, pos)
            else:
                code, length, old, sdna, nr = struct.unpack_from(fmt, data, pos)
            pos += size
            if length < 0 or nr < 0 or pos + length > n:
                raise AssetError(f"truncated .blend file (block {code.decode('latin-1')!r} at byte {pos - size} "
                                 f"runs past the end)", self.path)
            out.append(Block(code, sdna, old, nr, pos, length))
            pos += length

    def _parse_sdna(self, blk: Block) -> None:
        d, e = self.data, self.endian
        pos = blk.offset
        end = blk.offset + blk.length

        def expect(tag: bytes):
            nonlocal pos
            pos = blk.offset + ((pos - blk.offset + 3) & ~3)  # aligned within the block
            if d[pos:pos + 4] != tag:
                raise AssetError(f"corrupt .blend file (SDNA: no {tag.decode()} section)", self.path)
            pos += 4

        def count() -> int:
            nonlocal pos
            (c,) = struct.unpack_from(f"{e}i", d, pos)
            pos += 4
            if c < 0 or c > blk.length:
                raise AssetError("corrupt .blend file (SDNA counts)", self.path)
            return c

        def strings(k: int) -> list[str]:
            nonlocal pos
            parts = bytes(d[pos:end]).split(b"\0", k)
            if len(parts) <= k:
                raise ValueError("SDNA strings run past the block")
            pos += sum(len(x) for x in parts[:k]) + k
            return [x.decode("latin-1") for x in parts[:k]]

        try:
            expect(b"SDNA")
            expect(b"NAME")
            self._names = strings(count())
            expect(b"TYPE")
            self._types = types = strings(count())
            expect(b"TLEN")
            self._tlen = list(struct.unpack_from(f"{e}{len(types)}h", d, pos))
            pos += 2 * len(types)
            expect(b"STRC")
            # fields are laid out on first use (a file has ~1000 structs, we read ~15)
            self._raw: dict[str, tuple[int, tuple]] = {}
            self._fields: dict[str, list[_Field]] = {}
            self.struct_names: list[str] = []
            for _ in range(count()):
                t, nf = struct.unpack_from(f"{e}2h", d, pos)
                pos += 4
                pairs = struct.unpack_from(f"{e}{2 * nf}h", d, pos)
                pos += 4 * nf
                self._raw[types[t]] = (t, pairs)
                self.struct_names.append(types[t])
        except (ValueError, IndexError, struct.error):
            raise AssetError("corrupt .blend file (unreadable SDNA)", self.path) from None

    # --- reading fields -------------------------------------------------------------------
    def struct_of(self, blk: Block) -> str | None:
        return self.struct_names[blk.sdna] if 0 <= blk.sdna < len(self.struct_names) else None

    def fields(self, struct_name: str) -> list[_Field]:
        """The fields of ``struct_name`` with their offsets (empty: no such struct)."""
        if struct_name not in self._fields:
            raw = self._raw.get(struct_name)
            off, fields = 0, []
            for ft, fn in zip(raw[1][0::2], raw[1][1::2]) if raw else ():
                base, ptr, arr = _name_info(self._names[fn])
                size = (self.psize if ptr else self._tlen[ft]) * arr
                fields.append(_Field(self._types[ft], base, off, size, ptr, arr))
                off += size
            self._fields[struct_name] = fields
        return self._fields[struct_name]

    def field(self, struct_name: str, name: str) -> _Field | None:
        """A field of ``struct_name`` by name (first match), or None."""
        return next((f for f in self.fields(struct_name) if f.name == name), None)

    def field_path(self, struct_name: str, *names: str) -> tuple[int, _Field] | None:
        """Offset and field of a nested member (``Scene``, ``unit``, ``scale_length``)."""
        off, f = 0, None
        for n in names:
            f = self.field(struct_name, n)
            if f is None:
                return None
            off += f.offset
            struct_name = f.type
        return off, f

    def struct_size(self, struct_name: str) -> int:
        raw = self._raw.get(struct_name)
        return self._tlen[raw[0]] if raw else 0

    def elements(self, struct_name: str):
        """(block, element offset) of every stored instance of ``struct_name``."""
        size = self.struct_size(struct_name)
        if not size:
            return
        if not hasattr(self, "_by_sdna"):
            self._by_sdna: dict[int, list[Block]] = {}
            for b in self.blocks:
                self._by_sdna.setdefault(b.sdna, []).append(b)
        try:
            index = self.struct_names.index(struct_name)
        except ValueError:
            return
        for b in self._by_sdna.get(index, ()):
            for i in range(min(b.nr, b.length // size)):
                yield b, b.offset + i * size

    def read_int(self, at: int, f: _Field) -> int:
        fmt = {1: "b", 2: "h", 4: "i", 8: "q"}.get(f.size // f.array)
        if f.pointer:
            fmt = "Q" if self.psize == 8 else "I"
        return struct.unpack_from(f"{self.endian}{fmt}", self.data, at)[0]

    def read_float(self, at: int) -> float:
        return struct.unpack_from(f"{self.endian}f", self.data, at)[0]

    def read_str(self, at: int, f: _Field) -> bytes:
        raw = bytes(self.data[at:at + f.size])
        return raw.split(b"\0", 1)[0]

    def id_name(self, blk: Block) -> str | None:
        """The ID name (``SCScene``) of an ID block, or None."""
        st = self.struct_of(blk)
        fp = self.field_path(st, "id", "name") if st else None
        if fp is None:
            return None
        return self.read_str(blk.offset + fp[0], fp[1]).decode("utf-8", "replace")


def _name_info(name: str) -> tuple[str, bool, int]:
    """An SDNA field name (``*next``, ``name[66]``, ``(*func)()``, ``mat[4][4]``) → (bare
    name, is a pointer, element count)."""
    ptr = name.startswith("*") or name.startswith("(*")
    arr = 1
    if "[" in name:
        for k in re.findall(r"\[(\d+)\]", name):
            arr *= int(k)
    if name.startswith("(*"):
        return name[2:].split(")")[0], True, arr
    return name.lstrip("*").split("[", 1)[0], ptr, arr


def _read_bytes(path: Path) -> bytes:
    with open(path, "rb") as f:
        head = f.read(4)
        f.seek(0)
        if head[:2] == _GZIP:
            g = gzip.GzipFile(fileobj=f)
            return _bounded(g.read, path)
        if head == _ZSTD:
            import zstandard  # lazy: zstandard, the render extra

            r = zstandard.ZstdDecompressor().stream_reader(f, read_across_frames=True)
            return _bounded(r.read, path)
        return f.read()


def _bounded(read, path: Path) -> bytes:
    try:
        from zstandard import ZstdError  # lazy: zstandard, the render extra
    except ImportError:  # pragma: no cover - bpy depends on zstandard
        ZstdError = OSError
    chunks, n = [], 0
    try:
        while True:
            c = read(1 << 24)
            if not c:
                break
            n += len(c)
            if n > MAX_DECOMPRESSED:
                raise AssetError(f"compressed .blend file expands past {MAX_DECOMPRESSED >> 30} GiB", path)
            chunks.append(c)
    except (OSError, EOFError, ValueError, ZstdError) as e:  # zstd/gzip errors
        raise AssetError(f"corrupt compressed .blend file ({type(e).__name__}: {e})", path) from None
    return b"".join(chunks)


def open_blend(path: Path) -> BlendFile:
    return BlendFile(_read_bytes(path), path)


def blend_triangles(path: Path) -> int | None:
    """Triangles the file's own meshes state, over the meshes its objects use (each once):
    Σ (corners − 2·faces) (``totloop``/``totpoly``), or the legacy faces of pre-2.63 files
    (a quad as two), whichever is larger. A lower bound for a single-scene file: modifiers,
    instances and linked meshes add to it."""
    bf = open_blend(path)
    total = 0
    for name_loop, name_poly in (("totloop", "totpoly"), ("corners_num", "faces_num")):
        fl, fp = bf.field("Mesh", name_loop), bf.field("Mesh", name_poly)
        if fl and fp:
            break
    ff = bf.field("Mesh", "totface") or bf.field("Mesh", "totface_legacy")
    fm = bf.field("Mesh", "mface")
    v4 = bf.field("MFace", "v4")
    msize = bf.struct_size("MFace")
    # meshes that objects use, each once (an orphan mesh or a library's renders nothing)
    used = set()
    od = bf.field("Object", "data")
    for _, at in bf.elements("Object"):
        if od is not None:
            used.add(bf.read_int(at + od.offset, od))
    for blk, at in bf.elements("Mesh"):
        if blk.old not in used:
            continue
        n = 0
        if fl and fp:
            n = bf.read_int(at + fl.offset, fl) - 2 * bf.read_int(at + fp.offset, fp)
        if ff:
            nf = bf.read_int(at + ff.offset, ff)
            blk = bf.by_old.get(bf.read_int(at + fm.offset, fm)) if fm is not None and nf > 0 else None
            if blk is not None and v4 is not None and msize and blk.length >= nf * msize:
                # legacy faces (before 2.63): a quad (v4 set) is two triangles
                nf += sum(1 for i in range(nf) if bf.read_int(blk.offset + i * msize + v4.offset, v4))
            n = max(n, nf)
        total += max(n, 0)
    return total


def _scene_block(bf: BlendFile) -> Block | None:
    """The file's current scene (``FileGlobal.curscene``), else its first scene."""
    scenes = [b for b in bf.blocks if b.code == b"SC\0\0"]
    glob = next((b for b in bf.blocks if b.code == b"GLOB"), None)
    f = bf.field("FileGlobal", "curscene") if glob else None
    if f is not None:
        cur = bf.by_old.get(bf.read_int(glob.offset + f.offset, f))
        if cur is not None and cur.code == b"SC\0\0":
            return cur
    return scenes[0] if scenes else None


def blend_scene_name(bf: BlendFile) -> str | None:
    """The name of the scene the file opens with (without the ``SC`` prefix), or None."""
    blk = _scene_block(bf)
    name = bf.id_name(blk) if blk is not None else None
    return name[2:] if name else None


def blend_meters_per_unit(path: Path) -> float | None:
    """Metres per Blender unit of the file's scene: ``unit_settings.scale_length`` (1.0 unless
    the file scales its units; 0 means 1 in Blender)."""
    try:
        bf = open_blend(path)
    except (AssetError, OSError):
        return None  # a bad file fails in pre-flight, with its reason
    blk = _scene_block(bf)
    fp = bf.field_path("Scene", "unit", "scale_length")
    if blk is None or fp is None:
        return 1.0
    s = bf.read_float(blk.offset + fp[0])
    return float(s) if s > 0 and s == s and s != float("inf") else 1.0


def _is_packed(bf: BlendFile, st: str, at: int) -> bool:
    for name in _PACKED.get(st, ()):
        f = bf.field(st, name)
        if f is not None and f.pointer and bf.read_int(at + f.offset, f):
            return True
        if f is not None and not f.pointer and f.type == "ListBase":  # packedfiles: {first, last}
            first = bf.field("ListBase", "first")
            if first is not None and bf.read_int(at + f.offset + first.offset, first):
                return True
    return False


def _packed_data(bf: BlendFile, pf_old: int) -> bytes | None:
    """The bytes of the ``PackedFile`` at old address ``pf_old`` (its ``data`` block, cut to
    its ``size``), or None when the file does not hold them."""
    blk = bf.by_old.get(pf_old)
    fs, fd = bf.field("PackedFile", "size"), bf.field("PackedFile", "data")
    if blk is None or fs is None or fd is None or blk.length < bf.struct_size("PackedFile"):
        return None
    size = bf.read_int(blk.offset + fs.offset, fs)
    data = bf.by_old.get(bf.read_int(blk.offset + fd.offset, fd))
    if data is None or size <= 0:
        return None
    return bytes(bf.data[data.offset:data.offset + min(size, data.length)])


def packed_images(bf: BlendFile):
    """``(image name, bytes)`` of every image packed into the file: ``Image.packedfile``
    (older files) and each of ``Image.packedfiles`` (views, UDIM tiles)."""
    f_one, f_list = bf.field("Image", "packedfile"), bf.field("Image", "packedfiles")
    first, nxt = bf.field("ListBase", "first"), bf.field("ImagePackedFile", "next")
    f_pf = bf.field("ImagePackedFile", "packedfile")
    for blk, at in bf.elements("Image"):
        label = (bf.id_name(blk) or "IM?")[2:]
        olds = []
        if f_one is not None and f_one.pointer:
            olds.append(bf.read_int(at + f_one.offset, f_one))
        if f_list is not None and first is not None and nxt is not None and f_pf is not None:
            item, hops = bf.read_int(at + f_list.offset + first.offset, first), 0
            while item and hops < 4096:  # a list that loops is cut, never followed forever
                b = bf.by_old.get(item)
                if b is None:
                    break
                olds.append(bf.read_int(b.offset + f_pf.offset, f_pf))
                item, hops = bf.read_int(b.offset + nxt.offset, nxt), hops + 1
        for old in olds:
            data = _packed_data(bf, old) if old else None
            if data is not None:
                yield label, data


def _check_packed_images(bf: BlendFile, src: Path, limits: Limits) -> None:
    """Packed images under the pixel budget every format's textures are held to
    (``job.max_texture_px``, read from the image's header): over it, :class:`AssetError`, as
    the same image in an OBJ, glTF or FBX."""
    for label, data in packed_images(bf):
        chk = check_image(data[:1 << 16], limits.texture_px)  # the header is all it needs here
        if chk.problem == "too-large":
            raise AssetError(f"texture {label} (packed in the .blend): {chk.why}", src)


def _sanitise(src: Path, out: ImportDir, boundary: Path, warnings: list[str], seen: dict[Path, str],
              depth: int = 0, bf: BlendFile | None = None, limits: Limits | None = None) -> str:
    """Write the sanitised copy of ``src`` (a .blend inside ``boundary``) into ``out``; returns
    its name. Linked libraries are sanitised in turn (``seen``: cycles and repeats); packed
    images over ``limits``' pixel budget fail it."""
    name = f"b{len(seen):03d}_{re.sub(r'[^A-Za-z0-9._-]', '_', src.stem)[-60:] or 'lib'}.blend"
    seen[src] = name
    bf = bf or open_blend(src)
    _check_packed_images(bf, src, limits or Limits())
    data = bytearray(bf.data)
    bf.data = data
    folder = src.parent
    for st, names in PATH_FIELDS.items():
        fields = [bf.field(st, n) for n in names]
        fields = [f for f in fields if f is not None and not f.pointer and f.type == "char" and f.size >= 8]
        if not fields:
            continue
        for blk, at in bf.elements(st):
            packed = _is_packed(bf, st, at)
            for f in fields:
                raw = bf.read_str(at + f.offset, f)
                if not raw or raw.startswith(b"<builtin>"):
                    continue
                text = raw.decode("utf-8", "replace")
                what = _LABEL.get(st, st)
                if packed:
                    # used from the packed data: the path is never opened, and is kept neutral
                    new = b""
                else:
                    # "//" is the file's folder; anything else (absolute, a drive, a bare name
                    # Blender resolves against its working folder) is judged against the folder
                    # too and, when followed, rewritten to a "//" copy
                    rel = text[2:] if text.startswith("//") else text
                    tiles = None
                    if st == "Image" and any(t in rel for t in TILE_TOKENS):  # a UDIM tile set
                        tiles, ref = resolve_tile_set(folder, rel, boundary=boundary)
                    else:
                        ref = resolve_reference(folder, rel, uri=False, boundary=boundary)
                    if ref.target is None:
                        kind = "reference-outside" if ref.problem == "outside" else (
                            "texture-missing" if st == "Image" else "reference-outside")
                        detail = "outside the asset folder" if ref.problem == "outside" else ref.why
                        warnings.append(warning(kind, f"{what} {text} not followed ({detail})"))
                        new = b""
                    elif st == _LIBRARY:
                        if depth >= 16:
                            raise AssetError(f"linked libraries nested deeper than 16 ({text})", src)
                        sub = seen.get(ref.target) or _sanitise(ref.target, out, boundary, warnings, seen, depth + 1,
                                                                 limits=limits)
                        new = b"//" + sub.encode()
                    elif tiles:
                        new = b"//" + out.tile_set(tiles, rel.replace("\\", "/").rpartition("/")[2]).encode()
                    else:
                        if st == "Image":  # Blender loads it as it is: the budget of every format

                            check_texture_budget(ref.target, text, limits or Limits(), src)
                        new = b"//" + out.name_for(ref.target).encode()
                if len(new) >= f.size:
                    new = b""
                start = at + f.offset
                data[start:start + f.size] = new + b"\0" * (f.size - len(new))
    (out.root / name).write_bytes(bytes(data))
    return name


_LABEL = {"Library": "linked library", "Image": "image", "bSound": "sound", "VFont": "font",
          "MovieClip": "movie clip", "CacheFile": "cache file", "Volume": "volume file",
          "MeshCacheModifierData": "mesh cache", "NodeShaderTexIES": "IES file",
          "NodeShaderScript": "OSL script", "PointCache": "point cache", "FluidDomainSettings": "fluid cache"}


def prepare_blend(path: Path, out: ImportDir, limits: Limits) -> PreparedInput:
    try:
        return _prepare_blend(path, out, limits)
    except (struct.error, IndexError, ValueError, KeyError, UnicodeDecodeError) as e:
        raise AssetError(f"corrupt .blend file ({type(e).__name__}: {e})"[:200], path) from None


def _prepare_blend(path: Path, out: ImportDir, limits: Limits) -> PreparedInput:
    """Check a .blend and write its sanitised copy (uncompressed) into ``out``: every path it
    names is a checked copy in the import folder or zeroed (module docstring). The importer
    appends the mesh objects of the scene the file opens with (``importer_options['scene']``)."""
    warnings: list[str] = []
    bf = open_blend(path)
    scene = blend_scene_name(bf)
    if scene is None:
        raise AssetError(".blend file has no scene", path)
    name = _sanitise(path, out, path.parent, warnings, {}, bf=bf, limits=limits)
    # duplicates: a library shared by several users is warned about once per reference
    prep = PreparedInput(path, out.root / name, "blend", list(dict.fromkeys(warnings)))
    prep.importer_options["scene"] = scene
    return prep


#: The registry entry (orgdata.meshes.formats): Blender's own file, Z up, metres × the
#: scene's unit scale.
ENTRIES = (MeshFormat("Blender", (".blend",), "blend", prepare_blend, blend_triangles, fixed_fact("z"),
                      renderers=frozenset({"blender"}), meters_per_unit=blend_meters_per_unit,
                      up_axis_by_spec=True),)
