"""A Faster R-CNN sized for small frames: :func:`fasterrcnn_small_fpn`, built by name like torchvision's.

torchvision's detection builders are made for COCO frames of 800-1333 px. On the synthetic scenes'
224x384 frames their MobileNetV3-FPN returns two levels, both at stride 32 (7x12 cells), so an
object of the scenes' median side (21 px) covers less than one cell of every map: the region
proposals cannot place it and a 7x7 RoI Align of it averages its surroundings (``docs/detector.md``).

``fasterrcnn_small_fpn`` is torchvision's Faster R-CNN (RPN, RoI heads, losses, post-processing)
on a trunk small enough to train from scratch on a 2-core CPU in minutes:

* the trunk: five stride-2 stages of 3x3 convolutions with batch norm (momentum 0.1: torchvision's
  MobileNetV3 default of 0.01 leaves the running statistics far off after a few hundred steps),
  16, 32, 64, 128 and 192 channels, a residual block after each stage but the first;
* an FPN of 64 channels over the stride 8, 16 and 32 stages (levels ``"0"``, ``"1"``, ``"2"``: 28x48,
  14x24 and 7x12 on a 224x384 frame) and a stride-64 max-pooled level (``"pool"``) for the RPN;
* one anchor size a level, 16, 32, 64 and 128 px (three aspect ratios), for objects of 8-100 px;
* objects pooled from the level their size fits: a box of side 32-64 px from stride 8, 64-128 px
  from stride 16, larger from stride 32 (smaller ones from stride 8);
* a box head of 256 features (torchvision's is 1024 wide, 12.8 M parameters on 256 channels).

The builder takes torchvision's builder arguments (``weights``, ``num_classes``,
``weights_backbone``, and any :class:`~torchvision.models.detection.FasterRCNN` keyword), so
:func:`oia_lightning.models.weights.build_torchvision_model` builds it like any torchvision detector;
it has no pretrained weights (``weights`` and ``weights_backbone`` must be None: start it from a
file of ``oia detector export`` instead).
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable
from typing import Any

from torch import Tensor, nn
from torchvision.models.detection import FasterRCNN
from torchvision.models.detection.anchor_utils import AnchorGenerator
from torchvision.models.detection.backbone_utils import BackboneWithFPN
from torchvision.models.detection.faster_rcnn import FastRCNNPredictor, TwoMLPHead
from torchvision.models.detection.rpn import RPNHead
from torchvision.ops import MultiScaleRoIAlign
from torchvision.ops.feature_pyramid_network import LastLevelMaxPool

SMALL_FPN = "fasterrcnn_small_fpn"

#: The trunk's stages: (channels, residual blocks after the stride-2 convolution).
SMALL_STAGES = ((16, 0), (32, 1), (64, 1), (128, 1), (192, 1))
#: The stages the FPN reads (1-based: stage 3 is at stride 8) and its width.
SMALL_FPN_STAGES = (3, 4, 5)
SMALL_FPN_CHANNELS = 64
#: One anchor size a level (the FPN's three and its max-pooled one), in pixels.
SMALL_ANCHORS = (16, 32, 64, 128)
SMALL_BOX_FEATURES = 256
#: RoI Align's level rule (the FPN paper's k0; level k is at stride 2**k): a box of side 64 px is
#: pooled from stride 16, each halving of the side a level finer (down to stride 8), each doubling a
#: level coarser. torchvision's 224 px would pool every object of the scenes from stride 8.
CANONICAL_SCALE, CANONICAL_LEVEL = 64, 4
BN_MOMENTUM = 0.1


def _conv_bn_relu(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cout, 3, stride, 1, bias=False),
        nn.BatchNorm2d(cout, momentum=BN_MOMENTUM),
        nn.ReLU(inplace=True),
    )


class ResidualBlock(nn.Module):
    """Two 3x3 convolutions with batch norm and an identity shortcut: (B, C, H, W) -> (B, C, H, W)."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.first = _conv_bn_relu(channels, channels)
        self.second = nn.Sequential(
            nn.Conv2d(channels, channels, 3, 1, 1, bias=False), nn.BatchNorm2d(channels, momentum=BN_MOMENTUM)
        )

    def forward(self, x: Tensor) -> Tensor:
        return (x + self.second(self.first(x))).relu_()


def small_trunk(stages: tuple[tuple[int, int], ...] = SMALL_STAGES) -> nn.Sequential:
    """The trunk: stage ``s<k>`` maps (B, C_{k-1}, H, W) to (B, C_k, H/2, W/2), at stride 2**k."""
    layers: OrderedDict[str, nn.Module] = OrderedDict()
    cin = 3
    for k, (cout, blocks) in enumerate(stages, start=1):
        layers[f"s{k}"] = nn.Sequential(_conv_bn_relu(cin, cout, 2), *(ResidualBlock(cout) for _ in range(blocks)))
        cin = cout
    return nn.Sequential(layers)


def fasterrcnn_small_fpn(
    *,
    weights: Any = None,
    progress: bool = True,
    num_classes: int | None = None,
    weights_backbone: Any = None,
    trainable_backbone_layers: int | None = None,
    **kwargs: Any,
) -> FasterRCNN:
    """The small Faster R-CNN (see the module docstring), randomly initialised.

    ``num_classes`` counts the background (default 91, COCO's, as torchvision's builders);
    ``kwargs`` go to :class:`~torchvision.models.detection.FasterRCNN` (samplers, proposal counts,
    ``min_size``/``max_size``; the anchors, heads and RoI pool are this architecture's).
    """
    del progress, trainable_backbone_layers  # torchvision's builder arguments, nothing to do here
    if weights is not None or weights_backbone is not None:
        raise ValueError(
            f"{SMALL_FPN} has no pretrained weights (got weights={weights!r}, weights_backbone={weights_backbone!r}): "
            f"train it from scratch (null), or start from a file written by `oia detector export`."
        )
    trunk = small_trunk()
    channels = [SMALL_STAGES[k - 1][0] for k in SMALL_FPN_STAGES]
    names = [str(i) for i in range(len(SMALL_FPN_STAGES))]
    backbone = BackboneWithFPN(
        trunk,
        {f"s{k}": name for k, name in zip(SMALL_FPN_STAGES, names, strict=True)},
        channels,
        SMALL_FPN_CHANNELS,
        extra_blocks=LastLevelMaxPool(),
    )
    anchors = AnchorGenerator(tuple((s,) for s in SMALL_ANCHORS), ((0.5, 1.0, 2.0),) * len(SMALL_ANCHORS))
    pool = MultiScaleRoIAlign(names, 7, 2, canonical_scale=CANONICAL_SCALE, canonical_level=CANONICAL_LEVEL)
    box_head = TwoMLPHead(SMALL_FPN_CHANNELS * 7 * 7, SMALL_BOX_FEATURES)
    kwargs.setdefault("min_size", 224)  # torchvision's resize, which the project's callers replace
    kwargs.setdefault("max_size", 384)
    return FasterRCNN(
        backbone,
        num_classes=None,
        rpn_anchor_generator=anchors,
        rpn_head=RPNHead(SMALL_FPN_CHANNELS, 3),
        box_roi_pool=pool,
        box_head=box_head,
        box_predictor=FastRCNNPredictor(SMALL_BOX_FEATURES, 91 if num_classes is None else num_classes),
        **kwargs,
    )


#: The project's own architectures, built by name beside torchvision's.
ARCHITECTURES: dict[str, Callable[..., nn.Module]] = {SMALL_FPN: fasterrcnn_small_fpn}
