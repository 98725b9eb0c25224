"""OBJ/MTL pre-flight: text check, NaN coordinates, vertex colours, ``mtllib`` and ``map_*``."""
from __future__ import annotations

import re
import warnings as _warnings
from pathlib import Path

import numpy as np

from .base import AssetError, Limits, MeshFormat, PreparedInput, fixed_fact, vertex_color_verdict
from .images import follow_texture
from .refs import ImportDir, resolve_reference, warning

__all__ = ["prepare_obj", "obj_triangles"]

# NaN/inf among the first three numbers of a `v` line (the coordinates; colours may follow).
_OBJ_NONFINITE = re.compile(rb"^[ \t]*v[ \t]+(?:\S+[ \t]+){0,2}[-+]?(?:nan|inf)", re.I | re.M)
_OBJ_VERTEX = re.compile(rb"^[ \t]*v[ \t]", re.M)
# `v x y z r g b`: the coordinates and the three colour fields.
_OBJ_COLOR_V = re.compile(rb"^([ \t]*v[ \t]+\S+[ \t]+\S+[ \t]+\S+)[ \t]+(\S+)[ \t]+(\S+)[ \t]+(\S+)[ \t]*(?=\r?$)",
                          re.M)
# `f` lines' bodies, and in them each corner's vertex index (the number before any `/`).
_OBJ_FACE = re.compile(rb"^[ \t]*f[ \t]+([^\r\n]*)", re.M)
_OBJ_CORNER = re.compile(rb"(?<![^ \t])[-+]?\d+")
_MTLLIB = re.compile(rb"^[ \t]*mtllib\b", re.M | re.I)
_MTLLIB_LINE = re.compile(rb"^[ \t]*mtllib(?:[ \t]+([^\r\n]*)|(?=\r?$))", re.M | re.I)
# MTL texture statements; the file name is what is left after the options.
_MTL_MAP = re.compile(r"^(\s*)(map_\w+|bump|disp|decal|refl|norm)(\s+)(.*?)\s*$", re.I)
_MTL_OPT_ARGS = {"-blendu": 1, "-blendv": 1, "-boost": 1, "-mm": 2, "-o": 3, "-s": 3, "-t": 3,
                 "-texres": 1, "-clamp": 1, "-bm": 1, "-imfchan": 1, "-type": 1, "-cc": 1}


def _split_map_args(rest: str) -> tuple[str, str]:
    """(options, file name) of an MTL map statement's arguments (``-o``/``-s``/``-t`` take 1–3
    numbers, the other options their fixed count)."""
    toks = rest.split()
    i = 0
    while i < len(toks) and toks[i].lower() in _MTL_OPT_ARGS:
        n = _MTL_OPT_ARGS[toks[i].lower()]
        i += 1
        taken = 0
        while taken < n and i < len(toks) and (n != 3 or re.match(r"^[-+.\d]", toks[i])):
            i += 1
            taken += 1
    return " ".join(toks[:i]), " ".join(toks[i:])


def _check_text(data: bytes, path: Path, what: str) -> None:
    head = data[:65536]
    if b"\x00" in head:
        raise AssetError(f"not a text {what} file (binary data)", path)
    bad = sum(1 for b in head if b < 9 or 13 < b < 32)
    if head and bad > 0.01 * len(head):
        raise AssetError(f"not a text {what} file (binary data)", path)


def _fix_vertex_colors(data: bytes, warnings: list[str]) -> bytes | None:
    """The OBJ with its vertex colours made renderable, or None when they already are (or the
    first vertex has none): any NaN/inf colour drops every vertex's colour (a half-coloured mesh
    renders arbitrarily); finite colours outside [0, 1] are clamped."""
    first = _OBJ_VERTEX.search(data)
    end = data.find(b"\n", first.start())
    if len(data[first.start(): end if end >= 0 else len(data)].split()) < 7:
        return None  # exporters write colours on every vertex or none: no scan of a colourless file
    found = _OBJ_COLOR_V.findall(data)
    if not found:
        return None
    try:
        col = np.array([f[1:] for f in found]).astype(np.float64)
    except ValueError:  # not numbers: the importer decides what this line is
        return None
    verdict, why = vertex_color_verdict(col)
    if not verdict:
        return None
    warnings.append(warning("vertex-colors", why))
    if verdict == "drop":
        return _OBJ_COLOR_V.sub(rb"\1", data)

    def clamp(m: re.Match) -> bytes:
        c = np.clip(np.array(m.groups()[1:]).astype(np.float64), 0.0, 1.0)
        return m.group(1) + b" " + b" ".join(b"%.6g" % x for x in c)

    return _OBJ_COLOR_V.sub(clamp, data)


def prepare_obj(path: Path, out: ImportDir, limits: Limits) -> PreparedInput:
    data = path.read_bytes()
    _check_text(data, path, "OBJ")
    if not _OBJ_VERTEX.search(data):
        raise AssetError("imports no mesh (OBJ has no vertices)", path)
    low = data.lower()
    # the line regex is slow on a 50 MB file: run it only when the letters are there at all
    m = _OBJ_NONFINITE.search(data) if (b"nan" in low or b"inf" in low) else None
    if m:
        line = data[:m.start()].count(b"\n") + 1
        raise AssetError(f"NaN/inf vertex coordinates (line {line})", path)
    _check_face_indices(data, path)
    warnings: list[str] = []
    fixed = _fix_vertex_colors(data, warnings)
    data = data if fixed is None else fixed
    has_mtl = b"mtllib" in low and _MTLLIB.search(data)
    if not has_mtl and fixed is None:
        return PreparedInput(path, path, "obj", [])  # no references to follow: import it as it is
    folder = path.parent
    mtl_names: dict[Path, str] = {}

    def mtllib(m: re.Match) -> bytes:
        rest = (m.group(1) or b"").decode("utf-8", errors="replace").strip()
        # one name with spaces when that is a file, else names separated by whitespace
        whole = resolve_reference(folder, rest, uri=False)
        refs = [rest] if whole.target is not None else rest.split()
        kept = []
        for ref in refs:
            r = resolve_reference(folder, ref, uri=False)
            if r.problem == "outside":
                warnings.append(warning("reference-outside", f"mtllib {ref} not followed ({r.why})"))
            elif r.problem:
                warnings.append(warning("texture-missing", f"material library {ref} not found: flat material used"))
            else:
                if r.target not in mtl_names:
                    mtl_names[r.target] = _copy_mtl(folder, r.target, out, limits, warnings, path)
                kept.append(mtl_names[r.target])
        return ("mtllib " + " ".join(kept)).encode() if kept else b""

    data = _MTLLIB_LINE.sub(mtllib, data)
    dst = out.main_path(path)
    dst.write_bytes(data)
    return PreparedInput(path, dst, "obj", warnings)


def _check_face_indices(data: bytes, path: Path) -> None:
    """Raise :class:`AssetError` when a face corner names a vertex the file does not have:
    index 0, or past the ``v`` lines counted from either end (OBJ indices start at 1; negative
    ones count back from the last vertex). Blender's importer would drop such a face and trimesh
    wrap or fail on it: one verdict for both renderers, as for glTF and OFF."""
    bodies = _OBJ_FACE.findall(data) if b"f" in data else []
    if not bodies:
        return
    joined = b" ".join(bodies)
    corners = len(joined.split())
    slashes, empty = joined.count(b"/"), joined.count(b"//")
    idx = None
    if corners and slashes % corners == 0 and slashes <= 2 * corners and empty in (0, corners):
        # every corner written the same way (`v`, `v/t`, `v/t/n` or `v//n`): parse all numbers at once
        k = slashes // corners + 1
        with _warnings.catch_warnings():  # text that is not all integers parses short: caught below
            _warnings.simplefilter("ignore")
            nums = np.fromstring(joined.replace(b"//", b"/0/").replace(b"/", b" ").decode("ascii", "replace"),
                                 dtype=np.int64, sep=" ")
        if len(nums) == k * corners:
            idx = nums[::k]
    if idx is None:  # mixed corner forms: each corner's first number
        idx = np.array(_OBJ_CORNER.findall(joined) or [b"1"]).astype(np.int64)
    lo, hi = int(idx.min()), int(idx.max())
    if lo != 0 and not (idx == 0).any():
        nv = data.count(b"\nv ") + data.count(b"\nv\t") + int(data.startswith((b"v ", b"v\t")))
        if hi <= nv and -lo <= nv:
            return
    nv = len(_OBJ_VERTEX.findall(data))  # exact (indented `v` lines too) before failing the file
    bad = (idx == 0) | (idx > nv) | (idx < -nv)
    if bad.any():
        raise AssetError(f"face index {int(idx[np.argmax(bad)])} out of range (the OBJ has {nv} vertices, "
                         "numbered from 1)", path)


def _copy_mtl(folder: Path, mtl: Path, out: ImportDir, limits: Limits, warnings: list[str],
              source: Path) -> str:
    """Write a sanitised copy of ``mtl`` (every map checked, copied and renamed, or dropped)."""
    lines = []
    for line in mtl.read_text(encoding="utf-8", errors="replace").splitlines(keepends=True):
        m = _MTL_MAP.match(line)
        if not m:
            lines.append(line)
            continue
        stmt = m.group(2)
        opts, ref = _split_map_args(m.group(4))
        if not ref:
            lines.append("\n")
            continue
        # maps resolve against the MTL's own folder and must stay inside the asset's folder
        name = follow_texture(mtl.parent, ref, stmt, out, limits, warnings, source, boundary=folder)
        if name is not None:
            lines.append(f"{m.group(1)}{stmt} {opts + ' ' if opts else ''}{name}\n")
            continue
        lines.append("\n")
    return out.add_bytes(mtl.name, "".join(lines).encode("utf-8"))


def obj_triangles(path: Path) -> int:
    """A lower bound on the triangles of an OBJ: its ``f`` lines."""
    data = path.read_bytes()
    return data.count(b"\nf ") + data.count(b"\nf\t") + int(data.startswith((b"f ", b"f\t")))


#: The registry entry (orgdata.meshes.formats).
ENTRIES = (MeshFormat("Wavefront OBJ", (".obj",), "obj", prepare_obj, obj_triangles, fixed_fact(None), empty_ok=True),)
