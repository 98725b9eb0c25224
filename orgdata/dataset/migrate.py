"""``orgdata migrate``: convert a dataset of an older row format into the current one, in a new place.

Every row is rebuilt through the same record builder as a render (:func:`~orgdata.dataset.format.
record_to_row` → :func:`~orgdata.dataset.format.row_to_record`), so whatever the current format
changes (format 5: the label EXR keeps only what cannot be derived) flows into the copy; a row
already in the current layout keeps its label bytes. Shards keep their names and row groups;
``plan.json`` is copied (so ``render`` resumes into the copy, and ``validate``/``qc`` see the same
plan), staged objects of an unfinished run are converted too, failures' logs are copied, and the
manifest is rewritten last with the new shard sizes and checksums. The source is only read.
"""
from __future__ import annotations

import dataclasses
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
from tqdm import tqdm

from ..errors import ParameterError
from . import format as fmt
from ..fileio import atomic_path, atomic_write_bytes, sha256_file
from .records import LEFT_OUT_FILE, Manifest, Plan
from .store import DatasetStore, write_shard

__all__ = ["MigrateReport", "MigrateRefused", "migrate_dataset", "migrate_record"]


class MigrateRefused(ParameterError):
    """The source or the destination does not allow a migration (nothing was written)."""


@dataclass
class MigrateReport:
    src: str
    dst: str
    shards: int = 0
    rows: int = 0
    rows_converted: int = 0  # rows whose labels were re-encoded (the rest were current already)
    staged_objects: int = 0
    bytes_before: int = 0
    bytes_after: int = 0
    versions: dict = field(default_factory=dict)  # label layout version → rows
    problems: list[str] = field(default_factory=list)

    def text(self) -> str:
        share = f" ({100 * self.bytes_after / self.bytes_before:.0f} %)" if self.bytes_before else ""
        lines = [f"  shards                 {self.shards}",
                 f"  rows                   {self.rows} ({self.rows_converted} re-encoded; by label layout: "
                 + ", ".join(f"format {k} {v}" for k, v in sorted(self.versions.items())) + ")",
                 f"  staged objects         {self.staged_objects}",
                 f"  shard bytes            {self.bytes_before / 1e6:.1f} MB → {self.bytes_after / 1e6:.1f} MB{share}"]
        lines += [f"  PROBLEM {p}" for p in self.problems]
        lines.append(f"  wrote {self.dst} (format {fmt.FORMAT_VERSION})" if not self.problems
                     else f"  {self.dst} is NOT a complete copy")
        return "\n".join(lines)


def migrate_record(rec: fmt.RowRecord) -> tuple[dict, bool]:
    """``(record in the current format, whether its labels were re-encoded)`` of one stored row."""
    if fmt.labels_version(rec) >= fmt.FORMAT_VERSION:
        return fmt.row_to_record(fmt.record_to_row(rec), labels_exr=rec["labels_exr"]), False
    row = fmt.record_to_row(rec)
    # the stored pixel heights are the reference the depths' precision is chosen against
    return fmt.row_to_record(row), True


def _check_places(src: Path, dst: Path) -> None:
    if not (src / "plan.json").is_file():
        raise MigrateRefused(f"{src}: no plan.json here (not an orgdata dataset)")
    if not (src / "manifest.json").is_file():
        raise MigrateRefused(f"{src}: no manifest.json here (repair it first: orgdata repair {src})")
    s, d = src.resolve(), dst.resolve()
    if d == s or s in d.parents:
        raise MigrateRefused(f"$dst {dst} is inside {src}: migrate never writes into the source")
    if d in s.parents:
        raise MigrateRefused(f"$dst {dst} contains {src}: give a new, empty directory")
    if dst.exists() and (not dst.is_dir() or any(dst.iterdir())):
        raise MigrateRefused(f"$dst {dst} exists and is not empty: migrate writes only into a new or "
                             "empty directory (remove it, or choose another)")


def migrate_dataset(src, dst, progress: bool = True) -> MigrateReport:
    """Convert the dataset at ``src`` into the current format at ``dst`` (new or empty)."""
    src, dst = Path(src), Path(dst)
    _check_places(src, dst)
    manifest = Manifest.read(src / "manifest.json")
    plan = Plan.read(src / "plan.json")
    rg_rows = int(plan.spec["job"]["row_group_rows"])
    rep = MigrateReport(str(src), str(dst))
    out = DatasetStore(dst)
    out.ensure_dirs()
    atomic_write_bytes(out.plan_path, (src / "plan.json").read_bytes(), out.tmp_dir)
    if (src / LEFT_OUT_FILE).is_file():  # the files left out, which the manifest only counts
        atomic_write_bytes(out.left_out_path, (src / LEFT_OUT_FILE).read_bytes(), out.tmp_dir)
    if (src / "logs").is_dir():  # failures point at their logs
        shutil.copytree(src / "logs", out.logs_dir, dirs_exist_ok=True)
    shards = list(manifest.shards)
    staged = sorted((src / "staging").glob("*.parquet")) if (src / "staging").is_dir() else []
    total = sum(sh.rows for sh in shards)
    bar = tqdm(total=total, unit="row", desc="migrate", disable=not progress)

    def convert(recs: list[dict], where: str) -> list[dict]:
        res = []
        for i, rec in enumerate(recs):
            try:
                new, re_encoded = migrate_record(rec)
            except Exception as e:  # noqa: BLE001 - a damaged row is named, the rest goes on
                raise ValueError(f"{where} row {i} ({rec.get('object_id')}:{rec.get('view')}): "
                                 f"{type(e).__name__}: {e}") from None
            v = fmt.labels_version(rec)
            rep.versions[v] = rep.versions.get(v, 0) + 1
            rep.rows_converted += re_encoded
            res.append(new)
        return res

    new_shards = []
    for sh in shards:
        path = src / sh.file
        try:
            pf = pq.ParquetFile(path)
            recs = []
            for g in range(pf.num_row_groups):
                part = pf.read_row_group(g).to_pylist()
                recs += convert(part, sh.file)
                bar.update(len(part))
            table = pa.Table.from_pylist(recs, schema=fmt.SCHEMA)
            final = dst / sh.file
            final.parent.mkdir(parents=True, exist_ok=True)
            write_shard(table, final, out.tmp_dir, rg_rows)
        except Exception as e:  # noqa: BLE001
            rep.problems.append(f"shard {sh.file}: not converted ({type(e).__name__}: {e})")
            continue
        rep.shards += 1
        rep.rows += table.num_rows
        rep.bytes_before += path.stat().st_size
        rep.bytes_after += final.stat().st_size
        new_shards.append(dataclasses.replace(sh, rows=table.num_rows, bytes=final.stat().st_size,
                                              sha256=sha256_file(final)))
    bar.close()
    # an unfinished run: its staged objects (rows and failures) are part of what resume commits
    if (src / "staging").is_dir():
        for p in staged:
            try:
                recs = convert(pq.read_table(p).to_pylist(), f"staging/{p.name}")
                with atomic_path(out.staging_dir / p.name, out.tmp_dir) as tmp:  # as stage_rows writes
                    pq.write_table(pa.Table.from_pylist(recs, schema=fmt.SCHEMA), tmp, compression="zstd")
                rep.staged_objects += 1
            except Exception as e:  # noqa: BLE001
                rep.problems.append(f"staging/{p.name}: not converted ({type(e).__name__}: {e})")
        for p in (src / "staging").iterdir():
            if p.name.endswith((".fail.json", ".retry")):  # run markers belong to live runs: not copied
                shutil.copy2(p, out.staging_dir / p.name)
    m = dataclasses.replace(manifest, shards=new_shards, format_version=fmt.FORMAT_VERSION,
                            extra={**manifest.extra, "migrated": {
                                "from": str(src.resolve()), "format_version": manifest.format_version,
                                "at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}})
    if rep.problems:
        m.complete = False
    out.write_manifest(m)
    return rep
