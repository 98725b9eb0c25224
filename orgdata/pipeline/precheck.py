"""Cheap checks of an asset file before any importer sees it (importers "succeed" on many
broken files: Blender turns NaN vertices into 0.0, trimesh drops their faces)."""
from __future__ import annotations

import json
import re
import struct
from pathlib import Path

__all__ = ["precheck_asset"]

_NONFINITE = re.compile(rb"^\s*v\s+[^\n]*\b(nan|inf|infinity)\b", re.IGNORECASE | re.MULTILINE)


def precheck_asset(path: str | Path) -> None:
    """Raise ``ValueError`` with a one-line reason if the file is obviously not a usable mesh."""
    p = Path(path)
    if not p.is_file():
        raise ValueError("file not found")
    size = p.stat().st_size
    if size == 0:
        raise ValueError("empty file (0 bytes)")
    suffix = p.suffix.lower()
    head = p.read_bytes()[:4096] if suffix != ".obj" else None
    if suffix == ".glb":
        if head[:4] != b"glTF":
            raise ValueError("not a binary glTF file (bad magic, expected 'glTF')")
        if len(head) < 12:
            raise ValueError("truncated glTF file (header shorter than 12 bytes)")
        _, length = struct.unpack("<II", head[4:12])
        if length > size:
            raise ValueError(f"truncated glTF file (header says {length} bytes, file has {size})")
    elif suffix == ".gltf":
        try:
            json.loads(p.read_text(encoding="utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as e:
            raise ValueError(f"not a valid glTF JSON file ({type(e).__name__})") from None
    elif suffix == ".obj":
        data = p.read_bytes()
        if b"\x00" in data[:65536]:
            raise ValueError("not a text OBJ file (binary data)")
        if _NONFINITE.search(data):
            raise ValueError("NaN/inf vertex coordinates")
        if not re.search(rb"^\s*f\s", data, re.MULTILINE):
            raise ValueError("OBJ has no faces")
