"""A full disk, a read-only folder and a file-size limit stop `orgdata render` like a setup
error: exit 2, one message naming the path and the free space, no object recorded as failed;
the rerun with space completes with the rows of an undisturbed run, without --retry-failed.

The small filesystem is a real tmpfs when this machine allows mounting (root in CI); without
that the same failure comes from `ulimit -f` (EFBIG) in the render process, so the test never
skips."""
from __future__ import annotations

import contextlib
import json
import os
import resource
import subprocess
import sys
from pathlib import Path

import pytest
from _shards import shard_rows

from orgdata.geometry.shapes import write_procedural_assets

N_OBJECTS = 6


def _mount(path: Path, opts: str) -> bool:
    path.mkdir(parents=True, exist_ok=True)
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", opts, "tmpfs", str(path)], capture_output=True)
    return r.returncode == 0


def _remount(path: Path, opts: str) -> None:
    subprocess.run(["mount", "-o", f"remount,{opts}", str(path)], check=True, capture_output=True)


@contextlib.contextmanager
def small_fs(path: Path, size: str):
    """A tmpfs of ``size`` at ``path`` (yields True), or nothing mounted (yields False)."""
    ok = os.geteuid() == 0 and _mount(path, f"size={size}")
    try:
        yield ok
    finally:
        if ok:
            subprocess.run(["umount", "-l", str(path)], capture_output=True)


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    d = tmp_path_factory.mktemp("diskfull")
    write_procedural_assets(d / "in", N_OBJECTS, seed=7)
    return d


def _cmd(work, out, renderer="embree"):
    return [sys.executable, "-m", "orgdata", "render", str(work / "in"), "--out", str(out),
            "--spec", "test", "--renderer", renderer, "--workers", "2", "--quiet"]


def _rows(root: Path) -> dict:
    return shard_rows(root, ["labels_exr", "rgb_png", "R"])


@pytest.fixture(scope="module")
def reference(work):
    out = work / "ref"
    r = subprocess.run(_cmd(work, out), capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    return _rows(out)


def _file_limit(nbytes: int):
    return lambda: resource.setrlimit(resource.RLIMIT_FSIZE, (nbytes, nbytes))


def _assert_setup_stop(r, out: Path, words: tuple[str, ...]) -> None:
    assert r.returncode == 2, (r.returncode, r.stderr)
    assert "Traceback" not in r.stderr, r.stderr
    assert any(w in r.stderr for w in words), r.stderr
    assert "free" in r.stderr and str(out) in r.stderr, r.stderr
    m = json.loads((out / "manifest.json").read_text()) if (out / "manifest.json").exists() else {}
    assert not m.get("failures"), m.get("failures")
    staging = out / "staging"
    assert not list(staging.glob("*.fail.json")) if staging.is_dir() else True
    assert not list(staging.glob("*.run.json")) if staging.is_dir() else True


def test_full_output_disk_stops_with_exit_2_and_resumes_identically(work, reference, tmp_path):
    mnt = tmp_path / "mnt"
    with small_fs(mnt, "120k") as mounted:
        out = mnt / "ds"
        if mounted:  # a full filesystem: ENOSPC
            r = subprocess.run(_cmd(work, out), capture_output=True, text=True, timeout=300)
            _assert_setup_stop(r, out, ("No space left on device",))
            assert "warning" in r.stderr and "free" in r.stderr  # the free-space estimate said so first
            _remount(mnt, "size=64m")
        else:  # no mounting here: a file-size limit gives EFBIG on the first shard
            r = subprocess.run(_cmd(work, out), capture_output=True, text=True, timeout=300,
                               preexec_fn=_file_limit(100_000))
            _assert_setup_stop(r, out, ("File too large",))
        again = subprocess.run(_cmd(work, out), capture_output=True, text=True, timeout=300)
        assert again.returncode == 0, again.stderr
        assert _rows(out) == reference
        m = json.loads((out / "manifest.json").read_text())
        assert m["complete"] and not m["failures"] and m["objects_done_count"] == N_OBJECTS


def test_file_size_limit_is_the_environment_not_the_object(work, reference, tmp_path):
    out = tmp_path / "ds"
    r = subprocess.run(_cmd(work, out), capture_output=True, text=True, timeout=300,
                       preexec_fn=_file_limit(40_000))  # below the shard (~75 KB), above the rest
    _assert_setup_stop(r, out, ("File too large",))
    assert "ulimit -f" in r.stderr
    again = subprocess.run(_cmd(work, out), capture_output=True, text=True, timeout=300)
    assert again.returncode == 0, again.stderr
    assert _rows(out) == reference


def test_read_only_output_is_a_setup_error(work, tmp_path):
    mnt = tmp_path / "ro"
    with small_fs(mnt, "8m") as mounted:
        out = mnt / "ds"
        if mounted:
            out.mkdir()
            _remount(mnt, "ro")
            words = ("Read-only file system",)
        else:  # not root: a folder without write permission
            out.mkdir()
            out.chmod(0o500)
            words = ("Permission denied",)
        try:
            r = subprocess.run(_cmd(work, out), capture_output=True, text=True, timeout=300)
        finally:
            if not mounted:
                out.chmod(0o700)
        assert r.returncode == 2, r.stderr
        assert any(w in r.stderr for w in words) and str(out) in r.stderr and "free" in r.stderr, r.stderr
        # the library's words arrive as the CLI's, through the worker
        assert "use another --out or TMPDIR" in r.stderr and "(no --retry-failed needed)" in r.stderr, r.stderr
        assert "Traceback" not in r.stderr


@pytest.mark.blender
def test_full_temp_folder_under_blender_records_no_failure(work, tmp_path):
    """Blender writes each view into its scratch folder under TMPDIR before it is read back; a
    TMPDIR that fills up is not the object's fault (Blender's own error carries no errno)."""
    pytest.importorskip("bpy")
    mnt = tmp_path / "tmp"
    out = tmp_path / "ds"
    # room to start (Python's tempfile checks TMPDIR with a tiny write), not for a view's EXR
    with small_fs(mnt, "12k") as mounted:
        if not mounted:
            r = subprocess.run(_cmd(work, out, "blender"), capture_output=True, text=True, timeout=300,
                               preexec_fn=_file_limit(8_000))  # EFBIG on Blender's own EXR
        else:
            r = subprocess.run(_cmd(work, out, "blender"), capture_output=True, text=True, timeout=300,
                               env={**os.environ, "TMPDIR": str(mnt)})
        _assert_setup_stop(r, out, ("No space left on device", "File too large"))
        if mounted:
            assert str(mnt) in r.stderr
        again = subprocess.run(_cmd(work, out, "blender"), capture_output=True, text=True, timeout=300)
        assert again.returncode == 0, again.stderr
        m = json.loads((out / "manifest.json").read_text())
        assert m["complete"] and not m["failures"] and m["objects_done_count"] == N_OBJECTS
