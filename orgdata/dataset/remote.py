"""Datasets on object storage: one way to open a location, list its shards and cache them locally.

A dataset location is a local path or an ``s3://bucket/prefix`` URI. :func:`open_location`
returns a :mod:`pyarrow.fs` filesystem and the path inside it; :func:`list_shards` finds the
shards the same way on both (``manifest.json``'s list, else ``shards/*.parquet``);
:class:`ShardCache` keeps whole remote shards on local disk under a size limit.

S3 goes through :class:`pyarrow.fs.S3FileSystem` (part of the pyarrow wheel: no extra package)
configured from the standard AWS settings:

- endpoint: ``AWS_ENDPOINT_URL_S3``, else ``AWS_ENDPOINT_URL``, else ``endpoint_url`` in the
  profile's section of the AWS config file (``AWS_CONFIG_FILE``, default ``~/.aws/config``;
  profile ``AWS_PROFILE``, default ``default``); none of them when
  ``AWS_IGNORE_CONFIGURED_ENDPOINT_URLS`` is true. An ``http://`` endpoint (MinIO, moto, Ceph
  on a local network) turns TLS off; without any, AWS itself.
- credentials and region: the AWS SDK's own chain (``AWS_ACCESS_KEY_ID``/
  ``AWS_SECRET_ACCESS_KEY``/``AWS_SESSION_TOKEN``, ``AWS_REGION``/``AWS_DEFAULT_REGION``, the
  shared config and credentials files, instance metadata).

Filesystems are opened per process (:func:`open_location` caches one per configuration and
process id), so DataLoader workers forked after the parent listed a bucket open their own.
"""
from __future__ import annotations

import configparser
import contextlib
import fcntl
import hashlib
import json
import os
import re
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import urlparse
import shutil
import tempfile

from .records import listed_shard_files

__all__ = ["REMOTE_SCHEMES", "is_remote", "open_location", "join", "s3_settings", "list_shards",
           "read_bytes", "ShardCache", "default_cache_dir", "DEFAULT_CACHE_BYTES", "local_view"]

REMOTE_SCHEMES = ("s3",)
#: a cache entry's name: 24 hex digits of its key, then the remote file name
_ENTRY = re.compile(r"^[0-9a-f]{24}-[^/]+$")
#: 20 GiB: a few hundred paper-spec shards of 32-row groups
DEFAULT_CACHE_BYTES = 20 * 2**30


def is_remote(location) -> bool:
    """True for an object-storage URI (``s3://...``); local paths (and ``file://``) are not."""
    return isinstance(location, str) and urlparse(location).scheme in REMOTE_SCHEMES


def join(location: str, *parts: str) -> str:
    """``location/part/...`` for a URI or a local path (no normalisation of ``..``)."""
    out = str(location).rstrip("/")
    for p in parts:
        out += "/" + str(p).strip("/")
    return out


@dataclass(frozen=True)
class S3Settings:
    """What :func:`s3_settings` read from the environment: ``endpoint`` as ``host:port`` (None:
    AWS), ``scheme`` ``http``/``https``, ``region`` (None: the SDK decides)."""

    endpoint: str | None
    scheme: str
    region: str | None


def _truthy(v: str | None) -> bool:
    return str(v or "").strip().lower() in ("1", "true", "yes", "on")


def _config_endpoint(env) -> str | None:
    path = Path(env.get("AWS_CONFIG_FILE") or Path.home() / ".aws" / "config").expanduser()
    if not path.is_file():
        return None
    cp = configparser.ConfigParser(interpolation=None)
    try:
        cp.read(path)
    except configparser.Error as e:
        raise ValueError(f"{path}: cannot parse the AWS config file: {e}") from None
    profile = env.get("AWS_PROFILE") or "default"
    section = profile if profile == "default" else f"profile {profile}"
    if not cp.has_section(section):
        return None
    return cp.get(section, "endpoint_url", fallback=None) or None


def s3_settings(env=None) -> S3Settings:
    """The S3 endpoint (and region hint) from the standard AWS environment variables and config
    file (see the module docstring). ``env``: a mapping instead of ``os.environ``."""
    env = os.environ if env is None else env
    url = None
    if not _truthy(env.get("AWS_IGNORE_CONFIGURED_ENDPOINT_URLS")):
        url = env.get("AWS_ENDPOINT_URL_S3") or env.get("AWS_ENDPOINT_URL") or _config_endpoint(env)
    region = env.get("AWS_REGION") or env.get("AWS_DEFAULT_REGION") or None
    if not url:
        return S3Settings(None, "https", region)
    u = urlparse(url if "://" in url else f"https://{url}")
    if u.scheme not in ("http", "https") or not u.netloc:
        raise ValueError(f"S3 endpoint {url!r} (AWS_ENDPOINT_URL...) must look like http(s)://host[:port]")
    return S3Settings(u.netloc, u.scheme, region)


_FS_CACHE: dict = {}
_FS_LOCK = threading.Lock()


def _s3_filesystem(settings: S3Settings):
    import pyarrow.fs as pafs  # lazy: pyarrow (0.3 s) for a light module

    key = (os.getpid(), settings)
    with _FS_LOCK:
        fs = _FS_CACHE.get(key)
        if fs is None:
            kw = {"scheme": settings.scheme}
            if settings.endpoint:
                kw["endpoint_override"] = settings.endpoint
            if settings.region:
                kw["region"] = settings.region
            fs = _FS_CACHE[key] = pafs.S3FileSystem(**kw)
    return fs


def open_location(location):
    """``(filesystem, path)``: a :mod:`pyarrow.fs` filesystem and the path within it for a local
    path (``LocalFileSystem``, absolute path) or an ``s3://bucket/prefix`` URI
    (``S3FileSystem``, ``bucket/prefix``). Any other scheme is a ``ValueError``."""
    import pyarrow.fs as pafs  # lazy: pyarrow (0.3 s) for a light module

    s = str(location)
    u = urlparse(s)
    if u.scheme in ("", "file") or (len(u.scheme) == 1 and os.name == "nt"):
        local = u.path if u.scheme == "file" else s
        return pafs.LocalFileSystem(), str(Path(local).expanduser().absolute())
    if u.scheme == "s3":
        if not u.netloc:
            raise ValueError(f"{s}: an S3 location needs a bucket (s3://bucket/prefix)")
        return _s3_filesystem(s3_settings()), f"{u.netloc}{u.path}".rstrip("/")
    raise ValueError(f"{s}: unsupported location scheme {u.scheme!r} (local paths and "
                     f"{', '.join(x + '://' for x in REMOTE_SCHEMES)} are)")


def read_bytes(location) -> bytes:
    """The whole content of one file (local or remote). ``FileNotFoundError`` names it."""
    fs, path = open_location(location)
    try:
        with fs.open_input_stream(path) as f:
            return f.read()
    except FileNotFoundError:
        raise FileNotFoundError(f"{location}: no such file") from None
    except OSError as e:
        if "NoSuchKey" in str(e) or "does not exist" in str(e).lower():
            raise FileNotFoundError(f"{location}: no such file") from None
        raise OSError(f"{location}: cannot read it ({e})") from None


def _read_settled(fs, path: str, what: str) -> bytes:
    """The content of a small object that a running render may be replacing (``manifest.json``):
    S3 reads are a HEAD then ranged GETs, which can mix two versions when it is replaced in
    between, so a JSON object is read again until it parses (a few tries)."""
    for attempt in range(5):
        with fs.open_input_stream(path) as f:
            data = f.read()
        if not path.endswith(".json"):
            return data
        try:
            json.loads(data)
            return data
        except ValueError as e:
            if attempt == 4:
                raise ValueError(f"{what}: not valid JSON ({e})") from None
            time.sleep(0.05 * (attempt + 1))
    raise AssertionError("unreachable")


def _exists(fs, path: str) -> bool:
    import pyarrow.fs as pafs  # lazy: pyarrow (0.3 s) for a light module

    return fs.get_file_info(path).type != pafs.FileType.NotFound


def list_shards(location) -> list[str]:
    """The shard files of a dataset location, sorted: those ``manifest.json`` lists if it lists
    any, else ``shards/*.parquet`` (or ``*.parquet`` at the top), or the location itself when it
    is a file. Local locations give local paths, remote ones URIs.
    ``FileNotFoundError`` when there are none."""
    import pyarrow.fs as pafs  # lazy: pyarrow (0.3 s) for a light module

    s = str(location).rstrip("/") or str(location)
    fs, root = open_location(s)
    try:
        info = fs.get_file_info(root)
    except OSError as e:
        raise FileNotFoundError(f"{s}: cannot reach it ({e})") from None
    if info.type == pafs.FileType.File:
        return [s]
    if info.type == pafs.FileType.NotFound and is_remote(s) and "/" in root:
        bucket, gone = root.split("/", 1)[0], False
        with contextlib.suppress(OSError):
            gone = fs.get_file_info(bucket).type == pafs.FileType.NotFound
        if gone:
            raise FileNotFoundError(f"{s}: the bucket {bucket!r} does not exist")
    man = f"{root}/manifest.json"
    if _exists(fs, man):
        shards = listed_shard_files(_read_settled(fs, man, join(s, "manifest.json")))
        if shards:
            return [join(s, f) for f in shards]
    for sub in ("shards", ""):
        d = f"{root}/{sub}".rstrip("/")
        try:
            infos = fs.get_file_info(pafs.FileSelector(d, allow_not_found=True))
        except OSError:
            continue
        names = sorted(i.base_name for i in infos if i.type == pafs.FileType.File
                       and i.base_name.endswith(".parquet") and not i.base_name.startswith("."))
        if names:
            return [join(s, sub, n) if sub else join(s, n) for n in names]
    raise FileNotFoundError(f"{s}: no shards (expected {join(s, 'shards')}/*.parquet)")


def default_cache_dir() -> Path:
    """``$ORGDATA_CACHE_DIR``, else ``$XDG_CACHE_HOME/orgdata/shards`` (``~/.cache/...``)."""
    if os.environ.get("ORGDATA_CACHE_DIR"):
        return Path(os.environ["ORGDATA_CACHE_DIR"]).expanduser()
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache").expanduser()
    return base / "orgdata" / "shards"


class ShardCache:
    """Whole remote shards on local disk, at most ``max_bytes`` in all, least recently used
    evicted first.

    ``path(uri)`` returns a local file holding the shard: a hit touches its modification time
    (the LRU clock); a miss downloads into a temporary file inside the cache folder and renames
    it into place (``os.replace``: a reader never sees a partial shard), then evicts the least
    recently used other shards until the total fits. Safe for concurrent processes (DataLoader
    workers, ranks on one machine): a per-shard ``fcntl`` lock makes one download per shard,
    eviction runs under a cache-wide lock, and a shard evicted while another process holds it
    open stays readable through that handle (POSIX unlink). The shard being returned is never
    evicted, so one shard larger than the limit still works (the limit is then exceeded by it).

    Entries are keyed by the URI and the remote size and modification time, so a shard
    rewritten remotely is fetched again, never served stale.
    """

    def __init__(self, directory=None, max_bytes: int = DEFAULT_CACHE_BYTES):
        self.dir = Path(directory) if directory is not None else default_cache_dir()
        self.max_bytes = int(max_bytes)
        if self.max_bytes < 1:
            raise ValueError(f"cache size must be positive, got {max_bytes}")
        self.downloads = 0  # shards this process downloaded
        self.hits = 0

    def __getstate__(self):
        return {"dir": self.dir, "max_bytes": self.max_bytes, "downloads": 0, "hits": 0}

    def _entry(self, uri: str, size: int, mtime_ns: int) -> Path:
        h = hashlib.blake2b(f"{uri}\0{size}\0{mtime_ns}".encode(), digest_size=12).hexdigest()
        return self.dir / f"{h}-{Path(urlparse(uri).path).name}"

    @contextlib.contextmanager
    def _lock(self, name: str):
        self.dir.mkdir(parents=True, exist_ok=True)
        with open(self.dir / name, "a") as fh:
            fcntl.flock(fh, fcntl.LOCK_EX)
            try:
                yield
            finally:
                fcntl.flock(fh, fcntl.LOCK_UN)

    def path(self, uri: str) -> Path:
        """A local copy of the remote file ``uri`` (downloaded on a miss)."""
        fs, rpath = open_location(uri)
        try:
            info = fs.get_file_info(rpath)
        except OSError as e:
            raise OSError(f"{uri}: cannot reach it ({e})") from None
        if info.size is None:
            raise FileNotFoundError(f"{uri}: no such file")
        mtime = info.mtime_ns or 0
        dst = self._entry(uri, info.size, mtime)
        if self._touch(dst):
            self.hits += 1
            return dst
        with self._lock(f".{dst.name}.lock"):
            if self._touch(dst):  # another process fetched it while we waited
                self.hits += 1
                return dst
            tmp = self.dir / f".{dst.name}.{os.getpid()}.{threading.get_ident()}.part"
            try:
                with fs.open_input_stream(rpath) as src, open(tmp, "wb") as out:
                    while chunk := src.read(8 << 20):
                        out.write(chunk)
                if tmp.stat().st_size != info.size:
                    raise OSError(f"{uri}: downloaded {tmp.stat().st_size} of {info.size} bytes")
                os.replace(tmp, dst)
            except BaseException:
                tmp.unlink(missing_ok=True)
                raise
            self.downloads += 1
        with contextlib.suppress(OSError):
            (self.dir / f".{dst.name}.lock").unlink()
        self.evict(keep=dst)
        return dst

    def open(self, uri: str):
        """:meth:`path` opened for reading (a binary file object). A copy evicted by another
        process between the two steps is fetched again."""
        for attempt in range(3):
            p = self.path(uri)
            try:
                return open(p, "rb")
            except FileNotFoundError:
                if attempt == 2:
                    raise
        raise AssertionError("unreachable")

    @staticmethod
    def _touch(p: Path) -> bool:
        try:
            os.utime(p)
            return True
        except FileNotFoundError:
            return False

    def entries(self) -> list[tuple[float, int, Path]]:
        """``(mtime, bytes, path)`` of every cached shard, least recently used first."""
        out = []
        if not self.dir.is_dir():
            return out
        for p in self.dir.iterdir():  # only our own entries: never another file in that folder
            if not _ENTRY.match(p.name):
                continue
            with contextlib.suppress(FileNotFoundError):
                st = p.stat()
                out.append((st.st_mtime, st.st_size, p))
        return sorted(out)

    def total_bytes(self) -> int:
        return sum(e[1] for e in self.entries())

    def evict(self, keep: Path | None = None) -> int:
        """Remove least recently used shards until the total is within ``max_bytes``; returns
        how many were removed. ``keep`` is never removed."""
        removed = 0
        with self._lock(".evict.lock"):
            ents = self.entries()
            total = sum(e[1] for e in ents)
            for _, size, p in ents:
                if total <= self.max_bytes:
                    break
                if keep is not None and p == keep:
                    continue
                with contextlib.suppress(FileNotFoundError):
                    p.unlink()
                    removed += 1
                total -= size
            # stale temporaries of killed downloads (older than an hour)
            for t in self.dir.glob(".*.part"):
                with contextlib.suppress(FileNotFoundError):
                    if time.time() - t.stat().st_mtime > 3600:
                        t.unlink()
        return removed


#: A view folder older than this (seconds) was left by a killed tool: removed by the next one.
_VIEW_STALE_S = 24 * 3600


def local_view(location, cache: ShardCache | None = None) -> Path:
    """A local dataset folder to read ``location`` through: ``location`` itself when it is a
    local path; for a URI a new folder ``<cache dir>/.views/<name>`` holding its top-level files
    (``manifest.json``, ``plan.json``, ...), its ``logs/`` and, under their own relative paths,
    its shards (:func:`list_shards`) as hard links to whole copies in ``cache`` (so an eviction
    never removes a shard from under a reader; a copy where the cache folder cannot hold links).
    The caller removes the folder (``shutil.rmtree``) when done; views older than a day, left by
    killed tools, are removed here. Tools that read dataset folders thus read object storage
    unchanged; what they write goes elsewhere (the view is not the dataset)."""
    import pyarrow.fs as pafs  # lazy: pyarrow (0.3 s) for a light module

    if not is_remote(str(location)):
        return Path(location)
    loc = str(location).rstrip("/")
    shards = list_shards(loc)  # FileNotFoundError naming the location when it holds none
    cache = cache or ShardCache()
    views = cache.dir / ".views"
    views.mkdir(parents=True, exist_ok=True)
    for old in views.iterdir():
        with contextlib.suppress(OSError):
            if time.time() - old.stat().st_mtime > _VIEW_STALE_S:
                shutil.rmtree(old, ignore_errors=True)
    u = urlparse(loc)
    view = Path(tempfile.mkdtemp(prefix=f"{u.netloc}-{Path(u.path).name or 'root'}-", dir=views))
    try:
        fs, root = open_location(loc)
        for sub in ("", "logs"):
            d = f"{root}/{sub}".rstrip("/")
            for info in fs.get_file_info(pafs.FileSelector(d, allow_not_found=True, recursive=bool(sub))):
                if info.type != pafs.FileType.File:
                    continue
                dst = view / info.path[len(root) + 1:]
                dst.parent.mkdir(parents=True, exist_ok=True)
                dst.write_bytes(_read_settled(fs, info.path, join(loc, info.path[len(root) + 1:])))
        for uri in shards:
            rel = uri[len(loc) + 1:] if uri.startswith(loc + "/") else Path(urlparse(uri).path).name
            dst = view / rel
            dst.parent.mkdir(parents=True, exist_ok=True)
            src = cache.path(uri)
            try:
                os.link(src, dst)
            except OSError:
                shutil.copyfile(src, dst)
    except BaseException:
        shutil.rmtree(view, ignore_errors=True)
        raise
    return view
