"""`make demo`'s driver at a tiny scale: it pre-trains the detector once (kept after), trains the
paper's model and the candidates beyond it from one cache, tests the paper's and the candidate best
on val (never the others), and writes its numbers, stage times and CPU (slow: CI runs it)."""

from __future__ import annotations

import json

import pytest
from tiny import CONFIGS

from oia_lightning.experiments import demo
from oia_lightning.runtime import tracking

TINY_MODELS = [
    "--trainer.max_epochs",
    "1",
    "--trainer.limit_train_batches",
    "1",
    "--data.batch_size",
    "4",
    "--data.num_workers",
    "0",
]


@pytest.mark.slow
def test_demo_pretrains_its_detector_once_and_writes_its_numbers(tiny_root, mlflow_store, in_tmp_cwd, capsys):
    config = in_tmp_cwd / "detector.yaml"
    config.write_text(
        f"base: {CONFIGS / 'detector' / 'demo.yaml'}\n"
        "trainer:\n  max_epochs: 1\n  check_val_every_n_epoch: 1\n  limit_train_batches: 2\n  enable_progress_bar: false\n"
        "data:\n  batch_size: 4\n  num_workers: 0\n"
    )
    detector = in_tmp_cwd / "det" / "demo.pt"
    args = [
        "--data",
        str(tiny_root),
        "--config",
        str(CONFIGS / "demo/demo.yaml"),
        "--beyond",
        str(CONFIGS / "demo/demo_beyond.yaml"),
        str(CONFIGS / "demo/demo_branch.yaml"),
        "--detector",
        str(detector),
        "--detector-config",
        str(config),
        "--results",
        "out/demo.json",
        "--",
        *TINY_MODELS,
    ]
    assert demo.main(args) == 0
    out = capsys.readouterr()
    results = json.loads((in_tmp_cwd / "out" / "demo.json").read_text())
    assert detector.is_file() and results["detector"]["how"].startswith("pre-trained")
    scores = [key for _, key in demo.DETECTOR_SCORES]
    assert "val_recall50_top12" in scores and "val_ap50_agnostic" in scores
    assert all(isinstance(results["detector"][k], float) for k in scores), results["detector"]
    for name, key in demo.DETECTOR_SCORES:
        assert f"{name} {results['detector'][key]:.3f}" in out.out
    assert set(results["minutes"]) == {"detector", "cache", "models", "page", "total"}
    # The page of the better model by val (of the two shown), named at the end: one record per test frame.
    shown_val = {n: results["val_action_mf1"][n] for n in results["models"]}
    assert results["page"]["model"] == max(shown_val, key=shown_val.get)
    page = in_tmp_cwd / results["page"]["index"]
    assert page.is_file() and f"with their evidence, to browse: {results['page']['index']}" in out.out
    assert len(page.parent.with_suffix(".jsonl").read_text().splitlines()) == results["test_images"]
    assert results["cpu"] and results["cpu"] in out.out and results["precision"]["auto"] in ("32-true", "bf16-mixed")
    val, chosen = results["val_action_mf1"], results["chosen"]
    assert set(val) == {"demo", "demo_beyond", "demo_branch"} and val[chosen] == max(
        val["demo_beyond"], val["demo_branch"]
    )
    assert set(results["models"]) == {"demo", chosen} and 0 <= results["models"][chosen]["action_mf1"] <= 1
    other = ({"demo_beyond", "demo_branch"} - {chosen}).pop()  # chosen on val: the other never saw the test split
    assert not any(k.startswith("test/") for k in tracking.client().get_run(results["runs"][other]).data.metrics)
    assert f"Beyond the paper: {chosen}" in out.out
    assert results["constants"]["action mF1"]["all_on"] > 0

    # Again: the detector is kept (same file, its mAP remembered), the models train anew.
    before = detector.stat().st_mtime_ns
    assert demo.main(args) == 0
    again = json.loads((in_tmp_cwd / "out" / "demo.json").read_text())
    assert detector.stat().st_mtime_ns == before and again["detector"]["how"] == "kept"
    assert all(again["detector"][k] == results["detector"][k] for k in scores)
    assert again["runs"]["demo"] != results["runs"]["demo"]
