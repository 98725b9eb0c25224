"""Training steps, kill/resume reproducibility, resume rules, config files, the qc index, the
depth objective, predicting with the trained run (prediction folders themselves: tests/test_predict.py)."""
import json
from types import SimpleNamespace

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytestmark = [pytest.mark.torch, pytest.mark.usefixtures("one_torch_thread")]

from orgdata.dataset.splits import split_of  # noqa: E402
from orgdata.model._testdata import write_shards  # noqa: E402
from orgdata.model.augment import AugmentConfig  # noqa: E402
from orgdata.model.train import (  # noqa: E402
    AUGMENT_KEYS,
    config_from_dict,
    TrainConfig, latest_checkpoint, load_checkpoint, load_config, masked_mse, train)

# split_of: t-2 is the only val object, no test object; t-0 t-1 t-3 t-4 t-5 train
OBJECTS = [f"t-{i}" for i in range(6)]


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    root = tmp_path_factory.mktemp("train-ds")
    write_shards(root, OBJECTS, views=2, size=32, row_group_size=4)
    return root


def _cfg(**kw):
    base = dict(model="tiny", steps=6, batch_size=2, size=32, workers=0,
                val_every=3, val_batches=2, ckpt_every=3, log_every=1, seed=11, device="cpu")
    base.update(kw)
    aug = {k: base.pop(k) for k in AUGMENT_KEYS if k in base}  # flat, as in a config file
    return TrainConfig(**base, augment=AugmentConfig(**aug))


def _log(run):
    return [json.loads(x) for x in (run / "log.jsonl").read_text().splitlines()]


def test_masked_mse_counts_valid_only():
    pred = torch.zeros(1, 2, 2, 2)
    tgt = torch.tensor([[[[1.0, 3.0], [0.0, 0.0]], [[2.0, 2.0], [2.0, 2.0]]]])
    valid = torch.tensor([[[[True, True], [False, False]], [[False] * 2, [False] * 2]]])
    np.testing.assert_allclose(masked_mse(pred, tgt, valid).numpy(), [5.0, 0.0])


def test_config_file_and_overrides(tmp_path):
    p = tmp_path / "c.toml"
    p.write_text('base = "tiny"\nsteps = 120\nlr = 1e-3\n')
    cfg = load_config(p, batch_size=3, steps=None)
    assert (cfg.model, cfg.steps, cfg.lr, cfg.batch_size) == ("tiny", 120, 1e-3, 3)
    paper = load_config("paper")
    assert paper.milestones() == [30_000, 40_000, 50_000] and paper.batch_size == 8 and paper.size == 512
    assert paper.lr_at(29_999) == 5e-4 and abs(paper.lr_at(50_000) - 5e-7) < 1e-18
    assert load_config("tiny-depth").objective == "depth" and load_config("tiny-depth").model == "tiny"
    p.write_text("stepz = 1\n")
    with pytest.raises(ValueError, match="stepz"):
        load_config(p)
    p.write_text("val_fraction = 0.1\n")
    with pytest.raises(ValueError, match="val_fraction' was removed"):
        load_config(p)
    p.write_text('objective = "normals"\n')
    with pytest.raises(ValueError, match="objective must be one of org, depth"):
        load_config(p)
    p.write_text("split_fractions = [0.8, 0.1]\n")
    with pytest.raises(ValueError, match=r"c\.toml: split_fractions must be three"):
        load_config(p)


def test_the_configs_names_are_the_implementations():
    """The torch-free config (orgdata.model.config, read by the `--nproc` launcher) lists the
    objectives, samplers and loaders that the torch modules implement."""
    from orgdata.model import config, objectives, stream
    from orgdata.model.data import StepBatchSampler

    assert config.OBJECTIVE_NAMES == tuple(objectives.OBJECTIVES)
    assert stream.LOADERS is config.LOADERS == ("map", "stream")
    index = SimpleNamespace(file=[0] * 8, group=[0] * 4 + [1] * 4, object_id=[f"o{i}" for i in range(8)])
    for name in config.SAMPLERS:  # each one is a sampler
        batch = next(iter(StepBatchSampler(index, batch_size=2, steps=1, mode=name)))
        assert len({i for i, _ in batch}) == 2
    with pytest.raises(ValueError, match="sampler must be one of"):
        StepBatchSampler(index, batch_size=2, steps=1, mode="nope")


def test_few_steps_reduce_loss(shards, tmp_path):
    cfg = _cfg(steps=20, batch_size=2, lr=1e-3, flip_p=0.0, crop_scale=(1.0, 1.0), brightness=0.0,
               contrast=0.0, saturation=0.0, val_every=1000, ckpt_every=1000, lr_decay_at=(2.0,))
    train(shards, cfg, tmp_path / "run", progress=False)
    log = _log(tmp_path / "run")
    start = log[0]
    # 5 train objects x 2 views, 1 val object (t-2) x 2 views
    assert start["event"] == "start" and (start["train_views"], start["val_views"]) == (10, 2)
    losses = [r["loss"] for r in log if "loss" in r]
    assert len(losses) == 20
    assert np.mean(losses[-4:]) < 0.6 * np.mean(losses[:3]), losses


def test_kill_and_resume_is_bitwise_identical(shards, tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    train(shards, _cfg(), a, progress=False)
    train(shards, _cfg(), b, stop_at=3, progress=False)  # "killed" after the step-3 checkpoint
    assert latest_checkpoint(b)["step"] == 3
    # A write interrupted mid-way leaves only a temp file / unreferenced file behind.
    ck = b / "checkpoints"
    (ck / ".step_0000006.safetensors.123.part").write_bytes(b"partial")
    (ck / "step_0000004.safetensors").write_bytes(b"truncated")
    train(shards, _cfg(workers=1), b, progress=False)  # workers may change on resume
    na, _, sa = load_checkpoint(a)
    nb, _, sb = load_checkpoint(b)
    assert sa == sb == 6
    for (k, x), (_, y) in zip(na.state_dict().items(), nb.state_dict().items()):
        assert torch.equal(x, y), k
    log = _log(b)
    assert [r["step"] for r in log if "loss" in r] == [1, 2, 3, 4, 5, 6]
    assert [r["step"] for r in log if r.get("event") == "resume"] == [3]
    with pytest.raises(ValueError, match=r"holds another run \(seed: 11 \(run\) → 12 \(now\)\)"):
        train(shards, _cfg(seed=12), b, progress=False)


def test_resume_refuses_changed_schedule_unless_forced(shards, tmp_path):
    from click.testing import CliRunner

    from orgdata.cli import main

    run = tmp_path / "run"
    train(shards, _cfg(steps=4, ckpt_every=2), run, stop_at=2, progress=False)
    before = (run / "config.json").read_text()
    with pytest.raises(ValueError) as e:
        train(shards, _cfg(steps=8, lr=1e-3, batch_size=4, lr_decay_at=(0.5,), ckpt_every=2), run,
              progress=False)
    msg = str(e.value)
    for diff in ("steps: 4 (run) → 8 (now)", "lr: 0.0005 (run) → 0.001 (now)",
                 "batch_size: 2 (run) → 4 (now)", "lr_decay_at: [0.5, 0.6666666666666666, "
                 "0.8333333333333334] (run) → [0.5] (now)", "Pass force to resume"):
        assert diff in msg, (diff, msg)
    assert "ckpt_every" not in msg  # cadence keys are free
    assert (run / "config.json").read_text() == before and latest_checkpoint(run)["step"] == 2
    # The CLI says the same, exit code 1, and --force resumes with the new schedule.
    args = ["train", "--data", str(shards), "--config", "tiny", "--out", str(run), "--size", "32",
            "--workers", "0", "--device", "cpu", "--steps", "5", "--batch-size", "2"]
    cfg_path = tmp_path / "c.json"
    cfg_path.write_text(json.dumps({"base": "tiny", "seed": 11, "val_every": 3, "val_batches": 2,
                                    "ckpt_every": 2, "log_every": 1}))
    args[args.index("tiny")] = str(cfg_path)
    r = CliRunner().invoke(main, args)
    assert r.exit_code == 2 and "steps: 4 (run) → 5 (now)" in r.output, r.output
    assert "Pass --force to resume" in r.output, r.output  # the library's parameter in CLI words
    r = CliRunner().invoke(main, args + ["--force"])
    assert r.exit_code == 0, r.output
    assert latest_checkpoint(run)["step"] == 5
    assert json.loads((run / "config.json").read_text())["train"]["steps"] == 5
    resume = [x for x in _log(run) if x.get("event") == "resume"]
    assert resume == [{"step": 2, "event": "resume", "processes": 1,
                       "forced_changes": ["steps: 4 (run) → 5 (now)"]}]


def test_run_recorded_before_rotation_existed_is_not_resumed_with_it(shards, tmp_path):
    # a config.json without rotate_deg was trained without rotation, whatever today's default
    run = tmp_path / "run"
    train(shards, _cfg(steps=4, ckpt_every=2, rotate_deg=0.0), run, stop_at=2, progress=False)
    rec = json.loads((run / "config.json").read_text())
    del rec["train"]["rotate_deg"]
    (run / "config.json").write_text(json.dumps(rec))
    with pytest.raises(ValueError, match=r"rotate_deg: 0.0 \(run\) → 15.0 \(now\)"):
        train(shards, _cfg(steps=4, ckpt_every=2, rotate_deg=15.0), run, progress=False)
    # forced, the rest of the run trains through the rotating loader
    train(shards, _cfg(steps=4, ckpt_every=2, rotate_deg=15.0), run, force=True, progress=False)
    assert latest_checkpoint(run)["step"] == 4
    assert json.loads((run / "config.json").read_text())["train"]["rotate_deg"] == 15.0
    with pytest.raises(ValueError, match="rotate_deg"):
        config_from_dict({"rotate_deg": 60})


def test_index_from_qc_decides_train_and_val(shards, tmp_path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    # train on t-0, t-1 (all views) and t-3 view 0; validate on t-4; t-3 view 1 dropped by qc.
    rows = [("t-0", 0, True, "train"), ("t-0", 1, True, "train"), ("t-1", 0, True, "train"),
            ("t-1", 1, True, "train"), ("t-3", 0, True, "train"), ("t-3", 1, False, "train"),
            ("t-4", 0, True, "val"), ("t-4", 1, True, "val"), ("t-5", 0, True, "test")]
    o, v, k, s = zip(*rows)
    pq.write_table(pa.table({"object_id": list(o), "view": pa.array(v, pa.int32()), "keep": list(k),
                             "failed_rules": [[] if x else ["fill"] for x in k], "split": list(s)}),
                   tmp_path / "index.parquet")
    from click.testing import CliRunner

    from orgdata.cli import main

    r = CliRunner().invoke(main, ["train", "--data", str(shards), "--config", "tiny", "--out",
                                  str(tmp_path / "run"), "--steps", "2", "--batch-size", "2", "--size", "32",
                                  "--workers", "0", "--device", "cpu", "--index", str(tmp_path / "index.parquet")])
    assert r.exit_code == 0, r.output
    start = _log(tmp_path / "run")[0]
    assert (start["train_views"], start["val_views"]) == (5, 2)
    assert json.loads((tmp_path / "run" / "config.json").read_text())["train"]["index"] == \
        str((tmp_path / "index.parquet").resolve())


def test_depth_objective_trains_and_writes_view_files(shards, tmp_path):
    from click.testing import CliRunner

    from orgdata.cli import main
    from orgdata.dataset import format as fmt
    from orgdata.dataset.reader import Dataset
    from orgdata.dataset.viewfiles import find_view_file, read_map
    from orgdata.model.depth import predict_depth_dataset

    run = tmp_path / "depth-run"
    cfg = _cfg(objective="depth", steps=12, lr=1e-3, flip_p=0.0, crop_scale=(1.0, 1.0), brightness=0.0,
               contrast=0.0, saturation=0.0, val_every=12, ckpt_every=12, lr_decay_at=(2.0,))
    train(shards, cfg, run, progress=False)
    log = _log(run)
    assert log[0]["objective"] == "depth"
    losses = [r["loss"] for r in log if "loss" in r]
    assert all(np.isfinite(losses)) and np.mean(losses[-3:]) < np.mean(losses[:3]), losses
    assert {"val/ilnr", "val/grad_s1", "val/loss"} <= set(log[-1])
    assert latest_checkpoint(run)["objective"] == "depth"
    # An ORG consumer refuses it; the depth consumer writes one map per view of the split.
    with pytest.raises(ValueError, match="'depth' objective; this needs one of the 'org' objective"):
        load_checkpoint(run)
    out = predict_depth_dataset(run, shards, tmp_path / "maps", split="val", progress=False)
    val_keys = [(o, v) for o in OBJECTS if split_of(o) == "val" for v in range(2)]
    gt = Dataset(shards)
    for o, v in val_keys:
        p = find_view_file(out, o, v)
        assert p is not None and p.name == f"{o}@{v}.npy"
        d = read_map(p)
        assert d.shape == (32, 32) and np.isfinite(d).all()
        m = fmt.decode_labels(gt.get_record(o, v)["labels_exr"])["mask"] > 0.5
        assert d[m].std() > 0  # a depth map, not a constant
    assert sorted(p.name for p in out.glob("*.npy")) == sorted(f"{o}@{v}.npy" for o, v in val_keys)
    # `orgdata predict --dataset` with a depth checkpoint writes the same maps; a foreign
    # non-empty --out is refused.
    r = CliRunner().invoke(main, ["predict", "--checkpoint", str(run), "--dataset", str(shards), "--split",
                                  "val", "--out", str(tmp_path / "maps2"), "--device", "cpu"])
    assert r.exit_code == 0, r.output
    for o, v in val_keys:
        np.testing.assert_array_equal(read_map(find_view_file(tmp_path / "maps2", o, v)),
                                      read_map(find_view_file(out, o, v)))
    r = CliRunner().invoke(main, ["predict", "--checkpoint", str(run), "--dataset", str(shards), "--split",
                                  "val", "--out", str(shards), "--device", "cpu"])
    assert r.exit_code == 2 and "not a depth prediction directory" in r.output
    with pytest.raises(ValueError, match="no views in split 'test'"):
        predict_depth_dataset(run, shards, tmp_path / "maps3", split="test", progress=False)


def test_cli_train_then_predict_dataset(shards, tmp_path):
    from click.testing import CliRunner

    from orgdata.cli import main
    from orgdata.dataset.reader import Dataset

    cfg = tmp_path / "c.json"
    cfg.write_text(json.dumps({"base": "tiny", "val_every": 1, "val_batches": 1, "ckpt_every": 1, "seed": 2}))
    r = CliRunner().invoke(main, ["train", "--data", str(shards), "--config", str(cfg), "--out",
                                  str(tmp_path / "run"), "--steps", "1", "--batch-size", "2",
                                  "--size", "32", "--workers", "0", "--device", "cpu", "--json"])
    assert r.exit_code == 0, r.output
    assert latest_checkpoint(tmp_path / "run")["step"] == 1
    assert "val/ph_front" in json.loads(r.stdout.strip().splitlines()[-1])     # --json: for scripts
    r = CliRunner().invoke(main, ["predict", "--checkpoint", str(tmp_path / "run"), "--dataset",
                                  str(shards), "--split", "train", "--out", str(tmp_path / "p")])
    assert r.exit_code in (0, 1), r.output   # 1: a 1-step network's cameras do not recover
    assert sorted(Dataset(tmp_path / "p").keys()) == \
        [(o, v) for o in OBJECTS if split_of(o) == "train" for v in range(2)]
    r = CliRunner().invoke(main, ["train", "--data", str(shards), "--config", "nope", "--out", str(tmp_path / "x")])
    assert r.exit_code != 0 and "no such config" in r.output


def test_cli_train_says_what_it_trains_and_ends_with_a_summary(shards, tmp_path):
    """Before the bar: views of each split, device, steps, run directory and the learning-rate
    schedule (at --steps 100 its last 17 steps run at 5e-7); after it a line for a person."""
    from click.testing import CliRunner

    from orgdata.cli import main

    r = CliRunner().invoke(main, ["train", "--data", str(shards), "--config", "tiny", "--out", str(tmp_path / "run"),
                                  "--steps", "2", "--batch-size", "2", "--size", "32", "--workers", "0",
                                  "--device", "cpu"])
    assert r.exit_code == 0, r.output
    start = _log(tmp_path / "run")[0]
    assert (f"train: {start['train_views']} train and {start['val_views']} val views of {shards} "
            "(split seed 0, 0.8/0.1/0.1 by object); device cpu; 2 steps of batch 2 at 32²") in r.stderr
    last = r.stdout.strip().splitlines()[-1]
    assert last.startswith("trained to step 2, loss ") and "step_0000002.safetensors" in last, last
    assert not last.startswith("{")
    from orgdata.model.train import load_config, schedule_text

    text = schedule_text(load_config("tiny", steps=100))
    assert "×0.1 at steps 50, 67, 83 of 100" in text and "the last 17 steps at 5.0e-07" in text


def test_cli_init_reports_what_it_loaded(shards, tmp_path):
    from click.testing import CliRunner
    from transformers import PvtV2Config, PvtV2ForImageClassification

    from orgdata.cli import main
    from orgdata.model.network import NET_CONFIGS

    c = NET_CONFIGS["tiny"]
    PvtV2ForImageClassification(PvtV2Config(
        depths=list(c.depths), hidden_sizes=list(c.hidden_sizes), num_attention_heads=list(c.num_heads),
        mlp_ratios=list(c.mlp_ratios), sr_ratios=list(c.sr_ratios))).save_pretrained(tmp_path / "hf")
    r = CliRunner().invoke(main, ["train", "--data", str(shards), "--config", "tiny", "--out", str(tmp_path / "run"),
                                  "--steps", "1", "--batch-size", "2", "--size", "32", "--workers", "0",
                                  "--device", "cpu", "--init", str(tmp_path / "hf")])
    assert r.exit_code == 0, r.output
    assert "(huggingface): 192 tensors loaded" in r.output and "2 source tensors ignored (classifier)" in r.output
    init = _log(tmp_path / "run")[0]["init"]
    assert init["kind"] == "huggingface" and init["loaded"] == 192 and init["ignored"] == ["classifier.bias",
                                                                                            "classifier.weight"]
    assert init["missing"] and not any(k.startswith("encoder.") for k in init["missing"])


def test_augment_keys_stay_flat_in_config_files_and_config_json(tmp_path):
    """TrainConfig holds an AugmentConfig; files and config.json keep its keys at the top level
    (in the order runs recorded them), and a file's augment keys reach the training views."""
    d = TrainConfig().to_dict()
    keys = list(d)
    assert "augment" not in d
    assert keys[keys.index("seed") + 1:keys.index("device")] == [
        "flip_p", "crop_scale", "brightness", "contrast", "saturation", "rotate_deg"]
    assert config_from_dict(d) == TrainConfig()
    p = tmp_path / "c.toml"
    p.write_text('base = "tiny"\nflip_p = 0.0\ncrop_scale = [0.9, 1.0]\nrotate_deg = 5\n')
    cfg = load_config(p)
    assert cfg.augment == AugmentConfig(flip_p=0.0, crop_scale=(0.9, 1.0), rotate_deg=5.0)
    assert cfg.model == "tiny" and cfg.to_dict()["rotate_deg"] == 5.0
    with pytest.raises(ValueError, match=r"rotate_deg' must be within"):
        config_from_dict({"rotate_deg": 90})
