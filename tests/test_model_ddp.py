"""DistributedDataParallel on the CPU: real torchrun processes (gloo) on 127.0.0.1.

One global batch of 4 split over 2 processes must train like one process with the same global
batch and seed (the loss is normalised by global counts, batch norm uses global statistics),
and a job killed with SIGKILL and started again must end with the weights of an uninterrupted
job."""
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from _support import DDP_STEPS, train_env

torch = pytest.importorskip("torch")
pytestmark = [pytest.mark.torch, pytest.mark.slow, pytest.mark.usefixtures("one_torch_thread")]

from orgdata.model.distributed import free_port  # noqa: E402
from orgdata.model.train import latest_checkpoint, load_checkpoint, load_config, train  # noqa: E402

STEPS = DDP_STEPS
#: Tolerances of the 2-process losses against 1 process. The arithmetic is the same in another
#: order (half batches, partial sums), so they agree to float rounding at first (step 1: ~1e-7
#: relative); AdamW's first steps (update ≈ lr · sign(g)) then amplify rounding for near-zero
#: gradients, and the two trajectories drift apart slowly (measured: 3e-5 by step 4, ~1e-3 later).
K, RTOL_K = 4, 1e-4
RTOL_RUN = 1e-2


@pytest.fixture(scope="module")
def setup(ddp_reference):
    """conftest's shared DDP data and config (read only: runs write into ``tmp_path``)."""
    return ddp_reference


def _args(root, out):
    return ["train", "--data", str(root / "data"), "--config", str(root / "c.json"), "--out", str(out)]


def _torchrun(root, out, **kw):
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nnodes", "1", "--nproc-per-node", "2",
           "--master-addr", "127.0.0.1", "--master-port", str(free_port()), "-m", "orgdata", *_args(root, out)]
    return subprocess.Popen(cmd, env=train_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, **kw)


def _log(run):
    return [json.loads(x) for x in (run / "log.jsonl").read_text().splitlines()]


@pytest.fixture(scope="module")
def uninterrupted(ddp_reference):
    """`orgdata train --nproc 2` (which launches torchrun) run to the end (conftest)."""
    return ddp_reference / "ddp"


def test_two_processes_train_like_one_with_the_same_global_batch(setup, uninterrupted, tmp_path):
    single = tmp_path / "single"
    train(setup / "data", load_config(setup / "c.json"), single, progress=False)
    ld, ls = _log(uninterrupted), _log(single)
    assert ld[0]["processes"] == 2 and ld[0]["global_batch"] == 4 and ld[0]["batch_per_process"] == 2
    assert ls[0]["processes"] == 1 and ld[0]["train_views"] == ls[0]["train_views"]
    loss_d = np.array([r["loss"] for r in ld if "loss" in r])
    loss_s = np.array([r["loss"] for r in ls if "loss" in r])
    assert len(loss_d) == len(loss_s) == STEPS
    rel = np.abs(loss_d / loss_s - 1)
    assert rel[0] < 1e-6 and rel[:K].max() < RTOL_K and rel.max() < RTOL_RUN, rel
    assert loss_s[-4:].mean() < 0.5 * loss_s[:4].mean()  # it trains at all
    val_d = np.array([r["val/loss"] for r in ld if "val/loss" in r])
    val_s = np.array([r["val/loss"] for r in ls if "val/loss" in r])
    assert len(val_d) == len(val_s) == STEPS // 8
    assert np.abs(val_d / val_s - 1).max() < RTOL_RUN, (val_d, val_s)
    # Rank 0 alone wrote: one log line per step, one checkpoint series.
    assert [r["step"] for r in ld if "loss" in r] == list(range(1, STEPS + 1))
    assert latest_checkpoint(uninterrupted)["step"] == STEPS


def test_sigkill_and_restart_gives_the_uninterrupted_weights(setup, uninterrupted, tmp_path):
    out = tmp_path / "killed"
    p = _torchrun(setup, out, start_new_session=True)
    killed_at = None
    deadline = time.time() + 300
    while time.time() < deadline and p.poll() is None:
        info = latest_checkpoint(out) if (out / "checkpoints" / "latest.json").exists() else None
        if info is not None and info["step"] >= 8:
            os.killpg(p.pid, signal.SIGKILL)  # the whole job: agent and both workers
            killed_at = info["step"]
            break
        time.sleep(0.02)
    p.wait(timeout=60)
    assert killed_at is not None, "the job ended before it could be killed: " + p.stdout.read()
    assert latest_checkpoint(out)["step"] < STEPS
    p = _torchrun(setup, out)  # the same command again
    stdout, _ = p.communicate(timeout=600)
    assert p.returncode == 0, stdout
    resumed = [r for r in _log(out) if r.get("event") == "resume"]
    assert len(resumed) == 1 and resumed[0]["step"] >= 8 and resumed[0]["processes"] == 2
    assert [r["step"] for r in _log(out) if "loss" in r] == list(range(1, STEPS + 1))
    a, _, sa = load_checkpoint(uninterrupted)
    b, _, sb = load_checkpoint(out)
    assert sa == sb == STEPS
    for (k, x), (_, y) in zip(a.state_dict().items(), b.state_dict().items()):
        assert torch.equal(x, y), k


def test_nproc_refuses_a_batch_it_cannot_split_before_launching(setup, tmp_path):
    from click.testing import CliRunner

    from orgdata.cli import main

    r = CliRunner().invoke(main, _args(setup, tmp_path / "x") + ["--nproc", "3"])
    assert r.exit_code == 2 and "global batch size 4 must be a multiple of --nproc 3" in r.output, r.output
    assert not (tmp_path / "x").exists()


def test_the_nproc_launcher_imports_no_torch(setup, tmp_path):
    """`--nproc` reads the config and launches torchrun; the ranks import torch, the launcher
    does not (~2 CPU-s per job). Python's import log of a launcher that stops at its last check
    before torchrun starts, in a process of its own."""
    from _support import imported_modules

    env = dict(train_env(), PYTHONPROFILEIMPORTTIME="1")
    r = subprocess.run([sys.executable, "-m", "orgdata", *_args(setup, tmp_path / "x"), "--nproc", "3"],
                       env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "must be a multiple of --nproc 3" in r.stderr, r.stderr[-2000:]
    mods = imported_modules(r.stderr)
    assert "orgdata.model.config" in mods  # the log is the launcher's
    assert not {m for m in mods if m == "torch" or m.startswith("torch.")}, sorted(mods)[:20]
