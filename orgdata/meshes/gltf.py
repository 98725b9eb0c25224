"""glTF 2.0 pre-flight (``.gltf`` and ``.glb``): structure, sizes, references, indices.

Before an importer sees the file every accessor is held against the bytes behind it (an
accessor declaring 2³¹ elements on a 36-byte buffer is refused, naming the numbers), every
buffer and image reference is resolved by :func:`orgdata.meshes.refs.resolve_reference`, every
image's declared size is checked against ``job.max_texture_px`` and its data decoded
(:mod:`orgdata.meshes.images`), POSITION data is scanned for NaN/inf and indices against the
vertex count. The sanitised copy references only files copied into the import folder.
"""
from __future__ import annotations

import base64
import binascii
import json
import struct
from pathlib import Path

import numpy as np
from urllib.parse import unquote_to_bytes

from .base import AssetError, Limits, MeshFormat, PreparedInput, fixed_fact
from .images import follow_texture, use_texture_bytes
from .refs import ImportDir, resolve_reference, warning

__all__ = ["prepare_gltf", "gltf_triangles", "read_glb"]

_COMPONENTS = {5120: np.int8, 5121: np.uint8, 5122: np.int16, 5123: np.uint16, 5125: np.uint32,
               5126: np.float32}
_NCOMP = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT2": 4, "MAT3": 9, "MAT4": 16}
_COLS = {"MAT2": 2, "MAT3": 3, "MAT4": 4}
#: A 1×1 grey PNG: what a dropped image becomes (nothing references it any more).
_BLANK_PNG = ("data:image/png;base64,iVBORw0KGgoAAAANSUhEUgAAAAEAAAABCAAAAAA6fptVAAAACklEQVR4nGNo"
              "AAAAggCBd81ytgAAAABJRU5ErkJggg==")


def read_glb(path: Path, data: bytes) -> tuple[dict, bytes | None]:
    """(JSON, BIN chunk) of a GLB file; :class:`AssetError` if it is not one."""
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
            except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as e:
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


def _load_json(path: Path, data: bytes) -> tuple[dict, bytes | None]:
    if path.suffix.lower() == ".glb":
        gj, bin_chunk = read_glb(path, data)
    else:
        if data[:4] == b"glTF":
            raise AssetError("binary GLB data in a .gltf file", path)
        try:
            gj = json.loads(data.decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError):
            raise AssetError("not a valid glTF file (not JSON)", path) from None
        except RecursionError:
            raise AssetError("not a valid glTF file (JSON nested too deeply)", path) from None
        bin_chunk = None
    if not isinstance(gj, dict) or "asset" not in gj:
        raise AssetError("not a valid glTF file (no 'asset' object)", path)
    version = gj["asset"].get("version") if isinstance(gj["asset"], dict) else None
    if isinstance(version, str) and version.split(".")[0] != "2":  # glTF 1.0 keys objects by name
        raise AssetError(f"unsupported glTF version {version} (need 2)", path)
    return gj, bin_chunk


def _data_uri(uri: str) -> bytes:
    head, sep, payload = uri.partition(",")
    if not sep:
        raise ValueError("no ',' in the data URI")
    if head.endswith(";base64"):
        return base64.b64decode(payload, validate=True)

    return unquote_to_bytes(payload)


def _list(gj: dict, key: str) -> list:
    v = gj.get(key, [])
    if not isinstance(v, list) or not all(isinstance(x, dict) for x in v):
        raise ValueError(f"'{key}' is not a list of objects")
    return v


def _int(d: dict, key: str, default=None, lo: int = 0) -> int:
    v = d.get(key, default)
    if isinstance(v, bool) or not isinstance(v, int) or v < lo:
        raise ValueError(f"'{key}' = {v!r} is not an integer ≥ {lo}")
    return v


class _Buffers:
    """Bytes of each buffer, read on demand, after their references were checked."""

    def __init__(self, gj, path: Path, bin_chunk, out: ImportDir | None):
        self.path, self.bin_chunk = path, bin_chunk
        self.specs = _list(gj, "buffers")
        self.sources: list = []  # ("bin" | "data" | Path, length)
        self._bytes: dict[int, bytes] = {}
        for i, buf in enumerate(self.specs):
            length = _int(buf, "byteLength", lo=1)
            uri = buf.get("uri")
            if uri is None and _meshopt_fallback(buf):
                have, src = length, "fallback"  # no bytes at all: its views are compressed elsewhere
            elif uri is None:
                if bin_chunk is None or i != 0:
                    raise AssetError(f"buffer {i} has no data (no uri and no BIN chunk)", path)
                have, src = len(bin_chunk), "bin"
            elif not isinstance(uri, str):
                raise ValueError(f"buffer {i}: uri is not a string")
            elif uri.startswith("data:"):
                try:
                    self._bytes[i] = _data_uri(uri)
                except (ValueError, binascii.Error):
                    raise AssetError(f"buffer {i}: bad data URI", path) from None
                have, src = len(self._bytes[i]), "data"
            else:
                r = resolve_reference(path.parent, uri, uri=True)
                if r.problem == "outside":
                    raise AssetError(f"buffer {i} references a file outside the asset folder "
                                     f"({uri}: {r.why})", path)
                if r.problem:
                    raise AssetError(f"missing buffer file {uri}", path)
                have, src = r.target.stat().st_size, r.target
                if out is not None:
                    buf["uri"] = out.name_for(r.target)
            if length > have:
                raise AssetError(f"buffer {i} declares {length} bytes but holds {have}", path)
            self.sources.append(src)

    def get(self, i: int) -> bytes | None:
        """The bytes of buffer ``i`` (None for an EXT_meshopt_compression fallback buffer)."""
        if self.sources[i] == "fallback":
            return None
        if i not in self._bytes:
            src = self.sources[i]
            self._bytes[i] = self.bin_chunk if src == "bin" else Path(src).read_bytes()
        return self._bytes[i]


def _meshopt_fallback(buf: dict) -> bool:
    ext = (buf.get("extensions") or {}).get("EXT_meshopt_compression")
    return isinstance(ext, dict) and bool(ext.get("fallback"))


def _elem_layout(acc: dict) -> tuple[int, int, int]:
    """(number of components, component size, element size with column padding)."""
    ct = acc.get("componentType")
    if ct not in _COMPONENTS:
        raise ValueError(f"componentType {ct!r} is not a glTF component type")
    typ = acc.get("type")
    if typ not in _NCOMP:
        raise ValueError(f"type {typ!r} is not a glTF accessor type")
    size = np.dtype(_COMPONENTS[ct]).itemsize
    n = _NCOMP[typ]
    if typ in _COLS:  # matrix columns start on 4-byte boundaries
        cols = _COLS[typ]
        col = -(-(n // cols) * size // 4) * 4
        return n, size, cols * col
    return n, size, n * size


class _Accessors:
    """Every accessor checked against the bytes behind it; decodes on demand."""

    def __init__(self, gj: dict, path: Path, buffers: _Buffers, limits: Limits):
        self.path, self.buffers = path, buffers
        self.specs = _list(gj, "accessors")
        self.views = _list(gj, "bufferViews")
        for j, bv in enumerate(self.views):
            b = _int(bv, "buffer")
            if b >= len(buffers.specs):
                raise AssetError(f"bufferView {j} references buffer {b}, which does not exist", path)
            end = _int(bv, "byteOffset", 0) + _int(bv, "byteLength", lo=1)
            if end > buffers.specs[b]["byteLength"]:
                raise AssetError(f"bufferView {j} ends at byte {end}, past buffer {b}'s "
                                 f"{buffers.specs[b]['byteLength']} bytes", path)
        for i, acc in enumerate(self.specs):
            count = _int(acc, "count", lo=1)
            _, _, elem = _elem_layout(acc)
            if "bufferView" in acc:
                self._check_span(f"accessor {i}", acc, count, elem)
            elif count > limits.max_elements:
                raise AssetError(f"accessor {i} declares {count} elements with no data behind them "
                                 f"(more than 3 × job.max_triangles = {limits.max_elements})", path)
            sparse = acc.get("sparse")
            if sparse is not None:
                if not isinstance(sparse, dict):
                    raise ValueError(f"accessor {i}: sparse is not an object")
                n = _int(sparse, "count", lo=1)
                if n > count:
                    raise AssetError(f"accessor {i}: sparse count {n} exceeds its count {count}", path)
                idx, val = sparse.get("indices"), sparse.get("values")
                if not isinstance(idx, dict) or not isinstance(val, dict):
                    raise ValueError(f"accessor {i}: sparse without indices/values")
                ict = idx.get("componentType")
                if ict not in (5121, 5123, 5125):
                    raise ValueError(f"accessor {i}: sparse index componentType {ict!r}")
                self._check_span(f"accessor {i} sparse indices", idx, n, np.dtype(_COMPONENTS[ict]).itemsize)
                self._check_span(f"accessor {i} sparse values", val, n, elem)

    def readable(self, j: int) -> bool:
        return self.buffers.sources[self.views[j]["buffer"]] != "fallback"

    def _check_span(self, what: str, acc: dict, count: int, elem: int) -> None:
        j = _int(acc, "bufferView")
        if j >= len(self.views):
            raise AssetError(f"{what} references bufferView {j}, which does not exist", self.path)
        bv = self.views[j]
        stride = _int(bv, "byteStride", 0) or elem
        need = _int(acc, "byteOffset", 0) + stride * (count - 1) + elem
        if need > bv["byteLength"]:
            raise AssetError(f"{what} declares {count} elements ({need} bytes) but bufferView {j} "
                             f"holds {bv['byteLength']} bytes", self.path)

    def _raw(self, spec: dict, count: int, dtype, n: int, elem: int) -> np.ndarray:
        bv = self.views[spec["bufferView"]]
        raw = self.buffers.get(bv["buffer"])
        start = bv.get("byteOffset", 0) + spec.get("byteOffset", 0)
        stride = bv.get("byteStride", 0) or elem
        size = np.dtype(dtype).itemsize
        return np.ndarray((count, n), dtype=np.dtype(dtype).newbyteorder("<"), buffer=raw,
                          offset=start, strides=(stride, size))

    def array(self, i: int) -> np.ndarray:
        """Accessor ``i`` as an (count, components) array (sparse substitution applied)."""
        acc = self.specs[i]
        n, size, elem = _elem_layout(acc)
        dtype = _COMPONENTS[acc["componentType"]]
        count = acc["count"]
        if "bufferView" in acc:
            arr = np.array(self._raw(acc, count, dtype, n, elem))
        else:
            arr = np.zeros((count, n), dtype=dtype)
        sparse = acc.get("sparse")
        if sparse is not None:
            k = sparse["count"]
            idx = self._raw(sparse["indices"], k, _COMPONENTS[sparse["indices"]["componentType"]], 1,
                            np.dtype(_COMPONENTS[sparse["indices"]["componentType"]]).itemsize)[:, 0]
            if idx.size and int(idx.max()) >= count:
                raise AssetError(f"accessor {i}: sparse index {int(idx.max())} out of range (count {count})",
                                 self.path)
            arr[idx.astype(np.int64)] = self._raw(sparse["values"], k, dtype, n, elem)
        return arr


def _accessor_index(prim: dict, key: str, n: int, what: str, path: Path) -> int:
    i = prim[key] if key == "indices" else prim["attributes"][key]
    if isinstance(i, bool) or not isinstance(i, int) or not 0 <= i < n:
        raise AssetError(f"{what} accessor {i!r} does not exist", path)
    return i


def _has_data(spec: dict, acc: "_Accessors") -> bool:
    """Whether an accessor has values to check here: stored in a bufferView of a real buffer
    (without a bufferView or sparse part it is zeros; a meshopt-compressed view is decoded by
    the importer), or sparse."""
    if "sparse" in spec:
        return "bufferView" not in spec or acc.readable(spec["bufferView"])
    return "bufferView" in spec and acc.readable(spec["bufferView"])


def _check_primitives(gj: dict, acc: _Accessors, path: Path, warnings: list[str]) -> bool:
    """POSITION finite, indices in range, float COLOR_n finite (else dropped). Returns whether
    the JSON changed."""
    changed = False
    checked_pos: set[int] = set()
    for m, mesh in enumerate(_list(gj, "meshes")):
        prims = mesh.get("primitives")
        if not isinstance(prims, list) or not all(isinstance(p, dict) for p in prims):
            raise ValueError(f"mesh {m}: 'primitives' is not a list of objects")
        for prim in prims:
            attrs = prim.get("attributes")
            if not isinstance(attrs, dict) or "POSITION" not in attrs:
                raise AssetError(f"mesh {m}: a primitive has no POSITION attribute", path)
            pi = _accessor_index(prim, "POSITION", len(acc.specs), "POSITION", path)
            spec = acc.specs[pi]
            for mm in ("min", "max"):
                if mm in spec and not np.isfinite(np.asarray(spec[mm], dtype=np.float64)).all():
                    raise AssetError("NaN/inf vertex coordinates (accessor bounds)", path)
            if pi not in checked_pos and _has_data(spec, acc):
                checked_pos.add(pi)
                if spec.get("componentType") == 5126 and not np.isfinite(acc.array(pi)).all():
                    raise AssetError("NaN/inf vertex coordinates", path)
            n_vert = spec["count"]
            triangles = prim.get("mode", 4) == 4
            if triangles and "indices" not in prim and n_vert % 3:
                # the renderers' importers disagree on a ragged list (one drops the rest, one
                # fails): the verdict is made here, for both
                raise AssetError(f"mesh {m}: a TRIANGLES primitive has {n_vert} vertices and no indices, "
                                 "not a multiple of 3", path)
            if "indices" in prim:
                ii = _accessor_index(prim, "indices", len(acc.specs), "indices", path)
                if acc.specs[ii].get("componentType") not in (5121, 5123, 5125):
                    raise AssetError(f"mesh {m}: indices accessor {ii} is not of an unsigned integer type", path)
                n_idx = _int(acc.specs[ii], "count", lo=1)
                if triangles and n_idx % 3:
                    raise AssetError(f"mesh {m}: a TRIANGLES primitive has {n_idx} indices (accessor {ii}), "
                                     "not a multiple of 3", path)
                idx = acc.array(ii) if _has_data(acc.specs[ii], acc) else np.zeros(0)
                if idx.size and int(idx.max()) >= n_vert:
                    raise AssetError(f"mesh {m}: index {int(idx.max())} out of range (accessor {ii}; "
                                     f"the primitive has {n_vert} vertices)", path)
            if prim.get("mode") in (5, 6):
                changed |= _as_triangle_list(gj, prim, acc, n_vert, m, path)
            for key in [k for k in attrs if k.startswith("COLOR_")]:
                ci = _accessor_index(prim, key, len(acc.specs), key, path)
                if acc.specs[ci].get("componentType") == 5126 and _has_data(acc.specs[ci], acc) and not np.isfinite(acc.array(ci)).all():
                    del attrs[key]
                    changed = True
                    warnings.append(warning("vertex-colors", f"mesh {m}: {key} holds NaN/inf: vertex colours dropped"))
    return changed


def _as_triangle_list(gj: dict, prim: dict, acc: _Accessors, n_vert: int, m: int, path: Path) -> bool:
    """A TRIANGLE_STRIP (mode 5) or TRIANGLE_FAN (mode 6) primitive rewritten as a triangle list
    (mode 4) over the same vertices, so that both renderers import the same triangles (trimesh
    imports no fans). Its indices go to a new data-URI buffer; triangle ``i`` of a strip is
    ``(v[i], v[i + 1 + i % 2], v[i + 2 - i % 2])``, of a fan ``(v[0], v[i + 1], v[i + 2])`` (the
    specification's winding). Returns whether the JSON changed."""
    what = {5: "TRIANGLE_STRIP", 6: "TRIANGLE_FAN"}[prim["mode"]]
    if "indices" in prim:
        ii = prim["indices"]
        if not _has_data(acc.specs[ii], acc):
            return False  # meshopt-compressed: the importer decodes it
        v = acc.array(ii)[:, 0].astype(np.uint32)
    else:
        v = np.arange(n_vert, dtype=np.uint32)
    if len(v) < 3:
        raise AssetError(f"mesh {m}: a {what} primitive has {len(v)} vertices, fewer than 3", path)
    i = np.arange(len(v) - 2)
    if prim["mode"] == 5:
        tri = np.stack([v[i], v[i + 1 + i % 2], v[i + 2 - i % 2]], axis=1)
    else:
        tri = np.stack([np.full(len(i), v[0]), v[i + 1], v[i + 2]], axis=1)
    tri = tri[(tri[:, 0] != tri[:, 1]) & (tri[:, 1] != tri[:, 2]) & (tri[:, 0] != tri[:, 2])]
    if len(tri) == 0:
        raise AssetError(f"mesh {m}: a {what} primitive holds only degenerate triangles", path)
    raw = tri.astype("<u4").tobytes()
    gj.setdefault("buffers", []).append({"byteLength": len(raw), "uri": "data:application/octet-stream;base64,"
                                         + base64.b64encode(raw).decode("ascii")})
    gj.setdefault("bufferViews", []).append({"buffer": len(gj["buffers"]) - 1, "byteLength": len(raw)})
    gj.setdefault("accessors", []).append({"bufferView": len(gj["bufferViews"]) - 1, "componentType": 5125,
                                           "count": int(tri.size), "type": "SCALAR"})
    prim["indices"], prim["mode"] = len(gj["accessors"]) - 1, 4
    return True


#: Members Blender's glTF reader asserts the type of wherever they appear (its parser fails the
#: whole file on one), which trimesh ignores: a wrong-typed one is removed (the default applies).
_NUMBER_MEMBERS = ("scale", "strength", "metallicFactor", "roughnessFactor", "alphaCutoff",
                   "emissiveStrength", "ior", "transmissionFactor", "clearcoatFactor")


def _wrong_type(parent: str, k: str, v) -> str | None:
    """Why member ``k`` (of an object under key ``parent``) breaks its JSON type, or None."""
    if parent == "extensions":
        return None if isinstance(v, dict) else "is not an object"
    bad = ((k == "name" and not isinstance(v, str))
           or (k == "extensions" and not isinstance(v, dict))
           or (k in _NUMBER_MEMBERS and (isinstance(v, bool) or not isinstance(v, (int, float)))
               and not (k == "scale" and isinstance(v, list))))  # a node's scale is a vector
    return "is not of the JSON type the glTF specification gives it" if bad else None


def _texture_without_index(parent: str, k: str, v) -> str | None:
    """A texture reference whose ``index`` is gone (or never was an integer)."""
    bad = k.endswith("Texture") and isinstance(v, dict) and not isinstance(v.get("index"), int)
    return "has no texture index left" if bad else None


def _prune(n, at: str, parent: str, judge, found: dict[str, str]) -> None:
    """Remove from the JSON tree ``n`` every member ``judge(parent, key, value)`` gives a reason
    for (the first per member name recorded in ``found``); look into the others, not ``extras``."""
    if isinstance(n, dict):
        for k in list(n):
            why = judge(parent, k, n[k])
            if why:
                found.setdefault(f"extensions.{k}" if parent == "extensions" else k, f"{at}.{k} {why}")
                del n[k]
            elif k != "extras":
                _prune(n[k], f"{at}.{k}", k, judge, found)
    elif isinstance(n, list):
        for j, x in enumerate(n):
            _prune(x, f"{at}[{j}]", parent, judge, found)


def _drop_wrong_types(node: dict, where: str, warnings: list[str]) -> bool:
    """Remove members whose JSON type breaks the specification where only presentation depends
    on them: a ``name`` that is not a string, an ``extensions`` entry that is not an object, a
    material factor that is not a number (and a texture reference so left without its index).
    One ``gltf-repaired`` warning per member name. Returns whether anything was removed."""
    found: dict[str, str] = {}
    _prune(node, where, "", _wrong_type, found)
    if found:
        _prune(node.get("materials"), f"{where}.materials", "materials", _texture_without_index, found)
    for why in found.values():
        warnings.append(warning("gltf-repaired", f"{why}: removed (its default applies)"))
    return bool(found)


#: The extensions Blender 5.0's glTF importer reads (its ``extensions_managed``): it refuses a
#: file whose ``extensionsRequired`` names another, and the specification says a reader must.
IMPORTER_EXTENSIONS = frozenset({
    "KHR_materials_pbrSpecularGlossiness", "KHR_lights_punctual", "KHR_materials_unlit", "KHR_texture_transform",
    "KHR_materials_clearcoat", "KHR_mesh_quantization", "EXT_mesh_gpu_instancing", "KHR_draco_mesh_compression",
    "KHR_materials_variants", "KHR_materials_emissive_strength", "KHR_materials_transmission",
    "KHR_materials_specular", "KHR_materials_sheen", "KHR_materials_ior", "KHR_animation_pointer",
    "KHR_materials_volume", "EXT_texture_webp", "KHR_materials_anisotropy"})


def _check_required_extensions(gj: dict, path: Path) -> None:
    """An ``extensionsRequired`` entry the importer does not read fails the file, for both
    renderers (trimesh would render it, ignoring what the extension means)."""
    req = gj.get("extensionsRequired")
    if req is None:
        return
    if not isinstance(req, list) or not all(isinstance(e, str) for e in req):
        raise ValueError("'extensionsRequired' is not a list of names")
    used = gj.get("extensionsUsed")
    for e in req:
        if e not in IMPORTER_EXTENSIONS:
            raise AssetError(f"requires glTF extension {e} (extensionsRequired), which Blender's glTF "
                             "importer does not read", path)
        if not isinstance(used, list) or e not in used:
            raise AssetError(f"glTF extensionsRequired names {e}, which extensionsUsed lacks", path)


#: Deepest node hierarchy a glTF may have: Blender's importer recurses per level (and fails
#: near 1000), trimesh does not; the verdict is made here, the same for both renderers.
MAX_NODE_DEPTH = 256


def _check_nodes(gj: dict, path: Path) -> None:
    """The node hierarchy is a forest no deeper than :data:`MAX_NODE_DEPTH` (a cycle, or a
    node that is the child of two parents, is refused: importers loop or disagree)."""
    nodes = gj.get("nodes", [])
    if not isinstance(nodes, list):
        raise AssetError("not a valid glTF file ('nodes' is not a list)", path)
    parent: dict[int, int] = {}
    for i, n in enumerate(nodes):
        children = n.get("children", []) if isinstance(n, dict) else []
        if not isinstance(children, list):
            raise AssetError(f"node {i}: 'children' is not a list", path)
        for c in children:
            if not isinstance(c, int) or not 0 <= c < len(nodes):
                raise AssetError(f"node {i}: child {c!r} is not a node index", path)
            if c in parent or c == i:
                raise AssetError(f"node {c} has two parents or is its own child: not a tree", path)
            parent[c] = i
    depth: dict[int, int] = {}
    for i in range(len(nodes)):
        chain, j = [], i
        while j not in depth and j in parent:
            chain.append(j)
            if len(chain) > len(nodes):
                raise AssetError(f"node {i} is inside a cycle of children", path)
            j = parent[j]
        d = depth.get(j, 1)
        depth.setdefault(j, d)
        for k in reversed(chain):
            d += 1
            depth[k] = d
        if d > MAX_NODE_DEPTH:
            raise AssetError(f"node hierarchy {d}+ levels deep, deeper than {MAX_NODE_DEPTH}", path)


def _texture_sources(tex: dict) -> set:
    out = {tex.get("source")}
    for ext in (tex.get("extensions") or {}).values():
        if isinstance(ext, dict):
            out.add(ext.get("source"))
    return out


def _drop_texture_refs(node, dropped_textures: set[int]) -> None:
    """Remove every textureInfo (``{"index": t, ...}`` under a ``*Texture`` key) naming a
    dropped texture, anywhere in a material (extensions included)."""
    if isinstance(node, dict):
        for k in list(node):
            v = node[k]
            if (k.lower().endswith("texture") and isinstance(v, dict) and v.get("index") in dropped_textures):
                del node[k]
            else:
                _drop_texture_refs(v, dropped_textures)
    elif isinstance(node, list):
        for v in node:
            _drop_texture_refs(v, dropped_textures)


def _check_images(gj: dict, path: Path, buffers: _Buffers, acc: _Accessors, out: ImportDir | None,
                  limits: Limits, warnings: list[str]) -> bool:
    """Resolve, size-check and decode every image; drop those that cannot be used (the image
    becomes a blank data URI and every material reference to its textures goes); point those
    downscaled under ``limits.texture_max_side_px`` at their copy in the import folder.
    Returns whether the JSON changed."""
    dropped: set[int] = set()
    downscaled = False
    images = _list(gj, "images")
    for i, img in enumerate(images):
        uri, name = img.get("uri"), img.get("name") or f"image {i}"
        data = None
        if isinstance(uri, str) and uri.startswith("data:"):
            label = f"image {i} (data URI)"
            try:
                data = _data_uri(uri)
            except (ValueError, binascii.Error):
                warnings.append(warning("texture-undecodable", f"{label}: bad data URI: flat material used"))
                dropped.add(i)
                continue
        elif isinstance(uri, str):
            name = follow_texture(path.parent, uri, "image", out, limits, warnings, path, uri=True)
            if name is None:
                dropped.add(i)
            else:
                img["uri"] = name
            continue
        elif "bufferView" in img:
            label = f"{name} (bufferView {img['bufferView']})"
            j = _int(img, "bufferView")
            if j >= len(acc.views):
                raise AssetError(f"image {i} references bufferView {j}, which does not exist", path)
            bv = acc.views[j]
            off = bv.get("byteOffset", 0)
            raw = buffers.get(bv["buffer"])
            if raw is None:
                continue  # compressed: the importer decodes it
            data = raw[off: off + bv["byteLength"]]
        else:
            warnings.append(warning("texture-missing", f"{name} has no data: flat material used"))
            dropped.add(i)
            continue
        ok, small = use_texture_bytes(data, label, out, limits, warnings, path, f"image{i}")
        if not ok:
            dropped.add(i)
        elif small is not None:  # the sanitised copy names the downscaled file instead
            img.pop("bufferView", None)
            img["uri"] = small
            img["mimeType"] = "image/jpeg" if small.endswith(".jpg") else "image/png"
            downscaled = True
    if not dropped:
        return downscaled
    for i in dropped:
        images[i] = {"uri": _BLANK_PNG, **({"name": images[i]["name"]} if "name" in images[i] else {})}
    gone = {t for t, tex in enumerate(_list(gj, "textures")) if _texture_sources(tex) & dropped}
    _drop_texture_refs(gj.get("materials", []), gone)
    return True


def _other_uris(node, where: str, warnings: list[str]) -> bool:
    """Remove any other non-data ``uri`` (extensions; ``extras`` are application data no
    importer opens); returns whether one was removed."""
    changed = False
    if isinstance(node, dict):
        for k in list(node):
            v = node[k]
            if k == "extras":
                continue
            if k == "uri" and isinstance(v, str) and not v.startswith("data:"):
                warnings.append(warning("reference-outside", f"{where} uri {v} not followed "
                                                             "(not a buffer or image reference)"))
                del node[k]
                changed = True
            else:
                changed |= _other_uris(v, f"{where}.{k}", warnings)
    elif isinstance(node, list):
        for j, v in enumerate(node):
            changed |= _other_uris(v, f"{where}[{j}]", warnings)
    return changed


_INTERPOLATIONS = {"LINEAR", "STEP", "CUBICSPLINE"}
_TARGET_PATHS = {"translation", "rotation", "scale", "weights", "pointer"}


def _animation_problem(an, n_acc: int, n_nodes: int) -> str | None:
    """Why animation ``an`` is malformed (a sampler's interpolation, accessor or a channel's
    sampler or target out of the specification), or None."""
    if not isinstance(an, dict):
        return "not an object"
    samplers, channels = an.get("samplers"), an.get("channels")
    if not isinstance(samplers, list) or not isinstance(channels, list):
        return "no samplers or channels list"
    for j, sm in enumerate(samplers):
        if not isinstance(sm, dict):
            return f"sampler {j} is not an object"
        if sm.get("interpolation", "LINEAR") not in _INTERPOLATIONS:
            return f"sampler {j} interpolation {sm.get('interpolation')!r}"
        for key in ("input", "output"):
            v = sm.get(key)
            if not isinstance(v, int) or isinstance(v, bool) or not 0 <= v < n_acc:
                return f"sampler {j} {key} {v!r}"
    for j, ch in enumerate(channels):
        tgt = ch.get("target") if isinstance(ch, dict) else None
        smp = ch.get("sampler") if isinstance(ch, dict) else None
        if not isinstance(smp, int) or isinstance(smp, bool) or not 0 <= smp < len(samplers):
            return f"channel {j} sampler {smp!r}"
        if not isinstance(tgt, dict) or tgt.get("path") not in _TARGET_PATHS:
            return f"channel {j} target path {tgt.get('path') if isinstance(tgt, dict) else tgt!r}"
        node = tgt.get("node")
        if node is not None and (not isinstance(node, int) or isinstance(node, bool) or not 0 <= node < n_nodes):
            return f"channel {j} target node {node!r}"
    return None


def _check_animations(gj: dict, warnings: list[str]) -> bool:
    """Remove the malformed animations (an importer fails the whole file on one; the object is
    its meshes, rendered without animation): ``animation-dropped`` warning each. Returns
    whether one was removed."""
    anims = gj.get("animations")
    if anims is None:
        return False
    if not isinstance(anims, list):
        warnings.append(warning("animation-dropped", "glTF animations is not a list: removed"))
        del gj["animations"]
        return True
    n_acc, n_nodes = len(_list(gj, "accessors")), len(_list(gj, "nodes"))
    keep = []
    for i, an in enumerate(anims):
        why = _animation_problem(an, n_acc, n_nodes)
        if why is None:
            keep.append(an)
            continue
        name = an.get("name") if isinstance(an, dict) and isinstance(an.get("name"), str) else None
        warnings.append(warning("animation-dropped", f"glTF animation {i}{f' ({name})' if name else ''}: "
                                                     f"{why} is malformed: animation removed, meshes kept"))
    if len(keep) == len(anims):
        return False
    if keep:
        gj["animations"] = keep
    else:
        del gj["animations"]
    return True


def prepare_gltf(path: Path, out: ImportDir, limits: Limits) -> PreparedInput:
    data = path.read_bytes()
    gj, bin_chunk = _load_json(path, data)
    if not gj.get("meshes"):
        raise AssetError("imports no mesh (glTF has no meshes)", path)
    warnings: list[str] = []
    try:
        buffers = _Buffers(gj, path, bin_chunk, out)
        acc = _Accessors(gj, path, buffers, limits)
        _check_nodes(gj, path)
        _check_required_extensions(gj, path)
        changed = _check_primitives(gj, acc, path, warnings)
        changed |= _check_images(gj, path, buffers, acc, out, limits, warnings)
        changed |= _check_animations(gj, warnings)
        changed |= _drop_wrong_types({k: v for k, v in gj.items() if k not in ("buffers", "extras")}, "glTF", warnings)
        rest = {k: v for k, v in gj.items() if k not in ("buffers", "images")}
        changed |= _other_uris(rest, "glTF", warnings)
    except (KeyError, TypeError, ValueError, IndexError, OverflowError, RecursionError, struct.error) as e:
        raise AssetError(f"not a valid glTF file ({type(e).__name__}: {' '.join(str(e).split())[:160]})",
                         path) from None
    external = any(isinstance(x.get("uri"), str) and not x["uri"].startswith("data:")
                   for x in gj.get("buffers", []) + gj.get("images", []))
    if path.suffix.lower() == ".glb" and not external and not changed:
        return PreparedInput(path, path, "gltf", warnings)  # self-contained: nothing to follow
    dst = out.main_path(path)
    if path.suffix.lower() == ".glb":
        _write_glb(dst, gj, bin_chunk)
    else:
        dst.write_text(json.dumps(gj), encoding="utf-8")
    return PreparedInput(path, dst, "gltf", warnings)


def gltf_triangles(path: Path) -> int:
    """A lower bound on the triangles of a glTF: index (or vertex) counts / 3 of its
    triangle-list primitives."""
    data = path.read_bytes()
    gj = _load_json(path, data)[0]
    def items(v):  # a list of objects; anything else in a hostile file counts as none
        return [x for x in v if isinstance(x, dict)] if isinstance(v, list) else []

    acc = gj.get("accessors")
    acc = acc if isinstance(acc, list) else []
    n = 0
    for mesh in items(gj.get("meshes")):
        for prim in items(mesh.get("primitives")):
            if prim.get("mode", 4) != 4:
                continue
            attrs = prim.get("attributes")
            i = prim.get("indices", attrs.get("POSITION") if isinstance(attrs, dict) else None)
            if isinstance(i, int) and 0 <= i < len(acc) and isinstance(acc[i], dict):
                count = acc[i].get("count", 0)
                n += count // 3 if isinstance(count, int) and count > 0 else 0
    return n


#: The registry entry (orgdata.meshes.formats): glTF 2.0 defines +Y up.
ENTRIES = (MeshFormat("glTF 2.0", (".glb", ".gltf"), "gltf", prepare_gltf, gltf_triangles, fixed_fact("y"),
                      up_axis_by_spec=True),)
