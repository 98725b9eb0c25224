"""``orgdata preview``: contact sheets of dataset views (matplotlib, Agg backend).

Per view, five panels: the RGB over a checkerboard (alpha visible; the contact shadow darkens
the board when the row has one) with a caption (and the environment map, if any), the
perspective field over the image (latitude contour lines every 10°, the horizon bold, up-vector
arrows on a coarse grid, as in the paper's figure), front and back pixel height as colour maps
sharing one colour bar scale, and the mask. ``--row`` draws one view large.
"""
from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from ..dataset.format import record_to_row

__all__ = ["select_records", "contact_sheet", "single_view", "checkerboard_composite",
           "fields_picture", "ph_picture"]

PANELS = ("RGB", "perspective field", "pixel height, front", "pixel height, back", "mask")


def _plt():
    import matplotlib  # lazy: ~1 s with pyplot, and the Agg backend is chosen first

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt  # lazy: matplotlib, start-up time

    return plt


def select_records(ds, rows: int | None = None, objects=None) -> list[dict]:
    """The first ``rows`` records (in shard order), restricted to ``objects`` when given.
    Raises ``KeyError`` naming ids that are not in the dataset."""
    if objects:
        idx = ds.index()
        have = {o for o, _ in idx}
        unknown = [o for o in objects if o not in have]
        if unknown:
            raise KeyError(f"{ds.root}: no rows of object(s) {', '.join(unknown)}")
        keys = sorted((k for k in idx if k[0] in set(objects)), key=lambda k: idx[k])
        keys = keys[:rows] if rows else keys
        return [ds.get_record(o, v) for o, v in keys]
    out = []
    for rec in ds.records():
        out.append(rec)
        if rows and len(out) >= rows:
            break
    return out


def selected_count(ds, objects=None) -> int:
    """How many views :func:`select_records` chooses from without a ``rows`` limit."""
    idx = ds.index()
    if not objects:
        return len(idx)
    wanted = set(objects)
    return sum(1 for o, _ in idx if o in wanted)


def checkerboard_composite(rgba: np.ndarray, square: int | None = None,
                           shadow_alpha: np.ndarray | None = None) -> np.ndarray:
    """RGBA uint8 over a light/dark grey checkerboard → RGB float in [0, 1]; with the row's
    ``shadow_alpha`` the contact shadow darkens the board (format.OPTIONAL_CHANNELS)."""
    H, W = rgba.shape[:2]
    square = square or max(4, min(H, W) // 16)
    yy, xx = np.mgrid[0:H, 0:W]
    board = np.where(((yy // square) + (xx // square)) % 2 == 0, 0.97, 0.87)[..., None]
    a = rgba[..., 3:4].astype(np.float64) / 255.0
    keep = 1 - a if shadow_alpha is None else np.clip(1 - a - shadow_alpha.astype(np.float64)[..., None], 0, 1)
    return rgba[..., :3].astype(np.float64) / 255.0 * a + board * keep


def _caption(row) -> str:
    world = next((w for w in row.lights if isinstance(w, dict) and "hdri" in w), None)
    env = f"\n{world['hdri'].rsplit('/', 1)[-1].rsplit('.', 1)[0]} {world['hdri_rotation_deg']:.0f}°" if world else ""
    return (f"{row.object_id}:{row.view}\nvfov {row.vfov_deg:.1f}°  pitch {row.pitch_deg:+.1f}°  "
            f"roll {row.roll_deg:+.1f}°" + env)


def _fields_panel(ax, rgba, latitude, up_x, up_y, arrows: int = 12, fontsize: float = 6.0):
    lat = np.degrees(np.asarray(latitude, dtype=np.float64))
    H, W = lat.shape
    a = rgba[..., 3:4].astype(np.float64) / 255.0
    on_white = rgba[..., :3] / 255.0 * a + (1 - a)
    ax.imshow(on_white * 0.6 + 0.4, interpolation="nearest")  # faded, so the lines read
    levels = [x for x in range(-80, 81, 10) if x != 0]
    v, u = np.mgrid[0:H, 0:W]
    cs = ax.contour(u, v, lat, levels=levels, colors="#b0306a", linewidths=0.9,
                    linestyles="solid")
    ax.clabel(cs, fmt="%d°", fontsize=fontsize, inline=True, inline_spacing=2)
    if lat.min() < 0 < lat.max():
        ax.contour(u, v, lat, levels=[0.0], colors="k", linewidths=1.6)
    step = max(1, int(round(max(H, W) / arrows)))
    s = slice(step // 2, None, step)
    uu, vv = u[s, s], v[s, s]
    ux = np.asarray(up_x, dtype=np.float64)[s, s]
    uy = np.asarray(up_y, dtype=np.float64)[s, s]
    # image axes with y down, the same as imshow's data axes: arrows point to world up
    ax.quiver(uu, vv, ux, uy, angles="xy", scale_units="xy", scale=1.0 / (0.75 * step),
              color="#1a6fbf", width=0.007, headwidth=3.5, headlength=4, pivot="middle")
    ax.set_xlim(-0.5, W - 0.5)
    ax.set_ylim(H - 0.5, -0.5)


def _ph_panel(fig, ax, ph, vmax, cmap="viridis", fontsize=6.0):
    im = ax.imshow(np.ma.masked_invalid(ph), cmap=cmap, vmin=0, vmax=vmax, interpolation="nearest")
    ax.set_facecolor("#e6e6e6")
    cb = fig.colorbar(im, ax=ax, fraction=0.046, pad=0.03)
    cb.ax.tick_params(labelsize=fontsize)
    cb.ax.set_title("px", fontsize=fontsize, pad=2)


def _draw_row(fig, axes, row, fontsize=6.0, arrows=9):
    from matplotlib.colors import ListedColormap  # lazy: matplotlib, start-up time

    rgb = checkerboard_composite(row.rgba, shadow_alpha=row.labels.get("shadow_alpha"))
    L = row.labels
    m = L["mask"] > 0.5
    ph_f = L["ph_front"].astype(np.float64)
    ph_b = L["ph_back"].astype(np.float64)
    vmax = float(np.nanmax(np.fmax(ph_f, ph_b))) if m.any() else 1.0
    axes[0].imshow(rgb, interpolation="nearest")
    axes[0].set_title(_caption(row), fontsize=fontsize + 0.5, loc="left")
    _fields_panel(axes[1], row.rgba, L["latitude"], L["up_x"], L["up_y"], arrows=arrows, fontsize=fontsize)
    _ph_panel(fig, axes[2], ph_f, vmax, fontsize=fontsize)
    _ph_panel(fig, axes[3], ph_b, vmax, fontsize=fontsize)
    axes[4].imshow(m, cmap=ListedColormap(["#202020", "#f5f5f5"]), vmin=0, vmax=1, interpolation="nearest")
    axes[4].text(0.02, 0.02, f"{100 * m.mean():.1f}% of pixels", transform=axes[4].transAxes,
                 color="#f5f5f5", fontsize=fontsize, va="bottom")
    for ax in axes:
        ax.set_xticks([])
        ax.set_yticks([])


def contact_sheet(records: list[dict], out: str | Path, dpi: int = 110) -> Path:
    """Draw one row of panels per record into the PNG ``out``."""
    if not records:
        raise ValueError("no views to draw")
    plt = _plt()
    n = len(records)
    fig, axes = plt.subplots(n, len(PANELS), figsize=(2.35 * len(PANELS), 2.35 * n + 0.3),
                             squeeze=False, gridspec_kw={"wspace": 0.18, "hspace": 0.42})
    for i, rec in enumerate(records):
        _draw_row(fig, axes[i], record_to_row(rec))
    for j, name in enumerate(PANELS):
        axes[0, j].annotate(name, (0.5, 1.0), xytext=(0, 26), xycoords="axes fraction",
                            textcoords="offset points", ha="center", va="bottom", fontsize=8,
                            fontweight="bold")
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=dpi, bbox_inches="tight")
    plt.close(fig)
    return out


def single_view(record: dict, out: str | Path, dpi: int = 120) -> Path:
    """One view large: RGB, perspective field and mask above; pixel heights and latitude below."""
    plt = _plt()
    row = record_to_row(record)
    fig, axes = plt.subplots(2, 3, figsize=(13, 8.6), gridspec_kw={"wspace": 0.22, "hspace": 0.2})
    a = axes.ravel()
    _draw_row(fig, [a[0], a[1], a[3], a[4], a[2]], row, fontsize=8, arrows=16)
    lat = np.degrees(row.labels["latitude"].astype(np.float64))
    lim = max(1.0, float(np.nanmax(np.abs(lat))))
    im = a[5].imshow(lat, cmap="coolwarm", vmin=-lim, vmax=lim, interpolation="nearest")
    cb = fig.colorbar(im, ax=a[5], fraction=0.046, pad=0.03)
    cb.set_label("latitude (°)", fontsize=8)
    a[5].set_xticks([])
    a[5].set_yticks([])
    for ax, name in zip(a, ("RGB over checkerboard", "latitude contours + up vectors", "mask",
                            "pixel height, front", "pixel height, back", "latitude")):
        ax.set_xlabel(name, fontsize=9)
    a[0].set_title(_caption(row).replace("\n", "    "), fontsize=10, loc="left")
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=dpi, bbox_inches="tight")
    plt.close(fig)
    return out


def _figure_png(fig, dpi) -> bytes:
    plt = _plt()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight")
    plt.close(fig)
    return buf.getvalue()


def _size_in(H: int, W: int, width_in: float = 5.0) -> tuple[float, float]:
    return width_in, max(1.5, width_in * H / max(W, 1))


def fields_picture(rgba, latitude, up_x, up_y, title: str = "", dpi: int = 110) -> bytes:
    """PNG bytes of the perspective-field panel of the contact sheet, alone: latitude contours
    every 10° (horizon bold) and up-vector arrows over the faded image."""
    plt = _plt()
    H, W = np.shape(latitude)
    fig, ax = plt.subplots(figsize=_size_in(H, W))
    _fields_panel(ax, np.asarray(rgba), latitude, up_x, up_y, arrows=16, fontsize=7)
    ax.set_xticks([])
    ax.set_yticks([])
    if title:
        ax.set_title(title, fontsize=8, loc="left")
    return _figure_png(fig, dpi)


def ph_picture(ph, vmax: float | None = None, title: str = "", dpi: int = 110) -> bytes:
    """PNG bytes of one pixel-height map as the contact sheet draws it (viridis, grey where
    there is no value) with its colour bar in pixels; ``vmax`` shares a scale between maps."""
    plt = _plt()
    ph = np.asarray(ph, dtype=np.float64)
    H, W = ph.shape
    if vmax is None:
        vmax = float(np.nanmax(ph)) if np.isfinite(ph).any() else 1.0
    fig, ax = plt.subplots(figsize=_size_in(H, W, 5.6))
    _ph_panel(fig, ax, ph, max(vmax, 1e-6), fontsize=7)
    ax.set_xticks([])
    ax.set_yticks([])
    if title:
        ax.set_title(title, fontsize=8, loc="left")
    return _figure_png(fig, dpi)
