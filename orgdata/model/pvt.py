"""PVTv2 (Wang et al., "PVT v2: Improved Baselines with Pyramid Vision Transformer", 2022) as a
plain ``torch.nn`` module: the ORG network's encoder.

The module tree, and so every state-dict key, is that of transformers' ``PvtV2Backbone``
(``transformers/models/pvt_v2/modeling_pvt_v2.py``, checked against 5.27.1)
(``encoder.layers.{stage}.patch_embedding.proj.weight``, ``...blocks.{j}.attention.query.weight``,
...), and the arithmetic is the same operation for operation, so a Hugging Face PvtV2 state dict
loads strictly and computes bit-identical features (tests/test_model_network.py checks both
against transformers itself). It is written here because importing transformers' model costs
~3 CPU-s per process (it pulls in ``torch.distributed``, ``torch._dynamo`` and sympy), paid by
every ``orgdata train``, ``predict`` and DDP rank at start-up, for ~150 lines of layers.

Covered: the standard PVTv2 (b0–b5: overlapping patch embeddings, spatial-reduction attention,
depth-wise-conv MLP, stochastic depth). Not covered: the linear-attention variant (``b2-li``),
which :class:`orgdata.model.network.NetConfig` cannot ask for.
"""
from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

__all__ = ["PvtV2"]

#: PVTv2's fixed hyper-parameters (transformers' ``PvtV2Config`` defaults, the paper's values)
PATCH_SIZES = (7, 3, 3, 3)
STRIDES = (4, 2, 2, 2)
LAYER_NORM_EPS = 1e-6
INIT_STD = 0.02


class _PatchEmbedding(nn.Module):
    """Overlapping patch embedding: strided conv + LayerNorm; (B, C, H, W) → (B, h·w, D), h, w."""

    def __init__(self, cin: int, dim: int, patch: int, stride: int):
        super().__init__()
        self.proj = nn.Conv2d(cin, dim, kernel_size=patch, stride=stride, padding=patch // 2)
        self.layer_norm = nn.LayerNorm(dim, eps=LAYER_NORM_EPS)

    def forward(self, x: torch.Tensor):
        x = self.proj(x)
        h, w = x.shape[-2:]
        return self.layer_norm(x.flatten(2).transpose(1, 2)), h, w


class _Attention(nn.Module):
    """Multi-head self-attention whose keys and values come from the tokens spatially reduced by
    ``sr`` (a stride-``sr`` conv + LayerNorm; none for ``sr`` = 1)."""

    def __init__(self, dim: int, heads: int, sr: int):
        super().__init__()
        if dim % heads:
            raise ValueError(f"the hidden size ({dim}) is not a multiple of the number of attention heads ({heads})")
        self.heads, self.head_dim, self.sr = heads, dim // heads, sr
        self.query = nn.Linear(dim, dim)
        self.key = nn.Linear(dim, dim)
        self.value = nn.Linear(dim, dim)
        self.proj = nn.Linear(dim, dim)
        if sr > 1:
            self.spatial_reduction = nn.Conv2d(dim, dim, kernel_size=sr, stride=sr)
            self.layer_norm = nn.LayerNorm(dim, eps=LAYER_NORM_EPS)

    def _split(self, t: torch.Tensor) -> torch.Tensor:  # (B, N, D) → (B, heads, N, D/heads)
        return t.view(t.shape[:-1] + (self.heads, self.head_dim)).permute(0, 2, 1, 3)

    def forward(self, x: torch.Tensor, h: int, w: int) -> torch.Tensor:
        B, N, C = x.shape
        q = self._split(self.query(x))
        if self.sr > 1:
            x = x.permute(0, 2, 1).reshape(B, C, h, w)
            x = self.layer_norm(self.spatial_reduction(x).reshape(B, C, -1).permute(0, 2, 1))
        k, v = self._split(self.key(x)), self._split(self.value(x))
        att = torch.matmul(q, k.transpose(-1, -2)) / math.sqrt(self.head_dim)
        out = (F.softmax(att, dim=-1) @ v).transpose(1, 2).reshape(B, N, C)
        return self.proj(out)


class _DepthWiseConv(nn.Module):
    def __init__(self, dim: int):
        super().__init__()
        self.dwconv = nn.Conv2d(dim, dim, 3, 1, 1, bias=True, groups=dim)

    def forward(self, x: torch.Tensor, h: int, w: int) -> torch.Tensor:
        B, _, C = x.shape
        return self.dwconv(x.transpose(1, 2).view(B, C, h, w)).flatten(2).transpose(1, 2)


class _MLP(nn.Module):
    """Linear → 3×3 depth-wise conv (PVTv2's positional encoding) → GELU → linear."""

    def __init__(self, dim: int, hidden: int):
        super().__init__()
        self.dense1 = nn.Linear(dim, hidden)
        self.dwconv = _DepthWiseConv(hidden)
        self.dense2 = nn.Linear(hidden, dim)

    def forward(self, x: torch.Tensor, h: int, w: int) -> torch.Tensor:
        return self.dense2(F.gelu(self.dwconv(self.dense1(x), h, w)))


def _drop_path(x: torch.Tensor, p: float, training: bool) -> torch.Tensor:
    """Stochastic depth: zero whole samples' residual branch with probability ``p`` while training."""
    if p == 0.0 or not training:
        return x
    keep = 1 - p
    mask = torch.floor(torch.rand((x.shape[0],) + (1,) * (x.ndim - 1), dtype=x.dtype, device=x.device) + keep)
    return x.div(keep) * mask


class _Block(nn.Module):
    def __init__(self, dim: int, heads: int, mlp_ratio: float, sr: int, drop_path: float):
        super().__init__()
        self.layer_norm_1 = nn.LayerNorm(dim, eps=LAYER_NORM_EPS)
        self.attention = _Attention(dim, heads, sr)
        self.layer_norm_2 = nn.LayerNorm(dim, eps=LAYER_NORM_EPS)
        self.mlp = _MLP(dim, int(dim * mlp_ratio))
        self.drop_path = drop_path

    def forward(self, x: torch.Tensor, h: int, w: int) -> torch.Tensor:
        x = _drop_path(self.attention(self.layer_norm_1(x), h, w), self.drop_path, self.training) + x
        return x + _drop_path(self.mlp(self.layer_norm_2(x), h, w), self.drop_path, self.training)

    def extra_repr(self) -> str:
        return f"drop_path={self.drop_path}"


class _Stage(nn.Module):
    def __init__(self, cin: int, dim: int, patch: int, stride: int, depth: int, heads: int, mlp_ratio: float,
                 sr: int, drop_paths: list[float]):
        super().__init__()
        self.patch_embedding = _PatchEmbedding(cin, dim, patch, stride)
        self.blocks = nn.ModuleList(_Block(dim, heads, mlp_ratio, sr, drop_paths[j]) for j in range(depth))
        self.layer_norm = nn.LayerNorm(dim, eps=LAYER_NORM_EPS)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x, h, w = self.patch_embedding(x)
        for block in self.blocks:
            x = block(x, h, w)
        return self.layer_norm(x).reshape(x.shape[0], h, w, -1).permute(0, 3, 1, 2).contiguous()


class _Stages(nn.Module):
    """Holds ``layers`` only, so that the keys read ``encoder.layers...`` as transformers' do."""

    def __init__(self, stages: list[_Stage]):
        super().__init__()
        self.layers = nn.ModuleList(stages)


class PvtV2(nn.Module):
    """The PVTv2 encoder: four stages at strides 4, 8, 16, 32 of the input.

    Per stage ``i``: ``depths[i]`` blocks of width ``hidden_sizes[i]`` with ``num_heads[i]``
    heads, MLP ratio ``mlp_ratios[i]`` and key/value reduction ``sr_ratios[i]``. Stochastic depth
    rises linearly from 0 to ``drop_path_rate`` over all blocks. Initialised as transformers
    initialises PvtV2 (truncated-normal linears, std 0.02; He-normal convs by fan-out).

    ``forward(pixel_values)``: (B, 3, H, W) normalised RGB → a tuple of four feature maps
    (B, hidden_sizes[i], ⌈H/s_i⌉, ⌈W/s_i⌉) for s = 4, 8, 16, 32.
    """

    def __init__(self, depths, hidden_sizes, num_heads, mlp_ratios, sr_ratios, drop_path_rate: float = 0.0,
                 in_channels: int = 3):
        super().__init__()
        n = len(depths)
        if not all(len(t) == n for t in (hidden_sizes, num_heads, mlp_ratios, sr_ratios)) or n > len(PATCH_SIZES):
            raise ValueError(f"PVTv2 needs at most {len(PATCH_SIZES)} stages and one value per stage in each of "
                             "depths, hidden_sizes, num_heads, mlp_ratios and sr_ratios")
        dpr = torch.linspace(0, drop_path_rate, sum(depths), device="cpu").tolist()
        stages, start = [], 0
        for i in range(n):
            cin = in_channels if i == 0 else hidden_sizes[i - 1]
            stages.append(_Stage(cin, hidden_sizes[i], PATCH_SIZES[i], STRIDES[i], depths[i], num_heads[i],
                                 mlp_ratios[i], sr_ratios[i], dpr[start:start + depths[i]]))
            start += depths[i]
        self.encoder = _Stages(stages)
        self.apply(_init_weights)

    def forward(self, pixel_values: torch.Tensor) -> tuple[torch.Tensor, ...]:
        feats, x = [], pixel_values
        for stage in self.encoder.layers:
            x = stage(x)
            feats.append(x)
        return tuple(feats)


def _init_weights(m: nn.Module) -> None:
    """transformers' PvtV2 init, draw for draw: its ``PreTrainedModel`` base first fills every
    linear and conv weight from N(0, 0.02), then PvtV2 draws the values it keeps. The first
    draw is repeated here, unused, so that a seed gives transformers' initial weights bit for
    bit and a run's ``seed`` reproduces the runs made while the encoder was transformers'."""
    if isinstance(m, (nn.Linear, nn.Conv2d)):
        nn.init.normal_(m.weight, 0.0, INIT_STD)  # the base class's draw (overwritten below)
    if isinstance(m, nn.Linear):
        nn.init.trunc_normal_(m.weight, mean=0.0, std=INIT_STD)
        if m.bias is not None:
            nn.init.zeros_(m.bias)
    elif isinstance(m, nn.Conv2d):
        fan_out = m.kernel_size[0] * m.kernel_size[1] * m.out_channels // m.groups
        nn.init.normal_(m.weight, 0, math.sqrt(2.0 / fan_out))
        if m.bias is not None:
            nn.init.zeros_(m.bias)
    elif isinstance(m, nn.LayerNorm):
        nn.init.ones_(m.weight)
        nn.init.zeros_(m.bias)
