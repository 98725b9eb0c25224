"""Training backgrounds: the object over a solid colour / gradient / image crop with its contact
shadow; labels untouched, object pixels equal the render, seeded draws, clear errors."""
import dataclasses

import numpy as np
import pytest
from PIL import Image

from orgdata.model.backgrounds import BackgroundConfig, composite, draw_background

H, W = 24, 32


def _object(rng):
    img = rng.uniform(0, 1, (H, W, 3)).astype(np.float32)
    alpha = np.zeros((H, W), np.float32)
    alpha[6:18, 8:20] = 1.0
    alpha[6:18, 20] = 0.4  # a soft edge
    shadow = np.zeros((H, W), np.float32)
    shadow[18:22, 4:26] = 0.5
    return img, alpha, shadow


@pytest.mark.parametrize("kind", ["solid", "gradient", "image"])
def test_composite_formula_object_pixels_and_shadow(kind, tmp_path):
    rng0 = np.random.default_rng(0)
    img, alpha, shadow = _object(rng0)
    Image.fromarray(rng0.integers(0, 256, (50, 70, 3), dtype=np.uint8)).save(tmp_path / "a.png")
    cfg = BackgroundConfig(kinds=(kind,), p=1.0, image_dir=str(tmp_path), shadow_opacity=(0.7, 0.7))
    out = composite(img, alpha, shadow, np.random.default_rng(5), cfg)
    bg = draw_background(H, W, np.random.default_rng(5), cfg)  # the same draw, independently
    assert out.shape == (H, W, 3) and out.dtype == np.float32
    on = alpha == 1
    np.testing.assert_array_equal(out[on], img[on])  # the object's pixels are the render's
    expect = img * alpha[..., None] + bg * np.clip(1 - alpha - 0.7 * shadow, 0, 1)[..., None]
    np.testing.assert_allclose(out, expect, atol=1e-6)
    free = (alpha == 0) & (shadow == 0)
    np.testing.assert_allclose(out[free], bg[free], atol=1e-6)
    assert (out[shadow > 0] < bg[shadow > 0] + 1e-6).all()  # the shadow darkens the background
    assert float(bg.std()) > 0 or kind == "solid"
    # seeded: the same generator state gives the same picture
    np.testing.assert_array_equal(out, composite(img, alpha, shadow, np.random.default_rng(5), cfg))


def test_black_and_probability():
    img, alpha, shadow = _object(np.random.default_rng(1))
    assert composite(img, alpha, shadow, np.random.default_rng(0), BackgroundConfig(kinds=("black",), p=1.0)) is None
    cfg = BackgroundConfig(kinds=("solid",), p=0.25)
    got = [composite(img, alpha, None, np.random.default_rng(s), cfg) is not None for s in range(400)]
    assert 0.15 < np.mean(got) < 0.35


def test_image_crops_cover_the_view_and_vary(tmp_path):
    for i, size in enumerate([(10, 12), (400, 90)]):  # smaller than the view, and very elongated
        Image.fromarray(np.full(size + (3,), 40 * (i + 1), np.uint8)).save(tmp_path / f"b{i}.jpg")
    cfg = BackgroundConfig(kinds=("image",), p=1.0, image_dir=str(tmp_path))
    seen = set()
    for s in range(12):
        bg = draw_background(H, W, np.random.default_rng(s), cfg)
        assert bg.shape == (H, W, 3)
        seen.add(round(float(bg.mean()) * 255))
    assert len(seen) == 2  # both files drawn


def test_errors_name_the_problem(tmp_path):
    with pytest.raises(ValueError, match="each must be one of black, solid, gradient, image"):
        BackgroundConfig(kinds=("checker",))
    with pytest.raises(ValueError, match="needs an image folder"):
        BackgroundConfig(kinds=("image",))
    with pytest.raises(ValueError, match="no such folder"):
        BackgroundConfig(kinds=("image",), image_dir=str(tmp_path / "nope")).check()
    (tmp_path / "e").mkdir()
    with pytest.raises(ValueError, match="holds no images"):
        BackgroundConfig(kinds=("image",), image_dir=str(tmp_path / "e")).check()
    (tmp_path / "e" / "broken.png").write_bytes(b"not a png")
    cfg = BackgroundConfig(kinds=("image",), p=1.0, image_dir=str(tmp_path / "e"))
    with pytest.raises(ValueError, match="broken.png: cannot read it"):
        draw_background(H, W, np.random.default_rng(0), cfg)


# --- in the loader ------------------------------------------------------------------------
torch = pytest.importorskip("torch")


@pytest.fixture(scope="module")
def shadow_shards(tmp_path_factory):
    """4 procedural objects × 2 views at 48², each row with a contact-shadow channel below the object."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from orgdata.dataset.format import decode_labels, decode_png, encode_labels
    from orgdata.model._testdata import write_shards

    root = tmp_path_factory.mktemp("bgds")
    (p,) = write_shards(root, [f"o{i}" for i in range(4)], views=2, size=48)
    t = pq.read_table(p)
    payload = []
    for b, png in zip(t["labels_exr"].to_pylist(), t["rgb_png"].to_pylist()):
        a = decode_png(png["bytes"])[..., 3] / 255.0
        sa = np.zeros_like(a)
        sa[-12:] = 0.8
        payload.append(encode_labels({**decode_labels(b), "shadow_alpha": ((1 - a) * sa).astype(np.float16)}))
    i = t.schema.get_field_index("labels_exr")
    t = t.set_column(i, t.schema.field(i), pa.array(payload, type=pa.binary()))
    pq.write_table(t, p, row_group_size=16)
    return root


@pytest.mark.parametrize("augment", [False, True])
def test_loader_labels_untouched_object_pixels_equal_render(shadow_shards, augment):
    from orgdata.model.data import ShardDataset

    cfg = BackgroundConfig(kinds=("gradient",), p=1.0, shadow_opacity=(1.0, 1.0))
    plain = ShardDataset(shadow_shards, "all", size=48, augment=augment, seed=3)
    bg = ShardDataset(shadow_shards, "all", size=48, augment=augment, seed=3, backgrounds=cfg)
    for i in range(len(plain)):
        key = (i, 100 + i) if augment else i
        a, b = plain[key], bg[key]
        for k in ("target", "valid", "mask", "K"):
            assert torch.equal(a[k], b[k]), k
        if not augment:  # same geometry, no jitter: object pixels are the premultiplied render
            v = plain.view(i)
            on = torch.from_numpy(v.rgba[..., 3] == 255)
            assert torch.equal(a["image"][:, on], b["image"][:, on])
            off = torch.from_numpy(v.rgba[..., 3] == 0)
            assert float(a["image"][:, off].abs().max()) == 0.0 and float(b["image"][:, off].mean()) > 0.05
            # independently: the loader's draw for this item, the stored shadow, the formula
            from orgdata.dataset.format import labels_of
            back = draw_background(48, 48, np.random.default_rng([3, i, 1]), cfg)
            sa = labels_of(bg.record(i), ["shadow_alpha"])["shadow_alpha"].astype(np.float32)
            al = v.rgba[..., 3:4] / 255.0
            want = v.rgba[..., :3] / 255.0 * al + back * np.clip(1 - al - sa[..., None], 0, 1)
            got = b["image"].numpy().transpose(1, 2, 0)
            np.testing.assert_allclose(got, want, atol=0.51 / 255)
            assert (sa > 0).any() and (got[sa > 0.5] < back[sa > 0.5]).all()  # darker in the shadow
    # reproducible: the same (index, aug_seed) gives the same picture; another seed differs
    assert torch.equal(bg[(0, 7)]["image"], bg[(0, 7)]["image"])
    assert not torch.equal(bg[(0, 7)]["image"], bg[(0, 8)]["image"])


def test_train_config_keys_and_validation_default(tmp_path):
    from orgdata.model.train import BUILTIN_CONFIGS, config_from_dict

    cfg = BUILTIN_CONFIGS["tiny"]
    assert cfg.background_config.kinds == ("solid", "gradient") and cfg.background_val is False
    off = config_from_dict({"backgrounds": []}, "t.toml", cfg)
    assert off.background_config is None
    img = config_from_dict({"backgrounds": ["image", "black"], "background_dir": str(tmp_path)}, "t.toml", cfg)
    assert img.background_config.kinds == ("image", "black")
    with pytest.raises(ValueError, match="t.toml: background kinds"):
        config_from_dict({"backgrounds": ["sky"]}, "t.toml", cfg)
    with pytest.raises(ValueError, match="t.toml: 'backgrounds' must be a list of strings"):
        config_from_dict({"backgrounds": [1]}, "t.toml", cfg)
    assert dataclasses.replace(cfg, background_p=0.0).background_config is None
