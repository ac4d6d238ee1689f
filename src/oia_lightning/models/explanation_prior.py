"""What the training split's label frequencies do to the explanations: weighting and adjustment.

Each explanation's odds against it, d = negatives / positives in the training split
(:func:`~oia_lightning.models.label_odds.explanation_pos_weight`), counted when fitting starts and
kept in the checkpoint (the model's ``explanation_odds`` buffer), can act in two places:

* in the loss (``explanation_balance`` b): the explanation BCE weighs positives w = d ** b (the
  model's ``explanation_pos_weight`` buffer; 0, the paper: 1 for every label). A weight w moves the
  logit that fits the data by log w, so the probabilities are ``sigmoid(logit - log w)``, calibrated,
  while the decisions stay ``logit > 0``;
* in the decisions (``explanation_adjustment`` a, post-hoc logit adjustment, Menon et al., ICLR
  2021): each explanation is decided when ``logit + a log d > 0``; the loss, the actions and the
  probabilities are unchanged, and a checkpoint can be evaluated at another a.

Together, an explanation is decided when its probability is above 1 / (1 + w d ** a) (0.5 for the
paper's). The tensors stay the model's buffers (their checkpoint keys are those of older
checkpoints); :class:`ExplanationPrior` holds the two settings and the maths on them.
"""

from __future__ import annotations

from dataclasses import dataclass

from torch import Tensor

from oia_lightning.models.label_odds import explanation_pos_weight


@dataclass(frozen=True)
class ExplanationPrior:
    """``balance`` b in [0, 1] and ``adjustment`` a >= 0 (module docstring); both 0: the paper's."""

    balance: float = 0.0
    adjustment: float = 0.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.balance <= 1.0:
            raise ValueError(f"explanation_balance must be in [0, 1] (0: no balancing), got {self.balance}")
        if self.adjustment < 0:
            raise ValueError(f"explanation_adjustment must be >= 0 (0: none), got {self.adjustment}")

    @property
    def uses_odds(self) -> bool:
        """Whether the training split's odds act (b or a above 0): the decisions' cuts are not all 0.5."""
        return self.balance > 0 or self.adjustment > 0

    def training_odds(self, datamodule, required: bool) -> Tensor | None:
        """(21,) d of ``datamodule``'s training split; without one, raise when ``required``, else
        None (a checkpoint restores its own)."""
        setting = "explanation_balance" if self.balance > 0 else "explanation_adjustment"
        try:
            return explanation_pos_weight(datamodule, 1.0, setting)
        except ValueError:  # no split_data, or no training split here (DatasetError)
            if required:
                raise
            return None

    def pos_weight(self, odds: Tensor) -> Tensor | None:
        """(21,) the loss's positive-class weights w = d ** b; None without balancing (they stay 1)."""
        return odds.pow(self.balance) if self.balance > 0 else None

    @staticmethod
    def probability_logits(logits: Tensor, pos_weight: Tensor) -> Tensor:
        """(B, 21) float: the logits of the explanations' probabilities, ``logit - log w``."""
        return logits.float() - pos_weight.log()

    def decision_logits(self, logits: Tensor, odds: Tensor) -> Tensor:
        """(B, 21) scores the explanation metrics threshold at 0: ``logit + a log d`` (a = 0: the logits)."""
        if self.adjustment == 0:
            return logits
        return logits.float() + self.adjustment * odds.log()

    def cuts(self, pos_weight: Tensor, odds: Tensor) -> Tensor:
        """(21,) the probability above which each explanation is decided: 1 / (1 + w d ** a)."""
        return 1.0 / (1.0 + pos_weight * odds.pow(self.adjustment))
