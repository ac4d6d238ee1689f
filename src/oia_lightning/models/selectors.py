"""Selectors: choose the k action-inducing objects of each image.

Every selector takes the batch's objects and the scene's global features and returns a
:class:`Selection`:

* ``features`` (B, k, C, 7, 7): the kept object-scene tensors, each the object's ROI feature
  (C_o channels) concatenated with the global feature map (C_g channels; none when the network
  has no global branch), so C = C_o + C_g; zero where an image has fewer than k objects;
* :meth:`Selection.pooled` (B, k, C): each slot's mean over its 7x7 map, what every head reads;
* ``mask`` (B, k) bool: which of the k slots hold an object;
* ``indices`` (B, k) long: the kept objects' indices into the image's N_i detections (-1 = empty);
* ``scores`` (B, N_max): every object's selection score, ``object_mask`` (B, N_max) marking the
  real ones (N_max = the batch's largest N_i); ``None`` for selectors that do not score;
* ``scene`` (B, C_g, 7, 7): the global features the slots were built with (``None`` without).

Inputs: ``objects`` a :class:`~oia_lightning.data.objects.BatchObjects` (its ``features``
(R, C_o, 7, 7), the rows of every image's N_i objects, N_i may be 0; a list of B tensors
(N_i, C_o, 7, 7) is taken too), ``global_features`` (B, C_g, 7, 7) or ``None``.

The batch's objects are processed as rows: one call of the score network over the real objects of
the whole batch (no padding rows), top-k over the masked (B, N_max) scores, index gathers of the
kept rows; no Python loop over images. The score network's first convolution over
``cat(object, scene)`` is computed as a convolution of the object part plus one of the scene part
(once per image, added to each of its rows), so the (N, C_o + C_g, 7, 7) tensor of every object is
never built; only the k kept slots are.

The selectors that weigh nothing into their slots (:class:`AllObjectsSelector`,
:class:`AllObjectsPooled`) pool before they gather: each object's 7x7 map is averaged once
(R, C_o), the scene's once per image (B, C_g), and the (B, k, C) slot means are gathered from
those; the (B, k, C, 7, 7) ``features`` are built only if something reads them (the heads do not).
At k = 100, batch 128 (C_o = 256, C_g = 64) that tensor alone is 0.8 GB: docs/speed.md gives the
peak memory of both paths (``benchmarks/pooled_memory.py``). The scoring selectors weigh each slot
by its softmax weight and keep building their k slots, so the paper's model computes as it did.
"""

from __future__ import annotations

import math
import zlib
from collections.abc import Callable

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from oia_lightning.data.objects import BatchObjects
from oia_lightning.models.lazy import build_once


class Selection:
    """A selector's output (see the module's docstring). Built either from the slots' maps
    (``features``), or, by a selector that pools first, from their means (``vectors`` (B, k, C))
    with ``build``, which makes the maps only when ``features`` is read. Once made or given, the
    maps are what :meth:`pooled` averages (so an edit of ``features`` is seen)."""

    def __init__(
        self,
        features: Tensor | None,
        mask: Tensor,
        indices: Tensor,
        scores: Tensor | None = None,
        object_mask: Tensor | None = None,
        scene: Tensor | None = None,
        *,
        vectors: Tensor | None = None,
        build: Callable[[], Tensor] | None = None,
    ) -> None:
        if features is None and (vectors is None or build is None):
            raise ValueError("a Selection needs its slots' features, or their means and a way to build them")
        self._features, self._vectors, self._build = features, vectors, build
        self.mask, self.indices, self.scores, self.object_mask, self.scene = mask, indices, scores, object_mask, scene

    @property
    def features(self) -> Tensor:
        """(B, k, C, 7, 7) the kept object-scene tensors (made here, once, if the selector pooled first)."""
        if self._features is None:
            self._features = self._build()
        return self._features

    @features.setter
    def features(self, value: Tensor) -> None:
        self._features = value

    @property
    def has_maps(self) -> bool:
        """Whether the (B, k, C, 7, 7) maps exist (given, or made by reading ``features``)."""
        return self._features is not None

    @property
    def dtype(self) -> torch.dtype:
        return (self._features if self._features is not None else self._vectors).dtype

    def pooled(self) -> Tensor:
        """(B, k, C): each slot's mean over its 7x7 map."""
        return self._features.mean(dim=(-2, -1)) if self._features is not None else self._vectors

    def add(self, values: Tensor) -> None:
        """Add (B, k, C) ``values`` to the slots, each over its whole 7x7 map."""
        if self._features is not None:
            self._features = self._features + values[..., None, None]
            return
        build = self._build
        self._vectors = self._vectors + values
        self._build = lambda: build() + values[..., None, None]

    def emptied(self, slot: int) -> Selection:
        """A copy with slot ``slot`` of every image emptied (zero features, masked), as a slot past
        an image's last object is."""
        drop = torch.zeros_like(self.mask)
        drop[:, slot] = True
        return self.without(drop)

    def without(self, drop: Tensor, rows: Tensor | None = None) -> Selection:
        """A copy of the images ``rows`` ((R,) indices into the batch, repeats allowed; None: every
        image) with the slots where ``drop`` (R, k) is True emptied (zero features, masked)."""
        pick = (lambda t: t) if rows is None else (lambda t: None if t is None else t[rows])
        keep = pick(self.mask) & ~drop
        factor = keep.to(self.dtype)
        extra = (pick(self.indices), pick(self.scores), pick(self.object_mask), pick(self.scene))
        if self._features is not None:
            return Selection(pick(self._features) * factor[..., None, None, None], keep, *extra)
        build = self._build
        return Selection(
            None,
            keep,
            *extra,
            vectors=pick(self._vectors) * factor[..., None],
            build=lambda: pick(build()) * factor[..., None, None, None],
        )

    def image_scores(self, i: int) -> Tensor | None:
        """(N_i,) selection scores of image ``i``'s objects (``None`` without scores)."""
        if self.scores is None:
            return None
        return self.scores[i][self.object_mask[i]]


def as_objects(objects: BatchObjects | list[Tensor]) -> BatchObjects:
    """A selector's input as a BatchObjects (a list of B (N_i, C_o, 7, 7) tensors becomes its features)."""
    return objects if isinstance(objects, BatchObjects) else BatchObjects.of(objects)


def _slots(objects: BatchObjects, global_features: Tensor | None, indices: Tensor, weights: Tensor | None) -> Tensor:
    """The kept object-scene tensors (B, k, C_o + C_g, 7, 7), zero in empty slots: each slot
    times its selection weight (1 without), the whole object-scene tensor, in one product."""
    slots = objects.gather(indices, zero_empty=False)
    if global_features is not None:
        scene = global_features.unsqueeze(1).expand(-1, indices.shape[1], -1, -1, -1)
        slots = torch.cat([slots, scene], dim=2)
    factor = (indices >= 0).to(slots.dtype)
    if weights is not None:
        factor = factor * weights
    return slots * factor[..., None, None, None]


def _pooled_first(
    means: BatchObjects, global_features: Tensor | None, indices: Tensor, maps: Callable[[], Tensor]
) -> Selection:
    """The unweighted selection of ``indices`` (B, k) from the objects' 7x7 means (``means.features``
    (R, C_o)), the scene's mean taken once per image: (B, k, C_o + C_g) slot means, zero in empty
    slots, as ``_slots`` would give them averaged. ``maps`` makes the (B, k, C, 7, 7) slots if read."""
    vectors = means.gather(indices, zero_empty=False)
    if global_features is not None:
        scene = global_features.mean(dim=(-2, -1)).unsqueeze(1).expand(-1, indices.shape[1], -1)
        vectors = torch.cat([vectors, scene], dim=2)
    vectors = vectors * (indices >= 0).to(vectors.dtype)[..., None]
    return Selection(None, indices >= 0, indices, scene=global_features, vectors=vectors, build=maps)


def _top_k(scores: Tensor, mask: Tensor, k: int) -> Tensor:
    """(B, k) indices of the k best real objects per image, best first, -1 past the last one."""
    ranked = scores.masked_fill(~mask, float("-inf")).topk(min(k, scores.shape[1]), dim=1).indices
    idx = torch.where(torch.gather(mask, 1, ranked), ranked, -1)
    return F.pad(idx, (0, k - idx.shape[1]), value=-1) if idx.shape[1] < k else idx


class _ScoringSelector(nn.Module):
    """Shared by the top-k and local selectors: a small conv net scores each object, keep the k best.

    The score network is the paper's: conv3x3 C->256, ReLU, conv3x3 256->16, ReLU, conv3x3 16->1,
    average pool, on the input divided by sqrt(C). With ``hard=False`` (default) the softmax of the
    kept objects' scores, times the number kept, weights their features (mean weight 1), so the
    selector learns from the loss as the paper intends. ``hard=True`` reproduces the authors'
    release: a final ReLU, and the scores never touch the features (the selector gets no gradient).
    """

    uses_global_for_score = True
    takes_file_names = False  # the selector contract: forward takes no file names

    def __init__(
        self, k: int = 10, in_channels: int | None = None, hidden: tuple[int, int] = (256, 16), hard: bool = False
    ) -> None:
        super().__init__()
        if k < 1:
            raise ValueError(f"k must be at least 1, got {k}")
        self.k = k
        self.hidden = tuple(hidden)
        self.hard = hard
        self.in_channels = in_channels
        self.score_net: nn.Module | None = None
        if in_channels is not None:
            build_once(self, "selector", {"channels": in_channels}, lambda: self._build_score_net(in_channels))

    def build(self, object_channels: int, global_channels: int) -> int:
        """Create the score network for these inputs; returns the channels of the selected tensors."""
        score_in = object_channels + (global_channels if self.uses_global_for_score else 0)
        build_once(self, "selector", {"channels": score_in}, lambda: self._build_score_net(score_in))
        return object_channels + global_channels

    def _build_score_net(self, in_channels: int) -> None:
        self.in_channels = in_channels
        h1, h2 = self.hidden
        layers: list[nn.Module] = [
            nn.Conv2d(in_channels, h1, 3, padding=1),
            nn.ReLU(inplace=True),
            nn.Conv2d(h1, h2, 3, padding=1),
            nn.ReLU(inplace=True),
            nn.Conv2d(h2, 1, 3, padding=1),
        ]
        if self.hard:
            layers.append(nn.ReLU(inplace=True))
        layers += [nn.AdaptiveAvgPool2d(1), nn.Flatten(1)]
        self.score_net = nn.Sequential(*layers)
        if self.hard:
            # No loss reaches it: frozen, so DDP (which refuses parameters without gradients)
            # trains the rest, and the optimiser holds no parameters it never updates.
            self.score_net.requires_grad_(False)

    def score(self, objects: BatchObjects, global_features: Tensor | None) -> Tensor:
        """The batch's objects (+ (B, C_g, 7, 7) scene) -> (R,) scores, one per object row."""
        c_o = objects.features.shape[1]
        first, rest = self.score_net[0], self.score_net[1:]
        scale = 1 / math.sqrt(self.in_channels)  # of the input, folded into the (small) weights
        x = F.conv2d(objects.features, first.weight[:, :c_o] * scale, first.bias, padding=1)
        if self.uses_global_for_score and global_features is not None:
            # conv(cat(object, scene)) = conv_o(object) + conv_g(scene): the scene part once per image
            x = x + F.conv2d(global_features, first.weight[:, c_o:] * scale, None, padding=1)[objects.image]
        return rest(x).flatten()

    def choose(self, scores: Tensor, mask: Tensor, file_names: list[str] | None) -> Tensor:
        """(B, k) indices of the objects kept: the k best scores (subclasses choose otherwise)."""
        return _top_k(scores.detach(), mask, self.k)

    def forward(
        self, objects: BatchObjects | list[Tensor], global_features: Tensor | None, file_names: list[str] | None = None
    ) -> Selection:
        rows = as_objects(objects)
        row_scores = self.score(rows, global_features).flatten()  # (R,)
        scores = rows.padded(row_scores)
        indices = self.choose(scores, rows.mask, file_names)
        weights = None
        if not self.hard:
            # Softmax over the kept objects' scores, times how many were kept (mean weight 1). Empty
            # slots get a large finite negative score, not -inf: an image without objects then has
            # a finite softmax (times 0 kept), and no NaN reaches the gradients.
            kept = rows.gather(indices, row_scores).masked_fill(indices < 0, -1e4)
            weights = torch.softmax(kept, dim=1) * (indices >= 0).sum(1, keepdim=True)
        return Selection(
            features=_slots(rows, global_features, indices, weights),
            mask=indices >= 0,
            indices=indices,
            scores=scores,
            object_mask=rows.mask,
            scene=global_features,
        )


class TopKSelector(_ScoringSelector):
    """The paper's selector: scores each object-scene tensor (object + global) and keeps the top k."""


class LocalSelector(_ScoringSelector):
    """Wang et al.'s local selector: scores object features alone, no scene context in the score.

    The kept slots still carry the scene (as in the authors' local-selector predictor, whose head
    sees the global features): only the score is local.
    """

    uses_global_for_score = False


class RandomSelector(_ScoringSelector):
    """The paper's "random selection" (and, without a global module, its "only local branch"): the
    top-k selector with k objects drawn uniformly at random instead of the k best scored. Its
    score network and soft gate stay (the kept objects are weighted by the softmax of their
    scores, as :class:`TopKSelector` weights its own), so only the choice changes. Training draws
    anew at every step; evaluation draws each frame's objects by a seed from its file name (the
    same objects every time the frame is scored), or at random when no file names are given."""

    takes_file_names = True  # the OIA module passes each batch's file names

    def choose(self, scores: Tensor, mask: Tensor, file_names: list[str] | None) -> Tensor:
        if self.training or file_names is None:
            keys = torch.rand(mask.shape, device=mask.device)
        else:
            keys = torch.stack(
                [
                    torch.rand(mask.shape[1], generator=torch.Generator().manual_seed(zlib.crc32(name.encode())))
                    for name in file_names
                ]
            ).to(mask.device)
        return _top_k(keys, mask, self.k)


class AllObjectsSelector(nn.Module):
    """Keeps the first k objects in the backbone's order (the detector's, highest score first):
    no choice, every object up to k. For heads that attend over all objects themselves."""

    takes_file_names = False

    def __init__(self, k: int = 100) -> None:
        super().__init__()
        if k < 1:
            raise ValueError(f"k must be at least 1, got {k}")
        self.k = k

    def build(self, object_channels: int, global_channels: int) -> int:
        return object_channels + global_channels

    def forward(self, objects: BatchObjects | list[Tensor], global_features: Tensor | None) -> Selection:
        rows = as_objects(objects)
        order = torch.arange(rows.mask.shape[1], device=rows.mask.device).expand_as(rows.mask)
        indices = _top_k(-order.float(), rows.mask, self.k)
        means = BatchObjects(rows.features.mean(dim=(-2, -1)), counts=rows.counts)  # (R, C_o)
        return _pooled_first(means, global_features, indices, lambda: _slots(rows, global_features, indices, None))


class AllObjectsPooled(nn.Module):
    """Averages all of an image's objects into one slot (k = 1)."""

    k = 1
    takes_file_names = False

    def build(self, object_channels: int, global_channels: int) -> int:
        return object_channels + global_channels

    def forward(self, objects: BatchObjects | list[Tensor], global_features: Tensor | None) -> Selection:
        rows = as_objects(objects)
        b = rows.num_images
        indices = torch.where(rows.mask[:, 0], 0, -1)[:, None]  # an image's first slot is real when it has objects
        means = BatchObjects(rows.image_means(rows.features.mean(dim=(-2, -1))), counts=(1,) * b)  # (B, C_o)

        def maps() -> Tensor:
            return _slots(
                BatchObjects(rows.image_means(rows.features), counts=(1,) * b), global_features, indices, None
            )

        return _pooled_first(means, global_features, indices, maps)
