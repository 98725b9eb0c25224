"""The dataset's bookkeeping records as typed values, each with one reader and one writer.

On disk (see :mod:`orgdata.dataset.store` for the layout) these are JSON: ``plan.json``
(:class:`Plan`), ``manifest.json`` (:class:`Manifest`: its ``shards`` are :class:`ShardRecord`,
its ``failures`` and ``retrying`` entries :class:`Failure` records) and ``left_out.json``
(:class:`LeftOutList`, the files under the inputs that are not objects). Nothing else parses
or edits their JSON; ``validate`` reads possibly damaged JSON through the ``*_json`` helpers
here, to report damage rather than raise.

Sized for corpora of 10⁷ objects: what is rewritten at every commit (the manifest) holds counts
and per-shard facts only; per-object facts live where they are written once (the plan, the
shard rows, ``left_out.json``). Each class reads the forms every orgdata wrote
(``from_json``) and writes this version's form (``to_json``), which for a record read from an
older dataset is the same JSON it came from: old datasets read, validate, resume and merge.

Failure classes: a record's ``class`` is one of :class:`FailureClass`. A record without one (or
with one this orgdata does not know) is ``internal``: not known to be the object's fault, so it
is counted as ``internal`` by the run summary, ``stats``, ``validate`` and ``merge`` alike,
re-attempted by ``--retry-failed`` and makes the exit status 1.
"""
from __future__ import annotations

import enum
import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from ..bulk import gc_paused
from ..fileio import atomic_write_json

__all__ = ["FailureClass", "Failure", "PlanObject", "Plan", "Manifest", "ShardRecord", "LeftOutList",
           "done_ids_json", "shard_ids_json", "ids_by_shard_json", "read_json_tolerant", "objects_done", "listed_shard_files",
           "LEFT_OUT_FILE", "read_left_out", "write_left_out", "failures_by_class"]

#: The side file that lists the files left out (written once, when the dataset is created).
LEFT_OUT_FILE = "left_out.json"


class FailureClass(str, enum.Enum):
    """Why an object failed (``orgdata.errors`` says how users act on each)."""

    INPUT = "input"
    TIMEOUT = "timeout"
    CRASH = "crash"
    INTERNAL = "internal"

    @classmethod
    def default(cls) -> "FailureClass":
        """The class of a record that names none (or one this orgdata does not know): the one
        default every reader applies (run summary, ``stats``, ``validate``, ``merge``, repair)."""
        return cls.INTERNAL

    @classmethod
    def of(cls, value) -> "FailureClass":
        """The class a record's ``class`` value stands for: missing or unknown → :meth:`default`."""
        if isinstance(value, cls):
            return value
        try:
            return cls(value)
        except ValueError:
            return cls.default()

    def __str__(self) -> str:
        return self.value


@dataclass
class Failure:
    """One failed object: ``reason`` a line, ``log`` the path of its log relative to the dataset
    (None: none kept), ``execution`` what ran it (a dict while staged, its index in the
    manifest's ``executions`` table once committed), ``attempts`` (None: not counted, a staged
    record). ``extra`` keeps keys this orgdata does not know, so they are written back as read."""

    object_id: str
    source: str = ""
    reason: str = ""
    failure_class: FailureClass = field(default_factory=FailureClass.default)
    log: str | None = None
    execution: dict | int | None = None
    attempts: int | None = None
    extra: dict = field(default_factory=dict)
    #: the record as read had a ``class`` key (a record without one is written back without)
    has_class: bool = True

    _KEYS = ("object_id", "source", "reason", "class", "log", "execution", "attempts")

    @classmethod
    def from_json(cls, d: dict) -> "Failure":
        return cls(object_id=d["object_id"], source=d.get("source", ""), reason=d.get("reason", ""),
                   failure_class=FailureClass.of(d.get("class")), log=d.get("log"),
                   execution=d.get("execution"), attempts=d.get("attempts"),
                   extra={k: v for k, v in d.items() if k not in cls._KEYS}, has_class="class" in d)

    def to_json(self) -> dict:
        out = {"object_id": self.object_id, "source": self.source, "reason": self.reason}
        if self.has_class:
            out["class"] = self.failure_class.value
        out["log"] = self.log
        out["execution"] = self.execution
        if self.attempts is not None:
            out["attempts"] = self.attempts
        return {**out, **self.extra}

    @property
    def cls(self) -> str:
        """The class as the word the manifest, ``--class`` and summaries use."""
        return self.failure_class.value


def failures_by_class(records) -> dict[str, int]:
    """``{class: count}`` over failure records (dicts as in the manifest, or :class:`Failure`),
    every class listed (0 included), by the module's rule for records without a class."""
    out = {c.value: 0 for c in FailureClass}
    for r in records:
        f = r if isinstance(r, Failure) else Failure.from_json(r)
        out[f.cls] += 1
    return out


@dataclass(frozen=True)
class PlanObject:
    """One planned object: its id, source path, shard and up axis (``y`` unless stated;
    ``auto``: the worker reads it from the file's header, :func:`orgdata.meshes.planned_up_axis`)."""

    object_id: str
    source: str
    shard: int
    up_axis: str = "y"

    @classmethod
    def from_json(cls, item: list) -> "PlanObject":
        return cls(item[0], item[1], int(item[2]), item[3] if len(item) > 3 else "y")

    def resumes(self, stored: "PlanObject") -> bool:
        """This requested object is the planned ``stored`` one: equal, or equal but for an up
        axis this request leaves to the worker's read of the file's header (``auto``), which
        matches whatever axis an older plan resolved at plan time (that plan stays in force)."""
        return self == stored or (self.up_axis == "auto" and
                                  PlanObject(self.object_id, self.source, self.shard, stored.up_axis) == stored)

    def to_json(self) -> list:
        # The up axis changes the rows (identity); it is listed only where it is not the default
        # `y`, so plans of folders made before it existed stay valid.
        return [self.object_id, self.source, self.shard] + ([self.up_axis] if self.up_axis != "y" else [])


@dataclass
class Plan:
    """``plan.json``: what a dataset is (spec, seed, renderer) and which object goes to which
    shard. Written once; a resume compares the requested plan with it (the stored one is in
    force). ``renderer`` is None in plans made before renderers were recorded (Blender's)."""

    spec: dict
    spec_hash: str
    seed: int
    views: int
    objects_per_shard: int
    num_shards: int
    objects: list[PlanObject]
    renderer: str | None = "blender"
    extra: dict = field(default_factory=dict)

    _KEYS = ("spec", "spec_hash", "seed", "views", "renderer", "objects_per_shard", "num_shards", "objects")

    @property
    def renderer_name(self) -> str:
        return self.renderer or "blender"

    @classmethod
    @gc_paused()
    def from_json(cls, d: dict) -> "Plan":
        return cls(spec=d["spec"], spec_hash=d["spec_hash"], seed=int(d["seed"]), views=int(d["views"]),
                   objects_per_shard=int(d.get("objects_per_shard", 0)), num_shards=int(d["num_shards"]),
                   objects=[PlanObject.from_json(o) for o in d["objects"]], renderer=d.get("renderer"),
                   extra={k: v for k, v in d.items() if k not in cls._KEYS})

    def to_json(self) -> dict:
        out = {"spec": self.spec, "spec_hash": self.spec_hash, "seed": self.seed, "views": self.views}
        if self.renderer is not None:
            out["renderer"] = self.renderer
        out.update(objects_per_shard=self.objects_per_shard, num_shards=self.num_shards,
                   objects=[o.to_json() for o in self.objects])
        return {**out, **self.extra}

    @classmethod
    def read(cls, path: Path) -> "Plan | None":
        """The plan at ``path``, None when there is none."""
        path = Path(path)
        if not path.exists():
            return None
        with gc_paused():  # the decoder's millions of lists (orgdata.bulk)
            return cls.from_json(json.loads(path.read_text()))

    def write(self, path: Path, tmp_dir: Path | None = None) -> None:
        atomic_write_json(path, self.to_json(), tmp_dir)


@dataclass
class ShardRecord:
    """One committed shard in the manifest: ``file`` relative to the dataset, its ``rows``,
    ``bytes`` and ``sha256``, how many objects it holds (``object_count``) and the distinct
    indices into the manifest's ``executions`` table of what rendered them (``executions``).
    Which objects it holds is not listed: the plan's members of the shard less its failures and
    reopened objects (:meth:`Manifest.done_ids`); the rows name them too. Shards of older
    manifests listed them (``objects``, ``object_execution``): read, written back in this form."""

    index: int
    file: str
    rows: int
    bytes: int | None
    sha256: str
    object_count: int
    executions: list[int] = field(default_factory=list)
    extra: dict = field(default_factory=dict)

    _KEYS = ("index", "file", "rows", "bytes", "sha256", "object_count", "executions", "objects",
             "object_execution")

    @classmethod
    def from_json(cls, d: dict) -> "ShardRecord":
        if "object_count" in d:
            count, ex = int(d["object_count"]), list(d.get("executions") or [])
        else:  # an older manifest: the lists
            count = len(d.get("objects") or [])
            ex = sorted({i for i in d.get("object_execution") or [] if isinstance(i, int)})
        return cls(index=int(d["index"]), file=d["file"], rows=int(d.get("rows", 0)),
                   bytes=None if d.get("bytes") is None else int(d["bytes"]), sha256=d.get("sha256", ""),
                   object_count=count, executions=ex,
                   extra={k: v for k, v in d.items() if k not in cls._KEYS})

    def to_json(self) -> dict:
        return {"index": self.index, "file": self.file, "rows": self.rows, "bytes": self.bytes,
                "sha256": self.sha256, "object_count": self.object_count, "executions": self.executions,
                **self.extra}


def _now() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())


@dataclass
class Manifest:
    """``manifest.json``: what is done (committed shards, empty shards, failures, reopened
    failures, the table of distinct execution records). Rewritten at every commit, so it holds
    counts and per-shard facts, never a per-object list of the objects done: those are the
    plan's members of the committed shards less the failed and reopened ones
    (:meth:`done_ids`). The files left out are counted (``left_out_count``) and listed in
    :data:`LEFT_OUT_FILE`; manifests of older datasets list them inline (``left_out``, kept in
    ``extra``), read by :func:`read_left_out`. Timestamps: ``created``, and ``updated``,
    ``merged``, ``repaired`` once a commit, merge or repair wrote it."""

    orgdata_version: str
    format_version: int
    spec: dict
    spec_hash: str
    seed: int
    views: int
    renderer: str
    objects_planned: int
    num_shards: int
    shards: list[ShardRecord] = field(default_factory=list)
    empty_shards: list[int] = field(default_factory=list)
    failures: list[Failure] = field(default_factory=list)
    executions: list[dict] = field(default_factory=list)
    retrying: dict[str, Failure] = field(default_factory=dict)
    left_out_count: int = 0
    left_out_file: str | None = LEFT_OUT_FILE
    complete: bool = False
    created: str = ""
    updated: str | None = None
    merged: str | None = None
    repaired: str | None = None
    #: import warnings of objects (written by older orgdata only; the rows carry them now)
    warnings: list[dict] | None = None
    extra: dict = field(default_factory=dict)

    _KEYS = ("orgdata_version", "format_version", "spec", "spec_hash", "seed", "views", "renderer",
             "objects_planned", "num_shards", "shards", "empty_shards", "objects_done", "objects_done_count",
             "failures", "executions", "retrying", "left_out_count", "left_out_file", "complete", "created",
             "updated", "merged", "repaired", "warnings")

    @classmethod
    def new(cls, plan: Plan, orgdata_version: str, format_version: int, left_out_count: int = 0,
            created: str | None = None) -> "Manifest":
        """The empty manifest of a new dataset planned as ``plan``."""
        return cls(orgdata_version, format_version, plan.spec, plan.spec_hash, plan.seed, plan.views,
                   plan.renderer_name, len(plan.objects), plan.num_shards, left_out_count=left_out_count,
                   created=_now() if created is None else created)

    # --- the one reader and the one writer --------------------------------------------------
    @classmethod
    def from_json(cls, d: dict) -> "Manifest":
        """Read any manifest orgdata wrote (older ones list ``objects_done`` and each shard's
        objects: those lists are not kept, they follow from the plan)."""
        return cls(orgdata_version=d.get("orgdata_version", ""), format_version=int(d.get("format_version", 0)),
                   spec=d.get("spec") or {}, spec_hash=d.get("spec_hash", ""), seed=int(d.get("seed", 0)),
                   views=int(d.get("views", 0)), renderer=d.get("renderer") or "blender",
                   objects_planned=int(d.get("objects_planned", 0)), num_shards=int(d.get("num_shards", 0)),
                   shards=[ShardRecord.from_json(s) for s in d.get("shards", [])],
                   empty_shards=[int(i) for i in d.get("empty_shards", [])],
                   failures=[Failure.from_json(f) for f in d.get("failures", [])],
                   executions=list(d.get("executions", [])),
                   retrying={k: Failure.from_json(v) for k, v in d.get("retrying", {}).items()},
                   left_out_count=int(d.get("left_out_count", len(d.get("left_out", [])))),
                   left_out_file=d.get("left_out_file"), complete=bool(d.get("complete", False)),
                   created=d.get("created", ""), updated=d.get("updated"), merged=d.get("merged"),
                   repaired=d.get("repaired"), warnings=d.get("warnings"),
                   extra={k: v for k, v in d.items() if k not in cls._KEYS})

    def to_json(self) -> dict:
        out = {"orgdata_version": self.orgdata_version, "format_version": self.format_version,
               "spec": self.spec, "spec_hash": self.spec_hash, "seed": self.seed, "views": self.views,
               "renderer": self.renderer, "objects_planned": self.objects_planned,
               "num_shards": self.num_shards, "shards": [s.to_json() for s in self.shards],
               "empty_shards": self.empty_shards, "objects_done_count": self.objects_done_count,
               "failures": [f.to_json() for f in self.failures], "executions": self.executions,
               "retrying": {k: v.to_json() for k, v in self.retrying.items()},
               "left_out_count": self.left_out_count}
        if self.left_out_file is not None:
            out["left_out_file"] = self.left_out_file
        out.update(complete=self.complete, created=self.created)
        for k in ("updated", "merged", "repaired", "warnings"):
            if getattr(self, k) is not None:
                out[k] = getattr(self, k)
        return {**out, **self.extra}

    @classmethod
    def read(cls, path: Path) -> "Manifest | None":
        """The manifest at ``path``, None when there is none. Raises ``ValueError`` (a
        ``json.JSONDecodeError``, or naming what is wrong) when it is not a manifest's JSON."""
        path = Path(path)
        if not path.exists():
            return None
        d = json.loads(path.read_bytes())
        if not isinstance(d, dict):
            raise ValueError("not a JSON object")
        return cls.from_json(d)

    def write(self, path: Path, tmp_dir: Path | None = None) -> None:
        atomic_write_json(path, self.to_json(), tmp_dir)

    def copy(self) -> "Manifest":
        return Manifest.from_json(json.loads(json.dumps(self.to_json())))

    # --- what it says -------------------------------------------------------------------------
    @property
    def objects_done_count(self) -> int:
        return sum(s.object_count for s in self.shards)

    def committed_shards(self) -> set[int]:
        """Shards committed: with a file, or empty (every object failed)."""
        return {s.index for s in self.shards} | set(self.empty_shards)

    def shard(self, index: int) -> ShardRecord | None:
        return next((s for s in self.shards if s.index == index), None)

    def failed_ids(self) -> set[str]:
        return {f.object_id for f in self.failures}

    def _not_done(self) -> set[str]:
        """Recorded failures and objects reopened by a retry: members of a shard without rows."""
        return self.failed_ids() | set(self.retrying)

    def done_ids(self, plan: Plan) -> list[str]:
        """The objects done (all their views in the shards), sorted: the members of committed
        shards that are neither recorded failures nor reopened by ``--retry-failed``."""
        shards = {s.index for s in self.shards}
        not_done = self._not_done()
        return sorted(o.object_id for o in plan.objects if o.shard in shards and o.object_id not in not_done)

    def shard_object_ids(self, plan: Plan, index: int) -> list[str]:
        """The objects whose rows committed shard ``index`` holds, in plan order (one pass over
        the plan: for every shard at once, :meth:`object_ids_by_shard`)."""
        not_done = self._not_done()
        return [o.object_id for o in plan.objects if o.shard == index and o.object_id not in not_done]

    def object_ids_by_shard(self, plan: Plan) -> dict[int, list[str]]:
        """:meth:`shard_object_ids` of every shard, in one pass over the plan."""
        not_done, out = self._not_done(), {}
        for o in plan.objects:
            if o.object_id not in not_done:
                out.setdefault(o.shard, []).append(o.object_id)
        return out

    # --- edits ---------------------------------------------------------------------------------
    def execution_index(self, execution: dict | None) -> int | None:
        """The index of ``execution`` in the table of distinct execution records (appended when new)."""
        if not execution:
            return None
        if execution not in self.executions:
            self.executions.append(execution)
        return self.executions.index(execution)

    def put_shard(self, shard: ShardRecord) -> None:
        """List ``shard`` (replacing the record of the same index), in index order."""
        self.drop_shards({shard.index})
        self.shards.append(shard)
        self.shards.sort(key=lambda s: s.index)

    def mark_empty(self, index: int) -> None:
        self.drop_shards({index})
        self.empty_shards = sorted(set(self.empty_shards) | {index})

    def drop_shards(self, indices: set[int]) -> None:
        """Take the shards ``indices`` out (record and empty mark): they are not committed."""
        self.shards = [s for s in self.shards if s.index not in indices]
        self.empty_shards = [i for i in self.empty_shards if i not in indices]

    def add_failures(self, failures: list[Failure]) -> None:
        """Record ``failures`` (an object already recorded keeps its record), sorted by object."""
        known = self.failed_ids()
        self.failures += [f for f in failures if f.object_id not in known]
        self.failures.sort(key=lambda f: f.object_id)

    def stamp(self, what: str = "updated") -> None:
        """Set the time of the last ``updated`` (commit), ``merged`` or ``repaired``."""
        setattr(self, what, _now())


def _not_done_json(manifest: dict) -> set[str]:
    """:meth:`Manifest._not_done` of a manifest given as JSON that may be damaged."""
    return ({f.get("object_id") for f in manifest.get("failures", []) if isinstance(f, dict)}
            | set(manifest.get("retrying", {})))


def done_ids_json(manifest: dict, plan: dict) -> set[str]:
    """The objects done by a manifest and plan given as JSON that may be damaged (``validate``
    reports damage rather than raising): an older manifest's ``objects_done`` list, else the
    plan's members of the listed shards less failures and reopened objects."""
    if isinstance(manifest.get("objects_done"), list):
        return set(manifest["objects_done"])
    shards = {int(s["index"]) for s in manifest.get("shards", []) if isinstance(s, dict) and "index" in s}
    not_done = _not_done_json(manifest)
    return {o[0] for o in plan.get("objects", []) if int(o[2]) in shards and o[0] not in not_done}


def shard_ids_json(shard: dict, manifest: dict, plan: dict,
                   by_shard: dict[int, set[str]] | None = None) -> set[str] | None:
    """The objects a listed shard (JSON, as in ``validate``) should hold rows of: an older
    manifest's list, else the plan's members less failures and reopened objects; None when the
    plan does not say. ``by_shard``: :func:`ids_by_shard_json` of the same manifest and plan,
    for a caller that asks of every shard (else the plan is read through once per call)."""
    if isinstance(shard.get("objects"), list):
        return set(shard["objects"])
    if not plan.get("objects") or "index" not in shard:
        return None
    if by_shard is None:
        by_shard = ids_by_shard_json(manifest, plan)
    return by_shard.get(int(shard["index"]), set())


def ids_by_shard_json(manifest: dict, plan: dict) -> dict[int, set[str]]:
    """Shard index → the plan's members less failures and reopened objects (JSON forms)."""
    not_done, out = _not_done_json(manifest), {}
    for o in plan.get("objects", []):
        if o[0] not in not_done:
            out.setdefault(int(o[2]), set()).add(o[0])
    return out


def read_json_tolerant(path: Path):
    """The JSON value at ``path`` for a reader that reports damage rather than raising
    (``validate``): raises ``OSError``/``ValueError`` as ``json`` does."""
    return json.loads(Path(path).read_text())


def listed_shard_files(text: str | bytes) -> list[str]:
    """The shard files (relative paths) a ``manifest.json``'s text lists, for readers that only
    locate the shards (:func:`orgdata.dataset.remote.list_shards`)."""
    d = json.loads(text)
    return [s["file"] for s in (d.get("shards") or [])] if isinstance(d, dict) else []


def objects_done(root: Path) -> list[str]:
    """The objects a dataset folder ``root`` has done (sorted), from its plan and manifest."""
    plan = Plan.read(Path(root) / "plan.json")
    m = Manifest.read(Path(root) / "manifest.json")
    return [] if plan is None or m is None else m.done_ids(plan)


@dataclass(frozen=True)
class LeftOutList:
    """The files under the inputs that are not objects: ``{"path", "reason"}`` each."""

    items: tuple[dict, ...] = ()

    @classmethod
    def of(cls, left_out) -> "LeftOutList":
        """From :class:`orgdata.meshes.LeftOut` values (or records already in JSON form)."""
        return cls(tuple(x if isinstance(x, dict) else {"path": x.path, "reason": x.reason} for x in left_out))

    def to_json(self) -> list:
        return list(self.items)


def read_left_out(root: Path, manifest: "Manifest | dict | None" = None) -> list[dict]:
    """The files a dataset left out (``{"path", "reason"}`` each): its :data:`LEFT_OUT_FILE`, or
    the list inline in the manifest ``manifest`` of a dataset made before the side file."""
    p = Path(root) / LEFT_OUT_FILE
    if p.is_file():
        return json.loads(p.read_text())
    if isinstance(manifest, Manifest):
        manifest = manifest.extra
    return list((manifest or {}).get("left_out", []))


def write_left_out(root: Path, left_out: LeftOutList, tmp_dir: Path | None = None) -> Path:
    """Write :data:`LEFT_OUT_FILE` (once per dataset: the list does not change while it renders)."""
    p = Path(root) / LEFT_OUT_FILE
    atomic_write_json(p, left_out.to_json(), tmp_dir)
    return p
