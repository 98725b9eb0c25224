"""USD, USDA, USDC and USDZ files without bpy: counts, up axis, units and a sanitised copy.

Read with ``pxr`` (the ``usd-core`` package, imported lazily; the bpy wheel's own USD lives in
a versioned C++ namespace of its own, so both load in one process) at the layer level only
(``Sdf``): nothing is composed, so no referenced file is opened to read a layer.

Every asset path a layer names (sublayers, references, payloads, value clips, asset-valued
attributes and metadata such as texture ``inputs:file``) goes through
:func:`~orgdata.meshes.refs.resolve_reference` against the layer's own folder, inside the asset's
folder: a layer is sanitised in turn and written into the import folder, any other file is
copied there, and the path rewritten to the copy (``./r000_name``); everything else is removed
from the copy with a ``reference-outside:`` warning (a missing texture: ``texture-missing:``).
Path expressions (```${VAR}```) and URI schemes are never followed. A layer named as data
rather than as an arc (``assetInfo``'s ``identifier``) is never opened by composition: when it
is not there it is removed without a warning. Meshes referenced as Draco files (``.drc``, the
USD Draco plugin's layers) fail the object naming Draco (Blender's importer cannot decode them). A ``.usdz`` package is
unpacked under the one archive policy (:mod:`orgdata.meshes.archive`: member names, sizes,
ratios, checked before anything is written) and its root layer sanitised like a file.
No USD file can hold code: the importer's hooks are Blender add-ons, not file content.
"""
from __future__ import annotations

import re
import zipfile
from pathlib import Path
import tempfile

from .base import AssetError, Limits, MeshFormat, PreparedInput
from .refs import ImportDir, resolve_reference
from ..errors import warning, SetupError
from .archive import _extract_one, open_zip, safe_members
from .images import check_texture_budget

__all__ = ["usd_triangles", "usd_up_axis", "usd_meters_per_unit", "prepare_usd", "usd_layer_dependencies"]

#: Suffixes of layers (sanitised recursively); any other asset path is a plain file.
_LAYER_SUFFIXES = (".usd", ".usda", ".usdc", ".usdz")
#: Layers one asset may pull in (references of references ...).
_MAX_LAYERS = 512


def _sdf():
    try:
        from pxr import Sdf, UsdUtils  # lazy: pxr (usd-core), the render extra; noqa: F401
    except ImportError as e:  # pragma: no cover - usd-core is a dependency of the render extra

        raise SetupError(f"reading USD files needs the usd-core package ({e}): pip install usd-core") from None
    return Sdf


def _open_layer(path: Path):
    """The layer of a USD file, read afresh (never a cached layer), or AssetError."""
    Sdf = _sdf()
    from pxr import Tf  # lazy: pxr (usd-core), the render extra

    if path.suffix.lower() == ".usdz" and not zipfile.is_zipfile(path):
        raise AssetError("not a USDZ package (not a zip archive)", path)
    try:  # a .usdz opens as its root layer, read inside the package
        layer = Sdf.Layer.OpenAsAnonymous(str(path))
    except Tf.ErrorException as e:
        raise AssetError(f"unreadable USD file ({_tf_reason(e)})", path) from None
    if layer is None:
        raise AssetError("unreadable USD file", path)
    return layer


def _tf_reason(e: Exception) -> str:
    text = " ".join(str(e).split())
    m = re.search(r":\s*'([^']*)'", text)
    return (m.group(1) if m else text)[:200]


class _package:
    """Context: a .usdz unpacked into a temporary folder → (root layer path, member names)."""

    def __init__(self, path: Path, into: Path | None = None):
        self.path, self.into = path, into

    def __enter__(self):
        if self.into is None:
            self._tmp = tempfile.TemporaryDirectory(prefix="orgdata-usdz-")
            into = Path(self._tmp.name)
        else:
            self._tmp, into = None, self.into
        into.mkdir(parents=True, exist_ok=True)
        return _unpack(self.path, into)

    def __exit__(self, *exc):
        if self._tmp is not None:
            self._tmp.cleanup()


def _unpack(path: Path, into: Path) -> tuple[Path, list[str]]:
    """Unpack a .usdz into ``into`` under the one archive policy (member names and bomb caps:
    :func:`orgdata.meshes.archive.safe_members`, judged before anything is written); returns
    its root layer (the first member, by the USDZ spec) and the member names."""
    if not zipfile.is_zipfile(path):
        raise AssetError("not a USDZ package (not a zip archive)", path)
    with open_zip(path, "USDZ package") as zf:
        members = safe_members(zf, path, "USDZ package")
        if not members:
            raise AssetError("empty USDZ package", path)
        if members[0].name.rsplit(".", 1)[-1].lower() not in ("usd", "usda", "usdc"):
            raise AssetError("USDZ package does not start with a USD layer", path)
        root = None
        for m in members:
            target = _extract_one(zf, m, into, path, "USDZ package")
            if root is None:
                root = target.resolve()
    return root, [m.name for m in members]


#: How much of a USDA file is read for its layer metadata before parsing it all.
_HEADER_BYTES = 1 << 20
_TOKEN = re.compile(r'\s+|#[^\n]*|"""(?:\\.|[^\\])*?"""|\'\'\'(?:\\.|[^\\])*?\'\'\'|"(?:\\.|[^"\\\n])*"'
                    r"|'(?:\\.|[^'\\\n])*'|[()\[\]{}=]|[^\s()\[\]{}=\"'#]+")


def _usda_header(path: Path) -> dict | None:
    """The layer metadata of a USDA text file read from its header alone (discovery calls the
    registry's ``up_axis`` for every file: a 100 MB USDA is not parsed for it), or None when
    the file is not USDA text or its metadata block does not end within the first MiB."""
    with open(path, "rb") as f:
        head = f.read(_HEADER_BYTES)
    if not head.startswith(b"#usda"):
        return None
    text = head.decode("utf-8", "replace").split("\n", 1)[-1]
    toks, depth, pos = [], 0, 0
    while pos < len(text):
        m = _TOKEN.match(text, pos)
        if m is None:
            return None
        pos, t = m.end(), m.group()
        if t.isspace() or t.startswith("#"):
            continue
        if depth == 0 and t != "(":
            return {"upAxis": None, "metersPerUnit": None}  # no layer metadata: USD's fallbacks
        if t in "([{":
            depth += 1
        elif t in ")]}":
            depth -= 1
            if depth == 0:
                break
        elif depth == 1:  # the block's own entries, not nested dictionaries or lists
            toks.append(t)
    else:
        return None  # not closed within the header bytes (or a string cut by them)
    info: dict = {"upAxis": None, "metersPerUnit": None}
    for k in range(len(toks) - 2):
        if toks[k] in info and toks[k + 1] == "=":
            v = toks[k + 2]
            if toks[k] == "upAxis" and v[:1] in "\"'":
                info["upAxis"] = v[1:-1] if v[1:-1].isalpha() else None
            elif toks[k] == "metersPerUnit":
                try:
                    info["metersPerUnit"] = float(v)
                except ValueError:
                    return None
    return info


def _root_info(path: Path) -> dict:
    if path.suffix.lower() != ".usdz":
        info = _usda_header(path)
        if info is not None:
            return info
    layer = _open_layer(path)
    return {"upAxis": layer.pseudoRoot.GetInfo("upAxis") if layer.pseudoRoot.HasInfo("upAxis") else None,
            "metersPerUnit": layer.pseudoRoot.GetInfo("metersPerUnit")
            if layer.pseudoRoot.HasInfo("metersPerUnit") else None}


def usd_up_axis(path: Path) -> str | None:
    """``y`` or ``z``: the root layer's ``upAxis`` (USD's fallback, Y, when not authored).
    The importer applies it."""
    try:
        up = _root_info(path)["upAxis"]
    except AssetError:
        return "y"
    return "z" if str(up).upper() == "Z" else "y"


def usd_meters_per_unit(path: Path) -> float | None:
    """The root layer's ``metersPerUnit`` (USD's fallback, 0.01, when not authored)."""
    try:
        m = _root_info(path)["metersPerUnit"]
    except AssetError:
        return None
    return float(m) if m is not None and float(m) > 0 else 0.01


def _layer_triangles(layer) -> int:
    """Σ (count − 2) over the ``faceVertexCounts`` of every mesh spec in ``layer`` outside
    variants (its default value, else its first time sample)."""
    total = 0

    def visit(path):
        nonlocal total
        if not path.IsPropertyPath() or path.name != "faceVertexCounts" or path.ContainsPrimVariantSelection():
            return  # a variant's mesh renders only when selected: not part of a lower bound
        spec = layer.GetAttributeAtPath(path)
        if spec is None:
            return
        val = spec.default if spec.HasDefaultValue() else None
        if val is None:
            times = layer.ListTimeSamplesForPath(path)
            if times:
                val = layer.QueryTimeSample(path, min(times))
        if val is not None:
            try:
                total += sum(max(int(c) - 2, 0) for c in val)
            except (TypeError, ValueError):
                pass

    layer.Traverse(layer.pseudoRoot.path, visit)
    return total


def usd_triangles(path: Path) -> int | None:
    """Triangles the file's layers state (``faceVertexCounts``), over the root layer and the
    layers inside the asset's folder it names (references, payloads, sublayers), each once.
    A lower bound: instancing and subdivision add to it."""
    path = Path(path)
    if path.suffix.lower() == ".usdz":
        with _package(path) as (root, _):
            return _triangles_tree(root, root.parent)
    return _triangles_tree(path, path.parent)


def _triangles_tree(path: Path, boundary: Path) -> int:
    todo, seen, total = [path.resolve()], set(), 0
    while todo and len(seen) < _MAX_LAYERS:
        p = todo.pop()
        if p in seen:
            continue
        seen.add(p)
        if p.suffix.lower() == ".usdz":
            continue  # a nested package: counted by its import
        layer = _open_layer(p)
        total += _layer_triangles(layer)
        for dep in layer.GetCompositionAssetDependencies():
            if _expression(dep):
                continue
            ref = resolve_reference(p.parent, dep, uri=True, boundary=boundary)
            if ref.target is not None and ref.target.suffix.lower() in _LAYER_SUFFIXES:
                todo.append(ref.target)
    return total


def usd_layer_dependencies(path: Path, boundary: Path) -> list[Path]:
    """The USD layers (``.usd``/``.usda``/``.usdc``/``.usdz``, resolved) that the layer ``path``
    names by composition arcs (sublayers, references, payloads) inside ``boundary``: the parts
    of one asset that discovery must not list as objects of their own. [] when it does not
    read."""
    try:
        layer = _open_layer(Path(path))
    except AssetError:
        return []
    out = []
    for dep in layer.GetCompositionAssetDependencies():
        if _expression(dep):
            continue
        ref = resolve_reference(Path(path).parent, dep, uri=True, boundary=boundary)
        if ref.target is not None and ref.target.suffix.lower() in _LAYER_SUFFIXES:
            out.append(ref.target)
    return out


def _expression(p: str) -> bool:
    """An asset path expression (```${VAR}/x.usd```): evaluated by composition, never followed."""
    return p.strip().startswith("`")


class _Sanitiser:
    def __init__(self, out: ImportDir, boundary: Path, warnings: list[str], limits: Limits | None = None):
        self.out, self.boundary, self.warnings = out, boundary, warnings
        self.limits = limits or Limits()
        self.layers: dict[Path, str] = {}
        #: composition arcs to Draco-compressed meshes (``.drc``): no importer here decodes them
        self.draco: list[str] = []

    def layer(self, src: Path, suffix: str | None = None) -> str:
        """Write the sanitised copy of layer ``src`` (read as a ``suffix`` file; default its
        own) into the import folder; returns its name."""
        if src in self.layers:
            return self.layers[src]
        if len(self.layers) >= _MAX_LAYERS:
            raise AssetError(f"more than {_MAX_LAYERS} USD layers", src)
        suffix = suffix or src.suffix.lower()
        stem = re.sub(r"[^A-Za-z0-9._-]", "_", src.stem)[-60:] or "layer"
        if suffix == ".usdz":  # a nested package: unpacked beside, its root layer sanitised
            into = self.out.root / f"p{len(self.layers):03d}_{stem}"
            self.layers[src] = ""  # cycle guard
            root, _ = _unpack(src, into)
            inner = _Sanitiser(self.out, into, self.warnings, self.limits)
            inner.layers = self.layers
            inner.draco = self.draco
            name = inner.layer(root.resolve())
            self.layers[src] = name
            return name
        name = f"l{len(self.layers):03d}_{stem}{suffix if suffix != '.usd' else '.usdc'}"
        self.layers[src] = name
        from pxr import UsdUtils  # lazy: pxr (usd-core), the render extra

        opened = src
        if src.suffix.lower() != suffix:  # a blob without the suffix: USD picks the format by it
            opened = self.out.root / f"src_{stem}{suffix}"
            opened.symlink_to(src)
        layer = _open_layer(opened)
        folder = src.parent
        # composition arcs may only name USD layers (an .mtlx or other plugin format could
        # pull in files of its own)
        arcs = set(layer.GetCompositionAssetDependencies())

        def fix(asset: str) -> str:
            if not asset:
                return asset
            if _expression(asset):
                self.warnings.append(warning("reference-outside", f"asset path expression {asset} not followed"))
                return ""
            if "<UDIM>" in asset or "<udim>" in asset:
                self.warnings.append(warning("texture-missing", f"UDIM texture {asset} not followed"))
                return ""
            if asset in arcs and asset.lower().split("?")[0].endswith(".drc"):
                self.draco.append(asset)
                return ""
            if asset in arcs and not asset.lower().split("?")[0].endswith(_LAYER_SUFFIXES):
                self.warnings.append(warning("reference-outside", f"layer {asset} not followed "
                                                                  f"(not a USD layer)"))
                return ""
            ref = resolve_reference(folder, asset, uri=True, boundary=self.boundary)
            if ref.target is None:
                if ref.problem == "outside":
                    self.warnings.append(warning("reference-outside", f"{asset} not followed (outside the asset folder)"))
                elif asset not in arcs and asset.lower().split("?")[0].endswith(_LAYER_SUFFIXES):
                    return ""  # a layer named as data (assetInfo's identifier): nothing opens it
                else:
                    kind = "reference-outside" if asset.lower().endswith(_LAYER_SUFFIXES) else "texture-missing"
                    what = "layer" if kind == "reference-outside" else "texture"
                    self.warnings.append(warning(kind, f"{what} {asset} not found ({ref.why})"))
                return ""
            if ref.target.suffix.lower() in _LAYER_SUFFIXES:
                new = self.layer(ref.target)
                return f"./{new}" if new else ""

            check_texture_budget(ref.target, asset, self.limits, src)  # Blender loads it as it is
            return f"./{self.out.name_for(ref.target)}"

        from pxr import Tf  # lazy: pxr (usd-core), the render extra

        try:
            UsdUtils.ModifyAssetPaths(layer, fix)
            ok = layer.Export(str(self.out.root / name))
        except Tf.ErrorException as e:
            raise AssetError(f"unusable USD layer ({_tf_reason(e)})", src) from None
        if not ok:
            raise AssetError("USD layer could not be written back", src)
        return name


def prepare_usd(path: Path, out: ImportDir, limits: Limits) -> PreparedInput:
    """Check a USD/USDA/USDC/USDZ file and write its sanitised copy (module docstring) into
    ``out``; the importer reads the copy of the root layer."""
    warnings: list[str] = []
    suffix = out.suffix or path.suffix.lower()  # a symlinked model.usdz may point to a blob
    if suffix == ".usdz":
        into = out.root / "package"
        root, _ = _unpack(path, into)
        s = _Sanitiser(out, into.resolve(), warnings, limits)
        name = s.layer(root.resolve())
    else:
        s = _Sanitiser(out, path.parent.resolve(), warnings, limits)
        name = s.layer(path.resolve(), suffix)
    if s.draco:
        names = ", ".join(dict.fromkeys(s.draco))
        raise AssetError(f"USD meshes are Draco-compressed ({names}): Blender's USD importer has no Draco "
                         "decoder, so they would be missing from the render", path)
    return PreparedInput(path, out.root / name, "usd", list(dict.fromkeys(warnings)))


#: The registry entry (orgdata.meshes.formats): the stage's upAxis / metersPerUnit (USD's
#: fallbacks: Y, 0.01), which Blender's importer applies.
ENTRIES = (MeshFormat("USD", (".usd", ".usda", ".usdc", ".usdz"), "usd", prepare_usd, usd_triangles, usd_up_axis,
                      renderers=frozenset({"blender"}), meters_per_unit=usd_meters_per_unit,
                      up_axis_by_spec=True),)
