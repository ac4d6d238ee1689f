"""The feature cache: same logits as the detector inline, refusal of another key, resume after an
interruption, rebuild of a truncated or corrupt shard, and the CLI path (`oia cache`, then train)."""

from __future__ import annotations

import json
import os
import resource
from pathlib import Path

import numpy as np
import pytest
import torch
from counting import CountingBackbone, tiny_datamodule
from tiny import CONFIGS, TINY_DATA, TINY_DETECTOR

from oia_lightning.cli import cli_main, main
from oia_lightning.data import features
from oia_lightning.data.datamodule import OIADataModule
from oia_lightning.experiments import cache, cache_writer
from oia_lightning.models.backbones import FasterRCNNBackbone
from oia_lightning.models.global_module import GlobalModule
from oia_lightning.models.heads import OIAHead
from oia_lightning.models.oia_module import OIAModule
from oia_lightning.models.selectors import TopKSelector
from oia_lightning.models.weights import backbone_cache_key, backbone_key


def _arrays(folder, split="val") -> dict[str, np.ndarray]:
    out = {}
    for shard in sorted((folder / split).glob("shard-*")):
        for f in sorted(shard.glob("*.npy")):
            out[f"{shard.name}/{f.name}"] = np.load(f)
    return out


def test_cached_logits_match_the_detector_inline(tiny_root, tmp_path):
    torch.manual_seed(0)
    # A random ResNet-50 detector has features of ordinary size, stored in float16 as they are
    # (a random MobileNet's, ~1e-7, would be rescaled); fewer proposals keep its box head cheap.
    backbone = FasterRCNNBackbone("fasterrcnn_resnet50_fpn", weights=None, max_objects=12)
    backbone.detector.rpn._pre_nms_top_n["testing"] = 60
    backbone.detector.rpn._post_nms_top_n["testing"] = 30
    model = OIAModule(backbone, OIAHead(dropout=0.0), GlobalModule(), TopKSelector(k=5)).eval()
    folder = cache.build(tmp_path / "c", backbone, tiny_datamodule(tiny_root), splits=["val"], progress=False)

    inline, cached = tiny_datamodule(tiny_root), tiny_datamodule(tiny_root, features=str(folder))
    for dm in (inline, cached):
        dm.setup("validate")
    logits = []
    with torch.no_grad():
        for a, b in zip(inline.val_dataloader(), cached.val_dataloader(), strict=True):
            assert "image" not in b and b["file_name"] == a["file_name"]
            assert torch.equal(a["orig_size"], b["orig_size"]) and torch.equal(a["actions"], b["actions"])
            assert b["features"].global_features.dtype == torch.float16
            out_a, out_b = model(a), model(b)
            for x, y in zip(out_a.features.boxes, out_b.features.boxes, strict=True):
                torch.testing.assert_close(x, y)  # boxes are stored in float32
            for x, y in zip(out_a.features.classes, out_b.features.classes, strict=True):
                assert torch.equal(x, y)
            assert torch.equal(out_b.features.image_sizes, out_a.features.image_sizes)  # the boxes' frame (geometry)
            torch.testing.assert_close(out_b.action_logits, out_a.action_logits, atol=2e-3, rtol=1e-2)
            torch.testing.assert_close(out_b.explanation_logits, out_a.explanation_logits, atol=2e-3, rtol=1e-2)
            logits.append(out_a.action_logits)
    logits = torch.cat(logits)
    manifest = json.loads((folder / "val" / "shard-00000" / features.MANIFEST_FILE).read_text())
    assert manifest["arrays"]["objects"]["dtype"] == "float16" and "exponent" not in manifest["arrays"]["objects"]
    assert (logits - logits.mean(0)).abs().max() > 0.05  # the logits follow the image: the check has teeth


def test_features_outside_float16_range_are_rescaled(tiny_root, tmp_path):
    backbone = CountingBackbone()
    for scale in (1e-7, 1e6):  # a random MobileNet's features are ~1e-7; float16 stops at 65504
        backbone.scale = scale
        folder = cache.build(
            tmp_path / f"c{scale}", backbone, tiny_datamodule(tiny_root), splits=["val"], progress=False
        )
        sample = tiny_datamodule(tiny_root).split_data("val").samples[0]
        got = features.FeatureCache(folder).split("val").item(sample.image_path.name)["features"]
        with torch.no_grad():
            want = backbone([cache_image(tiny_root, sample)])
        torch.testing.assert_close(got["global_features"], want.global_features[0], rtol=1e-3, atol=0)
        torch.testing.assert_close(got["object_features"], want.object_features[0], rtol=1e-3, atol=0)
    backbone.scale = float("nan")
    with pytest.raises(features.CacheError, match="non-finite"):
        cache.build(tmp_path / "nan", backbone, tiny_datamodule(tiny_root), splits=["val"], progress=False)


def cache_image(root, sample) -> torch.Tensor:
    from oia_lightning.data.transforms import decode_image, to_tensor

    return to_tensor(decode_image(sample.image_path))


def test_another_key_is_refused(tiny_root, tmp_path):
    folder = cache.build(
        tmp_path / "c", CountingBackbone(max_objects=3), tiny_datamodule(tiny_root), splits=["val"], progress=False
    )
    other = CountingBackbone(max_objects=4)
    with pytest.raises(features.CacheError, match=r"another key.*max_objects: cache 3, config 4"):
        cache.build(folder, other, tiny_datamodule(tiny_root), splits=["val"], progress=False)
    with pytest.raises(features.CacheError, match=r"another backbone.*max_objects"):
        features.FeatureCache(folder).check_backbone(backbone_cache_key(other))
    with pytest.raises(features.CacheError, match=r"random_seed: cache 0, config 1"):
        features.FeatureCache(folder).check_backbone(backbone_cache_key(CountingBackbone(seed=1)))
    with pytest.raises(features.CacheError, match="image size"):
        tiny_datamodule(tiny_root, features=str(folder), image_size=(32, 56))
    with pytest.raises(features.CacheError, match="no test split"):
        tiny_datamodule(tiny_root, features=str(folder)).setup("test")
    features.FeatureCache(folder).check_backbone(
        backbone_cache_key(CountingBackbone(max_objects=3))
    )  # the same key is accepted
    # --overwrite replaces it
    cache.build(folder, other, tiny_datamodule(tiny_root), splits=["val"], overwrite=True, progress=False)
    features.FeatureCache(folder).check_backbone(backbone_cache_key(other))


def test_a_weights_file_is_keyed_by_its_content(tmp_path):
    a, b = tmp_path / "a.pt", tmp_path / "b.pt"
    a.write_bytes(b"one")
    b.write_bytes(b"two")
    key_a = backbone_key(CountingBackbone(weights=str(a)))
    assert key_a["weights"]["sha256"] != backbone_key(CountingBackbone(weights=str(b)))["weights"]["sha256"]
    assert "random_seed" not in key_a["weights"]  # the seed does not matter once weights are loaded
    assert backbone_key(CountingBackbone(weights=str(a), seed=5)) == key_a
    copy = tmp_path / "renamed.pt"
    copy.write_bytes(b"one")
    assert backbone_key(CountingBackbone(weights=str(copy))) == key_a  # a renamed copy: the same cache


def test_interrupted_build_resumes_where_it_stopped(tiny_root, tmp_path):
    folder = tmp_path / "c"
    interrupted = CountingBackbone()
    interrupted.fail_after = 4
    with pytest.raises(KeyboardInterrupt):
        cache.build(folder, interrupted, tiny_datamodule(tiny_root), splits=["val"], shard_size=2, progress=False)
    done = sorted(p.name for p in (folder / "val").iterdir() if p.is_dir())
    assert done == ["shard-00000", "shard-00001"]  # whole shards only, no partial one
    with pytest.raises(features.CacheError, match="1 shard"):  # training refuses the incomplete split
        tiny_datamodule(tiny_root, features=str(folder)).setup("validate")

    backbone = CountingBackbone()
    cache.build(folder, backbone, tiny_datamodule(tiny_root), splits=["val"], shard_size=2, progress=False)
    assert backbone.images_seen == 2  # only the missing shard
    again = CountingBackbone()
    cache.build(folder, again, tiny_datamodule(tiny_root), splits=["val"], shard_size=2, progress=False)
    assert again.images_seen == 0

    fresh = cache.build(
        tmp_path / "fresh", CountingBackbone(), tiny_datamodule(tiny_root), splits=["val"], shard_size=2, progress=False
    )
    resumed, whole = _arrays(folder), _arrays(fresh)
    assert resumed.keys() == whole.keys()
    for name in whole:
        assert np.array_equal(resumed[name], whole[name]), name


def test_truncated_or_corrupt_shards_are_rebuilt(tiny_root, tmp_path):
    folder = cache.build(
        tmp_path / "c", CountingBackbone(), tiny_datamodule(tiny_root), splits=["val"], shard_size=2, progress=False
    )
    before = _arrays(folder)
    truncated = folder / "val" / "shard-00001" / "objects.npy"
    truncated.write_bytes(truncated.read_bytes()[:-40])
    with pytest.raises(features.CacheError, match="shard-00001: objects.npy is .* bytes"):
        tiny_datamodule(tiny_root, features=str(folder)).setup("validate")
    corrupt = folder / "val" / "shard-00002" / "global.npy"
    data = bytearray(corrupt.read_bytes())
    data[-1] ^= 0xFF  # same size, other content: only the checksum tells
    corrupt.write_bytes(bytes(data))

    backbone = CountingBackbone()
    cache.build(folder, backbone, tiny_datamodule(tiny_root), splits=["val"], shard_size=2, progress=False)
    assert backbone.images_seen == 4  # the two damaged shards, nothing else
    after = _arrays(folder)
    for name in before:
        assert np.array_equal(after[name], before[name]), name
    dm = tiny_datamodule(tiny_root, features=str(folder))
    dm.setup("validate")
    assert len(list(dm.val_dataloader())) == 3


def test_every_shard_is_opened_once_per_process(tiny_root, tmp_path, monkeypatch):
    folder = cache.build(
        tmp_path / "c", CountingBackbone(), tiny_datamodule(tiny_root), splits=["val"], shard_size=1, progress=False
    )
    opened = []
    real = features._Shard.__init__
    monkeypatch.setattr(features._Shard, "__init__", lambda self, path: (opened.append(path.name), real(self, path))[1])
    split = features.FeatureCache(folder).split("val")
    names = list(split.index)
    for epoch in range(3):  # shuffled reads, epoch after epoch
        for name in np.random.default_rng(epoch).permutation(names):
            split.item(name)
    assert sorted(opened) == [f"shard-{i:05d}" for i in range(len(names))]


def test_opening_every_shard_raises_the_open_file_limit(monkeypatch):
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    in_use = len(os.listdir("/proc/self/fd"))
    try:
        resource.setrlimit(resource.RLIMIT_NOFILE, (in_use + 300, hard))
        features._allow_open_files(1000)
        assert resource.getrlimit(resource.RLIMIT_NOFILE)[0] >= in_use + 1000
        if hard != resource.RLIM_INFINITY:
            with pytest.raises(features.CacheError, match=f"at most {hard} files.*--shard-size"):
                features._allow_open_files(hard + 1)
    finally:
        resource.setrlimit(resource.RLIMIT_NOFILE, (soft, hard))


def test_features_refuse_augmentation(tiny_root, tmp_path):
    folder = cache.build(tmp_path / "c", CountingBackbone(), tiny_datamodule(tiny_root), splits=["val"], progress=False)
    with pytest.raises(ValueError, match="hflip"):
        tiny_datamodule(tiny_root, features=str(folder), hflip=0.5)
    # Image corruptions as augmentation: the train split is served as frames, the others from the cache.
    dm = tiny_datamodule(tiny_root, features=str(folder), corruption_augment=0.5)
    assert dm.dataset("train").features is None and dm.dataset("val").features is not None
    assert "image" in next(iter(dm.train_dataloader())) and "features" in next(iter(dm.val_dataloader()))


@pytest.mark.slow  # seconds: the CLI end to end
def test_cli_cache_then_validate_from_it(tiny_root, mlflow_store, in_tmp_cwd, capsys):
    args = ["--config", str(CONFIGS / "demo/demo.yaml"), "--data.root", str(tiny_root), *TINY_DATA, *TINY_DETECTOR]
    assert cache.main([*args, "--splits", "val", "--no_progress"]) == 0
    folder = cache.default_folder(
        json.loads(next(in_tmp_cwd.glob("data/cache/*/key.json")).read_text())["key"], tiny_root
    )
    assert folder.is_dir() and "--data.features" in capsys.readouterr().out
    assert cache.ensure_cache(args, splits=["val"], progress=False) == folder  # found again, nothing to do
    # the command line of a run that already reads a cache builds the same one
    assert cache.ensure_cache([*args, "--data.features", "elsewhere"], splits=["val"], progress=False) == folder

    cli = cli_main(["validate", *args, "--data.features", str(folder)])
    assert "val/action_mf1" in cli.trainer.callback_metrics
    with pytest.raises(SystemExit) as exit_info:
        main(["validate", *args, "--model.backbone.init_args.score_threshold", "0.3", "--data.features", str(folder)])
    assert exit_info.value.code == 1
    err = capsys.readouterr().err
    assert "another backbone" in err and "score_threshold: cache 0.4, config 0.3" in err and "Traceback" not in err


def test_a_second_builder_waits_and_deletes_nothing_of_the_first(tiny_root, tmp_path, capsys):
    import threading
    import time

    from filelock import FileLock

    folder = tmp_path / "shared"
    # A live builder: holds the folder's lock and is writing a shard into its temporary folder.
    held = FileLock(cache.lock_path(folder))
    held.acquire()
    folder.mkdir()
    cache_writer.write_json(
        folder / features.KEY_FILE,
        {"key": features.cache_key(backbone_cache_key(CountingBackbone()), None), "command": None},
    )
    live = folder / "val" / ".shard-00000.tmp-424242"
    live.mkdir(parents=True)
    (live / "global.npy").write_bytes(b"half written")
    errors: list[BaseException] = []

    def second() -> None:
        try:
            cache.build(folder, CountingBackbone(), tiny_datamodule(tiny_root), splits=["val"], progress=False)
        except BaseException as err:  # noqa: BLE001 - reported below
            errors.append(err)

    thread = threading.Thread(target=second)
    thread.start()
    said = ""
    for _ in range(200):
        said += capsys.readouterr().err
        if "waiting for the build" in said:
            break
        time.sleep(0.05)
    assert f"waiting for the build of {folder}" in said and str(cache.lock_path(folder)) in said
    time.sleep(0.5)
    assert (
        thread.is_alive() and live.is_dir() and not (folder / "val" / features.PLAN_FILE).exists()
    )  # it waits, touching nothing
    held.release()  # the first builder is gone: its leftovers are stale now
    thread.join(60)
    assert not thread.is_alive() and not errors
    assert len(features.FeatureCache(folder).split("val")) == len(tiny_datamodule(tiny_root).split_data("val").samples)
    assert not live.exists()


def test_shards_reach_the_disk_before_their_rename(tiny_root, tmp_path, monkeypatch):
    import os

    events: list[tuple[str, str]] = []
    sync, replace = cache_writer.sync_to_disk, os.replace
    monkeypatch.setattr(cache_writer, "sync_to_disk", lambda p: (events.append(("fsync", str(p))), sync(p))[1])
    monkeypatch.setattr(
        cache_writer.os, "replace", lambda a, b: (events.append(("replace", f"{a} -> {b}")), replace(a, b))[1]
    )
    folder = cache.build(
        tmp_path / "c", CountingBackbone(), tiny_datamodule(tiny_root), splits=["val"], shard_size=2, progress=False
    )
    renames = [i for i, (kind, what) in enumerate(events) if kind == "replace" and "/.shard-" in what]
    assert len(renames) == len(list((folder / "val").glob("shard-*"))) >= 2
    for i in renames:
        tmp, shard = events[i][1].split(" -> ")
        synced = {what for kind, what in events[:i] if kind == "fsync"}
        files = {str(Path(tmp) / p.name) for p in Path(shard).iterdir()}
        assert files <= synced and tmp in synced, (files - synced, tmp)
        assert events[i + 1] == ("fsync", str(Path(shard).parent))  # the rename itself


@pytest.mark.parametrize("cached", [False, True])
def test_predicted_boxes_are_mapped_back_to_the_original_frame_when_resized(tiny_root, tmp_path, cached):
    """Resized frames (data.image_size), inline or from the cache: the rows record the boxes'
    frame (the resized size), so that explain maps them to the original frame."""
    from oia_lightning.outputs.explain import prediction_record

    torch.manual_seed(0)
    backbone = FasterRCNNBackbone("fasterrcnn_mobilenet_v3_large_320_fpn", weights=None, max_objects=4, min_objects=4)
    model = OIAModule(
        backbone, OIAHead(), GlobalModule(hidden_channels=8, out_channels=8), TopKSelector(k=2, hidden=(8, 4))
    )
    model.eval()
    size = (32, 56)  # half of the scenes' 64x112
    folder = tmp_path / "cache"
    if cached:
        cache.build(
            folder,
            backbone,
            OIADataModule(root=str(tiny_root), num_workers=0, image_size=size),
            splits=["test"],
            progress=False,
        )
    dm = OIADataModule(
        root=str(tiny_root), num_workers=0, batch_size=3, image_size=size, features=str(folder) if cached else None
    )
    dm.setup("predict")
    batch = next(iter(dm.predict_dataloader()))
    with torch.no_grad():
        rows = model.predict_step(batch, 0)
    for row in rows:
        assert row.input_size.tolist() == list(size) and row.orig_size.tolist() == [64, 112]
        record = prediction_record(row)
        assert record["image_size"] == [64, 112]
        for obj, box in zip(record["objects"], row.boxes.tolist(), strict=True):
            assert obj["box"] == pytest.approx([box[0] * 2, box[1] * 2, box[2] * 2, box[3] * 2], abs=0.06)


def test_a_cache_the_disk_cannot_hold_is_refused_before_any_shard(tiny_root, tmp_path, monkeypatch):
    import shutil
    from collections import namedtuple

    args = ["--config", str(CONFIGS / "demo/demo.yaml"), "--data.root", str(tiny_root), *TINY_DATA, *TINY_DETECTOR]
    usage = namedtuple("usage", "total used free")
    monkeypatch.setattr(shutil, "disk_usage", lambda path: usage(10**9, 10**9 - 1000, 1000))  # 1 kB free
    out = tmp_path / "cache"
    with pytest.raises(
        cache.CacheError, match=r"the val split's cache \(\d+ frames\) needs about .* GB more and 0.0 GB"
    ):
        cache.ensure_cache(args, out=out, splits=["val"], progress=False)
    assert not list(out.glob("val/shard-*"))  # nothing written
    monkeypatch.undo()
    assert cache.ensure_cache(args, out=out, splits=["val"], progress=False) == out  # with room: built
