"""``orgdata qc``: the quality filter as data. Rules over the per-view measure columns (never a
payload decoded, never a shard rewritten) give an index: one row per view with ``keep``, the rules
it failed and its ``split`` (8:1:1 by object, :func:`orgdata.dataset.splits.object_splits`). The index
format is :mod:`orgdata.dataset.splits`'; ``orgdata train --index`` reads it.

Rules are TOML (``orgdata/tools/qc_rules.toml`` holds the documented defaults; a user file
overrides them by name)::

    [rules.too_small]
    column = "mask_fraction"   # any row column
    below = 0.02               # or: above = X, or: equals = true/false/X
    scope = "view"             # or "object": any failing view fails every view of the object
    enabled = true

    [rules.texture_failed]
    column = "warnings"        # a list column: the row's import warnings
    any_of = ["texture-missing", "texture-undecodable"]   # fails a row with a warning of these kinds

    [rules.too_dark]
    column = "light_level"     # a measure older rows lack ...
    below = 0.1
    fallback = { column = "dark_fraction", above = 0.5 }   # ... judged by this one where it is null/NaN

A NaN measure never fails a rule (``alpha_iou`` is NaN for objects a few pixels large), nor does
a missing list (rows of datasets written before the column). A rule with a ``fallback`` judges
the views whose column is null, NaN or absent from their shard by the fallback's condition
instead, and the report and the index (``fallback_rules``) say which views it judged so.
"""
from __future__ import annotations

import io
import math
import tomllib
from collections import Counter, defaultdict
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from tqdm import tqdm

from ..dataset.format import warning_kind
from ..dataset.licenses import license_matches
from ..dataset.reader import Dataset
from ..dataset.splits import DEFAULT_FRACTIONS, SPLITS, object_splits
from ..fileio import atomic_write_bytes

__all__ = ["Rule", "QCConfig", "load_rules", "default_rules_text", "run_qc", "QCReport", "QCError"]

_OPS = ("below", "above", "equals", "any_of")
_RULE_KEYS = {"column", "below", "above", "equals", "any_of", "scope", "enabled", "description", "fallback"}
_FALLBACK_KEYS = {"column", "below", "above", "equals", "any_of"}
#: Columns every index carries besides the rule columns (cheap, useful for selecting).
_CARRY = ("mask_fraction", "license")


class QCError(ValueError):
    """Rules or dataset unusable; the message names the file and the reason."""


@dataclass(frozen=True)
class Rule:
    name: str
    column: str
    op: str  # "below" | "above" | "equals" | "any_of"
    value: float | bool | str | tuple
    scope: str = "view"
    enabled: bool = True
    description: str = ""
    #: judges the views whose ``column`` is null / NaN / absent (rows written before it)
    fallback: Rule | None = None

    def text(self) -> str:
        sym = {"below": "<", "above": ">", "equals": "==", "not in": "not in", "any_of": "has a"}[self.op]
        v = str(self.value).lower() if isinstance(self.value, bool) else self.value
        if self.op == "any_of":
            v = " / ".join(self.value)
        fb = f", else {self.fallback.text()}" if self.fallback is not None else ""
        return f"{self.column} {sym} {v}{fb}" + (" (per object)" if self.scope == "object" else "")

    def unmeasured(self, values: np.ndarray) -> np.ndarray:
        """Boolean array: which values are null or NaN (the fallback judges those)."""
        return np.array([v is None or (isinstance(v, float) and math.isnan(v)) for v in values], dtype=bool)

    def fails(self, values: np.ndarray) -> np.ndarray:
        """Boolean array: which values fail (NaN / null never fails)."""
        if self.op == "equals":
            return np.array([v is not None and v == self.value for v in values], dtype=bool)
        if self.op == "any_of":  # a list of warnings: any of the rule's kinds

            kinds = set(self.value)
            return np.array([bool(v) and any(warning_kind(str(w)) in kinds for w in v) for v in values],
                            dtype=bool)
        a = np.array([np.nan if v is None else float(v) for v in values], dtype=np.float64)
        with np.errstate(invalid="ignore"):
            return (a < float(self.value)) if self.op == "below" else (a > float(self.value))


@dataclass
class QCConfig:
    rules: list[Rule]
    seed: int = 0
    fractions: tuple[float, float, float] = DEFAULT_FRACTIONS
    source: str = "<defaults>"


def default_rules_text() -> str:
    return (resources.files("orgdata") / "tools" / "qc_rules.toml").read_text(encoding="utf-8")


def _parse(text: str, where: str) -> dict:
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise QCError(f"{where}: not valid TOML: {e}") from None
    unknown = set(data) - {"rules", "split"}
    if unknown:
        raise QCError(f"{where}: unknown table(s) {sorted(unknown)} (known: rules, split)")
    return data


def _rule(name: str, d: dict, where: str) -> Rule:
    if not isinstance(d, dict):
        raise QCError(f"{where}: [rules.{name}] must be a table")
    bad = set(d) - _RULE_KEYS
    if bad:
        raise QCError(f"{where}: [rules.{name}] unknown key(s) {sorted(bad)} (known: {', '.join(sorted(_RULE_KEYS))})")
    ops = [o for o in _OPS if o in d]
    if len(ops) != 1:
        raise QCError(f"{where}: [rules.{name}] needs exactly one of below / above / equals / any_of, "
                      f"got {ops or 'none'}")
    op = ops[0]
    v = d[op]
    if op == "any_of":
        if not isinstance(v, list) or not v or not all(isinstance(x, str) and x for x in v):
            raise QCError(f"{where}: [rules.{name}] any_of must be a non-empty list of warning kinds, got {v!r}")
        v = tuple(v)
    elif op != "equals" and (isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v)):
        raise QCError(f"{where}: [rules.{name}] {op} must be a finite number, got {v!r}")
    if not isinstance(d.get("column"), str) or not d["column"]:
        raise QCError(f"{where}: [rules.{name}] needs column = \"NAME\" (a row column such as mask_fraction)")
    fallback = None
    if "fallback" in d:
        fb = d["fallback"]
        if not isinstance(fb, dict):
            raise QCError(f"{where}: [rules.{name}] fallback must be a table such as "
                          "{ column = \"dark_fraction\", above = 0.5 }")
        bad = set(fb) - _FALLBACK_KEYS
        if bad:
            raise QCError(f"{where}: [rules.{name}] fallback: unknown key(s) {sorted(bad)} "
                          f"(known: {', '.join(sorted(_FALLBACK_KEYS))})")
        fallback = _rule(f"{name}.fallback", fb, where)
    scope = d.get("scope", "view")
    if scope not in ("view", "object"):
        raise QCError(f"{where}: [rules.{name}] scope must be \"view\" or \"object\", got {scope!r}")
    enabled = d.get("enabled", True)
    if not isinstance(enabled, bool):
        raise QCError(f"{where}: [rules.{name}] enabled must be true or false")
    return Rule(name, d["column"], op, v, scope, enabled, str(d.get("description", "")), fallback)


def load_rules(path: str | Path | None = None, use_defaults: bool = True) -> QCConfig:
    """The default rules, overridden by name (and extended) by the rules file ``path``."""
    merged: dict[str, dict] = {}
    split: dict = {}
    sources = []
    if use_defaults:
        d = _parse(default_rules_text(), "<default qc rules>")
        merged.update(d.get("rules", {}))
        split.update(d.get("split", {}))
        sources.append("defaults")
    if path is not None:
        p = Path(path)
        try:
            text = p.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as e:
            raise QCError(f"{p}: cannot read the rules file ({e})") from None
        d = _parse(text, str(p))
        for name, r in d.get("rules", {}).items():
            if not isinstance(r, dict):
                raise QCError(f"{p}: [rules.{name}] must be a table")
            base = dict(merged.get(name, {}))
            if any(o in r for o in _OPS):  # a new condition replaces the default one
                for o in _OPS:
                    base.pop(o, None)
            if "column" in r and r["column"] != base.get("column") and "fallback" not in r:
                base.pop("fallback", None)  # the default's fallback was for the default's column
            merged[name] = {**base, **r}
        split.update(d.get("split", {}))
        sources.append(str(p))
    where = " + ".join(sources) or "<none>"
    rules = [_rule(n, r, where) for n, r in merged.items()]
    bad = set(split) - {"seed", "fractions"}
    if bad:
        raise QCError(f"{where}: [split] unknown key(s) {sorted(bad)} (known: seed, fractions)")
    seed = split.get("seed", 0)
    fr = tuple(split.get("fractions", DEFAULT_FRACTIONS))
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise QCError(f"{where}: [split] seed must be an integer")
    if len(fr) != 3 or any(isinstance(f, bool) or not isinstance(f, (int, float)) or f < 0 for f in fr) \
            or abs(sum(fr) - 1.0) > 1e-9:
        raise QCError(f"{where}: [split] fractions must be three non-negative numbers summing to 1, got {list(fr)}")
    return QCConfig(rules, int(seed), tuple(float(f) for f in fr), where)


@dataclass
class QCReport:
    out: str
    views: int = 0
    objects: int = 0
    kept: int = 0
    by_rule: dict = field(default_factory=dict)  # rule → (views failed, objects affected)
    by_fallback: dict = field(default_factory=dict)  # rule → (views judged by its fallback, of them failed)
    by_split: dict = field(default_factory=dict)  # split → {"objects", "views", "kept"}
    rules: list = field(default_factory=list)

    def table(self) -> str:
        lines = [f"orgdata qc → {self.out}: {self.kept} of {self.views} views kept "
                 f"({100 * self.kept / self.views if self.views else 0:.1f} %), {self.objects} objects"]
        w = max([len(r.name) for r in self.rules] + [4])
        lines.append(f"  {'rule':<{w}}  {'views failed':>12}  {'objects':>7}  condition")
        for r in self.rules:
            if not r.enabled:
                lines.append(f"  {r.name:<{w}}  {'(off)':>12}  {'':>7}  {r.text()}")
                continue
            v, o = self.by_rule.get(r.name, (0, 0))
            lines.append(f"  {r.name:<{w}}  {v:>12}  {o:>7}  {r.text()}")
            nf, ff = self.by_fallback.get(r.name, (0, 0))
            if nf:
                lines.append(f"  {'':<{w}}  {'':>12}  {'':>7}  ({nf} views without {r.column} judged by "
                             f"{r.fallback.text()}: {ff} failed)")
        lines.append(f"  {'split':<{w}}  {'objects':>12}  {'views':>7}  kept views")
        for s in SPLITS:
            d = self.by_split.get(s, {})
            lines.append(f"  {s:<{w}}  {d.get('objects', 0):>12}  {d.get('views', 0):>7}  {d.get('kept', 0)}")
        return "\n".join(lines)


def run_qc(dataset: str | Path, out: str | Path, config: QCConfig | None = None,
           licenses: list[str] | None = None, progress: bool = False) -> QCReport:
    """Apply ``config``'s rules to every view of ``dataset`` and write the index ``out``
    (atomically). ``licenses``: also fail (rule ``license``) views whose licence is not one of
    these (ids or patterns, :func:`orgdata.dataset.licenses.license_matches`). ``progress``: a
    bar with ETA over the rows read (on a terminal's stderr only)."""
    config = config or load_rules()
    ds = Dataset(dataset)
    out = Path(out)
    if out.resolve().parent == (ds.root / "shards").resolve():
        raise QCError(f"{out}: the index must not go under the dataset's shards/ (shards are never rewritten)")
    if not ds.shard_paths:
        raise QCError(f"{ds.root}: no shards to check (render first)")
    rules = [r for r in config.rules if r.enabled]
    columns = {r.column for r in rules} | {r.fallback.column for r in rules if r.fallback is not None}
    #: columns a shard may lack: carried ones, and those of rules whose fallback judges such rows
    optional = set(_CARRY) | {r.column for r in rules if r.fallback is not None}
    need = ["object_id", "view"] + sorted(columns | set(_CARRY) | ({"license"} if licenses else set()))
    cols: dict[str, list] = defaultdict(list)
    total = sum(pq.ParquetFile(p).metadata.num_rows for p in ds.shard_paths)
    bar = tqdm(total=total, unit="row", desc="qc", disable=None if progress else True, leave=False)
    for p in ds.shard_paths:
        pf = pq.ParquetFile(p)
        have = set(pf.schema_arrow.names)
        missing = [c for c in need if c not in have and c not in optional]
        if missing:
            raise QCError(f"{p}: no column(s) {missing} (rendered by an orgdata without them?): switch the "
                          "rules that use them off in a rules file (enabled = false) or re-render")
        t = pf.read(columns=[c for c in need if c in have])
        n = t.num_rows
        for c in need:
            cols[c] += t.column(c).to_pylist() if c in have else [None] * n
        bar.update(n)
    bar.close()
    oid = cols["object_id"]
    n = len(oid)
    fails = {}
    fell_back: dict[str, np.ndarray] = {}  # rule → the views its fallback judged
    fb_counts: dict[str, tuple[int, int]] = {}  # rule → (views judged by the fallback, of them failed)
    for r in rules:
        vals = np.array(cols[r.column], dtype=object)
        f = r.fails(vals)
        if r.fallback is not None:
            fb = r.unmeasured(vals)
            if fb.any():
                f = np.where(fb, r.fallback.fails(np.array(cols[r.fallback.column], dtype=object)), f)
            fell_back[r.name] = fb
            fb_counts[r.name] = (int(fb.sum()), int((fb & f).sum()))
        if r.scope == "object":
            bad = {o for o, x in zip(oid, f) if x}
            f = np.array([o in bad for o in oid], dtype=bool)
        fails[r.name] = f
    if licenses:
        fails["license"] = np.array([not license_matches(lic or "unknown", licenses) for lic in cols["license"]])
    names = list(fails)
    failed_rules = [[nm for nm in names if fails[nm][i]] for i in range(n)]
    keep = [not fr for fr in failed_rules]
    of = object_splits(oid, config.seed, config.fractions)  # the split training and eval use
    split = [of[o] for o in oid]
    fallback_rules = [[nm for nm, fb in fell_back.items() if fb[i]] for i in range(n)]
    arrays = {"object_id": pa.array(oid, pa.string()), "view": pa.array(cols["view"], pa.int32()),
              "keep": pa.array(keep, pa.bool_()), "failed_rules": pa.array(failed_rules, pa.list_(pa.string())),
              "split": pa.array(split, pa.string()),
              "fallback_rules": pa.array(fallback_rules, pa.list_(pa.string()))}
    for c in need[2:]:
        if c not in arrays:
            arrays[c] = pa.array(cols[c])
    table = pa.table(arrays).sort_by([("object_id", "ascending"), ("view", "ascending")])
    table = table.replace_schema_metadata({"orgdata_qc_rules": "; ".join(f"{r.name}: {r.text()}" for r in rules),
                                           "orgdata_split": f"seed={config.seed} fractions={list(config.fractions)}",
                                           "dataset": str(ds.root.resolve())})
    buf = io.BytesIO()
    pq.write_table(table, buf, compression="zstd")
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(out, buf.getvalue())
    rep = QCReport(str(out), views=n, objects=len(set(oid)), kept=int(sum(keep)),
                   rules=list(config.rules) + ([Rule("license", "license", "not in", ",".join(licenses))]
                                               if licenses else []))
    for nm, f in fails.items():
        rep.by_rule[nm] = (int(f.sum()), len({o for o, x in zip(oid, f) if x}))
    rep.by_fallback = fb_counts
    objs = defaultdict(set)
    views, kept = Counter(), Counter()
    for o, s, k in zip(oid, split, keep):
        objs[s].add(o)
        views[s] += 1
        kept[s] += int(k)
    rep.by_split = {s: {"objects": len(objs[s]), "views": views[s], "kept": kept[s]} for s in SPLITS}
    return rep
