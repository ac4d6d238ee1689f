"""Beyond the paper: explanations that go through the objects, one token per kept object.

:class:`ObjectTokenHead` scores every explanation that objects cause (the 14 of
:data:`~oia_lightning.labels.OBJECT_CAUSED`) *per object*, from that object's token alone, and
pools the scores over the frame's objects, as multiple-instance learning pools over the instances of
a bag:

* a token is the object's own part of its slot (the detector's 7x7 ROI feature, averaged; with
  :class:`~oia_lightning.models.geometry.ObjectGeometry` before the head, its box, class and score
  added), never the scene the slot also carries; a shared MLP maps it to ``hidden``, a linear layer
  to 14 logits, one per object-caused explanation;
* ``pool="lse"``: an explanation's logit is ``t * log(exp(b / t) + sum_i exp(l_i / t))`` over the
  frame's objects i, b a learned logit for "no object says so" and t the ``temperature`` (a smooth
  maximum: the object that scores highest decides, the others add a little); ``pool="max"``:
  ``max(b, max_i l_i)``. Without objects the logit is b: the explanation goes with its objects.
* the scene (the global module's 7x7 map, read position by position as
  :class:`~oia_lightning.models.heads.LayoutOIAHead` reads it) gives the 7 other explanations (lane
  markings, "the road is clear", the turn lanes) and, with the 21 explanation logits, the 4 actions.

So the evidence of an object-caused explanation *is* the objects that score it: removing an object
(:func:`~oia_lightning.models.evidence.object_evidence`) removes its share of the pooled logit and
nothing else, and ``oia test``'s objects-removed scores (:mod:`oia_lightning.evaluation.faithfulness`)
take the 14 back to b.
Needs a global module and a selector that keeps objects one per slot
(:class:`~oia_lightning.models.selectors.AllObjectsSelector`). ``configs/beyond/object_tokens.yaml``.
"""

from __future__ import annotations

from typing import Literal

import torch
from torch import Tensor, nn

from oia_lightning.labels import NUM_ACTIONS, NUM_EXPLANATIONS, OBJECT_CAUSED
from oia_lightning.models.heads import scene_layout
from oia_lightning.models.lazy import build_once
from oia_lightning.models.selectors import Selection

#: The explanations the scene gives: every one objects do not cause, in file order.
SCENE_CAUSED: tuple[int, ...] = tuple(i for i in range(NUM_EXPLANATIONS) if i not in OBJECT_CAUSED)


class ObjectTokenHead(nn.Module):
    """Object-caused explanations scored per object and pooled; the rest, and the actions, from the
    scene (module docstring). ``forward(selection)`` -> (B, 4) action and (B, 21) explanation logits.

    ``prior``: the starting logit of "no object says so" and of every object's score (their
    biases), so that at the start an explanation is off however many objects a frame has (12 objects
    at -4 pool to about -1.4) and learning raises the objects that cause it, as multiple-instance
    learning starts from the label's rarity."""

    reads_scene = True
    attention = None  # it scores its objects, it does not attend over them (the head contract)

    def __init__(
        self,
        hidden: int = 128,
        dropout: float = 0.2,
        pool: Literal["lse", "max"] = "lse",
        temperature: float = 1.0,
        scene_reduce: int = 16,
        scene_hidden: int = 128,
        action_hidden: int = 64,
        prior: float = -4.0,
    ) -> None:
        super().__init__()
        if pool not in ("lse", "max"):
            raise ValueError(f"pool: 'lse' or 'max', got {pool!r}")
        if temperature <= 0:
            raise ValueError(f"temperature must be positive, got {temperature}")
        self.hidden = hidden
        self.dropout = dropout
        self.pool = pool
        self.temperature = temperature
        self.scene_reduce = scene_reduce
        self.scene_hidden = scene_hidden
        self.action_hidden = action_hidden
        self.prior = prior
        self.token_mlp: nn.Module | None = None

    def build(self, in_channels: int, num_objects: int, scene_channels: int = 0, scene_size: int = 0) -> None:
        """``in_channels``: a slot's, the object's C_o then the scene's C_g; any number of objects."""
        sizes = {"channels": in_channels, "scene channels": scene_channels, "scene positions": scene_size}
        build_once(self, "head", sizes, lambda: self._build(in_channels, scene_channels, scene_size))

    def _build(self, in_channels: int, scene_channels: int, scene_size: int) -> None:
        if not scene_channels or not scene_size:
            raise ValueError("ObjectTokenHead reads the scene for the actions: it needs a global module")
        self.object_channels = in_channels - scene_channels
        if self.object_channels < 1:
            raise ValueError(f"ObjectTokenHead: slots of {in_channels} channels hold no object beside the scene's")
        h = self.hidden
        self.token_mlp = nn.Sequential(
            nn.Linear(self.object_channels, h), nn.ReLU(inplace=True), nn.Dropout(self.dropout),
            nn.Linear(h, h), nn.ReLU(inplace=True),
        )  # fmt: skip
        self.object_logits = nn.Linear(h, len(OBJECT_CAUSED))
        nn.init.constant_(self.object_logits.bias, self.prior)
        self.no_object = nn.Parameter(torch.full((len(OBJECT_CAUSED),), float(self.prior)))
        self.scene_layout = scene_layout(scene_channels, self.scene_reduce, scene_size, self.scene_hidden, self.dropout)
        self.scene_logits = nn.Linear(self.scene_hidden, len(SCENE_CAUSED))
        self.action_branch = nn.Sequential(
            nn.Linear(self.scene_hidden + NUM_EXPLANATIONS, self.action_hidden), nn.ReLU(inplace=True),
            nn.Linear(self.action_hidden, NUM_ACTIONS),
        )  # fmt: skip

    def per_object(self, selection: Selection) -> Tensor:
        """(B, k, 14): each kept object's logit for each object-caused explanation (-inf in empty slots)."""
        tokens = selection.pooled()[..., : self.object_channels]  # the object's part, not the scene's
        logits = self.object_logits(self.token_mlp(tokens))
        return logits.masked_fill(~selection.mask[..., None], float("-inf"))

    def pooled(self, per_object: Tensor) -> Tensor:
        """(B, k, 14) -> (B, 14): the objects' logits pooled with "no object says so"."""
        background = self.no_object.to(per_object.dtype).expand(per_object.shape[0], 1, -1)
        both = torch.cat([background, per_object], dim=1)
        if self.pool == "max":
            return both.amax(dim=1)
        t = self.temperature
        return t * torch.logsumexp(both / t, dim=1)

    def forward(self, selection: Selection) -> tuple[Tensor, Tensor]:
        if selection.scene is None:
            raise ValueError("ObjectTokenHead needs the scene (a global module)")
        objects = self.pooled(self.per_object(selection))
        scene = self.scene_layout(selection.scene)
        explanations = scene.new_zeros(scene.shape[0], NUM_EXPLANATIONS)
        explanations[:, list(OBJECT_CAUSED)] = objects.to(explanations.dtype)
        explanations[:, list(SCENE_CAUSED)] = self.scene_logits(scene)
        actions = self.action_branch(torch.cat([scene, explanations], dim=1))
        return actions, explanations
