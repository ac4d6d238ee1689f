"""The real entry point, in-process: every shipped config, resume into the same MLflow run,
refusal of a mismatched checkpoint, and clear errors for bad input."""

from __future__ import annotations

from pathlib import Path

import pytest
from tiny import CONFIGS, TINY_DATA, TINY_DETECTOR

from oia_lightning.cli import cli_main, main
from oia_lightning.runtime import tracking
from oia_lightning.runtime.tags import RESUMED_WITH_TAG

# Every model config, by its path under configs/ (the paper's, beyond it, oracle objects, the demo's).
SHIPPED = sorted(p.relative_to(CONFIGS).as_posix() for p in CONFIGS.glob("*/*.yaml") if p.parent.name != "detector")


def _tiny(config: str, root) -> list[str]:
    args = ["--config", str(CONFIGS / config), "--data.root", str(root), *TINY_DATA]
    name = Path(config).name
    if name.startswith("baseline"):
        return args + [
            "--model.backbone.init_args.architecture",
            "resnet18",
            "--model.backbone.init_args.weights",
            "null",
            "--model.backbone.init_args.input_size",
            "[64, 64]",
        ]
    if "oracle" in config:  # oracle objects: the tiny scenes' own boxes
        args += ["--model.backbone.init_args.object_labels", str(root)]
    if name.startswith("query_head"):  # every object: the tiny detector keeps at most 12
        args += ["--model.selector.init_args.k", "12"]
    return args + TINY_DETECTOR


def test_every_config_is_shipped():
    expected = {"top10", "top5", "random10", "local_only", "global_only", "baseline_resnet101", "local_selector"}
    expected |= {f"lambda_{x}" for x in ("0", "0.01", "0.1", "inf")}  # lambda = 1 is top10 itself
    assert {f"paper/{n}.yaml" for n in expected} | {"demo/demo.yaml"} <= set(SHIPPED)


# One config of each component kind in the fast set (the paper's model, the end-to-end baseline,
# label queries, the trainable scene branch, oracle objects); every other shipped config is slow.
FAST_CONFIGS = {
    "paper/top10.yaml",
    "paper/baseline_resnet101.yaml",
    "beyond/query_head.yaml",
    "beyond/layout_scene_branch.yaml",
    "oracle/top10_oracle.yaml",
}


@pytest.mark.parametrize(
    "config", [c if c in FAST_CONFIGS else pytest.param(c, marks=pytest.mark.slow) for c in SHIPPED]
)
def test_fast_dev_run_every_config(config, tiny_root, mlflow_store, in_tmp_cwd):
    cli = cli_main(["fit", *_tiny(config, tiny_root), "--trainer.fast_dev_run", "1"])
    assert cli.trainer.state.finished


def _history(run_id: str, key: str) -> list[tuple[int, float]]:
    return [(m.step, m.value) for m in tracking.client().get_metric_history(run_id, key)]


@pytest.mark.slow  # seconds: the CLI end to end
def test_fit_interrupt_resume_same_run(tiny_root, mlflow_store, in_tmp_cwd):
    config = in_tmp_cwd / "resume.yaml"
    config.write_text(f"base: {CONFIGS / 'demo/demo.yaml'}\nexperiment: resume-test\n")
    base = [
        "--config",
        str(config),
        "--data.root",
        str(tiny_root),
        *TINY_DATA,
        *TINY_DETECTOR,
        "--trainer.log_every_n_steps",
        "1",
    ]
    interrupted = base + [
        "--trainer.max_epochs",
        "3",
        "--trainer.callbacks+=cli_helpers.InterruptAt",
        "--trainer.callbacks.epoch",
        "1",
        "--trainer.callbacks.batch",
        "2",
    ]
    with pytest.raises(SystemExit):
        cli_main(["fit", *interrupted])
    (run,) = tracking.matching_runs("resume-test", tracking.run_identity([str(config)], str(tiny_root), 0))
    run_id = run.info.run_id
    assert run.info.status == "KILLED"
    assert [s for s, _ in _history(run_id, "val/action_mf1")] == [5]  # epoch 0 only (6 batches/epoch)

    cli = cli_main(["fit", *base, "--trainer.max_epochs", "3", "--ckpt_path", "last"])
    assert cli.trainer.current_epoch == 3
    # Resuming again with a larger budget continues the same run once more.
    cli_main(["fit", *base, "--trainer.max_epochs", "4", "--ckpt_path", "last"])
    run = tracking.client().get_run(run_id)
    assert run.info.status == "FINISHED" and run.info.run_name == "resume-s0"  # a resumed run keeps its name
    assert [
        r.info.run_id
        for r in tracking.matching_runs("resume-test", tracking.run_identity([str(config)], str(tiny_root), 0))
    ] == [run_id]
    for key in ("val/action_mf1", "train/loss", "val/explanation_f1_all"):
        steps = [s for s, _ in _history(run_id, key)]
        assert steps == [5, 11, 17, 23], (key, steps)  # one point per epoch, none lost or repeated
    # The step's loss at every log_every_n_steps (here 1): every step of the 4 epochs has a point;
    # the interrupted epoch's steps before the resume point are the only ones logged twice.
    steps = [s for s, _ in _history(run_id, "train/loss_step")]
    assert sorted(steps) == sorted([*range(24), 6, 7]), steps  # epoch 1's batches 0-1 ran twice
    # The learning rate too, once an epoch at the losses' steps (demo.yaml: Adam at 0.001).
    assert [k for k in tracking.client().get_run(run_id).data.metrics if k.startswith("lr/")] == ["lr/Adam"]
    assert [(s, round(v, 6)) for s, v in _history(run_id, "lr/Adam")] == [
        (5, 0.001),
        (11, 0.001),
        (17, 0.001),
        (23, 0.001),
    ]

    # The second resume changed max_epochs (3 -> 4): MLflow keeps the first value, a tag the new.
    run = tracking.client().get_run(run_id)
    assert (
        run.data.params["trainer.max_epochs"] == "3" and run.data.tags[f"{RESUMED_WITH_TAG}trainer.max_epochs"] == "4"
    )

    # test on the best checkpoint of that run logs into the same run
    cli_main(["test", *base, "--ckpt_path", "best"])
    assert "test/action_mf1" in tracking.client().get_run(run_id).data.metrics


def test_a_checkpoint_recording_the_heads_retired_label_counts_is_the_same_model():
    """Checkpoints from before the heads lost ``num_actions``/``num_explanations`` record them."""
    from oia_lightning.cli.checkpoints import architecture

    head = {"class_path": "oia_lightning.models.heads.OIAHead", "init_args": {"hidden": 256, "dropout": 0.2}}
    older = {"head": {**head, "init_args": {**head["init_args"], "num_actions": 4, "num_explanations": 21}}}
    assert architecture(older) == architecture({"head": head})


def test_a_checkpoint_from_before_an_argument_was_added_is_the_model_at_its_default():
    """A record saved before ``LayoutOIAHead`` took ``scene_logits`` lacks it: the model at the
    default (what it trained with); a record of another value is another model, named."""
    from oia_lightning.cli.checkpoints import architecture, describe_difference

    head = {"class_path": "oia_lightning.models.heads.LayoutOIAHead", "init_args": {"hidden": 256, "dropout": 0.2}}
    now = {"head": {**head, "init_args": {**head["init_args"], "scene_logits": False, "scene_logits_only": 0.0}}}
    assert architecture({"head": head}) == architecture(now)
    direct = {"head": {**head, "init_args": {**head["init_args"], "scene_logits": True}}}
    assert architecture({"head": head}) != architecture(direct)
    assert describe_difference(architecture({"head": head}), architecture(direct)) == (
        "head.scene_logits: checkpoint the default, config True"
    )
    branch = {
        "class_path": "oia_lightning.models.scene_branch.SceneBranch",
        "init_args": {"channels": [32, 64, 96, 128]},
    }
    assert architecture({"scene_branch": branch})["scene_branch"]["init_args"] == {}  # a tuple default, as a list


def _one_batch_fit(cwd, root, name: str):
    """The demo's model fitted on one batch into experiment ``<name>-test``: its arguments and CLI."""
    config = cwd / f"{name}.yaml"
    config.write_text(f"base: {CONFIGS / 'demo/demo.yaml'}\nexperiment: {name}-test\n")
    base = ["--config", str(config), "--data.root", str(root), *TINY_DATA, *TINY_DETECTOR]
    one = ["--trainer.max_epochs", "1", "--trainer.limit_train_batches", "1", "--trainer.limit_val_batches", "1"]
    return base, cli_main(["fit", *base, *one])


@pytest.mark.slow  # seconds: the CLI end to end
def test_checkpoint_of_another_model_is_refused(tiny_root, mlflow_store, in_tmp_cwd, capsys):
    base, _ = _one_batch_fit(in_tmp_cwd, tiny_root, "mismatch")
    with pytest.raises(SystemExit) as exit_info:
        main(["test", *base, "--model.selector.init_args.k", "3", "--ckpt_path", "last"])
    assert exit_info.value.code == 1
    err = capsys.readouterr().err
    assert "another model" in err and "selector.k" in err and "Traceback" not in err
    # The decision rule and the geometry module are part of the model too, named both ways.
    for flag, value, named in (
        ("--model.action_loss", "softmax", "action_loss: checkpoint bce, config softmax"),
        (
            "--model.geometry",
            "oia_lightning.models.geometry.ObjectGeometry",
            "geometry: checkpoint None, config oia_lightning.models.geometry.ObjectGeometry",
        ),
    ):
        with pytest.raises(SystemExit) as exit_info:
            main(["test", *base, flag, value, "--ckpt_path", "last"])
        err = capsys.readouterr().err
        assert exit_info.value.code == 1 and named in err and "Traceback" not in err, err[-2000:]

    # Another detector (here: a random one of another seed) is refused before any run is made,
    # both named; --allow_other_detector true says the user means it.
    runs_before = len(_runs("mismatch-test"))
    with pytest.raises(SystemExit) as exit_info:
        main(["test", *base, "--model.backbone.init_args.seed", "5", "--ckpt_path", "last"])
    err = capsys.readouterr().err
    assert exit_info.value.code == 1 and "Traceback" not in err
    assert "trained on" in err and "seed 0" in err and "seed 5" in err and "--allow_other_detector" in err
    assert len(_runs("mismatch-test")) == runs_before
    cli = cli_main(
        ["test", *base, "--model.backbone.init_args.seed", "5", "--ckpt_path", "last", "--allow_other_detector", "true"]
    )
    assert "test/action_mf1" in cli.trainer.callback_metrics


def _runs(experiment: str) -> list:
    exp = tracking.client().get_experiment_by_name(experiment)
    return tracking.client().search_runs([exp.experiment_id], order_by=["attributes.start_time ASC"])


@pytest.mark.slow  # seconds: the CLI end to end
def test_ckpt_alias_finds_the_one_run_of_the_experiment(tiny_root, mlflow_store, in_tmp_cwd, capsys):
    (in_tmp_cwd / "alias.yaml").write_text(f"base: {CONFIGS / 'demo/demo.yaml'}\nexperiment: alias-test\n")
    common = ["--data.root", str(tiny_root), *TINY_DATA, *TINY_DETECTOR]
    cli = cli_main(["fit", "--config", "alias.yaml", *common, "--trainer.max_epochs", "1"])
    fit_id = cli.trainer.logger.run_id
    history = _history(fit_id, "val/action_mf1")
    assert tracking.client().get_run(fit_id).info.status == "FINISHED" and len(history) == 1

    # `./alias.yaml` is the same file: validate finds the run, and scores into a run of its own.
    cli = cli_main(["validate", "--config", "./alias.yaml", *common, "--ckpt_path", "best"])
    validate_run = tracking.client().get_run(cli.trainer.logger.run_id)
    assert validate_run.info.run_id != fit_id and validate_run.data.tags["oia.checkpoint_run"] == fit_id
    assert "val/action_mf1" in validate_run.data.metrics
    # test logs into the training run; interrupted, it leaves that run's status as it was.
    with pytest.raises(SystemExit):
        cli_main(
            [
                "test",
                "--config",
                "./alias.yaml",
                *common,
                "--ckpt_path",
                "best",
                "--trainer.callbacks+=cli_helpers.InterruptTestAt",
                "--trainer.callbacks.batch",
                "1",
            ]
        )
    fit_run = tracking.client().get_run(fit_id)
    assert fit_run.info.status == "FINISHED" and _history(fit_id, "val/action_mf1") == history

    # Another seed is another experiment: nothing to resume, and the message says how to pick.
    with pytest.raises(SystemExit):
        main(["test", "--config", "alias.yaml", *common, "--seed_everything", "1", "--ckpt_path", "last"])
    err = capsys.readouterr().err
    assert "no training run of config" in err and "seed 1" in err and "run:<run id>" in err

    # A second training run of the same experiment: `best` is ambiguous, `run:<id>` picks one.
    second = cli_main(
        ["fit", "--config", "alias.yaml", *common, "--trainer.max_epochs", "1", "--trainer.max_steps", "1"]
    )
    with pytest.raises(SystemExit):
        main(["test", "--config", "alias.yaml", *common, "--ckpt_path", "best"])
    err = capsys.readouterr().err
    assert "2 runs" in err and fit_id in err and second.trainer.logger.run_id in err and "--ckpt_path run:" in err
    cli_main(["test", "--config", "alias.yaml", *common, "--ckpt_path", f"run:{fit_id}"])
    fit_run = tracking.client().get_run(fit_id)
    assert "test/action_mf1" in fit_run.data.metrics and fit_run.info.status == "FINISHED"
    assert _history(fit_id, "val/action_mf1") == history


@pytest.mark.slow  # seconds: the CLI end to end
def test_nan_loss_stops_with_the_step(tiny_root, mlflow_store, in_tmp_cwd, capsys):
    args = _tiny("demo/demo.yaml", tiny_root) + [
        "--experiment",
        "nan-test",
        "--trainer.max_epochs",
        "2",
        "--trainer.callbacks+=cli_helpers.PoisonLossAt",
        "--trainer.callbacks.step",
        "7",
    ]
    with pytest.raises(SystemExit):
        main(["fit", *args])
    err = capsys.readouterr().err
    assert "at step 7" in err and "Traceback" not in err
    exp = tracking.client().get_experiment_by_name("nan-test")
    run = tracking.client().search_runs([exp.experiment_id])[0]
    assert run.info.status == "FAILED"
    assert (tracking.checkpoint_dir(run.info.run_id) / "last.ckpt").is_file()  # epoch 0's, intact


def test_unknown_key_is_a_parser_error(tiny_root, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["fit", *_tiny("demo/demo.yaml", tiny_root), "--model.selector.init_args.kk", "3"])
    assert exit_info.value.code != 0
    assert "kk" in capsys.readouterr().err


def test_missing_data_root_is_one_sentence(tmp_path, mlflow_store, in_tmp_cwd, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(
            [
                "fit",
                "--config",
                str(CONFIGS / "demo/demo.yaml"),
                "--data.root",
                str(tmp_path / "nowhere"),
                *TINY_DETECTOR,
            ]
        )
    assert exit_info.value.code == 1
    err = capsys.readouterr().err.strip()
    assert str(tmp_path / "nowhere") in err and "oia data synth" in err and "oia data check" in err
    assert "Traceback" not in err


def test_base_chain_and_interpolation(tmp_path):
    from oia_lightning.cli import load_config

    (tmp_path / "a.yaml").write_text(
        "model:\n  selector:\n    class_path: x.TopK\n    init_args: {k: 10, hard: false}\n"
    )
    (tmp_path / "b.yaml").write_text(
        "base: a.yaml\nmodel:\n  selector:\n    class_path: x.Random\n    init_args: {k: 3}\n"
    )
    (tmp_path / "c.yaml").write_text("base: a.yaml\nk: 4\nmodel:\n  selector:\n    init_args: {k: '${k}'}\n")
    assert load_config(tmp_path / "b.yaml")["model"]["selector"] == {"class_path": "x.Random", "init_args": {"k": 3}}
    assert load_config(tmp_path / "c.yaml")["model"]["selector"]["init_args"] == {"k": "${k}", "hard": False}


def test_oia_help_lists_every_command(capsys):
    from oia_lightning import cli

    with pytest.raises(SystemExit) as exit_info:
        main(["--help"])
    out = capsys.readouterr().out
    assert exit_info.value.code == 0
    listed = [line.split()[0] for line in out.splitlines() if line.startswith("  ")]
    assert listed[:4] == ["fit", "validate", "test", "predict"] and sorted(listed[4:]) == sorted(cli._COMMAND_GROUPS)
    with pytest.raises(SystemExit) as exit_info:
        main([])
    assert exit_info.value.code == 2 and "commands:" in capsys.readouterr().out


class _RunsCode:
    """Unpickling it would run code: writes a file named ``ran``."""

    def __reduce__(self):
        return (open, ("ran", "w"))


@pytest.mark.slow  # seconds: the CLI end to end
def test_a_checkpoint_that_would_run_code_is_refused_unread(tiny_root, mlflow_store, in_tmp_cwd, monkeypatch):
    import functools

    import torch
    from lightning.pytorch import Trainer

    base, fit = _one_batch_fit(in_tmp_cwd, tiny_root, "unsafe")
    state = torch.load(tracking.checkpoint_dir(fit.trainer.logger.run_id) / "last.ckpt", weights_only=True)
    state.pop(tracking.RUN_ID_KEY, None)
    torch.save({**state, "extra": _RunsCode()}, in_tmp_cwd / "unsafe.ckpt")
    for command in ("test", "predict"):
        with pytest.raises(Exception, match="Weights only load failed"):
            cli_main(
                [
                    command,
                    *base,
                    "--ckpt_path",
                    str(in_tmp_cwd / "unsafe.ckpt"),
                    *(["--output", "p.jsonl"] if command == "predict" else []),
                ]
            )
        assert not (in_tmp_cwd / "ran").exists()
    # Lightning's own load of the checkpoint is weights-only too; predict keeps no predictions in memory.
    seen = {}

    def recording(command: str):
        @functools.wraps(getattr(Trainer, command))  # the CLI reads the method's parameters
        def record(self, **kwargs) -> None:
            seen[command] = kwargs

        return record

    for command in ("test", "predict"):
        monkeypatch.setattr(Trainer, command, recording(command))
        cli_main([command, *base, "--ckpt_path", "last", *(["--output", "p.jsonl"] if command == "predict" else [])])
    assert seen["test"]["weights_only"] is True and seen["predict"]["weights_only"] is True
    assert seen["predict"]["return_predictions"] is False


@pytest.mark.slow  # seconds: the CLI end to end
def test_an_ablation_switch_tests_a_checkpoint_into_a_run_of_its_own(tiny_root, mlflow_store, in_tmp_cwd):
    """`oia test --model.head.init_args.scene_logits_alone true` on a trained checkpoint: the same
    model (not refused), tested into a new run that names the training run, whose own test metrics
    stay those of the model as trained."""
    from oia_lightning.runtime.tags import CHECKPOINT_RUN_TAG

    config = in_tmp_cwd / "ablate.yaml"
    config.write_text(f"base: {CONFIGS / 'demo/demo_beyond.yaml'}\nexperiment: ablate-test\n")
    base = ["--config", str(config), "--data.root", str(tiny_root), *TINY_DATA, *TINY_DETECTOR]
    base += ["--model.head.init_args.scene_logits", "true"]
    one = ["--trainer.max_epochs", "1", "--trainer.limit_train_batches", "1", "--trainer.limit_val_batches", "1"]
    trained = cli_main(["fit", *base, *one]).trainer.logger.run_id
    cli_main(["test", *base, "--ckpt_path", "last"])  # as trained: into the training run
    as_trained = tracking.client().get_run(trained).data.metrics["test/action_mf1"]
    cli = cli_main(["test", *base, "--model.head.init_args.scene_logits_alone", "true", "--ckpt_path", "last"])
    ablated = cli.trainer.logger.run_id
    assert ablated != trained
    assert tracking.client().get_run(ablated).data.tags[CHECKPOINT_RUN_TAG] == trained
    assert "test/action_mf1" in tracking.client().get_run(ablated).data.metrics
    assert tracking.client().get_run(trained).data.metrics["test/action_mf1"] == as_trained


def test_a_checkpoint_brings_its_own_detector_and_c_is_config(tiny_root, mlflow_store, in_tmp_cwd, capsys):
    """`--ckpt_path last` without the detector override uses the weights file the run was trained on
    (found where it was, or by name in data/detector/, checked by its sha256); `-c` is `--config`."""
    import shutil

    import torch

    from oia_lightning.models.backbones import FasterRCNNBackbone

    arch = "fasterrcnn_mobilenet_v3_large_320_fpn"
    trained_with = in_tmp_cwd / "elsewhere" / "tiny.pt"
    trained_with.parent.mkdir()
    det = FasterRCNNBackbone(arch, weights=None, seed=3).detector
    torch.save({"architecture": arch, "state_dict": det.state_dict()}, trained_with)
    small = [a for a in TINY_DETECTOR if a not in ("--model.backbone.init_args.weights", "null")]
    base = ["-c", str(CONFIGS / "demo/demo.yaml"), "--data.root", str(tiny_root), *TINY_DATA, *small]
    base += ["--experiment", "own-detector"]
    cli_main(["fit", *base, "--model.backbone.init_args.weights", str(trained_with), "--trainer.max_steps", "1"])
    capsys.readouterr()
    out = in_tmp_cwd / "pred.jsonl"
    tested = cli_main(["predict", *base, "--ckpt_path", "last", "--output", str(out)])  # the config says weights: null
    assert tested.model.backbone.weights == str(trained_with.resolve()) and out.is_file()
    assert "the one checkpoint last.ckpt was trained on" in capsys.readouterr().err
    # Moved: found by its name in data/detector/; a file of that name with other content is not it.
    (in_tmp_cwd / "data" / "detector").mkdir(parents=True)
    shutil.move(trained_with, in_tmp_cwd / "data" / "detector" / "tiny.pt")
    tested = cli_main(["predict", *base, "--ckpt_path", "last", "--output", str(out)])
    assert tested.model.backbone.weights == str(Path("data/detector/tiny.pt"))
    torch.save(
        {"architecture": arch, "state_dict": FasterRCNNBackbone(arch, weights=None, seed=4).detector.state_dict()},
        in_tmp_cwd / "data" / "detector" / "tiny.pt",
    )
    with pytest.raises(SystemExit):
        main(["predict", *base, "--ckpt_path", "last", "--output", str(out)])
    assert "trained on" in capsys.readouterr().err  # not found: refused, as before


def test_a_run_records_what_ran_it_and_system_metrics_when_asked(tiny_root, mlflow_store, in_tmp_cwd, monkeypatch):
    import torch

    from oia_lightning.runtime.precision import cpu_name

    monkeypatch.setenv("MLFLOW_ENABLE_SYSTEM_METRICS_LOGGING", "true")
    monkeypatch.setenv("MLFLOW_SYSTEM_METRICS_SAMPLING_INTERVAL", "0.2")
    base = ["--config", str(CONFIGS / "demo/demo.yaml"), "--data.root", str(tiny_root), *TINY_DATA, *TINY_DETECTOR]
    fit = cli_main(["fit", *base, "--experiment", "provenance", "--trainer.max_steps", "2"])
    run = tracking.client().get_run(fit.trainer.logger.run_id)
    tags = run.data.tags
    assert tags["oia.fit.torch"] == torch.__version__ and tags["oia.fit.device"] == cpu_name()
    assert tags["oia.fit.cuda"] == (torch.version.cuda or "none") and "oia.fit.cudnn" in tags
    assert tags["mlflow.source.git.commit"]  # the commit, as before
    assert any(k.startswith("system/") for k in run.data.metrics), sorted(run.data.metrics)


@pytest.mark.slow  # seconds: a process killed and one resumed
def test_a_killed_run_resumes_from_its_step_checkpoint(tiny_root, mlflow_store, in_tmp_cwd):
    """--checkpoint_every_n_steps: a process that dies without a hook (kill -9) leaves last.ckpt at
    most N steps back, and --ckpt_path last continues the same run from it."""
    import os
    import subprocess
    import sys

    import torch

    tests = Path(__file__).resolve().parents[1] / "support"  # cli_helpers
    env = {k: v for k, v in os.environ.items() if k != tracking.RUN_ID_ENV}
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(tests), env.get("PYTHONPATH")]))
    base = ["--config", str(CONFIGS / "demo/demo.yaml"), "--data.root", str(tiny_root), *TINY_DATA, *TINY_DETECTOR]
    base += ["--experiment", "step-checkpoints", "--trainer.max_epochs", "1", "--checkpoint_every_n_steps", "2"]
    killed = [*base, "--trainer.callbacks+=cli_helpers.HardExitAt", "--trainer.callbacks.step", "5"]
    proc = subprocess.run(
        [sys.executable, "-m", "oia_lightning.cli", "fit", *killed],
        cwd=in_tmp_cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 9, proc.stderr[-3000:]
    (run,) = _runs("step-checkpoints")
    last = tracking.checkpoint_dir(run.info.run_id) / "last.ckpt"
    assert torch.load(last, map_location="cpu", weights_only=True)["global_step"] == 4  # 5 steps in, 4 saved
    resumed = cli_main(["fit", *base, "--ckpt_path", "last"])
    assert (
        resumed.trainer.logger.run_id == run.info.run_id and resumed.trainer.global_step == 6
    )  # the epoch's 6 batches
