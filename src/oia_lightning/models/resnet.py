"""The paper's image-only baseline as a backbone: :class:`ResNetBackbone` (global features, no objects)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal

import torch
from torch import Tensor, nn

from oia_lightning.data.outputs import BackboneOutput, to_float_images
from oia_lightning.models.weights import build_torchvision_model

ResNetArchitecture = Literal["resnet18", "resnet34", "resnet50", "resnet101", "resnet152"]


class ResNetBackbone(nn.Module):
    """An ImageNet ResNet on a resized image: the paper's baseline (global features, no objects).

    Returns ``global_features`` (B, 2048, h, w) (512 for resnet18/34) and no objects. The image
    is resized to ``input_size`` (the paper: 224x224) and normalised here.
    """

    objects = None  # it detects none (the backbone contract)
    scene_image = None  # it outputs no reduced frames

    def __init__(
        self,
        architecture: ResNetArchitecture = "resnet101",
        weights: str | None = "DEFAULT",
        input_size: tuple[int, int] = (224, 224),
        frozen: bool = False,
        seed: int = 0,
    ) -> None:
        super().__init__()
        self.architecture = architecture
        self.weights = weights
        self.input_size = tuple(input_size)
        self._frozen = frozen
        self.seed = seed
        net, _ = build_torchvision_model(architecture, weights, seed)
        self.body = nn.Sequential(*list(net.children())[:-2])  # drop avgpool + fc
        self._channels = net.fc.in_features
        self.register_buffer("mean", torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1), persistent=False)
        if frozen:
            self.requires_grad_(False)
            self.eval()

    @property
    def frozen(self) -> bool:
        return self._frozen

    @property
    def persistent(self) -> bool:
        return not self._frozen or self.weights is None

    @property
    def global_channels(self) -> int:
        return self._channels

    @property
    def object_channels(self) -> int:
        return 0

    @property
    def global_size(self) -> tuple[int, int]:
        """(h, w) of the global feature map (stride 32)."""
        return (-(-self.input_size[0] // 32), -(-self.input_size[1] // 32))

    def train(self, mode: bool = True) -> ResNetBackbone:
        return super().train(mode and not self._frozen)

    def forward(self, images: Tensor | list[Tensor], file_names: Sequence[str] | None = None) -> BackboneOutput:
        if isinstance(images, Tensor):  # one resize for the whole batch
            x = images.float().div_(255) if images.dtype == torch.uint8 else images.float()
            x = nn.functional.interpolate(x, size=self.input_size, mode="bilinear", antialias=True)
        else:
            x = torch.stack(
                [
                    nn.functional.interpolate(i[None], size=self.input_size, mode="bilinear", antialias=True)[0]
                    for i in to_float_images(images)
                ]
            )
        with torch.set_grad_enabled(torch.is_grad_enabled() and not self._frozen):
            feats = self.body((x - self.mean) / self.std)
        return BackboneOutput(global_features=feats)
