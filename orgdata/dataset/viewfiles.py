"""Per-view files outside the shards: one file per view, named by the view's id.

External estimators (MiDaS, LeReS, Depth Anything, a camera estimator ...) run on exported images
and write one output per view; ``orgdata eval --depth DIR`` reads them back. The only naming
rule is :func:`view_stem`::

    <object_id with "/" replaced by "__">@<view>.<ext>      e.g.  chairs__0001.glb@3.npy

so ``spot/spot.obj`` view 0 is ``spot__spot.obj@0``. An id that would not make a safe file name
(longer than :data:`MAX_STEM_BYTES` bytes with its view, or holding a control character or one
of ``: * ? " < > |`` or a backslash) keeps a readable prefix (those characters as ``_``) and gets ``~`` and
12 hex digits of its BLAKE2b hash instead: ``<prefix>~3f9a0c2b71de@<view>``, unique per id and
stable across machines. Every command that writes per-view files names them with
:func:`view_stem` (``export --images``, ``predict``'s view folders, depth maps), and ``eval``
finds them with it. Single-channel maps are read from NPY
(any float/int dtype, shape (H, W) or (H, W, 1)), EXR (a channel named ``Z``, ``depth``, ``Y``
or ``R``, or the only channel) and 16-bit PNG (as stored, uint16 → float32; the scale is
arbitrary, so use it only with scale-invariant metrics).

Per-view cameras (``<stem>.json``, e.g. from an external camera estimator) are read with
:func:`read_camera`: either ``K`` and ``R`` (3×3, orgdata's convention: K in pixels with pixel
centres at integers, R world→camera OpenCV with world Z up) or ``vfov_deg``, ``pitch_deg``,
``roll_deg`` (degrees; pitch positive looking up, roll positive = camera turned clockwise as the
photographer sees it; docs/geometry.md §1). ``orgdata predict``'s ``camera.json`` has both.
"""
from __future__ import annotations

import hashlib
import re
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import io
import OpenEXR
import json
from PIL import Image
from ..fileio import atomic_write_bytes
from ..geometry.camera import Camera

if TYPE_CHECKING:  # pragma: no cover
    from ..geometry.camera import Camera

__all__ = ["point_cloud_ply", "view_stem", "MAX_STEM_BYTES", "parse_view_stem", "find_view_file", "read_map", "write_map", "read_camera",
           "read_camera_file", "CameraFile", "exr_bytes",
           "MAP_SUFFIXES"]

MAP_SUFFIXES = (".npy", ".exr", ".png")
#: Longest view stem, in UTF-8 bytes: file names are limited to 255 bytes, and atomic writes add
#: a ~40-byte temporary prefix and suffix (``orgdata.fileio.atomic_path``), extensions a few more.
MAX_STEM_BYTES = 120
_UNSAFE = re.compile(r'[\x00-\x1f\x7f\\:*?"<>|\ud800-\udfff]')
_HASH_HEX = 12


def view_stem(object_id: str, view: int) -> str:
    """The file stem of view ``view`` of ``object_id`` (no extension): always a safe file name
    of at most :data:`MAX_STEM_BYTES` bytes (module docstring).

    >>> view_stem("spot/spot.obj", 0)
    'spot__spot.obj@0'
    >>> len(view_stem("x" * 300, 3).encode()) <= MAX_STEM_BYTES
    True
    """
    base = str(object_id).replace("/", "__")
    tail = f"@{int(view)}"
    safe = _UNSAFE.sub("_", base)
    if safe == base and len((base + tail).encode("utf-8")) <= MAX_STEM_BYTES:
        return base + tail
    digest = hashlib.blake2b(str(object_id).encode("utf-8", "surrogatepass"), digest_size=_HASH_HEX // 2).hexdigest()
    room = MAX_STEM_BYTES - len(tail) - 1 - _HASH_HEX
    prefix = safe.encode("utf-8")[:room].decode("utf-8", "ignore")  # whole characters only
    return f"{prefix}~{digest}{tail}"


def parse_view_stem(stem: str) -> tuple[str, int]:
    """Inverse of :func:`view_stem`: ``"a__b.glb@3"`` → ``("a/b.glb", 3)``. An id that itself
    contains ``__``, or one that was shortened with a hash, does not round-trip: look files up
    from known ids with :func:`find_view_file`."""
    obj, sep, view = stem.rpartition("@")
    if not sep or not obj or not view.isdigit():
        raise ValueError(f"{stem!r} is not a view file stem (expected <object_id with / as __>@<view>)")
    return obj.replace("__", "/"), int(view)


def find_view_file(directory: str | Path, object_id: str, view: int,
                   suffixes: tuple[str, ...] = MAP_SUFFIXES) -> Path | None:
    """The file of this view in ``directory`` with the first matching suffix, or None."""
    d = Path(directory)
    stem = view_stem(object_id, view)
    for s in suffixes:
        p = d / f"{stem}{s}"
        if p.is_file():
            return p
    return None


def read_map(path: str | Path) -> np.ndarray:
    """A single-channel map as float32 ``(H, W)``; raises ``ValueError`` naming the file."""
    p = Path(path)
    suf = p.suffix.lower()
    try:
        if suf == ".npy":
            a = np.load(p, allow_pickle=False)
        elif suf == ".exr":
            with OpenEXR.File(str(p), separate_channels=True) as f:
                ch = f.channels()
                name = next((n for n in ("Z", "depth", "Y", "R") if n in ch), None)
                if name is None:
                    if len(ch) != 1:
                        raise ValueError(f"no Z/depth/Y/R channel among {sorted(ch)}")
                    name = next(iter(ch))
                a = np.array(ch[name].pixels)
        elif suf == ".png":
            with Image.open(p) as im:
                if im.mode not in ("I;16", "I;16B", "I", "L"):
                    raise ValueError(f"PNG mode {im.mode} is not a single-channel 16-bit map")
                a = np.array(im)
        else:
            raise ValueError(f"unsupported suffix {suf!r} (expected {', '.join(MAP_SUFFIXES)})")
    except ValueError as e:
        raise ValueError(f"{p}: {e}") from None
    except Exception as e:  # noqa: BLE001 - truncated/corrupt files raise many types
        raise ValueError(f"{p}: unreadable ({type(e).__name__}: {e})") from None
    a = np.asarray(a)
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[..., 0]
    if a.ndim != 2:
        raise ValueError(f"{p}: expected a single-channel (H, W) map, got shape {a.shape}")
    return a.astype(np.float32)


def exr_bytes(chans: dict[str, np.ndarray]) -> bytes:
    """Float32 ZIP-compressed scanline EXR of equal ``(H, W)`` channels."""
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    buf = io.BytesIO()
    OpenEXR.File(header, {k: np.ascontiguousarray(v, np.float32) for k, v in chans.items()}).write(buf)
    return buf.getvalue()


#: A PLY vertex of :func:`point_cloud_ply`: position (float32) and RGBA colour.
_PLY_VERTEX = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                        ("red", "u1"), ("green", "u1"), ("blue", "u1"), ("alpha", "u1")])


def point_cloud_ply(points: np.ndarray, colors: np.ndarray) -> bytes:
    """A binary little-endian PLY file of a coloured point cloud: ``points`` (N, 3) in any
    frame and unit (stored as float32), ``colors`` (N, 4) uint8 RGBA. The vertex layout is
    trimesh's and MeshLab's (``x y z`` float, ``red green blue alpha`` uchar); written here,
    not by trimesh, whose import costs ~1 CPU-s in every ``orgdata predict``."""
    p = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    c = np.asarray(colors, dtype=np.uint8).reshape(-1, 4)
    if len(p) != len(c):
        raise ValueError(f"{len(p)} points but {len(c)} colours")
    v = np.empty(len(p), dtype=_PLY_VERTEX)
    for i, k in enumerate("xyz"):
        v[k] = p[:, i]
    for i, k in enumerate(("red", "green", "blue", "alpha")):
        v[k] = c[:, i]
    props = "".join(f"property {'float' if _PLY_VERTEX[k].kind == 'f' else 'uchar'} {k}\n" for k in _PLY_VERTEX.names)
    header = f"ply\nformat binary_little_endian 1.0\ncomment orgdata\nelement vertex {len(v)}\n{props}end_header\n"
    return header.encode("ascii") + v.tobytes()


def write_map(directory: str | Path, object_id: str, view: int, arr: np.ndarray, suffix: str = ".npy") -> Path:
    """Write a float map for one view (atomically) and return its path."""
    a = np.asarray(arr, dtype=np.float32)
    if a.ndim != 2:
        raise ValueError(f"write_map: expected (H, W), got {a.shape}")
    p = Path(directory) / f"{view_stem(object_id, view)}{suffix}"
    if suffix == ".npy":
        buf = io.BytesIO()
        np.save(buf, a)
        data = buf.getvalue()
    elif suffix == ".exr":
        data = exr_bytes({"Z": a})
    else:
        raise ValueError(f"write_map: unsupported suffix {suffix!r} (.npy or .exr)")
    atomic_write_bytes(p, data)
    return p


@dataclass(frozen=True)
class CameraFile:
    """A camera JSON read back: ``camera`` (at the JSON's ``camera_position``, else the origin),
    whether the file gave a position, and which keys defined it (for messages)."""

    camera: "Camera"
    has_position: bool
    how: str


def _first(d: dict, *names):
    for n in names:
        if n in d and d[n] is not None:
            return n, d[n]
    return None, None


def _matrix(path, name, value, shape):
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{path}: {name} is not a numeric array") from None
    if a.size != int(np.prod(shape)):
        raise ValueError(f"{path}: {name} has {a.size} numbers, expected {int(np.prod(shape))}")
    a = a.reshape(shape)
    if not np.isfinite(a).all():
        raise ValueError(f"{path}: {name} contains NaN or inf")
    return a


def read_camera_file(path: str | Path, width: int, height: int, what: str = "image") -> CameraFile:
    """A camera JSON for an image of ``width`` × ``height`` pixels (the one reader of camera
    files: ``eval --camera``, ``compose --camera``).

    Accepted keys (those of ``orgdata export``/``reconstruct``/``predict`` camera files and of
    :meth:`~orgdata.geometry.recover.CameraFit.to_dict` among them):

    - ``vfov_deg`` (or ``vfov``), ``pitch_deg`` (``pitch``), ``roll_deg`` (``roll``), degrees,
      optional ``yaw_deg`` (``yaw``) and ``principal_point`` ``[cx, cy]``; or
    - ``K`` (3×3, nested or 9 numbers, pixels) and ``R`` (world→camera, OpenCV axes); these win
      when both forms are present;
    - optional ``width``, ``height``: must equal the image's size; optional ``camera_position``
      (or ``position``, world units).

    Raises ``ValueError`` naming the file: unreadable JSON, missing keys, a size other than the
    image's, a non-rotation ``R``, a principal point outside the image (or far from its centre
    when the file gives no size: a camera made for another image size). ``what`` names the image
    in messages (``"background"`` for compose)."""
    path = Path(path)
    try:
        d = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ValueError(f"{path}: not a readable camera JSON ({type(e).__name__}: {e})") from None
    if not isinstance(d, dict):
        raise ValueError(f"{path}: a camera JSON must be an object with keys, got {type(d).__name__}")
    W, H = int(width), int(height)
    jw, jh = d.get("width"), d.get("height")
    if (jw is None) != (jh is None):
        raise ValueError(f"{path}: give both width and height or neither (has only "
                         f"{'width' if jh is None else 'height'})")
    if jw is not None:
        try:
            jw, jh = int(jw), int(jh)
        except (TypeError, ValueError):
            raise ValueError(f"{path}: width and height must be integers, got {jw!r}, {jh!r}") from None
    if jw is not None and (jw, jh) != (W, H):
        raise ValueError(f"{path}: the camera is {jw}x{jh} but the {what} is {W}x{H}: "
                         f"use the {what} the camera belongs to (or resize it to the camera's size)")
    _, pos = _first(d, "camera_position", "position")
    position = np.zeros(3) if pos is None else _matrix(path, "camera_position", pos, (3,))
    K, R = _first(d, "K")[1], _first(d, "R")[1]
    kf, vfov = _first(d, "vfov_deg", "vfov")
    kp, pitch = _first(d, "pitch_deg", "pitch")
    kr, roll = _first(d, "roll_deg", "roll")
    if K is not None and R is not None:
        K = _matrix(path, "K", K, (3, 3))
        R = _matrix(path, "R", R, (3, 3))
        if np.abs(R @ R.T - np.eye(3)).max() > 1e-5 or np.linalg.det(R) < 0:
            raise ValueError(f"{path}: R is not a rotation (R Rᵀ ≠ I or det < 0)")
        if not (K[0, 0] > 0 and K[1, 1] > 0) or np.abs(K[2] - [0, 0, 1]).max() > 1e-9:
            raise ValueError(f"{path}: K must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0")
        how = "K, R"
    elif vfov is not None and pitch is not None and roll is not None:
        try:
            vfov, pitch, roll = float(vfov), float(pitch), float(roll)
            yaw = float(_first(d, "yaw_deg", "yaw")[1] or 0.0)
        except (TypeError, ValueError):
            raise ValueError(f"{path}: vfov/pitch/roll/yaw must be numbers") from None
        if not 0 < vfov < 180:
            raise ValueError(f"{path}: {kf} = {vfov} is not in (0, 180) degrees")
        pp = d.get("principal_point")
        cam = Camera.from_angles(W, H, vfov, pitch, roll, yaw,
                                 principal_point=None if pp is None else
                                 _matrix(path, "principal_point", pp, (2,)))
        K, R = cam.K, cam.R
        how = f"{kf}, {kp}, {kr}"
    else:
        have = sorted(d)
        need_a = [k for k, v in (("vfov_deg", vfov), ("pitch_deg", pitch), ("roll_deg", roll)) if v is None]
        need_b = [k for k, v in (("K", K), ("R", R)) if v is None]
        raise ValueError(f"{path}: camera JSON is missing keys: give vfov_deg, pitch_deg, roll_deg "
                         f"(missing {need_a}) or K and R (missing {need_b}); it has {have}")
    c = K[:2, 2]
    if not (-0.5 <= c[0] <= W - 0.5 and -0.5 <= c[1] <= H - 0.5):
        raise ValueError(f"{path}: principal point ({c[0]:.1f}, {c[1]:.1f}) lies outside the "
                         f"{W}x{H} {what}: the camera belongs to an image of another size")
    if jw is None and (abs(c[0] - (W - 1) / 2) > 0.1 * W or abs(c[1] - (H - 1) / 2) > 0.1 * H):
        raise ValueError(f"{path}: principal point ({c[0]:.1f}, {c[1]:.1f}) is far from the centre "
                         f"of the {W}x{H} {what}, so the camera was probably made for another "
                         "image size: add its width and height to the JSON")
    return CameraFile(Camera(W, H, K, R, position), pos is not None, how)


def read_camera(path: str | Path, width: int, height: int):
    """The :class:`~orgdata.geometry.camera.Camera` of a camera JSON (:func:`read_camera_file`)."""
    return read_camera_file(path, width, height).camera
