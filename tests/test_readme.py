"""The README's demo numbers are the recorded run's (docs/results/demo.json, which `make demo`
writes to outputs/demo.json), so they cannot drift from what the project measured."""

from __future__ import annotations

import json
from pathlib import Path

from oia_lightning import demo

REPO = Path(__file__).resolve().parents[1]
RECORDED = REPO / "docs" / "results" / "demo.json"


def test_readme_shows_the_recorded_demo_run():
    results = json.loads(RECORDED.read_text())
    readme = (REPO / "README.md").read_text()
    assert demo.summary(results) in readme
    assert results["cpu"] in readme.split("## From the real data")[0]  # the demo's timing names its CPU
    assert f"{results['minutes']['total']:.1f} min" in readme


def test_readme_reads_the_recorded_demo_run_right():
    """The README's shortfalls and scores are the recorded run's, to the digit."""
    results = json.loads(RECORDED.read_text())
    readme = " ".join((REPO / "README.md").read_text().split("## From the real data")[0].split())  # reflow-proof
    chosen = results["models"][results["chosen"]]
    assert f"action mF1 {chosen['action_mf1']:.3f} is {0.80 - chosen['action_mf1']:.3f} below 0.80" in readme
    assert f"explanation mF1 {chosen['explanation_mf1']:.3f} is {0.45 - chosen['explanation_mf1']:.3f} below 0.45" in readme
    detector = results["detector"]
    assert f"val mAP@0.5 {detector['val_map_50']:.3f}" in readme and f"light colour accuracy {detector['val_colour_acc']:.3f}" in readme
    assert f'"the light is red" test F1 {chosen["explanation_f1_s_traffic_light"]:.3f}' in readme
    minutes = results["minutes"]
    assert f"({minutes['detector']:.1f} of the {minutes['total']:.1f} minutes)" in readme


def test_summary_is_what_the_demo_prints():
    results = json.loads(RECORDED.read_text())
    text = demo.summary(results)
    first = text.splitlines()[0]
    assert first.startswith(f"Demo finished in {results['minutes']['total']:.1f} min (") and first.endswith(f"on {results['cpu']}.")
    for name, model in results["models"].items():
        assert f"{model['action_mf1']:.3f}" in text and name in text


BENCH_SCENE = REPO / "benchmarks" / "results" / "scene_branch.json"


def test_readme_shows_the_measured_cost_of_the_scene_branch():
    r = json.loads(BENCH_SCENE.read_text())
    docs = (REPO / "docs" / "training.md").read_text()
    section = docs.split("**A scene branch that learns.**")[1].split("**Oracle objects.**")[0]
    assert r["command"] in section and r["machine"]["cpu"] in section
    for value in (f"{r['scene_frozen_epoch_s']:.1f} s", f"{r['scene_branch_epoch_s']:.1f} s",
                  f"{r['scene_branch_epoch_vs_frozen']:.1f}x", f"{r['scene_frozen_peak_rss_mb']:.0f} MB",
                  f"{r['scene_branch_peak_rss_mb']:.0f} MB"):
        assert value in section, value
