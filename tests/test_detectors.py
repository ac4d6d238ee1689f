"""The project's own Faster R-CNN architectures (models/detectors.py): built like torchvision's,
exported and loaded by the frozen OIA backbone, no named weights."""

from __future__ import annotations

import pytest
import torch

from oia_lightning.detector.module import anchor_sizes, build_detector, export_state, save_export
from oia_lightning.labels import DETECTION_CLASSES
from oia_lightning.models.backbones import FasterRCNNBackbone, WeightsError
from oia_lightning.models.detectors import BOX_HEAD, LOCAL_ARCHITECTURES


@pytest.mark.parametrize("architecture", sorted(LOCAL_ARCHITECTURES))
def test_local_architecture_trains_exports_and_loads_frozen(architecture, tmp_path):
    det = build_detector(architecture, anchor_sizes=[8, 16, 32, 64, 128], box_batch_size_per_image=8)
    assert det.roi_heads.box_head.fc6.out_features == BOX_HEAD and det.roi_heads.box_head.fc6.in_features == 256 * 49
    assert det.roi_heads.box_predictor.cls_score.out_features == len(DETECTION_CLASSES) + 1
    assert det.rpn._post_nms_top_n["testing"] == 150  # the 320 variant's proposals at test time
    det.train()
    images = [torch.rand(3, 64, 112)]
    targets = [{"boxes": torch.tensor([[10.0, 10.0, 40.0, 30.0]]), "labels": torch.tensor([3])}]
    losses = det(images, targets)
    sum(losses.values()).backward()
    assert det.roi_heads.box_head.fc6.weight.grad is not None

    path = save_export(export_state(architecture, list(DETECTION_CLASSES), det.state_dict(), anchor_sizes(det)), tmp_path / "d.pt")
    frozen = FasterRCNNBackbone(architecture, weights=str(path), max_objects=5, min_objects=1)
    for key, value in det.state_dict().items():
        assert torch.equal(frozen.detector.state_dict()[key], value), key
    out = frozen(torch.zeros(2, 3, 64, 112, dtype=torch.uint8))
    assert out.global_features.shape[:2] == (2, 256) and all(o.shape[1:] == (256, 7, 7) for o in out.object_features)
    assert anchor_sizes(frozen.detector) == [8, 16, 32, 64, 128]  # from the export


def test_local_architecture_has_no_named_weights():
    with pytest.raises(WeightsError, match="has no published weights"):
        FasterRCNNBackbone("fasterrcnn_mobilenet_v3_large_fpn_box256", weights="DEFAULT")
