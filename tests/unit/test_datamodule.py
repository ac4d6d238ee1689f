"""OIADataModule batches, the label-following flip, predict on a folder, worker seeding."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from fixtures_oia import H, Rec, W, actions, make_root, reasons, write_jpeg

from oia_lightning.data.bdd_oia import DatasetError
from oia_lightning.data.datamodule import OIADataModule
from oia_lightning.data.datasets import collate
from oia_lightning.data.transforms import OIATransform, build_augmentations, flip_labels
from oia_lightning.labels import (
    ACTION_FLIP,
    ACTION_KEYS,
    EXPLANATION_FLIP,
    EXPLANATION_KEYS,
    NUM_ACTIONS,
    NUM_EXPLANATIONS,
)


def test_batch_shapes_and_dtypes(tmp_path):
    dm = OIADataModule(str(make_root(tmp_path)), batch_size=3, num_workers=0)
    dm.setup("fit")
    batch = next(iter(dm.train_dataloader()))
    assert batch["image"].dtype == torch.uint8 and batch["image"].shape == (3, 3, H, W)
    assert batch["actions"].dtype == torch.float32 and batch["actions"].shape == (3, NUM_ACTIONS)
    assert batch["explanations"].dtype == torch.float32 and batch["explanations"].shape == (3, NUM_EXPLANATIONS)
    assert batch["orig_size"].dtype == torch.long and batch["orig_size"].tolist() == [[H, W]] * 3
    assert len(batch["file_name"]) == 3 and all(n.endswith(".jpg") for n in batch["file_name"])
    assert len(dm.dataset("val")) == 4


def test_labels_match_the_reader_and_resize_keeps_orig_size(tmp_path):
    root = make_root(tmp_path)
    dm = OIADataModule(str(root), batch_size=4, num_workers=0, image_size=(16, 24))
    dm.setup("test")
    batch = next(iter(dm.test_dataloader()))
    assert batch["image"].shape == (4, 3, 16, 24)
    assert batch["orig_size"].tolist() == [[H, W]] * 4
    samples = {s.file_name: s for s in dm.split_data("test").samples}
    for name, a, e in zip(batch["file_name"], batch["actions"], batch["explanations"]):
        assert tuple(a.int().tolist()) == samples[name].actions
        assert tuple(e.int().tolist()) == samples[name].explanations


def test_rgb_order(tmp_path):
    root = make_root(tmp_path, {"train": [Rec("a.jpg")]})
    image = np.zeros((H, W, 3), np.uint8)
    image[..., 2] = 255  # red in OpenCV's BGR
    import cv2

    cv2.imwrite(str(root / "data" / "a.jpg"), image)
    item = OIADataModule(str(root), num_workers=0).dataset("train")[0]
    r, g, b = item["image"].float().mean(dim=(1, 2)).tolist()
    assert r > 240 and g < 15 and b < 15


def _flip_root(tmp_path, n):
    # Every frame: left half white, right half black; labels say left-ish things.
    recs = [
        Rec(f"{i:02d}.jpg", actions("forward", "left"), reasons("l_on_turn_lane", "no_r_solid_line", "f_road_clear"))
        for i in range(n)
    ]
    root = make_root(tmp_path, {"train": recs, "val": recs[:1]}, write_images=False)
    for r in recs:
        write_jpeg(root / "data" / r.name, mark_left=True)
    return root, recs[0]


def test_hflip_permutes_labels_with_the_image(tmp_path):
    root, rec = _flip_root(tmp_path, 16)
    dm = OIADataModule(str(root), batch_size=16, num_workers=0, hflip=0.5)
    batch = next(iter(dm.train_dataloader()))
    image = batch["image"].float()
    left_bright = image[..., : W // 2].mean(dim=(1, 2, 3)) > image[..., W // 2 :].mean(dim=(1, 2, 3))
    original_a = torch.tensor(rec.category, dtype=torch.float32)
    original_e = torch.tensor(rec.reason, dtype=torch.float32)
    flipped_a, flipped_e = original_a[list(ACTION_FLIP)], original_e[list(EXPLANATION_FLIP)]
    assert 0 < left_bright.sum() < 16  # both cases occur
    for is_original, a, e in zip(left_bright, batch["actions"], batch["explanations"]):
        if is_original:
            assert torch.equal(a, original_a) and torch.equal(e, original_e)
        else:
            assert torch.equal(a, flipped_a) and torch.equal(e, flipped_e)
            assert a[ACTION_KEYS.index("right")] == 1 and a[ACTION_KEYS.index("left")] == 0
            assert e[EXPLANATION_KEYS.index("r_on_turn_lane")] == 1
            assert e[EXPLANATION_KEYS.index("no_l_solid_line")] == 1
    # Evaluation never flips.
    val = next(iter(dm.val_dataloader()))
    assert torch.equal(val["actions"][0], original_a)


def test_flip_labels_swaps_left_and_right_by_name():
    # Written out by hand: what a mirrored frame's labels say, key by key.
    mirrored = {
        "left": "right",
        "l_front_car_turning": "r_front_car_turning",
        "l_on_turn_lane": "r_on_turn_lane",
        "l_traffic_light_allows": "r_traffic_light_allows",
        "no_l_obstacle": "no_r_obstacle",
        "no_l_lane": "no_r_lane",
        "no_l_solid_line": "no_r_solid_line",
    }
    mirrored |= {v: k for k, v in mirrored.items()}
    for keys in (ACTION_KEYS, EXPLANATION_KEYS):
        for key in keys:
            one_hot = np.array([k == key for k in keys], dtype=np.float32)
            a, e = (
                (one_hot, np.zeros(NUM_EXPLANATIONS, np.float32))
                if keys is ACTION_KEYS
                else (np.zeros(NUM_ACTIONS, np.float32), one_hot)
            )
            fa, fe = flip_labels(a, e)
            flipped = fa if keys is ACTION_KEYS else fe
            assert [k for k, v in zip(keys, flipped) if v] == [mirrored.get(key, key)], key
    a, e = np.arange(NUM_ACTIONS), np.arange(NUM_EXPLANATIONS)
    fa, fe = flip_labels(*flip_labels(a, e))
    assert (fa == a).all() and (fe == e).all()  # and twice is no flip


def test_predict_on_folder_of_mixed_size_jpegs(tmp_path):
    folder = tmp_path / "dashcam"
    sizes = {"a.jpg": (30, 40), "b.JPG": (24, 50), "c.jpeg": (30, 40)}
    for name, (h, w) in sizes.items():
        write_jpeg(folder / name, h, w)
    (folder / "notes.txt").write_text("not an image")
    dm = OIADataModule(root=str(tmp_path / "unused"), images=str(folder), batch_size=3, num_workers=0)
    dm.setup("predict")
    batch = next(iter(dm.predict_dataloader()))
    assert batch["file_name"] == ["a.jpg", "b.JPG", "c.jpeg"]
    assert isinstance(batch["image"], list)
    assert [tuple(im.shape) for im in batch["image"]] == [(3, *sizes[n]) for n in batch["file_name"]]
    assert all(im.dtype == torch.uint8 for im in batch["image"])
    assert batch["orig_size"].tolist() == [list(sizes[n]) for n in batch["file_name"]]
    assert "actions" not in batch and "explanations" not in batch
    # With a fixed image_size the same frames stack.
    dm = OIADataModule(images=str(folder), batch_size=3, num_workers=0, image_size=(20, 32))
    assert next(iter(dm.predict_dataloader()))["image"].shape == (3, 3, 20, 32)


def test_predict_defaults_to_the_test_split(tmp_path):
    dm = OIADataModule(str(make_root(tmp_path)), batch_size=4, num_workers=0)
    dm.setup("predict")
    batch = next(iter(dm.predict_dataloader()))
    assert batch["file_name"][0].startswith("test") and "actions" in batch


def test_missing_root_raises_the_reader_sentence(tmp_path):
    dm = OIADataModule(str(tmp_path / "none"), num_workers=0)
    with pytest.raises(DatasetError, match=r"oia data synth --out"):
        dm.setup("fit")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(DatasetError, match=r"^No BDD-OIA label files in .*empty"):
        OIADataModule(str(empty), num_workers=0).setup()


def test_split_with_no_usable_samples(tmp_path):
    root = make_root(tmp_path, {"train": [Rec("a.jpg", actions(confuse=1))]})
    with pytest.raises(DatasetError, match=r"train split has no usable samples \(1 dropped\)"):
        OIADataModule(str(root), num_workers=0).setup("fit")


def test_workers_draw_different_augmentations(tmp_path):
    root = make_root(tmp_path, {"train": [Rec(f"{i}.jpg") for i in range(4)]})
    augment = [{"name": "RandomBrightnessContrast", "brightness_limit": 0.4, "contrast_limit": 0.0, "p": 1.0}]
    dm = OIADataModule(str(root), batch_size=1, num_workers=2, augment=augment)
    loader = dm.train_dataloader()
    assert loader.persistent_workers
    images = [b["image"] for b in loader]  # batches alternate between the two workers
    # Identical frames: any difference between the workers' k-th draws comes from the seeding.
    assert not torch.equal(images[0], images[1]) and not torch.equal(images[2], images[3])
    # Stop the persistent workers now: left to the garbage collector, they stop inside a later test
    # (their shutdown waits out its 5 s timeout per worker there).
    loader._iterator._shutdown_workers()


def test_augment_config_errors_name_the_entry():
    with pytest.raises(ValueError, match=r"augment\[0\]: 'NoSuchThing' is not an albumentations transform"):
        OIADataModule(augment=[{"name": "NoSuchThing"}])
    with pytest.raises(ValueError, match=r"not valid for transform RandomBrightnessContrast"):
        OIADataModule(augment=[{"name": "RandomBrightnessContrast", "brightness_by_max_typo": True}])
    with pytest.raises(ValueError, match=r"augment\[1\] \(GaussNoise\)"):
        OIADataModule(augment=[{"name": "ToGray"}, {"name": "GaussNoise", "std_range": "loud"}])
    with pytest.raises(ValueError, match=r"augment\[0\]\.transforms\[0\]: HorizontalFlip .* hflip"):
        build_augmentations([{"name": "OneOf", "transforms": [{"name": "HorizontalFlip"}]}])
    with pytest.raises(ValueError, match=r"hflip is a probability"):
        OIATransform(hflip=2.0)


def test_built_from_yaml_like_the_lightning_cli(tmp_path):
    from jsonargparse import ArgumentParser

    root = make_root(tmp_path)
    config = tmp_path / "data.yaml"
    config.write_text(
        "data:\n"
        "  image_size: [16, 24]\n"
        "  hflip: 0.5\n"
        "  augment:\n"
        "    - name: OneOf\n"
        "      p: 0.5\n"
        "      transforms:\n"
        "        - {name: GaussNoise}\n"
        "        - {name: MotionBlur, blur_limit: 5}\n"
        "    - {name: RandomBrightnessContrast, brightness_limit: 0.2, p: 0.5}\n"
    )
    parser = ArgumentParser()
    parser.add_argument("--config", action="config")
    parser.add_class_arguments(OIADataModule, "data")
    cfg = parser.instantiate_classes(parser.parse_args(["--config", str(config), "--data.root", str(root)]))
    dm = cfg.data
    assert dm.hparams.image_size == (16, 24) and dm.hparams.augment[0]["name"] == "OneOf"
    batch = collate([dm.dataset("train")[i] for i in range(2)])
    assert batch["image"].shape == (2, 3, 16, 24)


@pytest.mark.parametrize(("n", "world"), [(7, 2), (9, 2), (6, 2), (5, 3), (1, 2)])
def test_eval_shards_count_every_sample_once(n, world):
    from oia_lightning.data.datasets import EvalShardSampler, PaddingMarked

    class Items(torch.utils.data.Dataset):
        def __len__(self):
            return n

        def __getitem__(self, i):
            return {"index": i}

    shares = []
    for rank in range(world):
        sampler = EvalShardSampler(Items(), world, rank)
        shares.append([PaddingMarked(Items())[i] for i in sampler])
    assert len({len(s) for s in shares}) == 1  # equal shares: every rank runs as many batches
    counted = sorted(item["index"] for share in shares for item in share if not item["padding"])
    assert counted == list(range(n))  # every sample once, the padding apart
    assert sum(item["padding"] for share in shares for item in share) == -n % world
