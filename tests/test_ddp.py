"""Lightning's DDP on CPU (gloo): two processes train into one MLflow run, both read the feature
cache, and validate/test give the same metrics as one process on the same checkpoint and data."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
import torch
from conftest import CONFIGS, TINY_DATA, TINY_DETECTOR

from oia_lightning import cache, tracking
from oia_lightning.cli import cli_main

pytestmark = pytest.mark.slow  # ~1-2 minutes: every command starts three Python processes

DDP = ["--trainer.strategy", "ddp", "--trainer.devices", "2", "--trainer.accelerator", "cpu"]


def _oia(args: list[str], cwd) -> None:
    """`python -m oia_lightning.cli ARGS` in a fresh process (DDP relaunches that command per rank)."""
    env = {k: v for k, v in os.environ.items() if k not in (tracking.RUN_ID_ENV, "LOCAL_RANK", "NODE_RANK", "WORLD_SIZE")}
    proc = subprocess.run([sys.executable, "-m", "oia_lightning.cli", *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-6000:]


def _runs(experiment: str) -> list:
    c = tracking.client()
    exp = c.get_experiment_by_name(experiment)
    return [] if exp is None else c.search_runs([exp.experiment_id], order_by=["attributes.start_time ASC"])


def _stage_metrics(metrics: dict, stage: str) -> dict[str, float]:
    return {k: float(v) for k, v in metrics.items() if k.startswith(f"{stage}/")}


def test_two_processes_one_run_same_metrics(tiny_root, mlflow_store, in_tmp_cwd):
    experiment = "ddp-test"
    # keep_confused: 12/6/6 samples, so every split divides evenly between the two ranks
    args = ["--config", str(CONFIGS / "demo.yaml"), "--data.root", str(tiny_root), *TINY_DATA, *TINY_DETECTOR,
            "--data.keep_confused", "true", "--experiment", experiment]
    folder = cache.ensure_cache(args, progress=False)
    args += ["--data.features", str(folder)]

    # Training on two processes: one run, finished, with the epoch's validation metrics.
    _oia(["fit", *args, *DDP, "--trainer.max_epochs", "1"], in_tmp_cwd)
    runs = _runs(experiment)
    assert len(runs) == 1, [r.info.run_id for r in runs]
    fit_run = runs[0]
    assert fit_run.info.status == "FINISHED"
    ckpt = tracking.checkpoint_dir(fit_run.info.run_id) / "last.ckpt"
    assert ckpt.is_file()
    ddp_val = _stage_metrics(fit_run.data.metrics, "val")
    assert "val/action_mf1" in ddp_val and "train/loss" in fit_run.data.metrics

    # The same checkpoint, without its run id, so that every command below makes its own run.
    state = torch.load(ckpt, map_location="cpu", weights_only=True)
    state.pop(tracking.RUN_ID_KEY, None)
    torch.save(state, in_tmp_cwd / "model.ckpt")
    common = [*args, "--ckpt_path", str(in_tmp_cwd / "model.ckpt")]

    one_val = _stage_metrics(dict(cli_main(["validate", *common]).trainer.callback_metrics), "val")
    one_test = _stage_metrics(dict(cli_main(["test", *common]).trainer.callback_metrics), "test")
    assert set(one_val) == set(ddp_val) and len(one_test) == len(one_val)
    assert len({round(v, 4) for v in one_test.values()}) > 3  # real numbers, not all zeros
    assert ddp_val == pytest.approx(one_val, abs=1e-5)

    before = len(_runs(experiment))
    _oia(["test", *common, *DDP], in_tmp_cwd)
    runs = _runs(experiment)
    assert len(runs) == before + 1  # one run for the two processes
    ddp_test = _stage_metrics(runs[-1].data.metrics, "test")
    assert ddp_test == pytest.approx(one_test, abs=1e-5)
