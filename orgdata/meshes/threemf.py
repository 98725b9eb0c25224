"""3MF pre-flight: a checked package, safe XML, converted to a GLB (no bpy here).

A 3MF file is a zip (an OPC package) of XML model parts. Its members are held to the archive
rules (:func:`orgdata.meshes.archive.safe_members`: names, symlinks, zip-bomb caps), every
``.model`` part is parsed without entity expansion (:func:`~orgdata.meshes.xmlsafe.parse_xml`)
and its ``<triangle>`` elements counted against the budget. The scene is ours (trimesh 5.2.5's
reader keeps no colour and drops build items whose ``p:path`` names another part): the root
part's build items, their objects' meshes and components (support structures left out) (across parts, Production extension),
transforms composed, and the colours of ``<basematerials>`` and ``<m:colorgroup>`` (per
triangle, or per corner through ``p2``/``p3``) as vertex colours; trimesh writes the GLB. No
member but the model parts, ``_rels/.rels`` and the ``m:texture2d`` images that a
``m:texture2dgroup`` maps is read; textured triangles become a geometry of their own with that
image as base-colour texture and the group's ``tex2coord`` UVs (each image held to the pixel
budget and decoded first, a missing or undecodable one said with a warning). 3MF is +Z up by its specification (the build platform)
in the model's ``unit`` (``millimeter`` by default); the GLB is written +Y up
(:mod:`orgdata.meshes.convert`).
"""
from __future__ import annotations

import re
import zipfile
from pathlib import Path

import numpy as np
import io
from PIL import Image

from .archive import open_zip, safe_members
from .base import AssetError, Limits, MeshFormat, PreparedInput, check_triangle_budget, fixed_fact
from .convert import write_glb
from .refs import ImportDir, warning
from .xmlsafe import parse_xml
from .images import use_texture_bytes

__all__ = ["prepare_3mf", "threemf_triangles", "threemf_meters_per_unit", "UNITS_M"]

#: 3MF ``unit`` values → metres (3MF core specification, 1.3).
UNITS_M = {"micron": 1e-6, "millimeter": 1e-3, "centimeter": 1e-2, "inch": 0.0254, "foot": 0.3048,
           "meter": 1.0}
_TRIANGLE = re.compile(rb"<(?:\w+:)?triangle[\s/>]")
_UNIT = re.compile(rb"<(?:\w+:)?model\b[^>]*?\bunit\s*=\s*[\"']([A-Za-z]+)[\"']")
_WHAT = "3MF package"


def _model_parts(zf: zipfile.ZipFile, path: Path):
    members = safe_members(zf, path, _WHAT)
    parts = [m for m in members if m.name.lower().endswith(".model")]
    if not parts:
        raise AssetError("not a valid 3MF file (no .model part in the package)", path)
    return members, parts


def threemf_triangles(path: Path) -> int:
    """``<triangle>`` elements of every model part, counted while streaming (bounded by the
    package caps)."""
    n = 0
    with open_zip(path, "3MF file (a zip package)") as zf:
        _, parts = _model_parts(zf, path)
        for m in parts:
            tail = b""
            with zf.open(m.info) as f:
                while chunk := f.read(1 << 20):
                    buf = tail + chunk
                    cut = max(len(buf) - 16, 0)  # a tag starting before cut ends inside buf
                    n += sum(1 for t in _TRIANGLE.finditer(buf) if t.start() < cut)
                    tail = buf[cut:]
            n += len(_TRIANGLE.findall(tail))
    return n


def threemf_meters_per_unit(path: Path) -> float:
    """The root model's ``unit`` in metres (millimetres when the file does not say)."""
    with open_zip(path, "3MF file (a zip package)") as zf:
        _, parts = _model_parts(zf, path)
        root = next((m for m in parts if m.name.lower() == "3d/3dmodel.model"), parts[0])
        with zf.open(root.info) as f:
            head = f.read(1 << 16)
    m = _UNIT.search(head)
    return UNITS_M.get(m.group(1).decode().lower(), 1e-3) if m else 1e-3


_MODEL_REL = "http://schemas.microsoft.com/3dmanufacturing/2013/01/3dmodel"
_PROD_PATH = "{http://schemas.microsoft.com/3dmanufacturing/production/2015/06}path"
#: Nested components deeper than this are a loop (or a file no printer would take).
_MAX_DEPTH = 32
#: Object types that are not part of the printed object (support structures the slicer made).
_NOT_THE_OBJECT = {"support", "solidsupport"}
#: Extensions whose content this reader renders: materials (colours) and production (parts).
#: A file that *requires* another (beam lattice, slices, volumetric, secure content, ...)
#: holds geometry we would drop, so it is refused, as the 3MF specification asks a consumer.
_READ_EXTENSIONS = {"http://schemas.microsoft.com/3dmanufacturing/material/2015/02",
                    "http://schemas.microsoft.com/3dmanufacturing/production/2015/06"}


def _part_name(ref: str) -> str:
    """A part name as the package knows it: case-insensitive, without the leading ``/``."""
    return ref.strip().lstrip("/").lower()


def _transform(text: str | None, path: Path) -> np.ndarray:
    """The 4×4 (column vectors) of a 3MF ``transform`` ``m00 m01 m02 m10 … m32`` (row vectors)."""
    if not text:
        return np.eye(4)
    try:
        m = np.array(text.split(), dtype=np.float64)
    except ValueError:
        raise AssetError(f"not a valid 3MF file (transform {text[:60]!r})", path) from None
    if m.shape != (12,) or not np.isfinite(m).all():
        raise AssetError(f"not a valid 3MF file (transform {text[:60]!r})", path)
    out = np.eye(4)
    out[:3, :4] = m.reshape(4, 3).T
    return out


def _colour(text: str | None) -> tuple[float, float, float, float] | None:
    """``#RRGGBB`` / ``#RRGGBBAA`` in [0, 1], or None when it is not one."""
    t = (text or "").strip()
    if not t.startswith("#") or len(t) not in (7, 9):
        return None
    try:
        v = [int(t[i:i + 2], 16) / 255 for i in range(1, len(t), 2)]
    except ValueError:
        return None
    return (*v, 1.0)[:4] if len(v) == 3 else tuple(v)


class _Part:
    """One model part: its objects and colour resources (ids are per part)."""

    def __init__(self, root, path: Path):
        self.objects, self.colours = {}, {}
        for el in root.iter("{*}object"):
            self.objects[el.get("id")] = el
        for el in root.iter("{*}basematerials"):
            self.colours[el.get("id")] = [_colour(b.get("displaycolor")) for b in el.iter("{*}base")]
        for el in root.iter("{*}colorgroup"):
            self.colours[el.get("id")] = [_colour(c.get("color")) for c in el.iter("{*}color")]
        #: texture2d id → its package path; texture2dgroup id → (texture2d id, (k, 2) UVs)
        self.textures = {el.get("id"): (el.get("path") or "").strip().lstrip("/") for el in root.iter("{*}texture2d")}
        self.uv_groups = {}
        for el in root.iter("{*}texture2dgroup"):
            try:
                uv = np.array([(c.get("u"), c.get("v")) for c in el.iter("{*}tex2coord")], dtype=np.float64)
            except (TypeError, ValueError):
                raise AssetError(f"not a valid 3MF file (texture2dgroup {el.get('id')}: a tex2coord "
                                 "lacks a number)", path) from None
            self.uv_groups[el.get("id")] = (el.get("texid"), uv.reshape(-1, 2))
        self.build = root.find("{*}build")


def _mesh(obj, part: _Part, path: Path):
    """(vertices (n, 3), triangles (m, 3), corner RGBA (m, 3, 4) or None, textures) of an
    object's mesh; ``textures``: texture2d id → (triangle indices, corner UVs (k, 3, 2)) of
    the triangles whose property group is a ``texture2dgroup``."""
    mesh = obj.find("{*}mesh")
    try:
        V = np.array([(v.get("x"), v.get("y"), v.get("z")) for v in mesh.iter("{*}vertex")], dtype=np.float64)
        tris = list(mesh.iter("{*}triangle"))
        F = np.array([(t.get("v1"), t.get("v2"), t.get("v3")) for t in tris], dtype=np.int64)
    except (TypeError, ValueError):
        raise AssetError(f"not a valid 3MF file (object {obj.get('id')}: a vertex or triangle "
                         "lacks a number)", path) from None
    V, F = V.reshape(-1, 3), F.reshape(-1, 3)
    if len(V) and not np.isfinite(V).all():
        raise AssetError(f"NaN/inf vertex coordinates (3MF object {obj.get('id')})", path)
    if len(F) and (F.min() < 0 or F.max() >= len(V)):
        raise AssetError(f"3MF object {obj.get('id')}: triangle index out of range "
                         f"(vertices 0..{len(V) - 1})", path)
    default_pid, default_p = obj.get("pid"), obj.get("pindex")
    if not (part.colours or part.uv_groups) or not len(F):
        return V, F, None, {}
    grey = (0.8, 0.8, 0.8, 1.0)
    rgba = np.empty((len(F), 3, 4))
    any_colour = False
    textured: dict[str, tuple[list[int], list]] = {}
    for k, t in enumerate(tris):
        pid = t.get("pid", default_pid)
        p1 = t.get("p1", default_p if t.get("pid") is None else None)
        if pid in part.uv_groups:
            texid, uv = part.uv_groups[pid]
            idx = [p1, t.get("p2", p1), t.get("p3", p1)]
            if all(i is not None and i.isdigit() and int(i) < len(uv) for i in idx):
                ks, uvs = textured.setdefault(texid, ([], []))
                ks.append(k)
                uvs.append(uv[[int(i) for i in idx]])
        group = part.colours.get(pid)
        corner = []
        for idx in (p1, t.get("p2", p1), t.get("p3", p1)):
            c = None
            if group is not None and idx is not None and idx.isdigit() and int(idx) < len(group):
                c = group[int(idx)]
            corner.append(c)
        any_colour |= any(c is not None for c in corner)
        rgba[k] = [c if c is not None else grey for c in corner]
    return V, F, rgba if any_colour else None, {t: (ks, np.array(uvs)) for t, (ks, uvs) in textured.items()}


def _scene(parts: dict[str, _Part], root_name: str, path: Path, images: dict | None = None):
    """The build of the root part as a trimesh Scene: every item's object, components expanded
    (across parts by ``p:path``), transforms composed; colours as per-corner vertex colours;
    triangles mapped by a ``texture2dgroup`` whose image is in ``images`` (package path → PIL
    image) as a geometry of their own with that texture."""
    import trimesh  # lazy: trimesh, seconds of start-up

    scene = trimesh.Scene()
    cache: dict[tuple[str, str], list] = {}
    images = images or {}

    def corners(V, F, **kw):  # glTF attributes are per vertex: one vertex per corner
        return trimesh.Trimesh(V[F.ravel()], np.arange(3 * len(F)).reshape(-1, 3), process=False, **kw)

    def geometry(pname: str, oid: str, obj):
        key = (pname, oid)
        if key not in cache:
            V, F, rgba, textures = _mesh(obj, parts[pname], path)
            out, rest = [], np.ones(len(F), dtype=bool)
            for texid, (ks, uv) in textures.items():
                img = images.get(parts[pname].textures.get(texid, "").lower())
                if img is None:
                    continue  # not in the package, or dropped with a warning: its colour or grey
                rest[ks] = False
                mat = trimesh.visual.material.PBRMaterial(baseColorTexture=img, metallicFactor=0.0)
                out.append(corners(V, F[ks], visual=trimesh.visual.TextureVisuals(uv=uv.reshape(-1, 2), material=mat)))
            if rest.any():
                if rgba is None:
                    out.append(trimesh.Trimesh(V, F[rest], process=False) if rest.all() else corners(V, F[rest]))
                else:
                    out.append(corners(V, F[rest], vertex_colors=np.round(rgba[rest].reshape(-1, 4) * 255).astype(np.uint8)))
            cache[key] = [g for g in out if len(g.faces)]
        return cache[key]

    def emit(pname: str, oid: str, M: np.ndarray, depth: int):
        if depth > _MAX_DEPTH:
            raise AssetError(f"3MF components nest deeper than {_MAX_DEPTH} (a loop?)", path)
        part = parts.get(pname)
        obj = part.objects.get(oid) if part is not None else None
        if obj is None:
            raise AssetError(f"3MF build references object {oid} of part /{pname}, which it does not "
                             "define", path)
        if obj.get("type") in _NOT_THE_OBJECT:
            return
        if obj.find("{*}mesh") is not None:
            for i, g in enumerate(geometry(pname, oid, obj)):
                scene.add_geometry(g, geom_name=f"{pname}#{oid}" + (f"#{i}" if i else ""), transform=M)
        comps = obj.find("{*}components")
        for c in (comps.iter("{*}component") if comps is not None else ()):
            sub = _part_name(c.get(_PROD_PATH)) if c.get(_PROD_PATH) else pname
            emit(sub, c.get("objectid"), M @ _transform(c.get("transform"), path), depth + 1)

    build = parts[root_name].build
    items = list(build.iter("{*}item")) if build is not None else []
    if not items:
        raise AssetError("not a valid 3MF file (the root model has no build item)", path)
    for it in items:
        sub = _part_name(it.get(_PROD_PATH)) if it.get(_PROD_PATH) else root_name
        emit(sub, it.get("objectid"), _transform(it.get("transform"), path), 0)
    return scene


def _check_required(root, part: str, path: Path) -> None:
    for prefix in (root.get("requiredextensions") or "").split():
        ns = root.nsmap.get(prefix, prefix)
        if ns not in _READ_EXTENSIONS:
            raise AssetError(f"3MF part {part} requires the extension {ns}, which orgdata does not read "
                             "(its content would be missing from the render)", path)


def _root_part(rels, names: set[str]) -> str:
    if rels is not None:
        for r in rels.iter("{*}Relationship"):
            if r.get("Type") == _MODEL_REL and _part_name(r.get("Target", "")) in names:
                return _part_name(r.get("Target", ""))
    return "3d/3dmodel.model" if "3d/3dmodel.model" in names else sorted(names)[0]


def prepare_3mf(path: Path, out: ImportDir, limits: Limits) -> PreparedInput:
    parts: dict[str, _Part] = {}
    rels = None
    n = 0
    with open_zip(path, "3MF file (a zip package)") as zf:
        members, _ = _model_parts(zf, path)
        for m in members:
            low = m.name.lower()
            if not (low.endswith(".model") or low == "_rels/.rels"):
                continue  # textures, thumbnails, other relationships: not read
            try:
                data = zf.read(m.info)
            except (zipfile.BadZipFile, EOFError, OSError, NotImplementedError) as e:
                raise AssetError(f"3MF part {m.name!r} does not extract ({e})", path) from None
            root = parse_xml(data, path, f"3MF ({m.name})")
            if low == "_rels/.rels":
                rels = root
                continue
            _check_required(root, m.name, path)
            n += sum(1 for _ in root.iter("{*}triangle"))
            check_triangle_budget(n, limits.max_triangles, path)
            parts[low] = _Part(root, path)
        warnings: list[str] = []
        images = _texture_images(zf, {m.name.lower(): m for m in members}, parts, out, limits, warnings, path)
    scene = _scene(parts, _root_part(rels, set(parts)), path, images)
    return write_glb(scene, out, path, "z", limits, warnings)  # +Z by the specification, whatever --up-axis says


def _texture_images(zf: zipfile.ZipFile, members: dict, parts: dict[str, _Part], out: ImportDir,
                    limits: Limits, warnings: list[str], path: Path) -> dict:
    """Package path → PIL image of every ``texture2d`` some ``texture2dgroup`` uses, each held
    to the pixel budget and decoded (:func:`orgdata.meshes.images.use_texture_bytes`); one
    not in the package or undecodable is left out with a warning (its triangles keep their
    colour, else grey)."""
    used = {p.textures.get(texid) for p in parts.values() for texid, _ in p.uv_groups.values()}
    images = {}
    for name in sorted(n for n in used if n is not None):
        m = members.get(name.lower())
        if m is None:
            warnings.append(warning("texture-missing", f"3MF texture /{name} is not in the package: "
                                                       "its triangles show their colour"))
            continue
        try:
            data = zf.read(m.info)
        except (zipfile.BadZipFile, EOFError, OSError, NotImplementedError) as e:
            raise AssetError(f"3MF part {m.name!r} does not extract ({e})", path) from None
        ok, small = use_texture_bytes(data, f"/{m.name} (3MF texture2d)", out, limits, warnings, path,
                                      m.name.rsplit("/", 1)[-1])
        if not ok:
            continue
        if small is not None:
            data = (out.root / small).read_bytes()
        img = Image.open(io.BytesIO(data))
        img.load()
        images[name.lower()] = img
    return images


#: The registry entry (orgdata.meshes.formats): +Z up by its specification, millimetres unless
#: its ``unit`` says otherwise; converted to a +Y-up GLB in pre-flight.
ENTRIES = (MeshFormat("3MF", (".3mf",), "gltf", prepare_3mf, threemf_triangles, fixed_fact("z"),
                      meters_per_unit=threemf_meters_per_unit, up_axis_by_spec=True),)
