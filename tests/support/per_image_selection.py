"""The selectors' earlier per-image path, kept as the reference the batched selectors must match.

Image by image: build every object's (N_i, C_o + C_g, 7, 7) object-scene tensor, score it with
the selector's own score network, keep the top k, weight the kept tensors by the softmax of their
scores times the number kept (unless ``hard``), and stack them into k zero-padded slots.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from oia_lightning.models.selectors import _ScoringSelector


def object_scene_tensors(objects: Tensor, scene: Tensor | None) -> Tensor:
    if scene is None:
        return objects
    return torch.cat([objects, scene.unsqueeze(0).expand(objects.shape[0], -1, -1, -1)], dim=1)


def per_image_select(selector: _ScoringSelector, objects: list[Tensor], global_features: Tensor | None):
    """-> features (B, k, C, 7, 7), mask (B, k), indices (B, k), scores: list of (N_i,)."""
    k = selector.k
    b = len(objects)
    c = objects[0].shape[1] + (0 if global_features is None else global_features.shape[1])
    features = objects[0].new_zeros(b, k, c, 7, 7)
    mask = torch.zeros(b, k, dtype=torch.bool)
    indices = torch.full((b, k), -1, dtype=torch.long)
    scores = []
    for i, obj in enumerate(objects):
        g = None if global_features is None else global_features[i]
        t = object_scene_tensors(obj, g)
        score_in = t if selector.uses_global_for_score else obj
        if len(obj):
            s = selector.score_net(score_in / math.sqrt(score_in.shape[1])).flatten()
        else:
            s = obj.new_zeros(0)
        scores.append(s)
        idx = s.topk(min(k, len(s))).indices
        kept = t[idx]
        if not selector.hard and len(idx):
            kept = kept * (torch.softmax(s[idx], dim=0) * len(idx)).view(-1, 1, 1, 1)
        features[i, : len(idx)] = kept
        mask[i, : len(idx)] = True
        indices[i, : len(idx)] = idx
    return features, mask, indices, scores
