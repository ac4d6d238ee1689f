"""The detector's val/test scores: what a reader needs to trust the boxes the OIA model pools.

:class:`DetectionScores` accumulates, over a split, the predictions of a torchvision detector
(``boxes`` (N, 4) xyxy in input pixels, ``scores`` (N,) sorted highest first, ``labels`` (N,)) against
the labelled boxes, and computes:

* COCO-style mAP (torchmetrics' ``MeanAveragePrecision``, pycocotools): ``map`` (IoU 0.5:0.95),
  ``map_50``, ``map_75``, by size, ``mar_100``, and per class ``ap_<class>`` (0.5:0.95) and
  ``ap50_<class>`` (classes without a labelled box in the split are not reported);
* ``ap50_small``: AP@0.5 over the objects of area under 32x32 px (COCO's small), the scenes' most;
* ``ap50_agnostic``: AP@0.5 with every class one, i.e. how well the boxes are placed whatever
  their class;
* ``recall50_top<k>``: the share of labelled objects that one of the image's ``k`` best-scored
  boxes overlaps with IoU >= 0.5, any class: how many of the scene's objects the OIA model can
  see when it keeps ``k`` of them.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn
from torchmetrics.detection import MeanAveragePrecision
from torchvision.ops import box_iou

MATCH_IOU = 0.5
#: The index of COCO's "small" area range in pycocotools' precision array (all, small, medium, large).
SMALL_AREA = 1


def metric_name(class_name: str) -> str:
    return class_name.replace(" ", "_")


def match_labels(labels: Tensor, boxes: Tensor, iou: float = MATCH_IOU) -> tuple[Tensor, Tensor]:
    """For each labelled box (L, 4), whether a box of ``boxes`` (N, 4) overlaps it with IoU >= ``iou``
    (L,) bool, and the index of the box overlapping it most (L,) long (0 where none does)."""
    if len(labels) == 0 or len(boxes) == 0:
        return torch.zeros(len(labels), dtype=torch.bool, device=labels.device), torch.zeros(
            len(labels), dtype=torch.long, device=labels.device
        )
    best, index = box_iou(labels, boxes).max(1)
    return best >= iou, index


def _mean_valid(precision: Tensor) -> Tensor:
    valid = precision > -1
    return precision[valid].mean() if valid.any() else precision.new_tensor(0.0)


class DetectionScores(nn.Module):
    """A split's detection scores (see the module docstring); ``classes`` name labels 1..len(classes)."""

    def __init__(self, classes: Sequence[str], recall_at: Sequence[int] = (5, 10)) -> None:
        super().__init__()
        if not recall_at or min(recall_at) < 1:
            raise ValueError(f"recall_at: one or more box counts of at least 1, got {list(recall_at)}")
        self.classes = list(classes)
        self.recall_at = sorted({int(k) for k in recall_at})
        self.by_class = MeanAveragePrecision(box_format="xyxy", class_metrics=True, extended_summary=True)
        self.agnostic = MeanAveragePrecision(box_format="xyxy", iou_thresholds=[MATCH_IOU])
        self._found = [0] * len(self.recall_at)
        self._labelled = 0

    def update(self, preds: list[dict[str, Tensor]], targets: list[dict[str, Tensor]]) -> None:
        self.by_class.update(preds, targets)
        self.agnostic.update(
            [{**p, "labels": torch.zeros_like(p["labels"])} for p in preds],
            [{**t, "labels": torch.zeros_like(t["labels"])} for t in targets],
        )
        for p, t in zip(preds, targets, strict=True):
            self._labelled += len(t["boxes"])
            for i, k in enumerate(self.recall_at):
                self._found[i] += int(match_labels(t["boxes"], p["boxes"][:k])[0].sum())

    def compute(self) -> dict[str, Tensor]:
        result = self.by_class.compute()
        values = {k: result[k] for k in ("map", "map_50", "map_75", "map_small", "map_medium", "map_large", "mar_100")}
        # precision: (IoU thresholds, recall points, classes present, areas, max detections).
        precision = result["precision"]
        present = [int(c) for c in result["classes"].flatten().tolist()]
        for k, (cls, ap) in enumerate(zip(present, result["map_per_class"].flatten().tolist(), strict=True)):
            if not 1 <= cls <= len(self.classes) or ap < 0:
                continue
            name = metric_name(self.classes[cls - 1])
            values[f"ap_{name}"] = torch.tensor(ap)
            values[f"ap50_{name}"] = _mean_valid(precision[0, :, k, 0, -1])
        values["ap50_small"] = _mean_valid(precision[0, :, :, SMALL_AREA, -1])
        values["ap50_agnostic"] = self.agnostic.compute()["map_50"]
        for k, found in zip(self.recall_at, self._found, strict=True):
            values[f"recall50_top{k}"] = torch.tensor(found / self._labelled if self._labelled else 0.0)
        return {k: torch.as_tensor(v, dtype=torch.float32) for k, v in values.items()}

    def reset(self) -> None:
        self.by_class.reset()
        self.agnostic.reset()
        self._found = [0] * len(self.recall_at)
        self._labelled = 0
