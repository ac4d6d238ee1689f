"""The callbacks ``oia test`` adds to a run of an OIA model, each measuring one thing beside the
F1s the module logs itself: figures (:class:`~oia_lightning.outputs.callbacks.TestFigures`), grounding and
the deletion curve (:mod:`oia_lightning.evaluation.grounding`), objects removed
(:mod:`oia_lightning.evaluation.faithfulness`), counterfactual scenes (:mod:`oia_lightning.evaluation.counterfactual`),
calibration (:mod:`oia_lightning.evaluation.calibration`) and driving conditions (:mod:`oia_lightning.evaluation.conditions`)."""

from __future__ import annotations

from lightning.pytorch import Callback

from oia_lightning.evaluation.calibration import Calibration
from oia_lightning.evaluation.conditions import ConditionScores
from oia_lightning.evaluation.counterfactual import Counterfactuals
from oia_lightning.evaluation.faithfulness import ObjectsRemoved
from oia_lightning.evaluation.grounding import GroundingScore
from oia_lightning.outputs.callbacks import TestFigures


def measurements(
    logger, num_renders: int, grounding_cells: bool = False, conditions: str | None = None
) -> list[Callback]:
    """Every test-time measurement, in the order they log (``oia test``'s options as arguments)."""
    return [
        TestFigures(logger, num_renders),
        GroundingScore(cells=grounding_cells),
        ObjectsRemoved(),
        Counterfactuals(),
        Calibration(logger),
        ConditionScores(conditions),
    ]
