"""The BDD-OIA metrics: F1_all, per-class F1 and mF1, exactly as the authors' evaluation defines them.

* **F1_all**: for every image, the F1 between its predicted and true label vectors, averaged over
  images (scikit-learn ``f1_score(average="samples")``); an image with no true and no predicted
  label scores 0.
* **per-class F1**: binary F1 of each column (scikit-learn ``average=None``); a class with no
  true and no predicted positive scores 0.
* **mF1**: the mean of the per-class F1s (scikit-learn ``average="macro"``).

The evaluation loss is a :class:`SplitMeans`: each term's mean over the split's labels.

Everything is accumulated as sums over the epoch, so the result is exact under DDP.
"""

from __future__ import annotations

import torch
from torch import Tensor
from torchmetrics import Metric


def predicted_labels(logits: Tensor, logit_threshold: float | Tensor = 0.0) -> Tensor:
    """(B, C) bool: the labels a model predicts, ``logit > logit_threshold`` (0: probability above
    0.5), compared in float64 so that the cut is exact. The one rule the metrics and the
    predictions written for a person share."""
    return logits.double() > torch.as_tensor(logit_threshold, dtype=torch.float64, device=logits.device)


class MultilabelF1Scores(Metric):
    """Accumulates predictions of ``num_labels`` binary labels and returns all three F1 metrics.

    ``update(logits, target)``: ``logits`` (B, C) raw scores (a label is predicted when
    ``sigmoid(logit) > threshold``), ``target`` (B, C) 0/1. ``compute()`` returns
    ``{"f1_all": (), "mf1": (), "per_class": (C,)}``.
    """

    is_differentiable = False
    higher_is_better = True
    full_state_update = False

    def __init__(self, num_labels: int, threshold: float | Tensor = 0.5, **kwargs) -> None:
        super().__init__(**kwargs)
        self.num_labels = num_labels
        # Thresholds act on probabilities; store the equivalent logit cut so that
        # update() never has to apply a sigmoid (and ties behave like `p > t`).
        thr = torch.as_tensor(threshold, dtype=torch.float64).expand(num_labels).clone()
        self.register_buffer("logit_threshold", torch.logit(thr), persistent=False)
        for name in ("tp", "fp", "fn"):
            self.add_state(name, torch.zeros(num_labels, dtype=torch.long), dist_reduce_fx="sum")
        self.add_state("sample_f1_sum", torch.zeros((), dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("samples", torch.zeros((), dtype=torch.long), dist_reduce_fx="sum")

    def update(self, logits: Tensor, target: Tensor) -> None:
        if logits.shape != target.shape or logits.ndim != 2 or logits.shape[1] != self.num_labels:
            raise ValueError(
                f"expected logits and target of shape (B, {self.num_labels}), "
                f"got {tuple(logits.shape)} and {tuple(target.shape)}"
            )
        pred = predicted_labels(logits, self.logit_threshold)
        true = target > 0.5
        tp = (pred & true).sum(dim=0)
        self.tp += tp
        self.fp += (pred & ~true).sum(dim=0)
        self.fn += (~pred & true).sum(dim=0)

        tp_s = (pred & true).sum(dim=1).double()
        denom = pred.sum(dim=1).double() + true.sum(dim=1).double()
        # 2 TP / (|pred| + |true|); 0 where both are empty (scikit-learn's zero_division=0).
        f1 = torch.where(denom > 0, 2 * tp_s / denom.clamp(min=1), torch.zeros_like(denom))
        self.sample_f1_sum += f1.sum()
        self.samples += logits.shape[0]

    def compute(self) -> dict[str, Tensor]:
        denom = (2 * self.tp + self.fp + self.fn).double()
        per_class = torch.where(denom > 0, 2 * self.tp.double() / denom.clamp(min=1), torch.zeros_like(denom))
        f1_all = self.sample_f1_sum / self.samples.clamp(min=1)
        return {"f1_all": f1_all.float(), "mf1": per_class.mean().float(), "per_class": per_class.float()}


class SplitMeans(Metric):
    """Means of named terms over a whole split, accumulated as sums and counts (float64), so that
    neither the batching nor the DDP ranks' shares change them: a short last batch weighs what its
    samples weigh, and the states are summed across ranks.

    ``update(sums)``: ``{name: (sum (), count ())}`` of one batch for each of ``names``.
    ``compute()``: ``{name: sum / count}`` over the split, float64 (0 for a term that counted nothing).
    """

    is_differentiable = False
    full_state_update = False

    def __init__(self, names: tuple[str, ...], **kwargs) -> None:
        super().__init__(**kwargs)
        self.names = tuple(names)
        for name in self.names:
            self.add_state(f"{name}_sum", torch.zeros((), dtype=torch.float64), dist_reduce_fx="sum")
            self.add_state(f"{name}_count", torch.zeros((), dtype=torch.float64), dist_reduce_fx="sum")

    def update(self, sums: dict[str, tuple[Tensor, Tensor]]) -> None:
        for name in self.names:
            total, count = sums[name]
            getattr(self, f"{name}_sum").add_(total.detach().double())
            getattr(self, f"{name}_count").add_(count.detach().double())

    def compute(self) -> dict[str, Tensor]:
        return {name: getattr(self, f"{name}_sum") / getattr(self, f"{name}_count").clamp(min=1) for name in self.names}


def constant_baseline(predicted: Tensor, test_targets: Tensor) -> dict[str, Tensor]:
    """Scores on ``test_targets`` (N, C) 0/1 of predicting the same (C,) 0/1 vector for every image."""
    logits = (predicted.float() * 2 - 1).expand_as(test_targets)  # +1 -> predicted, -1 -> not
    metric = MultilabelF1Scores(test_targets.shape[1])
    metric.update(logits, test_targets)
    return metric.compute()


def majority_baseline(train_targets: Tensor, test_targets: Tensor) -> dict[str, Tensor]:
    """Scores of always predicting each label's training-set majority value on ``test_targets``.

    Both (N, C) 0/1. The bar a model has to clear to show that it looks at the image.
    """
    return constant_baseline(train_targets.float().mean(dim=0) > 0.5, test_targets)


def all_positive_baseline(test_targets: Tensor) -> dict[str, Tensor]:
    """Scores of predicting every label for every image: per-class F1 2p/(1+p) for a label of
    rate p, which is the best constant for a rare label and so the other bar an F1 must clear."""
    return constant_baseline(torch.ones(test_targets.shape[1]), test_targets)
