"""Network shapes and parameter counts."""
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
    assert y.shape == (1, 5, 72, 100)


def test_b3_counts():
    net = build_network("b3")
    assert count_parameters(net.encoder) == 44_725_696  # PVTv2-b3 features only
    assert count_parameters(net) == 47_920_261  # + SegFormer head (embed 768) + stem
    assert 47e6 < count_parameters(net) < 49e6


def test_init_weights_roundtrip(tmp_path):
    from safetensors.torch import save_file

    a, b = build_network("tiny"), build_network("tiny")
    save_file({k: v.contiguous() for k, v in a.encoder.state_dict().items()}, str(tmp_path / "enc.safetensors"))
    c = build_network("tiny", init=tmp_path / "enc.safetensors")
    k = "encoder.encoder.block.0.0.attention.self.query.weight"
    k = k if k in c.state_dict() else next(x for x in c.state_dict() if x.startswith("encoder."))
    assert torch.equal(c.state_dict()[k], a.state_dict()[k])
    assert not torch.equal(b.state_dict()[k], a.state_dict()[k])
    save_file({"nope": torch.zeros(2)}, str(tmp_path / "bad.safetensors"))
    with pytest.raises(ValueError, match="unknown keys"):
        build_network("tiny", init=tmp_path / "bad.safetensors")
    with pytest.raises(ValueError, match="unknown network"):
        build_network("b7")
