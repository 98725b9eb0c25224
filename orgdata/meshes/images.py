"""Texture checks before any importer decodes an image (no bpy here).

An image's declared size is read from its header (PNG ``IHDR``, JPEG ``SOF``, OpenEXR
``dataWindow``, Radiance ``-Y h +X w``; other formats through Pillow's header-only open) and
held against the pixel budget ``job.max_texture_px`` before anything is decoded: a PNG that
declares 60000×60000 is refused without allocating its 14 GB. An image within the budget is
then decoded (up to :data:`DECODE_CHECK_PX` pixels; larger ones are verified chunk by chunk)
so that a corrupt file is dropped with a warning instead of rendering magenta.

With ``job.texture_max_side_px`` set, an image whose longer side is above it is imported as a
downscaled copy (:func:`downscale_image`); only images within the pixel budget are decoded.
"""
from __future__ import annotations

import contextlib
import io
import struct
import warnings as _warnings
from dataclasses import dataclass
from pathlib import Path
from PIL import Image

from .base import AssetError, Limits
from .refs import ImportDir, resolve_reference, warning

__all__ = ["ImageCheck", "check_image", "declared_size", "follow_texture", "downscale_image",
           "use_texture_bytes", "check_texture_budget", "DECODE_CHECK_PX"]

#: Images up to this many pixels are fully decoded in pre-flight; larger ones only verified.
DECODE_CHECK_PX = 2048 * 2048

_PNG = b"\x89PNG\r\n\x1a\n"
# JPEG start-of-frame markers (SOF0..SOF15 without DHT C4, JPG C8, DAC CC)
_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


@dataclass(frozen=True)
class ImageCheck:
    """``ok``; else ``problem`` = ``"too-large"`` or ``"undecodable"`` with a one-line ``why``.
    ``size`` = (width, height) when the header states it."""

    ok: bool
    problem: str = ""
    why: str = ""
    size: tuple[int, int] | None = None


def _jpeg_size(data: bytes) -> tuple[int, int] | None:
    i, n = 2, len(data)
    while i + 4 <= n:
        if data[i] != 0xFF:
            return None
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
            i += 2
            continue
        seg = struct.unpack_from(">H", data, i + 2)[0]
        if marker in _SOF and i + 9 <= n:
            h, w = struct.unpack_from(">HH", data, i + 5)
            return w, h
        if marker == 0xDA:  # start of scan before any frame header
            return None
        i += 2 + seg
    return None


def _exr_size(data: bytes) -> tuple[int, int] | None:
    i = 8
    while i < len(data) and data[i] != 0:
        name_end = data.find(b"\x00", i)
        type_end = data.find(b"\x00", name_end + 1)
        if name_end < 0 or type_end < 0 or type_end + 5 > len(data):
            return None
        name = data[i:name_end]
        size = struct.unpack_from("<i", data, type_end + 1)[0]
        start = type_end + 5
        if name == b"dataWindow" and size == 16 and start + 16 <= len(data):
            x0, y0, x1, y1 = struct.unpack_from("<iiii", data, start)
            return x1 - x0 + 1, y1 - y0 + 1
        if size < 0:
            return None
        i = start + size
    return None


def _hdr_size(data: bytes) -> tuple[int, int] | None:
    head = data[:65536].split(b"\n")
    for k, line in enumerate(head):
        if not line.strip() and k + 1 < len(head):
            parts = head[k + 1].split()
            if len(parts) == 4 and parts[0] in (b"-Y", b"+Y") and parts[2] in (b"+X", b"-X"):
                try:
                    return int(parts[3]), int(parts[1])
                except ValueError:
                    return None
            return None
    return None


def declared_size(data: bytes) -> tuple[str, tuple[int, int] | None]:
    """``(format, (width, height))`` from the image's header without decoding pixels;
    size ``None`` when the header does not state it; format ``""`` when not an image."""
    if data.startswith(_PNG):
        if len(data) >= 24 and data[12:16] == b"IHDR":
            return "PNG", struct.unpack_from(">II", data, 16)
        return "PNG", None
    if data.startswith(b"\xff\xd8"):
        return "JPEG", _jpeg_size(data)
    if data.startswith(b"\x76\x2f\x31\x01"):
        return "EXR", _exr_size(data)
    if data.startswith((b"#?RADIANCE", b"#?RGBE")):
        return "HDR", _hdr_size(data)

    try:
        with _warnings.catch_warnings():
            _warnings.simplefilter("ignore")
            with Image.open(io.BytesIO(data)) as im:  # header only: pixels are read on load()
                return im.format or "image", im.size
    except Image.DecompressionBombError:
        return "image", (1 << 31, 1 << 31)  # Pillow refuses to even describe it
    except Exception:
        return "", None


def check_image(data: bytes, max_px: int) -> ImageCheck:
    """Check one image file's bytes: declared size against ``max_px``, then a bounded decode."""
    fmt, size = declared_size(data)
    if not fmt:
        return ImageCheck(False, "undecodable", "not an image file Blender reads")
    if size is None:
        return ImageCheck(False, "undecodable", f"{fmt} header states no size")
    w, h = size
    if w <= 0 or h <= 0:
        return ImageCheck(False, "undecodable", f"{fmt} header states {w}×{h} px", size)
    if w * h > max_px:
        return ImageCheck(False, "too-large", f"{fmt} declares {w}×{h} = {w * h} px, over "
                                              f"job.max_texture_px = {max_px}", size)
    if fmt in ("EXR", "HDR"):  # Pillow cannot decode these; the header was consistent
        return ImageCheck(True, size=size)

    try:
        with _warnings.catch_warnings():
            _warnings.simplefilter("ignore")
            with Image.open(io.BytesIO(data)) as im:
                if w * h <= DECODE_CHECK_PX:
                    im.load()
                else:
                    im.verify()
    except Image.DecompressionBombError:  # over Pillow's own limit, within ours: not verified
        return ImageCheck(True, size=size)
    except Exception as e:  # noqa: BLE001 - every decoder error means the same: cannot use it
        msg = " ".join(str(e).split())[:120] or type(e).__name__
        return ImageCheck(False, "undecodable", f"{fmt} does not decode ({msg})", size)
    return ImageCheck(True, size=size)


@contextlib.contextmanager
def _pillow_unbounded():
    """Pillow's own bomb limit (~179M px) off while decoding an image already held to
    ``job.max_texture_px`` (the budget is ours; Pillow's would refuse what the spec allows)."""
    old = Image.MAX_IMAGE_PIXELS
    Image.MAX_IMAGE_PIXELS = None
    try:
        with _warnings.catch_warnings():
            _warnings.simplefilter("ignore")
            yield
    finally:
        Image.MAX_IMAGE_PIXELS = old


def downscale_image(data: bytes, max_side_px: int) -> tuple[bytes, str, tuple[int, int], tuple[int, int]] | None:
    """``(encoded bytes, format, (W, H), (w, h))`` of ``data`` resized so that its longer side is
    ``max_side_px`` (aspect kept, each side ≥ 1 px; Lanczos, alpha premultiplied while filtering
    by Pillow); None when it is not larger or Pillow cannot decode its format (OpenEXR, Radiance
    HDR are imported as they are). PNG stays PNG (8 or 16 bit, alpha kept), JPEG stays JPEG
    (quality 95), anything else becomes PNG. Call it only on images :func:`check_image` passed:
    the decode is bounded by that check."""
    fmt, size = declared_size(data)
    if fmt in ("EXR", "HDR") or size is None or max(size) <= max_side_px:
        return None
    W, H = size
    s = max_side_px / max(W, H)
    w, h = max(1, round(W * s)), max(1, round(H * s))
    with _pillow_unbounded(), Image.open(io.BytesIO(data)) as im:
        if im.format == "JPEG":
            im.draft(im.mode, (w, h))  # let libjpeg decode at 1/2..1/8 scale first: less memory
        im.load()
        if im.mode == "P":
            im = im.convert("RGBA" if "transparency" in im.info else "RGB")
        elif im.mode == "1":
            im = im.convert("L")
        elif im.mode not in ("L", "LA", "RGB", "RGBA", "I", "I;16", "F", "CMYK"):
            im = im.convert("RGBA" if "A" in im.mode else "RGB")
        if im.mode == "I;16":
            small = im.convert("I").resize((w, h), Image.Resampling.LANCZOS, reducing_gap=3.0)
            small = small.convert("I;16")
        else:
            small = im.resize((w, h), Image.Resampling.LANCZOS, reducing_gap=3.0)
        out = io.BytesIO()
        if fmt == "JPEG" and small.mode in ("L", "RGB", "CMYK"):
            small.save(out, format="JPEG", quality=95)
            return out.getvalue(), "JPEG", (W, H), (w, h)
        if small.mode in ("F", "CMYK"):
            small = small.convert("RGB")
        small.save(out, format="PNG", compress_level=1)
        return out.getvalue(), "PNG", (W, H), (w, h)


#: Header bytes enough for :func:`declared_size` of every format it reads.
_HEADER_BYTES = 1 << 16


def check_texture_budget(target: Path, label: str, limits: Limits, source: Path) -> None:
    """Hold an image file that an importer will load as it is (a USD ``inputs:file``, a
    .blend ``Image.filepath``) to ``limits.max_texture_px`` from its header alone:
    :class:`AssetError` naming ``label`` when it declares more, as for every other format.
    A file that is no image or states no size is the importer's to judge."""
    try:
        with open(target, "rb") as f:
            head = f.read(_HEADER_BYTES)
    except OSError:
        return
    fmt, size = declared_size(head)
    if fmt and size is not None and size[0] > 0 and size[1] > 0 and size[0] * size[1] > limits.texture_px:
        w, h = size
        raise AssetError(f"texture {label}: {fmt} declares {w}×{h} = {w * h} px, over "
                         f"job.max_texture_px = {limits.texture_px}", source)


def use_texture_bytes(data: bytes, label: str, out: ImportDir, limits: Limits, warnings: list[str],
                      source: Path, hint: str, big_label: str | None = None) -> tuple[bool, str | None]:
    """Check one image's bytes (``label`` names it in messages) against ``limits``: ``(ok,
    name)``. ``ok`` False: undecodable, dropped with a warning. ``name``: the import-folder
    file of its downscaled copy (``hint`` names it) when ``limits.texture_max_side_px`` asked
    for one, else None (use the bytes as they are). Over ``max_texture_px``: :class:`AssetError`
    naming ``big_label`` (default ``label``)."""
    chk = check_image(data, limits.texture_px)
    if chk.problem == "too-large":
        raise AssetError(f"texture {big_label or label}: {chk.why}", source)
    if not chk.ok:
        warnings.append(warning("texture-undecodable", f"{label}: {chk.why}: flat material used"))
        return False, None
    if not limits.texture_max_side_px:
        return True, None
    try:
        small = downscale_image(data, limits.texture_max_side_px)
    except Exception as e:  # noqa: BLE001 - verified but not decodable after all (a large file)
        msg = " ".join(str(e).split())[:120] or type(e).__name__
        warnings.append(warning("texture-undecodable", f"{label}: does not decode ({msg}): flat material used"))
        return False, None
    if small is None:
        return True, None
    blob, fmt, (W, H), (w, h) = small
    stem = Path(hint).stem or "texture"
    name = out.add_bytes(f"{stem}.{'jpg' if fmt == 'JPEG' else 'png'}", blob)
    warnings.append(warning("texture-downscaled", f"{label} downscaled from {W}×{H} to {w}×{h} "
                                                 f"(job.texture_max_side_px = {limits.texture_max_side_px})"))
    return True, name


def follow_texture(folder: Path, ref: str, what: str, out: ImportDir, limits: Limits, warnings: list[str],
                   source: Path, *, uri: bool = False, boundary: Path | None = None) -> str | None:
    """The import-folder name of the texture file ``ref`` (``what``: the statement naming it,
    e.g. ``map_Kd``) when it may be used (a downscaled copy under ``limits.texture_max_side_px``);
    None when it is dropped (outside the asset's folder, missing or undecodable), with the
    warning added. A texture over ``limits.max_texture_px`` fails the object (:class:`AssetError`).
    A file referenced twice is checked, copied and warned about once."""
    r = resolve_reference(folder, ref, uri=uri, boundary=boundary)
    if r.problem == "outside":
        warnings.append(warning("reference-outside", f"{what} {ref} not followed ({r.why})"))
        return None
    if r.problem:
        warnings.append(warning("texture-missing", f"{ref} ({what}) not found: flat material used"))
        return None
    if r.target in out.derived:
        return out.derived[r.target]
    ok, small = use_texture_bytes(r.target.read_bytes(), f"{ref} ({what})", out, limits, warnings,
                                  source, r.target.name, big_label=ref)
    if not ok:
        return None
    if small is not None:
        out.derived[r.target] = small
        return small
    return out.name_for(r.target)
