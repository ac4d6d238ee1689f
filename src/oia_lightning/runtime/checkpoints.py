"""A training run's two checkpoints and the metric that picks one of them.

``oia fit`` keeps ``best.ckpt`` (the epoch with the best :class:`Monitor` value on val) and
``last.ckpt`` (the newest, to resume) in the run's checkpoint folder
(:func:`oia_lightning.runtime.tracking.checkpoint_dir`). :func:`run_checkpoint` is the one lookup
of them by name; the command line's ``--ckpt_path best|last|run:<id>`` is read by
:mod:`oia_lightning.cli.checkpoints`.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from oia_lightning.runtime import tracking

BEST, LAST = "best", "last"
ALIASES = (LAST, BEST)  # what --ckpt_path may name instead of a file


@dataclass(frozen=True)
class Monitor:
    """The val metric that picks a run's best checkpoint; a loss is best lowest, a score highest."""

    metric: str

    @property
    def mode(self) -> Literal["min", "max"]:
        return "min" if self.metric.endswith("loss") else "max"

    def best(self, values: Iterable[float]) -> float:
        """The best of ``values`` (not empty)."""
        return min(values) if self.mode == "min" else max(values)


#: What picks an OIA model's checkpoint unless its config says otherwise (``checkpoint_monitor``).
DEFAULT_MONITOR = Monitor("val/action_mf1")


def file_name(alias: str) -> str:
    """``best.ckpt`` / ``last.ckpt``: the file a checkpoint alias names in a run's folder."""
    return f"{alias}.ckpt"


def run_checkpoint(run_id: str, alias: str, fallback: str | None = None) -> Path:
    """The checkpoint ``alias`` (:data:`BEST` or :data:`LAST`) of run ``run_id``, or its ``fallback``
    (``last`` for a run with no ``best``: it never validated) where the run has no ``alias``; the path
    is returned whether or not the file exists (its reader says so)."""
    folder = tracking.checkpoint_dir(run_id)
    path = folder / file_name(alias)
    return folder / file_name(fallback) if fallback is not None and not path.is_file() else path
