"""`orgdata train` on a stop signal: checkpoint at the step in progress, exit 128 + signal with
one line, and the resumed run ends with exactly the weights of an uninterrupted run (one
process with DataLoader workers; two DDP processes launched by `--nproc 2`, signalled as a
terminal or Slurm signals a whole job)."""
import json
import os
import signal
import subprocess
import sys
import time

import psutil
import pytest
from _support import DDP_STEPS, train_env

torch = pytest.importorskip("torch")
pytestmark = [pytest.mark.torch, pytest.mark.usefixtures("one_torch_thread")]

from orgdata.model._testdata import write_shards  # noqa: E402
from orgdata.model.train import latest_checkpoint, load_checkpoint, load_config, train  # noqa: E402

STEPS = 16
CONFIG = {"base": "tiny", "steps": STEPS, "batch_size": 4, "size": 32, "workers": 1, "log_every": 1,
          "val_every": 12, "val_batches": 1, "ckpt_every": 8, "seed": 5, "device": "cpu", "lr": 1e-3}


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("train-signals")
    write_shards(root / "data", [f"s-{i}" for i in range(8)], views=2, size=32, row_group_size=4)
    (root / "c.json").write_text(json.dumps(CONFIG))
    return root


def _cmd(root, out, config="c.json", *extra):
    return [sys.executable, "-m", "orgdata", "train", "--data", str(root / "data"), "--config",
            str(root / config), "--out", str(out), *extra]


def _logged_step(out) -> int:
    try:
        lines = (out / "log.jsonl").read_text().splitlines()
        return max((json.loads(x).get("step", 0) for x in lines if x.strip()), default=0)
    except (OSError, ValueError):
        return 0


def _interrupt(cmd, out, sig, at_step: int):
    """Start ``cmd`` in its own session, send ``sig`` to the whole session once ``at_step`` is
    logged; returns (exit status, stderr, processes seen)."""
    p = subprocess.Popen(cmd, env=train_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         start_new_session=True)
    seen = {}
    deadline = time.time() + 300
    while _logged_step(out) < at_step:
        assert p.poll() is None and time.time() < deadline, p.communicate()
        with __import__("contextlib").suppress(psutil.Error):
            for c in psutil.Process(p.pid).children(recursive=True):
                seen.setdefault(c.pid, c)
        time.sleep(0.01)
    os.killpg(p.pid, sig)  # every process of the job, as Ctrl-C or Slurm would
    _, err = p.communicate(timeout=120)
    return p.returncode, err, list(seen.values())


def _same_weights(a, b):
    na, _, sa = load_checkpoint(a)
    nb, _, sb = load_checkpoint(b)
    assert sa == sb == STEPS
    for (k, x), (_, y) in zip(na.state_dict().items(), nb.state_dict().items()):
        assert torch.equal(x, y), k


def _gone(p):
    try:
        return not p.is_running() or p.status() == psutil.STATUS_ZOMBIE
    except psutil.Error:
        return True


@pytest.fixture(scope="module")
def single_ref(setup):
    ref = setup / "single-ref"
    train(setup / "data", load_config(setup / "c.json"), ref, progress=False)
    return ref


@pytest.mark.parametrize("sig", [signal.SIGUSR1])  # (SIGTERM: the DDP test below)
def test_single_process_checkpoints_on_signal_and_resumes_exactly(setup, single_ref, tmp_path, sig):
    ref = single_ref
    out = tmp_path / "run"
    rc, err, seen = _interrupt(_cmd(setup, out), out, sig, at_step=3)
    assert rc == 128 + sig, err
    assert "Traceback" not in err, err
    line = [ln for ln in err.splitlines() if "stopped by" in ln]
    assert len(line) == 1 and signal.Signals(sig).name in line[0] and "resume with: orgdata train" in line[0]
    step = latest_checkpoint(out)["step"]
    assert 3 <= step < STEPS and f"at step {step} of {STEPS}" in line[0]  # not only the periodic one
    assert all(_gone(p) for p in seen), [p.pid for p in seen if not _gone(p)]  # DataLoader workers too
    r = subprocess.run(_cmd(setup, out), env=train_env(), capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    _same_weights(ref, out)
    log = [json.loads(x) for x in (out / "log.jsonl").read_text().splitlines()]
    assert [x["step"] for x in log if "loss" in x] == list(range(1, STEPS + 1))


@pytest.mark.slow
def test_ddp_nproc_2_checkpoints_on_sigterm_and_resumes_exactly(ddp_reference, tmp_path):
    # conftest's uninterrupted `--nproc 2` job, on its data and config (the same STEPS)
    ref = ddp_reference / "ddp"
    assert DDP_STEPS == STEPS
    out = tmp_path / "run"
    cmd = _cmd(ddp_reference, out, "c.json", "--nproc", "2")
    rc, err, seen = _interrupt(cmd, out, signal.SIGTERM, at_step=5)
    assert rc == 143, err
    line = [ln for ln in err.splitlines() if "stopped by" in ln]
    assert len(line) == 1 and "SIGTERM" in line[0], err
    assert "Traceback" not in err and "ChildFailedError" not in err, err
    step = latest_checkpoint(out)["step"]
    assert 5 <= step < STEPS and f"the checkpoint of step {step} is saved" in line[0], line  # not only the periodic one
    assert len(seen) >= 3 and all(_gone(p) for p in seen)  # torchrun and both ranks
    r = subprocess.run(cmd, env=train_env(), capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    resumed = [json.loads(x) for x in (out / "log.jsonl").read_text().splitlines()]
    assert [x["processes"] for x in resumed if x.get("event") == "resume"] == [2]
    _same_weights(ref, out)
