"""A run's checkpoints are found in one place: ``best`` (by its monitor, lowest for a loss) or
``last``, with ``last`` standing in for a run that has no ``best``."""

from __future__ import annotations

import uuid

import pytest

from oia_lightning.runtime import runs, tracking
from oia_lightning.runtime.checkpoints import BEST, DEFAULT_MONITOR, LAST, Monitor, run_checkpoint
from oia_lightning.runtime.tags import FIT_DONE_TAG


def _run(files: tuple[str, ...], tags: dict[str, str] | None = None) -> str:
    run_id = tracking.create_run(f"ckpt-{uuid.uuid4().hex[:8]}", None, tags or {})
    folder = tracking.checkpoint_dir(run_id)
    folder.mkdir(parents=True, exist_ok=True)
    for name in files:
        (folder / name).write_bytes(b"")
    return run_id


def test_best_falls_back_to_last_only_when_asked(mlflow_store):
    both, last_only = _run(("best.ckpt", "last.ckpt")), _run(("last.ckpt",))
    folder = tracking.checkpoint_dir(last_only)
    assert run_checkpoint(both, BEST, fallback=LAST) == tracking.checkpoint_dir(both) / "best.ckpt"
    assert run_checkpoint(last_only, BEST, fallback=LAST) == folder / "last.ckpt"
    assert run_checkpoint(last_only, BEST) == folder / "best.ckpt"  # absent: its reader says so
    assert run_checkpoint(last_only, LAST) == folder / "last.ckpt"


def test_a_fitted_run_without_a_best_checkpoint_is_tested_on_its_last(mlflow_store):
    run_id = _run(("last.ckpt",), {**runs.run_tags("s", "top10", 0), FIT_DONE_TAG: "true"})
    run = tracking.client().get_run(run_id)
    plan = runs.plan_run([run])
    assert (plan.action, plan.run_id, plan.checkpoint.name) == ("test", run_id, "last.ckpt")


@pytest.mark.parametrize(
    "metric, mode, best", [("val/action_mf1", "max", 0.7), ("val/loss", "min", 0.3), ("train/loss", "min", 0.3)]
)
def test_a_monitor_s_mode_follows_its_metric(metric, mode, best):
    monitor = Monitor(metric)
    assert monitor.mode == mode and monitor.best([0.5, 0.3, 0.7]) == best
    assert DEFAULT_MONITOR == Monitor("val/action_mf1")
