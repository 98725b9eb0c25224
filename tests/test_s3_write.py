"""Rendering into object storage (orgdata.dataset.staged) against a real S3-compatible server on
127.0.0.1 (moto's server mode, conftest's s3 fixture): a render killed with SIGKILL mid-run
and resumed, a reader listing and reading the bucket while it runs, validate and the other tools
on s3://, training from the result; S3 failures as setup errors; the bucket's run lock."""
import hashlib
import io
import json
import os
import signal
import socket
import subprocess
import sys
import time

import pyarrow.fs as pafs
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner

from orgdata.cli import main
from orgdata.geometry.shapes import write_procedural_assets

from _support import BUCKET, write_spec  # BUCKET: the bucket of conftest's s3 fixture

OBJECTS = 14
VIEWS = 2


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    """14 procedural objects and a `test` spec whose shards hold 2 objects (7 shards)."""
    d = tmp_path_factory.mktemp("s3write")
    saved = os.environ.get("ORGDATA_CACHE_DIR")
    os.environ["ORGDATA_CACHE_DIR"] = str(d / "shard-cache")  # the tools' views and copies
    write_procedural_assets(d / "assets", OBJECTS, seed=3)
    per_view = 64 * 64 * 3  # pipeline.run's estimate of a 64² view
    write_spec(d / "spec.toml", shard_max_bytes=per_view * VIEWS * 2)
    yield d
    if saved is None:
        os.environ.pop("ORGDATA_CACHE_DIR", None)
    else:
        os.environ["ORGDATA_CACHE_DIR"] = saved


def _render_cmd(work, uri, stage, *more):
    return [sys.executable, "-m", "orgdata", "render", str(work / "assets"), "--out", uri, "--spec",
            str(work / "spec.toml"), "--renderer", "embree", "--quiet", "--stage", str(stage), *more]


def _visible_shards(fs, prefix) -> dict[str, str]:
    """Read every object under shards/ now visible in the bucket: each must be a whole shard
    (a Parquet file that parses, every row readable). ``{key: sha256}``."""
    out = {}
    for info in fs.get_file_info(pafs.FileSelector(f"{prefix}/shards", allow_not_found=True)):
        try:
            with fs.open_input_stream(info.path) as f:
                data = f.read()
        except OSError:  # listed, then replaced between the listing and the read
            continue
        t = pq.read_table(io.BytesIO(data))
        assert t.num_rows in (VIEWS, 2 * VIEWS), f"{info.path}: {t.num_rows} rows"
        assert len(data) == info.size or info.size is None
        out[info.path] = hashlib.sha256(data).hexdigest()
    return out


def _manifest(fs, prefix) -> dict:
    from orgdata.dataset.remote import _read_settled

    try:
        return json.loads(_read_settled(fs, f"{prefix}/manifest.json", "manifest"))
    except (OSError, FileNotFoundError):
        return {}


def _watch(proc, fs, prefix, seen: dict, kill_at: int | None = None) -> dict:
    """Poll the bucket like a reader while ``proc`` runs: read every visible shard (recording
    what it saw in ``seen``) and check the manifest lists only uploaded shards; or, with
    ``kill_at``, SIGKILL its process group once the manifest lists that many shards."""
    deadline = time.time() + 240
    while proc.poll() is None and time.time() < deadline:
        m = _manifest(fs, prefix)
        if kill_at is not None:  # a tight loop on the manifest alone: kill right after a commit
            if len(m.get("shards", [])) >= kill_at:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
                return m
            continue
        for sh in m.get("shards", []):  # the manifest lists only shards already in the bucket
            assert fs.get_file_info(f"{prefix}/{sh['file']}").size == sh["bytes"], sh
        for k, h in _visible_shards(fs, prefix).items():
            seen.setdefault(k, set()).add(h)
    proc.wait(timeout=60)
    return _manifest(fs, prefix)


@pytest.fixture(scope="module")
def rendered(s3, work):  # noqa: F811
    """s3://.../killed: rendered, killed with SIGKILL after its first shards, resumed."""
    uri, prefix = f"s3://{BUCKET}/killed/ds", f"{BUCKET}/killed/ds"
    stage = work / "stage"
    seen: dict = {}
    proc = subprocess.Popen(_render_cmd(work, uri, stage), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            start_new_session=True)
    at_kill = _watch(proc, s3, prefix, seen, kill_at=1)
    assert proc.returncode == -signal.SIGKILL, "the render ended before it could be killed"
    lock_left = s3.get_file_info(f"{prefix}/locks/all.json").type == pafs.FileType.File
    r = subprocess.Popen(_render_cmd(work, uri, stage), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True)
    final = _watch(r, s3, prefix, seen)
    out, err = r.communicate()
    return {"uri": uri, "prefix": prefix, "stage": stage, "at_kill": at_kill, "final": final,
            "seen": seen, "lock_left": lock_left, "rc": r.returncode, "out": out + err}


def test_a_killed_render_resumes_and_readers_never_see_a_partial_shard(s3, rendered):  # noqa: F811
    prefix, final = rendered["prefix"], rendered["final"]
    assert rendered["rc"] == 0, rendered["out"]
    # killed after its first shards: the resume took over the dead run's lock and did the rest
    assert 1 <= len(rendered["at_kill"]["shards"]) < 7 and rendered["lock_left"]
    # said once, although the staging folder's copy of the lock was taken over too
    assert rendered["out"].count("took over the lock of a run that is gone") == 1, rendered["out"]
    assert final["complete"] and len(final["shards"]) == 7 and final["objects_done_count"] == OBJECTS
    # every object a reader ever saw under a shard key is the committed shard (never a part)
    committed = {f"{prefix}/{sh['file']}": sh["sha256"] for sh in final["shards"]}
    assert set(rendered["seen"]) <= set(committed)
    assert all(h == {committed[k]} for k, h in rendered["seen"].items()), rendered["seen"]
    assert _visible_shards(s3, prefix) == committed
    # nothing left behind: no lock in the bucket, no shard in the staging folder
    assert not s3.get_file_info(pafs.FileSelector(f"{prefix}/locks", allow_not_found=True))
    assert not list((rendered["stage"] / "shards").glob("*"))


def test_s3_rows_equal_a_local_render_and_validate_passes(s3, rendered, work, tmp_path):  # noqa: F811
    from orgdata.dataset.remote import local_view

    local = tmp_path / "local"
    r = subprocess.run(_render_cmd(work, str(local), "x")[:-2], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
    view = local_view(rendered["uri"], cache=None)
    try:
        cols = ["object_id", "view", "rgb_png", "labels_exr"]
        got = {(x["object_id"], x["view"]): x for p in sorted((view / "shards").glob("*.parquet"))
               for x in pq.read_table(p).select([c for c in cols if c in pq.read_schema(p).names]).to_pylist()}
        want = {(x["object_id"], x["view"]): x for p in sorted((local / "shards").glob("*.parquet"))
                for x in pq.read_table(p).select([c for c in cols if c in pq.read_schema(p).names]).to_pylist()}
        assert len(got) == OBJECTS * VIEWS and got == want
    finally:
        import shutil

        shutil.rmtree(view)
    r = CliRunner().invoke(main, ["validate", rendered["uri"], "--quiet"])
    assert r.exit_code == 0, r.output


def test_a_resume_without_the_staging_folder_starts_from_the_bucket(rendered, work, tmp_path):
    r = subprocess.run(_render_cmd(work, rendered["uri"], tmp_path / "other-host"), capture_output=True,
                       text=True)
    assert r.returncode == 0, r.stdout + r.stderr
    assert [ln.split()[-1] for ln in r.stdout.splitlines() if "already done" in ln] == [str(OBJECTS)], r.stdout
    assert [ln.split()[-1] for ln in r.stdout.splitlines() if "rendered now" in ln] == ["0"], r.stdout
    # another spec into the same bucket prefix is refused, naming the URI
    r = subprocess.run(_render_cmd(work, rendered["uri"], tmp_path / "third", "--seed", "5"),
                       capture_output=True, text=True)
    assert r.returncode == 2 and f"{rendered['uri']} already holds a dataset made differently" in r.stderr, r.stderr


def test_tools_read_s3(rendered, tmp_path):
    uri = rendered["uri"]
    cli = CliRunner()
    r = cli.invoke(main, ["stats", uri])
    assert r.exit_code == 2 and "--out-dir" in r.output
    r = cli.invoke(main, ["stats", uri, "--out-dir", str(tmp_path / "st"), "--no-plots", "--json"])
    assert r.exit_code == 0 and json.loads(r.output[r.output.index("{"):])["views"] == OBJECTS * VIEWS, r.output
    r = cli.invoke(main, ["qc", uri, "--out", str(tmp_path / "qc.parquet"), "--quiet"])
    assert r.exit_code == 0 and pq.read_table(tmp_path / "qc.parquet").num_rows == OBJECTS * VIEWS, r.output
    r = cli.invoke(main, ["merge", uri])
    assert r.exit_code == 0 and f"merge of {uri}" in r.output and "dataset complete" in r.output, r.output
    first = cli.invoke(main, ["ls", uri]).output.split()[-1]
    r = cli.invoke(main, ["export", uri, "--row", first, "--out", str(tmp_path / "row")])
    assert r.exit_code == 0 and any((tmp_path / "row").iterdir()), r.output
    r = cli.invoke(main, ["validate", f"s3://{BUCKET}/no/such"])
    assert r.exit_code == 2 and f"s3://{BUCKET}/no/such: no shards" in r.output
    # every view folder was removed when its command ended
    from orgdata.dataset.remote import default_cache_dir

    assert not list((default_cache_dir() / ".views").glob("*"))


@pytest.mark.torch
@pytest.mark.usefixtures("one_torch_thread")
def test_train_and_predict_from_the_rendered_bucket(rendered, tmp_path):
    pytest.importorskip("torch")
    from orgdata.model.train import load_config, train

    cfg = load_config("tiny", steps=2, batch_size=2, size=32, log_every=1, val_every=2, val_batches=1,
                      ckpt_every=2, seed=1, device="cpu", workers=0, cache_dir=str(tmp_path / "cache"))
    train(rendered["uri"], cfg, tmp_path / "run", progress=False)
    r = CliRunner().invoke(main, ["predict", "--checkpoint", str(tmp_path / "run"), "--dataset",
                                  rendered["uri"], "--split", "all", "--limit", "2", "--out", str(tmp_path / "pred"),
                                  "--quiet", "--device", "cpu"])
    assert r.exit_code == 0, r.output
    assert "2 ok" in r.output


def test_object_storage_failures_are_setup_errors(s3, work, tmp_path):  # noqa: F811
    stage = tmp_path / "stage"
    r = subprocess.run(_render_cmd(work, "s3://no-such-bucket-x/ds", stage), capture_output=True, text=True)
    assert r.returncode == 2, r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert lines == ["Error: s3://no-such-bucket-x/ds: the bucket 'no-such-bucket-x' does not exist "
                     "(while trying to reach the bucket)"], r.stderr
    assert not list(stage.rglob("*.fail.json"))
    with socket.socket() as sk:  # a port nobody listens on
        sk.bind(("127.0.0.1", 0))
        port = sk.getsockname()[1]
    t = time.time()
    r = subprocess.run(_render_cmd(work, f"s3://{BUCKET}/down", stage), capture_output=True, text=True,
                       env=dict(os.environ, AWS_ENDPOINT_URL=f"http://127.0.0.1:{port}"))
    assert r.returncode == 2 and "cannot reach the bucket" in r.stderr and time.time() - t < 60, r.stderr
    r = subprocess.run(_render_cmd(work, str(tmp_path / "local"), stage), capture_output=True, text=True)
    assert r.returncode == 2 and "--stage goes with an s3:// --out" in r.stderr, r.stderr


def test_a_live_lock_in_the_bucket_refuses_and_a_stale_one_breaks(s3, work, tmp_path):  # noqa: F811
    prefix = f"{BUCKET}/locked/ds"
    holder = {"host": "node-7", "pid": 4242, "process_start": 1.0, "started": "2026-01-01T00:00:00Z",
              "heartbeat": time.time(), "slice": None, "command": "orgdata render ...", "slurm_job": ""}
    with s3.open_output_stream(f"{prefix}/locks/all.json") as f:
        f.write(json.dumps(holder).encode())
    cmd = _render_cmd(work, f"s3://{prefix}", tmp_path / "stage", "--limit", "2")
    r = subprocess.run(cmd, capture_output=True, text=True)
    assert r.returncode == 2 and "pid 4242 on node-7" in r.stderr and f"s3://{prefix}" in r.stderr, r.stderr
    assert _manifest(s3, prefix).get("shards", []) == []
    with s3.open_output_stream(f"{prefix}/locks/all.json") as f:  # its node died an hour ago
        f.write(json.dumps({**holder, "heartbeat": time.time() - 3600}).encode())
    r = subprocess.run(cmd, capture_output=True, text=True)
    assert r.returncode == 2 and "--break-lock" in r.stderr, r.stderr
    # two runs with staging folders of their own (as on two hosts) break it at the same moment:
    # one deletes it (If-Match) and creates its own (If-None-Match); no object is rendered twice
    procs = [subprocess.Popen(_render_cmd(work, f"s3://{prefix}", tmp_path / f"stage-{i}", "--limit", "2",
                                          "--break-lock"), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True) for i in range(2)]
    outs = [p.communicate(timeout=240) for p in procs]
    rcs = [p.returncode for p in procs]
    assert 0 in rcs and set(rcs) <= {0, 2}, outs
    assert sum("broke the lock of pid 4242 on node-7" in err for _, err in outs) == 1, outs
    now = [int(ln.split()[-1]) for out, _ in outs for ln in out.splitlines() if "rendered now" in ln]
    assert sum(now) == 2, outs
    assert _manifest(s3, prefix)["complete"]


def test_a_staged_shard_changed_before_its_upload_is_never_uploaded(s3, work, tmp_path):  # noqa: F811
    """A shard closed in the staging folder whose file changed before the upload (a run killed
    between commit and upload, a bad disk): the next run sets it aside and renders it again."""
    from orgdata.dataset.staged import StagedStore

    prefix, stage = f"{BUCKET}/damaged/ds", tmp_path / "stage"
    cmd = _render_cmd(work, f"s3://{prefix}", stage, "--limit", "2")
    assert subprocess.run(cmd, capture_output=True).returncode == 0
    first = _manifest(s3, prefix)["shards"][0]
    # as if killed after the local commit: the shard back in staging, not in the bucket's manifest
    st = StagedStore(f"s3://{prefix}", stage)
    st.bucket.download(first["file"], stage / first["file"])
    st.bucket.put_json("manifest.json", {**_manifest(s3, prefix), "shards": []})
    st.bucket.delete(first["file"])
    with open(stage / first["file"], "r+b") as f:  # one flipped byte
        f.seek(100)
        b = f.read(1)
        f.seek(100)
        f.write(bytes([b[0] ^ 0xFF]))
    r = subprocess.run(cmd, capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "does not match its recorded sha256: its objects are rendered again" in r.stderr, r.stderr
    final = _manifest(s3, prefix)
    assert final["complete"] and final["shards"][0]["sha256"] == first["sha256"]
    assert list((stage / "damaged").glob("shard-00000.parquet.*"))


def test_two_slices_on_two_staging_folders_publish_into_one_manifest(s3, work, tmp_path, monkeypatch):  # noqa: F811
    """`orgdata plan` into the bucket, then slices started at the same moment (as on two hosts):
    each publishes its shards into the one manifest with conditional writes, and neither undoes
    the other's entries."""
    import tempfile

    uri, prefix = f"s3://{BUCKET}/sliced/ds", f"{BUCKET}/sliced/ds"
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))  # plan's default staging folder
    r = CliRunner().invoke(main, ["plan", str(work / "assets"), "--out", uri, "--spec", str(work / "spec.toml"),
                                  "--renderer", "embree", "--limit", "8", "--num-slices", "2"])
    assert r.exit_code == 0 and f"plan written to {uri}/plan.json" in r.output, r.output
    assert _manifest(s3, prefix)["num_shards"] == 4 and list((tmp_path / "orgdata-stage").iterdir())
    procs = [subprocess.Popen(_render_cmd(work, uri, tmp_path / f"stage-{i}", "--limit", "8",
                                          "--slice-index", str(i), "--num-slices", "2"), stdout=subprocess.PIPE,
                              stderr=subprocess.STDOUT, text=True) for i in range(2)]
    outs = [p.communicate(timeout=240)[0] for p in procs]
    assert [p.returncode for p in procs] == [0, 0], outs
    m = _manifest(s3, prefix)
    assert [sh["index"] for sh in m["shards"]] == list(range(4)) and m["complete"], m
    assert m["objects_done_count"] == 8 and not m["failures"]
    assert all(0 <= i < len(m["executions"]) for sh in m["shards"] for i in sh["executions"])


def test_refused_credentials_are_one_line_naming_the_location():
    """The error mapping of every bucket call, on the client's own stubbed responses (moto's
    server accepts any credentials)."""
    from botocore.stub import Stubber

    from orgdata.dataset.staged import Bucket, Conflict, RemoteUnavailable

    b = Bucket(f"s3://{BUCKET}/creds/ds")
    with Stubber(b.client) as st:
        st.add_client_error("head_bucket", service_error_code="403", http_status_code=403)
        st.add_client_error("put_object", service_error_code="InvalidAccessKeyId", http_status_code=403,
                            service_message="The AWS Access Key Id you provided does not exist.")
        st.add_client_error("put_object", service_error_code="PreconditionFailed", http_status_code=412)
        with pytest.raises(RemoteUnavailable, match=rf"^s3://{BUCKET}/creds/ds: access denied \(403\) "
                                                    r"while trying to reach the bucket; check the AWS credentials"):
            b.check()
        with pytest.raises(RemoteUnavailable, match=r"access denied \(InvalidAccessKeyId\) while trying "
                                                    rf"to write s3://{BUCKET}/creds/ds/locks/all.json"):
            b.put_bytes("locks/all.json", b"{}", if_none_match=True)
        with pytest.raises(Conflict):
            b.put_bytes("locks/all.json", b"{}", if_none_match=True)


def test_a_full_staging_folder_is_a_setup_error_and_the_rerun_completes(s3, work, tmp_path):  # noqa: F811
    """The full-disk rule of a local render, on the staging folder: exit 2 naming it, nothing
    recorded against any object, the rerun with space completes."""
    import resource

    from test_disk_full import _remount, small_fs

    stage, prefix = tmp_path / "stage", f"{BUCKET}/full/ds"
    cmd = _render_cmd(work, f"s3://{prefix}", stage, "--limit", "4")
    with small_fs(stage, "160k") as mounted:
        pre = None
        if not mounted:  # no tmpfs without root: the same failure from a file-size limit
            def pre():
                resource.setrlimit(resource.RLIMIT_FSIZE, (40_000, 40_000))
        r = subprocess.run(cmd, capture_output=True, text=True, preexec_fn=pre)
        assert r.returncode == 2 and str(stage) in r.stderr, r.stdout + r.stderr
        assert not list(stage.rglob("*.fail.json")) and not _manifest(s3, prefix).get("failures")
        if mounted:
            _remount(stage, "size=64m")
        r = subprocess.run(cmd, capture_output=True, text=True)
        assert r.returncode == 0, r.stdout + r.stderr
    m = _manifest(s3, prefix)
    assert m["complete"] and m["objects_done_count"] == 4 and not m["failures"]


def test_a_staging_folder_serves_one_destination(rendered, work):
    r = subprocess.run(_render_cmd(work, f"s3://{BUCKET}/elsewhere/ds", rendered["stage"]),
                       capture_output=True, text=True)
    assert r.returncode == 2 and (f"the staging folder {rendered['stage']} belongs to {rendered['uri']}, "
                                  f"not s3://{BUCKET}/elsewhere/ds") in r.stderr, r.stderr
    r = CliRunner().invoke(main, ["validate", "s3://no-such-bucket-y/ds"])
    assert r.exit_code == 2 and "s3://no-such-bucket-y/ds: the bucket 'no-such-bucket-y' does not exist" in r.output
