"""Heads: from selected objects (or the scene alone) to action and explanation logits.

Every head returns ``(action_logits (B, 4), explanation_logits (B, 21))``: a logit per label of
:mod:`oia_lightning.labels` (``NUM_ACTIONS``, ``NUM_EXPLANATIONS``).
Channel counts left ``None`` follow the inputs (the OIA module calls ``build``; built once,
:func:`~oia_lightning.models.lazy.build_once`). A head on slots reads each slot's 7x7 mean
(:meth:`Selection.pooled`), never the (B, k, C, 7, 7) maps themselves.

* :class:`OIAHead`: the paper's head on the k selected object-scene tensors;
* :class:`GlobalHead`: scene features only (the paper's only-global branch and its baseline);
* :class:`LayoutOIAHead` (beyond the paper): the paper's head plus the scene's 7x7 layout;
* :class:`LabelQueryHead` (beyond the paper): one learned query per label attends over the
  object tokens and the 49 scene tokens.
"""

from __future__ import annotations

from typing import Literal

import torch
from torch import Tensor, nn

from oia_lightning.labels import NUM_ACTIONS, NUM_EXPLANATIONS
from oia_lightning.models.lazy import build_once
from oia_lightning.models.selectors import Selection


def scene_layout(channels: int, reduce: int, positions: int, hidden: int, dropout: float) -> nn.Sequential:
    """The scene's map (B, ``channels``, h, w) read position by position: a 1x1 convolution to
    ``reduce`` channels, flattened (``reduce`` * ``positions``), linear to ``hidden`` with ReLU and
    dropout -> (B, ``hidden``)."""
    return nn.Sequential(
        nn.Conv2d(channels, reduce, 1),
        nn.ReLU(inplace=True),
        nn.Flatten(1),
        nn.Linear(reduce * positions, hidden),
        nn.ReLU(inplace=True),
        nn.Dropout(dropout),
    )


class OIAHead(nn.Module):
    """The paper's head on the k selected object-scene tensors.

    Each (C, 7, 7) tensor is average-pooled to C, mapped by a shared linear C->``hidden`` with
    ReLU and dropout; the k vectors are flattened (k * hidden). Action branch: linear ->
    ``action_hidden`` -> 4 actions; explanation branch: linear -> 21 explanations.
    Empty slots (an image with fewer than k objects) contribute zeros.

    ``forward(selection)``: ``selection.pooled()`` (B, k, C), the means of the (B, k, C, 7, 7)
    slots, and ``selection.mask`` (B, k).
    """

    reads_scene = False  # whether the layers depend on the scene's channels and positions too
    attention = None  # it does not attend over its objects (the head contract)

    def __init__(
        self,
        in_channels: int | None = None,
        num_objects: int | None = None,
        hidden: int = 256,
        action_hidden: int = 64,
        dropout: float = 0.2,
    ) -> None:
        super().__init__()
        self.hidden = hidden
        self.action_hidden = action_hidden
        self.dropout = dropout
        self.in_channels = in_channels
        self.num_objects = num_objects
        self.object_mlp: nn.Module | None = None
        if in_channels is not None and num_objects is not None:
            self.build(in_channels, num_objects)

    def build(self, in_channels: int, num_objects: int, scene_channels: int = 0, scene_size: int = 0) -> None:
        """``in_channels`` C and ``num_objects`` k of the slots; the scene's channels C_g and
        positions h*w (0 without a global module) are for heads that read the scene itself."""
        sizes = {"channels": in_channels, "objects": num_objects}
        if self.reads_scene:
            sizes |= {"scene channels": scene_channels, "scene positions": scene_size}
        build_once(self, "head", sizes, lambda: self._build(in_channels, num_objects, scene_channels, scene_size))

    def _build(self, in_channels: int, num_objects: int, scene_channels: int, scene_size: int) -> None:
        self.in_channels, self.num_objects = in_channels, num_objects
        self.object_mlp = nn.Sequential(
            nn.Linear(in_channels, self.hidden), nn.ReLU(inplace=True), nn.Dropout(self.dropout)
        )
        flat = num_objects * self.hidden + self._build_extra(scene_channels, scene_size)
        # As released: no non-linearity between the two action layers.
        self.action_branch = nn.Sequential(
            nn.Linear(flat, self.action_hidden), nn.Linear(self.action_hidden, NUM_ACTIONS)
        )
        self.explanation_branch = nn.Linear(flat, NUM_EXPLANATIONS)

    def _build_extra(self, scene_channels: int, scene_size: int) -> int:
        """Layers of a subclass that adds to the flattened slots; returns how many features it adds."""
        return 0

    def slot_vectors(self, selection: Selection) -> Tensor:
        """(B, k * hidden): each slot average-pooled, through the shared MLP, flattened."""
        x = selection.pooled()  # (B, k, C)
        x = self.object_mlp(x) * selection.mask.unsqueeze(-1)  # (B, k, hidden)
        return x.flatten(1)

    def forward(self, selection: Selection) -> tuple[Tensor, Tensor]:
        x = self.slot_vectors(selection)
        return self.action_branch(x), self.explanation_branch(x)


class LayoutOIAHead(OIAHead):
    """Beyond the paper: :class:`OIAHead` that also sees *where* things are in the scene.

    The paper's head averages every 7x7 object-scene tensor to one vector, so the scene's layout
    (is the left lane line solid? is the thing ahead in the ego lane?) is lost. Here the global
    module's output (B, C_g, 7, 7) is also read position by position: a 1x1 convolution to
    ``scene_reduce`` channels, flattened (``scene_reduce`` * 49), linear to ``scene_hidden`` with
    ReLU and dropout, and concatenated to the flattened slots before both branches. Needs a
    global module.

    ``scene_logits=True`` adds a direct read-out: a linear map of the scene's channel means (B, C_g)
    to all 25 logits, summed with the branches'. With a scene branch
    (:class:`~oia_lightning.models.scene_branch.ResNetSceneBranch`) it makes the end-to-end image
    baseline (:class:`GlobalHead` on an average-pooled network) a part of the model, so the objects
    and the layout add to it instead of competing with it (``configs/beyond/layout_resnet.yaml``).
    ``scene_logits_only`` > 0: in training, each image with that probability is predicted by the
    read-out alone (the rest of the head's logits dropped, as drop-path drops a branch), so that the
    read-out learns to predict by itself and is not left to the faster-fitting frozen features.
    ``scene_logits_residual`` (with ``scene_logits_only``): on the training images the whole head
    predicts, the read-out's logits enter without their gradient, so the read-out learns only from
    the images it predicts alone (the end-to-end baseline's objective, undisturbed) and the objects
    and layout learn what they add to it.
    ``scene_logits_alone``: outside training, every image predicted by the read-out alone: an
    ablation of a trained model (``oia test --model.head.init_args.scene_logits_alone true
    --ckpt_path ...``) that measures what its objects and layout add to the read-out.
    """

    reads_scene = True

    def __init__(
        self,
        hidden: int = 256,
        action_hidden: int = 64,
        dropout: float = 0.2,
        scene_reduce: int = 16,
        scene_hidden: int = 256,
        scene_logits: bool = False,
        scene_logits_only: float = 0.0,
        scene_logits_alone: bool = False,
        scene_logits_residual: bool = False,
    ) -> None:
        super().__init__(hidden=hidden, action_hidden=action_hidden, dropout=dropout)
        if not 0.0 <= scene_logits_only < 1.0 or (scene_logits_only and not scene_logits):
            raise ValueError(
                f"scene_logits_only: a probability in [0, 1) with scene_logits: true; got {scene_logits_only}"
            )
        if scene_logits_alone and not scene_logits:
            raise ValueError("scene_logits_alone: the read-out alone needs scene_logits: true")
        if scene_logits_residual and not scene_logits_only:
            raise ValueError(
                "scene_logits_residual: the read-out learns only where it predicts alone: set scene_logits_only > 0"
            )
        self.scene_reduce = scene_reduce
        self.scene_hidden = scene_hidden
        self.scene_logits = scene_logits
        self.scene_logits_only = scene_logits_only
        self.scene_logits_alone = scene_logits_alone
        self.scene_logits_residual = scene_logits_residual

    def _build_extra(self, scene_channels: int, scene_size: int) -> int:
        if not scene_channels or not scene_size:
            raise ValueError("LayoutOIAHead reads the scene's layout: it needs a global module")
        self.scene_layout = scene_layout(scene_channels, self.scene_reduce, scene_size, self.scene_hidden, self.dropout)
        if self.scene_logits:
            self.scene_readout = nn.Linear(scene_channels, NUM_ACTIONS + NUM_EXPLANATIONS)
        return self.scene_hidden

    def forward(self, selection: Selection) -> tuple[Tensor, Tensor]:
        if selection.scene is None:
            raise ValueError("LayoutOIAHead needs the scene (a global module)")
        if self.scene_logits:
            direct = self.scene_readout(selection.scene.mean(dim=(2, 3)))
            if self.scene_logits_alone and not self.training:  # the rest of the head is not run
                return direct[:, :NUM_ACTIONS], direct[:, NUM_ACTIONS:]
        x = torch.cat([self.slot_vectors(selection), self.scene_layout(selection.scene)], dim=1)
        actions, explanations = self.action_branch(x), self.explanation_branch(x)
        if self.scene_logits:
            if self.training and self.scene_logits_only > 0:  # these images: the read-out alone
                keep = (torch.rand(len(direct), 1, device=direct.device) >= self.scene_logits_only).to(direct.dtype)
                actions, explanations = actions * keep, explanations * keep
                if self.scene_logits_residual:  # the whole head's images: the read-out without its gradient
                    direct = torch.where(keep.bool(), direct.detach(), direct)
            actions, explanations = actions + direct[:, :NUM_ACTIONS], explanations + direct[:, NUM_ACTIONS:]
        return actions, explanations


class LabelQueryHead(nn.Module):
    """Beyond the paper: one learned query per label attends over the objects and the scene.

    The idea behind the best published BDD-OIA results (label-specific queries over object and
    scene tokens), here on the paper's inputs, so it trains from the same feature cache:

    * object tokens: each kept slot (B, k, C, 7, 7) average-pooled, linear C -> ``d_model``
      (with :class:`~oia_lightning.models.geometry.ObjectGeometry` before the head, the slot's
      box, class and score are already in it); empty slots are masked out;
    * scene tokens: the global module's output (B, C_g, h, w) position by position, linear
      C_g -> ``d_model``, plus a learned embedding of each of the h*w positions;
    * ``NUM_ACTIONS + NUM_EXPLANATIONS`` (25) learned queries pass a
      :class:`torch.nn.TransformerDecoder` (``layers`` layers, ``heads`` heads; self-attention
      among the labels, cross-attention to the tokens); query i gives label i's logit.

    ``forward(selection)`` -> (B, 4) action and (B, 21) explanation logits. Needs a global module.
    """

    def __init__(
        self, d_model: int = 256, heads: int = 8, layers: int = 2, feedforward: int = 512, dropout: float = 0.1
    ) -> None:
        super().__init__()
        self.d_model = d_model
        self.heads = heads
        self.layers = layers
        self.feedforward = feedforward
        self.dropout = dropout
        self.object_proj: nn.Module | None = None

    def build(self, in_channels: int, num_objects: int, scene_channels: int = 0, scene_size: int = 0) -> None:
        """Any number of objects: the layers follow the channels and the scene's positions alone."""
        sizes = {"channels": in_channels, "scene channels": scene_channels, "scene positions": scene_size}
        build_once(self, "head", sizes, lambda: self._build(in_channels, scene_channels, scene_size))

    def _build(self, in_channels: int, scene_channels: int, scene_size: int) -> None:
        if not scene_channels or not scene_size:
            raise ValueError("LabelQueryHead attends over the scene's positions: it needs a global module")
        d, n_labels = self.d_model, NUM_ACTIONS + NUM_EXPLANATIONS
        self.object_proj = nn.Linear(in_channels, d)
        self.scene_proj = nn.Linear(scene_channels, d)
        self.scene_position = nn.Parameter(torch.randn(scene_size, d) * 0.02)
        self.token_type = nn.Parameter(torch.randn(2, d) * 0.02)  # object, scene
        self.queries = nn.Parameter(torch.randn(n_labels, d) * 0.02)
        layer = nn.TransformerDecoderLayer(
            d, self.heads, self.feedforward, self.dropout, batch_first=True, norm_first=True
        )
        self.decoder = nn.TransformerDecoder(layer, self.layers, norm=nn.LayerNorm(d))
        # One logit per query: a per-label linear read-out (weights (25, d), bias (25,)).
        self.readout_weight = nn.Parameter(torch.randn(n_labels, d) * d**-0.5)
        self.readout_bias = nn.Parameter(torch.zeros(n_labels))

    def _tokens(self, selection: Selection) -> tuple[Tensor, Tensor]:
        """The memory (B, k + hw, d): object tokens, then scene tokens; and its padding mask (True = ignore)."""
        if selection.scene is None:
            raise ValueError("LabelQueryHead needs the scene (a global module)")
        objects = self.object_proj(selection.pooled()) + self.token_type[0]  # (B, k, d)
        scene = (
            self.scene_proj(selection.scene.flatten(2).transpose(1, 2)) + self.scene_position + self.token_type[1]
        )  # (B, hw, d)
        memory = torch.cat([objects, scene], dim=1)
        padding = torch.cat([~selection.mask, selection.mask.new_zeros(memory.shape[0], scene.shape[1])], dim=1)
        return memory, padding

    def _readout(self, out: Tensor) -> tuple[Tensor, Tensor]:
        logits = (out * self.readout_weight).sum(-1) + self.readout_bias
        return logits[:, :NUM_ACTIONS], logits[:, NUM_ACTIONS:]

    def forward(self, selection: Selection) -> tuple[Tensor, Tensor]:
        memory, padding = self._tokens(selection)
        out = self.decoder(
            self.queries.expand(memory.shape[0], -1, -1), memory, memory_key_padding_mask=padding
        )  # (B, 25, d)
        return self._readout(out)

    def attention(self, selection: Selection) -> tuple[Tensor, tuple[Tensor, Tensor]]:
        """What each label's query reads: (B, 25, k + hw) cross-attention weights on the object
        tokens, then the scene's, averaged over heads and layers, and the logits of that same pass
        (the decoder's layers run one by one through their public parts, pre-norm as built; in
        eval mode the logits are :meth:`forward`'s, tested)."""
        memory, padding = self._tokens(selection)
        x = self.queries.expand(memory.shape[0], -1, -1)
        weights = []
        for layer in self.decoder.layers:
            q = layer.norm1(x)
            x = x + layer.dropout1(layer.self_attn(q, q, q, need_weights=False)[0])
            attended, w = layer.multihead_attn(
                layer.norm2(x), memory, memory, key_padding_mask=padding, need_weights=True, average_attn_weights=True
            )
            x = x + layer.dropout2(attended)
            x = x + layer.dropout3(layer.linear2(layer.dropout(layer.activation(layer.linear1(layer.norm3(x))))))
            weights.append(w)
        return torch.stack(weights).mean(0), self._readout(self.decoder.norm(x))


class GlobalHead(nn.Module):
    """Scene features only: the paper's "only global branch" and its ResNet-101 baseline.

    ``forward(features)``: (B, C, h, w) -> logits. ``pool="avg"`` averages to (B, C);
    ``pool="flatten"`` keeps the layout (B, C*h*w), which lets the head tell left from right.
    ``hidden=None`` gives the baseline's two plain linear heads. ``action_hidden`` puts one more
    linear layer (no non-linearity, as released) before the action logits: the authors'
    only-global predictor is ``hidden=128, action_hidden=64``.
    """

    attention = None  # it reads no objects (the head contract)

    def __init__(
        self,
        in_channels: int | None = None,
        hidden: int | None = 256,
        dropout: float = 0.2,
        pool: Literal["avg", "flatten"] = "avg",
        action_hidden: int | None = None,
    ) -> None:
        super().__init__()
        self.hidden = hidden
        self.dropout = dropout
        self.pool = pool
        self.action_hidden = action_hidden
        self.in_channels = in_channels
        self.trunk: nn.Module | None = None
        if in_channels is not None:
            self.build(in_channels)

    def build(self, in_channels: int, spatial: int = 1) -> None:
        """``spatial`` = h*w of the input when ``pool="flatten"``."""
        sizes = {"channels": in_channels} | ({"positions": spatial} if self.pool == "flatten" else {})
        build_once(self, "head", sizes, lambda: self._build(in_channels, spatial))

    def _build(self, in_channels: int, spatial: int) -> None:
        self.in_channels = in_channels
        width = in_channels * (spatial if self.pool == "flatten" else 1)
        if self.hidden is None:
            self.trunk, out = nn.Identity(), width
        else:
            self.trunk = nn.Sequential(nn.Linear(width, self.hidden), nn.ReLU(inplace=True), nn.Dropout(self.dropout))
            out = self.hidden
        if self.action_hidden is None:
            self.action_branch = nn.Linear(out, NUM_ACTIONS)
        else:
            self.action_branch = nn.Sequential(
                nn.Linear(out, self.action_hidden), nn.Linear(self.action_hidden, NUM_ACTIONS)
            )
        self.explanation_branch = nn.Linear(out, NUM_EXPLANATIONS)

    def forward(self, features: Tensor) -> tuple[Tensor, Tensor]:
        x = features.flatten(1) if self.pool == "flatten" else features.mean(dim=(-2, -1))
        x = self.trunk(x)
        return self.action_branch(x), self.explanation_branch(x)
