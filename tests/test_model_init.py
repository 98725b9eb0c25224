"""``--init``: Hugging Face PvtV2 directories, original PVTv2 checkpoints, our own weights.

The reference weights are a randomly initialised transformers PvtV2; the original-naming state
dict is built here from the transformers modules (stage by stage, block by block, key and value
fused back into ``attn.kv``), independently of the loader's key map."""
import pytest

torch = pytest.importorskip("torch")
pytestmark = [pytest.mark.torch, pytest.mark.usefixtures("one_torch_thread")]

from orgdata.model.network import NET_CONFIGS, build_network  # noqa: E402

ENC = "encoder."  # ORGNet.encoder: orgdata.model.pvt.PvtV2, keyed as transformers' PvtV2Backbone


def _hf_config(name, **kw):
    from transformers import PvtV2Config

    c = NET_CONFIGS[name]
    return PvtV2Config(depths=list(c.depths), hidden_sizes=list(c.hidden_sizes),
                       num_attention_heads=list(c.num_heads), mlp_ratios=list(c.mlp_ratios),
                       sr_ratios=list(c.sr_ratios), **kw)


def _original_names(hf_sd: dict, cfg) -> dict:
    """The state dict of github.com/whai362/PVT's PyramidVisionTransformerV2 holding the same
    weights as a transformers ``PvtV2Model`` state dict (keys ``encoder.layers...``)."""
    out = {}
    for s, depth in enumerate(cfg.depths):
        L = f"encoder.layers.{s}"
        for wb in ("weight", "bias"):
            out[f"patch_embed{s + 1}.proj.{wb}"] = hf_sd[f"{L}.patch_embedding.proj.{wb}"]
            out[f"patch_embed{s + 1}.norm.{wb}"] = hf_sd[f"{L}.patch_embedding.layer_norm.{wb}"]
            out[f"norm{s + 1}.{wb}"] = hf_sd[f"{L}.layer_norm.{wb}"]
            for j in range(depth):
                B, b = f"{L}.blocks.{j}", f"block{s + 1}.{j}"
                out[f"{b}.norm1.{wb}"] = hf_sd[f"{B}.layer_norm_1.{wb}"]
                out[f"{b}.attn.q.{wb}"] = hf_sd[f"{B}.attention.query.{wb}"]
                out[f"{b}.attn.kv.{wb}"] = torch.cat([hf_sd[f"{B}.attention.key.{wb}"],
                                                      hf_sd[f"{B}.attention.value.{wb}"]], dim=0)
                out[f"{b}.attn.proj.{wb}"] = hf_sd[f"{B}.attention.proj.{wb}"]
                if cfg.sr_ratios[s] > 1:
                    out[f"{b}.attn.sr.{wb}"] = hf_sd[f"{B}.attention.spatial_reduction.{wb}"]
                    out[f"{b}.attn.norm.{wb}"] = hf_sd[f"{B}.attention.layer_norm.{wb}"]
                out[f"{b}.norm2.{wb}"] = hf_sd[f"{B}.layer_norm_2.{wb}"]
                out[f"{b}.mlp.fc1.{wb}"] = hf_sd[f"{B}.mlp.dense1.{wb}"]
                out[f"{b}.mlp.dwconv.dwconv.{wb}"] = hf_sd[f"{B}.mlp.dwconv.dwconv.{wb}"]
                out[f"{b}.mlp.fc2.{wb}"] = hf_sd[f"{B}.mlp.dense2.{wb}"]
    return out


def _assert_encoder_equal(net, hf_sd):
    own = net.state_dict()
    enc = {k for k in own if k.startswith(ENC)}
    assert enc == {ENC + k for k in hf_sd}  # every encoder tensor, nothing else
    for k, v in hf_sd.items():
        assert torch.equal(own[ENC + k], v), k


def test_b3_from_huggingface_dir_and_from_original_pvt_checkpoint(tmp_path):
    from transformers import PvtV2Model

    torch.manual_seed(3)
    hf = PvtV2Model(_hf_config("b3")).eval()
    hf.save_pretrained(tmp_path / "hf")
    hf_sd = {k: v.clone() for k, v in hf.state_dict().items()}

    net = build_network("b3", init=tmp_path / "hf")
    _assert_encoder_equal(net, hf_sd)
    rep = net.init_report
    assert rep.kind == "huggingface" and len(rep.loaded) == len(hf_sd) and not rep.ignored
    assert rep.missing and all(not k.startswith(ENC) for k in rep.missing)  # decoder, stem, head
    # The loaded encoder computes what the transformers model computes.
    x = torch.rand(1, 3, 64, 64)
    with torch.no_grad():
        ours = net.eval().encoder(x)[-1]
        ref = hf(pixel_values=x).last_hidden_state
    assert torch.equal(ours, ref)

    # The same weights in the original code base's names, as an mmdetection COCO checkpoint:
    # wrapped in "state_dict", the backbone prefixed, a neck and heads alongside.
    orig = _original_names(hf_sd, NET_CONFIGS["b3"])
    assert "block3.17.attn.kv.weight" in orig and "block4.0.attn.sr.weight" not in orig
    ckpt = {"meta": {"epoch": 12}, "state_dict": {**{f"backbone.{k}": v for k, v in orig.items()},
                                                   "neck.lateral_convs.0.conv.weight": torch.zeros(256, 64, 1, 1),
                                                   "rpn_head.rpn_cls.weight": torch.zeros(3, 256, 1, 1)}}
    torch.save(ckpt, tmp_path / "mask_rcnn_pvt_v2_b3_fpn_1x_coco.pth")
    net2 = build_network("b3", init=tmp_path / "mask_rcnn_pvt_v2_b3_fpn_1x_coco.pth")
    _assert_encoder_equal(net2, hf_sd)
    rep2 = net2.init_report
    assert rep2.kind == "pvt" and len(rep2.loaded) == len(hf_sd)
    assert sorted(rep2.ignored) == ["neck.lateral_convs.0.conv.weight", "rpn_head.rpn_cls.weight"]


def test_classification_dir_and_plain_pvt_classification_checkpoint(tmp_path):
    from transformers import PvtV2ForImageClassification

    torch.manual_seed(0)
    clf = PvtV2ForImageClassification(_hf_config("tiny", num_labels=7))
    clf.save_pretrained(tmp_path / "clf")
    hf_sd = {k[len("pvt_v2."):]: v for k, v in clf.state_dict().items() if k.startswith("pvt_v2.")}
    net = build_network("tiny", init=tmp_path / "clf")
    _assert_encoder_equal(net, hf_sd)
    assert sorted(net.init_report.ignored) == ["classifier.bias", "classifier.weight"]
    assert "ignored (classifier)" in net.init_report.summary()
    # Decoder, stem and head are not touched by the init: the same random init as without it.
    torch.manual_seed(5)
    a = build_network("tiny", init=tmp_path / "clf")
    torch.manual_seed(5)
    b = build_network("tiny")
    for k in ("head.2.weight", "fuse.0.weight", "stem.0.0.weight", "proj.3.weight"):
        assert torch.equal(a.state_dict()[k], b.state_dict()[k]), k

    # classification/pvt_v2.py checkpoints: a bare state dict with the ImageNet head.
    orig = _original_names(hf_sd, NET_CONFIGS["tiny"])
    orig["head.weight"], orig["head.bias"] = torch.zeros(1000, 256), torch.zeros(1000)
    torch.save(orig, tmp_path / "pvt_v2_b0.pth")
    net2 = build_network("tiny", init=tmp_path / "pvt_v2_b0.pth")
    _assert_encoder_equal(net2, hf_sd)
    assert net2.init_report.ignored == ["head.weight", "head.bias"]


def test_orgdata_weights_whole_network_and_encoder(tmp_path):
    from safetensors.torch import save_file

    torch.manual_seed(1)
    a = build_network("tiny")
    save_file({k: v.contiguous() for k, v in a.state_dict().items()}, str(tmp_path / "full.safetensors"))
    save_file({k: v.contiguous() for k, v in a.encoder.state_dict().items()}, str(tmp_path / "enc.safetensors"))
    full = build_network("tiny", init=tmp_path / "full.safetensors")
    for k, v in a.state_dict().items():
        assert torch.equal(full.state_dict()[k], v), k
    assert full.init_report.kind == "orgdata" and not full.init_report.missing
    enc = build_network("tiny", init=tmp_path / "enc.safetensors")
    _assert_encoder_equal(enc, a.encoder.state_dict())
    assert not torch.equal(enc.state_dict()["head.2.weight"], a.state_dict()["head.2.weight"])


def test_mismatches_fail_and_name_the_problem(tmp_path):
    from safetensors.torch import save_file
    from transformers import PvtV2Model

    a = build_network("tiny")
    save_file({k: v.contiguous() for k, v in a.state_dict().items()}, str(tmp_path / "full.safetensors"))
    # An ORG checkpoint (5 output channels) into a depth network (1 channel): shape mismatch.
    with pytest.raises(ValueError, match=r"shape mismatch.*head\.2\.weight: \(5, 16, 1, 1\) in the file, "
                                         r"\(1, 16, 1, 1\) in the network"):
        build_network("tiny", init=tmp_path / "full.safetensors", out_channels=1)
    # An original checkpoint with a wrong width somewhere.
    hf_sd = PvtV2Model(_hf_config("tiny")).state_dict()
    orig = _original_names(hf_sd, NET_CONFIGS["tiny"])
    orig["block2.1.mlp.fc1.weight"] = torch.zeros(256, 64)  # mlp ratio 4, not 8
    torch.save(orig, tmp_path / "wide.pth")
    with pytest.raises(ValueError, match=r"wide\.pth: 1 shape mismatch.*blocks\.1\.mlp\.dense1\.weight"):
        build_network("tiny", init=tmp_path / "wide.pth")
    # Fewer blocks than the network (another PVTv2 size): refused, not half-loaded.
    short = {k: v for k, v in _original_names(hf_sd, NET_CONFIGS["tiny"]).items()
             if not k.startswith("block3.1.")}
    torch.save(short, tmp_path / "short.pth")
    with pytest.raises(ValueError, match="not in the file"):
        build_network("tiny", init=tmp_path / "short.pth")
    # A Hugging Face directory of another PvtV2 size: named by its config.
    PvtV2Model(_hf_config("tiny")).save_pretrained(tmp_path / "b0")
    with pytest.raises(ValueError, match=r"does not match the network: depths \[2, 2, 2, 2\] \(file\) "
                                         r"vs \[3, 4, 18, 3\]"):
        build_network("b3", init=tmp_path / "b0")
    save_file({"nope": torch.zeros(2)}, str(tmp_path / "bad.safetensors"))
    with pytest.raises(ValueError, match="fit no part of the network"):
        build_network("tiny", init=tmp_path / "bad.safetensors")
    (tmp_path / "junk.pth").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="junk.pth: not a readable torch weights file"):
        build_network("tiny", init=tmp_path / "junk.pth")
    with pytest.raises(FileNotFoundError, match="no such weights"):
        build_network("tiny", init=tmp_path / "absent.pth")
    with pytest.raises(ValueError, match="unknown network"):
        build_network("b7")
