"""The ORG model (needs the ``train`` extra: torch, transformers, safetensors).

Submodules: :mod:`.targets` (encodings, numpy), :mod:`.augment` (exact augmentations, numpy),
:mod:`.data` (torch Dataset over shards), :mod:`.network`, :mod:`.train`, :mod:`.predict`.
Nothing is imported here, so ``import orgdata.model.targets`` works without torch.
"""
