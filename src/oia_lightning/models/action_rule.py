"""How the actions are trained and decided: one rule per value of the config's ``action_loss``.

* :data:`MULTI_LABEL` (``action_loss: bce``, the paper's multiple actions): one sigmoid per action,
  trained with BCE (a positive-class weight per action); each action is its own yes/no decision,
  ``logit > 0``, so per-action thresholds (tuned on val) and temperatures apply to it.
* :data:`SINGLE_ACTION` (``action_loss: softmax``, the paper's Table 6): a 4-way softmax trained
  with cross-entropy on one action per image; the prediction is the one-hot argmax, scored
  against the multi-label truth, and no per-action threshold or temperature changes it.

The config key stays ``action_loss`` (configs and checkpoints name it); the model, the test-time
callbacks and the prediction rows ask the rule it names (:func:`action_rule`) instead.
"""

from __future__ import annotations

from typing import ClassVar

import torch
from torch import Tensor
from torch.nn import functional as F

from oia_lightning.labels import single_action
from oia_lightning.metrics import predicted_labels


class ActionRule:
    """What the actions' logits (B, 4) mean: their probabilities, their decisions, their loss."""

    #: The config's ``action_loss`` value that names this rule.
    action_loss: ClassVar[str]
    #: Whether each action is decided alone at a probability cut (per-action thresholds and
    #: calibration apply); False: one action per image by argmax.
    thresholded: ClassVar[bool]

    def probabilities(self, logits: Tensor) -> Tensor:
        """(B, 4) float: the actions' probabilities."""
        raise NotImplementedError

    def decision_logits(self, logits: Tensor) -> Tensor:
        """(B, 4): scores the action metrics threshold at 0."""
        raise NotImplementedError

    def decisions(self, logits: Tensor) -> Tensor:
        """(B, 4) bool: the actions predicted, as the metrics score them."""
        return predicted_labels(self.decision_logits(logits))

    def loss_sum(self, logits: Tensor, batch: dict, rows: Tensor, pos_weight: Tensor) -> tuple[Tensor, Tensor]:
        """The action loss of the images where ``rows`` (B,) bool is set, as (sum (), count ())."""
        raise NotImplementedError

    def __repr__(self) -> str:
        return f"{type(self).__name__}()"


class MultiLabelActions(ActionRule):
    """One sigmoid per action (module docstring)."""

    action_loss = "bce"
    thresholded = True

    def probabilities(self, logits: Tensor) -> Tensor:
        return torch.sigmoid(logits.float())

    def decision_logits(self, logits: Tensor) -> Tensor:
        return logits

    def loss_sum(self, logits: Tensor, batch: dict, rows: Tensor, pos_weight: Tensor) -> tuple[Tensor, Tensor]:
        """BCE over each kept image's 4 action labels, weighted by ``pos_weight`` (4,)."""
        per_label = F.binary_cross_entropy_with_logits(
            logits, batch["actions"], pos_weight=pos_weight, reduction="none"
        )
        return masked_sum(per_label, rows[:, None].expand_as(per_label))


class SingleAction(ActionRule):
    """One action per image: a softmax, decided by argmax (module docstring)."""

    action_loss = "softmax"
    thresholded = False

    def probabilities(self, logits: Tensor) -> Tensor:
        return torch.softmax(logits.float(), dim=1)

    def decision_logits(self, logits: Tensor) -> Tensor:
        """The one-hot argmax as +1 (predicted) / -1 (not)."""
        return F.one_hot(logits.argmax(dim=1), logits.shape[1]).to(logits.dtype) * 2 - 1

    def loss_sum(self, logits: Tensor, batch: dict, rows: Tensor, pos_weight: Tensor) -> tuple[Tensor, Tensor]:
        """Cross-entropy on each kept image's one action (:meth:`targets`), an unknown one counted
        nowhere; ``pos_weight`` is not used."""
        target = self.targets(batch)
        known = rows & (target >= 0)  # -1: a frame the single-action label file does not name
        per_image = F.cross_entropy(logits, target.clamp(min=0), reduction="none")
        return masked_sum(per_image, known)

    @staticmethod
    def targets(batch: dict) -> Tensor:
        """(B,) long: the one action per image (-1 where unknown): the batch's ``single_action``
        when the data module has a label file, else :func:`~oia_lightning.labels.single_action`
        of its labels."""
        if "single_action" in batch:
            return batch["single_action"]
        rows = zip(batch["actions"].tolist(), batch["explanations"].tolist(), strict=True)
        return torch.tensor([single_action(a, e) for a, e in rows], device=batch["actions"].device)


MULTI_LABEL = MultiLabelActions()
SINGLE_ACTION = SingleAction()
_RULES = {rule.action_loss: rule for rule in (MULTI_LABEL, SINGLE_ACTION)}


def action_rule(action_loss: str) -> ActionRule:
    """The rule the config's ``action_loss`` (``"bce"`` or ``"softmax"``) names."""
    try:
        return _RULES[action_loss]
    except KeyError:
        raise ValueError(f"action_loss must be one of {', '.join(_RULES)}, got {action_loss!r}") from None


def masked_sum(values: Tensor, mask: Tensor) -> tuple[Tensor, Tensor]:
    """The sum of ``values`` where ``mask`` (same shape, bool) is set, and how many are set.
    Masked, not indexed, so that no step waits for the host."""
    weights = mask.to(values.dtype)
    return (values * weights).sum(), weights.sum()
