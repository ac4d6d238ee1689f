"""The suite runner's resume/skip logic on hand-made MLflow runs (no training), and one real
end-to-end smoke suite of two configs (slow)."""

from __future__ import annotations

import hashlib
import json
import uuid
from pathlib import Path

import pytest
from tiny import CONFIGS, TINY_DATA, TINY_DETECTOR

from oia_lightning.data.object_labels import box_label_coverage
from oia_lightning.experiments import ablations
from oia_lightning.experiments.runner import execute, run_suite, suite_lock
from oia_lightning.experiments.suite import Suite, SuiteError
from oia_lightning.runtime import runs, tracking
from oia_lightning.runtime.runs import plan_run
from oia_lightning.runtime.tags import CHECKPOINT_RUN_TAG, EPOCHS_TAG, FIT_DONE_TAG, TEST_SPLIT_TAG


def _experiment() -> str:
    return f"abl-{uuid.uuid4().hex[:8]}"


def _run(experiment, ablation, seed, status="FINISHED", metrics=(), checkpoints=(), tags=None, suite="s"):
    """A hand-made run of the suite, with empty checkpoint files where asked."""
    c = tracking.client()
    run_id = tracking.create_run(experiment, None, {**runs.run_tags(suite, ablation, seed), **(tags or {})})
    for key in metrics:
        c.log_metric(run_id, key, 0.5)
    folder = tracking.checkpoint_dir(run_id)
    for name in checkpoints:
        folder.mkdir(parents=True, exist_ok=True)
        (folder / name).write_bytes(b"")
    if status != "RUNNING":
        c.set_terminated(run_id, status)
    return run_id


class FakeCLI:
    """Stands in for `oia fit` / `oia test` processes: records the calls and leaves in MLflow
    what the real ones would (a run with checkpoints after fit, test metrics after test)."""

    def __init__(self, experiment, fail=()):
        self.experiment = experiment
        self.calls: list[tuple[str, str, str | None]] = []  # (subcommand, run_name, ckpt_path)
        self.fail = set(fail)

    def __call__(self, args, log):
        sub = args[0]
        name = args[args.index("--run_name") + 1]
        ckpt = args[args.index("--ckpt_path") + 1] if "--ckpt_path" in args else None
        self.calls.append((sub, name, ckpt))
        if (sub, name) in self.fail:
            return 1
        c = tracking.client()
        if sub == "fit":
            if ckpt is None:
                tags = json.loads(args[args.index("--tags") + 1])
                run_id = tracking.create_run(self.experiment, name, tags)
            else:
                run_id = self._run_of(ckpt)
            folder = tracking.checkpoint_dir(run_id)
            folder.mkdir(parents=True, exist_ok=True)
            for f in ("best.ckpt", "last.ckpt"):
                (folder / f).write_bytes(b"")
        elif "--data.test_split" in args:  # another split: a run of its own, as `oia test` makes it
            tags = json.loads(args[args.index("--tags") + 1])
            split = args[args.index("--data.test_split") + 1]
            tags.update({TEST_SPLIT_TAG: split, CHECKPOINT_RUN_TAG: self._run_of(ckpt)})
            run_id = tracking.create_run(self.experiment, name, tags)
            c.log_metric(run_id, runs.DONE_METRIC, 0.6)
        else:
            run_id = self._run_of(ckpt)
            c.log_metric(run_id, runs.DONE_METRIC, 0.7)
        c.set_terminated(run_id, "FINISHED")
        return 0

    def _run_of(self, ckpt):
        for r in runs.search(self.experiment):
            if Path(ckpt).parent == tracking.checkpoint_dir(r.info.run_id):
                return r.info.run_id
        raise AssertionError(f"no run owns {ckpt}")


def _suite(experiment, tmp_path, use_cache=False):
    """A suite on a (non-synthetic) folder; no feature cache unless asked (on such data one that fails stops it)."""
    return Suite(
        suite="s",
        experiment=experiment,
        data=tmp_path,
        demo=False,
        configs=CONFIGS,
        log_dir=tmp_path / "logs",
        use_cache=use_cache,
    )


def test_plan_from_hand_made_runs(mlflow_store, in_tmp_cwd):
    exp = _experiment()
    done = _run(exp, "top10", 0, metrics=[runs.DONE_METRIC])
    assert plan_run(runs.find_runs(exp, "s", "top10", 0)).action == "skip"

    fitted = _run(exp, "top10", 1, checkpoints=["best.ckpt", "last.ckpt"], tags={FIT_DONE_TAG: "true"})
    plan = plan_run(runs.find_runs(exp, "s", "top10", 1))
    assert (plan.action, plan.run_id, plan.checkpoint.name) == ("test", fitted, "best.ckpt")

    killed = _run(exp, "top10", 2, status="KILLED", checkpoints=["last.ckpt"])
    dead = _run(exp, "top10", 2, status="RUNNING")  # newer, died before any checkpoint
    plan = plan_run(runs.find_runs(exp, "s", "top10", 2))
    assert (plan.action, plan.run_id, plan.checkpoint.name, plan.stale) == ("resume", killed, "last.ckpt", [dead])

    # A FINISHED run without test metrics and without the fit-done mark was cut off between fit
    # and test: continue it from last.ckpt (a no-op fit) rather than trusting it.
    cut = _run(exp, "top5", 0, checkpoints=["best.ckpt", "last.ckpt"])
    assert plan_run(runs.find_runs(exp, "s", "top5", 0)).action == "resume"

    failed = _run(exp, "top5", 1, status="FAILED")
    plan = plan_run(runs.find_runs(exp, "s", "top5", 1))
    assert (plan.action, plan.stale) == ("new", [failed])
    assert plan_run([]).action == "new"
    # another suite's runs are not this one's
    assert runs.find_runs(exp, "other") == [] and {done, cut} <= {r.info.run_id for r in runs.find_runs(exp, "s")}


def test_suite_resumes_skips_and_never_duplicates(mlflow_store, in_tmp_cwd, capsys):
    exp = _experiment()
    done = _run(exp, "top10", 0, metrics=[runs.DONE_METRIC])
    fitted = _run(exp, "top10", 1, checkpoints=["best.ckpt", "last.ckpt"], tags={FIT_DONE_TAG: "true"})
    killed = _run(exp, "top5", 0, status="KILLED", checkpoints=["last.ckpt"])
    dead = _run(exp, "top5", 1, status="RUNNING")
    cli = FakeCLI(exp, fail={("fit", "lambda_0-s0")})
    suite = _suite(exp, in_tmp_cwd)
    jobs = [(a, s) for a in ("top10", "top5", "lambda_0") for s in (0, 1)]
    outcomes = run_suite(suite, jobs, runner=cli)

    by_job = {(o.ablation, o.seed): o for o in outcomes}
    assert [o.action for o in outcomes] == ["skip", "test", "resume", "new", "new", "new"]
    printed = capsys.readouterr().out
    assert f"(log {suite.log_file('top5', 0)})" in printed  # where each run's output goes, named as it starts
    ended = [line for line in printed.splitlines() if line.startswith("[") and (": ok" in line or ": FAILED" in line)]
    assert len(ended) == 6 and "min left]" in ended[2] and "min left]" not in ended[-1]  # an estimate until the last
    killed_ckpt = str(tracking.checkpoint_dir(killed) / "last.ckpt")
    assert cli.calls[:3] == [
        ("test", "top10-s1", str(tracking.checkpoint_dir(fitted) / "best.ckpt")),
        ("fit", "top5-s0", killed_ckpt),  # continued from its last checkpoint, same run
        ("test", "top5-s0", str(tracking.checkpoint_dir(killed) / "best.ckpt")),
    ]
    assert (
        by_job["top10", 0].run_id == done and by_job["top10", 1].run_id == fitted and by_job["top5", 0].run_id == killed
    )
    # the failing fit is reported; the suite went on to the next run
    assert not by_job["lambda_0", 0].ok and "fit failed" in by_job["lambda_0", 0].detail
    assert by_job["lambda_0", 1].ok and cli.calls[-1][:2] == ("test", "lambda_0-s1")
    # the dead run without a checkpoint was replaced, not duplicated
    assert dead not in {r.info.run_id for r in runs.search(exp)}
    for ablation, seed in [("top10", 0), ("top10", 1), ("top5", 0), ("top5", 1), ("lambda_0", 1)]:
        found = runs.find_runs(exp, "s", ablation, seed)
        assert len(found) == 1 and runs.is_done(found[0]), (ablation, seed)

    # Re-running: everything finished is skipped; only the failed one is retried (its dead run replaced).
    cli2 = FakeCLI(exp)
    again = run_suite(suite, jobs, runner=cli2)
    assert [o.action for o in again] == ["skip"] * 4 + ["new", "skip"]
    assert [c[:2] for c in cli2.calls] == [("fit", "lambda_0-s0"), ("test", "lambda_0-s0")]
    assert all(len(runs.find_runs(exp, "s", a, s)) == 1 for a, s in jobs)


@pytest.mark.slow  # seconds: the CLI end to end
def test_parallel_suite_runs_two_at_a_time_and_finishes_each_once(mlflow_store, in_tmp_cwd):
    import threading
    import time

    exp = _experiment()
    inner = FakeCLI(exp)
    active, peak, lock = [0], [0], threading.Lock()

    def cli(args, log):
        with lock:
            active[0] += 1
            peak[0] = max(peak[0], active[0])
        time.sleep(0.3)  # long enough for the other worker to start its run meanwhile
        try:
            with lock:  # the fake's MLflow bookkeeping one at a time
                return inner(args, log)
        finally:
            with lock:
                active[0] -= 1

    jobs = [(a, s) for s in (0, 1) for a in ("top10", "top5")]
    outcomes = run_suite(_suite(exp, in_tmp_cwd), jobs, runner=cli, parallel=2)
    assert peak[0] == 2
    assert [(o.ablation, o.seed) for o in outcomes] == jobs and all(o.ok for o in outcomes)
    assert all(len(runs.find_runs(exp, "s", a, s)) == 1 for a, s in jobs)
    assert sorted(c[:2] for c in inner.calls) == sorted((sub, f"{a}-s{s}") for a, s in jobs for sub in ("fit", "test"))


def test_fit_done_is_marked_and_test_failure_reported(mlflow_store, in_tmp_cwd):
    exp = _experiment()
    cli = FakeCLI(exp, fail={("test", "top10-s0")})
    out = execute(_suite(exp, in_tmp_cwd), "top10", 0, runner=cli)
    assert not out.ok and "test failed" in out.detail
    run = tracking.client().get_run(out.run_id)
    assert run.data.tags[FIT_DONE_TAG] == "true"
    # next time only the test is run
    cli2 = FakeCLI(exp)
    out = execute(_suite(exp, in_tmp_cwd), "top10", 0, runner=cli2)
    assert out.ok and [c[0] for c in cli2.calls] == ["test"]


def test_the_sealed_split_scores_each_finished_checkpoint_once_in_a_run_of_its_own(mlflow_store, in_tmp_cwd):
    exp = _experiment()
    suite = _suite(exp, in_tmp_cwd)
    cli = FakeCLI(exp)
    assert execute(suite, "top10", 0, runner=cli).ok  # the dev suite: fit and test
    suite.test_split = "sealed"
    cli2 = FakeCLI(exp)
    out = execute(suite, "top10", 0, runner=cli2)
    assert out.ok and out.action == "skip + sealed" and [c[0] for c in cli2.calls] == ["test"]
    trained = runs.find_runs(exp, "s", "top10", 0)
    sealed = runs.find_runs(exp, "s", "top10", 0, split="sealed")
    assert len(trained) == 1 and len(sealed) == 1 and sealed[0].info.run_id != trained[0].info.run_id
    assert sealed[0].data.tags[CHECKPOINT_RUN_TAG] == trained[0].info.run_id
    cli3 = FakeCLI(exp)
    assert execute(suite, "top10", 0, runner=cli3).ok and cli3.calls == []  # scored once
    command = suite.test_command("top10", 0, Path("best.ckpt"), "sealed")
    assert command[command.index("--data.test_split") + 1] == "sealed"
    assert "--data.test_split" not in suite.test_command("top10", 0, Path("best.ckpt"))


def test_commands_carry_tags_seed_scale_and_extra(tmp_path):
    suite = Suite(
        suite="s",
        experiment="e",
        data=tmp_path,
        demo=True,
        epochs=2,
        detector="det.pt",
        extra=["--trainer.limit_train_batches", "2"],
        configs=CONFIGS,
    )
    fit = suite.fit_command("top5", 3)
    assert fit[0] == "fit" and fit[-2:] == ["--trainer.limit_train_batches", "2"]  # EXTRA last: it wins
    tags = json.loads(fit[fit.index("--tags") + 1])
    assert tags == {
        "suite": "s",
        "ablation": "top5",
        "oia.seed": "3",
        "checkpoint_monitor": "val/action_mf1",
        "data": "synthetic",
        "detector": "det.pt",
        "oia.epochs": "2",  # its schedule: --epochs 2
    }
    assert fit[fit.index("--seed_everything") + 1] == "3"
    assert fit[fit.index("--model.backbone.init_args.weights") + 1] == "det.pt"
    assert fit[fit.index("--trainer.max_epochs") + 1] == "2"
    # the ResNet baseline gets the small ResNet, not the detector's arguments
    base = suite.fit_command("baseline_resnet101", 0)
    configs = [Path(base[i + 1]).name for i, a in enumerate(base) if a == "--config"]
    assert configs == ["baseline_resnet101.yaml", "run.yaml", "ResNetBackbone.yaml"]
    assert "--model.backbone.init_args.weights" not in base
    assert "detector" not in json.loads(base[base.index("--tags") + 1])
    detector = tmp_path / "det.pt"
    detector.write_bytes(b"weights")
    tagged = Suite(suite="s", experiment="e", data=tmp_path, demo=True, detector=str(detector), configs=CONFIGS).tags(
        "top10", 0
    )
    assert tagged["detector"] == "det.pt:" + hashlib.sha256(b"weights").hexdigest()[:12]
    # explanations only: the checkpoint is picked on explanations
    inf = suite.fit_command("lambda_inf", 0)
    assert inf[inf.index("--checkpoint_monitor") + 1] == "val/explanation_f1_all"
    test = suite.test_command("top5", 3, Path("x/best.ckpt"))
    assert (
        test[0] == "test"
        and test[-2:] == ["--ckpt_path", "x/best.ckpt"]
        and any("ValTunedThresholds" in a for a in test)
    )


def test_one_runner_per_suite(in_tmp_cwd):
    with suite_lock("e", "s"):
        with pytest.raises(SuiteError, match="another runner"):
            with suite_lock("e", "s"):
                pass
        with suite_lock("e", "other"):  # another suite may run beside it
            pass
    with suite_lock("e", "s"):  # released
        pass


def test_tables_cover_the_paper_and_configs_exist():
    names = ablations.paper.ablations()
    assert names[:5] == ["lambda_0", "lambda_0.01", "lambda_0.1", "top10", "lambda_inf"]
    assert {
        "local_only",
        "global_only",
        "random10",
        "top5",
        "baseline_resnet101",
        "local_selector",
        "single_action",
    } <= set(names)
    assert len(names) == len(set(names))  # top10 is trained once for every table it is in
    paper_rows = ablations.paper.ablations(tuple(t.number for t in ablations.paper.TABLES if t.in_paper))
    assert len(paper_rows) == 12
    assert {"top10_oracle", "query_head", "query_head_oracle", "top10_geometry", "top10_layout"} <= set(names)
    assert all(ablations.paper.config_path(n, CONFIGS).is_file() for n in names)


@pytest.mark.slow
def test_real_smoke_suite_of_two_configs(tiny_root, mlflow_store, in_tmp_cwd):
    """Two real configs, one seed, one epoch of two batches, through `oia fit` / `oia test`
    processes; then the same suite again: nothing is recomputed."""
    from oia_lightning.experiments import report

    exp = _experiment()
    extra = [*TINY_DETECTOR, *TINY_DATA, "--trainer.max_epochs", "1", "--trainer.limit_train_batches", "2"]
    suite = Suite(
        suite="smoke",
        experiment=exp,
        data=tiny_root,
        demo=False,
        extra=extra,
        configs=CONFIGS,
        log_dir=in_tmp_cwd / "logs",
        use_cache=False,
    )
    jobs = [("top10", 0), ("single_action", 0)]
    outcomes = run_suite(suite, jobs)
    assert all(o.ok for o in outcomes), [o.detail for o in outcomes]
    for o in outcomes:
        run = tracking.client().get_run(o.run_id)
        assert run.info.status == "FINISHED"
        m = run.data.metrics
        assert {"val/action_mf1", "test/action_mf1", "test/explanation_f1_all", "test_tuned/action_mf1"} <= set(m)
        assert run.data.params["model.selector.k"] == "10" and run.data.tags["oia.seed"] == "0"
    assert tracking.client().get_run(outcomes[1].run_id).data.params["model.action_loss"] == "softmax"

    again = run_suite(suite, jobs)
    assert [o.action for o in again] == ["skip", "skip"] and [o.run_id for o in again] == [o.run_id for o in outcomes]
    md = report.build_report(exp, "smoke").markdown
    assert "Table 6" in md and "single action (`single_action`) | 1 |" in md


def test_oracle_objects_come_from_the_run_data_root(tiny_root, tmp_path):
    from oia_lightning.experiments.cache import load_components

    args = [
        "--config",
        str(CONFIGS / "oracle" / "top10_oracle.yaml"),
        "--data.root",
        str(tiny_root),
        *TINY_DETECTOR,
        *TINY_DATA,
    ]
    model, _ = load_components(args)
    assert model.backbone.object_labels == str(tiny_root) and model.backbone.labels_digest() is not None
    other = tmp_path / "det.json"
    other.write_text((tiny_root / "labels" / "det_20" / "det_val.json").read_text())
    model, _ = load_components([*args, "--model.backbone.init_args.object_labels", str(other)])
    assert model.backbone.object_labels == str(other)  # told otherwise: taken from there


def _without_box_labels(root: Path, tmp_path: Path) -> Path:
    import shutil

    copy = tmp_path / "no-boxes"
    shutil.copytree(root, copy)
    shutil.rmtree(copy / "labels" / "det_20")
    return copy


def test_suite_skips_oracle_rows_on_a_root_without_box_labels(tiny_root, tmp_path, capsys):
    from oia_lightning.data.bdd_oia import read_split

    oracle = [a for a in ablations.paper.ablations() if a.endswith("_oracle")]
    assert {"top10_oracle", "query_head_oracle"} <= set(oracle)
    n = {split: len(read_split(tiny_root, split).samples) for split in ("train", "val", "test")}
    total = sum(n.values())
    suite, jobs = ablations.build_suite(ablations.parse_args(["--data", str(tiny_root), "--seeds", "0"]))
    assert set(oracle) <= {a for a, _ in jobs} and suite.demo  # synthetic scenes elsewhere: demo scale
    assert f"Oracle rows ({', '.join(oracle)}): {total} of {total} frames have box labels" in capsys.readouterr().out
    bare = _without_box_labels(tiny_root, tmp_path)
    suite, jobs = ablations.build_suite(ablations.parse_args(["--data", str(bare), "--seeds", "0", "1"]))
    assert not set(oracle) & {a for a, _ in jobs} and len(jobs) == 2 * (len(ablations.paper.ablations()) - len(oracle))
    out = capsys.readouterr().out
    assert f"Oracle rows skipped ({', '.join(oracle)})" in out and f"0 of {total} frames" in out
    assert box_label_coverage(tiny_root / "labels" / "det_20" / "det_val.json", tiny_root) == (n["val"], total)


def test_the_suite_finds_the_project_s_configs_from_any_folder(mlflow_store, in_tmp_cwd, capsys):
    """`oia ablations` run from a folder without configs/ (a dry run): the configs are the project's,
    or those --configs names."""
    assert not (in_tmp_cwd / "configs").exists()
    assert ablations.main(["--dry-run", "--tables", "4", "--seeds", "0", "--only", "top5", "random10"]) == 0
    out = capsys.readouterr().out
    assert f"--config {CONFIGS / 'paper' / 'top5.yaml'} " in out and "2/2 runs ok" in out
    empty = in_tmp_cwd / "elsewhere"
    empty.mkdir()
    assert ablations.main(["--dry-run", "--tables", "4", "--configs", str(empty)]) == 1
    assert "no paper/local_only.yaml" in capsys.readouterr().err


def test_scale_follows_the_data_unless_told(tiny_root):
    parse = ablations.parse_args
    assert ablations.build_suite(parse(["--data", str(tiny_root), "--tables", "4"]))[0].demo
    assert not ablations.build_suite(parse(["--data", str(tiny_root), "--tables", "4", "--scale", "paper"]))[0].demo
    assert ablations.build_suite(parse(["--tables", "4"]))[0].demo  # no --data: the demo's scenes


def test_explanations_only_picks_its_checkpoint_on_explanations_with_oia_fit_alone(tiny_root, mlflow_store, in_tmp_cwd):
    from oia_lightning.cli import cli_main

    args = [
        "fit",
        "--config",
        str(CONFIGS / "paper" / "lambda_inf.yaml"),
        "--data.root",
        str(tiny_root),
        *TINY_DETECTOR,
        *TINY_DATA,
        "--experiment",
        _experiment(),
        "--trainer.max_epochs",
        "1",
        "--trainer.limit_train_batches",
        "1",
        "--trainer.limit_val_batches",
        "1",
        "--trainer.enable_progress_bar",
        "false",
    ]
    cli = cli_main(args)
    assert cli.trainer.checkpoint_callback.monitor == "val/explanation_f1_all"
    suite = Suite(suite="s", experiment="e", data=tiny_root, demo=True, configs=CONFIGS)
    assert suite.monitor("lambda_inf") == "val/explanation_f1_all" and suite.monitor("top10") == "val/action_mf1"


@pytest.mark.slow  # seconds: the CLI end to end
def test_an_oracle_checkpoint_tests_with_the_config_that_trained_it(tiny_root, mlflow_store, in_tmp_cwd):
    """The data root filled in for `object_labels` is the same when the checkpoint is checked."""
    from oia_lightning.cli import cli_main

    common = [
        "--config",
        str(CONFIGS / "oracle" / "top10_oracle.yaml"),
        "--data.root",
        str(tiny_root),
        *TINY_DETECTOR,
        *TINY_DATA,
        "--experiment",
        _experiment(),
        "--data.hflip",
        "0.0",
        "--trainer.enable_progress_bar",
        "false",
    ]
    fit = cli_main(
        [
            "fit",
            *common,
            "--trainer.max_epochs",
            "1",
            "--trainer.limit_train_batches",
            "1",
            "--trainer.limit_val_batches",
            "1",
        ]
    )
    run_id = fit.trainer.logger.run_id
    test = cli_main(["test", *common, "--ckpt_path", f"run:{run_id}/best", "--trainer.limit_test_batches", "1"])
    assert test.model.backbone.object_labels == str(tiny_root)


def test_a_run_s_schedule_is_part_of_its_identity(mlflow_store, in_tmp_cwd):
    """`make paper EPOCHS=5` then `make paper` must not reuse the 5-epoch runs: the suite says so."""
    exp = _experiment()
    suite = _suite(exp, in_tmp_cwd)
    suite.epochs = 5
    assert suite.tags("top10", 0)[EPOCHS_TAG] == "5" and suite.schedule("top5") == "5"
    assert execute(suite, "top10", 0, runner=FakeCLI(exp)).ok
    again = _suite(exp, in_tmp_cwd)  # the shipped configs' own schedule
    assert again.schedule("top10") != "5"
    with pytest.raises(SuiteError, match="top10 has runs of 5 epochs"):
        run_suite(again, [("top10", 0)], runner=FakeCLI(exp))
    again.extra = ["--trainer.max_epochs", "5"]  # the same schedule, said in EXTRA
    assert again.schedule("top10") == "5" and run_suite(again, [("top10", 0)], runner=FakeCLI(exp))[0].action == "skip"


@pytest.mark.slow  # seconds: a process per job
def test_the_suite_runs_its_rows_as_submitit_jobs(mlflow_store, in_tmp_cwd, capsys):
    """--launcher submitit-local: each row x seed one submitit job (the same `execute`, in its own
    process), two in flight; a second pass finds them finished and submits skips only."""
    import sys

    import cloudpickle

    from oia_lightning.runtime.launchers import SubmititLauncher

    cloudpickle.register_pickle_by_value(sys.modules[__name__])  # FakeCLI travels with the job
    exp = _experiment()
    suite = _suite(exp, in_tmp_cwd)
    launcher = SubmititLauncher(in_tmp_cwd / "submitit", "local", {"timeout_min": 10})
    jobs = [("top10", 0), ("top5", 0)]
    outcomes = run_suite(suite, jobs, runner=FakeCLI(exp), parallel=2, launcher=launcher)
    assert [(o.action, o.ok) for o in outcomes] == [("new", True), ("new", True)]
    assert "submitted as local job" in capsys.readouterr().out
    for ablation, seed in jobs:
        (run,) = runs.find_runs(exp, "s", ablation, seed)
        assert runs.is_done(run)
    again = run_suite(suite, jobs, runner=FakeCLI(exp), parallel=2, launcher=launcher)
    assert [o.action for o in again] == ["skip", "skip"]
    assert list((in_tmp_cwd / "submitit").glob("*_result.pkl"))  # submitit's own records of the jobs


def test_on_real_data_a_failed_cache_stops_the_suite_before_any_run(mlflow_store, in_tmp_cwd, monkeypatch):
    from oia_lightning.experiments import cache

    def broken(*args, **kwargs):
        raise OSError("No space left on device")

    monkeypatch.setattr(cache, "ensure_cache", broken)
    exp = _experiment()
    cli = FakeCLI(exp)
    real = _suite(exp, in_tmp_cwd, use_cache=True)  # a data root that is not synthetic scenes
    with pytest.raises(SuiteError, match="feature cache of top10 failed .*No space left"):
        run_suite(real, [("top10", 0)], runner=cli)
    assert cli.calls == []
    demo = Suite(suite="d", experiment=exp, data=in_tmp_cwd, demo=True, configs=CONFIGS, log_dir=in_tmp_cwd / "logs")
    assert demo.feature_args("top10") == []  # at demo scale: said, and the runs go on inline


def test_local_runs_are_spread_one_per_visible_gpu(mlflow_store, in_tmp_cwd, monkeypatch, capsys):
    """Two at a time on a machine with GPUs 4 and 7: each worker's runs see one of them."""
    import threading

    from oia_lightning.runtime import processes

    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "4,7")
    exp = _experiment()
    seen: dict[str, set[str]] = {}
    barrier = threading.Barrier(2, timeout=30)  # both workers busy at once

    class GPUCLI(FakeCLI):
        def __call__(self, args, log):
            if args[0] == "fit":
                barrier.wait()
            seen.setdefault(threading.current_thread().name, set()).add(processes.child_env()["CUDA_VISIBLE_DEVICES"])
            return super().__call__(args, log)

    outcomes = run_suite(_suite(exp, in_tmp_cwd), [("top10", 0), ("top5", 0)], runner=GPUCLI(exp), parallel=2)
    assert all(o.ok for o in outcomes)
    assert sorted(g for gpus in seen.values() for g in gpus) == ["4", "7"]  # one GPU per worker, each its own
    assert all(len(gpus) == 1 for gpus in seen.values())
    assert "Runs spread over GPUs 4, 7" in capsys.readouterr().out
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "0")
    assert processes.spread_over_gpus(2) is None  # one GPU: every run sees it
