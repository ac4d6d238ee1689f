"""The callbacks ``oia test`` adds to a run of an OIA model, each measuring one thing beside the
F1s the module logs itself: figures (:class:`~oia_lightning.evaluation.figures.TestFigures`), grounding and
the deletion curve (:mod:`oia_lightning.evaluation.grounding`), objects removed
(:mod:`oia_lightning.evaluation.faithfulness`), counterfactual scenes (:mod:`oia_lightning.evaluation.counterfactual`),
calibration (:mod:`oia_lightning.evaluation.calibration`), driving conditions (:mod:`oia_lightning.evaluation.conditions`)
and, with ``--corruptions``, image corruptions (:mod:`oia_lightning.evaluation.robustness`)."""

from __future__ import annotations

from lightning.pytorch import Callback

from oia_lightning.evaluation.calibration import Calibration
from oia_lightning.evaluation.conditions import ConditionScores
from oia_lightning.evaluation.counterfactual import Counterfactuals
from oia_lightning.evaluation.faithfulness import ObjectsRemoved
from oia_lightning.evaluation.figures import TestFigures
from oia_lightning.evaluation.grounding import GroundingScore
from oia_lightning.evaluation.robustness import CorruptionScores, add_corruption_arguments
from oia_lightning.outputs.callbacks import add_test_arguments


def add_measurement_arguments(parser) -> None:
    """Every ``oia test`` option (added to the test subcommand's parser only)."""
    add_test_arguments(parser)
    add_corruption_arguments(parser)


def measurements(
    logger, num_renders: int, grounding_cells: bool = False, conditions: str | None = None, options=None
) -> list[Callback]:
    """Every test-time measurement, in the order they log (``oia test``'s options as arguments;
    ``options``: the parsed ``oia test`` config, for the corruption suite's)."""
    callbacks = [
        TestFigures(logger, num_renders),
        GroundingScore(cells=grounding_cells),
        ObjectsRemoved(),
        Counterfactuals(),
        Calibration(logger),
        ConditionScores(conditions),
    ]
    if options is not None and options.get("corruptions"):
        callbacks.append(
            CorruptionScores(options.corruptions, options.get("corruption_frames"), options.get("corruption_reference"))
        )
    return callbacks
