"""The PNGs of the view pages, drawn server-side: numpy for the maps, matplotlib's object API
(``Figure``, never ``pyplot``: requests run in threads) for colour bars and overlays, Pillow for
thumbnails. Every function returns PNG bytes.

Conventions are the dataset's (docs/format.md, geometry.md): image axes u right, v down; NaN =
no value (drawn grey); pixel heights in pixels; depths in world units; angles in degrees.
"""
from __future__ import annotations

import io
import threading

import numpy as np
from PIL import Image

from ..dataset.format import RowRecord, camera_of, decode_png, rgb_png_of
from ..tools.preview import checkerboard_composite, _fields_panel
from ..geometry.reproject import foot_pixels

__all__ = ["BACKGROUNDS", "thumbnail", "rgb_picture", "heatmap", "fields_picture", "error_maps",
           "surface_feet", "mask_outline"]

#: background name → RGB in [0, 1] (``checker``: the preview's grey checkerboard)
BACKGROUNDS = {"checker": None, "white": (1.0, 1.0, 1.0), "black": (0.0, 0.0, 0.0), "grey": (0.5, 0.5, 0.5),
               "green": (0.2, 0.7, 0.3)}
_MPL = threading.Lock()  # matplotlib's font and path caches are not thread-safe


def _png(rgb01: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(np.clip(np.round(rgb01 * 255), 0, 255).astype(np.uint8)).save(buf, format="PNG")
    return buf.getvalue()


def _figure(W: int, H: int, width_in: float = 4.2):
    from matplotlib.figure import Figure  # lazy: matplotlib, start-up time

    return Figure(figsize=(width_in, max(1.6, width_in * H / max(W, 1))))


def _save(fig, dpi: int = 100) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight")
    return buf.getvalue()


def composite(rgba: np.ndarray, background: str = "checker", shadow_alpha: np.ndarray | None = None) -> np.ndarray:
    """RGBA uint8 ``(H, W, 4)`` over ``background`` (a :data:`BACKGROUNDS` name) with the row's
    shadow matte: ``c·α + B·(1 − α − shadow)`` (docs/format.md §3) → RGB float ``(H, W, 3)``."""
    if background not in BACKGROUNDS:
        raise ValueError(f"background must be one of {', '.join(BACKGROUNDS)}, got {background!r}")
    if BACKGROUNDS[background] is None:
        return checkerboard_composite(rgba, shadow_alpha=shadow_alpha)
    a = rgba[..., 3:4].astype(np.float64) / 255.0
    sh = 0.0 if shadow_alpha is None else np.nan_to_num(shadow_alpha.astype(np.float64))[..., None]
    keep = np.clip(1 - a - sh, 0, 1)
    return rgba[..., :3].astype(np.float64) / 255.0 * a + np.asarray(BACKGROUNDS[background]) * keep


def mask_outline(mask: np.ndarray) -> np.ndarray:
    """Bool ``(H, W)``: object pixels with a 4-neighbour off the object (or on the image border)."""
    m = np.asarray(mask, dtype=bool)
    p = np.pad(m, 1, constant_values=False)
    inner = p[:-2, 1:-1] & p[2:, 1:-1] & p[1:-1, :-2] & p[1:-1, 2:]
    return m & ~inner


def thumbnail(rec: RowRecord, side_px: int = 160) -> bytes:
    """The row's RGB over the checkerboard, fitted into ``side_px`` × ``side_px``."""
    rgba = decode_png(rgb_png_of(rec))
    img = Image.fromarray(np.clip(np.round(composite(rgba) * 255), 0, 255).astype(np.uint8))
    img.thumbnail((side_px, side_px), Image.Resampling.LANCZOS if max(img.size) > side_px else Image.Resampling.NEAREST)
    buf = io.BytesIO()
    img.save(buf, format="PNG")
    return buf.getvalue()


def rgb_picture(rgba: np.ndarray, mask: np.ndarray | None, background: str = "checker",
                shadow_alpha: np.ndarray | None = None, outline_rgb=(1.0, 0.1, 0.6)) -> bytes:
    """The RGB over ``background`` (with the shadow matte) and the mask's outline drawn on it."""
    out = composite(rgba, background, shadow_alpha)
    if mask is not None:
        out[mask_outline(np.asarray(mask) > 0.5)] = outline_rgb
    return _png(out)


def heatmap(values: np.ndarray, title: str, unit: str, cmap: str = "viridis", vmin: float | None = None,
            vmax: float | None = None) -> bytes:
    """One map as a colour map with its colour bar (``unit`` on top of it); NaN drawn grey."""
    a = np.asarray(values, dtype=np.float64)
    H, W = a.shape
    fin = a[np.isfinite(a)]
    lo = float(fin.min()) if vmin is None and len(fin) else (0.0 if vmin is None else vmin)
    hi = float(fin.max()) if vmax is None and len(fin) else (1.0 if vmax is None else vmax)
    if not hi > lo:
        hi = lo + 1e-6
    with _MPL:
        fig = _figure(W, H)
        ax = fig.add_subplot()
        im = ax.imshow(np.ma.masked_invalid(a), cmap=cmap, vmin=lo, vmax=hi, interpolation="nearest")
        ax.set_facecolor("#d9d9d9")
        cb = fig.colorbar(im, ax=ax, fraction=0.046, pad=0.03)
        cb.ax.tick_params(labelsize=7)
        cb.ax.set_title(unit, fontsize=7, pad=3)
        ax.set_title(title, fontsize=8, loc="left")
        ax.set_xticks([])
        ax.set_yticks([])
        return _save(fig)


def surface_feet(mask: np.ndarray, ph_px: np.ndarray, up_x: np.ndarray, up_y: np.ndarray,
                 count: int = 6) -> list[tuple[float, float, float, float]]:
    """Up to ``count`` object pixels spread over the mask (those with a finite pixel height
    nearest to the centre of its bounding box and to points on an ellipse inside it) and the feet the pixel heights put
    them on: ``[(u, v, u_foot, v_foot)]`` with ``foot = p − ph · U(p)`` (geometry.md §4, the up
    field ``U`` of the row, image axes y down)."""
    ok = (np.asarray(mask) > 0.5) & np.isfinite(ph_px) & np.isfinite(up_x) & np.isfinite(up_y)
    vs, us = np.nonzero(ok)
    if not len(us):
        return []
    # the object pixels nearest to points spread over its bounding box (a ring and the centre)
    cu, cv = (us.min() + us.max()) / 2, (vs.min() + vs.max()) / 2
    ru, rv = (us.max() - us.min()) / 2 * 0.7, (vs.max() - vs.min()) / 2 * 0.7
    ang = np.linspace(0, 2 * np.pi, max(count - 1, 1), endpoint=False) + np.pi / 2
    tu = np.concatenate([[cu], cu + ru * np.cos(ang)])[:count]
    tv = np.concatenate([[cv], cv + rv * np.sin(ang)])[:count]
    d = (us[None, :] - tu[:, None]) ** 2 + (vs[None, :] - tv[:, None]) ** 2
    pick = np.unique(np.argmin(d, axis=1))
    u, v = us[pick].astype(np.float64), vs[pick].astype(np.float64)
    foot, good = foot_pixels(None, ph_px[vs[pick], us[pick]], u, v, up=(up_x[vs[pick], us[pick]], up_y[vs[pick], us[pick]]))
    return [(float(a), float(b), float(f[0]), float(f[1])) for a, b, f, g in zip(u, v, foot, good) if g]


def fields_picture(rgba: np.ndarray, labels: dict, title: str = "", feet: bool = True) -> bytes:
    """The perspective field over the faded image (latitude contours every 10°, the horizon
    bold black, up-vector arrows) and the feet of a few surface points on the ground: a dot on
    the surface, a line along the up field to its foot, a cross at the foot."""
    H, W = np.shape(labels["latitude"])
    with _MPL:
        fig = _figure(W, H)
        ax = fig.add_subplot()
        _fields_panel(ax, np.asarray(rgba), labels["latitude"], labels["up_x"], labels["up_y"], arrows=14,
                      fontsize=6)
        if feet and "ph_front" in labels:
            for u, v, fu, fv in surface_feet(labels["mask"], np.asarray(labels["ph_front"], np.float64),
                                             np.asarray(labels["up_x"], np.float64),
                                             np.asarray(labels["up_y"], np.float64)):
                ax.plot([u, fu], [v, fv], color="#f28e00", linewidth=1.2)
                ax.plot([u], [v], "o", color="#f28e00", markersize=3)
                ax.plot([fu], [fv], "x", color="#d40000", markersize=6, markeredgewidth=1.6)
        ax.set_xlim(-0.5, W - 0.5)
        ax.set_ylim(H - 0.5, -0.5)
        ax.set_xticks([])
        ax.set_yticks([])
        if title:
            ax.set_title(title, fontsize=8, loc="left")
        return _save(fig)


def error_maps(pred: dict, true: dict) -> dict[str, np.ndarray]:
    """Per-pixel errors of predicted labels against true ones, ``(H, W)`` float64 each:
    ``ph_front``/``ph_back``: ``|pred − true|`` px on the true object (NaN elsewhere);
    ``latitude``: ``|Δλ|`` in degrees everywhere; ``up``: angle between the up vectors, degrees."""
    m = np.asarray(true["mask"]) > 0.5
    out = {}
    for c in ("ph_front", "ph_back"):
        d = np.abs(np.asarray(pred[c], np.float64) - np.asarray(true[c], np.float64))
        out[c] = np.where(m, d, np.nan)
    out["latitude"] = np.degrees(np.abs(np.asarray(pred["latitude"], np.float64) - np.asarray(true["latitude"], np.float64)))
    a = np.arctan2(np.asarray(pred["up_y"], np.float64), np.asarray(pred["up_x"], np.float64))
    b = np.arctan2(np.asarray(true["up_y"], np.float64), np.asarray(true["up_x"], np.float64))
    out["up"] = np.degrees(np.abs((a - b + np.pi) % (2 * np.pi) - np.pi))
    return out


def camera_text(rec: RowRecord) -> dict:
    """The camera of a row as display values: vfov, pitch, roll, yaw (°), f and c (px), C."""
    cam = camera_of(rec)
    K = np.asarray(rec["K"], np.float64).reshape(3, 3)
    return {"vfov": f"{rec['vfov_deg']:.2f}°", "pitch": f"{rec['pitch_deg']:+.2f}°",
            "roll": f"{rec['roll_deg']:+.2f}°", "yaw": f"{rec.get('yaw_deg', float('nan')):+.2f}°",
            "f": f"{K[0, 0]:.2f} px", "c": f"({K[0, 2]:.1f}, {K[1, 2]:.1f}) px",
            "position": "(" + ", ".join(f"{x:.3f}" for x in cam.position) + ")",
            "size": f"{rec['width']} × {rec['height']}"}
