"""PLY and STL pre-flight: magic, size, PLY's float vertex colours and its ``comment
TextureFile`` reference.

Every colour a PLY carries reaches the image. Blender's PLY importer reads vertex colours
(``red``/``green``/``blue`` on ``vertex``) and UVs, but neither face colours nor the
``TextureFile`` image: a PLY whose colour is in those (face colours and no vertex colours; a
``TextureFile`` inside the asset's folder with per-vertex ``s``/``t``, ``u``/``v``,
``texture_u``/``texture_v`` or a face ``texcoord`` list) is converted to a GLB in pre-flight
(:mod:`orgdata.meshes.convert`: face colours become per-corner vertex colours, the texture a
glTF base-colour texture) and imported as glTF by both renderers. A ``TextureFile`` without
texture coordinates cannot be mapped: ``texture-unmapped`` warning. ASCII data with blank or
``comment`` lines between its rows (which Blender's reader fails on with "unknown error") is
read without them.
"""
from __future__ import annotations

import re
import struct
from pathlib import Path

import numpy as np

from .base import AssetError, Limits, MeshFormat, PreparedInput, fixed_fact, vertex_color_verdict
from .images import follow_texture
from .refs import ImportDir, warning
from .convert import ContainedResolver, write_glb

__all__ = ["prepare_ply", "prepare_stl", "ply_triangles", "stl_triangles"]

_TEXTURE_FILE = re.compile(rb"^(comment|obj_info)[ \t]+TextureFile[ \t]+([^\r\n]*?)[ \t]*(\r?)$", re.M | re.I)


def prepare_ply(path: Path, out: ImportDir, limits: Limits) -> PreparedInput:
    data = path.read_bytes()
    if not data.startswith(b"ply"):
        raise AssetError("not a valid PLY file (bad magic)", path)
    end = data.find(b"end_header")
    if end < 0:
        raise AssetError("not a valid PLY file (no end_header)", path)
    header, body = data[:end], data[end:]
    warnings: list[str] = []
    elements = _elements(header)
    clean = _ascii_rows_only(header, body)
    changed = clean is not None
    if changed:
        body = clean
    fixed = _fix_ply_colors(header, body, warnings)
    if fixed is not None:
        header, body = fixed
        changed = True
    followed: list[str] = []

    def texture(m: re.Match) -> bytes:
        ref = m.group(2).decode("utf-8", errors="replace")
        name = follow_texture(path.parent, ref, "TextureFile", out, limits, warnings, path)
        if name is not None:
            followed.append(ref)
            return m.group(1) + b" TextureFile " + name.encode() + m.group(3)
        return b"comment" + m.group(3)

    if _TEXTURE_FILE.search(header):
        header = _TEXTURE_FILE.sub(texture, header)
        changed = True
    uv = _has_uv(elements)
    if followed and not uv:
        warnings.append(warning("texture-unmapped", f"TextureFile {followed[0]}: the PLY has no texture "
                                                    "coordinates to map it with: not rendered"))
    glb = (followed and uv) or _has_face_colours(elements)
    if not changed and not glb:
        return PreparedInput(path, path, "ply", [])
    dst = out.main_path(path)
    dst.write_bytes(header + body)
    if glb:
        return _ply_as_glb(dst, path, out, limits, warnings)
    return PreparedInput(path, dst, "ply", warnings)


def _elements(header: bytes) -> list[tuple[str, list[str]]]:
    """``[(element name, [property names])]`` in header order (a list property by its name)."""
    elems: list[tuple[str, list[str]]] = []
    for line in header.decode("ascii", errors="replace").splitlines():
        t = line.split()
        if len(t) >= 3 and t[0] == "element":
            elems.append((t[1], []))
        elif len(t) >= 3 and t[0] == "property" and elems:
            elems[-1][1].append(t[-1].lower())
    return elems


def _props(elements, name: str) -> set[str]:
    return next((set(p) for e, p in elements if e == name), set())


def _has_face_colours(elements) -> bool:
    """Colours on ``face`` and none on ``vertex`` (vertex colours are Blender's own and win)."""
    return bool(_props(elements, "face") & _COLOR_NAMES) and not (_props(elements, "vertex") & _COLOR_NAMES)


_UV_PAIRS = (("s", "t"), ("u", "v"), ("texture_u", "texture_v"), ("texture_s", "texture_t"))


def _has_uv(elements) -> bool:
    v = _props(elements, "vertex")
    return any(a in v and b in v for a, b in _UV_PAIRS) or "texcoord" in _props(elements, "face")


def _ascii_rows_only(header: bytes, body: bytes) -> bytes | None:
    """An ASCII body (``body`` starts at ``end_header``) without the blank and ``comment``
    lines among its data rows, or None when it has none (or is binary)."""
    if not re.search(rb"^format\s+ascii\b", header, re.M):
        return None
    nl = body.find(b"\n")
    start, payload = body[:nl + 1], body[nl + 1:].rstrip(b"\r\n")
    if b"comment" not in payload and not re.search(rb"(^|\n)[ \t\r]*(\n|$)", payload):
        return None
    rows = payload.split(b"\n")
    keep = [r for r in rows if r.strip() and not r.lstrip().startswith(b"comment")]
    if len(keep) == len(rows):
        return None
    return start + b"\n".join(keep) + b"\n"


def _ply_as_glb(ply: Path, source: Path, out: ImportDir, limits: Limits, warnings: list[str]) -> PreparedInput:
    """The sanitised PLY ``ply`` (in the import folder; its ``TextureFile`` a checked copy
    there) as a GLB whose colours are the PLY's: its texture, else its face colours as
    per-corner vertex colours."""
    import trimesh  # lazy: trimesh, seconds of start-up

    try:
        mesh = trimesh.load(str(ply), file_type="ply", resolver=ContainedResolver(out.root), process=False)
    except Exception as e:  # noqa: BLE001 - trimesh's reader on a file Blender's would have read
        raise AssetError(f"PLY conversion failed: {type(e).__name__}: {' '.join(str(e).split())[:160]}",
                         source) from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise AssetError("zero triangles (no faces)", source)
    if mesh.visual.kind == "face":
        fc = np.asarray(mesh.visual.face_colors, dtype=np.uint8)
        T = np.asarray(mesh.faces)
        mesh = trimesh.Trimesh(np.asarray(mesh.vertices)[T.ravel()], np.arange(3 * len(T)).reshape(-1, 3),
                               vertex_colors=np.repeat(fc, 3, axis=0), process=False)
    return write_glb(trimesh.Scene(mesh), out, source, out.up_axis or "y", limits, warnings)


_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
              "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
              "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}
_COLOR_NAMES = {"red", "green", "blue", "r", "g", "b", "diffuse_red", "diffuse_green", "diffuse_blue"}


def _vertex_props(header: bytes) -> tuple[str, int, list[tuple[str, str]]] | None:
    """(format, vertex count, [(name, type)]) when ``vertex`` is the first element and has
    scalar properties only (the layout every exporter writes); None otherwise."""
    fmt, elems = None, []
    for line in header.decode("ascii", errors="replace").splitlines():
        t = line.split()
        if len(t) >= 2 and t[0] == "format":
            fmt = t[1]
        elif len(t) >= 3 and t[0] == "element":
            elems.append((t[1], int(t[2]) if t[2].isdigit() else -1, []))
        elif len(t) >= 3 and t[0] == "property" and elems:
            elems[-1][2].append(None if t[1] == "list" or t[1] not in _PLY_TYPES else (t[2], t[1]))
    if not elems or elems[0][0] != "vertex" or elems[0][1] <= 0 or None in elems[0][2]:
        return None
    return fmt, elems[0][1], elems[0][2]


def _fix_ply_colors(header: bytes, body: bytes, warnings: list[str]) -> tuple[bytes, bytes] | None:
    """(header, body) with float vertex colours made renderable, or None when they already are:
    NaN/inf drops the colours (the properties are renamed, the data stays), values outside
    [0, 1] are clamped."""
    lay = _vertex_props(header)
    if lay is None:
        return None
    fmt, n, props = lay
    cols = [i for i, (name, typ) in enumerate(props) if name.lower() in _COLOR_NAMES and _PLY_TYPES[typ][0] == "f"]
    if not cols:
        return None
    nl = body.find(b"\n")
    start, payload = body[:nl + 1], body[nl + 1:]
    if fmt == "ascii":
        lines = payload.split(b"\n", n)
        if len(lines) <= n:
            return None  # truncated: the importer says so
        try:
            table = [ln.split() for ln in lines[:n]]
            c = np.array([[row[i] for i in cols] for row in table]).astype(np.float64)
        except (IndexError, ValueError):
            return None
    elif fmt in ("binary_little_endian", "binary_big_endian"):
        order = "<" if fmt == "binary_little_endian" else ">"
        dt = np.dtype([(f"p{i}", order + _PLY_TYPES[typ]) for i, (_, typ) in enumerate(props)])
        if len(payload) < n * dt.itemsize:
            return None
        arr = np.frombuffer(payload, dt, count=n)
        c = np.stack([arr[f"p{i}"].astype(np.float64) for i in cols], axis=1)
    else:
        return None
    verdict, why = vertex_color_verdict(c)
    if not verdict:
        return None
    warnings.append(warning("vertex-colors", why))
    if verdict == "drop":
        names = {props[i][0] for i in cols}
        out, in_vertex = [], False
        for line in header.split(b"\n"):
            t = line.split()
            if t[:1] == [b"element"]:
                in_vertex = t[1:2] == [b"vertex"]
            elif in_vertex and len(t) == 3 and t[0] == b"property" and t[2].decode() in names:
                line = line.replace(t[2], b"orgdata_dropped_" + t[2])
            out.append(line)
        return b"\n".join(out), body
    c = np.clip(c, 0.0, 1.0)
    if fmt == "ascii":
        for row, vals in zip(table, c):
            for i, v in zip(cols, vals):
                row[i] = b"%.6g" % v
        payload = b"\n".join([b" ".join(row) for row in table] + [lines[n]])
    else:
        fixed = arr.copy()
        for j, i in enumerate(cols):
            fixed[f"p{i}"] = c[:, j]
        payload = fixed.tobytes() + payload[n * dt.itemsize:]
    return header, start + payload


def prepare_stl(path: Path, out: ImportDir, limits: Limits) -> PreparedInput:
    with open(path, "rb") as f:
        head = f.read(84)
    if len(head) < 84 and not head.lstrip().lower().startswith(b"solid"):
        raise AssetError("not a valid STL file (too short)", path)
    return PreparedInput(path, path, "stl", [])


def stl_triangles(path: Path) -> int:
    """The facet count (binary STL: the header's, when the file size agrees; ASCII: ``endfacet``s)."""
    with open(path, "rb") as f:
        head = f.read(84)
    size = path.stat().st_size
    if len(head) == 84 and 84 + 50 * struct.unpack_from("<I", head, 80)[0] == size:
        return int(struct.unpack_from("<I", head, 80)[0])
    return path.read_bytes().count(b"endfacet")


def ply_triangles(path: Path) -> int | None:
    """The header's ``element face`` count."""
    with open(path, "rb") as f:
        header = f.read(65536).split(b"end_header", 1)[0]
    m = re.search(rb"^element\s+face\s+(\d+)", header, re.M)
    return int(m.group(1)) if m else None


#: The registry entries (orgdata.meshes.formats).
ENTRIES = (MeshFormat("PLY", (".ply",), "ply", prepare_ply, ply_triangles, fixed_fact(None)),
           MeshFormat("STL", (".stl",), "stl", prepare_stl, stl_triangles, fixed_fact(None)))
