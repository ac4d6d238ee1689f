"""Heads: from selected objects (or the scene alone) to action and explanation logits.

Both heads return ``(action_logits (B, num_actions), explanation_logits (B, num_explanations))``.
Channel counts left ``None`` follow the inputs (the OIA module calls ``build``).
"""

from __future__ import annotations

from typing import Literal

from torch import Tensor, nn

from oia_lightning.labels import NUM_ACTIONS, NUM_EXPLANATIONS
from oia_lightning.models.selectors import Selection


class OIAHead(nn.Module):
    """The paper's head on the k selected object-scene tensors.

    Each (C, 7, 7) tensor is average-pooled to C, mapped by a shared linear C->``hidden`` with
    ReLU and dropout; the k vectors are flattened (k * hidden). Action branch: linear ->
    ``action_hidden`` -> ``num_actions``; explanation branch: linear -> ``num_explanations``.
    Empty slots (an image with fewer than k objects) contribute zeros.

    ``forward(selection)``: ``selection.features`` (B, k, C, 7, 7), ``selection.mask`` (B, k).
    """

    def __init__(
        self,
        in_channels: int | None = None,
        num_objects: int | None = None,
        hidden: int = 256,
        action_hidden: int = 64,
        dropout: float = 0.2,
        num_actions: int = NUM_ACTIONS,
        num_explanations: int = NUM_EXPLANATIONS,
    ) -> None:
        super().__init__()
        self.hidden = hidden
        self.action_hidden = action_hidden
        self.dropout = dropout
        self.num_actions = num_actions
        self.num_explanations = num_explanations
        self.in_channels = in_channels
        self.num_objects = num_objects
        self.object_mlp: nn.Module | None = None
        if in_channels is not None and num_objects is not None:
            self.build(in_channels, num_objects)

    def build(self, in_channels: int, num_objects: int) -> None:
        if self.object_mlp is not None:
            if (in_channels, num_objects) != (self.in_channels, self.num_objects):
                raise ValueError(
                    f"head built for {self.num_objects} objects of {self.in_channels} channels, "
                    f"selector gives {num_objects} of {in_channels}"
                )
            return
        self.in_channels, self.num_objects = in_channels, num_objects
        self.object_mlp = nn.Sequential(nn.Linear(in_channels, self.hidden), nn.ReLU(inplace=True), nn.Dropout(self.dropout))
        flat = num_objects * self.hidden
        self.action_branch = nn.Sequential(nn.Linear(flat, self.action_hidden), nn.Linear(self.action_hidden, self.num_actions))
        self.explanation_branch = nn.Linear(flat, self.num_explanations)

    def forward(self, selection: Selection) -> tuple[Tensor, Tensor]:
        x = selection.features.mean(dim=(-2, -1))  # (B, k, C)
        x = self.object_mlp(x) * selection.mask.unsqueeze(-1)  # (B, k, hidden)
        x = x.flatten(1)
        return self.action_branch(x), self.explanation_branch(x)


class GlobalHead(nn.Module):
    """Scene features only: the paper's "only global branch" and its ResNet-101 baseline.

    ``forward(features)``: (B, C, h, w) -> logits. ``pool="avg"`` averages to (B, C);
    ``pool="flatten"`` keeps the layout (B, C*h*w), which lets the head tell left from right.
    ``hidden=None`` gives the baseline's two plain linear heads.
    """

    def __init__(
        self,
        in_channels: int | None = None,
        hidden: int | None = 256,
        dropout: float = 0.2,
        pool: Literal["avg", "flatten"] = "avg",
        num_actions: int = NUM_ACTIONS,
        num_explanations: int = NUM_EXPLANATIONS,
    ) -> None:
        super().__init__()
        self.hidden = hidden
        self.dropout = dropout
        self.pool = pool
        self.num_actions = num_actions
        self.num_explanations = num_explanations
        self.in_channels = in_channels
        self.trunk: nn.Module | None = None
        if in_channels is not None:
            self.build(in_channels)

    def build(self, in_channels: int, spatial: int = 1) -> None:
        """``spatial`` = h*w of the input when ``pool="flatten"``."""
        if self.trunk is not None:
            return
        self.in_channels = in_channels
        width = in_channels * (spatial if self.pool == "flatten" else 1)
        if self.hidden is None:
            self.trunk, out = nn.Identity(), width
        else:
            self.trunk = nn.Sequential(nn.Linear(width, self.hidden), nn.ReLU(inplace=True), nn.Dropout(self.dropout))
            out = self.hidden
        self.action_branch = nn.Linear(out, self.num_actions)
        self.explanation_branch = nn.Linear(out, self.num_explanations)

    def forward(self, features: Tensor) -> tuple[Tensor, Tensor]:
        x = features.flatten(1) if self.pool == "flatten" else features.mean(dim=(-2, -1))
        x = self.trunk(x)
        return self.action_branch(x), self.explanation_branch(x)
