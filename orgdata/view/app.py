"""The Flask application of ``orgdata view``: server-rendered HTML (Jinja2, autoescaped), one
small script and one style sheet of its own, PNGs drawn on request.

What it serves, and nothing else (every other path is a 404):

==============================  ===============================================================
``/``                           the grid: filters with counts, sort, pages, shard errors, failures
``/view/OBJECT_ID:VIEW``        one view (with ``--against``: prediction against truth)
``/thumb/OBJECT_ID:VIEW``       its thumbnail (PNG, cached)
``/img/KIND/OBJECT_ID:VIEW``    one of its pictures (``?bg=`` a background name for ``rgb``)
``/log/K``                      the log of the manifest's K-th failure (text)
``/static/NAME``                ``view.css``, ``view.js`` (read from the package at start)
==============================  ===============================================================

Rows are found by id in the index (:meth:`Source.find`), never by a path: ``../``,
percent-encoded or absolute paths and over-long ids name no row. A row that does not read
answers its pages with an error card (HTTP 200 for the page, 500 for its pictures, the reason
in the body); the other rows are unaffected.
"""
from __future__ import annotations

import collections
import contextlib
import math
import threading
from importlib import resources
from urllib.parse import quote

import numpy as np

from .source import FACETS, RANGES, SORTS, Query, RowError, Source
from ..dataset.format import labels_of, record_to_row, decode_png, rgb_png_of
from ..tools.evaluate import METRICS, org_estimate, score, truth_of
from . import pictures as P
from .pictures import BACKGROUNDS, camera_text, thumbnail

__all__ = ["create_app", "DATASET_PICTURES", "PREDICTION_PICTURES"]

#: picture kinds of a dataset view page, in page order
DATASET_PICTURES = ("rgb", "fields", "ph_front", "ph_back", "depth_front", "depth_back", "shadow")
#: picture kinds of a prediction page
PREDICTION_PICTURES = ("rgb", "pred_fields", "true_fields", "err_latitude", "err_up", "pred_ph_front",
                       "true_ph_front", "err_ph_front", "pred_ph_back", "true_ph_back", "err_ph_back")
STATIC_FILES = {"view.css": "text/css; charset=utf-8", "view.js": "text/javascript; charset=utf-8"}
_SKIP_META = {"rgb_png", "labels_exr", "K", "R", "camera_position", "object_to_world"}


class _LRU:
    """A small thread-safe least-recently-used map."""

    def __init__(self, size: int):
        self.size, self._d, self._lock = size, collections.OrderedDict(), threading.Lock()

    def get(self, key, make):
        with self._lock:
            if key in self._d:
                self._d.move_to_end(key)
                return self._d[key]
        value = make()
        with self._lock:
            self._d[key] = value
            while len(self._d) > self.size:
                self._d.popitem(last=False)
        return value


def _fmt(v) -> str:
    if isinstance(v, float):
        return "–" if not math.isfinite(v) else f"{v:.4g}"
    if isinstance(v, (list, tuple)):
        return ", ".join(_fmt(x) for x in v) if v else "–"
    return "–" if v is None or v == "" else str(v)


class _Pages:
    """The state behind the routes: the source(s) and the caches of decoded rows and PNGs."""

    def __init__(self, source: Source, truth: Source | None = None):
        self.source, self.truth = source, truth
        self.thumbs = _LRU(4096)
        self.pictures = _LRU(512)
        self.labels = _LRU(16)
        self.metrics = _LRU(256)

    # rows --------------------------------------------------------------------------------

    def decoded(self, src: Source, i: int) -> tuple[dict, dict]:
        """(record, labels) of row ``i`` of ``src``; :class:`RowError` when either does not decode."""
        def make():
            rec = src.record(i)
            try:
                labels = labels_of(rec)
            except Exception as e:  # any decoder error: the row's, said on its card
                return RowError(f"{src.ref(i)}: its labels do not decode ({type(e).__name__}: {e})".replace("\n", " "))
            return rec, labels
        try:
            out = self.labels.get((id(src), i), make)
        except RowError as e:
            out = e
        if isinstance(out, RowError):
            raise out
        return out

    def truth_of(self, ref: str) -> int | None:
        return None if self.truth is None else self.truth.find(ref)

    def metrics_of(self, i: int, ti: int) -> dict | Exception:
        def make():
            try:
                prec, _ = self.decoded(self.source, i)
                trec, _ = self.decoded(self.truth, ti)
                gt = record_to_row(trec)
                truth = truth_of(gt)
                s = score(org_estimate(record_to_row(prec), truth), truth)
                return {METRICS[k][0]: s[k] for k in METRICS if k in s}
            except Exception as e:  # a prediction the metrics refuse: said, the page still shows
                return e
        return self.metrics.get((i, ti), make)

    # pictures ----------------------------------------------------------------------------

    def picture(self, kind: str, i: int, bg: str) -> bytes:
        def make():
            if kind in DATASET_PICTURES and self.truth is None:
                rec, L = self.decoded(self.source, i)
                return self._dataset_picture(P, kind, rec, L, bg)
            ti = self.truth_of(self.source.ref(i))
            prec, pl = self.decoded(self.source, i)
            if kind == "rgb":
                return P.rgb_picture(decode_png(rgb_png_of(prec)), pl.get("mask"), bg)
            if ti is None:
                raise RowError(f"{self.source.ref(i)}: no row of that id in the ground truth")
            trec, tl = self.decoded(self.truth, ti)

            rgba = decode_png(rgb_png_of(trec))
            if kind in ("pred_fields", "true_fields"):
                L = pl if kind == "pred_fields" else tl
                lab = dict(L, mask=tl["mask"])
                return P.fields_picture(rgba, lab, "predicted" if kind == "pred_fields" else "true")
            side = kind.rsplit("_", 1)[-1]
            if kind.startswith(("pred_ph", "true_ph")):
                vmax = float(np.nanmax([np.nanmax(np.where(tl["mask"] > 0.5, x[f"ph_{side}"], np.nan))
                                        for x in (pl, tl)] + [1.0]))
                L = pl if kind.startswith("pred") else tl
                m = tl["mask"] > 0.5
                return P.heatmap(np.where(m, L[f"ph_{side}"], np.nan),
                                 f"{'predicted' if kind.startswith('pred') else 'true'} pixel height, {side}",
                                 "px", vmin=0, vmax=vmax)
            err = P.error_maps(pl, tl)
            if kind == "err_latitude":
                return P.heatmap(err["latitude"], "|latitude error|", "°", cmap="magma", vmin=0)
            if kind == "err_up":
                return P.heatmap(err["up"], "up-vector angle error", "°", cmap="magma", vmin=0)
            return P.heatmap(err[f"ph_{side}"], f"|pixel height error|, {side}", "px", cmap="magma", vmin=0)
        return self.pictures.get((kind, i, bg), make)

    @staticmethod
    def _dataset_picture(P, kind, rec, L, bg) -> bytes:
        m = L["mask"] > 0.5
        if kind == "rgb":
            return P.rgb_picture(decode_png(rgb_png_of(rec)), L["mask"], bg, L.get("shadow_alpha"))
        if kind == "fields":
            return P.fields_picture(decode_png(rgb_png_of(rec)), L, f"{rec['object_id']}:{rec['view']}")
        if kind == "shadow":
            if "shadow_alpha" not in L:
                raise RowError("this row has no shadow matte")
            return P.heatmap(L["shadow_alpha"], "shadow matte", "α", cmap="gray_r", vmin=0, vmax=1)
        what, side = kind.split("_")
        both = [np.where(m, L[f"{what}_{s}"], np.nan) for s in ("front", "back")]
        fin = [x[np.isfinite(x)] for x in both]
        hi = max([float(x.max()) for x in fin if len(x)] + [1e-6])
        if what == "depth":  # each side its own scale: a shared one flattens the front
            x = fin[0 if side == "front" else 1]
            lo, hi = (float(x.min()), float(x.max())) if len(x) else (0.0, 1.0)
        else:
            lo = 0.0
        title = {"ph": "pixel height", "depth": "depth"}[what] + f", {side}"
        return P.heatmap(both[0 if side == "front" else 1], title, "px" if what == "ph" else "units",
                         cmap="viridis" if what == "ph" else "plasma", vmin=lo, vmax=hi)


def create_app(source: Source, truth: Source | None = None, hosts: set[str] | None = None):
    """The WSGI application over ``source`` (with ``truth``: a prediction folder against it).
    ``hosts``: the only host names a request's ``Host`` header may name (any port), else 421;
    for a server on loopback, the loopback names, so that a web page that rebinds its own
    domain name to 127.0.0.1 (DNS rebinding) cannot read this one. None: any."""
    from flask import Flask, Response, abort, render_template, request, url_for  # lazy: flask, the view extra

    pkg = resources.files("orgdata.view")
    static = {name: (pkg / "static" / name).read_bytes() for name in STATIC_FILES}
    app = Flask("orgdata.view", static_folder=None, template_folder=str(pkg / "templates"))
    app.url_map.merge_slashes = False  # `//etc/passwd` is a 404, not a redirect to `/etc/passwd`
    app.url_map.strict_slashes = True
    app.jinja_env.filters["fmt"] = _fmt
    # every character of an id escaped, `/` too: a browser would resolve `..` segments of an id
    app.jinja_env.filters["q"] = lambda ref: quote(str(ref), safe="")
    pages = _Pages(source, truth)

    def find(ref: str) -> int:
        i = source.find(ref)
        if i is None:
            abort(404)
        return i

    def grid_url(args, **change):
        a = {k: v for k, v in args.items() if v not in (None, "")}
        a.update({k: v for k, v in change.items()})
        a = {k: v for k, v in a.items() if v not in (None, "")}
        return url_for("grid", **a)

    @app.get("/")
    def grid():
        q = Query.from_args(request.args)
        res = source.query(q)
        cards = []
        for i in res.rows.tolist():
            ref = source.ref(i)
            cards.append({"ref": ref, "object_id": source.ids[i], "view": int(source.views[i]),
                          "numbers": {c: source.numbers[c][i] for c in ("vfov_deg", "pitch_deg", "roll_deg",
                                                                         "mask_fraction")},
                          "warnings": [v for v in source.facets["warning"].values
                                       if source.facets["warning"].has[i, source.facets["warning"].values.index(v)]
                                       and v != "(none)"],
                          "status": source.facets["status"].values[int(np.argmax(source.facets["status"].has[i]))]
                          if "status" in source.facets else None,
                          "reason": source.reasons[i]})
        pages_n = max(1, math.ceil(res.total / q.per_page))
        failures = source.failures
        by_class = collections.Counter(f["class"] for f in failures)
        args = request.args.to_dict()
        return render_template(
            "grid.html", source=source, truth=truth, q=q, res=res, cards=cards, facets=FACETS, ranges=RANGES,
            sorts=SORTS, page=q.page, pages=pages_n, failures=failures, by_class=sorted(by_class.items()),
            prev_url=grid_url(args, page=q.page - 1 or None) if q.page > 0 else None,
            next_url=grid_url(args, page=q.page + 1) if q.page + 1 < pages_n else None,
            title=source.location)

    @app.get("/view/<path:ref>")
    def view(ref):
        i = find(ref)
        bg = request.args.get("bg", "checker")

        if bg not in BACKGROUNDS:
            bg = "checker"
        error, rec, labels = None, None, None
        try:
            rec, labels = pages.decoded(source, i)
        except RowError as e:
            error = str(e)
            with contextlib.suppress(Exception):
                rec = source.record(i, labels=False)
        meta = {k: v for k, v in (rec or {}).items() if k not in _SKIP_META}
        cam = None
        if rec is not None:
            with contextlib.suppress(Exception):
                cam = camera_text(rec)
        ctx = dict(source=source, truth=truth, ref=ref, i=i, rec=rec, meta=meta, error=error, cam=cam, bg=bg,
                   backgrounds=list(BACKGROUNDS), title=ref)
        if truth is None:
            kinds = [k for k in DATASET_PICTURES if k != "shadow" or (labels and "shadow_alpha" in labels)]
            return render_template("view.html", pictures=kinds if error is None else [], **ctx)
        ti = truth.find(ref)
        terror, metrics, trec = None, None, None
        if ti is None:
            terror = f"{ref}: no row of that id in {truth.location}"
        else:
            try:
                trec, _ = pages.decoded(truth, ti)
            except RowError as e:
                terror = str(e)
        if error is None and terror is None:
            metrics = pages.metrics_of(i, ti)
            if isinstance(metrics, Exception):
                terror, metrics = f"metrics: {metrics}", None
        tmeta = {k: v for k, v in (trec or {}).items() if k not in _SKIP_META}
        pics = list(PREDICTION_PICTURES) if error is None and terror is None else (["rgb"] if error is None else [])
        return render_template("compare.html", pictures=pics, metrics=metrics, terror=terror, tmeta=tmeta,
                               tcam=camera_text(trec) if trec else None, **ctx)

    def png(make):
        try:
            data = make()
        except (RowError, ValueError, KeyError) as e:
            return Response(str(e), status=500, mimetype="text/plain")
        return Response(data, mimetype="image/png", headers={"Cache-Control": "private, max-age=3600"})

    @app.get("/thumb/<path:ref>")
    def thumb(ref):
        i = find(ref)

        def make():
            def draw():
                rec = source.image_record(i)
                try:
                    return thumbnail(rec)
                except Exception as e:  # an undecodable image: the row's, said on its card
                    return RowError(f"{ref}: its image does not decode ({type(e).__name__}: {e})")
            out = pages.thumbs.get(i, draw)
            if isinstance(out, RowError):
                raise out
            return out
        return png(make)

    @app.get("/img/<kind>/<path:ref>")
    def img(kind, ref):
        kinds = DATASET_PICTURES if truth is None else PREDICTION_PICTURES
        if kind not in kinds:
            abort(404)
        i = find(ref)

        bg = request.args.get("bg", "checker")
        if bg not in BACKGROUNDS:
            abort(404)
        return png(lambda: pages.picture(kind, i, bg))

    @app.get("/log/<int:k>")
    def log(k):
        text = source.failure_log(k)
        if text is None:
            abort(404)
        return Response(text, mimetype="text/plain")

    @app.get("/static/<name>")
    def static_file(name):
        if name not in static:
            abort(404)
        return Response(static[name], mimetype=STATIC_FILES[name])

    @app.before_request
    def known_host():
        if hosts is None:
            return None
        name = request.host.rsplit("]", 1)[0].lstrip("[") if request.host.startswith("[") \
            else request.host.rsplit(":", 1)[0]
        if name.lower() not in hosts:
            return Response(f"{request.host}: not this server's name (it answers to "
                            f"{', '.join(sorted(hosts))})", status=421, mimetype="text/plain")
        return None

    @app.after_request
    def headers(resp):
        resp.headers.setdefault("X-Content-Type-Options", "nosniff")
        resp.headers.setdefault("Content-Security-Policy",
                                "default-src 'self'; img-src 'self'; style-src 'self'; script-src 'self'")
        resp.headers.setdefault("Referrer-Policy", "no-referrer")
        return resp

    return app
