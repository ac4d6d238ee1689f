"""Whether an explanation points at the object that caused it: the grounding score.

For every explanation that is on, predicted, and has a cause box in the data root's cause file
(:mod:`oia_lightning.data.causes`, written by ``oia data synth``), the kept objects are ranked by
their evidence (:meth:`OIAModule.object_evidence`: how much the explanation's logit falls when the
object is removed), and:

* ``hit1`` / ``hit3``: the top (any of the top three) evidence box overlaps a cause box with
  IoU >= 0.5, the pointing game of Zhang et al. (ECCV 2016) on boxes;
* ``hit1_random``: the same for a kept object drawn at random (its expectation: the share of kept
  objects that overlap a cause); ``hit1_score``: for the kept object of highest detection score;
* ``deletion_top``: the explanation's probability drop when its top evidence object is removed, and
  ``deletion_random`` the mean drop for a random kept object, the deletion metric of Petsiuk et
  al. (RISE, BMVC 2018) at the level of objects.

:class:`GroundingScore` logs them at ``oia test`` as ``test/grounding_<name>`` (means over the
scored explanations, ``test/grounding_count`` of them, and ``test/grounding_hit1_<key>`` per
explanation); nothing is logged for a model without object slots or a data root without causes.
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
from lightning.pytorch import Callback, LightningModule, Trainer
from lightning.pytorch.utilities import rank_zero_info
from torch import Tensor
from torchvision.ops import box_iou

from oia_lightning.data.causes import Cause, causes_path, read_causes
from oia_lightning.labels import EXPLANATION_KEYS

PREFIX = "test/grounding_"
IOU = 0.5
NAMES = ("hit1", "hit3", "hit1_random", "hit1_score", "deletion_top", "deletion_random")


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


def frame_scores(row: Mapping, causes: Mapping[str, Cause | None], iou: float = IOU) -> list[tuple[str, dict[str, float]]]:
    """Every scored explanation of one prediction row (``OIAModule.prediction_rows``, with its
    evidence and true labels) against the frame's causes: ``[(key, explanation_scores)]``. The
    row's boxes are mapped from the model's input pixels to the frame's, as ``oia predict`` does."""
    kept = row.get("evidence_objects")
    if kept is None or len(kept) == 0 or row.get("true_explanations") is None:
        return []
    boxes = row["boxes"][kept].float()
    if row.get("orig_size") is not None and row.get("input_size") is not None:
        (oh, ow), (ih, iw) = row["orig_size"].tolist(), row["input_size"].tolist()
        boxes = boxes * torch.tensor([ow / iw, oh / ih, ow / iw, oh / ih])
    logits = row["explanation_logits"]
    out = []
    for j, key in enumerate(EXPLANATION_KEYS):
        cause = causes.get(key)
        if cause is None or not cause.boxes or row["true_explanations"][j] < 0.5 or not bool(row["explanation_decisions"][j]):
            continue
        out.append((key, explanation_scores(boxes, row["scores"][kept], row["evidence"][:, j], float(logits[j]),
                                            torch.tensor(cause.boxes), iou)))
    return out


class GroundingScore(Callback):
    """At ``oia test``: the grounding score of the test split (module docstring), when the data root
    has a cause file for it and the model has object slots. Sums are reduced over DDP ranks."""

    def __init__(self, iou: float = IOU) -> None:
        self.iou = iou
        self.causes: dict[str, dict[str, Cause | None]] | None = None

    def on_test_start(self, trainer: Trainer, pl_module: LightningModule) -> None:
        self.causes = None
        self.sums = torch.zeros(len(EXPLANATION_KEYS), len(NAMES) + 1, dtype=torch.float64)  # + the count
        root = getattr(trainer.datamodule, "root", None)
        if not getattr(pl_module, "has_object_slots", False) or root is None:
            return
        path = causes_path(root, "test")
        if not path.is_file():
            rank_zero_info(f"No grounding score: {path} does not exist (only `oia data synth` writes causes).")
            return
        self.causes = read_causes(path)

    def on_test_batch_end(self, trainer, pl_module, outputs, batch, batch_idx, dataloader_idx=0) -> None:
        if self.causes is None or outputs is None or not hasattr(outputs, "selection"):
            return
        padding = batch.get("padding")
        for i, row in enumerate(pl_module.prediction_rows(outputs, batch)):
            if padding is not None and bool(padding[i]):
                continue  # DDP's repeated frames: counted once
            for key, values in frame_scores(row, self.causes.get(row["file_name"], {}), self.iou):
                j = EXPLANATION_KEYS.index(key)
                self.sums[j, :-1] += torch.tensor([values[n] for n in NAMES], dtype=torch.float64)
                self.sums[j, -1] += 1

    def on_test_epoch_end(self, trainer: Trainer, pl_module: LightningModule) -> None:
        if self.causes is None:
            return
        sums = self.sums.to(pl_module.device)
        if trainer.world_size > 1:
            sums = trainer.strategy.reduce(sums, reduce_op="sum")
        sums = sums.cpu()
        total = sums.sum(0)
        count = float(total[-1])
        values = {f"{PREFIX}count": count}
        if count > 0:
            values.update({f"{PREFIX}{name}": float(total[n] / count) for n, name in enumerate(NAMES)})
            values.update({f"{PREFIX}hit1_{key}": float(sums[j, 0] / sums[j, -1])
                           for j, key in enumerate(EXPLANATION_KEYS) if sums[j, -1] > 0})
        pl_module.log_dict(values, sync_dist=False)
