"""The feature cache held whole in device memory (``data.features_device``), here with the CPU
standing in for a GPU: the same batches as the memory-mapped cache, every sample once per epoch
(also as DDP ranks), refused with the sizes when it does not fit; and packed batches that pin and
move one tensor per field."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from counting import CountingBackbone, tiny_datamodule

from oia_lightning.data import features
from oia_lightning.data import resident as resident_module
from oia_lightning.data.features import collate_features
from oia_lightning.data.resident import ResidentLoader, ResidentSplit
from oia_lightning.experiments import cache
from oia_lightning.models.backbones import BackboneOutput


def _cached(tiny_root, tmp_path, scale=1.0, shard_size=2):
    backbone = CountingBackbone()
    backbone.scale = scale
    folder = cache.build(
        tmp_path / f"c{scale}",
        backbone,
        tiny_datamodule(tiny_root),
        splits=["val"],
        shard_size=shard_size,
        progress=False,
    )
    dm = tiny_datamodule(tiny_root, features=str(folder))
    return dm.feature_cache.split("val"), dm.split_data("val").samples


def _assert_same(a: BackboneOutput, b: BackboneOutput) -> None:
    torch.testing.assert_close(a.global_features, b.global_features, rtol=0, atol=0)
    torch.testing.assert_close(a.image_sizes, b.image_sizes, rtol=0, atol=0)
    for name in ("object_features", "boxes", "scores", "classes"):
        got, want = getattr(a, name), getattr(b, name)
        assert len(got) == len(want), name
        for g, w in zip(got, want):
            torch.testing.assert_close(g, w, rtol=0, atol=0)


@pytest.mark.parametrize("scale", [1.0, 1e-7])  # 1e-7: shards stored scaled (a random detector's features)
def test_resident_batches_equal_the_memory_mapped_ones(tiny_root, tmp_path, scale):
    split, samples = _cached(tiny_root, tmp_path, scale)
    samples = samples[::-1]  # the split's order need not be the cache's (e.g. a cache that holds more)
    resident = ResidentSplit(split, samples, "cpu")
    assert len(resident) == len(samples) and resident.nbytes > 0
    picks = np.array([3, 0, 2, 2, len(samples) - 1])  # any order, repeats allowed
    batch = resident.batch(picks)
    want = collate_features([split.item(samples[i].image_path.name)["features"] for i in picks])
    assert sum(want.num_objects) > len(picks)  # several objects per image: the offsets matter
    _assert_same(batch["features"], want)
    assert batch["file_name"] == [samples[i].image_path.name for i in picks]
    torch.testing.assert_close(batch["actions"], torch.tensor([samples[i].actions for i in picks], dtype=torch.float32))
    torch.testing.assert_close(
        batch["explanations"], torch.tensor([samples[i].explanations for i in picks], dtype=torch.float32)
    )


def test_a_split_that_does_not_fit_is_refused_with_both_sizes(tiny_root, tmp_path, monkeypatch):
    split, samples = _cached(tiny_root, tmp_path)
    monkeypatch.setattr(resident_module, "_free_bytes", lambda device: 1000)
    with pytest.raises(features.CacheError, match=r"take 0\.00 GB, but cpu has 0\.00 GB free.*features_device: null"):
        ResidentSplit(split, samples, "cpu")


def test_every_sample_once_per_epoch_and_a_new_order_each_epoch(tiny_root, tmp_path):
    split, samples = _cached(tiny_root, tmp_path)
    resident = ResidentSplit(split, samples, "cpu")
    loader = ResidentLoader(resident, batch_size=3, shuffle=True, seed=7)
    orders = [[n for b in loader for n in b["file_name"]] for _ in range(2)]
    assert len(orders[0]) == len(samples) == len(loader) * 3 - (-len(samples) % 3)
    assert sorted(orders[0]) == sorted(orders[1]) == sorted(s.image_path.name for s in samples)
    assert orders[0] != orders[1]
    epoch = ResidentLoader(resident, batch_size=3, shuffle=True, seed=7, epoch=lambda: 0)  # the trainer's epoch
    assert [[n for b in epoch for n in b["file_name"]] for _ in range(2)] == [orders[0], orders[0]]


def test_ddp_ranks_share_the_split_every_sample_scored_once(tiny_root, tmp_path):
    split, samples = _cached(tiny_root, tmp_path)
    resident = ResidentSplit(split, samples, "cpu")
    world = 4
    assert len(samples) % world  # the shares cannot be even without padding
    scored, steps = [], set()
    for rank in range(world):
        batches = list(ResidentLoader(resident, batch_size=2, rank=rank, world_size=world))
        steps.add(len(batches))
        scored += [n for b in batches for n, pad in zip(b["file_name"], b["padding"].tolist()) if not pad]
    assert len(steps) == 1  # every rank runs the same number of batches
    assert sorted(scored) == sorted(s.image_path.name for s in samples)
    train = [
        [n for b in ResidentLoader(resident, 2, shuffle=True, rank=r, world_size=world) for n in b["file_name"]]
        for r in range(world)
    ]
    assert len({len(t) for t in train}) == 1 and len(set(sum(train, []))) == len(
        sum(train, [])
    )  # equal, disjoint shares


def test_validate_from_the_resident_cache_gives_the_same_metrics(tiny_root, tmp_path):
    from lightning.pytorch import Trainer, seed_everything

    from oia_lightning.models.global_module import GlobalModule
    from oia_lightning.models.heads import OIAHead
    from oia_lightning.models.oia_module import OIAModule
    from oia_lightning.models.selectors import TopKSelector

    folder = cache.build(tmp_path / "c", CountingBackbone(), tiny_datamodule(tiny_root), splits=["val"], progress=False)
    seed_everything(0)
    model = OIAModule(CountingBackbone(), OIAHead(dropout=0.0), GlobalModule(), TopKSelector(k=2))
    metrics = []
    for device in (None, "cpu"):
        dm = tiny_datamodule(tiny_root, features=str(folder), features_device=device)
        trainer = Trainer(logger=False, enable_progress_bar=False, enable_model_summary=False, accelerator="cpu")
        metrics.append(trainer.validate(model, datamodule=dm, verbose=False)[0])
        assert isinstance(trainer.val_dataloaders, ResidentLoader) == (device is not None)
    assert metrics[0].keys() == metrics[1].keys() and "val/action_mf1" in metrics[0]
    assert metrics[1] == pytest.approx(metrics[0], rel=1e-6)


def test_features_device_needs_a_cache_and_a_known_device(tiny_root):
    with pytest.raises(ValueError, match="set data.features"):
        tiny_datamodule(tiny_root, features_device="cpu")


def test_a_packed_batch_moves_and_pins_one_tensor_per_field(tiny_root, tmp_path, monkeypatch):
    split, samples = _cached(tiny_root, tmp_path)
    batch = collate_features([split.item(s.image_path.name)["features"] for s in samples[:4]])
    assert batch.packed_objects is not None
    moved = []
    real_to = torch.Tensor.to
    monkeypatch.setattr(torch.Tensor, "to", lambda self, *a, **k: (moved.append(self.shape), real_to(self, *a, **k))[1])
    out = batch.to("cpu")
    assert len(moved) == 2 + 4  # the scene maps, the image sizes, and one per object field
    _assert_same(out, batch)
    unpacked = BackboneOutput(
        batch.global_features,
        list(batch.object_features),
        list(batch.boxes),
        list(batch.scores),
        list(batch.classes),
        batch.image_sizes,
    )
    moved.clear()
    _assert_same(unpacked.to("cpu"), batch)
    assert len(moved) == 2 + 4 * 4  # one per image and field
