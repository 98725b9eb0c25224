"""ShardDataset: index from footers, lazy files, encodings, split by object, samplers."""
import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytestmark = pytest.mark.torch

from orgdata.model._testdata import write_shards  # noqa: E402
from orgdata.model.data import ShardDataset, StepBatchSampler, split_of  # noqa: E402

OBJECTS = [f"obj-{i}" for i in range(8)]


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    root = tmp_path_factory.mktemp("ds")
    # 8 objects x 3 views = 24 rows in 2 files (16 + 8), row groups of 5 rows.
    write_shards(root, OBJECTS, views=3, views_per_shard=16, row_group_size=5)
    return root


def test_index_len_and_getitem(shards):
    ds = ShardDataset(shards, "all", size=64)
    assert len(ds) == 24 and len(ds.paths) == 2
    assert ds.index.group.max() == 3  # 16 rows → groups of 5,5,5,1
    assert ds._cache is None  # no payload read yet
    item = ds[17]
    assert item["image"].shape == (3, 64, 64) and item["image"].dtype == torch.float32
    assert item["target"].shape == (5, 64, 64) and item["valid"].dtype == torch.bool
    assert ds._cache_key == (1, 0)
    rec = ds.record(17)
    v = ds.view(17)
    m = v.mask
    t = item["target"].numpy()
    valid = item["valid"].numpy()
    # ph / H on the object only; latitude λ/π + ½ and (sin, cos) of atan2(up_y, up_x) everywhere
    assert np.array_equal(valid[0], m) and valid[2].all()
    np.testing.assert_allclose(t[0][m], v.ph_front_px[m] / 64, rtol=1e-6)
    # stored latitude is float16 (~1e-4 rad); the targets use the exact closed form
    np.testing.assert_allclose(t[2], v.latitude / np.pi + 0.5, atol=1e-4)
    np.testing.assert_allclose(t[3], v.up_y, atol=2e-3)
    np.testing.assert_allclose(t[4], v.up_x, atol=2e-3)
    assert rec["object_id"] == OBJECTS[17 // 3]
    # premultiplied RGB: black off the object
    assert float(item["image"][:, ~torch.from_numpy(m)].abs().max()) == 0.0


def test_split_by_object_disjoint_and_deterministic(shards):
    tr = ShardDataset(shards, "train", val_fraction=0.3)
    va = ShardDataset(shards, "val", val_fraction=0.3)
    assert len(tr) + len(va) == 24 and len(va) > 0 and len(tr) > 0
    assert not set(tr.object_ids) & set(va.object_ids)
    assert set(va.object_ids) == {o for o in OBJECTS if split_of(o, 0.3) == "val"}
    assert ShardDataset(shards, "val", val_fraction=0.3).object_ids == va.object_ids
    assert len(va) % 3 == 0  # every view of a val object is in val


def test_workers_and_distributed_sampler(shards):
    ds = ShardDataset(shards, "all", size=32, augment=True)
    seen = []
    for rank in range(2):
        s = torch.utils.data.distributed.DistributedSampler(ds, num_replicas=2, rank=rank, shuffle=True, seed=1)
        dl = torch.utils.data.DataLoader(ds, batch_size=4, sampler=s, num_workers=2)
        for b in dl:
            assert b["image"].shape[1:] == (3, 32, 32)
            seen += b["index"].tolist()
    assert sorted(seen) == list(range(24))


def test_step_sampler_reproducible(shards):
    ds = ShardDataset(shards, "all", size=32, augment=True)
    a = StepBatchSampler(ds, 4, steps=20, seed=3)
    b = StepBatchSampler(ds, 4, steps=20, seed=3, start_step=7)
    assert list(a)[7:] == list(b)
    first_epoch = [i for s in range(6) for i, _ in a.batch(s)]
    assert sorted(first_epoch) == list(range(24))
    k = a.batch(2)[1]
    np.testing.assert_array_equal(ds[k]["target"].numpy(), ds[k]["target"].numpy())
    # ranks split each global batch
    r0 = StepBatchSampler(ds, 2, steps=5, seed=3, rank=0, world_size=2).batch(1)
    r1 = StepBatchSampler(ds, 2, steps=5, seed=3, rank=1, world_size=2).batch(1)
    assert r0 + r1 == a.batch(1)


def test_bad_shard_named(tmp_path):
    (tmp_path / "shards").mkdir()
    (tmp_path / "shards" / "broken.parquet").write_bytes(b"not parquet")
    with pytest.raises(ValueError, match="broken.parquet"):
        ShardDataset(tmp_path)
    with pytest.raises(FileNotFoundError, match="no shards"):
        ShardDataset(tmp_path / "nothing")

