"""Reading datasets from object storage (orgdata.dataset.remote) against a real S3-compatible
server on 127.0.0.1 (moto's server mode): endpoint settings from the AWS environment, shard
listing, the bounded local shard cache (LRU, one download per shard across processes) and
`orgdata train --data s3://...` giving the weights of training from the local copy."""
import hashlib
import json
import os
import subprocess
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import pytest

from orgdata.dataset import remote

pytest.importorskip("moto.server")

from _support import BUCKET  # noqa: E402  (the bucket of conftest's s3 fixture)


def _upload(fs, local: Path, prefix: str) -> str:
    import pyarrow.fs as pafs

    pafs.copy_files(str(local), f"{BUCKET}/{prefix}", source_filesystem=pafs.LocalFileSystem(),
                    destination_filesystem=fs)
    return f"s3://{BUCKET}/{prefix}"


@pytest.fixture(scope="module")
def s3_dataset(s3, embree_dataset):
    return _upload(s3, embree_dataset, "datasets/embree")


def test_endpoint_comes_from_the_standard_aws_settings(tmp_path):
    cfg = tmp_path / "config"
    cfg.write_text("[default]\nendpoint_url = http://config-host:9000\n\n"
                   "[profile lab]\nendpoint_url = https://lab.example:8443\nregion = eu-west-1\n")
    base = {"AWS_CONFIG_FILE": str(cfg)}
    assert remote.s3_settings(base) == remote.S3Settings("config-host:9000", "http", None)
    assert remote.s3_settings({**base, "AWS_PROFILE": "lab"}).endpoint == "lab.example:8443"
    both = {**base, "AWS_ENDPOINT_URL": "http://general:1", "AWS_ENDPOINT_URL_S3": "http://s3only:2",
            "AWS_REGION": "ap-south-1"}
    assert remote.s3_settings(both) == remote.S3Settings("s3only:2", "http", "ap-south-1")
    assert remote.s3_settings({**base, "AWS_ENDPOINT_URL": "http://general:1"}).endpoint == "general:1"
    assert remote.s3_settings({**both, "AWS_IGNORE_CONFIGURED_ENDPOINT_URLS": "true"}).endpoint is None
    assert remote.s3_settings({"AWS_CONFIG_FILE": str(tmp_path / "none")}) == remote.S3Settings(None, "https", None)
    with pytest.raises(ValueError, match="ftp://x"):
        remote.s3_settings({"AWS_ENDPOINT_URL": "ftp://x"})
    with pytest.raises(ValueError, match="unsupported location scheme 'gs'"):
        remote.open_location("gs://bucket/ds")


def test_lists_the_same_shards_as_the_local_copy(s3, s3_dataset, embree_dataset):
    from orgdata.model.data import shard_paths

    local = shard_paths(embree_dataset)
    got = shard_paths(s3_dataset)
    assert [u.rsplit("/", 1)[-1] for u in got] == [p.name for p in local] and all(
        u.startswith(s3_dataset + "/") for u in got)
    # without a manifest: the shards/ listing
    bare = _upload(s3, embree_dataset / "shards", "bare/shards")
    assert [u.rsplit("/", 1)[-1] for u in shard_paths(bare.rsplit("/", 1)[0])] == [p.name for p in local]
    with pytest.raises(FileNotFoundError, match=f"s3://{BUCKET}/nothing-here: no shards"):
        shard_paths(f"s3://{BUCKET}/nothing-here")


def _sha(p) -> str:
    return hashlib.sha256(Path(p).read_bytes()).hexdigest()


def _fetch(args):
    cache_dir, uri = args
    c = remote.ShardCache(cache_dir, 1 << 30)
    p = c.path(uri)
    return c.downloads, _sha(p)


def test_cache_downloads_each_shard_once_across_processes_and_evicts_lru(s3, tmp_path):
    blobs = {k: os.urandom(300_000) for k in "abcd"}
    for k, b in blobs.items():
        with s3.open_output_stream(f"{BUCKET}/cache/{k}.parquet") as f:
            f.write(b)
    uri = {k: f"s3://{BUCKET}/cache/{k}.parquet" for k in blobs}
    want = {k: hashlib.sha256(b).hexdigest() for k, b in blobs.items()}
    # four processes at once on a cold cache: one download, everyone gets the whole file
    with ProcessPoolExecutor(4) as ex:
        got = list(ex.map(_fetch, [(tmp_path / "shared", uri["a"])] * 4))
    assert sum(d for d, _ in got) == 1 and {h for _, h in got} == {want["a"]}
    assert not list((tmp_path / "shared").glob(".*.part"))  # no temporary left behind
    # LRU under a 3⅓-shard limit: a, b, c fetched, a used again, d fetched → b goes first
    c = remote.ShardCache(tmp_path / "lru", max_bytes=1_000_000)
    (tmp_path / "lru").mkdir()
    (tmp_path / "lru" / "notes.txt").write_bytes(b"n" * 2_000_000)  # not the cache's: never touched
    for k in "abc":
        c.path(uri[k])
        os.utime(c.path(uri[k]), (0, 1e9 + ord(k)))  # distinct, ordered LRU clocks
    pa = c.path(uri["a"])  # a hit: now the most recently used
    assert c.downloads == 3 and c.hits == 4
    c.path(uri["d"])
    names = sorted(p.name.split("-", 1)[1] for _, _, p in c.entries())
    assert names == ["a.parquet", "c.parquet", "d.parquet"] and c.total_bytes() <= 1_000_000
    assert _sha(pa) == want["a"]
    assert (tmp_path / "lru" / "notes.txt").stat().st_size == 2_000_000
    # a shard rewritten remotely is fetched again, never served stale
    with s3.open_output_stream(f"{BUCKET}/cache/a.parquet") as f:
        f.write(b"x" * 1000)
    assert Path(c.path(uri["a"])).read_bytes() == b"x" * 1000
    # a file larger than the whole cache still works (it alone stays)
    tiny = remote.ShardCache(tmp_path / "tiny", max_bytes=1000)
    assert _sha(tiny.path(uri["b"])) == want["b"] and len(tiny.entries()) == 1


CONFIG = {"base": "tiny", "steps": 3, "batch_size": 2, "size": 32, "log_every": 1, "val_every": 3,
          "val_batches": 1, "ckpt_every": 3, "seed": 4, "device": "cpu"}


def _weights(run) -> str:
    from orgdata.model.train import load_checkpoint

    net, _, step = load_checkpoint(run)
    h = hashlib.sha256()
    for k, v in net.state_dict().items():
        h.update(k.encode() + v.numpy().tobytes())
    return f"{step}:{h.hexdigest()}"


@pytest.mark.torch
@pytest.mark.usefixtures("one_torch_thread")
def test_train_from_s3_gives_the_weights_of_the_local_copy(s3, s3_dataset, embree_dataset, tmp_path):
    pytest.importorskip("torch")
    from orgdata.model.train import load_config, train

    cache = tmp_path / "cache"
    # the map-style loader in this process
    cfg = load_config("tiny", **{k: v for k, v in CONFIG.items() if k != "base"}, workers=0,
                      cache_dir=str(cache))
    train(embree_dataset, cfg, tmp_path / "local-map", progress=False)
    train(s3_dataset, cfg, tmp_path / "s3-map", progress=False)
    assert _weights(tmp_path / "s3-map") == _weights(tmp_path / "local-map")
    shards = sorted(p.name.split("-", 1)[1] for p in cache.glob("*.parquet"))
    assert shards == sorted(p.name for p in (embree_dataset / "shards").glob("*.parquet"))
    assert json.loads((tmp_path / "s3-map" / "config.json").read_text())["data"] == s3_dataset
    # the streaming loader, two DataLoader workers: here from the local copy, from S3 through
    # the CLI in another process (the AWS environment is all it is given)
    stream = {**CONFIG, "loader": "stream", "workers": 2, "shuffle_buffer": 3, "cache_dir": str(tmp_path / "c2")}
    (tmp_path / "c.json").write_text(json.dumps(stream))
    train(embree_dataset, load_config(tmp_path / "c.json"), tmp_path / "local-stream", progress=False)
    r = subprocess.run([sys.executable, "-m", "orgdata", "train", "--data", s3_dataset, "--config",
                        str(tmp_path / "c.json"), "--out", str(tmp_path / "s3-stream")],
                       env=dict(os.environ, OMP_NUM_THREADS="1"), capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    assert _weights(tmp_path / "s3-stream") == _weights(tmp_path / "local-stream")
    assert _weights(tmp_path / "s3-stream") != _weights(tmp_path / "s3-map")


@pytest.mark.torch
def test_train_names_a_missing_remote_dataset(s3, tmp_path):
    pytest.importorskip("torch")
    from click.testing import CliRunner

    from orgdata.cli import main

    r = CliRunner().invoke(main, ["train", "--data", f"s3://{BUCKET}/no/such", "--config", "tiny",
                                  "--out", str(tmp_path / "run")])
    assert r.exit_code == 2 and f"s3://{BUCKET}/no/such: no shards" in r.output, r.output
    assert not (tmp_path / "run").exists()


def test_train_refuses_a_missing_local_dataset_as_a_usage_error(tmp_path):
    from click.testing import CliRunner

    from orgdata.cli import main

    r = CliRunner().invoke(main, ["train", "--data", str(tmp_path / "nope"), "--config", "tiny",
                                  "--out", str(tmp_path / "run")])
    assert r.exit_code == 2 and f"{tmp_path / 'nope'}: no such dataset directory" in r.output, r.output
    assert not (tmp_path / "run").exists()
