"""`make ablations` as a user runs it, on synthetic scenes outside `data/` (slow: every row of
every table trains one batch in its own processes; CI runs it)."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
from pathlib import Path

import pytest
from tiny import synthetic_root

from oia_lightning.experiments import paper

REPO = Path(__file__).resolve().parents[2]
ONE_BATCH = (
    "--trainer.limit_train_batches 1 --trainer.limit_val_batches 1 --trainer.limit_test_batches 1 "
    "--data.batch_size 4 --data.num_workers 0"
)


def _make(cwd: Path, store: str, *args: str) -> subprocess.CompletedProcess:
    """`make ablations ...` with the repository's Makefile and .venv, from ``cwd`` (where the suite
    writes its cache, logs, lock and report), into the tracking store ``store``."""
    env = {**os.environ, "MLFLOW_TRACKING_URI": store}
    env.pop("MAKEFLAGS", None)
    cmd = [
        "make",
        "--no-print-directory",
        "-f",
        str(REPO / "Makefile"),
        f"VENV={REPO / '.venv'}",
        "ablations",
        "SEEDS=0",
        "EPOCHS=1",
        "JOBS=2",
        f"EXTRA={ONE_BATCH}",
        *args,
    ]
    return subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=1800)


def _work(tmp_path: Path) -> Path:
    """An empty working folder holding what the Makefile reads from the cwd (the suite finds the
    project's configs from any folder)."""
    work = tmp_path / "work"
    work.mkdir()
    (work / "pyproject.toml").symlink_to(REPO / "pyproject.toml")
    return work


def _runs(store: str) -> int:
    import mlflow

    client = mlflow.MlflowClient(store)
    return sum(len(client.search_runs([e.experiment_id], max_results=1000)) for e in client.search_experiments())


def _report_rows(path: Path) -> dict[str, str]:
    """ablation -> its `n` column in the report's first (threshold 0.5) tables."""
    rows = {}
    for line in path.read_text().splitlines():
        m = re.match(r"\| .* \(`([^`]+)`\) \| (\S+)", line)
        if m and m.group(1) not in rows:
            rows[m.group(1)] = m.group(2)
    return rows


@pytest.mark.slow
def test_make_ablations_on_scenes_outside_data(tmp_path):
    work = _work(tmp_path)
    scenes = synthetic_root(tmp_path / "scenes", 8, 4, 4)
    store = f"sqlite:///{tmp_path / 'mlflow.db'}"

    first = _make(work, store, f"DATA_ROOT={scenes}")
    log = first.stdout + first.stderr
    assert first.returncode == 0, log[-4000:]
    every = paper.ablations()
    assert f"{len(every)}/{len(every)} runs ok" in log  # the oracle rows too: boxes from the scenes' own labels
    rows = _report_rows(work / "outputs" / "ablations-main.md")
    assert set(rows) == set(every) and all(n == "1" for n in rows.values()), rows
    runs = _runs(store)

    again = _make(work, store, f"DATA_ROOT={scenes}")
    assert again.returncode == 0, (again.stdout + again.stderr)[-4000:]
    assert _runs(store) == runs  # every run skipped, the report's summary run reused
    assert (again.stdout + again.stderr).count(" skip: ok ") == len(every)


@pytest.mark.slow
def test_make_ablations_skips_oracle_rows_without_box_labels_and_runs_the_rest_as_submitit_jobs(tmp_path):
    work = _work(tmp_path)
    scenes = synthetic_root(tmp_path / "scenes", 8, 4, 4)
    shutil.rmtree(scenes / "labels" / "det_20")  # as BDD-OIA is released: no boxes
    store = f"sqlite:///{tmp_path / 'mlflow.db'}"
    done = _make(work, store, f"DATA_ROOT={scenes}", "TABLES=7", "LAUNCHER=submitit-local")  # each run a submitit job
    log = done.stdout + done.stderr
    assert done.returncode == 0, log[-4000:]
    assert log.count("submitted as local job") == 5 and list(work.rglob("submitit/*_result.pkl"))
    table7 = paper.ablations((7,))
    oracle = [a for a in table7 if a.endswith("_oracle")]
    detected = len(table7) - len(oracle)
    assert f"Oracle rows skipped ({', '.join(oracle)})" in log and f"{detected}/{detected} runs ok" in log
    rows = _report_rows(work / "outputs" / "ablations-main.md")
    assert rows["top10"] == "1" and rows["query_head"] == "1" and rows["top10_oracle"].startswith("0")
    assert all(rows[a].startswith("0") for a in oracle) and detected == 5


def test_make_ablations_passes_the_launcher_and_its_options_through():
    cmd = ["make", "-n", "--no-print-directory", "-f", str(REPO / "Makefile"), f"VENV={REPO / '.venv'}", "ablations"]
    cmd += ["LAUNCHER=slurm", "PARTITION=gpu", "GPUS=2", "TIMEOUT_MIN=90", "DATA_ROOT=/data/bdd-oia"]
    env = {k: v for k, v in os.environ.items() if k != "MAKEFLAGS"}
    out = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=60).stdout
    line = next(x for x in out.splitlines() if "oia_lightning.experiments.ablations" in x or "--launcher" in x)
    command = " ".join(out.replace("\\", " ").split())  # make -n keeps the recipe's line continuations
    assert "--launcher slurm --partition gpu --gpus-per-job 2 --timeout-min 90" in command, line
    from oia_lightning.experiments.ablations import parse_args

    args = parse_args(["--launcher", "submitit-local", "--timeout-min", "5"])
    assert (args.launcher, args.timeout_min, args.partition) == ("submitit-local", 5, None)


def test_make_paper_passes_every_setting_through():
    cmd = ["make", "-n", "--no-print-directory", "-f", str(REPO / "Makefile"), f"VENV={REPO / '.venv'}", "paper"]
    cmd += ["DATA_ROOT=/d/oia", "BDD100K_ROOT=/d/bdd", "SUITE=mine", "DETECTOR_CONFIG=c.yaml", "DEVICES=2"]
    cmd += ["STRATEGY=ddp", "PRECISION=bf16-mixed", "LAUNCHER=slurm", "EXTRA=--data.batch_size 4"]
    env = {k: v for k, v in os.environ.items() if k != "MAKEFLAGS"}
    out = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=60).stdout
    command = " ".join(out.replace("\\", " ").split()).split("oia_lightning.experiments.pipeline", 1)[1]
    from oia_lightning.experiments import pipeline

    plan = pipeline.make_plan(pipeline.build_parser().parse_args(command.split()))
    assert plan.suite == "mine" and plan.detector_config == "c.yaml"
    assert plan.trainer == ("--trainer.devices", "2", "--trainer.strategy", "ddp", "--trainer.precision", "bf16-mixed")
    assert plan.launch == ("--launcher", "slurm") and plan.extra == ("--data.batch_size", "4")
