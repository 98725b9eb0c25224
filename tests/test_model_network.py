"""Network shapes and parameter counts (initial weights: test_model_init.py)."""
import pytest

torch = pytest.importorskip("torch")
pytestmark = pytest.mark.torch

from orgdata.model.network import build_network, count_parameters  # noqa: E402


def test_tiny_counts_and_full_resolution_output():
    net = build_network("tiny")
    assert count_parameters(net) == 3_813_829
    assert count_parameters(net.encoder) == 3_409_760  # PVTv2-b0 widths
    with torch.no_grad():
        y = net.eval()(torch.rand(1, 3, 72, 100))
        d = build_network("tiny", out_channels=1).eval()(torch.rand(1, 3, 72, 100))
    assert y.shape == (1, 5, 72, 100) and d.shape == (1, 1, 72, 100)  # org / depth objective


def test_b3_counts():
    net = build_network("b3")
    assert count_parameters(net.encoder) == 44_725_696  # PVTv2-b3 features only
    assert count_parameters(net) == 47_920_261  # + SegFormer head (embed 768) + stem
    assert 47e6 < count_parameters(net) < 49e6


#: one unusual PVTv2 shape: uneven depths and widths, so that no constant of b0 or b3 can hide
PVT_SHAPE = dict(depths=[2, 1, 3, 1], hidden_sizes=[16, 32, 40, 64], mlp_ratios=[8, 8, 4, 4], sr_ratios=[8, 4, 2, 1])
PVT_HEADS = [1, 2, 5, 8]


def _ours(drop_path_rate=0.0):
    from orgdata.model.pvt import PvtV2

    return PvtV2(num_heads=PVT_HEADS, drop_path_rate=drop_path_rate, **PVT_SHAPE)


def _reference(drop_path_rate=0.0):
    """transformers' PvtV2Backbone (``transformers/models/pvt_v2/modeling_pvt_v2.py``, the
    reference, from the dev extra) of the same shape."""
    from transformers import PvtV2Backbone, PvtV2Config

    return PvtV2Backbone(PvtV2Config(num_attention_heads=PVT_HEADS, drop_path_rate=drop_path_rate,
                                     out_features=["stage1", "stage2", "stage3", "stage4"], **PVT_SHAPE))


def test_encoder_is_transformers_pvtv2_key_for_key_and_bit_for_bit():
    """The same state-dict keys and shapes as transformers' PvtV2Backbone, and from the same
    weights the same four feature maps, bit for bit: in evaluation, and in training with
    stochastic depth from the same seed, gradients included."""
    torch.manual_seed(0)
    ours, ref = _ours(drop_path_rate=0.3), _reference(drop_path_rate=0.3)
    assert {k: v.shape for k, v in ours.state_dict().items()} == {k: v.shape for k, v in ref.state_dict().items()}
    ours.load_state_dict(ref.state_dict(), strict=True)
    x = torch.rand(2, 3, 50, 70)  # not a multiple of 32: the strided convs round up
    with torch.no_grad():
        a, b = ours.eval()(x), ref.eval()(pixel_values=x).feature_maps
    assert [t.shape[1:] for t in a] == [(16, 13, 18), (32, 7, 9), (40, 4, 5), (64, 2, 3)]
    assert all(torch.equal(s, t) for s, t in zip(a, b))

    ours.train(), ref.train()
    torch.manual_seed(7)
    a = ours(x)
    torch.manual_seed(7)
    b = ref(pixel_values=x).feature_maps
    assert all(torch.equal(s, t) for s, t in zip(a, b))
    sum(t.square().mean() for t in a).backward()
    sum(t.square().mean() for t in b).backward()
    grads = dict(ref.named_parameters())
    assert all(torch.equal(p.grad, grads[k].grad) for k, p in ours.named_parameters())
    # stochastic depth is live: another seed drops other samples' branches
    torch.manual_seed(8)
    assert not torch.equal(ours(x)[-1], a[-1])


def test_a_seed_gives_transformers_initial_weights_bit_for_bit():
    """From one seed, the same initial weights as transformers' PvtV2Backbone, and the random
    stream left where transformers leaves it (so the decoder, built next, is initialised as
    before too): a run's seed reproduces runs made with transformers' encoder."""
    torch.manual_seed(1)
    ours = _ours()
    after_ours = torch.rand(4)
    torch.manual_seed(1)
    ref = _reference()
    theirs = ref.state_dict()
    after_ref = torch.rand(4)
    assert all(torch.equal(v, theirs[k]) for k, v in ours.state_dict().items())
    assert torch.equal(after_ours, after_ref)
    w = ours.state_dict()
    assert abs(float(w["encoder.layers.2.blocks.1.attention.query.weight"].std()) - 0.02) < 0.002  # trunc. normal
    assert float(w["encoder.layers.0.patch_embedding.proj.weight"].std()) > 0.05  # He: sqrt(2 / (7·7·16))


def test_training_and_prediction_never_import_transformers():
    """The encoder is orgdata's own: a process that builds, trains and predicts with the network
    never loads transformers (~3 CPU-s at every start-up; the train extra does not install it)."""
    import subprocess
    import sys

    code = ("import sys\nimport orgdata.model.train, orgdata.model.predict, orgdata.model.distributed\n"
            "from orgdata.model.network import build_network\nbuild_network('tiny')\n"
            "print(sorted(m for m in sys.modules if m.split('.')[0] == 'transformers'))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0 and r.stdout.strip() == "[]", r.stdout + r.stderr
