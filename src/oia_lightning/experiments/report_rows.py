"""From the runs of a suite to the cells of the report's tables: each row's finished seeds, their
mean and standard deviation beside the paper's number, and what is unfinished or missing."""

from __future__ import annotations

import statistics
import sys
from dataclasses import dataclass, field

from oia_lightning.experiments import paper
from oia_lightning.experiments.report_columns import GROUNDING_COLUMNS
from oia_lightning.labels import ACTION_KEYS, EXPLANATION_KEYS
from oia_lightning.runtime import tracking
from oia_lightning.runtime.checkpoints import DEFAULT_MONITOR, Monitor
from oia_lightning.runtime.runs import is_done, run_seed
from oia_lightning.runtime.tags import ABLATION_TAG, CHECKPOINT_RUN_TAG, EPOCHS_TAG, MONITOR_TAG


@dataclass
class Cell:
    values: list[float]
    paper: float | None

    @property
    def mean(self) -> float | None:
        return statistics.fmean(self.values) if self.values else None

    @property
    def std(self) -> float | None:
        return statistics.stdev(self.values) if len(self.values) > 1 else None

    @property
    def delta(self) -> float | None:
        return None if self.mean is None or self.paper is None else self.mean - self.paper


@dataclass
class RowResult:
    row: paper.Row
    seeds: list[str]  # finished seeds
    cells: dict[str, Cell]
    flags: list[str] = field(default_factory=list)
    per_class: dict[str, Cell] = field(default_factory=dict)  # "<action or explanation key>" -> its F1 over seeds
    val: Cell | None = None  # the val score that picked each seed's checkpoint (its monitor's best)
    monitor: str = ""


def seed_key(seed: str) -> tuple[int, str]:
    """Seeds in numeric order, any other name after them."""
    return (int(seed), seed) if seed.lstrip("-").isdigit() else (sys.maxsize, seed)


def row_result(
    row: paper.Row, runs: list, expected_seeds: list[str], prefix: str = "test", scores: dict | None = None
) -> RowResult:
    """Aggregate the runs of ``row.ablation`` (finished ones only) into one table row. ``scores``
    keeps the runs' checkpoint scores between calls (a row is in several tables)."""
    mine = [r for r in runs if r.data.tags.get(ABLATION_TAG) == row.ablation]
    finished: dict[str, object] = {}
    flags = []
    for r in sorted(mine, key=lambda r: r.info.start_time or 0, reverse=True):
        seed = run_seed(r)
        if is_done(r):
            if seed in finished:
                flags.append(f"seed {seed}: duplicate finished run {r.info.run_id} ignored")
            else:
                finished[seed] = r
    for r in mine:
        seed = run_seed(r)
        if not is_done(r) and seed not in finished:
            flags.append(f"seed {seed}: unfinished ({r.info.status}, no test metrics), run {r.info.run_id}")
    present = {run_seed(r) for r in mine}
    missing = [s for s in expected_seeds if s not in present]
    if missing:
        flags.append(f"seed{'s' if len(missing) > 1 else ''} {', '.join(missing)}: missing (no run)")
    schedules = sorted({r.data.tags[EPOCHS_TAG] for r in finished.values() if EPOCHS_TAG in r.data.tags})
    if len(schedules) > 1:
        flags.append(f"runs of different schedules pooled (epochs {', '.join(schedules)}): not one row")
    cells = {}
    for column, metric in paper.COLUMNS:
        values = [
            r.data.metrics[f"{prefix}/{metric}"] for r in finished.values() if f"{prefix}/{metric}" in r.data.metrics
        ]
        cells[column] = Cell(values, row.paper.get(column))
    per_class = {}
    for group, keys in (("action", ACTION_KEYS), ("explanation", EXPLANATION_KEYS)):
        for key in keys:
            metric = f"{prefix}/{group}_f1_{key}"
            per_class[key] = Cell([r.data.metrics[metric] for r in finished.values() if metric in r.data.metrics], None)
    monitors = {r.data.tags.get(MONITOR_TAG, DEFAULT_MONITOR.metric) for r in finished.values()}
    monitor = monitors.pop() if len(monitors) == 1 else ""
    scores = {} if scores is None else scores
    for r in finished.values():
        if monitor and (r.info.run_id, monitor) not in scores:
            scores[r.info.run_id, monitor] = checkpoint_score(r, monitor)
    val = (
        Cell([v for r in finished.values() if (v := scores[r.info.run_id, monitor]) is not None], None)
        if monitor
        else None
    )
    return RowResult(row, sorted(finished, key=seed_key), cells, flags, per_class, val, monitor)


def checkpoint_score(run, monitor: str) -> float | None:
    """The best value ``run`` logged of ``monitor`` (lowest for a loss): its checkpoint's score on val
    (for a run that scored another run's checkpoint, a sealed test, that run's)."""
    trained = run.data.tags.get(CHECKPOINT_RUN_TAG) or run.info.run_id
    history = [m.value for m in tracking.client().get_metric_history(trained, monitor)]
    if not history:
        return None
    return Monitor(monitor).best(history)


def grounding_results(
    runs: list, rows: list[paper.Row], columns: tuple[tuple[str, str], ...] = GROUNDING_COLUMNS
) -> list[tuple[paper.Row, int, dict[str, Cell]]]:
    """Per row (each ablation once, where and as it first appears in ``rows``) with any finished run
    that logged one of ``columns``' metrics (grounding or ECE by default): (row, finished seeds,
    {column: Cell})."""
    first: dict[str, paper.Row] = {}
    for r in rows:
        first.setdefault(r.ablation, r)
    out = []
    for row in first.values():
        finished = {}
        for r in sorted(
            (r for r in runs if r.data.tags.get(ABLATION_TAG) == row.ablation and is_done(r)),
            key=lambda r: r.info.start_time or 0,
            reverse=True,
        ):
            finished.setdefault(run_seed(r), r)
        cells = {
            c: Cell([r.data.metrics[m] for r in finished.values() if m in r.data.metrics], None) for c, m in columns
        }
        if any(cell.values for cell in cells.values()):
            out.append((row, len(finished), cells))
    return out
