"""How rare each explanation is in the training split: :func:`explanation_pos_weight`, the odds
against it raised to a power, which ``OIAModule`` uses to weigh the explanation loss
(``explanation_balance``) and to move the explanations' decisions (``explanation_adjustment``)."""

from __future__ import annotations

import torch
from torch import Tensor

from oia_lightning.labels import NUM_EXPLANATIONS


def explanation_pos_weight(datamodule, balance: float, setting: str = "explanation_balance") -> Tensor:
    """(21,) each explanation's (negatives / positives) ** ``balance`` over the training split of
    ``datamodule`` (which must serve ``split_data("train")``, as :class:`OIADataModule` does); a
    label never on, or always on, in the split weighs 1. ``setting`` names what asked, for the error."""
    if not hasattr(datamodule, "split_data"):
        raise ValueError(
            f"{setting} > 0 counts the training split's labels: the data module must have "
            f"split_data(split), and {type(datamodule).__name__} has not"
        )
    samples = datamodule.split_data("train").samples
    labels = torch.tensor([s.explanations for s in samples], dtype=torch.float64).reshape(-1, NUM_EXPLANATIONS)
    positives = labels.sum(dim=0)
    negatives = len(labels) - positives
    odds = torch.where(
        (positives > 0) & (negatives > 0), negatives / positives.clamp(min=1), torch.ones_like(positives)
    )
    return odds.pow(balance).float()
