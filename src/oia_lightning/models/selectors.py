"""Selectors: choose the k action-inducing objects of each image.

Every selector takes the N_i objects of each image and the scene's global features and returns
a :class:`Selection`:

* ``features`` (B, k, C, 7, 7): the kept object-scene tensors, each the object's ROI feature
  (C_o channels) concatenated with the global feature map (C_g channels; none when the network
  has no global branch), so C = C_o + C_g; zero where an image has fewer than k objects;
* ``mask`` (B, k) bool: which of the k slots hold an object;
* ``indices`` (B, k) long: the kept objects' indices into the image's N_i detections (-1 = empty);
* ``scores``: per image (N_i,) selection scores (``None`` for selectors that do not score).

Inputs: ``objects`` a list of B tensors (N_i, C_o, 7, 7) (N_i may be 0), ``global_features``
(B, C_g, 7, 7) or ``None``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor, nn


@dataclass
class Selection:
    features: Tensor
    mask: Tensor
    indices: Tensor
    scores: list[Tensor] | None = None

    @property
    def k(self) -> int:
        return self.features.shape[1]


def object_scene_tensors(objects: Tensor, global_features: Tensor | None) -> Tensor:
    """(N, C_o, 7, 7) objects of one image + its (C_g, 7, 7) scene -> (N, C_o + C_g, 7, 7)."""
    if global_features is None:
        return objects
    scene = global_features.unsqueeze(0).expand(objects.shape[0], -1, -1, -1)
    return torch.cat([objects, scene], dim=1)


def _gather(tensors: list[Tensor], indices: list[Tensor], weights: list[Tensor | None] | None, k: int) -> Selection:
    """Stack each image's chosen rows into k slots, padding with zeros."""
    b = len(tensors)
    c, h, w = tensors[0].shape[1:]
    ref = tensors[0]
    features = ref.new_zeros(b, k, c, h, w)
    mask = torch.zeros(b, k, dtype=torch.bool, device=ref.device)
    index = torch.full((b, k), -1, dtype=torch.long, device=ref.device)
    for i, (t, idx) in enumerate(zip(tensors, indices)):
        n = len(idx)
        if n == 0:
            continue
        kept = t[idx]
        if weights is not None and weights[i] is not None:
            kept = kept * weights[i].view(-1, 1, 1, 1)
        features[i, :n] = kept
        mask[i, :n] = True
        index[i, :n] = idx
    return Selection(features=features, mask=mask, indices=index)


class _ScoringSelector(nn.Module):
    """Shared by the top-k and local selectors: a small conv net scores each object, keep the k best.

    The score network is the paper's: conv3x3 C->256, ReLU, conv3x3 256->16, ReLU, conv3x3 16->1,
    average pool, on the input divided by sqrt(C). With ``hard=False`` (default) the softmax of the
    kept objects' scores, times the number kept, weights their features (mean weight 1), so the
    selector learns from the loss as the paper intends. ``hard=True`` reproduces the authors'
    release: a final ReLU, and the scores never touch the features (the selector gets no gradient).
    """

    uses_global_for_score = True

    def __init__(self, k: int = 10, in_channels: int | None = None, hidden: tuple[int, int] = (256, 16), hard: bool = False) -> None:
        super().__init__()
        if k < 1:
            raise ValueError(f"k must be at least 1, got {k}")
        self.k = k
        self.hidden = tuple(hidden)
        self.hard = hard
        self.in_channels = in_channels
        self.score_net: nn.Module | None = None
        if in_channels is not None:
            self._build_score_net(in_channels)

    def build(self, object_channels: int, global_channels: int) -> int:
        """Create the score network for these inputs; returns the channels of the selected tensors."""
        score_in = object_channels + (global_channels if self.uses_global_for_score else 0)
        if self.score_net is None:
            self._build_score_net(score_in)
        elif score_in != self.in_channels:
            raise ValueError(f"selector built for {self.in_channels} channels, inputs give {score_in}")
        return object_channels + global_channels

    def _build_score_net(self, in_channels: int) -> None:
        self.in_channels = in_channels
        h1, h2 = self.hidden
        layers: list[nn.Module] = [
            nn.Conv2d(in_channels, h1, 3, padding=1), nn.ReLU(inplace=True),
            nn.Conv2d(h1, h2, 3, padding=1), nn.ReLU(inplace=True),
            nn.Conv2d(h2, 1, 3, padding=1),
        ]
        if self.hard:
            layers.append(nn.ReLU(inplace=True))
        layers += [nn.AdaptiveAvgPool2d(1), nn.Flatten(0)]
        self.score_net = nn.Sequential(*layers)
        if self.hard:
            # No loss reaches it: frozen, so DDP (which refuses parameters without gradients)
            # trains the rest, and the optimiser holds no parameters it never updates.
            self.score_net.requires_grad_(False)

    def forward(self, objects: list[Tensor], global_features: Tensor | None) -> Selection:
        tensors, indices, weights, scores = [], [], [], []
        for i, obj in enumerate(objects):
            g = None if global_features is None else global_features[i]
            t = object_scene_tensors(obj, g)
            score_in = t if self.uses_global_for_score else obj
            s = self.score_net(score_in / math.sqrt(score_in.shape[1])) if len(obj) else obj.new_zeros(0)
            idx = s.topk(min(self.k, len(s))).indices
            tensors.append(t)
            indices.append(idx)
            scores.append(s)
            weights.append(torch.softmax(s[idx], dim=0) * len(idx) if len(idx) else None)
        sel = _gather(tensors, indices, None if self.hard else weights, self.k)
        sel.scores = scores
        return sel


class TopKSelector(_ScoringSelector):
    """The paper's selector: scores each object-scene tensor (object + global) and keeps the top k."""


class LocalSelector(_ScoringSelector):
    """Wang et al.'s local selector: scores object features alone, no scene context in the score."""

    uses_global_for_score = False


class RandomSelector(nn.Module):
    """Keeps k objects chosen uniformly at random (the paper's "random selection" ablation)."""

    def __init__(self, k: int = 10) -> None:
        super().__init__()
        self.k = k

    def build(self, object_channels: int, global_channels: int) -> int:
        return object_channels + global_channels

    def forward(self, objects: list[Tensor], global_features: Tensor | None) -> Selection:
        tensors, indices = [], []
        for i, obj in enumerate(objects):
            g = None if global_features is None else global_features[i]
            tensors.append(object_scene_tensors(obj, g))
            indices.append(torch.randperm(len(obj), device=obj.device)[: self.k])
        return _gather(tensors, indices, None, self.k)


class AllObjectsPooled(nn.Module):
    """Averages all of an image's objects into one (k = 1): the paper's "only local branch"."""

    k = 1

    def build(self, object_channels: int, global_channels: int) -> int:
        return object_channels + global_channels

    def forward(self, objects: list[Tensor], global_features: Tensor | None) -> Selection:
        tensors, indices = [], []
        for i, obj in enumerate(objects):
            g = None if global_features is None else global_features[i]
            mean = obj.mean(dim=0, keepdim=True) if len(obj) else obj
            tensors.append(object_scene_tensors(mean, g))
            indices.append(torch.zeros(len(mean), dtype=torch.long, device=obj.device))
        return _gather(tensors, indices, None, 1)
