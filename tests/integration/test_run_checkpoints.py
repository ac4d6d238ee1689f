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


def test_a_run_recorded_under_a_config_s_former_path_is_the_same_run(mlflow_store, tmp_path):
    """A run made before ``configs/top10.yaml`` moved to ``configs/paper/top10.yaml`` (its config tag
    the old path) is found by the moved config's identity, as ``--ckpt_path last|best`` looks it up."""
    from oia_lightning.runtime import paths
    from oia_lightning.runtime.tags import SUBCOMMAND_TAG

    configs = paths.configs_dir()
    now = tracking.run_identity([str(configs / "paper" / "top10.yaml")], str(tmp_path), 7)
    before = {**now, tracking.CONFIG_TAG: str(configs.resolve() / "top10.yaml")}
    experiment = f"moved-{uuid.uuid4().hex[:8]}"
    old = tracking.create_run(experiment, "top10-s7", {**before, SUBCOMMAND_TAG: "fit"})
    other = {**now, tracking.CONFIG_TAG: str(configs.resolve() / "top5.yaml")}
    tracking.create_run(experiment, "top5-s7", {**other, SUBCOMMAND_TAG: "fit"})
    assert [r.info.run_id for r in tracking.matching_runs(experiment, now)] == [old]
