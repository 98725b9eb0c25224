"""Pre-import checks and sanitised copies of asset files (no bpy here).

Blender "imports fine" many bad files (NaN vertices become 0.0, an empty OBJ creates nothing) and
both importers follow references outside the asset folder. So before import we read the file
ourselves: check it is what its extension says, scan it for NaN/inf coordinates, and rewrite every
reference (OBJ ``mtllib``, MTL ``map_*``, glTF ``uri``) that is absolute or escapes the asset's own
folder. Only files inside the folder are copied into the temporary import directory.
"""
from __future__ import annotations

import base64
import json
import os
import re
import shutil
import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InputError

__all__ = ["AssetError", "PreparedInput", "prepare_input", "SUPPORTED_SUFFIXES", "triangle_lower_bound"]

SUPPORTED_SUFFIXES = (".obj", ".glb", ".gltf", ".ply", ".stl")


class AssetError(InputError):
    """Bad input asset; ``str(e)`` is a one-line reason (the path is in ``e.path``)."""

    def __init__(self, reason: str, path: str | os.PathLike | None = None):
        super().__init__(reason)
        self.reason = reason
        self.path = None if path is None else str(path)


def check_triangle_budget(n: int | None, max_triangles: int | None, path=None) -> None:
    """Fail (:class:`AssetError`) an asset of ``n`` triangles over ``job.max_triangles``
    (``None`` for either: nothing to check). Called before import with the file's own count and
    after import with the mesh's, since the file's count is only a lower bound."""
    if n is not None and max_triangles is not None and n > max_triangles:
        raise AssetError(f"{n} triangles exceed the triangle budget job.max_triangles = {max_triangles}", path)


@dataclass
class PreparedInput:
    """What to hand to Blender's importer: ``import_path`` (the original, or a sanitised copy in
    ``tmp_dir``), and the warnings collected while checking."""

    source: Path
    import_path: Path
    kind: str  # "obj" | "gltf" | "ply" | "stl"
    warnings: list[str] = field(default_factory=list)


# ------------------------------------------------------------------------------------------
def _inside(folder: Path, ref: str) -> Path | None:
    """The resolved path of a relative reference if it stays inside ``folder``, else None.
    Absolute paths (POSIX or Windows drive style) are never followed."""
    ref = ref.strip().strip('"')
    if not ref or os.path.isabs(ref) or re.match(r"^[A-Za-z]:[\\/]", ref) or ref.startswith("\\"):
        return None
    target = (folder / ref.replace("\\", "/")).resolve()
    try:
        target.relative_to(folder.resolve())
    except ValueError:
        return None
    return target


def _copy_in(folder: Path, target: Path, tmp: Path) -> None:
    dst = tmp / target.relative_to(folder.resolve())
    dst.parent.mkdir(parents=True, exist_ok=True)
    if not dst.exists():
        shutil.copyfile(target, dst)


# --- OBJ ------------------------------------------------------------------------------------
_OBJ_NONFINITE = re.compile(rb"^[ \t]*v[ \t][^\n]*?\b(nan|inf|infinity)\b", re.I | re.M)
_OBJ_VERTEX = re.compile(rb"^[ \t]*v[ \t]", re.M)
# MTL texture statements; the file name is what is left after the options.
_MTL_MAP = re.compile(r"^(\s*)(map_\w+|bump|disp|decal|refl|norm)(\s+)(.*)$", re.I)
_MTL_OPT_ARGS = {"-blendu": 1, "-blendv": 1, "-boost": 1, "-mm": 2, "-o": 3, "-s": 3, "-t": 3,
                 "-texres": 1, "-clamp": 1, "-bm": 1, "-imfchan": 1, "-type": 1, "-cc": 1}


def _split_map_args(rest: str) -> tuple[str, str]:
    """(options, file name) of an MTL map statement's arguments."""
    toks = rest.split()
    i = 0
    while i < len(toks) and toks[i].lower() in _MTL_OPT_ARGS:
        n = _MTL_OPT_ARGS[toks[i].lower()]
        i += 1
        # -o/-s/-t take 1..3 numbers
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


def _prepare_obj(path: Path, tmp: Path) -> PreparedInput:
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
    if b"mtllib" not in low or not re.search(rb"^[ \t]*mtllib", data, re.M | re.I):
        return PreparedInput(path, path, "obj", [])  # no references to follow: import it as it is
    folder = path.parent.resolve()
    warnings: list[str] = []
    text = data.decode("utf-8", errors="replace")
    out_lines = []
    for line in text.splitlines(keepends=True):
        s = line.strip()
        if s.lower().startswith("mtllib"):
            kept = []
            for ref in s.split()[1:]:
                target = _inside(folder, ref)
                if target is None:
                    warnings.append(f"reference outside asset folder not followed: mtllib {ref}")
                elif not target.is_file():
                    warnings.append(f"missing material library {ref}: flat material used")
                else:
                    kept.append(ref)
                    _copy_mtl(folder, target, tmp, warnings)
            out_lines.append(("mtllib " + " ".join(kept) + "\n") if kept else "\n")
        else:
            out_lines.append(line)
    dst = tmp / path.name
    dst.write_text("".join(out_lines), encoding="utf-8")
    return PreparedInput(path, dst, "obj", warnings)


def _copy_mtl(folder: Path, mtl: Path, tmp: Path, warnings: list[str]) -> None:
    dst = tmp / mtl.relative_to(folder)
    dst.parent.mkdir(parents=True, exist_ok=True)
    out = []
    for line in mtl.read_text(encoding="utf-8", errors="replace").splitlines(keepends=True):
        m = _MTL_MAP.match(line)
        if not m:
            out.append(line)
            continue
        opts, ref = _split_map_args(m.group(4))
        # References resolve relative to the MTL's own folder, which is inside the asset folder.
        target = _inside(mtl.parent, ref) if ref else None
        if target is not None:
            try:
                target.relative_to(folder)
            except ValueError:
                target = None
        if target is None:
            warnings.append(f"reference outside asset folder not followed: {m.group(2)} {ref}")
            out.append("\n")
        elif not target.is_file():
            warnings.append(f"missing texture {ref}: flat material used")
            out.append("\n")
        else:
            _copy_in(folder, target, tmp)
            out.append(line)
    dst.write_text("".join(out), encoding="utf-8")


# --- glTF -----------------------------------------------------------------------------------
_COMPONENTS = {5120: np.int8, 5121: np.uint8, 5122: np.int16, 5123: np.uint16, 5125: np.uint32,
               5126: np.float32}
_NCOMP = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT2": 4, "MAT3": 9, "MAT4": 16}


def _read_glb(path: Path, data: bytes) -> tuple[dict, bytes | None]:
    if len(data) < 12 or data[:4] != b"glTF":
        raise AssetError("not a valid glTF file (bad magic)", path)
    version, length = struct.unpack_from("<II", data, 4)
    if version != 2:
        raise AssetError(f"unsupported glTF version {version} (need 2)", path)
    if length > len(data):
        raise AssetError(f"truncated GLB ({len(data)} of {length} bytes)", path)
    off, gj, bin_chunk = 12, None, None
    while off + 8 <= length:
        clen, ctype = struct.unpack_from("<II", data, off)
        if off + 8 + clen > length:
            raise AssetError("truncated GLB (chunk runs past the end)", path)
        chunk = data[off + 8: off + 8 + clen]
        if ctype == 0x4E4F534A and gj is None:
            try:
                gj = json.loads(chunk.decode("utf-8"))
            except (UnicodeDecodeError, json.JSONDecodeError) as e:
                raise AssetError(f"not a valid glTF file (bad JSON chunk: {e.__class__.__name__})", path) from None
        elif ctype == 0x004E4942 and bin_chunk is None:
            bin_chunk = chunk
        off += 8 + clen
    if gj is None:
        raise AssetError("not a valid glTF file (no JSON chunk)", path)
    return gj, bin_chunk


def _write_glb(dst: Path, gj: dict, bin_chunk: bytes | None) -> None:
    js = json.dumps(gj).encode("utf-8")
    js += b" " * (-len(js) % 4)
    parts = [struct.pack("<II", len(js), 0x4E4F534A), js]
    if bin_chunk is not None:
        b = bin_chunk + b"\x00" * (-len(bin_chunk) % 4)
        parts += [struct.pack("<II", len(b), 0x004E4942), b]
    body = b"".join(parts)
    dst.write_bytes(b"glTF" + struct.pack("<II", 2, 12 + len(body)) + body)


def _buffer_bytes(gj: dict, i: int, folder: Path, bin_chunk: bytes | None, path: Path) -> bytes:
    buf = gj["buffers"][i]
    uri = buf.get("uri")
    if uri is None:
        if bin_chunk is None:
            raise AssetError(f"buffer {i} has no data (no uri and no BIN chunk)", path)
        return bin_chunk
    if uri.startswith("data:"):
        try:
            return base64.b64decode(uri.split(",", 1)[1])
        except Exception:
            raise AssetError(f"buffer {i}: bad data URI", path) from None
    target = _inside(folder, uri)
    if target is None:
        raise AssetError(f"buffer {i} references outside the asset folder ({uri})", path)
    if not target.is_file():
        raise AssetError(f"missing buffer file {uri}", path)
    return target.read_bytes()


def _check_positions(gj: dict, folder: Path, bin_chunk: bytes | None, path: Path) -> None:
    """Decode every POSITION accessor (and its min/max) and reject NaN/inf or truncated data."""
    accessors = gj.get("accessors", [])
    views = gj.get("bufferViews", [])
    cache: dict[int, bytes] = {}
    seen = set()
    for mesh in gj.get("meshes", []):
        for prim in mesh.get("primitives", []):
            for key, idx in prim.get("attributes", {}).items():
                if key != "POSITION" or idx in seen:
                    continue
                seen.add(idx)
                try:
                    acc = accessors[idx]
                except (IndexError, TypeError):
                    raise AssetError(f"POSITION accessor {idx} does not exist", path) from None
                for mm in ("min", "max"):
                    if mm in acc and not np.isfinite(np.asarray(acc[mm], dtype=np.float64)).all():
                        raise AssetError("NaN/inf vertex coordinates (accessor bounds)", path)
                if "bufferView" not in acc or acc.get("componentType") != 5126:
                    continue  # sparse-only or quantised: checked after import
                bv = views[acc["bufferView"]]
                b = bv.get("buffer", 0)
                if b not in cache:
                    cache[b] = _buffer_bytes(gj, b, folder, bin_chunk, path)
                raw = cache[b]
                count = int(acc["count"])
                n = _NCOMP.get(acc.get("type", "VEC3"), 3)
                stride = int(bv.get("byteStride", 0)) or 4 * n
                start = int(bv.get("byteOffset", 0)) + int(acc.get("byteOffset", 0))
                need = start + (count - 1) * stride + 4 * n if count else start
                if need > len(raw) or need > int(bv.get("byteOffset", 0)) + int(bv["byteLength"]) + 0:
                    raise AssetError(f"truncated vertex data (accessor {idx} runs past its buffer)", path)
                if count == 0:
                    continue
                arr = np.ndarray((count, n), dtype="<f4", buffer=raw, offset=start, strides=(stride, 4))
                if not np.isfinite(arr).all():
                    raise AssetError("NaN/inf vertex coordinates", path)


def _sanitise_gltf_refs(gj: dict, folder: Path, tmp: Path, warnings: list[str]) -> bool:
    """Rewrite image uris that escape ``folder`` (to a name that does not exist, so the importer
    drops the texture) and copy in-folder files next to the copy. Returns whether JSON changed."""
    changed = False
    for i, img in enumerate(gj.get("images", [])):
        uri = img.get("uri")
        if uri is None or uri.startswith("data:"):
            continue
        target = _inside(folder, uri)
        if target is None:
            warnings.append(f"reference outside asset folder not followed: image {uri}")
            img["uri"] = f"__orgdata_dropped_{i}.png"
            changed = True
        elif not target.is_file():
            warnings.append(f"missing texture {uri}: flat material used")
        else:
            _copy_in(folder, target, tmp)
    for buf in gj.get("buffers", []):
        uri = buf.get("uri")
        if uri and not uri.startswith("data:"):
            target = _inside(folder, uri)
            if target is not None and target.is_file():
                _copy_in(folder, target, tmp)
    return changed


def _prepare_gltf(path: Path, tmp: Path) -> PreparedInput:
    data = path.read_bytes()
    folder = path.parent.resolve()
    warnings: list[str] = []
    if path.suffix.lower() == ".glb":
        gj, bin_chunk = _read_glb(path, data)
    else:
        if data[:4] == b"glTF":
            raise AssetError("binary GLB data in a .gltf file", path)
        try:
            gj = json.loads(data.decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError):
            raise AssetError("not a valid glTF file (not JSON)", path) from None
        bin_chunk = None
    if not isinstance(gj, dict) or "asset" not in gj:
        raise AssetError("not a valid glTF file (no 'asset' object)", path)
    if not gj.get("meshes"):
        raise AssetError("imports no mesh (glTF has no meshes)", path)
    _check_positions(gj, folder, bin_chunk, path)
    has_external = any(x.get("uri") and not x["uri"].startswith("data:")
                       for x in gj.get("images", []) + gj.get("buffers", []))
    if path.suffix.lower() == ".glb" and not has_external:
        return PreparedInput(path, path, "gltf", warnings)  # self-contained: nothing to follow
    _sanitise_gltf_refs(gj, folder, tmp, warnings)
    dst = tmp / path.name
    if path.suffix.lower() == ".glb":
        _write_glb(dst, gj, bin_chunk)
    else:
        dst.write_text(json.dumps(gj), encoding="utf-8")
    return PreparedInput(path, dst, "gltf", warnings)


# --- PLY / STL --------------------------------------------------------------------------------
def _prepare_simple(path: Path, tmp: Path) -> PreparedInput:
    data = path.read_bytes()
    if path.suffix.lower() == ".ply":
        if not data.startswith(b"ply"):
            raise AssetError("not a valid PLY file (bad magic)", path)
        kind = "ply"
    else:
        kind = "stl"
        if len(data) < 84 and not data.lstrip().lower().startswith(b"solid"):
            raise AssetError("not a valid STL file (too short)", path)
    return PreparedInput(path, path, kind, [])


def triangle_lower_bound(path: str | os.PathLike) -> int | None:
    """A lower bound on the triangles of a mesh file, read from the file without importing it
    (STL: the facet count; PLY: its ``element face`` count; OBJ: its ``f`` lines; glTF: index
    counts / 3). None when the file does not say (or is not one of these)."""
    path = Path(path)
    suffix = path.suffix.lower()
    try:
        if suffix == ".stl":
            with open(path, "rb") as f:
                head = f.read(84)
            size = path.stat().st_size
            if len(head) == 84 and 84 + 50 * struct.unpack_from("<I", head, 80)[0] == size:
                return int(struct.unpack_from("<I", head, 80)[0])
            return path.read_bytes().count(b"endfacet")
        if suffix == ".ply":
            with open(path, "rb") as f:
                header = f.read(65536).split(b"end_header", 1)[0]
            m = re.search(rb"^element\s+face\s+(\d+)", header, re.M)
            return int(m.group(1)) if m else None
        if suffix == ".obj":
            data = path.read_bytes()
            return data.count(b"\nf ") + data.count(b"\nf\t") + int(data.startswith((b"f ", b"f\t")))
        if suffix in (".glb", ".gltf"):
            data = path.read_bytes()
            gj = _read_glb(path, data)[0] if suffix == ".glb" else json.loads(data.decode("utf-8"))
            acc = gj.get("accessors", [])
            n = 0
            for mesh in gj.get("meshes", []):
                for prim in mesh.get("primitives", []):
                    if prim.get("mode", 4) != 4:
                        continue
                    i = prim.get("indices", prim.get("attributes", {}).get("POSITION"))
                    if isinstance(i, int) and 0 <= i < len(acc):
                        n += int(acc[i].get("count", 0)) // 3
            return n
    except (OSError, ValueError, AssetError, struct.error, UnicodeDecodeError):
        return None
    return None


def prepare_input(path: str | os.PathLike, tmp: Path, max_triangles: int | None = None) -> PreparedInput:
    """Check ``path`` and return what to import (a sanitised copy in ``tmp`` where needed).

    Raises :class:`AssetError` for a missing/unsupported file, a file that is not what its
    extension says, truncated data, NaN/inf coordinates, or more triangles than
    ``max_triangles`` (as far as the file says: :func:`triangle_lower_bound`)."""
    path = Path(path)
    if max_triangles is not None and path.is_file():  # before a huge file is copied or imported
        check_triangle_budget(triangle_lower_bound(path), max_triangles, path)
    return _prepare(path, tmp)


def _prepare(path: Path, tmp: Path) -> PreparedInput:
    if not path.is_file():
        raise AssetError("no such file", path)
    suffix = path.suffix.lower()
    if suffix not in SUPPORTED_SUFFIXES:
        raise AssetError(f"unsupported file type {suffix!r} (supported: {', '.join(SUPPORTED_SUFFIXES)})", path)
    if path.stat().st_size == 0 and suffix != ".obj":
        raise AssetError("empty file", path)
    if suffix == ".obj":
        return _prepare_obj(path, tmp)
    if suffix in (".glb", ".gltf"):
        return _prepare_gltf(path, tmp)
    return _prepare_simple(path, tmp)
