"""``orgdata stats``: counts and distributions of a dataset, from its small columns only.

Payload columns (``rgb_png``, ``labels_exr``) are never decoded: the per-row ``mask_fraction``
and ``ph_max_px`` columns carry coverage and pixel-height range. Bytes per view come from the
files and from Parquet's per-column chunk sizes.
"""
from __future__ import annotations

from collections import Counter
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from ..dataset.reader import require_dataset
from ..dataset.format import warning_counts
from ..fileio import atomic_write_json

__all__ = ["dataset_stats", "stats_table", "write_histograms", "write_stats_json", "DISTRIBUTIONS"]

#: column → (label, unit) of each distribution reported.
DISTRIBUTIONS = {
    "vfov_deg": ("vertical field of view", "°"),
    "pitch_deg": ("pitch", "°"),
    "roll_deg": ("roll", "°"),
    "mask_fraction": ("coverage (mask fraction)", ""),
    "ph_max_px": ("largest pixel height", "px"),
}


def _summary(a: np.ndarray) -> dict:
    a = a[np.isfinite(a)]
    if not len(a):
        return {"n": 0}
    q = np.percentile(a, [0, 5, 50, 95, 100])
    return {"n": int(len(a)), "mean": float(a.mean()), "std": float(a.std()), "min": float(q[0]),
            "p5": float(q[1]), "median": float(q[2]), "p95": float(q[3]), "max": float(q[4])}


def _failure_kind(reason: str) -> str:
    """Group failure reasons: the text before the first ':' (details such as paths differ)."""
    head = reason.split(":", 1)[0].strip()
    return head if len(head) >= 4 else reason.strip()


def dataset_stats(root: str | Path) -> dict:
    """Counts, distributions and sizes of dataset ``root`` as a JSON-ready dict."""
    ds = require_dataset(root)
    cols = ["object_id", "view", "width", "height", "license", "warnings", *DISTRIBUTIONS]
    values: dict[str, list] = {c: [] for c in cols}
    col_bytes: Counter = Counter()
    file_bytes = 0
    for p in ds.shard_paths:
        pf = pq.ParquetFile(p)
        file_bytes += p.stat().st_size
        md = pf.metadata
        for g in range(md.num_row_groups):
            rg = md.row_group(g)
            for c in range(rg.num_columns):
                cc = rg.column(c)
                col_bytes[cc.path_in_schema.split(".")[0]] += cc.total_compressed_size
        have = [c for c in cols if c in pf.schema_arrow.names]
        t = pf.read(columns=have)
        for c in have:
            values[c] += t.column(c).to_pylist()
        for c in ("license", "warnings"):  # shards written before rows carried them
            if c not in have:
                values[c] += [None] * t.num_rows
    n = len(values["object_id"])
    man = ds.manifest
    failures = man.failures if man else []
    out = {
        "dataset": str(ds.root),
        "objects_planned": man.objects_planned if man else None,
        "objects_done": man.objects_done_count if man else len(set(values["object_id"])),
        "objects_with_rows": len(set(values["object_id"])),
        "views": n,
        "views_per_object": man.views if man else None,
        "image_sizes": dict(Counter(f"{w}x{h}" for w, h in zip(values["width"], values["height"]))),
        "failures": len(failures),
        "failures_by_class": dict(Counter(f.cls for f in failures).most_common()),
        "failures_by_reason": dict(Counter(_failure_kind(f.reason) for f in failures).most_common()),
        "distributions": {c: _summary(np.asarray(values[c], dtype=np.float64))
                          for c in DISTRIBUTIONS if values[c]},
        "bytes": {"total": file_bytes, "per_view": file_bytes / n if n else None,
                  "per_view_by_column": {k: v / n for k, v in col_bytes.most_common()} if n else {}},
        "licenses": _by_license(values["object_id"], values["license"]),
        **_warnings(values["object_id"], values["warnings"]),
        "renderer": man.renderer if man else None, "spec": man.spec.get("name") if man else None,
        "complete": man.complete if man else None,
    }
    out["_values"] = {c: values[c] for c in DISTRIBUTIONS}
    return out


def _warnings(oids: list, warnings: list) -> dict:
    """Views and objects that imported with warnings, and ``{kind: views}``."""
    warned = [(o, ws) for o, ws in zip(oids, warnings) if ws]
    return {"views_with_warnings": len(warned), "objects_with_warnings": len({o for o, _ in warned}),
            "warnings_by_kind": warning_counts(ws for _, ws in warned)}


def _by_license(oids: list, lics: list) -> dict:
    """licence id → {objects, views}, most views first (rows without the column: ``unknown``)."""
    objs: dict[str, set] = {}
    views: Counter = Counter()
    for o, lic in zip(oids, lics):
        lic = lic or "unknown"
        objs.setdefault(lic, set()).add(o)
        views[lic] += 1
    return {k: {"objects": len(objs[k]), "views": v} for k, v in views.most_common()}


def stats_table(s: dict) -> str:
    lines = [f"orgdata stats {s['dataset']}  (spec {s.get('spec')}, renderer {s.get('renderer')}, "
             f"{'complete' if s.get('complete') else 'incomplete'})",
             f"  objects planned      {s.get('objects_planned')}",
             f"  objects done         {s['objects_done']}",
             f"  views                {s['views']}  ({s.get('views_per_object')} per object; sizes "
             f"{', '.join(f'{k} ×{v}' for k, v in s['image_sizes'].items()) or '-'})",
             f"  failures             {s['failures']}"
             + (" (" + ", ".join(f"{k} {v}" for k, v in s.get("failures_by_class", {}).items()) + ")"
                if s["failures"] else "")]
    for reason, k in s["failures_by_reason"].items():
        lines.append(f"    {k:>5} × {reason}")
    lines.append(f"  views with warnings  {s.get('views_with_warnings', 0)}"
                 + (f" ({s['objects_with_warnings']} objects)" if s.get("views_with_warnings") else ""))
    for kind, k in s.get("warnings_by_kind", {}).items():
        lines.append(f"    {k:>5} × {kind}")
    if s.get("licenses"):
        lines.append(f"  {'licence':<20} {'objects':>8} {'views':>8}")
        for lic, d in s["licenses"].items():
            lines.append(f"    {lic:<18} {d['objects']:>8} {d['views']:>8}")
    b = s["bytes"]
    if b["per_view"]:
        lines.append(f"  bytes per view       {b['per_view'] / 1024:.1f} KiB  (total {b['total'] / 2**20:.1f} MiB)")
        for c, v in list(b["per_view_by_column"].items())[:4]:
            lines.append(f"    {c:<18} {v / 1024:8.1f} KiB")
    lines.append("")
    lines.append(f"  {'distribution':<28} {'mean':>8} {'std':>7} {'min':>8} {'p5':>8} {'median':>8} "
                 f"{'p95':>8} {'max':>8}")
    for c, d in s["distributions"].items():
        name, unit = DISTRIBUTIONS[c]
        label = f"{name} ({unit})" if unit else name
        if d.get("n"):
            lines.append(f"  {label:<28} {d['mean']:8.3f} {d['std']:7.3f} {d['min']:8.3f} {d['p5']:8.3f} "
                         f"{d['median']:8.3f} {d['p95']:8.3f} {d['max']:8.3f}")
    return "\n".join(lines)


def write_stats_json(s: dict, out_dir: str | Path) -> Path:
    """``stats.json`` (everything but the raw values) in ``out_dir``, written atomically."""
    p = Path(out_dir) / "stats.json"
    atomic_write_json(p, {k: v for k, v in s.items() if k != "_values"})
    return p


def histogram_figure(c: str, a: np.ndarray, bins: int = 30):
    """The histogram of distribution ``c`` (finite values ``a``): counts on an integer y axis."""
    import matplotlib  # lazy: matplotlib, start-up time

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt  # lazy: matplotlib, start-up time
    from matplotlib.ticker import MaxNLocator

    name, unit = DISTRIBUTIONS[c]
    fig, ax = plt.subplots(figsize=(4.2, 2.8))
    ax.hist(a, bins=bins, color="#4c72b0", edgecolor="white", linewidth=0.5)
    ax.axvline(np.median(a), color="#c44e52", linewidth=1.2, label=f"median {np.median(a):.3g}")
    ax.yaxis.set_major_locator(MaxNLocator(integer=True))  # views are counted: no 0.5 ticks
    ax.set_xlabel(f"{name} ({unit})" if unit else name)
    ax.set_ylabel("views")
    ax.set_title(f"{c}  (n = {len(a)})", fontsize=9)
    ax.legend(fontsize=7, frameon=False)
    fig.tight_layout()
    return fig


def write_histograms(s: dict, out_dir: str | Path, bins: int = 30) -> list[Path]:
    """One histogram PNG per distribution plus ``stats.json``; returns the written paths."""
    import matplotlib  # lazy: matplotlib, start-up time

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt  # lazy: matplotlib, start-up time

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for c, vals in s["_values"].items():
        a = np.asarray(vals, dtype=np.float64)
        a = a[np.isfinite(a)]
        if not len(a):
            continue
        fig = histogram_figure(c, a, bins)
        p = out_dir / f"hist_{c}.png"
        fig.savefig(p, dpi=100)
        plt.close(fig)
        paths.append(p)
    paths.append(write_stats_json(s, out_dir))
    return paths
