"""FBX pre-flight (no bpy here): a small reader of the FBX node tree, binary and ASCII.

Binary FBX (``Kaydara FBX Binary``) is a tree of nodes, each a name, a list of typed
properties and child nodes; arrays carry their element count in a header before their (often
zlib-compressed) data, so the triangles a file states are read without decompressing anything
(``PolygonVertexIndex`` has one entry per polygon corner: at least 3 per polygon, so a lower
bound of ``n // 3`` triangles). ASCII FBX (``; FBX 7.x project file``) writes the same tree as
text, arrays as ``*N { a: ... }``.

Texture references live in ``Video`` and ``Texture`` nodes: ``RelativeFilename`` (relative to
the FBX file), ``FileName`` (usually an absolute path on the author's machine), a ``Path``
property, and for embedded images a ``Content`` blob. Blender's importer (ufbx) opens these
paths itself, so pre-flight writes a sanitised copy: every path of these nodes names a checked
copy in the import folder (:mod:`orgdata.meshes.refs`), or a file that does not exist there.
Embedded images are held to the pixel budget like any texture.
"""
from __future__ import annotations

import base64
import binascii
import re
import struct
from dataclasses import dataclass, field
from pathlib import Path

from .base import AssetError, Limits, MeshFormat, PreparedInput
from .images import follow_texture, use_texture_bytes
from .refs import ImportDir, resolve_reference

__all__ = ["FbxNode", "FbxArray", "read_fbx", "prepare_fbx", "fbx_triangles", "fbx_up_axis",
           "fbx_meters_per_unit", "BINARY_MAGIC"]

BINARY_MAGIC = b"Kaydara FBX Binary  \x00"
_SCALAR = {"Y": 2, "C": 1, "I": 4, "F": 4, "D": 8, "L": 8}
_SCALAR_FMT = {"Y": "<h", "C": "<?", "I": "<i", "F": "<f", "D": "<d", "L": "<q"}
_ARRAY = {"f": 4, "d": 8, "l": 8, "i": 4, "b": 1, "c": 1}
#: deflate cannot expand more than ~1032:1; more declared bytes than that cannot be backed
_MAX_DEFLATE_RATIO = 1100
_PATH_NODES = {"filename", "relativefilename"}
_PATH_PROPS = {"path", "relpath", "filename", "relativefilename"}


@dataclass(frozen=True)
class FbxArray:
    """An array property: ``code`` (f d l i b), element ``length`` (from its header), and the
    ``encoding`` (1: zlib) of its ``nbytes`` stored bytes (not read)."""

    code: str
    length: int
    encoding: int
    nbytes: int


@dataclass
class FbxNode:
    """One node: ``name``, ``props`` (int/float/bool/str/bytes/:class:`FbxArray`), ``children``.
    ``raw``: each property's encoded bytes (binary), or ``spans``: each property's byte range in
    the text (ASCII); ``span``: the node's own byte range (ASCII)."""

    name: str
    props: list
    children: list["FbxNode"] = field(default_factory=list)
    raw: list[bytes] | None = None
    sentinel: bool = False
    spans: list[tuple[int, int]] | None = None
    span: tuple[int, int] = (0, 0)

    def child(self, name: str) -> "FbxNode | None":
        return next((c for c in self.children if c.name == name), None)

    def walk(self):
        yield self
        for c in self.children:
            yield from c.walk()


@dataclass
class FbxFile:
    binary: bool
    version: int
    nodes: list[FbxNode]
    data: bytes
    #: binary: the bytes after the top-level end record (footer), kept as they are
    tail: bytes = b""


# ------------------------------------------------------------------------------ binary
def _read_binary(data: bytes) -> FbxFile:
    if len(data) < 27 or data[21:23] != b"\x1a\x00":
        raise ValueError("bad binary header")
    version = struct.unpack_from("<I", data, 23)[0]
    wide = version >= 7500
    hdr = struct.Struct("<QQQB" if wide else "<IIIB")
    n = len(data)

    def node_at(pos: int, depth: int) -> tuple[FbxNode | None, int]:
        if depth > 64:
            raise ValueError("nodes nested more than 64 deep")
        if pos + hdr.size > n:
            raise ValueError(f"truncated (node header at byte {pos} runs past the end, {n} bytes)")
        end, nprops, plen, nlen = hdr.unpack_from(data, pos)
        if end == 0 and nprops == 0 and plen == 0 and nlen == 0:
            return None, pos + hdr.size  # end record
        p = pos + hdr.size
        if end > n:
            raise ValueError(f"truncated (a node ends at byte {end}, past the end of the file, {n} bytes)")
        if end < p + nlen + plen:
            raise ValueError(f"node at byte {pos} is larger than its stated end")
        name = data[p:p + nlen].decode("ascii", errors="replace")
        p += nlen
        props_end = p + plen
        props, raw = [], []
        for _ in range(nprops):
            if p >= props_end:
                raise ValueError(f"node {name!r}: properties run past their stated length")
            code = chr(data[p])
            q = p + 1
            if code in _SCALAR:
                val = struct.unpack_from(_SCALAR_FMT[code], data, q)[0]
                q += _SCALAR[code]
            elif code in _ARRAY:
                length, enc, clen = struct.unpack_from("<III", data, q)
                q += 12
                if enc not in (0, 1):
                    raise ValueError(f"node {name!r}: unknown array encoding {enc}")
                if enc == 0 and clen != length * _ARRAY[code]:
                    raise ValueError(f"node {name!r}: array of {length} elements stored in {clen} bytes")
                if enc == 1 and length * _ARRAY[code] > _MAX_DEFLATE_RATIO * clen + 1024:
                    raise ValueError(f"node {name!r}: array declares {length} elements, more than its "
                                     f"{clen} compressed bytes can hold")
                val = FbxArray(code, length, enc, clen)
                q += clen
            elif code in ("S", "R"):
                ln = struct.unpack_from("<I", data, q)[0]
                q += 4
                val = data[q:q + ln]
                if code == "S":
                    val = val.decode("utf-8", errors="replace")
                q += ln
            else:
                raise ValueError(f"node {name!r}: unknown property type {code!r}")
            if q > props_end:
                raise ValueError(f"node {name!r}: properties run past their stated length")
            props.append(val)
            raw.append(data[p:q])
            p = q
        p = props_end
        children = []
        sentinel = False
        while p < end:
            child, p = node_at(p, depth + 1)
            if child is None:
                sentinel = True
                break
            children.append(child)
        if p != end:
            raise ValueError(f"node {name!r}: children do not end where the node says")
        return FbxNode(name, props, children, raw, sentinel), end

    nodes, pos = [], 27
    while True:
        node, pos = node_at(pos, 0)
        if node is None:
            break
        nodes.append(node)
    return FbxFile(True, version, nodes, data, data[pos:])


def _encode_string(code: str, value: bytes) -> bytes:
    return code.encode() + struct.pack("<I", len(value)) + value


def _write_binary(f: FbxFile) -> bytes:
    wide = f.version >= 7500
    hdr = struct.Struct("<QQQB" if wide else "<IIIB")
    out = bytearray(f.data[:27])

    def put(node: FbxNode) -> None:
        start = len(out)
        out.extend(b"\x00" * hdr.size)
        name = node.name.encode("ascii", errors="replace")
        out.extend(name)
        plist = b"".join(node.raw)
        out.extend(plist)
        for c in node.children:
            put(c)
        if node.children or node.sentinel:
            out.extend(b"\x00" * hdr.size)
        hdr.pack_into(out, start, len(out), len(node.raw), len(plist), len(name))

    for n in f.nodes:
        put(n)
    out.extend(b"\x00" * hdr.size)
    out.extend(f.tail)
    return bytes(out)


# ------------------------------------------------------------------------------ ASCII
_TOKEN = re.compile(rb"""
   (?P<ws>\s+)
  |(?P<comment>;[^\n]*)
  |(?P<name>[A-Za-z_][A-Za-z0-9_|\-]*)[ \t]*:
  |(?P<str>"[^"]*")
  |(?P<nums>[-+]?[0-9.][0-9.eE+\-]*(?:\s*,\s*[-+]?[0-9.][0-9.eE+\-]*)*)
  |(?P<arr>\*[0-9]+)
  |(?P<word>[A-Za-z_][A-Za-z0-9_]*)
  |(?P<open>\{)|(?P<close>\})|(?P<comma>,)
""", re.X)


def _read_ascii(data: bytes) -> FbxFile:
    root = FbxNode("", [], [], spans=[])
    stack = [root]
    cur: FbxNode | None = None  # the node whose properties are being read
    pos, n = 0, len(data)
    while pos < n:
        m = _TOKEN.match(data, pos)
        if m is None:
            if data[pos:pos + 1] == b'"':
                raise ValueError(f"truncated (a string at byte {pos} is not closed)")
            raise ValueError(f"unexpected byte {data[pos:pos + 1]!r} at byte {pos}")
        kind = m.lastgroup
        pos = m.end()
        if kind in ("ws", "comment", "comma"):
            continue
        if kind == "name":
            cur = FbxNode(m.group("name").decode("ascii"), [], [], spans=[], span=(m.start(), m.end()))
            stack[-1].children.append(cur)
        elif kind == "open":
            if cur is None:
                raise ValueError(f"'{{' without a node at byte {m.start()}")
            stack.append(cur)
            cur = None
        elif kind == "close":
            if len(stack) == 1:
                raise ValueError(f"unbalanced '}}' at byte {m.start()}")
            node = stack.pop()
            node.span = (node.span[0], m.end())
            cur = None
        else:
            if cur is None:
                raise ValueError(f"a value outside any node at byte {m.start()}")
            tok = m.group(kind)
            vals: list = []
            if kind == "str":
                vals = [tok[1:-1].decode("utf-8", errors="replace")]
            elif kind == "nums":
                parts = tok.split(b",")
                # short runs are property values (C: "OO",id,id); long ones array data, counted
                vals = [_number(x) for x in parts] if len(parts) <= 16 else [("nums", len(parts))]
            elif kind == "arr":
                vals = [FbxArray("*", int(tok[1:]), 0, 0)]
            else:
                vals = [tok.decode("ascii")]
            for val in vals:
                cur.props.append(val)
                cur.spans.append((m.start(), m.end()))
            cur.span = (cur.span[0], m.end())
    if len(stack) != 1:
        raise ValueError(f"truncated (node {stack[-1].name!r} is not closed)")
    return FbxFile(False, 0, root.children, data)


def _number(tok: bytes):
    t = tok.strip()
    try:
        return int(t)
    except ValueError:
        try:
            return float(t)
        except ValueError:
            raise ValueError(f"bad number {t[:20]!r}") from None


def _is_ascii(data: bytes) -> bool:
    head = data[:4096].lstrip(b"\xef\xbb\xbf \t\r\n")
    return head.startswith(b";") or head.startswith(b"FBXHeaderExtension")


def read_fbx(path: Path, data: bytes | None = None) -> FbxFile:
    """The node tree of an FBX file; :class:`AssetError` naming what is wrong with it."""
    data = path.read_bytes() if data is None else data
    try:
        if data.startswith(BINARY_MAGIC):
            return _read_binary(data)
        if _is_ascii(data):
            return _read_ascii(data)
    except (ValueError, struct.error, RecursionError) as e:
        raise AssetError(f"not a valid FBX file ({e})", path) from None
    if data.startswith(b"Kaydara FBX Binary"):
        raise AssetError("not a valid FBX file (damaged binary header)", path)
    raise AssetError("not a valid FBX file (neither the binary nor the ASCII FBX header)", path)


# ------------------------------------------------------------------------------ facts
def _objects(f: FbxFile) -> list[FbxNode]:
    return [c for n in f.nodes if n.name == "Objects" for c in n.children]


def _count(prop) -> int:
    if isinstance(prop, FbxArray):
        return prop.length
    if isinstance(prop, tuple):  # ASCII FBX 6: the values inline
        return prop[1]
    return 1


def _triangles_of(f: FbxFile) -> int:
    total = 0
    for node in (x for n in f.nodes if n.name == "Objects" for x in n.walk()):
        if node.name == "PolygonVertexIndex" and node.props:
            total += sum(_count(p) for p in node.props) // 3
    return total


def fbx_triangles(path: Path) -> int | None:
    """A lower bound on the triangles (``PolygonVertexIndex`` entries // 3 over every geometry,
    read from the array headers). None when the file has no geometry node."""
    data = path.read_bytes()
    if not data.startswith(BINARY_MAGIC):
        # ASCII: the counts are written before the arrays; no need to tokenise the data
        counts = re.findall(rb"PolygonVertexIndex:\s*\*(\d+)", data)
        if counts:
            return sum(int(c) // 3 for c in counts)
    try:
        f = read_fbx(path, data)
    except AssetError:
        return None
    return _triangles_of(f)


def _global_settings(f: FbxFile) -> dict[str, object]:
    out: dict[str, object] = {}
    for n in f.nodes:
        if n.name != "GlobalSettings":
            continue
        for p70 in n.children:
            if p70.name not in ("Properties70", "Properties60"):
                continue
            for p in p70.children:
                if p.props and isinstance(p.props[0], str) and len(p.props) >= 4:
                    out[p.props[0]] = p.props[-1]
    return out


def _settings(path: Path) -> dict[str, object]:
    """GlobalSettings' properties, read without loading the rest of the file (binary: top-level
    nodes are skipped by their end offsets; ASCII: the block is cut out of the text)."""
    with open(path, "rb") as fh:
        head = fh.read(27)
        if head.startswith(BINARY_MAGIC) and len(head) == 27:
            version = struct.unpack_from("<I", head, 23)[0]
            hdr = struct.Struct("<QQQB" if version >= 7500 else "<IIIB")
            size = path.stat().st_size
            pos = 27
            while pos + hdr.size <= size:
                fh.seek(pos)
                end, _, _, nlen = hdr.unpack(fh.read(hdr.size))
                if end <= pos or end > size:
                    return {}
                if fh.read(nlen) == b"GlobalSettings":
                    fh.seek(0)  # offsets are absolute: the file up to here (GlobalSettings comes early)
                    node = fh.read(end) + b"\x00" * hdr.size
                    try:
                        return _global_settings(_read_binary(node))
                    except (ValueError, struct.error, RecursionError):
                        return {}
                pos = end
            return {}
        data = head + fh.read()
    m = re.search(rb"^GlobalSettings:\s*\{", data, re.M)
    if m is None:
        return {}
    end = data.find(b"\n}", m.end())
    try:
        return _global_settings(_read_ascii(data[m.start():end + 2 if end >= 0 else len(data)]))
    except ValueError:
        return {}


def fbx_up_axis(path: Path) -> str | None:
    """``y`` / ``z`` from GlobalSettings ``UpAxis`` (1 / 2) with ``UpAxisSign`` +1; None when the
    file states another axis (X, or negative: the importer converts those itself) or none."""
    s = _settings(path)
    axis, sign = s.get("UpAxis"), s.get("UpAxisSign", 1)
    if not isinstance(axis, (int, float)) or not isinstance(sign, (int, float)) or sign < 0:
        return None
    return {1: "y", 2: "z"}.get(int(axis))


def fbx_meters_per_unit(path: Path) -> float | None:
    """Metres per file unit: GlobalSettings ``UnitScaleFactor`` (centimetres per unit) / 100."""
    v = _settings(path).get("UnitScaleFactor")
    return float(v) / 100.0 if isinstance(v, (int, float)) and v > 0 else None


# ------------------------------------------------------------------------------ sanitise
def _path_slots(node: FbxNode) -> list[tuple[FbxNode, int, str]]:
    """(node, property index, text) of every path a Video/Texture node names."""
    slots = []
    for c in node.children:
        if c.name.lower() in _PATH_NODES and c.props and isinstance(c.props[0], str):
            slots.append((c, 0, c.props[0]))
        elif c.name in ("Properties70", "Properties60"):
            for p in c.children:
                # FBX 7: P: name, type, label, flags, value; FBX 6: Property: name, type, flags, value
                if (len(p.props) >= 4 and isinstance(p.props[0], str) and p.props[0].lower() in _PATH_PROPS
                        and isinstance(p.props[-1], str)):
                    slots.append((p, len(p.props) - 1, p.props[-1]))
    return slots


def _content(f: FbxFile, node: FbxNode) -> bytes | None:
    c = node.child("Content")
    if c is None or not c.props:
        return None
    if f.binary:
        blob = b"".join(p for p in c.props if isinstance(p, bytes))
    else:
        try:  # exporters split long blobs into strings, each encoded on its own
            blob = b"".join(base64.b64decode(p) for p in c.props if isinstance(p, str))
        except (binascii.Error, ValueError):
            return b"\x00"  # undecodable: checked as an image, dropped with a warning
    return blob or None


def _basename(ref: str) -> str:
    return re.split(r"[\\/]", ref.strip().strip('"'))[-1]


def _connections(f: FbxFile) -> dict[object, list[object]]:
    """parent id → child ids of the object-object connections (``C: "OO", child, parent``)."""
    out: dict[object, list[object]] = {}
    for n in f.nodes:
        if n.name == "Connections":
            for c in n.children:
                if len(c.props) >= 3 and c.props[0] == "OO":
                    out.setdefault(c.props[2], []).append(c.props[1])
    return out


def prepare_fbx(path: Path, out: ImportDir, limits: Limits) -> PreparedInput:
    data = path.read_bytes()
    f = read_fbx(path, data)
    objects = _objects(f)
    media = [o for o in objects if o.name in ("Video", "Texture")]
    if not media:
        return PreparedInput(path, path, "fbx", [])
    warnings: list[str] = []
    edits: dict[tuple[int, int], str] = {}  # (id(node), prop index) → new path
    drop_content: set[int] = set()
    embedded: dict[object, str] = {}  # Video id → the name its packed image is known by
    done: set[int] = set()
    for v in (o for o in media if o.name == "Video"):
        blob = _content(f, v)
        if blob is None:
            continue
        done.add(id(v))
        slots = _path_slots(v)
        base = next((_basename(t) for _, _, t in slots if _basename(t)), "") or "embedded.png"
        label = f"embedded image {base}"
        ok, small = use_texture_bytes(blob, label, out, limits, warnings, path, base)
        if ok and small is not None:
            drop_content.add(id(v))
            name = small
        else:
            if not ok:
                drop_content.add(id(v))
            name = f"missing/{_safe(base)}"  # the packed content is what loads; nothing at this path
        for node, i, _ in slots:
            edits[(id(node), i)] = name
        if v.props:
            embedded[v.props[0]] = name
    children = _connections(f)
    for o in media:
        if id(o) in done:
            continue
        slots = _path_slots(o)
        if not slots:
            continue
        # a Texture whose Video is embedded loads the packed image
        packed = next((embedded[c] for c in children.get(o.props[0] if o.props else None, []) if c in embedded), None)
        if packed is None and o.name == "Texture" and not children:
            packed = next((nm for nm in embedded.values() if nm.rsplit("/", 1)[-1]
                           in {_safe(_basename(t)) for _, _, t in slots}), None)
        name = packed if packed is not None else _follow(path, slots, out, limits, warnings)
        for node, i, _ in slots:
            edits[(id(node), i)] = name
    dst = out.main_path(path)
    dst.write_bytes(_rewrite(f, edits, drop_content))
    # a Video and its Texture name the same file: one warning
    return PreparedInput(path, dst, "fbx", list(dict.fromkeys(warnings)))


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]", "_", name)[-80:] or "texture"


def _follow(path: Path, slots, out: ImportDir, limits: Limits, warnings: list[str]) -> str:
    """The import-folder name of the texture a node's paths name: ``RelativeFilename`` first,
    then the others; a path that does not resolve inside the folder falls back to its file name
    in the asset's folder (where exporters leave textures beside the file). A ``missing/…``
    name (no such file) when none may be followed; the warning is the first path's."""
    folder = path.parent
    refs: dict[str, str] = {}  # path → the statement naming it
    for node, i, text in sorted(slots, key=lambda s: s[0].name.lower() != "relativefilename"):
        if text.strip() and text not in refs:
            refs[text] = node.name if node.name.lower() in _PATH_NODES else f"{node.name} {node.props[0]}"
    if not refs:
        return "missing/texture"
    for ref, what in refs.items():
        if resolve_reference(folder, ref, uri=False).target is not None:
            return follow_texture(folder, ref, what, out, limits, warnings, path) or \
                f"missing/{_safe(_basename(ref))}"
    for ref, what in refs.items():
        base = _basename(ref)
        if base and resolve_reference(folder, base, uri=False).target is not None:
            got = follow_texture(folder, base, what, out, limits, warnings, path)
            return got or f"missing/{_safe(base)}"
    ref, what = next(iter(refs.items()))
    follow_texture(folder, ref, what, out, limits, warnings, path)  # its warning
    return f"missing/{_safe(_basename(ref))}"


def _rewrite(f: FbxFile, edits: dict[tuple[int, int], str], drop_content: set[int]) -> bytes:
    nodes = {id(n): n for top in f.nodes for n in top.walk()}
    if f.binary:
        for (nid, i), text in edits.items():
            nodes[nid].raw[i] = _encode_string("S", text.encode())
        for nid in drop_content:
            c = nodes[nid].child("Content")
            if c is not None:
                c.raw = [_encode_string("R", b"")]
                c.props = [b""]
        return _write_binary(f)
    splices = [(nodes[nid].spans[i], f'"{text}"'.encode()) for (nid, i), text in edits.items()]
    for nid in drop_content:
        c = nodes[nid].child("Content")
        if c is not None and c.spans:
            splices.append(((c.spans[0][0], c.spans[-1][1]), b'""'))
    out, last = [], 0
    for (a, b), new in sorted(splices):
        out += [f.data[last:a], new]
        last = b
    out.append(f.data[last:])
    return b"".join(out)


def _fbx_importer_up_axis(path: Path) -> str:
    """The up axis Blender's FBX importer converts from: the GlobalSettings' (FBX's default Y
    when it states none)."""
    return fbx_up_axis(path) or "y"


#: The registry entry (orgdata.meshes.formats): Blender's FBX importer (ufbx) converts the
#: file's GlobalSettings axes itself.
ENTRIES = (MeshFormat("FBX", (".fbx",), "fbx", prepare_fbx, fbx_triangles, fbx_up_axis,
                      renderers=frozenset({"blender"}), meters_per_unit=fbx_meters_per_unit,
                      importer_up_axis=_fbx_importer_up_axis),)
