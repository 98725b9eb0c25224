"""Rendering into object storage: a local staging folder published to ``s3://bucket/prefix``.

S3 has no rename and no ``flock``, so a render into a bucket runs against a local
:class:`StagedStore`: an ordinary dataset folder (plan, manifest, staging, locks: see
:mod:`orgdata.dataset.store`) whose committed shards are published to the bucket:

1. a shard is closed locally as always (written under ``.tmp/``, renamed into ``shards/``,
   entered in the local manifest);
2. it is re-hashed (a file that changed since it was closed is set aside and rendered again,
   never uploaded) and uploaded whole to its final key ``<prefix>/shards/shard-NNNNN.parquet``:
   one ``PutObject`` carrying the shard's SHA-256, which the server checks before the object
   exists (AWS S3, MinIO; moto stores it unchecked), or a multipart upload with per-part
   checksums, completed in one call, above :data:`SINGLE_PUT_MAX`; then its size is read back.
   An S3 object becomes visible only when its upload completes, so no reader ever sees part of
   a shard under its key;
3. only then ``manifest.json`` is rewritten to list it: a read-modify-write conditional on the
   ETag it read (``If-Match``; ``If-None-Match: *`` for the first), so slices on other hosts
   publishing into one manifest never undo each other's entries; a slice replaces only its own
   shards' entries (:func:`overlay`);
4. the local shard file is deleted: the staging folder holds the shards not yet uploaded and the
   objects of open shards, not the dataset.

A killed run leaves at worst a shard committed locally and not yet uploaded (or uploaded and not
yet listed): the next run on the same staging folder uploads it and publishes the manifest before
rendering. A run on another host (or after the staging folder was lost) starts from the bucket's
``plan.json`` and ``manifest.json``; what it loses is only the objects of open shards.

One writer per slice: besides the staging folder's own lock, the run holds
``<prefix>/locks/<slice>.json`` in the bucket, created with ``If-None-Match: *`` (exactly one of
two runs creating it succeeds), its heartbeat rewritten with ``If-Match`` on its own ETag, taken
over (deleted with ``If-Match``) under the rules of :class:`~orgdata.dataset.store.RunLock`. Two
overlapping slices that create their lock files at the same moment both look again afterwards and
step back from a live overlap (at most one of them runs; both may refuse).

Conditional writes need a server that honours ``If-None-Match``/``If-Match`` on ``PutObject``
(AWS S3, MinIO, Ceph RGW, moto); one that ignores them makes the lock and the manifest
last-writer-wins across hosts (a single writer per prefix stays safe).

Writes go through boto3 (the ``s3`` extra), configured from the same AWS settings as the reads
(:func:`orgdata.dataset.remote.s3_settings`). Any S3 failure (no bucket, credentials refused,
endpoint down) is :class:`RemoteUnavailable`, a setup error: nothing is recorded against an
object and the local staging folder keeps everything for the next run.
"""
from __future__ import annotations

import base64
import contextlib
import dataclasses
import hashlib
import json
import random
import re
import tempfile
import time
from pathlib import Path
from urllib.parse import urlparse

import pyarrow as pa

from ..errors import ParameterError, SetupError
from .remote import is_remote, join, s3_settings
from ..fileio import atomic_write_bytes, sha256_file
from .records import LEFT_OUT_FILE, Failure, Manifest, Plan, ShardRecord
from .store import DatasetLocked, DatasetStore, PlanMismatch, RunLock, slice_shards

__all__ = ["RemoteUnavailable", "Conflict", "Bucket", "StagedStore", "RemoteRunLock", "overlay",
           "open_store", "default_stage_dir", "SINGLE_PUT_MAX"]

#: Shards up to this size go up in one PutObject (the server checks their SHA-256; S3's limit is 5 GiB).
SINGLE_PUT_MAX = 4 * 2**30
_PART = 256 * 2**20
#: How long a listing of the bucket's shards/ answers questions about committed shards (seconds).
_LISTING_FRESH_S = 10.0


class RemoteUnavailable(SetupError):
    """Object storage refused or could not be reached (no bucket, credentials, endpoint): a setup
    error; the message is one line naming the location and the reason."""


class Conflict(Exception):
    """A conditional write lost (HTTP 412 PreconditionFailed): the object changed meanwhile."""


def _b64(sha256_hex: str) -> str:
    return base64.b64encode(bytes.fromhex(sha256_hex)).decode()


class Bucket:
    """Writes (and the few reads writing needs) under ``s3://bucket/prefix``, through boto3.
    Paths are relative to the prefix (``"manifest.json"``, ``"shards/shard-00000.parquet"``)."""

    def __init__(self, location: str):
        u = urlparse(location)
        if u.scheme != "s3" or not u.netloc:
            raise ValueError(f"{location}: not an s3://bucket/prefix location")
        self.location = location.rstrip("/")
        self.name = u.netloc
        self.prefix = u.path.strip("/")
        try:
            import boto3  # lazy: boto3, the s3 extra
            from botocore.config import Config  # lazy: boto3, the s3 extra
        except ImportError:
            raise RemoteUnavailable(f"{location}: writing to object storage needs boto3: "
                                    "pip install 'orgdata[s3]'") from None
        try:
            st = s3_settings()
        except ValueError as e:
            raise RemoteUnavailable(str(e)) from None
        # a few quick retries: an endpoint that is down is a setup error, said within seconds
        cfg = Config(connect_timeout=5, read_timeout=120, retries={"max_attempts": 3, "mode": "standard"})
        self.client = boto3.client("s3", endpoint_url=f"{st.scheme}://{st.endpoint}" if st.endpoint else None,
                                   region_name=st.region, config=cfg)

    def key(self, rel: str) -> str:
        return f"{self.prefix}/{rel}" if self.prefix else rel

    def uri(self, rel: str) -> str:
        return join(self.location, rel)

    @contextlib.contextmanager
    def _calls(self, what: str):
        """Map boto3's errors: 412 → :class:`Conflict`, everything else → :class:`RemoteUnavailable`."""
        from botocore.exceptions import BotoCoreError, ClientError  # lazy: boto3, the s3 extra

        try:
            yield
        except ClientError as e:
            err = e.response.get("Error", {})
            code = str(err.get("Code", ""))
            status = e.response.get("ResponseMetadata", {}).get("HTTPStatusCode")
            if code == "PreconditionFailed" or status == 412:
                raise Conflict(what) from None
            if code == "NoSuchBucket" or (what == "reach the bucket" and status == 404):
                raise RemoteUnavailable(f"{self.location}: the bucket {self.name!r} does not exist "
                                        f"(while trying to {what})") from None
            if code in ("AccessDenied", "InvalidAccessKeyId", "SignatureDoesNotMatch", "ExpiredToken",
                        "InvalidToken", "AllAccessDisabled", "403") or status == 403:
                raise RemoteUnavailable(f"{self.location}: access denied ({code}) while trying to {what}; "
                                        "check the AWS credentials (AWS_ACCESS_KEY_ID / AWS_PROFILE)") from None
            raise RemoteUnavailable(f"{self.location}: cannot {what}: {code or status}: "
                                    f"{err.get('Message') or e}".replace("\n", " ")) from None
        except BotoCoreError as e:  # endpoint down, no credentials at all, a bad URL
            raise RemoteUnavailable(f"{self.location}: cannot {what}: {e}".replace("\n", " ")) from None

    def check(self) -> None:
        """That the bucket exists and these credentials may use it."""
        with self._calls("reach the bucket"):
            self.client.head_bucket(Bucket=self.name)

    def get(self, rel: str) -> tuple[bytes | None, str | None]:
        """``(content, etag)`` of one object, ``(None, None)`` when there is none."""
        from botocore.exceptions import ClientError  # lazy: boto3, the s3 extra

        with self._calls(f"read {self.uri(rel)}"):
            try:
                r = self.client.get_object(Bucket=self.name, Key=self.key(rel))
            except ClientError as e:
                if e.response.get("Error", {}).get("Code") in ("NoSuchKey", "404"):
                    return None, None
                raise
            return r["Body"].read(), r["ETag"]

    def get_json(self, rel: str) -> tuple[dict | None, str | None]:
        data, etag = self.get(rel)
        if data is None:
            return None, None
        try:
            return json.loads(data), etag
        except ValueError as e:
            raise RemoteUnavailable(f"{self.uri(rel)} is damaged: not valid JSON ({e})") from None

    def put_bytes(self, rel: str, data: bytes, if_match: str | None = None,
                  if_none_match: bool = False) -> str:
        """Write one small object; conditional on its ETag (``if_match``) or on its absence
        (``if_none_match``). Returns the new ETag; :class:`Conflict` when the condition fails."""
        kw = {"IfMatch": if_match} if if_match else {"IfNoneMatch": "*"} if if_none_match else {}
        with self._calls(f"write {self.uri(rel)}"):
            r = self.client.put_object(Bucket=self.name, Key=self.key(rel), Body=data,
                                       ChecksumSHA256=_b64(hashlib.sha256(data).hexdigest()), **kw)
        return r["ETag"]

    def put_json(self, rel: str, obj, **kw) -> str:
        return self.put_bytes(rel, (json.dumps(obj, indent=1) + "\n").encode(), **kw)

    def put_file(self, rel: str, path: Path, sha256_hex: str) -> None:
        """Upload a whole file to ``rel``: the object appears under its key only complete, its
        SHA-256 checked by the server (one PutObject) or per part (multipart), its size read back."""
        size = path.stat().st_size
        with self._calls(f"upload {path.name} to {self.uri(rel)}"):
            if size <= SINGLE_PUT_MAX:
                with open(path, "rb") as f:
                    self.client.put_object(Bucket=self.name, Key=self.key(rel), Body=f,
                                           ContentLength=size, ChecksumSHA256=_b64(sha256_hex))
            else:
                from boto3.s3.transfer import TransferConfig  # lazy: boto3, the s3 extra

                self.client.upload_file(str(path), self.name, self.key(rel),
                                        ExtraArgs={"ChecksumAlgorithm": "SHA256"},
                                        Config=TransferConfig(multipart_chunksize=_PART, use_threads=False))
            got = self.client.head_object(Bucket=self.name, Key=self.key(rel))["ContentLength"]
        if got != size:
            raise RemoteUnavailable(f"{self.uri(rel)}: uploaded {size} bytes, the server holds {got}")

    def delete(self, rel: str, if_match: str | None = None) -> None:
        kw = {"IfMatch": if_match} if if_match else {}
        with self._calls(f"delete {self.uri(rel)}"):
            self.client.delete_object(Bucket=self.name, Key=self.key(rel), **kw)

    def list(self, rel_dir: str) -> dict[str, tuple[int, str]]:
        """``{relative path: (bytes, etag)}`` of the objects under ``rel_dir/``."""
        out = {}
        base = self.key(rel_dir.strip("/")) + "/"
        with self._calls(f"list {self.uri(rel_dir)}"):
            for page in self.client.get_paginator("list_objects_v2").paginate(Bucket=self.name, Prefix=base):
                for o in page.get("Contents", []):
                    rel = o["Key"][len(self.key("")):] if self.prefix else o["Key"]
                    out[rel.lstrip("/")] = (int(o["Size"]), o["ETag"])
        return out

    def download(self, rel: str, dst: Path) -> None:
        with self._calls(f"download {self.uri(rel)}"):
            self.client.download_file(self.name, self.key(rel), str(dst))


def default_stage_dir(location: str) -> Path:
    """The staging folder of an ``s3://`` destination when ``--stage`` is not given:
    ``<temp dir>/orgdata-stage/<bucket>-<16 hex digits of the URI>``, so a rerun on the same host
    finds what a killed run staged."""
    loc = location.rstrip("/")
    bucket = re.sub(r"[^A-Za-z0-9._-]", "_", urlparse(loc).netloc)
    h = hashlib.blake2b(loc.encode(), digest_size=8).hexdigest()
    return Path(tempfile.gettempdir()) / "orgdata-stage" / f"{bucket}-{h}"


def overlay(base: Manifest | None, top: Manifest | None, shards: set[int], members: set[str]) -> Manifest | None:
    """``base`` with the state of ``shards`` (whose objects are ``members``) taken from ``top``:
    their shard records, empty-shard marks, failures, reopened failures and warnings. Indices
    into the table of execution records are mapped onto ``base``'s table. Either manifest may
    be None (none yet: the other's top-level fields are used). Returns a new manifest."""
    if base is None:
        return None if top is None else top.copy()
    out = base.copy()
    if top is None:
        return out
    theirs = top.executions

    def ex(i):
        if not isinstance(i, int) or not 0 <= i < len(theirs):
            return i
        return out.execution_index(theirs[i])

    def fail(f: Failure) -> Failure:
        return dataclasses.replace(f, execution=ex(f.execution), extra=dict(f.extra))

    mine = [dataclasses.replace(sh, executions=sorted({ex(i) for i in sh.executions}), extra=dict(sh.extra))
            for sh in top.shards if sh.index in shards]
    out.shards = sorted([sh for sh in out.shards if sh.index not in shards] + mine, key=lambda sh: sh.index)
    out.empty_shards = sorted({i for i in out.empty_shards if i not in shards}
                              | {i for i in top.empty_shards if i in shards})
    out.failures = sorted([f for f in out.failures if f.object_id not in members]
                          + [fail(f) for f in top.failures if f.object_id in members],
                          key=lambda f: f.object_id)
    out.retrying = {**{k: v for k, v in out.retrying.items() if k not in members},
                    **{k: fail(v) for k, v in top.retrying.items() if k in members}}
    if out.warnings is not None or top.warnings is not None:
        out.warnings = ([w for w in out.warnings or [] if w.get("object_id") not in members]
                        + [w for w in top.warnings or [] if w.get("object_id") in members])
    out.complete = len(out.committed_shards()) == (out.num_shards or top.num_shards) and not out.retrying
    if top.updated:
        out.updated = top.updated
    return out


class StagedStore(DatasetStore):
    """A dataset in object storage, rendered through the local staging folder ``stage`` (see the
    module docstring). The pipeline uses it like a :class:`DatasetStore` rooted at ``stage``;
    what it commits is published to ``location``."""

    def __init__(self, location: str, stage: str | Path):
        super().__init__(stage)
        self._location = location.rstrip("/")
        self.bucket = Bucket(self._location)
        self.my_shards: set[int] | None = None  # the slice this run holds (None: every shard)
        self.run_lock_held: RemoteRunLock | None = None
        self._remote_sizes: dict[str, tuple[int, str]] | None = None  # a listing of shards/
        self._listed_at = 0.0
        self._synced = False
        self._logs_up: set[str] = set()
        #: staged shards publishing found damaged (reported by the next check_committed)
        self.notes: list[str] = []

    @property
    def location(self) -> str:
        return self._location

    # --- bucket → staging folder ---------------------------------------------------------------
    def sync_down(self) -> None:
        """Check the bucket, then bring the staging folder up to the bucket's plan and manifest:
        the bucket is the truth except for shards committed here and not uploaded yet."""
        self.bucket.check()
        remote_json, _ = self.bucket.get_json("plan.json")
        remote_plan = Plan.from_json(remote_json) if remote_json is not None else None
        self.ensure_dirs()
        with self.lock():
            mark = self.root / "destination.txt"  # which dataset this staging folder is for
            if mark.is_file() and mark.read_text().strip() != self.location:
                raise PlanMismatch(f"the staging folder {self.root} belongs to {mark.read_text().strip()}, "
                                   f"not {self.location}: pass another $stage folder")
            if not mark.is_file():
                atomic_write_bytes(mark, f"{self.location}\n".encode(), self.tmp_dir)
            local_plan = self.read_plan()
            if remote_plan is not None and local_plan is not None and local_plan != remote_plan:
                raise PlanMismatch(
                    f"the staging folder {self.root} holds another dataset than {self.location} "
                    "(its plan.json differs from the bucket's): remove that folder, or pass another "
                    "$stage folder")
            if remote_plan is not None and local_plan is None:
                remote_plan.write(self.plan_path, self.tmp_dir)
            if not self.left_out_path.is_file():
                data, _ = self.bucket.get(LEFT_OUT_FILE)
                if data is not None:
                    atomic_write_bytes(self.left_out_path, data, self.tmp_dir)
            remote_m = self._remote_manifest()[0]
            plan = remote_plan or local_plan
            if remote_m is not None and plan is not None:
                local_m = self.read_manifest()
                pending = self._pending(local_m, remote_m)
                members = {e.object_id for s in pending for e in self.shard_members(plan, s)}
                self.write_manifest(overlay(remote_m, local_m, pending, members) if local_m else remote_m)
        self._synced = True

    def _remote_manifest(self) -> tuple[Manifest | None, str | None]:
        """The bucket's manifest (None: none yet) and its etag."""
        d, etag = self.bucket.get_json("manifest.json")
        return (Manifest.from_json(d) if d else None), etag

    def _pending(self, local_m: Manifest | None, remote_m: Manifest | None) -> set[int]:
        """Shards committed here that the bucket's manifest does not list as they are here."""
        if local_m is None:
            return set()
        # a shard whose file is here can still be uploaded; one that is neither here nor in the
        # bucket's manifest is lost (its objects are rendered again), never listed
        out = {sh.index for sh in local_m.shards if (self.root / sh.file).is_file()}
        return out | (set(local_m.empty_shards) - set(remote_m.empty_shards if remote_m else ()))

    # --- staging folder → bucket ---------------------------------------------------------------
    def publish(self) -> None:
        """Upload the shards committed here and not uploaded yet, then list them in the bucket's
        manifest (this run's shards only), then delete their local files."""
        damaged = self._publish()
        if damaged:  # taken out of the manifest (its objects are rendered again), then published
            self.notes += super().check_committed(self.read_plan(), damaged, verify=True)
            self._publish()

    def _publish(self) -> set[int]:
        with self.lock():
            plan = self.read_plan()
            m = self.read_manifest()
            if plan is None or m is None:
                return set()
            uploaded, damaged = [], set()
            for sh in m.shards:
                path = self.root / sh.file
                if path.is_file():
                    if sha256_file(path) != sh.sha256:  # changed since it was closed: never uploaded
                        damaged.add(sh.index)
                        continue
                    self.bucket.put_file(sh.file, path, sh.sha256)
                    uploaded.append(path)
            if damaged:
                return damaged
            held = self.run_lock_held
            if held is not None and held.lost:
                raise DatasetLocked(held.lost)
            shards = self.my_shards if self.my_shards is not None else set(range(plan.num_shards))
            members = {e.object_id for s in shards for e in self.shard_members(plan, s)}
            for attempt in range(50):
                remote_m, etag = self._remote_manifest()
                new = overlay(remote_m, m, shards, members) if remote_m is not None else m
                try:
                    self.bucket.put_json("manifest.json", new.to_json(), if_match=etag,
                                         if_none_match=etag is None)
                    break
                except Conflict:  # another slice published meanwhile: merge into its version
                    time.sleep(random.uniform(0.05, 0.5))
            else:
                raise RemoteUnavailable(f"{self.bucket.uri('manifest.json')}: other writers kept "
                                        "changing it; 50 conditional writes lost")
            for p in uploaded:
                p.unlink(missing_ok=True)
            self._publish_logs(m, members)
        return set()

    def _publish_logs(self, m: Manifest, members: set[str]) -> None:
        """Upload the logs the manifest's failures of this run's objects name (once each)."""
        for f in m.failures:
            log = f.log
            if f.object_id in members and log and log not in self._logs_up and (self.root / log).is_file():
                data = (self.root / log).read_bytes()
                self.bucket.put_bytes(log, data)
                self._logs_up.add(log)

    # --- the store's operations, published --------------------------------------------------------
    def write_or_check_plan(self, plan: Plan) -> dict:
        if not self._synced:
            self.sync_down()
        try:
            out = super().write_or_check_plan(plan)
        except PlanMismatch as e:  # name the dataset, not the staging folder
            raise PlanMismatch(str(e).replace(str(self.root), self.location, 1)) from None
        theirs, _ = self.bucket.get_json("plan.json")
        if theirs is None:
            try:
                self.bucket.put_json("plan.json", out.to_json(), if_none_match=True)
            except Conflict:  # another host planned it at the same moment
                theirs, _ = self.bucket.get_json("plan.json")
        if theirs is not None and Plan.from_json(theirs) != out:
            raise PlanMismatch(f"{self.location} holds another dataset's plan.json (written by "
                               f"another run meanwhile); the staging folder {self.root} was planned differently")
        return out

    def ensure_manifest(self, plan: Plan, left_out=None) -> Manifest:
        out = super().ensure_manifest(plan, left_out)
        if self.left_out_path.is_file():  # written once: uploaded unless the bucket has one
            with contextlib.suppress(Conflict):
                self.bucket.put_bytes(LEFT_OUT_FILE, self.left_out_path.read_bytes(), if_none_match=True)
        self.publish()
        return out

    def check_committed(self, plan: Plan, shards: set[int], verify: bool = False) -> list[str]:
        # one listing for every shard, not a HEAD each
        self._remote_sizes, self._listed_at = self.bucket.list("shards"), time.monotonic()
        out = super().check_committed(plan, shards, verify)
        if out:
            self.publish()
        found, self.notes = self.notes, []  # staged shards publishing set aside, said once
        return found + out

    def reopen_failures(self, plan: Plan, shards: set[int], classes: set[str]) -> list[str]:
        out = super().reopen_failures(plan, shards, classes)
        if out:
            self.publish()
        return out

    def finalize_shard(self, plan: Plan, index: int, row_group_rows: int) -> bool:
        before = self.manifest_path.stat().st_mtime_ns if self.manifest_path.exists() else None
        out = super().finalize_shard(plan, index, row_group_rows)
        if out and self.manifest_path.stat().st_mtime_ns != before:  # a new commit
            self.publish()
        return out

    def run_lock(self, plan: Plan, slice_index: int | None = None, num_slices: int | None = None,
                 break_lock: bool = False) -> "RemoteRunLock":
        self.my_shards = set(slice_shards(plan.num_shards, slice_index, num_slices))
        self.run_lock_held = RemoteRunLock(self, plan, slice_index, num_slices, break_lock)
        return self.run_lock_held

    # --- committed shards live in the bucket (or here, until uploaded) ---------------------------
    def committed_size(self, sh: ShardRecord) -> int | None:
        if (self.root / sh.file).is_file():
            return super().committed_size(sh)
        if self._remote_sizes is None or time.monotonic() - self._listed_at > _LISTING_FRESH_S:
            self._remote_sizes, self._listed_at = self.bucket.list("shards"), time.monotonic()
        got = self._remote_sizes.get(sh.file)
        return got[0] if got else None

    def committed_sha256(self, sh: ShardRecord) -> str:
        if (self.root / sh.file).is_file():
            return super().committed_sha256(sh)
        with self._fetched(sh) as p:
            return sha256_file(p)

    def read_committed(self, sh: ShardRecord) -> pa.Table:
        if (self.root / sh.file).is_file():
            return super().read_committed(sh)
        with self._fetched(sh) as p:
            return self._read_rows(p)

    @contextlib.contextmanager
    def _fetched(self, sh: ShardRecord):
        self.tmp_dir.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(dir=self.tmp_dir) as d:
            p = Path(d) / Path(sh.file).name
            self.bucket.download(sh.file, p)
            yield p

    def set_aside(self, sh: ShardRecord) -> None:
        # a damaged object in the bucket is overwritten by the shard rendered again
        super().set_aside(sh)


class RemoteRunLock(RunLock):
    """:class:`RunLock` on the staging folder plus ``locks/<slice>.json`` in the bucket (see the
    module docstring). ``lost`` is a message once another run broke the bucket's lock."""

    def __init__(self, store: StagedStore, plan: Plan, slice_index, num_slices, break_lock: bool):
        self.lost: str | None = None
        self._etag: str | None = None
        self.bucket = store.bucket
        super().__init__(store, plan, slice_index, num_slices, break_lock)

    @property
    def rel(self) -> str:
        return f"locks/{self.name}.json"

    def _acquire(self, plan: Plan, break_lock: bool) -> None:
        super()._acquire(plan, break_lock)  # the staging folder's lock (same host) and heartbeat
        self.store_name = self.store.location
        try:
            self._acquire_remote(plan, break_lock)
        except BaseException:
            super().release()
            raise

    def _others(self):
        for rel in sorted(self.bucket.list("locks")):
            if rel != self.rel and rel.endswith(".json"):
                data, etag = self.bucket.get(rel)
                if data is not None:
                    yield rel, data, etag

    def _acquire_remote(self, plan: Plan, break_lock: bool) -> None:
        b = self.bucket
        for attempt in range(5):
            for rel, data, etag in [(self.rel, *b.get(self.rel)), *self._others()]:
                if data is None:
                    continue
                try:
                    note = self.judge(json.loads(data), b.uri(rel), plan, break_lock)
                except (ValueError, TypeError, IndexError, KeyError):
                    note = f"removed an unreadable lock file {b.uri(rel)}"
                if note is not None:
                    with contextlib.suppress(Conflict):  # changed meanwhile: judged again below
                        b.delete(rel, if_match=etag)
                        if note not in self.notes:  # the staging folder's copy of it: said once
                            self.notes.append(note)
            try:
                self._etag = b.put_json(self.rel, self.record, if_none_match=True)
                break
            except Conflict:  # another run created it since: look at it again
                time.sleep(random.uniform(0.05, 0.3))
        else:
            raise DatasetLocked(f"{self.store_name}: could not take {b.uri(self.rel)}: other runs "
                                "keep taking it")
        # an overlapping slice that created its own lock at the same moment: step back from it
        for rel, data, _ in self._others():
            try:
                self.judge(json.loads(data), b.uri(rel), plan, break_lock=False)
            except DatasetLocked:
                with contextlib.suppress(Conflict, RemoteUnavailable):
                    b.delete(self.rel, if_match=self._etag)
                self._etag = None
                raise
            except (ValueError, TypeError, IndexError, KeyError):
                continue

    def beat(self) -> None:
        super().beat()
        if self._etag is None or self.lost:
            return
        try:
            self._etag = self.bucket.put_json(self.rel, {**self.record, "heartbeat": time.time()},
                                              if_match=self._etag)
        except Conflict:
            self.lost = (f"{self.bucket.uri(self.rel)} was taken by another run ($break_lock) "
                         "while this run held it; this run stops publishing")
        except RemoteUnavailable:  # the next publish says so
            pass

    def release(self) -> None:
        super().release()
        if self._etag is not None and not self.lost:
            with contextlib.suppress(Conflict, RemoteUnavailable):
                self.bucket.delete(self.rel, if_match=self._etag)
        self._etag = None


def open_store(out, stage=None) -> DatasetStore:
    """The store a render writes through: a :class:`DatasetStore` for a local ``out``, a
    :class:`StagedStore` (staging folder ``stage``, default :func:`default_stage_dir`) for an
    ``s3://`` one. Nothing is read or written yet."""
    if not is_remote(str(out)):
        if stage is not None:
            raise ParameterError("$stage goes with an s3:// $out (a local $out is written in place)")
        return DatasetStore(out)
    return StagedStore(str(out), Path(stage) if stage is not None else default_stage_dir(str(out)))
