"""The global module: scene context from the backbone's feature map."""

from __future__ import annotations

from torch import Tensor, nn

from oia_lightning.models.lazy import build_once


class GlobalModule(nn.Module):
    """Two 3x3 convolutions with ReLU, then adaptive average pooling (the paper's global branch).

    ``forward``: (B, in_channels, h, w) -> (B, out_channels, pool_size, pool_size).
    ``in_channels`` follows the backbone when left ``None`` (set by the OIA module).
    """

    def __init__(
        self, in_channels: int | None = None, hidden_channels: int = 512, out_channels: int = 256, pool_size: int = 7
    ) -> None:
        super().__init__()
        self.in_channels = in_channels
        self.hidden_channels = hidden_channels
        self.out_channels = out_channels
        self.pool_size = pool_size
        self.layers: nn.Module | None = None
        if in_channels is not None:
            self.build(in_channels)

    def build(self, in_channels: int) -> None:
        build_once(self, "global module", {"channels": in_channels}, lambda: self._build(in_channels))

    def _build(self, in_channels: int) -> None:
        self.in_channels = in_channels
        self.layers = nn.Sequential(
            nn.Conv2d(in_channels, self.hidden_channels, 3, padding=1),
            nn.ReLU(inplace=True),
            nn.Conv2d(self.hidden_channels, self.out_channels, 3, padding=1),
            nn.ReLU(inplace=True),
            nn.AdaptiveAvgPool2d(self.pool_size),
        )

    def forward(self, features: Tensor) -> Tensor:
        return self.layers(features)
