"""The dataset's bookkeeping records as typed values, each with one reader and one writer.

On disk (see :mod:`orgdata.dataset.store` for the layout) these are JSON: ``plan.json``
(:class:`Plan`), ``manifest.json`` (:class:`Manifest`; its ``failures`` and ``retrying``
entries are :class:`Failure` records) and ``left_out.json`` (:class:`LeftOutList`, the files
under the inputs that are not objects). Each class reads the forms every orgdata wrote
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
from dataclasses import dataclass, field
from pathlib import Path
from ..fileio import atomic_write_json

__all__ = ["FailureClass", "Failure", "PlanObject", "Plan", "Manifest", "LeftOutList",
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
    def of(cls, value) -> "FailureClass":
        """The class a record's ``class`` value stands for: missing or unknown → ``internal``."""
        if isinstance(value, cls):
            return value
        try:
            return cls(value)
        except ValueError:
            return cls.INTERNAL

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
    failure_class: FailureClass = FailureClass.INTERNAL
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
        return cls.from_json(json.loads(path.read_text()))

    def write(self, path: Path, tmp_dir: Path | None = None) -> None:
        atomic_write_json(path, self.to_json(), tmp_dir)


@dataclass
class Manifest:
    """A new ``manifest.json`` (what is done: shards, objects done, failures, executions). The
    files left out are counted here (``left_out_count``) and listed in :data:`LEFT_OUT_FILE`;
    manifests of older datasets list them inline (``left_out``), read by :func:`read_left_out`."""

    orgdata_version: str
    format_version: int
    plan: Plan
    left_out_count: int = 0
    created: str = ""

    def to_json(self) -> dict:
        p = self.plan
        return {"orgdata_version": self.orgdata_version, "format_version": self.format_version,
                "spec": p.spec, "spec_hash": p.spec_hash, "seed": p.seed, "views": p.views,
                "renderer": p.renderer_name, "objects_planned": len(p.objects), "num_shards": p.num_shards,
                "shards": [], "empty_shards": [], "objects_done": [], "failures": [],
                "executions": [], "retrying": {}, "left_out_count": self.left_out_count,
                "left_out_file": LEFT_OUT_FILE, "complete": False, "created": self.created}

    @staticmethod
    def failures(m: dict) -> list[Failure]:
        """The manifest ``m``'s failure records."""
        return [Failure.from_json(f) for f in m.get("failures", [])]

    @staticmethod
    def retrying(m: dict) -> dict[str, Failure]:
        """The records of the objects ``--retry-failed`` reopened (not committed again yet)."""
        return {k: Failure.from_json(v) for k, v in m.get("retrying", {}).items()}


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


def read_left_out(root: Path, manifest: dict | None = None) -> list[dict]:
    """The files a dataset left out (``{"path", "reason"}`` each): its :data:`LEFT_OUT_FILE`, or
    the list inline in the manifest ``manifest`` of a dataset made before the side file."""
    p = Path(root) / LEFT_OUT_FILE
    if p.is_file():
        return json.loads(p.read_text())
    return list((manifest or {}).get("left_out", []))


def write_left_out(root: Path, left_out: LeftOutList, tmp_dir: Path | None = None) -> Path:
    """Write :data:`LEFT_OUT_FILE` (once per dataset: the list does not change while it renders)."""
    p = Path(root) / LEFT_OUT_FILE
    atomic_write_json(p, left_out.to_json(), tmp_dir)
    return p
