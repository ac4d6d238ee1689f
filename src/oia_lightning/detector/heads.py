"""Optional heads trained with the detector, so that its features carry what the explanations need.

A detector trained only to find ten classes has no reason to keep a traffic light's colour or the
style of a lane marking in its features, and the frozen OIA backbone reads exactly those features.
Each head is a config switch of ``oia detector fit`` with its own loss weight:

* :class:`LightColourHead` reads the 7x7 RoI features of each labelled traffic light (the same
  RoI Align features the OIA model pools for its objects) and predicts its colour
  (``LIGHT_COLOURS``: none, red, green, yellow);
* :class:`LaneHead` reads the feature map the OIA model's global module reads (the level
  :func:`~oia_lightning.models.detector_backbone.global_level` picks) and predicts, per cell, which
  lane-marking classes (``LANE_CLASSES``: solid / dashed on the left and on the right, crossing)
  pass through it.

The heads are only for training: the export keeps their weights beside the detector's, and the
OIA backbone records which heads its detector had, but runs the detector alone.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from oia_lightning.data.detection_labels import LIGHT_COLOURS
from oia_lightning.data.lanes import LANE_CLASSES

HEAD_NAMES = ("colour", "lanes")


class LightColourHead(nn.Module):
    """(N, C, 7, 7) RoI features -> (N, len(LIGHT_COLOURS)) colour logits.

    A 1x1 convolution to ``reduce`` channels keeps where in the box a lamp is lit (red on top,
    green at the bottom), then two linear layers.
    """

    def __init__(self, in_channels: int, reduce: int = 32, hidden: int = 64, pool_size: int = 7) -> None:
        super().__init__()
        self.layers = nn.Sequential(
            nn.Conv2d(in_channels, reduce, 1),
            nn.ReLU(inplace=True),
            nn.Flatten(1),
            nn.Linear(reduce * pool_size * pool_size, hidden),
            nn.ReLU(inplace=True),
            nn.Linear(hidden, len(LIGHT_COLOURS)),
        )

    def forward(self, roi_features: Tensor) -> Tensor:
        return self.layers(roi_features)


class LaneHead(nn.Module):
    """(B, C, h, w) feature map -> (B, len(LANE_CLASSES), h, w) lane-marking logits per cell."""

    def __init__(self, in_channels: int, hidden: int = 64) -> None:
        super().__init__()
        self.layers = nn.Sequential(
            nn.Conv2d(in_channels, hidden, 3, padding=1), nn.ReLU(inplace=True), nn.Conv2d(hidden, len(LANE_CLASSES), 1)
        )

    def forward(self, features: Tensor) -> Tensor:
        return self.layers(features)


def lane_cells(
    targets: Tensor, image_size: tuple[int, int], stride: float, grid: tuple[int, int]
) -> tuple[Tensor, Tensor]:
    """One frame's pixel maps (K, H, W) -> its cell targets (K, *grid) and which cells are in the frame (*grid).

    ``image_size`` is the frame's size as the detector sees it (after any resize), ``stride`` the
    feature map's in pixels: a cell is on when any pixel of a marking falls in it; cells of the
    padding are left out.
    """
    h = min(grid[0], max(1, math.ceil(image_size[0] / stride)))
    w = min(grid[1], max(1, math.ceil(image_size[1] / stride)))
    cells = F.adaptive_max_pool2d(targets.float()[None], (h, w))[0]
    out = targets.new_zeros((targets.shape[0], *grid), dtype=torch.float32)
    valid = torch.zeros(grid, dtype=torch.bool, device=targets.device)
    out[:, :h, :w] = cells
    valid[:h, :w] = True
    return out, valid


class LaneIoU(nn.Module):
    """Intersection over union per lane class over the cells of a split (logit > 0 is "on")."""

    def __init__(self) -> None:
        super().__init__()
        for name in ("tp", "fp", "fn"):
            self.register_buffer(name, torch.zeros(len(LANE_CLASSES), dtype=torch.float64), persistent=False)

    def update(self, logits: Tensor, targets: Tensor, valid: Tensor) -> None:
        """(B, K, h, w) logits and 0/1 targets, (B, h, w) valid cells."""
        pred, true = logits > 0, targets > 0.5
        v = valid[:, None]
        self.tp += (pred & true & v).sum(dim=(0, 2, 3)).double()
        self.fp += (pred & ~true & v).sum(dim=(0, 2, 3)).double()
        self.fn += (~pred & true & v).sum(dim=(0, 2, 3)).double()

    def compute(self) -> dict[str, Tensor]:
        """{class: IoU} for classes present or predicted, and ``mean`` over them."""
        union = self.tp + self.fp + self.fn
        out = {c: (self.tp[i] / union[i]).float() for i, c in enumerate(LANE_CLASSES) if union[i] > 0}
        if out:
            out["mean"] = torch.stack(list(out.values())).mean()
        return out

    def reset(self) -> None:
        for t in (self.tp, self.fp, self.fn):
            t.zero_()
