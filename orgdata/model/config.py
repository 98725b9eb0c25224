"""A training run's configuration and its run directory's JSON records, without torch.

:class:`TrainConfig` and its file forms (:func:`load_config`), the built-in configs, the stop
signals, and the records a run directory keeps beside its weights (``config.json``,
``checkpoints/latest.json``). ``orgdata train --nproc`` reads these before torchrun starts the
training processes, so the launcher imports no torch (~2 CPU-s); :mod:`orgdata.model.train`
re-exports every name.
"""
from __future__ import annotations

import dataclasses
import json
import signal
import socket
import sys
import tomllib
from dataclasses import dataclass
from pathlib import Path

from ..dataset.splits import DEFAULT_FRACTIONS
from ..errors import ParameterError
from .augment import AugmentConfig
from .backgrounds import BackgroundConfig

__all__ = ["TrainConfig", "AUGMENT_KEYS", "BUILTIN_CONFIGS", "FREE_KEYS", "HARD_KEYS", "LOADERS",
           "OBJECTIVE_NAMES", "SAMPLERS", "TRAIN_STOP_SIGNALS", "checkpoint_objective", "config_from_dict",
           "free_port", "latest_checkpoint", "launch_command", "load_config", "read_run_config", "schedule_text"]

#: The training objectives (:data:`orgdata.model.objectives.OBJECTIVES` implements each).
OBJECTIVE_NAMES = ("org", "depth")
#: The batch samplers of the ``map`` loader (:class:`orgdata.model.data.StepBatchSampler`):
#: ``window`` (default): row-group locality and ~one view per object per batch;
#: ``grouped``: one row group at a time (the former default); ``shuffle``: a plain permutation.
SAMPLERS = ("window", "grouped", "shuffle")
#: The data loaders: ``map`` (:mod:`orgdata.model.data`) and ``stream`` (:mod:`orgdata.model.stream`).
LOADERS = ("map", "stream")

#: What ends a training run early with a checkpoint: the stop signals, and SIGUSR1, which
#: ``sbatch --signal=USR1@SECONDS`` sends ahead of a time limit.
TRAIN_STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT, signal.SIGHUP, signal.SIGUSR1)


@dataclass(frozen=True)
class TrainConfig:
    """Defaults are the paper's schedule. ``lr_decay_at`` are fractions of ``steps`` (0.5, 2/3,
    5/6 of 60K = 30K/40K/50K) so that ``--steps`` keeps the schedule's shape. ``batch_size`` is
    the **global** batch (split evenly over the processes of a distributed run); ``workers`` are
    DataLoader workers per process."""

    model: str = "b3"
    objective: str = "org"
    init: str | None = None
    steps: int = 60_000
    batch_size: int = 8
    lr: float = 5e-4
    weight_decay: float = 1e-2
    lr_decay_at: tuple[float, ...] = (0.5, 2 / 3, 5 / 6)
    lr_gamma: float = 0.1
    size: int = 512
    workers: int = 4
    split_seed: int = 0
    split_fractions: tuple[float, ...] = DEFAULT_FRACTIONS
    index: str | None = None
    sampler: str = "window"
    shuffle_window: int = 8
    #: ``map``: ShardDataset + StepBatchSampler (batches a function of (seed, step) for any
    #: process count); ``stream``: orgdata.model.stream.StreamDataset (sequential row-group
    #: reads, shard shuffle + a shuffle buffer of shuffle_buffer rows per stream)
    loader: str = "map"
    shuffle_buffer: int = 256
    #: local cache of remote (s3://) shards: folder (None: orgdata.dataset.remote.default_cache_dir)
    #: and size limit in GiB
    cache_dir: str | None = None
    cache_gb: float = 20.0
    val_every: int = 1000
    val_batches: int = 50
    ckpt_every: int = 1000
    keep_checkpoints: int = 3
    log_every: int = 20
    seed: int = 0
    #: The training views' augmentations. Config files and ``config.json`` keep its keys at the
    #: top level (``flip_p``, ``crop_scale``, ``brightness``, ``contrast``, ``saturation``,
    #: ``rotate_deg``: :data:`AUGMENT_KEYS`); in-plane rotation is off by default, measured
    #: neutral on bench_learn (docs/benchmarks.md#learn_rotate).
    augment: AugmentConfig = dataclasses.field(default_factory=AugmentConfig)
    device: str = "auto"
    #: Training backgrounds (orgdata.model.backgrounds): kinds drawn per sample (black, solid,
    #: gradient, image; [] = none), the probability of one, the image folder, the contact-shadow
    #: opacity range, and whether validation gets them too.
    backgrounds: tuple[str, ...] = ("solid", "gradient")
    background_p: float = 0.8
    background_dir: str | None = None
    background_shadow: tuple[float, float] = (0.6, 1.0)
    background_val: bool = False

    def to_dict(self) -> dict:
        """The flat form of config files and ``config.json`` (:attr:`augment`'s keys inline)."""
        out = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            items = dataclasses.asdict(v).items() if f.name == "augment" else [(f.name, v)]
            out.update((k, list(x) if isinstance(x, tuple) else x) for k, x in items)
        return out

    @property
    def background_config(self):
        """The :class:`~orgdata.model.backgrounds.BackgroundConfig`, or None when off."""
        if not self.backgrounds or self.background_p <= 0:
            return None
        return BackgroundConfig(tuple(self.backgrounds), float(self.background_p), self.background_dir,
                                tuple(float(x) for x in self.background_shadow))

    def milestones(self) -> list[int]:
        return [int(round(f * self.steps)) for f in self.lr_decay_at]

    def lr_at(self, step: int) -> float:
        return self.lr * self.lr_gamma ** sum(step >= m for m in self.milestones())


def schedule_text(cfg: TrainConfig) -> str:
    """The learning-rate schedule of ``cfg`` in one line: the step decay at its fractions of
    ``steps`` (the paper's 30K/40K/50K of 60K, scaled to the run's length) and how many steps run
    at the final rate."""
    ms = [m for m in cfg.milestones() if 0 < m < cfg.steps]
    if not ms:
        return f"learning rate {cfg.lr:g} for all {cfg.steps} steps"
    tail = cfg.steps - ms[-1]
    return (f"learning rate {cfg.lr:g}, ×{cfg.lr_gamma:g} at steps {', '.join(map(str, ms))} of {cfg.steps} "
            f"(fractions {', '.join(f'{f:.3g}' for f in cfg.lr_decay_at)} of the steps, as the paper's "
            f"30K/40K/50K of 60K): the last {tail} steps at {cfg.lr_at(cfg.steps - 1):.1e}")


#: ``paper``: PVTv2-b3, 60K steps, batch 8, 512². ``tiny``: the b0-width net for CPU work.
#: ``*-depth``: the same with the Table-3 ``depth`` objective.
BUILTIN_CONFIGS: dict[str, TrainConfig] = {
    "paper": TrainConfig(),
    "tiny": TrainConfig(model="tiny", steps=2000, batch_size=8, size=128, workers=1,
                        val_every=250, val_batches=10, ckpt_every=250),
}
BUILTIN_CONFIGS.update({f"{k}-depth": dataclasses.replace(v, objective="depth")
                        for k, v in list(BUILTIN_CONFIGS.items())})

#: the keys of :class:`~orgdata.model.augment.AugmentConfig`, flat in config files and config.json
AUGMENT_KEYS = tuple(f.name for f in dataclasses.fields(AugmentConfig))
#: keys that may change between a run and its resumption without ``force``: they do not change
#: what is trained (``init`` only matters at step 0)
FREE_KEYS = frozenset({"workers", "device", "val_every", "val_batches", "ckpt_every",
                       "keep_checkpoints", "log_every", "init", "cache_dir", "cache_gb"})
#: keys that make a run directory another run altogether (never resumed)
HARD_KEYS = ("model", "objective", "seed")
#: keys of earlier versions, dropped when a run's config.json is read back
_LEGACY_KEYS = frozenset({"val_fraction"})
#: keys added later: a run recorded without one was made with this value (not today's default)
_ABSENT_MEANS = {"rotate_deg": 0.0}


def config_from_dict(d: dict, where: str = "<dict>", base: TrainConfig | None = None) -> TrainConfig:
    """The config ``base`` with the flat keys of ``d`` (a config file's, ``config.json``'s
    ``train``) applied, checked; ``ValueError`` naming ``where`` and the key otherwise."""
    base = base or TrainConfig()
    names = {f.name for f in dataclasses.fields(TrainConfig) if f.name != "augment"} | set(AUGMENT_KEYS)
    if "val_fraction" in d:
        raise ValueError(f"{where}: 'val_fraction' was removed: objects are split 8:1:1 by hash "
                         "(split_seed, split_fractions) or by an orgdata qc index (index)")
    unknown = set(d) - set(names)
    if unknown:
        raise ValueError(f"{where}: unknown training keys {sorted(unknown)} (known: {sorted(names)})")
    vals, aug = {}, {}
    for k, v in d.items():
        default = getattr(base.augment if k in AUGMENT_KEYS else base, k)
        if isinstance(default, tuple):
            if not isinstance(v, (list, tuple)):
                raise ValueError(f"{where}: '{k}' must be a list, got {v!r}")
            strings = k == "backgrounds"
            if strings and not all(isinstance(x, str) for x in v):
                raise ValueError(f"{where}: '{k}' must be a list of strings, got {v!r}")
            v = tuple(str(x) if strings else float(x) for x in v)
        elif default is None or isinstance(default, str):
            if v is not None and not isinstance(v, str):
                raise ValueError(f"{where}: '{k}' must be a string, got {v!r}")
        elif isinstance(default, bool):
            pass
        elif isinstance(default, int):
            if isinstance(v, bool) or not isinstance(v, int):
                raise ValueError(f"{where}: '{k}' must be an integer, got {v!r}")
        elif isinstance(default, float):
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise ValueError(f"{where}: '{k}' must be a number, got {v!r}")
            v = float(v)
        (aug if k in AUGMENT_KEYS else vals)[k] = v
    cfg = dataclasses.replace(base, **vals, augment=dataclasses.replace(base.augment, **aug))
    if cfg.steps < 1 or cfg.batch_size < 1 or cfg.size < 32 or cfg.lr <= 0:
        raise ValueError(f"{where}: need steps ≥ 1, batch_size ≥ 1, size ≥ 32, lr > 0")
    if not 0.0 <= cfg.augment.rotate_deg <= 45.0:
        raise ValueError(f"{where}: 'rotate_deg' must be within [0, 45] degrees, got {cfg.augment.rotate_deg}")
    try:
        cfg.background_config  # kinds and ranges are checked now (the folder when training starts)
    except ValueError as e:
        raise ValueError(f"{where}: {e}") from None
    if cfg.objective not in OBJECTIVE_NAMES:
        raise ValueError(f"{where}: objective must be one of {', '.join(OBJECTIVE_NAMES)}, got {cfg.objective!r}")
    if cfg.sampler not in SAMPLERS:
        raise ValueError(f"{where}: sampler must be one of {', '.join(SAMPLERS)}, got {cfg.sampler!r}")
    if cfg.shuffle_window < 1:
        raise ValueError(f"{where}: shuffle_window must be ≥ 1")
    if cfg.loader not in LOADERS:
        raise ValueError(f"{where}: loader must be one of {', '.join(LOADERS)}, got {cfg.loader!r}")
    if cfg.shuffle_buffer < 1 or cfg.cache_gb <= 0:
        raise ValueError(f"{where}: shuffle_buffer must be ≥ 1 and cache_gb > 0")
    fr = cfg.split_fractions
    if len(fr) != 3 or min(fr) < 0 or abs(sum(fr) - 1) > 1e-9:
        raise ValueError(f"{where}: split_fractions must be three non-negative numbers (train, val, test) "
                         f"summing to 1, got {list(fr)}")
    return cfg


def load_config(name_or_path, **overrides) -> TrainConfig:
    """A built-in name (``paper``, ``tiny``, ``paper-depth``, ``tiny-depth``) or a
    ``.toml``/``.json`` file of TrainConfig keys (a file may set ``base = "tiny"`` to start from
    a built-in); ``overrides`` that are not None win."""
    p = Path(str(name_or_path))
    if str(name_or_path) in BUILTIN_CONFIGS and not p.exists():
        cfg, where = BUILTIN_CONFIGS[str(name_or_path)], str(name_or_path)
    elif p.is_file():
        where = str(p)
        try:
            d = tomllib.loads(p.read_text()) if p.suffix == ".toml" else json.loads(p.read_text())
        except (tomllib.TOMLDecodeError, json.JSONDecodeError) as e:
            raise ValueError(f"{p}: cannot parse training config: {e}") from None
        base = BUILTIN_CONFIGS.get(d.pop("base", "paper"))
        if base is None:
            raise ValueError(f"{p}: 'base' must be one of {sorted(BUILTIN_CONFIGS)}")
        cfg = config_from_dict(d, where, base)
    else:
        raise ValueError(f"{name_or_path}: no such config file (built-in: {', '.join(BUILTIN_CONFIGS)})")
    ov = {k: v for k, v in overrides.items() if v is not None}
    return config_from_dict(ov, f"{where} + overrides", cfg) if ov else cfg


# the run directory's records ----------------------------------------------------------------------
def latest_checkpoint(run_dir) -> dict | None:
    """``{"step", "weights", "optim", ...}`` of the newest complete checkpoint, or None."""
    p = Path(run_dir) / "checkpoints" / "latest.json"
    if not p.exists():
        return None
    info = json.loads(p.read_text())
    ck = p.parent
    info["weights"] = str(ck / info["weights"])
    info["optim"] = str(ck / info["optim"])
    return info


def read_run_config(path: Path) -> dict:
    """A run directory's ``config.json``, with the keys of earlier versions dropped and the
    keys added since filled with what the run was made with."""
    d = json.loads(path.read_text())
    d["train"] = {k: v for k, v in d["train"].items() if k not in _LEGACY_KEYS}
    for k, v in _ABSENT_MEANS.items():
        d["train"].setdefault(k, v)
    return d


def checkpoint_objective(path_or_run) -> str:
    """The objective a run directory (or a checkpoint file inside one) was trained with."""
    p = Path(path_or_run)
    run = p if p.is_dir() else p.parent.parent
    cfg_p = run / "config.json"
    if not cfg_p.exists():
        raise FileNotFoundError(f"{cfg_p}: missing (not an orgdata run directory)")
    return read_run_config(cfg_p)["train"].get("objective", "org")


# the launcher -------------------------------------------------------------------------------------
def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port free on ``host`` right now (the OS picks it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def launch_command(nproc: int, args: list[str], port: int | None = None) -> list[str]:
    """The ``torchrun`` command line that runs ``python -m orgdata ARGS`` in ``nproc`` local
    processes (rendezvous on 127.0.0.1 at ``port``, a free one by default)."""
    if nproc < 1:
        raise ParameterError(f"$nproc must be ≥ 1, got {nproc}")
    return [sys.executable, "-m", "torch.distributed.run", "--nnodes", "1",
            "--nproc-per-node", str(int(nproc)), "--master-addr", "127.0.0.1",
            "--master-port", str(port or free_port()), "-m", "orgdata", *args]
