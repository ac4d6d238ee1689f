"""What a person reads in the MLflow UI: run names, the experiment's kind, the dataset input, the
source, and the short `row.*` parameters that tell the rows of the paper's tables apart."""

from __future__ import annotations

import json
import subprocess
import uuid

import pytest
import torch
from tiny import CONFIGS, TINY_DATA, TINY_DETECTOR

from oia_lightning.cli import cli_main, load_config
from oia_lightning.experiments import paper
from oia_lightning.runtime import mlflow_logging, tracking
from oia_lightning.runtime.params import row_params


def _rows() -> dict[str, dict[str, str]]:
    configs = {a: load_config(paper.config_path(a, CONFIGS)) for a in paper.ablations()}
    return {a: row_params(c["model"], c.get("data")) for a, c in configs.items()}


def test_row_params_tell_every_row_apart():
    rows = _rows()
    # Every ablation differs from every other in its row.* parameters...
    seen: dict[tuple, str] = {}
    for ablation, params in rows.items():
        key = tuple(sorted(params.items()))
        assert key not in seen, f"{ablation} and {seen.get(key)} log the same row parameters {params}"
        seen[key] = ablation
    # ... by what the paper's row names.
    assert rows["top10"] == {
        "row.backbone": "fasterrcnn_resnet50_fpn",
        "row.objects": "detector",
        "row.global": "yes",
        "row.selector": "TopK",
        "row.k": "10",
        "row.head": "OIA",
        "row.geometry": "no",
        "row.scene_branch": "no",
        "row.actions": "multi-label",
        "row.lambda": "1",
        "row.balance": "0",
        "row.adjustment": "0",
        "row.corruption_augment": "0",
    }
    assert rows["top5"]["row.k"] == "5" and rows["random10"]["row.selector"] == "Random"
    assert [rows[f"lambda_{x}"]["row.lambda"] for x in ("0", "0.01", "0.1", "inf")] == ["0", "0.01", "0.1", "inf"]
    assert rows["local_only"]["row.global"] == "no" and rows["local_only"]["row.selector"] == "Random"
    assert rows["global_only"]["row.objects"] == "none" and rows["global_only"]["row.head"] == "Global"
    assert (
        rows["baseline_resnet101"]["row.backbone"] == "resnet101"
        and rows["baseline_resnet101"]["row.selector"] == "none"
    )
    assert rows["local_selector"]["row.selector"] == "Local" and rows["single_action"]["row.actions"] == "softmax"
    assert rows["top10_oracle"]["row.objects"] == "labels" and rows["top10_geometry"]["row.geometry"] == "yes"
    assert rows["top10_layout"]["row.head"] == "LayoutOIA" and rows["query_head"]["row.head"] == "LabelQuery"
    assert (
        rows["top10_branch"]["row.scene_branch"] == "plain" and rows["top10_layout_branch"]["row.head"] == "LayoutOIA"
    )
    assert rows["top10_layout_resnet"]["row.scene_branch"] == "ResNet"
    assert rows["top10_layout_resnet"]["row.head"] == "LayoutOIA+readout"
    assert rows["top10_layout_resnet_drop"]["row.head"] == "LayoutOIA+readout (alone 0.5)"
    assert rows["top10_layout_resnet_residual"]["row.head"] == "LayoutOIA+readout (alone 0.5) residual"
    assert rows["top10_layout_resnet_drop_oracle"]["row.objects"] == "labels"
    assert rows["top10_layout_resnet_balanced"]["row.balance"] == "0.5"
    assert rows["baseline_resnet101_balanced"]["row.balance"] == "0.5"
    assert rows["top10_layout_resnet_adjusted"]["row.adjustment"] == "0.75"
    assert rows["object_tokens_augmented"]["row.corruption_augment"] == "0.5"
    # The same names for every config, so the compare view lines them up.
    assert len({tuple(p) for p in rows.values()}) == 1
    # A detector config has no table row.
    assert row_params(load_config(CONFIGS / "detector" / "demo.yaml")["model"]) == {}


def test_dataset_digest_follows_the_label_files(tiny_root, tmp_path):
    import shutil

    from oia_lightning.data.datamodule import OIADataModule

    record = mlflow_logging.describe_dataset(OIADataModule(str(tiny_root)))
    assert record.name == tiny_root.name and record.sizes == {
        "train": 11,
        "val": 6,
        "test": 6,
    }  # one confused train sample dropped
    assert len(record.label_files) == 6  # actions and reasons of three splits
    copy = tmp_path / tiny_root.name
    shutil.copytree(tiny_root, copy)
    assert mlflow_logging.describe_dataset(OIADataModule(str(copy))).digest == record.digest  # content, not place
    reasons = copy / "test_25k_images_reasons.json"
    reasons.write_text(reasons.read_text().replace("1", "0", 1))
    assert mlflow_logging.describe_dataset(OIADataModule(str(copy))).digest != record.digest


def test_an_existing_experiment_becomes_a_training_experiment(mlflow_store):
    c = tracking.client()
    name = f"old-{uuid.uuid4().hex[:8]}"
    exp_id = c.create_experiment(name)  # as an earlier version, or another tool, made it
    assert tracking.EXPERIMENT_KIND_TAG not in c.get_experiment(exp_id).tags
    assert tracking.get_or_create_experiment(name) == exp_id
    assert c.get_experiment(exp_id).tags[tracking.EXPERIMENT_KIND_TAG] == tracking.MODEL_TRAINING


@pytest.mark.slow  # seconds: the CLI end to end
def test_a_run_is_named_typed_sourced_and_has_its_dataset(tiny_root, mlflow_store, in_tmp_cwd):
    experiment = f"ui-{uuid.uuid4().hex[:8]}"
    config = in_tmp_cwd / "named.yaml"
    config.write_text(f"base: {CONFIGS / 'demo/demo.yaml'}\nexperiment: {experiment}\n")
    base = [
        "--config",
        str(config),
        "--data.root",
        str(tiny_root),
        *TINY_DATA,
        *TINY_DETECTOR,
        "--seed_everything",
        "3",
    ]
    fit = cli_main(["fit", *base, "--trainer.max_epochs", "1", "--trainer.max_steps", "1"])
    run_id = fit.trainer.logger.run_id
    c = tracking.client()
    run = c.get_run(run_id)
    assert run.info.run_name == "named-s3"
    assert c.get_experiment(run.info.experiment_id).tags[tracking.EXPERIMENT_KIND_TAG] == tracking.MODEL_TRAINING
    tags = run.data.tags
    assert tags["mlflow.source.name"] == "oia fit" and tags["mlflow.source.type"] == "LOCAL"
    assert len(tags.get("mlflow.source.git.commit", "")) == 40  # the code's checkout, from any folder
    assert (
        run.data.params["row.k"] == "10" and run.data.params["row.selector"] == "TopK"
    )  # demo.yaml: top10 at demo scale

    (dataset,) = run.inputs.dataset_inputs
    assert dataset.dataset.name == tiny_root.name
    assert json.loads(dataset.dataset.profile) == {"train samples": 11, "val samples": 6, "test samples": 6}
    assert json.loads(dataset.dataset.source) == {"uri": str(tiny_root.resolve())}
    assert {t.key: t.value for t in dataset.tags} == {"mlflow.data.context": "training"}

    # Testing the run's checkpoint logs into it: same name, the dataset not logged twice.
    cli_main(["test", *base, "--ckpt_path", "last", "--num_renders", "0"])
    run = c.get_run(run_id)
    assert run.info.run_name == "named-s3" and "test/action_mf1" in run.data.metrics
    assert len(run.inputs.dataset_inputs) == 1
    # A test of a checkpoint that belongs to no run of this store is a run of its own, named so.
    ckpt = torch.load(tracking.checkpoint_dir(run_id) / "last.ckpt", map_location="cpu", weights_only=True)
    del ckpt[tracking.RUN_ID_KEY]
    torch.save(ckpt, in_tmp_cwd / "downloaded.ckpt")
    tested = cli_main(["test", *base, "--ckpt_path", str(in_tmp_cwd / "downloaded.ckpt"), "--num_renders", "0"])
    new = c.get_run(tested.trainer.logger.run_id)
    assert new.info.run_id != run_id and new.info.run_name == "named-test-s3"
    assert {t.key: t.value for t in new.inputs.dataset_inputs[0].tags} == {"mlflow.data.context": "test"}


@pytest.mark.parametrize("seed, expected", [(0, "top10-s0"), (True, "top10"), (None, "top10")])
def test_run_name(seed, expected):
    assert tracking.run_name("top10", seed) == expected
    assert tracking.run_name("demo", 1, "detector") == "detector-demo-s1"
    assert tracking.run_name(None, 2, subcommand="validate") == "oia-validate-s2"
    # A suite's row keeps its whole name (the suite's and the CLI's runs are named alike).
    assert tracking.run_name("lambda_0.1", 0, subcommand="test") == "lambda_0.1-test-s0"
    assert tracking.run_name("demo", 0, "detector", "test") == "detector-demo-test-s0"


def test_two_runs_logging_one_dataset_at_once_both_get_it(tiny_root, mlflow_store, monkeypatch, capsys):
    """The store refuses the second of two simultaneous first inserts of a dataset (a unique
    constraint): the refused run retries, finds it, and logs it; a store that keeps refusing
    costs the run its dataset input only, said in one line."""
    from mlflow.exceptions import MlflowException
    from mlflow.tracking import MlflowClient

    from oia_lightning.data.datamodule import OIADataModule

    record = mlflow_logging.describe_dataset(OIADataModule(str(tiny_root)))
    experiment = f"ds-{uuid.uuid4().hex[:8]}"
    first, second = (tracking.create_run(experiment, None, {}) for _ in range(2))
    mlflow_logging.log_dataset(first, record, "fit")
    real = MlflowClient.log_inputs
    refusals = iter([True])  # the first call of the second run is refused, as when both inserted at once

    def racing(self, run_id, datasets=None, **kwargs):
        if next(refusals, False):
            raise MlflowException(
                "(sqlite3.IntegrityError) UNIQUE constraint failed: datasets.experiment_id, datasets.name"
            )
        return real(self, run_id, datasets=datasets, **kwargs)

    monkeypatch.setattr(MlflowClient, "log_inputs", racing)
    monkeypatch.setattr(mlflow_logging.time, "sleep", lambda s: None)
    mlflow_logging.log_dataset(second, record, "fit")
    c = tracking.client()
    assert [d.dataset.digest for d in c.get_run(second).inputs.dataset_inputs] == [record.digest]

    third = tracking.create_run(experiment, None, {})
    monkeypatch.setattr(MlflowClient, "log_inputs", lambda *a, **k: (_ for _ in ()).throw(MlflowException("locked")))
    mlflow_logging.log_dataset(third, record, "fit")  # no exception: the run goes on
    assert "dataset input of run" in capsys.readouterr().err and not c.get_run(third).inputs.dataset_inputs


def test_an_experiment_made_meanwhile_by_another_process_is_used(mlflow_store, monkeypatch):
    from mlflow.tracking import MlflowClient

    name = f"race-{uuid.uuid4().hex[:8]}"
    real_get = MlflowClient.get_experiment_by_name
    made = tracking.client().create_experiment(name)  # by the other process, just after our first look
    looks = []

    def look(self, n):
        looks.append(n)
        return None if len(looks) == 1 else real_get(self, n)

    monkeypatch.setattr(MlflowClient, "get_experiment_by_name", look)
    assert tracking.get_or_create_experiment(name) == made and len(looks) == 2


def test_git_dirty_says_whether_the_code_or_configs_differ_from_the_commit(tmp_path):
    repo = tmp_path / "repo"
    for name in ("src/pkg/a.py", "configs/a.yaml", "docs/a.md"):
        (repo / name).parent.mkdir(parents=True, exist_ok=True)
        (repo / name).write_text("x\n")

    def git(*args):
        subprocess.run(
            ["git", "-c", "user.name=t", "-c", "user.email=t@t", *args], cwd=repo, check=True, capture_output=True
        )

    git("init", "-q")
    git("add", ".")
    git("commit", "-qm", "x")
    inside = repo / "src" / "pkg"
    assert tracking.git_dirty(inside) is False
    (repo / "docs" / "a.md").write_text("changed\n")  # docs do not change what a run computes
    assert tracking.git_dirty(inside) is False
    (repo / "configs" / "a.yaml").write_text("changed\n")
    assert tracking.git_dirty(inside) is True
    git("checkout", "--", "configs")
    (repo / "src" / "pkg" / "new.py").write_text("y\n")  # a new module, not ignored
    assert tracking.git_dirty(inside) is True
    (tmp_path / "outside").mkdir()
    assert tracking.git_dirty(tmp_path / "outside") is None


def test_source_tags_record_whether_the_code_was_committed(monkeypatch):
    monkeypatch.setattr(tracking, "git_commit", lambda: "a" * 40)
    for dirty, tag in ((True, "true"), (False, "false")):
        monkeypatch.setattr(tracking, "git_dirty", lambda dirty=dirty: dirty)
        assert tracking.source_tags("oia fit")[tracking.GIT_DIRTY_TAG] == tag
    monkeypatch.setattr(tracking, "git_dirty", lambda: None)  # not a checkout: nothing said
    assert tracking.GIT_DIRTY_TAG not in tracking.source_tags("oia fit")
