"""The scene branch (beyond the paper): a light image branch trained with the OIA loss.

The paper's scene context is the frozen detector's feature map, which carries what the detector
was trained for; a lane line's style or a light's colour may not survive in it. Every published
model that beats the paper fine-tunes its image features end to end. :class:`SceneBranch` does
that at a cost a feature cache keeps small: the frozen detector still runs once per frame (its
outputs cached), and beside it a small convolutional network reads a reduced copy of the frame
(``FasterRCNNBackbone(scene_image=[h, w])``, stored in the cache as uint8) and learns, from the
OIA loss alone, what the explanations need. Its (B, out_channels, 7, 7) map is concatenated to the
global module's, so the selector and the head see both. It trains at its own learning rate
(``OIAModule(scene_branch_lr=...)``, a parameter group of the optimiser).

``forward``: (B, 3, h, w) uint8 (or float in [0, 1]) -> (B, out_channels, pool_size, pool_size).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn
from torchvision.models.resnet import BasicBlock

# ImageNet's mean and spread: the frame is normalised as the detectors normalise theirs.
_MEAN = (0.485, 0.456, 0.406)
_STD = (0.229, 0.224, 0.225)


class _Normalise(nn.Module):
    """uint8 (or float in [0, 1]) frames -> float frames normalised by ImageNet's mean and spread."""

    def __init__(self) -> None:
        super().__init__()
        self.register_buffer("mean", torch.tensor(_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(_STD).view(1, 3, 1, 1), persistent=False)

    def forward(self, images: Tensor, size: tuple[int, int] | None = None) -> Tensor:
        x = images.float().div(255.0) if images.dtype == torch.uint8 else images.float()
        if size is not None and tuple(x.shape[-2:]) != size:
            x = nn.functional.interpolate(x, size=size, mode="bilinear", antialias=True, align_corners=False)
        return (x - self.mean) / self.std


class SceneBranch(nn.Module):
    """One stage per entry of ``channels``: a strided 3x3 convolution with batch norm and ReLU
    (halving the resolution), then ``blocks`` residual blocks (torchvision's ResNet
    ``BasicBlock``); a 1x1 convolution to ``out_channels``, adaptive average pooling to ``pool_size``."""

    def __init__(
        self, channels: Sequence[int] = (32, 64, 96, 128), out_channels: int = 64, pool_size: int = 7, blocks: int = 0
    ) -> None:
        super().__init__()
        if not channels or min(channels) < 1 or out_channels < 1 or blocks < 0:
            raise ValueError(
                f"channels: at least one positive width, out_channels >= 1, blocks >= 0; got {list(channels)}, {out_channels}, {blocks}"
            )
        self.channels = tuple(channels)
        self.out_channels = out_channels
        self.pool_size = pool_size
        self.blocks = blocks
        layers: list[nn.Module] = []
        c_in = 3
        for c in self.channels:
            layers += [nn.Conv2d(c_in, c, 3, stride=2, padding=1, bias=False), nn.BatchNorm2d(c), nn.ReLU(inplace=True)]
            layers += [BasicBlock(c, c) for _ in range(blocks)]
            c_in = c
        layers += [nn.Conv2d(c_in, out_channels, 1), nn.ReLU(inplace=True), nn.AdaptiveAvgPool2d(pool_size)]
        self.layers = nn.Sequential(*layers)
        self.normalise = _Normalise()

    def forward(self, images: Tensor) -> Tensor:
        return self.layers(self.normalise(images).to(self.layers[0].weight.dtype))


class ResNetSceneBranch(nn.Module):
    """A torchvision ResNet trunk (``architecture``, random initial weights: nothing is downloaded)
    as the scene branch, on the reduced frame resized to ``input_size`` (None: as cached); its last
    stage's map through a 1x1 convolution to ``out_channels``, average-pooled to ``pool_size``.

    The end-to-end image baseline of the paper is such a network on the whole frame; here it adds
    to the object-induced model's scene instead of replacing it.
    """

    def __init__(
        self,
        architecture: str = "resnet18",
        out_channels: int = 64,
        pool_size: int = 7,
        input_size: Sequence[int] | None = None,
    ) -> None:
        super().__init__()
        import torchvision

        net = torchvision.models.get_model(architecture, weights=None)
        self.architecture = architecture
        self.out_channels = out_channels
        self.pool_size = pool_size
        self.input_size = None if input_size is None else tuple(int(v) for v in input_size)
        self.trunk = nn.Sequential(
            net.conv1, net.bn1, net.relu, net.maxpool, net.layer1, net.layer2, net.layer3, net.layer4
        )
        width = net.fc.in_features
        self.project = nn.Sequential(
            nn.Conv2d(width, out_channels, 1), nn.ReLU(inplace=True), nn.AdaptiveAvgPool2d(pool_size)
        )
        self.normalise = _Normalise()

    def forward(self, images: Tensor) -> Tensor:
        return self.project(self.trunk(self.normalise(images, self.input_size).to(self.trunk[0].weight.dtype)))
