"""3MF pre-flight: a checked package, safe XML, converted to a GLB (no bpy here).

A 3MF file is a zip (an OPC package) of XML model parts. Its members are held to the archive
rules (:func:`orgdata.meshes.archive.safe_members`: names, symlinks, zip-bomb caps), every
``.model`` part is parsed without entity expansion (:func:`~orgdata.meshes.xmlsafe.parse_xml`)
and its ``<triangle>`` elements counted against the budget, and trimesh reads a rebuilt
package holding only those re-serialised parts and the relationships (no other member is
read). 3MF is +Z up by its specification (the build platform) in the model's ``unit``
(``millimeter`` by default); the GLB is written +Y up (:mod:`orgdata.meshes.convert`).
trimesh 5.2.5 reads geometry, components and build transforms, not materials: 3MF colours and
textures are not carried into the render (a flat material).
"""
from __future__ import annotations

import io
import re
import zipfile
from pathlib import Path

from .archive import open_zip, safe_members
from .base import AssetError, Limits, PreparedInput, check_triangle_budget
from .convert import write_glb
from .refs import ImportDir
from .xmlsafe import parse_xml, serialise_xml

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


def prepare_3mf(path: Path, out: ImportDir, limits: Limits) -> PreparedInput:
    import trimesh

    rebuilt = io.BytesIO()
    n = 0
    with open_zip(path, "3MF file (a zip package)") as zf:
        members, parts = _model_parts(zf, path)
        with zipfile.ZipFile(rebuilt, "w", zipfile.ZIP_STORED) as dst:
            for m in members:
                low = m.name.lower()
                if not (low.endswith(".model") or low.endswith(".rels") or low == "[content_types].xml"):
                    continue  # textures, thumbnails: trimesh reads no material
                try:
                    data = zf.read(m.info)
                except (zipfile.BadZipFile, EOFError, OSError, NotImplementedError) as e:
                    raise AssetError(f"3MF part {m.name!r} does not extract ({e})", path) from None
                root = parse_xml(data, path, f"3MF ({m.name})")
                if low.endswith(".model"):
                    n += sum(1 for _ in root.iter("{*}triangle"))
                    check_triangle_budget(n, limits.max_triangles, path)
                dst.writestr(m.name, serialise_xml(root))
    rebuilt.seek(0)
    try:
        scene = trimesh.load(rebuilt, file_type="3mf", force="scene")
    except Exception as e:  # noqa: BLE001 - trimesh's 3MF reader raises many types
        msg = " ".join(str(e).split())[:200] or type(e).__name__
        raise AssetError(f"3MF import failed: {type(e).__name__}: {msg}", path) from None
    return write_glb(scene, out, path, "z", limits, [])  # +Z by the specification, whatever --up-axis says
