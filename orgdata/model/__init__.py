"""The ORG model (needs the ``train`` extra: torch, safetensors).

Submodules: :mod:`.targets` (encodings, numpy), :mod:`.augment` (exact augmentations, numpy),
:mod:`.data` (torch Dataset over shards, splits, the batch sampler), :mod:`.stream` (the
streaming IterableDataset: shard shuffle, shuffle buffer, exact resume), :mod:`.malloc`
(allocator settings of loader processes), :mod:`.network`,
:mod:`.pretrained` (``--init`` weights), :mod:`.objectives` (``org`` and ``depth`` losses),
:mod:`.config` (TrainConfig, config files, the run directory's JSON records and the torchrun
command line, without torch), :mod:`.distributed` (DDP helpers), :mod:`.train`, :mod:`.infer`,
:mod:`.predict`, :mod:`.depth` (depth-objective predictions as per-view maps).
Nothing is imported here, so ``import orgdata.model.targets`` works without torch.
"""
