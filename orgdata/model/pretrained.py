"""Initial weights for the ORG network (``orgdata train --init``), from three kinds of source.

(a) **Hugging Face** ``save_pretrained`` directory of a PvtV2 model, any head: ``config.json``
    with ``model_type = "pvt_v2"`` plus ``model.safetensors`` (or ``pytorch_model.bin``, or the
    sharded ``*.index.json`` forms). Keys ``pvt_v2.encoder.*`` (classification) or
    ``encoder.*`` (``PvtV2Model``/``PvtV2Backbone``); the classifier is ignored.
(b) **Original PVTv2 code base** (github.com/whai362/PVT, ``classification/pvt_v2.py`` and
    ``detection/pvt_v2.py``): a ``.pth`` state dict, optionally wrapped in ``state_dict`` or
    ``model`` and prefixed ``backbone.`` (mmdetection checkpoints; their ``neck``/``*_head`` keys
    are ignored), mapped onto transformers' PvtV2 with :data:`PVT_STAGE_MAP` and :data:`PVT_BLOCK_MAP`. The fused
    ``attn.kv`` linear (``2C × C``; rows ``[:C]`` are the keys, ``[C:]`` the values, as the
    original ``reshape(B, N, 2, heads, C/heads)`` splits it) becomes ``key`` and ``value``.
(c) **orgdata** weights: a ``.safetensors`` (or torch) file of the whole network (a
    checkpoint ``RUN/checkpoints/step_N.safetensors``) or of the encoder alone, or a run
    directory (its latest checkpoint).

Loading is strict where it matters: a tensor whose shape differs from the network's is an
error (naming the key and both shapes), and so is a key that belongs to no part of the
network, or an encoder key the file should have had (a PVTv2 of other depths). Keys the source
does not cover by design (the SegFormer decoder, the stem and the head for (a) and (b)) stay
randomly initialised and are reported. :class:`InitReport` says what happened.
"""
from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path

import torch

from ..errors import ParameterError

__all__ = ["InitReport", "load_init", "read_weights", "pvt_to_hf", "PVT_STAGE_MAP", "PVT_BLOCK_MAP"]

#: Original PVTv2 module names → transformers' PvtV2 (inside ``PvtV2Model``), per stage
#: ``i`` = 1..4 (transformers counts ``layers.{i-1}``) and block ``j``. The fused ``attn.kv``
#: linear is split into ``attention.key`` (rows ``[:C]``) and ``attention.value`` (``[C:]``).
PVT_STAGE_MAP: dict[str, str] = {
    "patch_embed{i}.proj": "encoder.layers.{i-1}.patch_embedding.proj",
    "patch_embed{i}.norm": "encoder.layers.{i-1}.patch_embedding.layer_norm",
    "norm{i}": "encoder.layers.{i-1}.layer_norm",
}
#: original ``block{i}.{j}.<key>`` → ``encoder.layers.{i-1}.blocks.{j}.<value>``
PVT_BLOCK_MAP: dict[str, str | tuple[str, str]] = {
    "norm1": "layer_norm_1",
    "attn.q": "attention.query",
    "attn.kv": ("attention.key", "attention.value"),
    "attn.proj": "attention.proj",
    "attn.sr": "attention.spatial_reduction",
    "attn.norm": "attention.layer_norm",
    "norm2": "layer_norm_2",
    "mlp.fc1": "mlp.dense1",
    "mlp.dwconv.dwconv": "mlp.dwconv.dwconv",
    "mlp.fc2": "mlp.dense2",
}
_RE_STAGE = re.compile(r"^(patch_embed(\d+)\.(?:proj|norm)|norm(\d+))\.(weight|bias)$")
_RE_BLOCK = re.compile(r"^block(\d+)\.(\d+)\.(.+)\.(weight|bias)$")
#: heads of the source models that the ORG network has no use for
_PVT_HEADS = ("head.",)
_HF_HEADS = ("classifier.",)
_ENC = "encoder."  # ORGNet.encoder: orgdata.model.pvt.PvtV2 (transformers' PvtV2Backbone keys)


@dataclass
class InitReport:
    """What :func:`load_init` did. Keys are the network's (``encoder.encoder.layers...``)."""

    source: str
    kind: str  # "huggingface", "pvt", "orgdata"
    loaded: list[str] = field(default_factory=list)
    missing: list[str] = field(default_factory=list)   # network keys left at their random init
    ignored: list[str] = field(default_factory=list)   # source keys dropped by design (heads, neck)

    def summary(self) -> str:
        parts = sorted({k.split(".")[0] for k in self.missing})
        s = f"init from {self.source} ({self.kind}): {len(self.loaded)} tensors loaded"
        if self.missing:
            s += f", {len(self.missing)} not in the source and left randomly initialised ({', '.join(parts)})"
        if self.ignored:
            heads = sorted({k.split(".")[0] for k in self.ignored})
            s += f", {len(self.ignored)} source tensors ignored ({', '.join(heads)})"
        return s

    def to_dict(self) -> dict:
        return {"source": self.source, "kind": self.kind, "loaded": len(self.loaded),
                "missing": self.missing, "ignored": self.ignored}


# reading -------------------------------------------------------------------------------------
def _load_file(p: Path) -> dict[str, torch.Tensor]:
    if p.suffix == ".safetensors":
        from safetensors.torch import load_file  # lazy: only for .safetensors sources

        try:
            return load_file(str(p))
        except Exception as e:  # noqa: BLE001 - name the file
            raise ValueError(f"{p}: not a readable safetensors file ({e})") from None
    try:
        obj = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001
        raise ValueError(f"{p}: not a readable torch weights file ({type(e).__name__}: {e})") from None
    # Unwrap training checkpoints: {"state_dict": ...} (mmdetection), {"model": ...} (DeiT-style).
    for key in ("state_dict", "model", "module"):
        if isinstance(obj, dict) and isinstance(obj.get(key), dict):
            obj = obj[key]
    if not isinstance(obj, dict) or not all(isinstance(v, torch.Tensor) for v in obj.values()):
        raise ValueError(f"{p}: no state dict of tensors in this file")
    if obj and all(k.startswith("module.") for k in obj):  # saved from (Distributed)DataParallel
        obj = {k[len("module."):]: v for k, v in obj.items()}
    return obj


def _hf_weights(d: Path) -> dict[str, torch.Tensor]:
    for single, index in (("model.safetensors", "model.safetensors.index.json"),
                          ("pytorch_model.bin", "pytorch_model.bin.index.json")):
        if (d / single).is_file():
            return _load_file(d / single)
        if (d / index).is_file():
            files = sorted(set(json.loads((d / index).read_text())["weight_map"].values()))
            out: dict[str, torch.Tensor] = {}
            for f in files:
                out.update(_load_file(d / f))
            return out
    raise FileNotFoundError(f"{d}: Hugging Face directory without weights (expected model.safetensors "
                            "or pytorch_model.bin)")


def read_weights(path) -> tuple[dict[str, torch.Tensor], str, dict | None]:
    """``(state_dict, kind, hf_config)`` of an init source (a file or a directory); ``kind`` is
    ``huggingface``, ``pvt`` or ``orgdata``. Keys are as stored (not yet mapped)."""
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"{p}: no such weights file or directory")
    if p.is_dir():
        cfg_p = p / "config.json"
        if cfg_p.is_file():
            try:
                hf_cfg = json.loads(cfg_p.read_text())
            except json.JSONDecodeError as e:
                raise ValueError(f"{cfg_p}: not valid JSON ({e})") from None
            if hf_cfg.get("model_type") == "pvt_v2":
                return _hf_weights(p), "huggingface", hf_cfg
            if "network" in hf_cfg and "train" in hf_cfg and (p / "checkpoints" / "latest.json").is_file():
                info = json.loads((p / "checkpoints" / "latest.json").read_text())
                return _load_file(p / "checkpoints" / info["weights"]), "orgdata", None
            raise ParameterError(f"{cfg_p}: model_type {hf_cfg.get('model_type')!r} is not a PvtV2 "
                                 "('pvt_v2'); $init takes PvtV2 weights only")
        raise ValueError(f"{p}: neither a Hugging Face save_pretrained directory (config.json) nor an "
                         "orgdata run directory (config.json + checkpoints/latest.json)")
    sd = _load_file(p)
    if any(_RE_STAGE.match(k.removeprefix("backbone.")) for k in sd):
        return sd, "pvt", None
    if any(k.startswith(("pvt_v2.encoder.", "encoder.layers.")) for k in sd):
        return sd, "huggingface", None
    return sd, "orgdata", None


# mapping -------------------------------------------------------------------------------------
def pvt_to_hf(sd: dict[str, torch.Tensor]) -> tuple[dict[str, torch.Tensor], list[str], list[str]]:
    """Original PVTv2 keys → transformers ``PvtV2Model`` keys (:data:`PVT_STAGE_MAP` and :data:`PVT_BLOCK_MAP`).

    Returns ``(mapped, ignored, unknown)``: ``ignored`` are heads and, when the file carries a
    ``backbone.`` prefix, everything outside the backbone; ``unknown`` are keys of no known form."""
    ignored, unknown = [], []
    if any(k.startswith("backbone.") for k in sd):
        ignored = [k for k in sd if not k.startswith("backbone.")]
        sd = {k[len("backbone."):]: v for k, v in sd.items() if k.startswith("backbone.")}
    out: dict[str, torch.Tensor] = {}
    for k, v in sd.items():
        if k.startswith(_PVT_HEADS):
            ignored.append(k)
        elif m := _RE_STAGE.match(k):
            i = int(m[2] or m[3])
            pattern = re.sub(r"\d+", "{i}", m[1], count=1)
            out[PVT_STAGE_MAP[pattern].replace("{i-1}", str(i - 1)) + f".{m[4]}"] = v
        elif (m := _RE_BLOCK.match(k)) and m[3] in PVT_BLOCK_MAP:
            base = f"encoder.layers.{int(m[1]) - 1}.blocks.{int(m[2])}"
            dst, wb = PVT_BLOCK_MAP[m[3]], m[4]
            if isinstance(dst, tuple):  # the fused key/value linear
                if v.shape[0] % 2:
                    raise ValueError(f"{k}: fused key/value tensor of shape {tuple(v.shape)} has an odd "
                                     "first dimension (expected 2 × hidden size)")
                c = v.shape[0] // 2
                out[f"{base}.{dst[0]}.{wb}"] = v[:c].clone()
                out[f"{base}.{dst[1]}.{wb}"] = v[c:].clone()
            else:
                out[f"{base}.{dst}.{wb}"] = v
        else:
            unknown.append(k)
    return out, ignored, unknown


def _check_hf_config(hf_cfg: dict, net, where: str) -> None:
    c = net.cfg
    pairs = {"depths": c.depths, "hidden_sizes": c.hidden_sizes, "num_attention_heads": c.num_heads,
             "mlp_ratios": c.mlp_ratios, "sr_ratios": c.sr_ratios}
    diff = [f"{k} {list(hf_cfg[k])} (file) vs {list(v)} (network)" for k, v in pairs.items()
            if k in hf_cfg and list(hf_cfg[k]) != list(v)]
    if hf_cfg.get("linear_attention"):
        diff.append("linear_attention true (file) vs false (network)")
    if diff:
        raise ValueError(f"{where}: this PvtV2 does not match the network: " + "; ".join(diff))


def load_init(net, path) -> InitReport:
    """Load initial weights into ``net`` (an :class:`~orgdata.model.network.ORGNet`) in place;
    see the module docstring for the sources. Raises ``ValueError`` on any shape mismatch, on
    keys that fit nowhere and on encoder keys missing from an encoder source."""
    src = Path(path)
    sd, kind, hf_cfg = read_weights(src)
    if hf_cfg is not None:
        _check_hf_config(hf_cfg, net, str(src))
    own = net.state_dict()
    ignored: list[str] = []
    unknown: list[str] = []
    if kind == "pvt":
        hf, ignored, unknown = pvt_to_hf(sd)
        mapped = {_ENC + k: v for k, v in hf.items()}
    elif kind == "huggingface":
        mapped = {}
        for k, v in sd.items():
            if k.startswith(_HF_HEADS):
                ignored.append(k)
            else:
                mapped[_ENC + k.removeprefix("pvt_v2.")] = v
    else:  # our own keys: the whole network, or the encoder (a PvtV2Backbone state dict) alone
        mapped = sd if any(k in own for k in sd) else {_ENC + k: v for k, v in sd.items()}
    unknown += [k for k in mapped if k not in own]
    bad = [f"{k}: {tuple(v.shape)} in the file, {tuple(own[k].shape)} in the network"
           for k, v in mapped.items() if k in own and tuple(v.shape) != tuple(own[k].shape)]
    if bad:
        raise ValueError(f"{src}: {len(bad)} shape mismatches, e.g. " + "; ".join(bad[:3]))
    if unknown:
        raise ValueError(f"{src}: {len(unknown)} keys fit no part of the network, e.g. {unknown[:3]} "
                         f"(read as {kind} weights)")
    loaded = [k for k in own if k in mapped]
    if not loaded:
        raise ValueError(f"{src}: no tensor of this file belongs to the network")
    missing = [k for k in own if k not in mapped]
    encoder_only = kind != "orgdata" or all(k.startswith(_ENC) for k in mapped)
    gaps = [k for k in missing if k.startswith(_ENC)] if encoder_only else missing
    if gaps:
        raise ValueError(f"{src}: {len(gaps)} network tensors are not in the file, e.g. {gaps[:3]} "
                         "(a model of other depths or widths?)")
    net.load_state_dict({k: mapped[k] for k in loaded}, strict=False)
    return InitReport(str(src), kind, loaded, missing, ignored)
