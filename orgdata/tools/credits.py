"""``orgdata credits``: the attribution list that CC-BY (and MIT/BSD/Apache notices) require,
grouped by licence, from the metadata every row carries (or from a newer object table).

Every field comes from files off the internet, so every field is escaped for where it goes
(:func:`credits_markdown`, :func:`credits_csv`, :func:`credits_json`): in Markdown, HTML
specials become entities (``<script>`` is shown, never run) and Markdown punctuation is
backslash-escaped; object ids that are not plain go out as escaped text instead of a code span
(a backtick cannot end it early); a source URL is a link only when it is ``http(s)://`` (a
``javascript:`` or ``data:`` "URL" is shown as text, marked). Licences orgdata does not
recognise (``unknown``, "All rights reserved", a bare "GPL", :func:`orgdata.dataset.licenses.
is_recognised`) are listed last under "Licence unknown — check before use", never as
"Attribution not required". CSV cells that a spreadsheet would run as a formula (``= + - @``)
are prefixed with ``'``; JSON escapes ``< > &`` as ``\u003c`` … so it can be embedded in HTML.
"""
from __future__ import annotations

import csv
import html
import io
import json
import re
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from urllib.parse import quote

import pyarrow.parquet as pq

from ..dataset.licenses import UNKNOWN, is_recognised, license_name, license_url, needs_attribution, normalize_license
from ..dataset.reader import Dataset
from ..dataset.splits import ViewIndex
from ..pipeline.objects import read_object_table

__all__ = ["collect_credits", "credits_markdown", "credits_csv", "credits_json", "Credits", "FORMATS",
           "UNKNOWN_HEADING"]

FORMATS = ("md", "csv", "json")
UNKNOWN_HEADING = "Licence unknown — check before use"


@dataclass
class Credits:
    dataset: str
    #: licence id → [(object_id, attribution, source_url)], sorted by object id
    by_license: dict = field(default_factory=dict)
    missing_attribution: list = field(default_factory=list)  # object ids under a licence that needs one

    @property
    def objects(self) -> int:
        return sum(len(v) for v in self.by_license.values())

    @property
    def unrecognised(self) -> list[str]:
        """Licence ids orgdata does not know the terms of (their objects must be checked)."""
        return [lic for lic in self.by_license if not is_recognised(lic)]

    def entries(self) -> list[dict]:
        """One dict per object: licence id, name, deed URL, whether recognised and whether it
        needs attribution, object id, attribution, source URL (raw values, for csv/json)."""
        return [{"license": lic, "license_name": license_name(lic) if is_recognised(lic) else "",
                 "license_url": license_url(lic), "recognised": is_recognised(lic),
                 "attribution_required": needs_attribution(lic) if is_recognised(lic) else None,
                 "object_id": o, "attribution": att, "source_url": url}
                for lic, items in self.by_license.items() for o, att, url in items]


def collect_credits(dataset: str | Path, index: str | Path | None = None,
                    objects_table: str | Path | None = None) -> Credits:
    """One entry per object with rows in ``dataset``. ``index``: only objects with a kept view
    in this ``orgdata qc`` index. ``objects_table``: take licence/attribution/URL from this
    object table instead of the rows (a corrected table after rendering)."""
    ds = Dataset(dataset)
    meta: dict[str, tuple[str, str, str]] = {}
    for p in ds.shard_paths:
        pf = pq.ParquetFile(p)
        have = set(pf.schema_arrow.names)
        cols = [c for c in ("object_id", "license", "attribution", "source_url") if c in have]
        t = pf.read(columns=cols).to_pylist()
        for r in t:
            meta.setdefault(r["object_id"], (normalize_license(r.get("license")), str(r.get("attribution") or ""),
                                             str(r.get("source_url") or "")))
    if index is not None:
        kept = ViewIndex(index).kept_objects()
        meta = {o: m for o, m in meta.items() if o in kept}
    if objects_table is not None:
        fresh = {a.object_id: (normalize_license(a.meta.license), str(a.meta.attribution or ""),
                               str(a.meta.source_url or ""))
                 for a in read_object_table(objects_table).assets}
        meta = {o: fresh.get(o, m) for o, m in meta.items()}
    out = Credits(str(ds.root))
    groups = defaultdict(list)
    for o in sorted(meta):
        lic, att, url = meta[o]
        groups[lic].append((o, att, url))
        if is_recognised(lic) and needs_attribution(lic) and not att:
            out.missing_attribution.append(o)
    # licences that require attribution first, then the other known ones, the unknown last; by size
    out.by_license = dict(sorted(groups.items(), key=lambda kv: (not is_recognised(kv[0]),
                                                                 not needs_attribution(kv[0]), -len(kv[1]), kv[0])))
    return out


_MD_SPECIAL = set("\\`*_[]|~#")
_PLAIN_ID = re.compile(r"[A-Za-z0-9._/@:+=,~ -]*")


def _md(s) -> str:
    """``s`` as inert Markdown text: one line, control characters dropped, HTML specials as
    entities, Markdown punctuation backslash-escaped (and a leading list/heading/quote marker)."""
    s = "".join(" " if c in "\r\n\t" else c for c in str(s)
                if (c >= " " and not "\x7f" <= c <= "\x9f") or c in "\r\n\t")
    s = html.escape(s, quote=False)
    out = "".join("\\" + c if c in _MD_SPECIAL else c for c in s)
    if out[:1] in ("+", "-", "=", "!") or re.match(r"\d+[.)]", out):
        out = "\\" + out if not out[:1].isdigit() else re.sub(r"^(\d+)([.)])", r"\1\\\2", out)
    return out


def _md_id(oid: str) -> str:
    """An object id: a code span when plain, else inert text (a backtick would end a span)."""
    return f"`{oid}`" if _PLAIN_ID.fullmatch(oid) and oid.strip() else _md(oid)


def _md_url(url: str) -> str:
    """A web link for ``http(s)://`` URLs (percent-encoded so it stays one autolink), else the
    text, marked as not a link."""
    u = url.strip()
    if re.match(r"(?i)https?://[^\s]+$", u):
        return "<" + quote(u, safe=":/?#[]@!$&'()*+,;=%~") + ">"
    return _md(u) + " *(not a web link)*"


def credits_markdown(c: Credits, title: str = "Credits") -> str:
    lines = [f"# {_md(title)}", "",
             f"3D objects rendered in this dataset ({c.objects} objects), grouped by licence. "
             "Objects under licences that require attribution are credited below as their "
             "object tables gave it; reuse the images under each object's licence terms.", ""]
    unknown = c.unrecognised
    for lic, items in c.by_license.items():
        if lic in unknown:
            continue
        url = license_url(lic)
        head = f"## {_md(license_name(lic))}" + (f" — [{_md(lic)}]({url})" if url else f" — {_md_id(lic)}")
        lines += [head, ""]
        note = "Attribution required." if needs_attribution(lic) else "Attribution not required; listed for provenance."
        if lic.startswith("cc-") and "-nc" in lic:
            note += " Non-commercial use only."
        if lic.startswith("cc-") and "-nd" in lic:
            note += " No derivatives."
        lines += [f"{note} {len(items)} object(s).", ""]
        lines += [_md_item(*it) for it in items] + [""]
    if unknown:
        n = sum(len(c.by_license[lic]) for lic in unknown)
        lines += [f"## {UNKNOWN_HEADING}", "",
                  f"{n} object(s) under no licence orgdata recognises (or none recorded): their terms may "
                  "forbid any use; check each before using its images.", ""]
        for lic in unknown:
            lines += [f"### {'No licence recorded' if lic == UNKNOWN else 'Recorded as ' + _md_id(lic)}", ""]
            lines += [_md_item(*it) for it in c.by_license[lic]] + [""]
    return "\n".join(lines)


def _md_item(oid: str, att: str, src: str) -> str:
    who = _md(att) if att else "*(no attribution recorded)*"
    where = f" — {_md_url(src)}" if src else ""
    return f"- {who}{where} ({_md_id(oid)})"


_FORMULA = ("=", "+", "-", "@", "\t", "\r")


def credits_csv(c: Credits) -> str:
    """One CSV row per object (:meth:`Credits.entries`); cells a spreadsheet would evaluate as
    a formula are prefixed with ``'``."""
    buf = io.StringIO()
    cols = ["license", "license_name", "license_url", "recognised", "attribution_required", "object_id",
            "attribution", "source_url"]
    w = csv.DictWriter(buf, fieldnames=cols, lineterminator="\n")
    w.writeheader()
    for e in c.entries():
        w.writerow({k: ("'" + v if isinstance(v, str) and v.startswith(_FORMULA) else v) for k, v in e.items()})
    return buf.getvalue()


def credits_json(c: Credits, title: str = "Credits") -> str:
    """The entries as JSON (``<``, ``>``, ``&`` as ``\\u`` escapes: safe to embed in HTML)."""
    doc = {"title": title, "dataset": c.dataset, "objects": c.objects, "unrecognised_licenses": c.unrecognised,
           "missing_attribution": c.missing_attribution, "entries": c.entries()}
    text = json.dumps(doc, indent=1, ensure_ascii=False)
    return text.replace("<", "\\u003c").replace(">", "\\u003e").replace("&", "\\u0026") + "\n"
