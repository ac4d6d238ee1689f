"""``oia test --corruptions``: the tiny model scored under every corruption at five severities, the
corrupted frames run through the detector inline even when the clean test reads the feature cache."""

from __future__ import annotations

import hashlib
import statistics

import pytest
from tiny import CONFIGS, TINY_DATA, TINY_DETECTOR

from oia_lightning.cli import cli_main
from oia_lightning.data.bdd_oia import read_split
from oia_lightning.data.corruptions import KINDS, SEVERITIES
from oia_lightning.experiments import cache
from oia_lightning.models.detector_backbone import FasterRCNNBackbone
from oia_lightning.runtime import tracking

FRAMES = 1  # test frames scored under each corruption (of the tiny split's 6)


def _fit(root, experiment: str) -> tuple[list[str], str]:
    """The demo config, tiny, trained one step: (the ``oia test --corruptions all`` arguments, its run id)."""
    base = ["--config", str(CONFIGS / "demo" / "demo.yaml"), "--data.root", str(root), *TINY_DATA, *TINY_DETECTOR]
    base += ["--experiment", experiment]
    fit = cli_main(["fit", *base, "--trainer.max_epochs", "1", "--trainer.max_steps", "1"])
    test = ["test", *base, "--ckpt_path", "last", "--num_renders", "0", "--corruptions", "all"]
    return test + ["--corruption_frames", str(FRAMES)], fit.trainer.logger.run_id


def test_oia_test_scores_every_corruption_at_five_severities_with_means_and_drops(tiny_root, mlflow_store, in_tmp_cwd):
    test, run_id = _fit(tiny_root, "corruptions-test")
    cli_main(test)
    metrics = tracking.client().get_run(run_id).data.metrics
    assert len(KINDS) >= 6 and metrics["test/corruption/frames"] == FRAMES
    for part in ("action", "explanation"):
        clean = metrics[f"test/corruption/clean/{part}_mf1"]
        means = []
        for kind in KINDS:
            f1s = [metrics[f"test/corruption/{kind}/s{s}/{part}_mf1"] for s in SEVERITIES]
            mean = metrics[f"test/corruption/{kind}/{part}_mf1"]
            assert mean == pytest.approx(statistics.fmean(f1s))
            assert metrics[f"test/corruption/{kind}/{part}_error"] == pytest.approx(1 - mean)
            if clean > 0:
                assert metrics[f"test/corruption/{kind}/{part}_drop"] == pytest.approx((clean - mean) / clean)
            means.append(mean)
        assert metrics[f"test/corruption/{part}_mf1"] == pytest.approx(statistics.fmean(means))
        assert f"test/corruption/{part}_mce" not in metrics  # no reference given: unnormalised errors only


@pytest.mark.slow  # a minute: two tests and a feature cache
def test_with_the_feature_cache_the_corrupted_frames_are_detected_inline(
    tiny_root, mlflow_store, in_tmp_cwd, monkeypatch
):
    test, run_id = _fit(tiny_root, "corruptions-cache-test")
    cli_main(test)
    metrics = tracking.client().get_run(run_id).data.metrics
    # From the feature cache: the clean frames are read from it, every corrupted one is detected inline.
    config = test[1 : test.index("--ckpt_path")]
    folder = cache.ensure_cache(config, out=in_tmp_cwd / "cache", splits=["val", "test", "test_edits"], progress=False)
    test_names = {s.file_name for s in read_split(tiny_root, "test").samples}
    detected: list[tuple[str, str]] = []  # (file name, sha256 of the pixels) of each test frame detected
    inline = FasterRCNNBackbone.forward

    def counting(self, images, file_names=None):
        detected.extend(
            (n, hashlib.sha256(im.numpy().tobytes()).hexdigest()) for n, im in zip(file_names or [], images)
        )
        return inline(self, images, file_names)

    monkeypatch.setattr(FasterRCNNBackbone, "forward", counting)
    cached = cli_main([*test, "--data.features", str(folder), "--corruption_reference", f"run:{run_id}"])
    assert cached.trainer.logger.run_id == run_id
    detected = [d for d in detected if d[0] in test_names]
    assert len(detected) == len(KINDS) * len(SEVERITIES) * FRAMES  # the corrupted frames, never a clean one
    assert len(set(detected)) == len(detected)  # each frame detected corrupted, each corruption unlike the others
    again = tracking.client().get_run(run_id).data.metrics
    for kind in KINDS:
        for s in SEVERITIES:
            key = f"test/corruption/{kind}/s{s}/action_mf1"
            assert again[key] == metrics[key]  # the same corrupted frames, the same detector: the same scores
        # Against itself as the reference: each corruption error is the reference's.
        assert again[f"test/corruption/{kind}/action_ce"] == pytest.approx(1.0)
    assert again["test/corruption/action_mce"] == pytest.approx(1.0)


def test_a_suite_s_finished_runs_are_scored_under_corruptions_against_the_paper_model(mlflow_store, in_tmp_cwd):
    from oia_lightning.experiments.ablations import Suite
    from oia_lightning.experiments.corruption_suite import corruption_commands
    from oia_lightning.runtime.runs import DONE_METRIC, run_tags

    def finished(ablation: str, seed: int, scored: bool = False) -> str:
        run_id = tracking.create_run("corruption-suite", f"{ablation}-s{seed}", run_tags("robust", ablation, seed))
        tracking.client().log_metric(run_id, DONE_METRIC, 0.5)
        if scored:
            tracking.client().log_metric(run_id, "test/corruption/action_mf1", 0.4)
        tracking.client().set_terminated(run_id, "FINISHED")
        return run_id

    augmented, reference = finished("object_tokens_augmented", 0), finished("top10", 0)
    finished("top10", 1, scored=True)
    suite = Suite("robust", "corruption-suite", in_tmp_cwd, demo=True, configs=CONFIGS, use_cache=False)
    jobs = [(a, s) for s in (0, 1) for a in ("object_tokens_augmented", "top10")]
    todo, skipped = corruption_commands(suite, jobs, ["--corruptions", "all"])
    assert [(a, s, r) for a, s, r, _ in todo] == [("top10", 0, reference), ("object_tokens_augmented", 0, augmented)]
    first, second = todo[0][3], todo[1][3]
    assert first[0] == "test" and first[-2:] == ["--corruptions", "all"]
    assert str(tracking.checkpoint_dir(reference) / "last.ckpt") in first  # no best.ckpt: the last
    assert second[-2:] == ["--corruption_reference", f"run:{reference}"]  # the paper's model of the same seed
    assert {(a, s) for a, s, _ in skipped} == {("top10", 1), ("object_tokens_augmented", 1)}
