"""XML of mesh files (Collada, 3MF) read without expanding anything (no bpy here).

Entity declarations are what XML bombs are made of (a "billion laughs" file of a few hundred
bytes expands to gigabytes; an external entity reads any local file), and no mesh exporter
writes them. So the parser resolves no entity, loads no DTD and opens no network, and a
document that declares entities or references one is refused (:class:`AssetError`). What is
handed to an importer afterwards is our own serialisation of the parsed tree: no DOCTYPE left.
"""
from __future__ import annotations

import re
from pathlib import Path
from lxml import etree

from .base import AssetError

__all__ = ["parse_xml", "serialise_xml"]


def _parser():
    # huge_tree: real Collada files hold float arrays above libxml2's 10 MB text-node limit;
    # its other guard (nesting depth) stays, and entities, the amplification, are refused.
    return etree.XMLParser(resolve_entities=False, no_network=True, load_dtd=False, dtd_validation=False,
                           attribute_defaults=False, huge_tree=True, remove_comments=True, remove_pis=True)


def _entities(what: str, n: int, path: Path) -> AssetError:
    return AssetError(f"{what} file declares {n} XML entit{'y' if n == 1 else 'ies'} "
                      "(entity expansion is refused: an XML bomb or an external-file read)", path)


def parse_xml(data: bytes, path: Path, what: str):
    """The root element of the XML document ``data`` (``what`` names the format in messages:
    ``"Collada"``). :class:`AssetError` for a document that is not well-formed XML or that
    declares or references entities (an XML bomb or an external-entity read)."""
    if not data.strip():
        raise AssetError(f"not a valid {what} file (empty)", path)
    # said before parsing: libxml2 may refuse a bomb itself, with a message naming nothing
    text = data.decode("utf-16", errors="replace").encode() if data[:2] in (b"\xff\xfe", b"\xfe\xff") else data
    n_decl = len(re.findall(rb"<!ENTITY\b", text))
    if n_decl:
        raise _entities(what, n_decl, path)
    try:
        root = etree.fromstring(data, _parser())
    except etree.XMLSyntaxError as e:
        msg = " ".join(str(e).split())[:160]
        raise AssetError(f"not a valid {what} file (XML: {msg})", path) from None
    except ValueError as e:  # e.g. a str with an encoding declaration; bytes never do this
        raise AssetError(f"not a valid {what} file ({e})", path) from None
    tree = root.getroottree()
    dtd = tree.docinfo.internalDTD
    n_decl = sum(1 for _ in dtd.iterentities()) if dtd is not None else 0
    if n_decl:
        raise _entities(what, n_decl, path)
    if tree.docinfo.system_url:
        raise AssetError(f"{what} file references an external DTD ({tree.docinfo.system_url}): refused", path)
    if any(True for _ in root.iter(etree.Entity)):
        raise AssetError(f"{what} file references an undeclared XML entity: refused", path)
    return root


def serialise_xml(root) -> bytes:
    """UTF-8 bytes of ``root`` (no DOCTYPE, nothing left to expand)."""
    return etree.tostring(root, xml_declaration=True, encoding="utf-8")
