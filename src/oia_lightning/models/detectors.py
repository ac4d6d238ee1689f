"""Faster R-CNN architectures beyond torchvision's own, built with torchvision's parts.

``fasterrcnn_mobilenet_v3_large_fpn_box256`` (the demo's) and ``..._small_fpn_box256``:
torchvision's MobileNetV3 FPN detector (an FPN on the backbone's last two stages, 256 channels,
five anchor sizes on each level) with a box head of 256 features instead of 1024, and the
test-time proposal counts of torchvision's 320 variant (150 an image). The box head's first
layer (7 x 7 x 256 inputs) is most of the weights and, with 1024 features, a third of a CPU
training step and most of the cache's time; the ROI features the OIA model pools keep their
shape (256 x 7 x 7). There are no pretrained weights for them.

Every builder here takes the arguments of torchvision's detection builders (``weights``,
``weights_backbone``, ``num_classes``, ``trainable_backbone_layers`` and :class:`FasterRCNN`'s
keyword arguments), so :func:`builder` serves them and torchvision's alike.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torchvision
from torch import nn
from torchvision.models import MobileNet_V3_Large_Weights, MobileNet_V3_Small_Weights
from torchvision.models.detection.anchor_utils import AnchorGenerator
from torchvision.models.detection.backbone_utils import mobilenet_backbone
from torchvision.models.detection.faster_rcnn import FasterRCNN, FastRCNNPredictor, TwoMLPHead

__all__ = [
    "LOCAL_ARCHITECTURES",
    "builder",
    "fasterrcnn_mobilenet_v3_large_fpn_box256",
    "fasterrcnn_mobilenet_v3_small_fpn_box256",
    "has_named_weights",
]

BOX_HEAD = 256  # box head features (torchvision's detectors: 1024)
ROI_SIZE = 7  # torchvision's RoI Align output


def _mobilenet_v3_fpn(
    backbone_name: str,
    weights_enum: Any,
    *,
    weights: None = None,
    weights_backbone: str | None = None,
    num_classes: int = 91,
    trainable_backbone_layers: int | None = None,
    **kwargs: Any,
) -> FasterRCNN:
    if weights is not None:
        raise ValueError(f"fasterrcnn_{backbone_name}_fpn_box256 has no pretrained weights: use weights=None")
    backbone_weights = weights_enum[weights_backbone] if weights_backbone else None
    layers = trainable_backbone_layers if trainable_backbone_layers is not None else (3 if backbone_weights else 6)
    backbone = mobilenet_backbone(backbone_name=backbone_name, weights=backbone_weights, fpn=True, trainable_layers=layers)
    sizes = ((32, 64, 128, 256, 512),) * 3  # feature maps '0', '1', 'pool'
    anchors = AnchorGenerator(sizes, ((0.5, 1.0, 2.0),) * len(sizes))
    box_head = TwoMLPHead(backbone.out_channels * ROI_SIZE**2, BOX_HEAD)
    defaults = {
        "min_size": 320, "max_size": 640, "rpn_score_thresh": 0.05,
        "rpn_pre_nms_top_n_test": 150, "rpn_post_nms_top_n_test": 150,
    }
    return FasterRCNN(
        backbone, num_classes=None, rpn_anchor_generator=anchors, box_head=box_head,
        box_predictor=FastRCNNPredictor(BOX_HEAD, num_classes), **{**defaults, **kwargs},
    )


def fasterrcnn_mobilenet_v3_large_fpn_box256(**kwargs: Any) -> FasterRCNN:
    """MobileNetV3-Large FPN Faster R-CNN with a 256-feature box head (see the module docstring)."""
    return _mobilenet_v3_fpn("mobilenet_v3_large", MobileNet_V3_Large_Weights, **kwargs)


def fasterrcnn_mobilenet_v3_small_fpn_box256(**kwargs: Any) -> FasterRCNN:
    """MobileNetV3-Small FPN Faster R-CNN with a 256-feature box head (see the module docstring)."""
    return _mobilenet_v3_fpn("mobilenet_v3_small", MobileNet_V3_Small_Weights, **kwargs)


LOCAL_ARCHITECTURES: dict[str, Callable[..., nn.Module]] = {
    "fasterrcnn_mobilenet_v3_large_fpn_box256": fasterrcnn_mobilenet_v3_large_fpn_box256,
    "fasterrcnn_mobilenet_v3_small_fpn_box256": fasterrcnn_mobilenet_v3_small_fpn_box256,
}


def builder(architecture: str) -> Callable[..., nn.Module]:
    """The builder of ``architecture``: one of :data:`LOCAL_ARCHITECTURES`, else torchvision's."""
    return LOCAL_ARCHITECTURES.get(architecture) or torchvision.models.get_model_builder(architecture)


def has_named_weights(architecture: str) -> bool:
    """Whether torchvision publishes named weights for ``architecture``."""
    return architecture not in LOCAL_ARCHITECTURES
