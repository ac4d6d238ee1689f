"""A cheap frozen backbone for the feature-cache tests, and the data module they build it on."""

from __future__ import annotations

import torch
from torch import nn

from oia_lightning.data.datamodule import OIADataModule
from oia_lightning.data.outputs import BackboneOutput


class CountingBackbone(nn.Module):
    """A cheap frozen backbone whose outputs follow the image, counting the images it sees.

    Set ``fail_after`` to raise KeyboardInterrupt (as Ctrl-C would) once that many images went through.
    """

    def __init__(self, max_objects: int = 3, seed: int = 0, weights: str | None = None) -> None:
        super().__init__()
        self.max_objects = max_objects
        self.seed = seed
        self.weights = weights
        self.fail_after: int | None = None
        self.scale = 1.0  # of the feature maps
        self.images_seen = 0
        self.frozen = True

    global_channels = object_channels = 4
    # The rest of the backbone contract (oia_lightning.models.contracts.Backbone).
    global_size = scene_image = None
    persistent = True
    objects = "detected"

    def forward(self, images, file_names=None) -> BackboneOutput:
        if self.fail_after is not None and self.images_seen + len(images) > self.fail_after:
            raise KeyboardInterrupt
        self.images_seen += len(images)
        x = torch.stack([im.float() / 255 for im in images])  # (B, 3, H, W)
        g = nn.functional.adaptive_avg_pool2d(x, (2, 3)).repeat(1, 2, 1, 1)[:, :4] * self.scale  # (B, 4, 2, 3)
        n = [1 + int(im.float().mean()) % self.max_objects for im in images]
        objs = [g[i, :, :1, :1].expand(k, 4, 7, 7) * torch.arange(1, k + 1).view(k, 1, 1, 1) for i, k in enumerate(n)]
        boxes = [torch.arange(4 * k, dtype=torch.float32).view(k, 4) for k in n]
        return BackboneOutput(
            g, objs, boxes, [torch.linspace(1, 0.5, k) for k in n], [torch.ones(k, dtype=torch.long) for k in n]
        )


def tiny_datamodule(root, **kwargs) -> OIADataModule:
    return OIADataModule(root=str(root), batch_size=2, num_workers=0, **kwargs)
