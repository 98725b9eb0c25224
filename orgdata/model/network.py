"""The ORG network: PVTv2 encoder + SegFormer all-MLP decoder + a full-resolution CNN stem.

- Encoder: ``transformers.PvtV2Backbone`` (randomly initialised; no PVTv2 weights ship on PyPI),
  four stages at strides 4/8/16/32.
- Decoder (SegFormer): per stage a linear projection to ``embed_dim``, bilinear upsampling to
  stride 4, concatenation, a 1×1 fuse conv + BatchNorm + ReLU.
- Stem residual: two 3×3 convs on the full-resolution image (``stem_dim`` channels). The fused
  decoder features are projected to ``stem_dim``, upsampled to full resolution and the stem
  output is added, then the head (3×3 conv + ReLU + 1×1 conv) gives the 5 channels of
  :data:`orgdata.model.targets.CHANNELS` at full resolution (linear outputs, encoded targets).

The network normalises its input itself (ImageNet mean/std), so it takes RGB in [0, 1].
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import torch
import torch.nn as nn
import torch.nn.functional as F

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
        from transformers import PvtV2Backbone, PvtV2Config

        self.cfg = cfg
        pc = PvtV2Config(depths=list(cfg.depths), hidden_sizes=list(cfg.hidden_sizes),
                         num_attention_heads=list(cfg.num_heads), mlp_ratios=list(cfg.mlp_ratios),
                         sr_ratios=list(cfg.sr_ratios), drop_path_rate=cfg.drop_path_rate,
                         out_features=["stage1", "stage2", "stage3", "stage4"])
        self.encoder = PvtV2Backbone(pc)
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
        feats = self.encoder(pixel_values=x).feature_maps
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


def build_network(name_or_cfg="b3", init: str | Path | None = None) -> ORGNet:
    """A network from a :data:`NET_CONFIGS` name, a :class:`NetConfig` or a dict of its fields.

    ``init``: optional weights (``.safetensors`` or a torch state dict file) for the encoder or
    the whole network; keys may carry an ``encoder.`` prefix or not. Unmatched keys raise."""
    if isinstance(name_or_cfg, str):
        if name_or_cfg not in NET_CONFIGS:
            raise ValueError(f"unknown network {name_or_cfg!r} (choose from {sorted(NET_CONFIGS)})")
        cfg = NET_CONFIGS[name_or_cfg]
    elif isinstance(name_or_cfg, dict):
        cfg = NetConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in name_or_cfg.items()})
    else:
        cfg = name_or_cfg
    net = ORGNet(cfg)
    if init:
        load_init(net, init)
    return net


def load_init(net: ORGNet, path) -> None:
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such weights file")
    if path.suffix == ".safetensors":
        from safetensors.torch import load_file

        sd = load_file(str(path))
    else:
        sd = torch.load(path, map_location="cpu", weights_only=True)
        sd = sd.get("state_dict", sd) if isinstance(sd, dict) else sd
    own = net.state_dict()
    if not any(k in own for k in sd):  # encoder-only weights
        sd = {f"encoder.{k}": v for k, v in sd.items()}
    unknown = [k for k in sd if k not in own]
    bad = [k for k in sd if k in own and own[k].shape != sd[k].shape]
    if unknown or bad or not sd:
        raise ValueError(f"{path}: {len(unknown)} unknown keys (e.g. {unknown[:3]}), "
                         f"{len(bad)} shape mismatches (e.g. {bad[:3]})")
    net.load_state_dict(sd, strict=False)
