"""The ORG network: PVTv2 encoder + SegFormer all-MLP decoder + a full-resolution CNN stem.

- Encoder: PVTv2 (:class:`orgdata.model.pvt.PvtV2`, transformers' ``PvtV2Backbone`` key for
  key), four stages at strides 4/8/16/32; randomly initialised unless ``init`` names pretrained
  weights (:mod:`orgdata.model.pretrained`).
- Decoder (SegFormer): per stage a linear projection to ``embed_dim``, bilinear upsampling to
  stride 4, concatenation, a 1×1 fuse conv + BatchNorm + ReLU.
- Stem residual: two 3×3 convs on the full-resolution image (``stem_dim`` channels). The fused
  decoder features are projected to ``stem_dim``, upsampled to full resolution and the stem
  output is added, then the head (3×3 conv + ReLU + 1×1 conv) gives the 5 channels of
  :data:`orgdata.model.targets.CHANNELS` at full resolution (linear outputs, encoded targets),
  or the 1 channel of the ``depth`` objective (:mod:`orgdata.model.objectives`).

The network normalises its input itself (ImageNet mean/std), so it takes RGB in [0, 1].
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, replace
from pathlib import Path

import torch
import torch.nn as nn
import torch.nn.functional as F

from .pretrained import load_init
from .pvt import PvtV2

__all__ = ["NetConfig", "NET_CONFIGS", "ORGNet", "build_network", "count_parameters"]


@dataclass(frozen=True)
class NetConfig:
    depths: tuple[int, ...] = (3, 4, 18, 3)
    hidden_sizes: tuple[int, ...] = (64, 128, 320, 512)
    num_heads: tuple[int, ...] = (1, 2, 5, 8)
    mlp_ratios: tuple[int, ...] = (8, 8, 4, 4)
    sr_ratios: tuple[int, ...] = (8, 4, 2, 1)
    embed_dim: int = 768
    stem_dim: int = 32
    out_channels: int = 5
    drop_path_rate: float = 0.0

    def to_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}


#: ``b3``: the paper's network (PVTv2-b3, embed 768). ``tiny``: PVTv2-b0 widths, embed 256.
NET_CONFIGS: dict[str, NetConfig] = {
    "b3": NetConfig(),
    "tiny": NetConfig(depths=(2, 2, 2, 2), hidden_sizes=(32, 64, 160, 256), embed_dim=256,
                      stem_dim=16),
}

_MEAN = (0.485, 0.456, 0.406)
_STD = (0.229, 0.224, 0.225)


def _conv_bn_relu(cin, cout, k):
    return nn.Sequential(nn.Conv2d(cin, cout, k, padding=k // 2, bias=False), nn.BatchNorm2d(cout),
                         nn.ReLU(inplace=True))


class ORGNet(nn.Module):
    def __init__(self, cfg: NetConfig):
        super().__init__()
        self.cfg = cfg
        self.encoder = PvtV2(cfg.depths, cfg.hidden_sizes, cfg.num_heads, cfg.mlp_ratios, cfg.sr_ratios,
                             drop_path_rate=cfg.drop_path_rate)
        E = cfg.embed_dim
        self.proj = nn.ModuleList(nn.Linear(c, E) for c in cfg.hidden_sizes)
        self.fuse = _conv_bn_relu(4 * E, E, 1)
        self.stem = nn.Sequential(_conv_bn_relu(3, cfg.stem_dim, 3), _conv_bn_relu(cfg.stem_dim, cfg.stem_dim, 3))
        self.to_stem = nn.Conv2d(E, cfg.stem_dim, 1)
        self.head = nn.Sequential(nn.Conv2d(cfg.stem_dim, cfg.stem_dim, 3, padding=1), nn.ReLU(inplace=True),
                                  nn.Conv2d(cfg.stem_dim, cfg.out_channels, 1))
        self.register_buffer("mean", torch.tensor(_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(_STD).view(1, 3, 1, 1), persistent=False)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        """``image`` (B, 3, H, W) RGB in [0, 1] → (B, 5, H, W) encoded predictions."""
        H, W = image.shape[-2:]
        x = (image - self.mean) / self.std
        feats = self.encoder(x)
        size4 = feats[0].shape[-2:]
        ups = []
        for f, proj in zip(feats, self.proj):
            y = proj(f.flatten(2).transpose(1, 2)).transpose(1, 2).reshape(f.shape[0], -1, *f.shape[-2:])
            ups.append(F.interpolate(y, size=size4, mode="bilinear", align_corners=False) if y.shape[-2:] != size4 else y)
        d = self.fuse(torch.cat(ups[::-1], dim=1))
        d = F.interpolate(self.to_stem(d), size=(H, W), mode="bilinear", align_corners=False)
        return self.head(d + self.stem(x))


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def build_network(name_or_cfg="b3", init: str | Path | None = None, out_channels: int | None = None) -> ORGNet:
    """A network from a :data:`NET_CONFIGS` name, a :class:`NetConfig` or a dict of its fields.

    ``out_channels`` overrides the config's (5 for the ORG objective, 1 for depth).
    ``init``: initial weights, any source :func:`orgdata.model.pretrained.load_init` reads (a
    Hugging Face PvtV2 directory, an original PVTv2 checkpoint, orgdata weights); what was
    loaded is in ``net.init_report``."""
    if isinstance(name_or_cfg, str):
        if name_or_cfg not in NET_CONFIGS:
            raise ValueError(f"unknown network {name_or_cfg!r} (choose from {sorted(NET_CONFIGS)})")
        cfg = NET_CONFIGS[name_or_cfg]
    elif isinstance(name_or_cfg, dict):
        cfg = NetConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in name_or_cfg.items()})
    else:
        cfg = name_or_cfg
    if out_channels is not None:
        cfg = replace(cfg, out_channels=int(out_channels))
    net = ORGNet(cfg)
    net.init_report = None
    if init:
        net.init_report = load_init(net, init)
    return net
