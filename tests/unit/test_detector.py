"""The detector stage: BDD100K label parsing (both class-name sets, bad boxes, malformed files),
box-aware transforms, a fast-dev-run of every detector config, export -> the OIA backbone, and
the CLI's tracking, resume and error messages."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from tiny import CONFIGS

from oia_lightning.cli import main as oia_main
from oia_lightning.cli.detector import detector_cli, fit
from oia_lightning.cli.detector import main as detector_main
from oia_lightning.data import detection_labels as L
from oia_lightning.data.bdd_oia import DatasetError
from oia_lightning.detector.datamodule import DetectionDataModule, DetectionTransform
from oia_lightning.detector.module import DetectorModule, build_detector, export_checkpoint
from oia_lightning.labels import DETECTION_CLASSES
from oia_lightning.models.backbones import FasterRCNNBackbone, WeightsError, set_anchor_sizes
from oia_lightning.runtime import tracking

TINY = "fasterrcnn_mobilenet_v3_large_320_fpn"
DETECTOR_CONFIGS = sorted((CONFIGS / "detector").glob("*.yaml"))
TINY_RUN = [
    "--model.architecture",
    TINY,
    "--model.weights",
    "null",
    "--model.weights_backbone",
    "null",
    "--data.batch_size",
    "2",
    "--data.num_workers",
    "0",
    "--trainer.accelerator",
    "cpu",
]


def _cls(name: str) -> int:
    return DETECTION_CLASSES.index(name) + 1


def _write_images(folder: Path, names: list[str], height: int = 20, width: int = 30) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    for name in names:
        cv2.imwrite(str(folder / name), np.full((height, width, 3), 128, np.uint8))


def _box(x1, y1, x2, y2) -> dict:
    return {"x1": x1, "y1": y1, "x2": x2, "y2": y2}


@pytest.fixture
def bdd_root(tmp_path) -> Path:
    """A BDD100K-layout root (images/100k/train, labels/det_20/det_train.json) with every kind of bad box."""
    frames = [
        {
            "name": "new.jpg",
            "labels": [
                {"category": "pedestrian", "box2d": _box(1, 2, 5, 9)},
                {"category": "bicycle", "box2d": _box(0, 0, 4, 4)},
                {"category": "motorcycle", "box2d": _box(2, 2, 6, 6)},
                {"category": "traffic light", "box2d": _box(3, 1, 4, 3)},
            ],
        },
        {
            "name": "old.jpg",
            "labels": [
                {"category": "person", "box2d": _box(1, 2, 5, 9)},
                {"category": "bike", "box2d": _box(0, 0, 4, 4)},
                {"category": "motor", "box2d": _box(2, 2, 6, 6)},
                {"category": "lane", "poly2d": [[0, 0], [5, 5]]},
                {"category": "drivable area", "poly2d": [[0, 0], [5, 5]]},
            ],
        },
        {
            "name": "bad_boxes.jpg",
            "labels": [
                {"category": "car", "box2d": _box(-5, 10, 40, 25)},  # clipped to (0, 10, 30, 20)
                {"category": "car", "box2d": _box(7, 3, 7, 8)},  # zero width
                {"category": "truck", "box2d": _box(50, 1, 60, 5)},  # outside: nothing left
                {"category": "other vehicle", "box2d": _box(1, 1, 3, 3)},
            ],
        },
        {"name": "empty.jpg", "labels": []},
        {"name": "no_labels_key.jpg"},
        {"name": "null_labels.jpg", "labels": None},
        {"name": "missing.jpg", "labels": [{"category": "car", "box2d": _box(1, 1, 3, 3)}]},
        {"name": "new.jpg", "labels": []},  # listed twice
    ]
    names = ["new.jpg", "old.jpg", "bad_boxes.jpg", "empty.jpg", "no_labels_key.jpg", "null_labels.jpg"]
    _write_images(tmp_path / "images" / "100k" / "train", names)
    label_file = tmp_path / "labels" / "det_20" / "det_train.json"
    label_file.parent.mkdir(parents=True)
    label_file.write_text(json.dumps(frames))
    return tmp_path


# --------------------------------------------------------------------------- parsing
def test_both_class_name_sets_and_bad_boxes(bdd_root):
    split = L.read_detection_split(bdd_root, "train")
    frames = {f.name: f for f in split.frames}
    assert list(frames) == ["new.jpg", "old.jpg", "bad_boxes.jpg", "empty.jpg", "no_labels_key.jpg", "null_labels.jpg"]
    expected = (_cls("pedestrian"), _cls("bicycle"), _cls("motorcycle"))
    assert frames["new.jpg"].classes == (*expected, _cls("traffic light"))
    assert frames["old.jpg"].classes == expected
    assert frames["old.jpg"].boxes == frames["new.jpg"].boxes[:3]
    assert frames["bad_boxes.jpg"].boxes == ((0.0, 10.0, 30.0, 20.0),)
    assert frames["bad_boxes.jpg"].classes == (_cls("car"),)
    for name in ("empty.jpg", "no_labels_key.jpg", "null_labels.jpg"):  # kept as negatives
        assert frames[name].boxes == () and frames[name].classes == ()
    assert (frames["new.jpg"].width, frames["new.jpg"].height) == (30, 20)

    assert split.counts == {L.CLIPPED: 1, L.ZERO_AREA: 2, L.UNKNOWN_CATEGORY: 3, L.MISSING_IMAGE: 1, L.DUPLICATE: 1}
    assert split.other_categories == {"lane": 1, "drivable area": 1, "other vehicle": 1}
    summary = split.summary()
    assert "6 frames (3 without objects), 8 boxes" in summary
    for text in (
        "1 boxes clipped",
        "2 zero-area boxes dropped",
        "3 labels of other categories dropped",
        "1 lane",
        "1 frames without an image dropped",
        "1 duplicate frames dropped",
    ):
        assert summary.count(text) == 1, (text, summary)


def _label_file(tmp_path: Path, content) -> Path:
    _write_images(tmp_path / "data", ["a.jpg"])
    path = tmp_path / "labels" / "det_20" / "det_val.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(content if isinstance(content, str) else json.dumps(content))
    return path


@pytest.mark.parametrize(
    ("content", "expected"),
    [
        ('[{"name": "a.jpg",', "not valid JSON"),
        ({"name": "a.jpg"}, "expected a list of frames"),
        ([{"labels": []}], r"frame 0: expected an object with a 'name'"),
        ([{"name": "a.jpg", "labels": {"category": "car"}}], r"frame 0 \(a.jpg\): 'labels' is dict"),
        (
            [{"name": "a.jpg", "labels": []}, {"name": "b.jpg", "labels": [{"box2d": _box(1, 1, 2, 2)}]}],
            r"frame 1 \(b.jpg\), label 0: expected an object with a 'category'",
        ),
        (
            [{"name": "a.jpg", "labels": [{"category": "car", "box2d": {"x1": 1, "y1": 1, "x2": "3", "y2": 4}}]}],
            r"frame 0 \(a.jpg\), label 0: box2d.x2 is \"3\"",
        ),
        ([{"name": "a.jpg", "labels": [{"category": "car", "poly2d": []}]}], r"label 0: a 'car' label without a box2d"),
    ],
)
def test_malformed_files_name_the_file_and_the_frame(tmp_path, content, expected):
    path = _label_file(tmp_path, content)
    with pytest.raises(DatasetError, match=expected) as info:
        L.read_detection_split(tmp_path, "val")
    assert str(path) in str(info.value)


def test_missing_labels_say_where_they_were_looked_for(tmp_path):
    with pytest.raises(DatasetError, match="det_20/det_train.json or labels/bdd100k_labels_images_train.json"):
        L.read_detection_split(tmp_path, "train")


# ------------------------------------------------------------------------ transforms
def test_flip_mirrors_the_boxes_and_drops_boxes_left_without_area():
    image = np.zeros((20, 30, 3), np.uint8)
    boxes = np.array([[2, 3, 10, 8], [25, 0, 30, 5]], np.float32)
    labels = np.array([3, 9])
    out = DetectionTransform(hflip=1.0)(image, boxes, labels, np.array([0, 2]))
    np.testing.assert_allclose(out.boxes, [[20, 3, 28, 8], [0, 0, 5, 5]], atol=1e-4)
    assert out.labels.tolist() == [3, 9] and out.colours.tolist() == [0, 2]
    # A resize that squeezes a thin box below one pixel keeps it only if it still has area.
    out = DetectionTransform(image_size=(10, 15))(image, boxes, labels)
    np.testing.assert_allclose(out.boxes, boxes / 2, atol=1e-4)
    assert out.labels.dtype == np.int64 and out.colours.tolist() == [0, 0]


def test_datamodule_serves_the_synthetic_boxes(tiny_root):
    dm = DetectionDataModule(root=str(tiny_root), batch_size=3, num_workers=0, hflip=0.0)
    dm.setup("fit")
    frames = dm.split_data("train").frames
    assert len(frames) == 12  # every synthetic frame, with or without boxes
    batch = next(iter(dm.val_dataloader()))
    assert len(batch["image"]) == 3 and batch["image"][0].dtype == torch.uint8
    assert batch["image"][0].shape == (3, 64, 112)
    first = dm.split_data("val").frames[0]
    torch.testing.assert_close(batch["boxes"][0], torch.tensor(first.boxes, dtype=torch.float32).reshape(-1, 4))
    assert batch["labels"][0].tolist() == list(first.classes)


# ------------------------------------------------------------------------ the model
def test_offline_imagenet_backbone_says_what_to_do(monkeypatch, tmp_path):
    monkeypatch.setenv("TORCH_HOME", str(tmp_path))

    def no_network(*args, **kwargs):
        raise OSError("network unreachable")

    import torchvision.models._api

    monkeypatch.setattr(torchvision.models._api, "load_state_dict_from_url", no_network)
    with pytest.raises(WeightsError, match="needs a network.*weights_backbone: null"):
        build_detector(TINY, weights_backbone="IMAGENET1K_V1")


def test_detector_predicts_the_ten_classes_at_the_served_size():
    model = DetectorModule(TINY).eval()
    assert model.detector.roi_heads.box_predictor.cls_score.out_features == len(DETECTION_CLASSES) + 1
    images = [torch.randint(0, 255, (3, 64, 112), dtype=torch.uint8)]
    image_list, _ = model.detector.transform([images[0].float() / 255])
    assert tuple(image_list.image_sizes[0]) == (64, 112)  # not resized


# ------------------------------------------------------------- CLI, export, backbone
# The demo's detector in the fast set; the ResNet-50-FPN configs (seconds each, random weights) are slow.
@pytest.mark.parametrize(
    "config",
    [c if c.name == "demo.yaml" else pytest.param(c, marks=pytest.mark.slow) for c in DETECTOR_CONFIGS],
    ids=lambda p: p.name,
)
def test_fast_dev_run_every_detector_config_and_export_loads_into_the_oia_backbone(
    config, tiny_root, mlflow_store, in_tmp_cwd
):
    out = in_tmp_cwd / "detector.pt"
    cli, written = fit(
        ["--config", str(config), "--data.root", str(tiny_root), *TINY_RUN, "--trainer.fast_dev_run", "1"], str(out)
    )
    assert cli.trainer.state.finished and written == [out]

    export = torch.load(out, map_location="cpu", weights_only=True)
    assert export["architecture"] == TINY and export["classes"] == list(DETECTION_CLASSES)
    assert not any(k.startswith("detector.") for k in export["state_dict"])
    backbone = FasterRCNNBackbone(TINY, weights=str(out))
    assert backbone.classes == list(DETECTION_CLASSES)
    trained = cli.model.detector.state_dict()
    for key, value in backbone.detector.state_dict().items():
        assert torch.equal(value, trained[key]), key
    # The anchors travel with the weights (the demo's detector has smaller ones than torchvision's).
    assert backbone.detector.rpn.anchor_generator.sizes == cli.model.detector.rpn.anchor_generator.sizes
    assert export["anchor_sizes"] == (cli.model.hparams.anchor_sizes or [32, 64, 128, 256, 512])
    with pytest.raises(WeightsError, match="holds a fasterrcnn_mobilenet_v3_large_320_fpn detector"):
        FasterRCNNBackbone("fasterrcnn_resnet50_fpn", weights=str(out))


@pytest.mark.slow  # seconds: the CLI end to end
def test_fit_tracks_map_resumes_and_exports(tiny_root, mlflow_store, in_tmp_cwd):
    config = in_tmp_cwd / "det.yaml"
    config.write_text(f"base: {CONFIGS / 'detector' / 'demo.yaml'}\nexperiment: detector-test\n")
    base = [
        "--config",
        str(config),
        "--data.root",
        str(tiny_root),
        *TINY_RUN,
        "--trainer.limit_train_batches",
        "2",
        "--trainer.limit_val_batches",
        "2",
        "--trainer.check_val_every_n_epoch",
        "1",
        "--trainer.log_every_n_steps",
        "1",
    ]
    cli, written = fit([*base, "--trainer.max_epochs", "1"])
    run_id = cli.trainer.logger.run_id
    ckpt_dir = tracking.checkpoint_dir(run_id)
    assert written == [ckpt_dir / "detector.pt"]
    metrics = tracking.client().get_run(run_id).data.metrics
    assert {"val/map", "val/map_50", "train/loss"} <= set(metrics)
    assert 0.0 <= metrics["val/map_50"] <= 1.0
    assert [m.step for m in tracking.client().get_metric_history(run_id, "train/loss_step")] == [0, 1]  # every step

    # Resume into the same run, then test its best checkpoint there.
    cli, _ = fit([*base, "--trainer.max_epochs", "2", "--ckpt_path", "last"])
    assert cli.trainer.logger.run_id == run_id and cli.trainer.current_epoch == 2
    assert tracking.client().get_run(run_id).info.run_name == "detector-det-s0"  # named for what it is, kept on resume
    detector_cli(["test", *base, "--ckpt_path", "best"])
    assert "test/map_50" in tracking.client().get_run(run_id).data.metrics

    # `oia detector export` of a checkpoint gives the same weights as the automatic export.
    assert oia_main_exit(["detector", "export", "--ckpt_path", str(ckpt_dir / "best.ckpt"), "--out", "again.pt"]) == 0
    a = torch.load(ckpt_dir / "detector.pt", weights_only=True)["state_dict"]
    b = torch.load("again.pt", weights_only=True)["state_dict"]
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def oia_main_exit(argv: list[str]) -> int:
    with pytest.raises(SystemExit) as info:
        oia_main(argv)
    return info.value.code


def test_cli_errors_are_one_line(tmp_path, mlflow_store, in_tmp_cwd, capsys):
    config = str(CONFIGS / "detector" / "demo.yaml")
    assert detector_main(["fit", "--config", config, "--data.root", str(tmp_path / "nowhere"), *TINY_RUN]) == 1
    assert detector_main(["export", "--ckpt_path", str(tmp_path / "none.ckpt"), "--out", "x.pt"]) == 1
    not_a_detector = tmp_path / "plain.ckpt"
    torch.save({"state_dict": {}, "hyper_parameters": {"backbone": {}}}, not_a_detector)
    with pytest.raises(WeightsError, match="not a checkpoint of `oia detector fit`"):
        export_checkpoint(not_a_detector, tmp_path / "x.pt")
    assert detector_main(["frobnicate"]) == 1
    err = capsys.readouterr().err
    assert "does not exist" in err and "unknown command" in err and "Traceback" not in err


def test_anchor_sizes_replace_the_architectures_in_order():
    mobilenet = build_detector(TINY, anchor_sizes=[8, 16, 32, 64, 128])
    assert mobilenet.rpn.anchor_generator.sizes == ((8, 16, 32, 64, 128),) * 3  # all five on each level
    resnet = FasterRCNNBackbone("fasterrcnn_resnet50_fpn", weights=None).detector
    set_anchor_sizes(resnet, [16, 24, 48, 96, 192])
    assert resnet.rpn.anchor_generator.sizes == ((16,), (24,), (48,), (96,), (192,))  # one per level
    for bad in ([8, 16, 32], [16, 8, 32, 64, 128]):
        with pytest.raises(ValueError, match="5 increasing sizes"):
            set_anchor_sizes(resnet, bad)


# ------------------------------------------------------------- CPU training kernels
def _pool_inputs(dtype):
    """Strides 16 and 32 of a 448x768 frame (and a level not pooled from), boxes of every kind."""
    g = torch.Generator().manual_seed(0)
    features = {
        "0": torch.randn(3, 16, 28, 48, generator=g),
        "1": torch.randn(3, 16, 14, 24, generator=g),
        "pool": torch.randn(3, 16, 7, 12, generator=g),
    }  # "pool" is not pooled from (as torchvision)
    boxes = []
    for n in (9, 0, 5):  # an image without boxes
        xy = torch.rand(n, 2, generator=g) * torch.tensor([768.0, 448.0]) - 20
        boxes.append(torch.cat([xy, xy + torch.rand(n, 2, generator=g) ** 2 * 500 + 0.3], dim=1))
    # Wholly outside, over the far edges, thinner than a feature cell, large enough for stride 32.
    boxes[0][:4] = torch.tensor(
        [[-90.0, -90.0, -40.0, -40.0], [740.0, 420.0, 900.0, 600.0], [5.0, 5.0, 5.2, 5.1], [10.0, 4.0, 760.0, 446.0]]
    )
    return {k: v.to(dtype) for k, v in features.items()}, boxes


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_sparse_backward_roi_align_matches_torchvision(dtype):
    from torchvision.ops import MultiScaleRoIAlign

    from oia_lightning.detector.cpu_training import SparseBackwardRoIAlign

    features, boxes = _pool_inputs(dtype)
    results = []
    for pool in (MultiScaleRoIAlign(["0", "1", "2"], 7, 2), SparseBackwardRoIAlign(["0", "1", "2"], 7, 2)):
        leaves = {k: v.clone().requires_grad_() for k, v in features.items()}
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=dtype is torch.bfloat16):  # as in training
            out = pool(leaves, boxes, [(448, 768)] * 3)
        out.backward(torch.linspace(-1, 1, out.numel()).view(out.shape).to(dtype))
        results.append((out, leaves["0"].grad, leaves["1"].grad))
    (ref, *ref_grads), (out, *grads) = results
    assert out.dtype == ref.dtype and torch.equal(out, ref)  # torchvision's forward
    assert all(g.abs().sum() > 0 for g in ref_grads)  # both levels pooled from
    tol = 1e-5 if dtype is torch.float32 else 1e-2
    for g, r in zip(grads, ref_grads, strict=True):
        assert g.dtype == r.dtype
        torch.testing.assert_close(g.float(), r.float(), atol=tol, rtol=tol)


def test_cpu_training_kernels_keep_weights_and_detections_and_train():
    from oia_lightning.detector.cpu_training import Float32DepthwiseConv2d, prepare_for_cpu_training

    plain = build_detector(TINY, seed=3).eval()
    fast = prepare_for_cpu_training(build_detector(TINY, seed=3)).eval()
    assert any(isinstance(m, Float32DepthwiseConv2d) for m in fast.modules())
    state, fast_state = plain.state_dict(), fast.state_dict()
    assert state.keys() == fast_state.keys() and all(torch.equal(state[k], fast_state[k]) for k in state)
    images = [torch.rand(3, 96, 160, generator=torch.Generator().manual_seed(1))]
    with torch.no_grad():
        (expected,), (got,) = plain(images), fast(images)
    for key in ("boxes", "scores", "labels"):
        torch.testing.assert_close(got[key], expected[key])
    # The kernels act on the features, which a random detector keeps at ~1e-7, where its
    # detections (mostly biases) cannot tell: compare the feature maps, relatively.
    with torch.no_grad():
        x = plain.transform(images)[0].tensors
        maps, fast_maps = plain.backbone(x), fast.backbone(x)
    for level, m in maps.items():
        assert m.std() > 0
        torch.testing.assert_close(fast_maps[level], m, rtol=1e-4, atol=1e-4 * float(m.abs().max()))
    fast.train()
    targets = [{"boxes": torch.tensor([[10.0, 20.0, 60.0, 70.0]]), "labels": torch.tensor([3])}]
    with torch.autocast("cpu", dtype=torch.bfloat16):
        losses = fast(images, targets)
    sum(losses.values()).backward()
    depthwise = next(m for m in fast.modules() if isinstance(m, Float32DepthwiseConv2d))
    assert depthwise.weight.grad is not None and depthwise.weight.grad.abs().sum() > 0
