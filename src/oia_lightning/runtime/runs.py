"""The ablation suite's runs as the suite writes them and the report reads them.

A suite's training run carries ``suite``, ``ablation`` and the seed (``oia.seed``; older runs
``seed``, read as well); the report's summary run ``oia.kind = summary`` (the names:
:mod:`oia_lightning.runtime.tags`). Both :mod:`oia_lightning.experiments.ablations` and
:mod:`oia_lightning.experiments.report` find their runs here, so neither imports the other for them.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from oia_lightning.runtime import tracking
from oia_lightning.runtime.checkpoints import BEST, LAST, run_checkpoint
from oia_lightning.runtime.tags import (
    ABLATION_TAG,
    FIT_DONE_TAG,
    KIND_TAG,
    LEGACY_SEED_TAG,
    SEED_TAG,
    SUITE_TAG,
    SUMMARY,
    TEST_SPLIT_TAG,
)

DONE_METRIC = "test/action_mf1"


def run_tags(suite: str, ablation: str, seed: int) -> dict[str, str]:
    return {SUITE_TAG: suite, ABLATION_TAG: ablation, SEED_TAG: str(seed)}


def run_seed(run) -> str:
    """The seed of a suite's ``run`` ("?" for none): its ``seed`` tag where an older suite wrote one
    (that suite's seed, whatever the run's ``--seed_everything``), else ``oia.seed``."""
    tags = run.data.tags
    return tags.get(LEGACY_SEED_TAG) or tags.get(SEED_TAG) or "?"


def search(experiment: str, filter_string: str = "") -> list:
    """All active runs of ``experiment`` matching ``filter_string``, newest first ([] if no experiment)."""
    return tracking.search_runs(experiment, filter_string)


def test_split(run) -> str:
    """The split ``run`` was tested on (``test`` unless tagged otherwise)."""
    return run.data.tags.get(TEST_SPLIT_TAG) or "test"


def find_runs(
    experiment: str, suite: str, ablation: str | None = None, seed: int | None = None, split: str = "test"
) -> list:
    """The active runs of ``suite`` (optionally one ablation / seed) tested on ``split``, newest
    first: its training runs for ``test``, the runs that scored their checkpoints for ``sealed``."""
    clauses = [f"tags.{SUITE_TAG} = '{suite}'"]
    if ablation is not None:
        clauses.append(f"tags.{ABLATION_TAG} = '{ablation}'")
    found = search(experiment, " and ".join(clauses))
    # The seed compared here, not in the filter: a run may carry it under either tag.
    return [
        r
        for r in found
        if r.data.tags.get(KIND_TAG) != SUMMARY
        and test_split(r) == split
        and (seed is None or run_seed(r) == str(seed))
    ]


def is_done(run) -> bool:
    return run.info.status == "FINISHED" and DONE_METRIC in run.data.metrics


@dataclass
class Plan:
    """What to do for one (ablation, seed): ``skip``, ``test``, ``resume`` or ``new``."""

    action: str
    run_id: str | None = None
    checkpoint: Path | None = None
    stale: list[str] = field(default_factory=list)  # dead runs without a checkpoint, to delete
    duplicates: list[str] = field(default_factory=list)  # other resumable runs left alone


def plan_run(runs: list) -> Plan:
    """Decide from the runs of one (ablation, seed), newest first (see the module docstring)."""
    done = [r for r in runs if is_done(r)]
    if done:
        return Plan("skip", done[0].info.run_id, duplicates=[r.info.run_id for r in runs if r is not done[0]])
    resumable = []
    stale = []
    for r in runs:
        tested, last = run_checkpoint(r.info.run_id, BEST, fallback=LAST), run_checkpoint(r.info.run_id, LAST)
        if r.data.tags.get(FIT_DONE_TAG) == "true" and tested.is_file():
            resumable.append(Plan("test", r.info.run_id, tested))
        elif last.is_file():
            resumable.append(Plan("resume", r.info.run_id, last))
        else:
            stale.append(r.info.run_id)
    if resumable:
        chosen = resumable[0]
        chosen.stale = stale
        chosen.duplicates = [p.run_id for p in resumable[1:]]
        return chosen
    return Plan("new", stale=stale)
