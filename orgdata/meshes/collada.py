"""Collada (``.dae``) pre-flight: safe XML, contained textures, converted to a GLB (no bpy here).

Blender 5 no longer reads Collada, so the file is read here: its XML through
:func:`~orgdata.meshes.xmlsafe.parse_xml` (no entity expansion), every ``<image><init_from>``
through :func:`~orgdata.meshes.images.follow_texture` (the reference rule and the texture
budgets; a refused or missing texture leaves a flat material, with a warning), then the
re-serialised document through trimesh/pycollada with a resolver that only reaches the
import folder, and the scene written as a +Y-up GLB (:mod:`orgdata.meshes.convert`). The
file's ``<asset><up_axis>`` (``Y_UP`` by the specification when absent) and ``<unit meter>``
are the registry's ``up_axis`` / ``meters_per_unit``.
"""
from __future__ import annotations

import io
import re
from pathlib import Path
import numpy as np

from .base import AssetError, Limits, MeshFormat, PreparedInput, vertex_color_verdict
from .convert import ContainedResolver, write_glb
from .images import follow_texture
from .refs import ImportDir, warning
from .xmlsafe import parse_xml, serialise_xml

__all__ = ["prepare_dae", "dae_triangles", "dae_up_axis", "dae_meters_per_unit"]

#: Primitives and their ``count`` attribute: triangles for ``<triangles>``, polygons (≥ 1
#: triangle each) for ``<polylist>``/``<polygons>``, strips/fans (≥ 1 each) for the others.
_COUNTED = re.compile(rb"<(?:\w+:)?(triangles|polylist|polygons|tristrips|trifans)\b[^>]*?\bcount\s*=\s*[\"'](\d+)[\"']")
_UP = re.compile(rb"<(?:\w+:)?up_axis>\s*([XYZ])_UP\s*</", re.I)
_UNIT = re.compile(rb"<(?:\w+:)?unit\b[^>]*?\bmeter\s*=\s*[\"']\s*([^\"']*?)\s*[\"']")
#: The root ``<asset>`` comes first (the schema says so); long copyright texts fit in this.
_ASSET_BYTES = 1 << 18


def _utf8(data: bytes) -> bytes:
    """Bytes a byte regex can search: UTF-16 files (with a BOM) re-encoded as UTF-8."""
    if data[:2] in (b"\xff\xfe", b"\xfe\xff"):
        return data.decode("utf-16", errors="replace").encode("utf-8")
    return data


def _asset_head(path: Path) -> bytes:
    with open(path, "rb") as f:
        head = _utf8(f.read(_ASSET_BYTES))
    end = re.search(rb"</(?:\w+:)?asset>", head)
    return head[:end.end()] if end else head


def dae_triangles(path: Path) -> int:
    """The primitives' ``count`` attributes, summed (a lower bound on the triangles)."""
    return sum(int(m.group(2)) for m in _COUNTED.finditer(_utf8(path.read_bytes())))


def _declared_up(head: bytes) -> str:
    m = _UP.search(head)
    return m.group(1).decode().lower() if m else "y"


def dae_up_axis(path: Path) -> str:
    """``y`` or ``z`` from ``<up_axis>`` (``Y_UP`` when absent, as the specification says). An
    ``X_UP`` file is turned Y-up by the conversion itself, so it reads as ``y``."""
    up = _declared_up(_asset_head(path))
    return "y" if up == "x" else up


def dae_meters_per_unit(path: Path) -> float | None:
    """``<unit meter="…">`` of the root asset (a decimal comma accepted), else None."""
    m = _UNIT.search(_asset_head(path))
    if not m:
        return None
    try:
        v = float(m.group(1).decode("ascii", errors="replace").replace(",", "."))
    except ValueError:
        return None
    return v if v > 0 and v == v and v != float("inf") else None


def _local(tag) -> str:
    return tag.rsplit("}", 1)[-1] if isinstance(tag, str) else ""


_DECIMAL_COMMA = re.compile(r"(\d),(\d)")
_NONFINITE = re.compile(r"(?i)(?<![\w.])[-+]?(nan|inf)")


def _nonfinite_sources(root, semantic: str) -> list[str]:
    """Ids of the sources an ``<input semantic=…>`` reads whose float array holds nan/inf."""
    ids = {i.get("source", "").lstrip("#") for i in root.iter("{*}input") if i.get("semantic") == semantic}
    bad = []
    for src in root.iter("{*}source"):
        if src.get("id") in ids:
            fa = src.find("{*}float_array")
            if fa is not None and fa.text and _NONFINITE.search(fa.text):
                bad.append(src.get("id"))
    return bad


def _check_values(root, path: Path, warnings: list[str]) -> bool:
    """pycollada reads ``nan`` as 0.0, so this is said from the XML: NaN/inf in a POSITION
    source fails the object (a vertex would sit at the origin); in a COLOR source the file's
    vertex colours are not used (the mesh renders with its materials), with a
    ``vertex-colors:`` warning. Returns whether the colours may be used."""
    bad = _nonfinite_sources(root, "POSITION")
    if bad:
        raise AssetError(f"NaN/inf vertex coordinates (Collada source {bad[0]})", path)
    bad = sorted(_nonfinite_sources(root, "COLOR"))
    if bad:
        many = len(bad) > 1
        warnings.append(warning("vertex-colors", f"Collada colour source{'s' if many else ''} {', '.join(bad)} "
                                                 f"hold{'' if many else 's'} NaN/inf: vertex colours dropped"))
    return not bad


def _repair_for_pycollada(root) -> None:
    """What pycollada drops a whole mesh for, fixed in the sanitised copy: an
    ``<instance_controller>`` (a skinned or morphed mesh: trimesh reads geometry nodes only)
    becomes an ``<instance_geometry>`` of the controller's source mesh, in its bind pose; an
    ``<instance_material>`` whose target material does not exist is removed (flat material)
    instead of losing the geometry it is bound to. Numbers written with a decimal comma (an
    exporter under a German or French locale: ``0,588235``) are read as decimals."""
    for tag in ("float_array", "color", "float"):
        for el in root.iter("{*}" + tag):
            if el.text and "," in el.text:
                el.text = _DECIMAL_COMMA.sub(r"\1.\2", el.text)
    unit = root.find("{*}asset/{*}unit")
    if unit is not None and "," in (unit.get("meter") or ""):
        unit.set("meter", unit.get("meter").replace(",", "."))
    ids = {el.get("id") for el in root.iter() if isinstance(el.tag, str) and el.get("id")}
    sources = {}
    for c in root.iter("{*}controller"):
        body = c.find("{*}skin")
        if body is None:
            body = c.find("{*}morph")
        if body is not None and body.get("source"):
            sources[c.get("id")] = body.get("source")
    for inst in list(root.iter("{*}instance_controller")):
        src = sources.get((inst.get("url") or "").lstrip("#"))
        seen = set()
        while src and src.lstrip("#") in sources and src not in seen:  # a skin of a morph
            seen.add(src)
            src = sources[src.lstrip("#")]
        if src:
            inst.tag = inst.tag.replace("instance_controller", "instance_geometry")
            inst.set("url", src)
            for skel in inst.findall("{*}skeleton"):
                inst.remove(skel)
    for im in list(root.iter("{*}instance_material")):
        if (im.get("target") or "").lstrip("#") not in ids:
            im.getparent().remove(im)


def _scene(loaded: dict, warnings: list[str], colours_ok: bool = True):
    """A trimesh Scene from trimesh's Collada kwargs, keeping vertex colours: trimesh gives a
    primitive with a material *and* a ``COLOR`` input the material only, so a mesh coloured
    by its vertices would render flat. Where no texture is bound, the colours win (NaN/inf
    colours are dropped, out-of-range ones clamped, with a ``vertex-colors:`` warning)."""
    import trimesh  # lazy: trimesh, seconds of start-up

    scene = trimesh.Scene()
    said = set()
    for edge in loaded["graph"]:
        kw = dict(loaded["geometry"][edge["geometry"]])
        col = kw.pop("vertex_colors", None)
        if not colours_ok:
            col = None
        vis = kw.get("visual")
        textured = vis is not None and getattr(vis.material, "baseColorTexture", None) is not None
        if col is not None and not textured:
            col = np.asarray(col, dtype=np.float64)
            verdict, why = vertex_color_verdict(col)
            if verdict and why not in said:
                said.add(why)
                warnings.append(warning("vertex-colors", why))
            if verdict != "drop":
                kw.pop("visual", None)
                kw["vertex_colors"] = np.round(np.clip(col, 0, 1) * 255).astype(np.uint8)
        mesh = trimesh.Trimesh(process=False, **kw)
        scene.add_geometry(mesh, node_name=edge["frame_to"], geom_name=edge["geometry"],
                           transform=edge["matrix"])
    return scene


def prepare_dae(path: Path, out: ImportDir, limits: Limits) -> PreparedInput:
    data = path.read_bytes()
    root = parse_xml(data, path, "Collada")
    if _local(root.tag) != "COLLADA":
        raise AssetError(f"not a valid Collada file (root element <{_local(root.tag)}>)", path)
    if root.find("{*}scene/{*}instance_visual_scene") is None:
        raise AssetError("Collada file has no <scene><instance_visual_scene> (a library: nothing is placed)", path)
    warnings: list[str] = []
    colours_ok = _check_values(root, path, warnings)
    _repair_for_pycollada(root)
    for img in root.iter("{*}image"):
        init = img.find("{*}init_from")
        if init is None:
            continue
        ref_el = init.find("{*}ref")  # Collada 1.5: <init_from><ref>uri</ref></init_from>
        el = ref_el if ref_el is not None else init
        ref = (el.text or "").strip()
        if not ref:
            continue
        name = follow_texture(path.parent, ref, "init_from", out, limits, warnings, path, uri=True)
        el.text = name if name is not None else "orgdata-texture-not-followed"
    try:
        from trimesh.exchange.dae import load_collada  # lazy: trimesh, seconds of start-up

        loaded = load_collada(io.BytesIO(serialise_xml(root)), resolver=ContainedResolver(out.root))
        scene = _scene(loaded, warnings, colours_ok)
    except AssetError:
        raise
    except Exception as e:  # noqa: BLE001 - pycollada raises many types for bad files
        msg = " ".join(str(e).split())[:200] or type(e).__name__
        raise AssetError(f"Collada import failed: {type(e).__name__}: {msg}", path) from None
    # the file fixes its axis (as resolve_up_axis rules): the run's --up-axis does not apply
    return write_glb(scene, out, path, _declared_up(_asset_head(path)), limits, list(dict.fromkeys(warnings)))


#: The registry entry (orgdata.meshes.formats): Blender 5 reads no Collada, pre-flight converts
#: it to a +Y-up GLB that both renderers import as glTF.
ENTRIES = (MeshFormat("Collada", (".dae",), "gltf", prepare_dae, dae_triangles, dae_up_axis,
                      meters_per_unit=dae_meters_per_unit, up_axis_by_spec=True),)
