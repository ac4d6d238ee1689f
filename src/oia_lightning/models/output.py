"""What the OIA module's forward returns for a batch: :class:`OIAOutput`."""

from __future__ import annotations

from dataclasses import dataclass

from torch import Tensor

from oia_lightning.data.outputs import BackboneOutput
from oia_lightning.models.selectors import Selection


@dataclass
class OIAOutput:
    """A batch's logits, with what they were computed from (the backbone's outputs and, after a
    selector, its selection)."""

    action_logits: Tensor  # (B, 4)
    explanation_logits: Tensor  # (B, 21)
    features: BackboneOutput
    selection: Selection | None = None
