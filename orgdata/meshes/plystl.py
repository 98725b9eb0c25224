"""PLY and STL pre-flight: magic, size, PLY's float vertex colours and its ``comment
TextureFile`` reference.

Every colour a PLY carries reaches the image. Blender's PLY importer reads vertex colours
(``red``/``green``/``blue`` on ``vertex``) and UVs, but neither face colours nor the
``TextureFile`` image: a PLY whose colour is in those (face colours; a ``TextureFile`` inside
the asset's folder with per-vertex ``s``/``t``, ``u``/``v``, ``texture_u``/``texture_v`` or a face
``texcoord`` list) is converted to a GLB in pre-flight (:mod:`orgdata.meshes.convert`: face
colours become per-corner vertex colours, the texture a glTF base-colour texture) and imported
as glTF by both renderers. One surface shows one colour source, and a colour the file carries
that is not shown is said (``colors-unread``): face colours win over vertex colours (they are
the more specific), a mapped texture over both. A ``TextureFile`` without texture coordinates
cannot be mapped: ``texture-unmapped`` warning. ASCII data with blank or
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
    _check_face_indices(header, body, path)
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
    textured = bool(followed and uv)
    on_faces = _has_face_colours(elements)
    on_vertices = bool(_props(elements, "vertex") & _COLOR_NAMES)
    if textured and (on_faces or on_vertices):
        which = " and ".join(n for n, y in (("vertex", on_vertices), ("face", on_faces)) if y)
        warnings.append(warning("colors-unread", f"the PLY's {which} colours are not rendered: its TextureFile "
                                                 f"{followed[0]} colours the surface"))
    elif on_faces and on_vertices:
        warnings.append(warning("colors-unread", "the PLY carries vertex and face colours: its face colours "
                                                 "(the more specific) are rendered, its vertex colours not"))
    glb = textured or on_faces
    if not changed and not glb:
        return PreparedInput(path, path, "ply", [])
    dst = out.main_path(path)
    dst.write_bytes(header + body)
    if glb:
        return _ply_as_glb(dst, path, out, limits, warnings, face_colours=on_faces and not textured)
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
    """Colours on ``face`` (which Blender's reader drops: they are rendered through the GLB, and
    win over vertex colours, being the more specific)."""
    return bool(_props(elements, "face") & _COLOR_NAMES)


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


def _ply_as_glb(ply: Path, source: Path, out: ImportDir, limits: Limits, warnings: list[str],
                face_colours: bool = False) -> PreparedInput:
    """The sanitised PLY ``ply`` (in the import folder; its ``TextureFile`` a checked copy
    there) as a GLB whose colours are the PLY's: its texture, or (``face_colours``) its face
    colours as per-corner vertex colours, whatever vertex colours it also has."""
    import trimesh  # lazy: trimesh, seconds of start-up
    from trimesh.exchange.ply import load_ply  # lazy: trimesh, seconds of start-up

    try:
        if face_colours:
            with open(ply, "rb") as f:
                kw = load_ply(f, resolver=ContainedResolver(out.root), prefer_color="face")
            V, polys, fc = np.asarray(kw.get("vertices", ())), kw.get("faces"), kw.get("face_colors")
            if polys is not None and fc is not None and len(polys) != len(fc):
                # polygons of mixed sizes, already triangulated: their colours go by the file's own
                raw = ((kw.get("metadata") or {}).get("_ply_raw") or {}).get("face", {}).get("data", {})
                polys = next((raw[k] for k in ("vertex_indices", "vertex_index") if k in raw), polys)
            mesh = None
            if polys is not None and fc is not None and len(polys) and len(fc) == len(polys):
                T, of = _fan(polys)
                fc = np.asarray(fc, dtype=np.uint8)
                fc = np.c_[fc, np.full(len(fc), 255, np.uint8)] if fc.shape[1] == 3 else fc
                if len(T) and int(T.max()) < len(V):
                    mesh = trimesh.Trimesh(V[T.ravel()], np.arange(3 * len(T)).reshape(-1, 3),
                                           vertex_colors=np.repeat(fc[of], 3, axis=0), process=False)
        else:
            mesh = trimesh.load(str(ply), file_type="ply", resolver=ContainedResolver(out.root), process=False)
    except Exception as e:  # noqa: BLE001 - trimesh's reader on a file Blender's would have read
        raise AssetError(f"PLY conversion failed: {type(e).__name__}: {' '.join(str(e).split())[:160]}",
                         source) from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise AssetError("zero triangles (no faces)", source)
    return write_glb(trimesh.Scene(mesh), out, source, out.up_axis or "y", limits, warnings)


def _fan(polys) -> tuple[np.ndarray, np.ndarray]:
    """Polygons (an ``(n, k)`` array or a list of index lists) as fan triangles ``(m, 3)`` and,
    per triangle, the index of its polygon ``(m,)`` (a polygon of fewer than 3 corners gives none)."""
    if isinstance(polys, np.ndarray) and polys.ndim == 2:
        n, k = polys.shape
        if k < 3:
            return np.zeros((0, 3), np.int64), np.zeros(0, np.int64)
        j = np.arange(1, k - 1)
        T = np.stack([np.repeat(polys[:, :1], k - 2, 1), polys[:, j], polys[:, j + 1]], axis=2).reshape(-1, 3)
        return T.astype(np.int64), np.repeat(np.arange(n), k - 2)
    tris, of = [], []
    for i, p in enumerate(polys):
        p = np.asarray(p, dtype=np.int64).ravel()
        for j in range(1, len(p) - 1):
            tris.append((p[0], p[j], p[j + 1]))
            of.append(i)
    return np.asarray(tris, np.int64).reshape(-1, 3), np.asarray(of, np.int64)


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


def _face_layout(header: bytes):
    """(format, vertex count, face count, face row dtype, vertex row size) when the file is
    ``vertex`` (scalar properties) then ``face`` whose first property is its index list and the
    others scalars; None for any other layout (not checked here)."""
    lay = _vertex_props(header)
    if lay is None:
        return None
    fmt, nv, vprops = lay
    elems = []
    for line in header.decode("ascii", errors="replace").splitlines():
        t = line.split()
        if len(t) >= 3 and t[0] == "element":
            elems.append((t[1], int(t[2]) if t[2].isdigit() else -1, []))
        elif len(t) >= 3 and t[0] == "property" and elems:
            elems[-1][2].append(t[1:])
    if len(elems) < 2 or elems[1][0] != "face" or elems[1][1] <= 0:
        return None
    fprops = elems[1][2]
    if not fprops or fprops[0][0] != "list" or len(fprops[0]) != 4 or any(p[0] == "list" for p in fprops[1:]):
        return None
    if fprops[0][1] not in _PLY_TYPES or fprops[0][2] not in _PLY_TYPES or any(p[0] not in _PLY_TYPES for p in fprops[1:]):
        return None
    order = ">" if fmt == "binary_big_endian" else "<"
    vsize = sum(np.dtype(_PLY_TYPES[t]).itemsize for _, t in vprops)
    return fmt, nv, elems[1][1], (order, fprops), vsize


def _check_face_indices(header: bytes, body: bytes, path: Path) -> None:
    """Raise :class:`AssetError` when a face names a vertex the file lacks (Blender's reader
    drops the face, trimesh fails the file: one verdict for both, as for OBJ, OFF and glTF).
    Checked where the layout is the one exporters write and every face has the same corner
    count; other files are left to the importers."""
    lay = _face_layout(header)
    if lay is None:
        return
    fmt, nv, nf, (order, fprops), vsize = lay
    nl = body.find(b"\n")
    payload = body[nl + 1:]
    if fmt == "ascii":
        rows = payload.split(b"\n", nv + nf)
        have = sum(1 for r in rows[:nv + nf] if r.strip())
        if have < nv + nf:  # Blender's reader fails ("unknown error"), trimesh reads what is there
            raise AssetError(f"truncated PLY file ({have} data rows, the header declares {nv} vertices "
                             f"and {nf} faces)", path)
        first = rows[nv].split()
        if not first or not first[0].isdigit():
            return
        k = int(first[0])
        width = len(first)
        try:
            F = np.array([r.split() for r in rows[nv:nv + nf]], dtype=np.float64)
        except ValueError:
            return  # ragged (mixed corner counts) or not numbers
        if F.ndim != 2 or F.shape[1] != width or not (F[:, 0] == k).all():
            return
        idx = F[:, 1:1 + k]
    elif fmt in ("binary_little_endian", "binary_big_endian"):
        ct, it = _PLY_TYPES[fprops[0][1]], _PLY_TYPES[fprops[0][2]]
        start = nv * vsize
        if len(payload) < start + np.dtype(ct).itemsize:
            return
        k = int(np.frombuffer(payload, order + ct, 1, start)[0])
        if k < 3:
            return
        dt = np.dtype([("n", order + ct), ("i", order + it, (k,))]
                      + [(f"p{j}", order + _PLY_TYPES[p[0]]) for j, p in enumerate(fprops[1:])])
        if len(payload) < start + nf * dt.itemsize:
            return
        rec = np.frombuffer(payload, dt, nf, start)
        if not (rec["n"] == k).all():
            return
        idx = rec["i"]
    else:
        return
    bad = (idx < 0) | (idx >= nv)
    if bad.any():
        f = int(np.argmax(bad.any(axis=1)))
        raise AssetError(f"face {f} names vertex {int(idx[bad][0])}, outside the file's {nv} vertices "
                         f"(0..{nv - 1})", path)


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


_STL_NONFINITE = re.compile(rb"^[ \t]*vertex[ \t]+(?:\S+[ \t]+){0,2}[-+]?(?:nan|inf)", re.I | re.M)
_STL_FACET = np.dtype([("normal", "<f4", 3), ("v", "<f4", (3, 3)), ("attr", "<u2")])


def prepare_stl(path: Path, out: ImportDir, limits: Limits) -> PreparedInput:
    with open(path, "rb") as f:
        head = f.read(84)
    if len(head) < 84 and not head.lstrip().lower().startswith(b"solid"):
        raise AssetError("not a valid STL file (too short)", path)
    _check_stl_finite(path, head)
    return PreparedInput(path, path, "stl", [])


def _check_stl_finite(path: Path, head: bytes) -> None:
    """NaN/inf vertex coordinates fail the file (Blender's reader keeps them, trimesh drops the
    facet: the labels would be NaN in one renderer, the file empty in the other)."""
    size = path.stat().st_size
    if len(head) == 84 and 84 + 50 * struct.unpack_from("<I", head, 80)[0] == size:
        facets = np.fromfile(path, dtype=_STL_FACET, offset=84)
        bad = not np.isfinite(facets["v"]).all()
    else:
        data = path.read_bytes()
        low = data.lower()
        bad = (b"nan" in low or b"inf" in low) and _STL_NONFINITE.search(data) is not None
    if bad:
        raise AssetError("NaN/inf vertex coordinates", path)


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
