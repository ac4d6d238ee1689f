"""The detector architecture for small frames and the scores that say whether its boxes are worth pooling."""

from __future__ import annotations

import pytest
import torch

from oia_lightning.detector.metrics import DetectionScores, match_labels
from oia_lightning.detector.module import build_detector
from oia_lightning.labels import DETECTION_CLASSES
from oia_lightning.models.backbones import FasterRCNNBackbone, WeightsError
from oia_lightning.models.detector_architectures import SMALL_FPN

CAR, PEDESTRIAN = DETECTION_CLASSES.index("car") + 1, DETECTION_CLASSES.index("pedestrian") + 1


def test_the_small_architecture_has_maps_at_the_objects_scale():
    detector = build_detector(SMALL_FPN).eval()
    frame = torch.zeros(1, 3, 224, 384)
    features = detector.backbone(frame)
    assert {k: tuple(v.shape[-2:]) for k, v in features.items()} == {
        "0": (28, 48),  # stride 8
        "1": (14, 24),  # stride 16
        "2": (7, 12),  # stride 32
        "pool": (4, 6),
    }
    assert [len(s) for s in detector.rpn.anchor_generator.sizes] == [1, 1, 1, 1]  # one anchor size a level
    # An object is pooled from the level its size fits: the scenes' median 21 px from stride 8.
    pool = detector.roi_heads.box_roi_pool
    pool(features, [torch.zeros(1, 4)], [(224, 384)])  # sets the level rule up from the maps
    boxes = torch.tensor([[0, 0, 21, 21], [0, 0, 48, 48], [0, 0, 90, 90], [0, 0, 200, 200]], dtype=torch.float)
    assert pool.map_levels([boxes]).tolist() == [0, 0, 1, 2]


def test_the_small_architecture_refuses_named_weights_and_loads_its_export(tmp_path):
    with pytest.raises(WeightsError, match="has no named weights"):
        FasterRCNNBackbone(SMALL_FPN, weights="DEFAULT")
    from oia_lightning.detector.module import export_state, save_export

    detector = build_detector(SMALL_FPN, seed=3)
    path = save_export(export_state(SMALL_FPN, list(DETECTION_CLASSES), detector.state_dict()), tmp_path / "d.pt")
    backbone = FasterRCNNBackbone(SMALL_FPN, weights=str(path), max_objects=4)
    out = backbone(torch.zeros(2, 3, 224, 384, dtype=torch.uint8))
    assert out.global_features.shape[-2:] == (14, 24)  # the global module reads stride 16
    assert out.objects.features.shape[1:] == (64, 7, 7)


def _box(x: float, y: float, side: float) -> list[float]:
    return [float(x), float(y), float(x + side), float(y + side)]


def test_scores_count_placement_class_and_recall_apart():
    targets = [
        {"boxes": torch.tensor([_box(10, 10, 40), _box(100, 10, 10)]), "labels": torch.tensor([CAR, PEDESTRIAN])}
    ]
    # The car found as a car, then the pedestrian found as a car: placed right, classed wrong.
    preds = [
        {
            "boxes": torch.tensor([_box(10, 10, 40), _box(100, 10, 10)]),
            "scores": torch.tensor([0.9, 0.8]),
            "labels": torch.tensor([CAR, CAR]),
        }
    ]
    scores = DetectionScores(DETECTION_CLASSES, recall_at=[1, 2])
    scores.update(preds, targets)
    values = scores.compute()
    assert values["ap50_agnostic"] == pytest.approx(1.0)
    assert values["ap50_car"] == pytest.approx(1.0) and values["ap50_pedestrian"] == pytest.approx(0.0)
    assert values["map_50"] == pytest.approx(0.5)  # the mean over the two labelled classes
    assert values["ap50_small"] == pytest.approx(0.0)  # the one small object (< 32x32 px), classed wrong
    assert values["recall50_top1"] == pytest.approx(0.5) and values["recall50_top2"] == pytest.approx(1.0)
    scores.reset()
    scores.update([{**preds[0], "boxes": preds[0]["boxes"] + 30}], targets)  # every box misplaced
    values = scores.compute()
    assert values["ap50_agnostic"] == 0 and values["recall50_top2"] == 0


def test_small_ap_leaves_the_larger_objects_out():
    targets = [{"boxes": torch.tensor([_box(10, 10, 64), _box(150, 10, 12)]), "labels": torch.tensor([CAR, CAR])}]
    preds = [{"boxes": torch.tensor([_box(10, 10, 64)]), "scores": torch.tensor([0.9]), "labels": torch.tensor([CAR])}]
    scores = DetectionScores(DETECTION_CLASSES)
    scores.update(preds, targets)
    values = scores.compute()
    assert values["ap50_small"] == pytest.approx(0.0) and values["map_50"] > 0.4  # the large car found, the small not


def test_match_labels_takes_the_box_overlapping_most():
    labels = torch.tensor([_box(0, 0, 10), _box(50, 50, 10)])
    boxes = torch.tensor([_box(1, 0, 10), _box(0, 0, 10), _box(80, 80, 5)])
    matched, index = match_labels(labels, boxes)
    assert matched.tolist() == [True, False] and int(index[0]) == 1
    assert match_labels(labels, boxes[:0])[0].tolist() == [False, False]
    with pytest.raises(ValueError, match="recall_at"):
        DetectionScores(DETECTION_CLASSES, recall_at=[0])


def test_light_colour_is_scored_on_the_detected_lights_beside_the_labelled_ones(monkeypatch):
    from oia_lightning.detector.module import DetectorModule

    light = DETECTION_CLASSES.index("traffic light") + 1
    module = DetectorModule(SMALL_FPN, colour_weight=1.0).eval()
    lights = torch.tensor([_box(10, 10, 12), _box(90, 10, 12)])
    batch = {
        "image": [torch.zeros(3, 64, 112, dtype=torch.uint8)],
        "boxes": [lights],
        "labels": [torch.tensor([light, light])],
        "colours": [torch.tensor([1, 2])],  # red, green
        "file_name": ["a.jpg"],
    }
    # The detector finds the first light only (and a car on the second: not a light); the colour
    # head says red whatever it sees.
    found = [
        {
            "boxes": torch.stack([lights[0] + 1, lights[1]]),
            "scores": torch.tensor([0.9, 0.8]),
            "labels": torch.tensor([light, CAR]),
        }
    ]
    monkeypatch.setattr(module.detector.roi_heads, "forward", lambda *args, **kwargs: (found, {}))
    monkeypatch.setattr(
        module.heads["colour"], "forward", lambda x: torch.tensor([[0.0, 5.0, 0.0, 0.0]]).expand(len(x), 4)
    )
    pooled = []  # the boxes each RoI pooling was given: the detected lights', then the labelled ones

    def pool(features, boxes, sizes):
        pooled.append(torch.cat(boxes))
        return torch.zeros(len(pooled[-1]), 64, 7, 7)

    monkeypatch.setattr(module.detector.roi_heads.box_roi_pool, "forward", pool)
    logged = {}
    monkeypatch.setattr(module, "log_dict", lambda values, **kwargs: logged.update(values))
    module._eval_step(batch, "val")
    module._log_metrics("val")
    assert float(logged["val/colour_acc"]) == pytest.approx(0.5)  # red right, green wrong, on the labelled boxes
    assert float(logged["val/colour_acc_detected"]) == pytest.approx(1.0)  # the one light detected is red
    assert float(logged["val/lights_detected"]) == pytest.approx(0.5)
    assert [b.tolist() for b in pooled] == [[(lights[0] + 1).tolist()], lights.tolist()]
