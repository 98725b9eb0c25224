"""OFF (Object File Format) pre-flight: read, checked, converted to a GLB (no bpy here).

Our own reader, since trimesh 5.2.5's drops colours and knows only ``OFF``/``COFF``: the
header keyword (optional) is ``[ST][C][N]OFF``; then ``nv nf ne``; ``nv`` vertex lines
``x y z [nx ny nz] [r g b [a]] [u v]``; ``nf`` face lines ``n i0 … i(n-1) [r g b [a]]``
(polygons are fan-triangulated; colours as floats in [0, 1] or integers 0..255; a plain ``OFF``
header whose rows carry 3 or 4 columns more than ``x y z`` has them read as colours when they
can be, else a ``colors-unread:`` warning says they were ignored). Vertex and
face colours are kept (a NaN/inf colour drops them, out-of-range ones are clamped, with a
``vertex-colors:`` warning); normals and texture coordinates are not needed and dropped
(OFF names no texture). Binary OFF, 4-D (``4OFF``) and ``nOFF`` are refused by name. OFF
states no up axis: the run's ``--up-axis`` applies.
"""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from .base import AssetError, Limits, MeshFormat, PreparedInput, check_triangle_budget, fixed_fact, vertex_color_verdict
from .convert import write_glb
from .refs import ImportDir, warning

__all__ = ["prepare_off", "off_triangles", "read_off"]

_KEYWORD = re.compile(r"^(ST)?(C)?(N)?(4)?(n)?OFF$")
_HEAD = 4096
#: The keyword with the vertex count glued to it (``OFF8 6 12``: trimesh's and Geomview-era
#: writers' files read so).
_GLUED = re.compile(r"^((?:ST)?C?N?4?n?OFF)(\d+)$")


def _lines(text: str) -> list[str]:
    out = []
    for ln in text.splitlines():
        ln = ln.split("#", 1)[0].strip()
        if ln:
            out.append(ln)
    return out


def _header(tokens: list[str], path: Path) -> tuple[dict, int]:
    """(flags, index of the counts line) from the first lines' tokens."""
    m = _KEYWORD.match(tokens[0]) if tokens else None
    if m is None:
        return {"st": False, "c": False, "n": False}, 0
    if m.group(4) or m.group(5):
        raise AssetError(f"unsupported OFF variant {tokens[0]} (only 3-D OFF is read)", path)
    if len(tokens) > 1 and tokens[1].upper() == "BINARY":
        raise AssetError("binary OFF is not supported (only ASCII OFF)", path)
    return {"st": bool(m.group(1)), "c": bool(m.group(2)), "n": bool(m.group(3))}, 1


def _counts(line: str, path: Path) -> tuple[int, int]:
    t = line.split()
    try:
        nv, nf = int(t[0]), int(t[1])
    except (IndexError, ValueError):
        raise AssetError(f"not a valid OFF file (bad counts line {line[:60]!r})", path) from None
    if nv < 0 or nf < 0:
        raise AssetError(f"not a valid OFF file (negative counts {nv} {nf})", path)
    return nv, nf


def off_triangles(path: Path) -> int | None:
    """The header's face count (each face is at least one triangle)."""
    with open(path, "rb") as f:
        head = f.read(_HEAD).decode("utf-8", errors="replace")
    lines = _lines(head)
    if not lines:
        return None
    first = lines[0].split()
    if _KEYWORD.match(first[0]):
        rest = first[1:] if len(first) > 1 and first[1].upper() != "BINARY" else []
        counts = " ".join(rest) if len(rest) >= 2 else (lines[1] if len(lines) > 1 else "")
    else:
        counts = lines[0]
    t = counts.split()
    return int(t[1]) if len(t) >= 2 and t[1].isdigit() else None


def _colour(vals: np.ndarray) -> np.ndarray:
    """RGBA in [0, 1] from 3 or 4 columns, integers 0..255 or floats (NaN stays NaN)."""
    if vals.shape[1] == 3:
        vals = np.concatenate([vals, np.ones((len(vals), 1))], axis=1)
    finite = vals[np.isfinite(vals)]
    if finite.size and finite.max() > 1.0 and np.all(finite == np.round(finite)):
        vals = vals / 255.0
    return vals


def read_off(data: bytes, path: Path, notes: list[str] | None = None
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, np.ndarray | None, int]:
    """``(vertices (n, 3), triangles (m, 3) int, vertex RGBA (n, 4) | None, face RGBA (m, 4) |
    None, faces)`` of an ASCII OFF file; :class:`AssetError` naming what is wrong. Columns
    that are not read as colours are said in ``notes`` (warning lines)."""
    if b"\x00" in data[:_HEAD]:
        raise AssetError("not a valid OFF file (binary data)", path)
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        text = data.decode("latin-1")
    lines = _lines(text)
    if not lines:
        raise AssetError("not a valid OFF file (no header)", path)
    first = lines[0].split()
    glued = _GLUED.match(first[0]) if first else None
    if glued:
        first = [glued.group(1), glued.group(2)] + first[1:]
    flags, i = _header(first, path)
    if i == 1 and len(first) >= 3:  # "OFF nv nf ne" on one line
        lines = [first[0], " ".join(first[1:])] + lines[1:]
    if i >= len(lines):
        raise AssetError("truncated OFF file (no counts line)", path)
    nv, nf = _counts(lines[i], path)
    if len(data) < 6 * nv + 8 * nf:  # every vertex line is ≥ 6 bytes, every face ≥ 8
        raise AssetError(f"truncated OFF file ({len(data)} bytes cannot hold {nv} vertices and {nf} faces)", path)
    vlines = lines[i + 1: i + 1 + nv]
    flines = lines[i + 1 + nv: i + 1 + nv + nf]
    if len(vlines) < nv or len(flines) < nf:
        raise AssetError(f"truncated OFF file ({len(vlines)} of {nv} vertices, {len(flines)} of {nf} faces)", path)
    vtok = [ln.split() for ln in vlines]
    width = {len(t) for t in vtok}
    try:
        if len(width) == 1:
            V = np.array(vtok, dtype=np.float64)
        else:  # ragged: pad (a file where only some vertices carry colours)
            w = max(width)
            V = np.full((nv, w), np.nan)
            for k, t in enumerate(vtok):
                V[k, :len(t)] = np.array(t, dtype=np.float64)
    except ValueError as e:
        raise AssetError(f"not a valid OFF file (vertex data: {e})", path) from None
    if nv and min(width) < 3:
        raise AssetError("not a valid OFF file (a vertex has fewer than 3 coordinates)", path)
    xyz = V[:, :3] if nv else np.zeros((0, 3))
    bad = ~np.isfinite(xyz).all(axis=1)
    if bad.any():
        raise AssetError(f"NaN/inf vertex coordinates (vertex {int(np.argmax(bad))})", path)
    vcol = None
    col0 = 3 + (3 if flags["n"] else 0)
    ncol = V.shape[1] - col0 - (2 if flags["st"] else 0) if nv else 0
    if flags["c"] and ncol in (3, 4):
        vcol = _colour(V[:, col0:col0 + ncol])
    elif not any(flags.values()) and ncol in (3, 4) and min(width) == max(width):
        # "OFF" whose rows carry r g b [a] anyway (exporters that omit the C): colours when
        # they can be (integers 0..255 or values in [0, 1]); anything else is said, not guessed
        extra = V[:, 3:3 + ncol]
        ints = np.all(extra == np.round(extra)) and extra.min() >= 0 and extra.max() <= 255
        if np.isfinite(extra).all() and (ints or (extra.min() >= 0 and extra.max() <= 1)):
            vcol = _colour(extra)
        elif notes is not None:
            notes.append(warning("colors-unread", f"vertex rows carry {ncol} more columns than x y z under a "
                                                  f"plain OFF header and they are not colours (values "
                                                  f"{np.nanmin(extra):g} to {np.nanmax(extra):g}): ignored"))
    ftok = [ln.split() for ln in flines]
    fast = _uniform_faces(ftok)
    if fast is not None:
        T, face_rgba, n_poly = fast
    else:
        T, face_rgba, n_poly = _ragged_faces(ftok, path)
    if len(T) and (T.min() < 0 or T.max() >= nv):
        bad_i = int(T.max() if T.max() >= nv else T.min())
        raise AssetError(f"face index out of range (vertices 0..{nv - 1}, index {bad_i})", path)
    return xyz, T, vcol, face_rgba, n_poly


def _fan(idx: np.ndarray) -> np.ndarray:
    """Fan triangles ``(m, k-2, 3)`` of polygons ``idx`` ``(m, k)``."""
    k = idx.shape[1]
    return np.stack([np.repeat(idx[:, :1], k - 2, axis=1), idx[:, 1:-1], idx[:, 2:]], axis=2)


def _uniform_faces(ftok: list[list[str]]):
    """Faces that all have the same vertex count and token count (what exporters write), in
    one array operation; None otherwise."""
    if not ftok or len({len(t) for t in ftok}) != 1:
        return None
    try:
        A = np.array(ftok, dtype=np.float64)
    except ValueError:
        return None
    k = A[0, 0]
    if not (A[:, 0] == k).all() or k < 3 or A.shape[1] < 1 + k or k != int(k):
        return None
    k = int(k)
    idx = A[:, 1:1 + k]
    if not (idx == np.round(idx)).all():
        return None
    T = _fan(idx.astype(np.int64)).reshape(-1, 3)
    extra = A[:, 1 + k:]
    rgba = np.repeat(_colour(extra), k - 2, axis=0) if extra.shape[1] in (3, 4) else None
    return T, rgba, len(A)


def _ragged_faces(ftok: list[list[str]], path: Path):
    tris, cols, n_poly = [], [], 0
    try:
        for t in ftok:
            k = int(t[0])
            if k < 3:
                continue  # points and edges: nothing to render
            if len(t) < 1 + k:
                raise AssetError(f"not a valid OFF file (face {n_poly} lists {len(t) - 1} of {k} indices)", path)
            tris.append(_fan(np.array([t[1:1 + k]], dtype=np.int64))[0])
            extra = t[1 + k:]
            cols.append((np.array(extra, dtype=np.float64) if len(extra) in (3, 4) else None, k - 2))
            n_poly += 1
    except ValueError as e:
        raise AssetError(f"not a valid OFF file (face data: {e})", path) from None
    T = np.concatenate(tris) if tris else np.zeros((0, 3), dtype=np.int64)
    rgba = None
    if cols and all(c is not None for c, _ in cols) and len({len(c) for c, _ in cols}) == 1:
        rgba = np.repeat(_colour(np.stack([c for c, _ in cols])), [n for _, n in cols], axis=0)
    return T, rgba, n_poly


def prepare_off(path: Path, out: ImportDir, limits: Limits) -> PreparedInput:
    import trimesh  # lazy: trimesh, seconds of start-up

    warnings: list[str] = []
    V, T, vcol, fcol, _ = read_off(path.read_bytes(), path, warnings)
    if len(T) == 0:
        raise AssetError("zero triangles (no faces)", path)
    check_triangle_budget(len(T), limits.max_triangles, path)
    colours = None
    for which, c in (("vertex", vcol), ("face", fcol)):
        if c is None or colours is not None:
            continue
        verdict, why = vertex_color_verdict(c)
        if verdict:
            warnings.append(warning("vertex-colors", f"{which} colours: {why}"))
        if verdict == "drop":
            continue
        colours = (which, np.clip(c, 0.0, 1.0))
    if colours is None:
        mesh = trimesh.Trimesh(V, T, process=False)
    elif colours[0] == "vertex":
        mesh = trimesh.Trimesh(V, T, vertex_colors=np.round(colours[1] * 255).astype(np.uint8), process=False)
    else:  # glTF has no face colours: one vertex per corner, coloured by its face
        c = np.round(colours[1] * 255).astype(np.uint8)
        mesh = trimesh.Trimesh(V[T.ravel()], np.arange(3 * len(T)).reshape(-1, 3),
                               vertex_colors=np.repeat(c, 3, axis=0), process=False)
    up = out.up_axis or "y"
    return write_glb(trimesh.Scene(mesh), out, path, up, limits, warnings)


#: The registry entry (orgdata.meshes.formats): converted to a GLB in pre-flight.
ENTRIES = (MeshFormat("OFF", (".off",), "gltf", prepare_off, off_triangles, fixed_fact(None)),)
