"""The errors that several layers raise and every command reports as one line.

Each is a mistake or a missing thing the user can fix, and its message says how; a command
(``oia ...``) catches :data:`KNOWN_ERRORS` and prints ``error: <message>`` without a traceback.
They live here, below the data, model and command modules, so that any of them can raise or
catch one without importing another layer. Older import paths (``data.bdd_oia.DatasetError``,
``models.backbones.WeightsError``, ``models.oia_module.NonFiniteLossError``, ``cli.UsageError``,
...) still name the same classes.
"""

from __future__ import annotations


class UsageError(Exception):
    """A mistake in how a command was called; the message says what to do."""


class DatasetError(ValueError):
    """The data cannot be read; the message names the file and, where known, the record."""


class WeightsError(RuntimeError):
    """Weights could not be had or do not fit the architecture; the message says what to do."""


class UncacheableBackbone(ValueError):
    """A backbone whose outputs cannot be keyed (it trains, or does not hold its settings)."""


class NonFiniteLossError(RuntimeError):
    """Training produced a NaN or infinite loss; the message names the step."""


class DetectorMismatchError(RuntimeError):
    """A checkpoint is loaded with another detector than the one it was trained on."""


#: What a command reports as ``error: <message>`` (exit status 1) instead of a traceback.
KNOWN_ERRORS: tuple[type[Exception], ...] = (
    UsageError,
    DatasetError,
    WeightsError,
    UncacheableBackbone,
    NonFiniteLossError,
    DetectorMismatchError,
)
