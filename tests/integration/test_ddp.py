"""Lightning's DDP on CPU (gloo): two processes train into one MLflow run, both read the feature
cache, validate/test score every sample exactly once (the same F1s, loss, test ECE and grounding
score as one process on the same checkpoint, on splits of odd size), ``hard: true`` trains, and a
non-finite loss on one rank stops every rank with the step named."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from tiny import CONFIGS, TINY_DATA, TINY_DETECTOR, synthetic_root

from oia_lightning.cli import cli_main
from oia_lightning.data import features
from oia_lightning.experiments import cache
from oia_lightning.runtime import tracking

pytestmark = pytest.mark.slow  # a few minutes: every command starts three Python processes

DDP = ["--trainer.strategy", "ddp", "--trainer.devices", "2", "--trainer.accelerator", "cpu"]
# A random ResNet-50 detector: features of ordinary size that follow the image (a random
# MobileNet's are ~1e-7 and nearly the same for every image, so they cannot show a sample paired
# with another's labels).
IMAGE_DEPENDENT_DETECTOR = [
    "--model.backbone.init_args.architecture",
    "fasterrcnn_resnet50_fpn",
    "--model.backbone.init_args.weights",
    "null",
    "--model.backbone.init_args.max_objects",
    "12",
]
TESTS = Path(__file__).resolve().parents[1] / "support"


def _oia(args: list[str], cwd, expect_ok: bool = True, timeout: int = 900) -> subprocess.CompletedProcess:
    """`python -m oia_lightning.cli ARGS` in a fresh process (DDP relaunches that command per rank)."""
    env = {
        k: v for k, v in os.environ.items() if k not in (tracking.RUN_ID_ENV, "LOCAL_RANK", "NODE_RANK", "WORLD_SIZE")
    }
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(TESTS), env.get("PYTHONPATH")]))  # cli_helpers
    proc = subprocess.run(
        [sys.executable, "-m", "oia_lightning.cli", *args],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    if expect_ok:
        assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-6000:]
    return proc


def _runs(experiment: str) -> list:
    c = tracking.client()
    exp = c.get_experiment_by_name(experiment)
    return [] if exp is None else c.search_runs([exp.experiment_id], order_by=["attributes.start_time ASC"])


def _stage_metrics(metrics: dict, stage: str) -> dict[str, float]:
    return {k: float(v) for k, v in metrics.items() if k.startswith(f"{stage}/")}


@pytest.fixture(scope="module")
def odd_root(tmp_path_factory) -> Path:
    """12 train, 7 val and 9 test images (with the confused ones kept): no split divides by 2."""
    return synthetic_root(tmp_path_factory.mktemp("odd"), 12, 7, 9)


@pytest.fixture(scope="module")
def ddp_args(odd_root, mlflow_store, tmp_path_factory) -> list[str]:
    args = [
        "--config",
        str(CONFIGS / "demo/demo.yaml"),
        "--data.root",
        str(odd_root),
        *TINY_DATA,
        *IMAGE_DEPENDENT_DETECTOR,
        "--data.keep_confused",
        "true",
        "--model.selector.init_args.hard",
        "true",
    ]
    cwd = os.getcwd()
    os.chdir(tmp_path_factory.mktemp("cache"))
    try:
        folder = cache.ensure_cache(args, out=str(tmp_path_factory.mktemp("features") / "c"), progress=False)
    finally:
        os.chdir(cwd)
    # The features follow the image: two val images' global maps differ well beyond float16's precision.
    split = features.FeatureCache(folder).split("val")
    assert len(split) == 7
    a, b = (split.item(name)["features"]["global_features"].float() for name in list(split.index)[:2])
    assert (a - b).abs().max() > 0.05 * a.abs().max()
    return [*args, "--data.features", str(folder)]


def test_two_processes_score_every_sample_once(ddp_args, in_tmp_cwd):
    experiment = "ddp-test"
    args = [*ddp_args, "--experiment", experiment]

    # Training on two processes (the hard selector, whose score network no loss reaches): one run,
    # finished, with the epoch's validation metrics.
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
    assert set(one_val) == set(ddp_val) and "val/loss" in one_val
    # Test: the same F1s and loss as val, and the calibration, grounding and objects-removed scores beside them.
    beside = (
        "test/ece_",
        "test/grounding_",
        "test/objects_",
        "test/object_",
        "test/counterfactual/",
        "test/condition/",
    )
    quality = {k for k in one_test if k.startswith(beside)}
    assert {"test/ece_all", "test/ece_explanations", "test/grounding_count", "test/grounding_all_count"} <= quality
    assert {"test/objects_kept", "test/objects_removed/object_explanation_mf1"} <= quality
    assert {
        "test/counterfactual/flip_accuracy",
        "test/counterfactual/pairs",
        "test/grounding_deletion_count",
    } <= quality
    assert {k.replace("test/", "val/", 1) for k in set(one_test) - quality} == set(one_val)
    assert len({round(v, 4) for v in one_test.values()}) > 3  # real numbers, not all zeros
    # Every F1 and the loss: each sample once, the padding nowhere, a short batch weighed by its samples.
    assert ddp_val == pytest.approx(one_val, abs=1e-5)

    before = len(_runs(experiment))
    _oia(["test", *common, *DDP], in_tmp_cwd)
    runs = _runs(experiment)
    assert len(runs) == before + 1  # one run for the two processes
    ddp_test = _stage_metrics(runs[-1].data.metrics, "test")
    assert set(ddp_test) == set(one_test) and "test/loss" in one_test
    # The ECE too: every rank's share gathered, the padding dropped.
    assert ddp_test == pytest.approx(one_test, abs=1e-5)


def test_a_non_finite_loss_on_one_rank_stops_both(ddp_args, in_tmp_cwd):
    args = [
        *ddp_args,
        "--experiment",
        "ddp-nan",
        *DDP,
        "--trainer.max_epochs",
        "2",
        "--trainer.callbacks+=cli_helpers.PoisonLossAt",
        "--trainer.callbacks.step",
        "2",
        "--trainer.callbacks.rank",
        "1",
    ]
    proc = _oia(["fit", *args], in_tmp_cwd, expect_ok=False, timeout=600)  # a hang would time out
    assert proc.returncode == 1, proc.stderr[-4000:]
    assert "error: The training loss became nan at step 2 on rank 1" in proc.stderr, proc.stderr[-4000:]
    (run,) = _runs("ddp-nan")
    assert run.info.status == "FAILED"


@pytest.mark.slow  # a minute: two processes started by torchrun
def test_torchrun_starts_one_run_of_two_cpu_processes_on_a_new_store(tiny_root, tmp_path):
    """As SLURM's srun or torchrun start a multi-node run: every rank at once, each told its RANK,
    WORLD_SIZE and the master's address; only rank 0 makes the MLflow run, the new store made once."""
    store = f"sqlite:///{tmp_path / 'new.db'}"
    env = {
        k: v for k, v in os.environ.items() if k not in (tracking.RUN_ID_ENV, "LOCAL_RANK", "NODE_RANK", "WORLD_SIZE")
    }
    env.update(MLFLOW_TRACKING_URI=store, PYTHONPATH=os.pathsep.join(filter(None, [str(TESTS), env.get("PYTHONPATH")])))
    torchrun = Path(sys.executable).with_name("torchrun")
    args = ["--config", str(CONFIGS / "demo/demo.yaml"), "--data.root", str(tiny_root), *TINY_DATA, *TINY_DETECTOR]
    args += [*DDP, "--trainer.max_epochs", "1", "--experiment", "torchrun-test"]
    proc = subprocess.run(
        [str(torchrun), "--nproc_per_node", "2", "--master_port", "29541", "-m", "oia_lightning.cli", "fit", *args],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert proc.returncode == 0, proc.stderr[-4000:]
    import mlflow

    c = mlflow.MlflowClient(store)
    (run,) = c.search_runs([c.get_experiment_by_name("torchrun-test").experiment_id])
    assert run.info.status == "FINISHED" and "val/action_mf1" in run.data.metrics
