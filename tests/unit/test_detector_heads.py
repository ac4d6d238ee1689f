"""The labels BDD100K has beyond boxes, and the detector heads that learn them: traffic-light colours
(both spellings), lane-marking files in BDD100K's format, their rasterised targets (flip included),
and a detector fit with both heads that logs colour accuracy and lane IoU and exports the heads."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from tiny import CONFIGS

from oia_lightning.cli.detector import fit
from oia_lightning.data import detection_labels as L
from oia_lightning.data.bdd_oia import DatasetError
from oia_lightning.data.lanes import LANE_CLASSES, LaneMarking, lane_labels_path, lane_targets, read_lane_labels
from oia_lightning.detector.datamodule import DetectionDataModule, DetectionTransform
from oia_lightning.detector.heads import LaneIoU, lane_cells
from oia_lightning.models.backbones import FasterRCNNBackbone, backbone_key
from oia_lightning.models.detector_record import detector_record
from oia_lightning.runtime import tracking

TINY = "fasterrcnn_mobilenet_v3_large_320_fpn"

# A frame of BDD100K's lane_train.json, field for field (labels/lane/polygons/, Scalabel format).
REAL_LANE_FRAME = {
    "name": "0000f77c-6257be58.jpg",
    "labels": [
        {
            "id": "0",
            "category": "road curb",
            "attributes": {"laneDirection": "parallel", "laneStyle": "solid", "laneTypes": "road curb"},
            "poly2d": [
                {"vertices": [[503.674413, 373.137193], [357.797732, 374.672737]], "types": "LL", "closed": False}
            ],
        },
        {
            "id": "1",
            "category": "single white",
            "attributes": {"laneDirection": "parallel", "laneStyle": "dashed", "laneTypes": "single white"},
            "poly2d": [{"vertices": [[700.0, 400.0], [1200.0, 700.0]], "types": "LL", "closed": False}],
        },
        {
            "id": "2",
            "category": "crosswalk",
            "attributes": {"laneDirection": "vertical", "laneStyle": "solid", "laneTypes": "crosswalk"},
            "poly2d": [
                {
                    "vertices": [[100.0, 500.0], [300.0, 505.0], [600.0, 500.0], [900.0, 510.0]],
                    "types": "LCCL",
                    "closed": False,
                }
            ],
        },
    ],
}


def test_a_real_bdd100k_lane_frame_reads_into_its_classes(tmp_path):
    path = tmp_path / "lane_train.json"
    path.write_text(json.dumps([REAL_LANE_FRAME, {"name": "empty.jpg", "labels": None}]))
    lanes = read_lane_labels(path)
    assert set(lanes) == {"0000f77c-6257be58.jpg", "empty.jpg"} and lanes["empty.jpg"] == ()
    curb, dashed, crossing = lanes["0000f77c-6257be58.jpg"]
    assert (curb.category, curb.style, curb.direction) == ("road curb", "solid", "parallel")
    assert len(crossing.vertices) == 4  # control points kept
    # Side: where the marking meets the bottom of the 1280-wide frame.
    assert [LANE_CLASSES[m.lane_class(1280)] for m in (curb, dashed, crossing)] == [
        "solid_left",
        "dashed_right",
        "crossing",
    ]


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda lab: lab.update(category="lane"), r"label 1: category 'lane' is not a BDD100K lane category"),
        (lambda lab: lab["attributes"].update(laneStyle="dotted"), r"label 1: attributes.laneStyle is 'dotted'"),
        (lambda lab: lab["attributes"].pop("laneDirection"), r"label 1: attributes.laneDirection is None"),
        (
            lambda lab: lab.update(poly2d=[{"vertices": [[1.0, 2.0]]}]),
            r"label 1: poly2d\[0\] needs 'vertices' with at least two",
        ),
        (lambda lab: lab.update(poly2d=[{"vertices": [[1.0, float("nan")], [2, 3]]}]), r"label 1: poly2d\[0\] needs"),
    ],
)
def test_a_malformed_lane_label_is_named(tmp_path, change, message):
    frame = json.loads(json.dumps(REAL_LANE_FRAME))
    change(frame["labels"][1])
    path = tmp_path / "lane_val.json"
    path.write_text(json.dumps([frame]))
    with pytest.raises(DatasetError, match=rf"lane_val.json: frame 0 \(0000f77c-6257be58.jpg\), {message}"):
        read_lane_labels(path)


def test_lane_targets_draw_each_marking_into_its_class_and_a_flip_swaps_sides():
    solid_left = LaneMarking("single white", "solid", "parallel", ((40.0, 20.0), (5.0, 63.0)))
    maps = lane_targets((solid_left,), 64, 112)
    assert maps.shape == (64, 112, len(LANE_CLASSES)) and maps.dtype == np.uint8
    assert maps[..., 0].sum() > 40 and maps[..., 1:].sum() == 0
    assert maps[20, 40, 0] == 1 and maps[63, 112 - 5, 0] == 0
    out = DetectionTransform(hflip=1.0)(
        np.zeros((64, 112, 3), np.uint8), np.zeros((0, 4), np.float32), np.zeros(0, np.int64), lanes=maps
    )
    assert out.lanes[..., 0].sum() == 0 and out.lanes[20, 111 - 40, LANE_CLASSES.index("solid_right")] == 1
    kept = DetectionTransform(hflip=0.0, image_size=(32, 56))(
        np.zeros((64, 112, 3), np.uint8), np.zeros((0, 4), np.float32), np.zeros(0, np.int64), lanes=maps
    )
    assert kept.lanes.shape == (32, 56, len(LANE_CLASSES)) and kept.lanes[..., 0].sum() > 0


def test_lane_cells_mark_a_cell_with_any_marking_pixel_and_leave_out_the_padding():
    targets = torch.zeros(len(LANE_CLASSES), 64, 96, dtype=torch.uint8)
    targets[2, 40, 70] = 1  # one pixel, in cell (1, 2) at stride 32
    cells, valid = lane_cells(targets, (64, 96), 32.0, (3, 4))  # a map padded to 3x4 cells
    assert cells.shape == (len(LANE_CLASSES), 3, 4) and cells[2, 1, 2] == 1 and cells.sum() == 1
    assert valid.sum() == 6 and not valid[2].any() and not valid[:, 3].any()
    iou = LaneIoU()
    logits = torch.full((1, len(LANE_CLASSES), 3, 4), -1.0)
    logits[0, 2, 1, 2] = logits[0, 2, 0, 0] = 1.0  # one right, one wrong
    logits[0, 2, 2, 3] = 1.0  # on, but in the padding: not counted
    iou.update(logits, cells[None], valid[None])
    out = iou.compute()
    assert out["solid_right"] == pytest.approx(0.5) and set(out) == {"solid_right", "mean"}


def _det_frame(name: str, colour) -> dict:
    attributes = {} if colour is None else {"trafficLightColor": colour}
    return {
        "name": name,
        "labels": [
            {"category": "traffic light", "attributes": attributes, "box2d": {"x1": 1, "y1": 1, "x2": 5, "y2": 9}},
            {
                "category": "car",
                "attributes": {"trafficLightColor": "G"},
                "box2d": {"x1": 6, "y1": 2, "x2": 20, "y2": 12},
            },
        ],
    }


def test_light_colours_read_in_both_spellings(tmp_path):
    import cv2

    spellings = ["red", "G", "Y", "NA", "none", None, "green", "R"]
    names = [f"{i}.jpg" for i in range(len(spellings))]
    for name in names:
        cv2.imwrite(str(tmp_path / name), np.zeros((20, 30, 3), np.uint8))
    path = tmp_path / "det.json"
    path.write_text(json.dumps([_det_frame(n, c) for n, c in zip(names, spellings, strict=True)]))
    frames = L.read_detection_labels(path, tmp_path).frames
    colours = [L.LIGHT_COLOURS[f.colours[0]] for f in frames]
    assert colours == ["red", "green", "yellow", "none", "none", "none", "green", "red"]
    assert all(f.colours[1] == 0 for f in frames)  # a car has no light colour, whatever it says
    path.write_text(json.dumps([_det_frame("0.jpg", "blue")]))
    with pytest.raises(DatasetError, match=r"frame 0 \(0.jpg\), label 0: trafficLightColor is \"blue\""):
        L.read_detection_labels(path, tmp_path)


def _lane_file(root: Path, split: str, skip: int = 0) -> None:
    """A solid line on the left of each frame of ``split`` (of 112x64 frames), the first ``skip`` frames left out."""
    frames = json.loads((root / f"labels/det_20/det_{split}.json").read_text())
    path = lane_labels_path(root, split)
    path.parent.mkdir(parents=True, exist_ok=True)
    line = {
        "id": "0",
        "category": "single white",
        "attributes": {"laneDirection": "parallel", "laneStyle": "solid"},
        "poly2d": [{"vertices": [[50, 30], [5, 63]], "types": "LL", "closed": False}],
    }
    path.write_text(json.dumps([{"name": f["name"], "labels": [line]} for f in frames[skip:]]))


@pytest.fixture
def lane_root(tiny_root, tmp_path) -> Path:
    """The tiny synthetic scenes with a lane file for train (its first 4 frames unlabelled) and val."""
    import shutil

    root = tmp_path / "scenes"
    shutil.copytree(tiny_root, root)
    _lane_file(root, "train", skip=4)
    _lane_file(root, "val")
    return root


def test_frames_without_lane_labels_get_no_lane_maps(lane_root):
    dm = DetectionDataModule(root=str(lane_root), batch_size=6, num_workers=0, hflip=0.0)
    dm.setup("fit")
    batch = next(iter(dm.val_dataloader()))
    assert all(t is not None and t.shape == (len(LANE_CLASSES), 64, 112) for t in batch["lanes"])
    train = dm.dataset("train")
    served = [train[i]["lanes"] is None for i in range(len(train))]
    names = [f.name for f in train.frames]
    labelled = set(read_lane_labels(lane_labels_path(lane_root, "train")))
    assert served == [n not in labelled for n in names] and sum(served) == 4
    assert DetectionDataModule(root=str(lane_root), num_workers=0, lanes=None).dataset("val")[0]["lanes"] is None


@pytest.mark.slow  # seconds: the CLI end to end
def test_fit_with_both_heads_logs_their_metrics_and_the_export_records_them(lane_root, mlflow_store, in_tmp_cwd):
    config = in_tmp_cwd / "det.yaml"
    config.write_text(f"base: {CONFIGS / 'detector' / 'demo.yaml'}\nexperiment: detector-heads-test\n")
    cli, written = fit(
        [
            "--config",
            str(config),
            "--data.root",
            str(lane_root),
            "--model.architecture",
            TINY,
            "--model.weights",
            "null",
            "--model.weights_backbone",
            "null",
            "--data.batch_size",
            "4",
            "--data.num_workers",
            "0",
            "--trainer.accelerator",
            "cpu",
            "--model.colour_weight",
            "1.0",
            "--model.lane_weight",
            "1.0",
            "--trainer.max_epochs",
            "1",
            "--trainer.limit_train_batches",
            "3",
            "--trainer.check_val_every_n_epoch",
            "1",
        ]
    )
    metrics = tracking.client().get_run(cli.trainer.logger.run_id).data.metrics
    assert {
        "val/map_50",
        "val/colour_acc",
        "val/lane_iou_solid_left",
        "val/lane_miou",
        "train/colour_loss",
        "train/lane_loss",
    } <= set(metrics)
    assert 0.0 <= metrics["val/colour_acc"] <= 1.0 and 0.0 <= metrics["val/lane_miou"] <= 1.0
    export = torch.load(written[0], weights_only=True)
    assert sorted(export["heads"]) == ["colour", "lanes"]
    # The OIA backbone runs the detector alone but records its heads, in its cache key and checkpoints.
    backbone = FasterRCNNBackbone(TINY, weights=str(written[0]))
    assert backbone.detector_heads == ["colour", "lanes"]
    assert backbone_key(backbone)["detector_heads"] == ["colour", "lanes"]
    assert detector_record(backbone)["heads"] == ["colour", "lanes"]
    plain = FasterRCNNBackbone(TINY, weights=None)
    assert "detector_heads" not in backbone_key(plain) and detector_record(plain)["heads"] == []


def test_a_head_weight_must_not_be_negative():
    from oia_lightning.detector.module import DetectorModule

    with pytest.raises(ValueError, match="colour_weight and lane_weight must be >= 0"):
        DetectorModule(TINY, colour_weight=-1.0)
