"""Whether an explanation points at the object that caused it: the grounding score.

For every explanation that is on, predicted, and has a cause box in the data root's cause file
(:mod:`oia_lightning.data.causes`, written by ``oia data synth``), the kept objects are ranked by
their evidence (:func:`~oia_lightning.models.evidence.object_evidence`: how much the explanation's
logit falls when the object is removed), and:

* ``hit1`` / ``hit3``: the top (any of the top three) evidence box overlaps a cause box with
  IoU >= 0.5, the pointing game of Zhang et al. (ECCV 2016) on boxes;
* ``hit1_random``: the same for a kept object drawn at random (its expectation: the share of kept
  objects that overlap a cause); ``hit1_score``: for the kept object of highest detection score;
* ``deletion_top``: the explanation's probability drop when its top evidence object is removed, and
  ``deletion_random`` the mean drop for a random kept object, the deletion metric of Petsiuk et
  al. (RISE, BMVC 2018) at the level of objects;
* with ``oia test --grounding_cells true``, for a model with a global module, over the explanations
  that are on, predicted, and have any
  cause in the frame (a box, or a lane marking's curve: "solid line on the left"), ``cell_hit1``:
  the 7x7 scene cell whose occlusion lowers the logit most
  (:func:`~oia_lightning.models.evidence.cell_evidence`) holds part of a cause (a cause box
  overlaps it, or a cause curve passes through it), beside
  ``cell_hit1_random``, the share of the 49 cells that do.

:class:`GroundingScore` logs them at ``oia test`` as ``test/grounding_<name>`` (means over the
scored explanations, ``test/grounding_count`` and ``test/grounding_cell_count`` of them, and
``test/grounding_hit1_<key>`` / ``cell_hit1_<key>`` per explanation); nothing is logged for a model
with neither object slots nor a global module, or on a data root without causes.

The scores above count only the explanations a model predicts, so each model is scored on a set of
its own. Beside them, on **one set for every model** (the recall form): every explanation that is on
and has a cause box in the frame, predicted or not (``test/grounding_all_count``, the same for every
model with object slots on a split; a frame without kept objects counts as a miss):

* ``all_hit1``: the top evidence box overlaps a cause box (IoU >= 0.5), ``all_hit1_random`` the
  same for a random kept object;
* ``all_point1``: the top evidence box's centre lies within ``POINT_TOLERANCE`` (15) pixels of a
  cause box, the pointing game as TorchRay implements it (a hit within 15 px of the object), and
  ``all_point1_random``;
* ``all_hit1_label_mean`` / ``all_point1_label_mean``: the mean over the explanations of each one's
  own mean, so that the lights (most instances) do not decide alone;
* ``deletion_auc_evidence`` / ``_score`` / ``_random``: deletion as a curve (RISE's, on objects): the
  kept objects removed one after another (up to ``DELETION_STEPS``) in the order of the model's
  evidence for the explanation, of the detector's scores, and at random; after each removal the
  probability that decides the explanation (``sigmoid`` of ``explanation_decision_logits``, the
  head run again on what is left); the area under that curve is its mean over the removals 0 ..
  ``DELETION_STEPS`` (lower: the order finds what the explanation rests on sooner). The evidence
  order must beat the detector's, not only random, for the evidence to say more than "the surest
  objects". A frame without kept objects has no curve (``test/grounding_deletion_count`` counts the
  curves).
"""

from __future__ import annotations

import zlib
from collections.abc import Mapping

import torch
from lightning.pytorch import LightningModule, Trainer
from lightning.pytorch.utilities import rank_zero_info
from torch import Tensor
from torchvision.ops import box_iou

from oia_lightning.data.causes import Cause, causes_path, read_causes
from oia_lightning.data.datamodule import test_split_of
from oia_lightning.evaluation.evaluator import TestEvaluator
from oia_lightning.labels import EXPLANATION_KEYS
from oia_lightning.models.prediction import PredictionRow

PREFIX = "test/grounding_"
IOU = 0.5
NAMES = ("hit1", "hit3", "hit1_random", "hit1_score", "deletion_top", "deletion_random")
CELL_NAMES = ("cell_hit1", "cell_hit1_random")
RECALL_NAMES = ("all_hit1", "all_hit1_random", "all_point1", "all_point1_random")
DELETION_ORDERS = ("evidence", "score", "random")
DELETION_NAMES = tuple(f"deletion_auc_{order}" for order in DELETION_ORDERS)
ALL = NAMES + CELL_NAMES + RECALL_NAMES + DELETION_NAMES
#: Removals a deletion curve runs to (its area: the mean of the probability after 0 .. this many).
DELETION_STEPS = 5
#: The pointing game's tolerance in frame pixels (TorchRay's: a hit within 15 px of the object).
POINT_TOLERANCE = 15.0


def near_boxes(boxes: Tensor, cause_boxes: Tensor, tolerance: float = POINT_TOLERANCE) -> Tensor:
    """(m,) bool: each of ``boxes`` (m, 4) has its centre within ``tolerance`` pixels of one of
    ``cause_boxes`` (c, 4) (0 inside it)."""
    cx, cy = (boxes[:, 0] + boxes[:, 2]) / 2, (boxes[:, 1] + boxes[:, 3]) / 2
    dx = (cause_boxes[None, :, 0] - cx[:, None]).clamp(min=0) + (cx[:, None] - cause_boxes[None, :, 2]).clamp(min=0)
    dy = (cause_boxes[None, :, 1] - cy[:, None]).clamp(min=0) + (cy[:, None] - cause_boxes[None, :, 3]).clamp(min=0)
    return ((dx**2 + dy**2).sqrt() <= tolerance).any(dim=1)


def recall_scores(
    boxes: Tensor | None, weights: Tensor | None, cause_boxes: Tensor, iou: float = IOU
) -> dict[str, float]:
    """One true explanation of one frame, predicted or not: :data:`RECALL_NAMES` for the kept
    objects' ``boxes`` (m, 4) and their evidence ``weights`` (m,); all 0 without kept objects."""
    if boxes is None or len(boxes) == 0:
        return dict.fromkeys(RECALL_NAMES, 0.0)
    hits = (box_iou(boxes.float(), cause_boxes.float()) >= iou).any(dim=1).float()
    near = near_boxes(boxes.float(), cause_boxes.float()).float()
    top = int(torch.argsort(weights, descending=True, stable=True)[0])
    return {
        "all_hit1": float(hits[top]),
        "all_hit1_random": float(hits.mean()),
        "all_point1": float(near[top]),
        "all_point1_random": float(near.mean()),
    }


def cause_cells(cause: Cause, grid: tuple[int, int], size: tuple[int, int], samples: int = 64) -> set[int]:
    """The cells (``row * w + column``) of an h x w ``grid`` over a frame of ``size`` (H, W) pixels
    that hold part of ``cause``: a cause box overlaps them, or a cause curve passes through them
    (each segment sampled at ``samples`` points)."""
    (gh, gw), (height, width) = grid, size
    cells: set[int] = set()

    def cell(x: float, y: float) -> tuple[int, int]:
        return min(max(int(y / height * gh), 0), gh - 1), min(max(int(x / width * gw), 0), gw - 1)

    for x1, y1, x2, y2 in cause.boxes:
        (r0, c0), (r1, c1) = cell(x1, y1), cell(x2, y2)
        cells |= {r * gw + c for r in range(r0, r1 + 1) for c in range(c0, c1 + 1)}
    for curve in cause.lanes:
        for (xa, ya), (xb, yb) in zip(curve, curve[1:]):
            for t in torch.linspace(0, 1, samples).tolist():
                r, c = cell(xa + t * (xb - xa), ya + t * (yb - ya))
                cells.add(r * gw + c)
    return cells


def explanation_scores(
    boxes: Tensor, detection_scores: Tensor, weights: Tensor, logit: float, cause_boxes: Tensor, iou: float = IOU
) -> dict[str, float]:
    """One explanation of one frame: ``boxes`` (m, 4) of the kept objects (the frame's pixels, as the
    cause boxes (c, 4)), their detection scores (m,), their evidence ``weights`` (m,) for this
    explanation, and its logit. Returns the values of :data:`NAMES` (m >= 1 and c >= 1)."""
    hits = (box_iou(boxes.float(), cause_boxes.float()) >= iou).any(dim=1).float()  # (m,)
    order = torch.argsort(weights, descending=True, stable=True)
    p = torch.sigmoid(torch.tensor(float(logit)))
    drops = p - torch.sigmoid(logit - weights.float())  # the probability each removal costs
    return {
        "hit1": float(hits[order[0]]),
        "hit3": float(hits[order[:3]].max()),
        "hit1_random": float(hits.mean()),
        "hit1_score": float(hits[int(torch.argmax(detection_scores))]),
        "deletion_top": float(drops[order[0]]),
        "deletion_random": float(drops.mean()),
    }


def frame_scores(
    row: PredictionRow, causes: Mapping[str, Cause | None], iou: float = IOU
) -> list[tuple[str, dict[str, float]]]:
    """Every scored explanation of one prediction row (``OIAModule.prediction_rows``, with its
    evidence and true labels) against the frame's causes: ``[(key, explanation_scores)]``. The
    row's boxes are mapped from the model's input pixels to the frame's, as ``oia predict`` does."""
    if row.true_explanations is None:
        return []
    kept = row.evidence_objects
    objects = kept is not None and len(kept) > 0
    if objects:
        boxes = row.boxes[kept].float()
        if row.orig_size is not None and row.input_size is not None:
            (oh, ow), (ih, iw) = row.orig_size.tolist(), row.input_size.tolist()
            boxes = boxes * torch.tensor([ow / iw, oh / ih, ow / iw, oh / ih])
    size = row.orig_size if row.orig_size is not None else row.input_size
    cells = row.cell_evidence is not None and size is not None
    logits = row.explanation_logits
    out = []
    for j, key in enumerate(EXPLANATION_KEYS):
        cause = causes.get(key)
        if cause is None or row.true_explanations[j] < 0.5:
            continue
        values: dict[str, float] = {}
        if cause.boxes and kept is not None:  # the one set: every true explanation, predicted or not
            values.update(
                recall_scores(
                    boxes if objects else None, row.evidence[:, j] if objects else None, torch.tensor(cause.boxes), iou
                )
            )
        if not bool(row.explanation_decisions[j]):
            if values:
                out.append((key, values))
            continue
        if objects and cause.boxes:
            values.update(
                explanation_scores(
                    boxes, row.scores[kept], row.evidence[:, j], float(logits[j]), torch.tensor(cause.boxes), iou
                )
            )
        if cells and (cause.boxes or cause.lanes):
            grid = tuple(int(v) for v in row.cell_grid)
            holding = cause_cells(cause, grid, tuple(int(v) for v in size.tolist()))
            top = int(torch.argmax(row.cell_evidence[:, j]))
            values.update(cell_hit1=float(top in holding), cell_hit1_random=len(holding) / (grid[0] * grid[1]))
        if values:
            out.append((key, values))
    return out


def deletion_curves(
    pl_module: LightningModule, out, pairs: list[tuple[int, int]], keys: Tensor, steps: int = DELETION_STEPS
) -> Tensor:
    """(P, O, steps + 1): for each ``(image, explanation)`` of ``pairs``, the deciding probability of
    the explanation after removing 0 .. ``steps`` kept objects of the image in each of O orders, the
    objects ranked by ``keys`` (P, O, k) (highest first; empty slots never). One run of the head."""
    sel = out.selection
    frames = torch.tensor([i for i, _ in pairs], device=sel.mask.device)
    labels = torch.tensor([j for _, j in pairs], device=sel.mask.device)
    mask = sel.mask[frames]  # (P, k)
    ranked = keys.masked_fill(~mask[:, None], float("-inf")).argsort(dim=-1, descending=True, stable=True)
    rank = ranked.argsort(dim=-1)  # (P, O, k): each slot's place in each order
    removed = torch.arange(steps + 1, device=rank.device)
    drop = (rank[:, :, None, :] < removed[None, None, :, None]) & mask[:, None, None, :]  # (P, O, S+1, k)
    p, o, n, k = drop.shape
    rows = frames[:, None, None].expand(p, o, n).reshape(-1)
    actions, explanations = pl_module.head(sel.without(drop.reshape(-1, k), rows))
    decided = pl_module.explanation_decision_logits(type(out)(actions, explanations, out.features))
    chosen = decided.float().reshape(p, o, n, -1).gather(3, labels[:, None, None, None].expand(p, o, n, 1))
    return torch.sigmoid(chosen[..., 0])


class GroundingScore(TestEvaluator):
    """At ``oia test``: the grounding score of the test split (module docstring), when the data root
    has a cause file for it and the model has object slots; with ``cells`` (``oia test
    --grounding_cells true``) also the scene cells' (49 more runs of the trainable part a batch: at
    demo scale about a minute more a test on 2 cores). Sums are reduced over DDP ranks."""

    NEEDS = "selection"  # the kept objects, whose evidence is scored

    def __init__(self, iou: float = IOU, cells: bool = False) -> None:
        self.iou = iou
        self.with_cells = cells
        self.causes: dict[str, dict[str, Cause | None]] | None = None

    def on_test_start(self, trainer: Trainer, pl_module: LightningModule) -> None:
        self.causes = None
        self.sums = torch.zeros(len(EXPLANATION_KEYS), len(ALL), dtype=torch.float64)
        self.counts = torch.zeros(len(EXPLANATION_KEYS), len(ALL), dtype=torch.float64)
        root = getattr(trainer.datamodule, "root", None)
        self.cells = self.with_cells and getattr(pl_module, "global_module", None) is not None
        if not (getattr(pl_module, "has_object_slots", False) or self.cells) or root is None:
            return
        path = causes_path(root, test_split_of(trainer.datamodule))
        if not path.is_file():
            rank_zero_info(f"No grounding score: {path} does not exist (only `oia data synth` writes causes).")
            return
        self.causes = read_causes(path)

    def on_test_batch_end(self, trainer, pl_module, outputs, batch, batch_idx, dataloader_idx=0) -> None:
        if self.causes is None or not self.scored(outputs):
            return
        kept = self.kept(batch, len(batch["file_name"])).tolist()
        curves = []  # (image, explanation, evidence of the kept slots, their detection scores)
        for i, row in enumerate(pl_module.prediction_rows(outputs, batch, cells=self.cells)):
            if not kept[i]:
                continue
            for key, values in frame_scores(row, self.causes.get(row.file_name, {}), self.iou):
                j = EXPLANATION_KEYS.index(key)
                if "all_hit1" in values and row.evidence_objects is not None and len(row.evidence_objects) > 0:
                    curves.append((i, j, row.evidence[:, j], row.scores[row.evidence_objects]))
                for n, name in enumerate(ALL):
                    if name in values:
                        self.sums[j, n] += values[name]
                        self.counts[j, n] += 1
        if curves:
            self._add_curves(pl_module, outputs, curves, batch["file_name"])

    def _add_curves(self, pl_module, outputs, curves: list, names: list[str]) -> None:
        """Add the deletion areas of ``curves`` to the sums (the random order seeded by frame name)."""
        mask = outputs.selection.mask
        keys = torch.zeros(len(curves), len(DELETION_ORDERS), mask.shape[1], dtype=torch.float32)
        for c, (i, j, evidence, scores) in enumerate(curves):
            slots = mask[i].nonzero()[:, 0].cpu()
            seed = zlib.crc32(f"{names[i]}:{j}".encode())
            random = torch.rand(len(slots), generator=torch.Generator().manual_seed(seed))
            keys[c, :, slots] = torch.stack([evidence.float(), scores.float(), random])
        pairs = [(i, j) for i, j, _, _ in curves]
        areas = deletion_curves(pl_module, outputs, pairs, keys.to(mask.device)).mean(dim=-1).cpu()  # (P, O)
        for c, (_, j) in enumerate(pairs):
            for o, name in enumerate(DELETION_NAMES):
                n = ALL.index(name)
                self.sums[j, n] += float(areas[c, o])
                self.counts[j, n] += 1

    def on_test_epoch_end(self, trainer: Trainer, pl_module: LightningModule) -> None:
        if self.causes is None:
            return
        sums, counts = self.summed(trainer, torch.stack([self.sums, self.counts]).to(pl_module.device)).cpu()
        total, n_total = sums.sum(0), counts.sum(0)
        values = {}
        counted = ((NAMES[0], "count"), (CELL_NAMES[0], "cell_count"), (RECALL_NAMES[0], "all_count"))
        for first, label in (*counted, (DELETION_NAMES[0], "deletion_count")):
            values[f"{PREFIX}{label}"] = float(n_total[ALL.index(first)])
        for n, name in enumerate(ALL):
            if n_total[n] > 0:
                values[f"{PREFIX}{name}"] = float(total[n] / n_total[n])
        for name in ("hit1", "cell_hit1"):
            n = ALL.index(name)
            values.update(
                {
                    f"{PREFIX}{name}_{key}": float(sums[j, n] / counts[j, n])
                    for j, key in enumerate(EXPLANATION_KEYS)
                    if counts[j, n] > 0
                }
            )
        for name in ("all_hit1", "all_point1"):
            n = ALL.index(name)
            labelled = counts[:, n] > 0
            if labelled.any():
                values[f"{PREFIX}{name}_label_mean"] = float((sums[labelled, n] / counts[labelled, n]).mean())
        if not self.cells:
            del values[f"{PREFIX}cell_count"]
        pl_module.log_dict(values, sync_dist=False)
