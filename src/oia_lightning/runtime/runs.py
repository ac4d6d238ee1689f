"""The MLflow tags and lookups that the ablation suite writes and the report reads.

A suite's training run carries ``suite``, ``ablation`` and ``seed``; the report's summary run
``oia.kind = summary``. Both :mod:`oia_lightning.experiments.ablations` and :mod:`oia_lightning.experiments.report` find
their runs here, so neither imports the other for them.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from oia_lightning.runtime import tracking

SUITE_TAG = "suite"
ABLATION_TAG = "ablation"
SEED_TAG = "seed"
KIND_TAG = "oia.kind"  # "summary" on the report's run
FIT_DONE_TAG = "oia.fit_done"
MONITOR_TAG = "checkpoint_monitor"
EPOCHS_TAG = "oia.epochs"  # the schedule a suite's run trained on (trainer.max_epochs)
DATA_TAG = "data"  # "synthetic" on runs of the synthetic scenes
DETECTOR_TAG = "detector"  # the detector weights of a detector config (file name and sha256 prefix)
# On a run that tests: the split it scored ("test", or "sealed" for a final table: a run of its own
# beside the training run, whose checkpoint it names with ``oia.checkpoint_run``). No tag: "test".
TEST_SPLIT_TAG = "oia.test_split"
CHECKPOINT_RUN_TAG = "oia.checkpoint_run"
DONE_METRIC = "test/action_mf1"
DEFAULT_EXPERIMENT = "oia-ablations"


def run_tags(suite: str, ablation: str, seed: int) -> dict[str, str]:
    return {SUITE_TAG: suite, ABLATION_TAG: ablation, SEED_TAG: str(seed)}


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
    if seed is not None:
        clauses.append(f"tags.{SEED_TAG} = '{seed}'")
    found = search(experiment, " and ".join(clauses))
    return [r for r in found if r.data.tags.get(KIND_TAG) != "summary" and test_split(r) == split]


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
        ckpt = tracking.checkpoint_dir(r.info.run_id)
        best, last = ckpt / "best.ckpt", ckpt / "last.ckpt"
        if r.data.tags.get(FIT_DONE_TAG) == "true" and (best.is_file() or last.is_file()):
            resumable.append(Plan("test", r.info.run_id, best if best.is_file() else last))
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
