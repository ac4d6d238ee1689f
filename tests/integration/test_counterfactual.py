"""Counterfactual scenes: each edit changes one object and is relabelled by the rules; flip accuracy
and stability score a model's predictions on the pairs; ``oia test`` logs them."""

from __future__ import annotations

import pytest
import torch
from tiny import CONFIGS, TINY_DATA, TINY_DETECTOR

from oia_lightning.cli import cli_main
from oia_lightning.data.bdd_oia import read_split
from oia_lightning.data.counterfactuals import Edit, read_edits
from oia_lightning.data.synthetic import Agent, Light, Road, Scene, SideLane, labels_for, reasons_for
from oia_lightning.data.synthetic.edits import EDIT_KINDS, edit_scene
from oia_lightning.errors import DatasetError
from oia_lightning.evaluation.counterfactual import counterfactual_metrics, pair_scores
from oia_lightning.labels import EXPLANATION_KEYS
from oia_lightning.runtime import tracking

ROAD = Road(left=SideLane("dashed"), right=SideLane("solid"))


def _keys(scene: Scene) -> set[str]:
    return set(reasons_for(scene))


def test_removing_the_cause_takes_the_stop_away():
    scene = Scene(ROAD, agents=(Agent("pedestrian", "right_sidewalk", z=9.0), Agent("car", "ego", z=10.0)))
    assert "s_obstacle_car" in _keys(scene)
    edited = edit_scene(scene, "remove_cause")
    assert edited.agents == (scene.agents[0],)  # the car, not the bystander
    assert "s_obstacle_car" not in _keys(edited) and labels_for(edited)[0][:2] == (1, 0)  # forward, no stop


def test_switching_the_light_and_moving_the_car_in_front():
    scene = Scene(ROAD, lights=(Light("red", facing=False), Light("red")))
    switched = edit_scene(scene, "switch_light")
    assert [light.state for light in switched.lights] == ["red", "green"]  # the facing one only
    assert "f_traffic_light_green" in _keys(switched) and "s_traffic_light" not in _keys(switched)
    assert edit_scene(edit_scene(switched, "switch_light"), "switch_light") == switched

    near = Scene(ROAD, agents=(Agent("car", "ego", z=12.0, turning="left"),))
    moved = edit_scene(near, "move_front_car")
    assert moved.agents[0].region == "left" and moved.agents[0].turning is None
    assert "s_obstacle_car" not in _keys(moved) and "no_l_obstacle" in _keys(moved)  # now it blocks the left lane
    assert edit_scene(Scene(Road(), agents=(Agent("car", "ego", z=12.0),)), "move_front_car") is None  # no side lane
    assert edit_scene(Scene(ROAD, agents=(Agent("pedestrian", "ego", z=12.0),)), "move_front_car") is None


def test_removing_a_bystander_changes_no_label():
    # The far pedestrian ahead causes nothing, but without it "the road is clear": not a bystander.
    scene = Scene(ROAD, agents=(Agent("pedestrian", "ego", z=40.0), Agent("car", "right_sidewalk", z=30.0)))
    edited = edit_scene(scene, "remove_bystander")
    assert edited.agents == (scene.agents[0],) and labels_for(edited) == labels_for(scene)
    assert edit_scene(Scene(ROAD, agents=(Agent("pedestrian", "ego", z=40.0),)), "remove_bystander") is None
    with pytest.raises(ValueError, match="unknown edit"):
        edit_scene(scene, "repaint")


def test_synth_writes_the_edited_copies_relabelled(tiny_root):
    edits = read_edits(tiny_root, "test_edits")
    test = {s.file_name: s for s in read_split(tiny_root, "test").samples}
    copies = {s.file_name: s for s in read_split(tiny_root, "test_edits").samples}
    assert edits and {e.kind for e in edits} <= set(EDIT_KINDS)
    assert {e.name for e in edits} == set(copies) and {e.original for e in edits} <= set(test)
    for e in edits:
        original, copy = test[e.original], copies[e.name]
        changed = (original.actions + original.explanations) != (copy.actions + copy.explanations)
        assert changed or e.kind != "switch_light"  # a red light turned green always changes the labels
        if e.kind == "remove_bystander":
            assert not changed
    assert read_edits(tiny_root, "sealed_edits")  # the sealed split has its own
    with pytest.raises(DatasetError, match="no list of counterfactual"):
        read_edits(tiny_root, "dev_edits")


def test_flip_accuracy_and_stability():
    t = torch.tensor
    before_true, after_true = t([[1, 0, 1]]).bool(), t([[0, 0, 1]]).bool()  # the edit changes label 0
    follows = pair_scores(t([[1, 0, 1]]).bool(), t([[0, 0, 1]]).bool(), before_true, after_true)
    assert follows == {"flip_accuracy": 1.0, "stability": 1.0, "changed": 1, "kept": 2}
    # Right on the copy but already wrong on the original: no flip; a kept label that moves: unstable.
    wrong = pair_scores(t([[0, 1, 1]]).bool(), t([[0, 0, 1]]).bool(), before_true, after_true)
    assert wrong["flip_accuracy"] == 0.0 and wrong["stability"] == 0.5
    assert pair_scores(before_true, before_true, before_true, before_true)["flip_accuracy"] is None


def test_counterfactual_metrics_per_kind_and_part():
    n = 4 + len(EXPLANATION_KEYS)
    base = torch.zeros(n, dtype=torch.bool)
    stop = base.clone()
    stop[1] = True  # the stop action
    labels = {"a.jpg": stop, "a-remove_cause.jpg": base, "a-remove_bystander.jpg": stop}
    edits = [
        Edit("a-remove_cause.jpg", "a.jpg", "remove_cause"),
        Edit("a-remove_bystander.jpg", "a.jpg", "remove_bystander"),
        Edit("gone.jpg", "a.jpg", "remove_cause"),
    ]  # its frame was dropped by the reader: left out
    predicted = dict(labels)  # a perfect model
    values = counterfactual_metrics(edits, predicted, labels)
    assert values["test/counterfactual/pairs"] == 2 and values["test/counterfactual/remove_cause/pairs"] == 1
    assert values["test/counterfactual/flip_accuracy"] == values["test/counterfactual/action_flip_accuracy"] == 1.0
    assert "test/counterfactual/explanation_flip_accuracy" not in values  # no explanation changed
    assert "test/counterfactual/remove_bystander/flip_accuracy" not in values
    assert values["test/counterfactual/remove_bystander/stability"] == 1.0
    # A model that ignores the edit: never flips, always stable.
    blind = {name: labels["a.jpg"] for name in labels}
    values = counterfactual_metrics(edits, blind, labels)
    assert values["test/counterfactual/flip_accuracy"] == 0.0 and values["test/counterfactual/stability"] == 1.0
    assert counterfactual_metrics(edits, {}, labels) == {}


def _fit_and_test(root, experiment: str):
    """The demo config, tiny, trained one step and tested: (its CLI arguments, the fit's CLI)."""
    base = ["--config", str(CONFIGS / "demo/demo.yaml"), "--data.root", str(root), *TINY_DATA, *TINY_DETECTOR]
    base += ["--experiment", experiment]
    fit = cli_main(["fit", *base, "--trainer.max_epochs", "1", "--trainer.max_steps", "1"])
    cli_main(["test", *base, "--ckpt_path", "last", "--num_renders", "0"])
    return base, fit


def test_oia_test_logs_the_counterfactual_metrics_and_the_sealed_split_is_a_run_of_its_own(
    tiny_root, mlflow_store, in_tmp_cwd
):
    base, fit = _fit_and_test(tiny_root, "counterfactual-test")
    run = tracking.client().get_run(fit.trainer.logger.run_id)
    pairs = len(read_edits(tiny_root, "test_edits"))
    assert run.data.metrics["test/counterfactual/pairs"] == pairs
    assert 0 <= run.data.metrics["test/counterfactual/stability"] <= 1
    assert {f"test/counterfactual/{k}/pairs" for k in {e.kind for e in read_edits(tiny_root, "test_edits")}} <= set(
        run.data.metrics
    )

    sealed = cli_main(["test", *base, "--ckpt_path", "last", "--num_renders", "0", "--data.test_split", "sealed"])
    sealed_run = tracking.client().get_run(sealed.trainer.logger.run_id)
    assert sealed_run.info.run_id != run.info.run_id  # the dev figures of the training run stay as they were
    assert sealed_run.data.params["data.test_split"] == "sealed"
    assert sealed_run.data.tags["oia.checkpoint_run"] == run.info.run_id
    assert sealed_run.data.metrics["test/counterfactual/pairs"] == len(read_edits(tiny_root, "sealed_edits"))
    assert tracking.client().get_run(run.info.run_id).data.metrics["test/counterfactual/pairs"] == pairs


def test_oracle_objects_know_the_boxes_of_the_edited_and_sealed_frames(tiny_root):
    from oia_lightning.data.object_labels import OracleObjects

    frames = OracleObjects(str(tiny_root)).frames
    edited = {e.name for split in ("test_edits", "sealed_edits") for e in read_edits(tiny_root, split)}
    sealed = {s.file_name for s in read_split(tiny_root, "sealed").samples}
    assert edited | sealed <= set(frames)  # an oracle row sees the copies' boxes, not none


def test_oia_test_scores_each_driving_condition_and_the_counts_add_up(tiny_root, mlflow_store, in_tmp_cwd):
    import json

    from oia_lightning.evaluation.conditions import group_name, read_conditions

    test = {s.file_name for s in read_split(tiny_root, "test").samples}
    conditions = {n: c for n, c in read_conditions(tiny_root, "test").items() if n in test}
    assert set(conditions) == test and group_name("timeofday", "dawn/dusk") == "timeofday_dawn_dusk"
    # One frame loses its attributes: counted as unlabelled, never guessed.
    labels = tiny_root / "labels" / "det_20" / "det_test.json"
    frames = json.loads(labels.read_text())
    victim = next(f for f in frames if f["name"] in test)
    saved = labels.read_text()
    victim["attributes"] = {}
    labels.write_text(json.dumps(frames))
    try:
        _, fit = _fit_and_test(tiny_root, "conditions-test")
    finally:
        labels.write_text(saved)
    metrics = tracking.client().get_run(fit.trainer.logger.run_id).data.metrics
    assert metrics["test/condition/unlabelled_frames"] == 1
    for attribute in ("weather", "scene", "timeofday"):
        counts = {
            k: v for k, v in metrics.items() if k.startswith(f"test/condition/{attribute}_") and k.endswith("/frames")
        }
        assert counts and sum(counts.values()) + 1 == len(test), attribute  # every test frame once per attribute
    assert any(k.endswith("/action_mf1") for k in metrics if k.startswith("test/condition/timeofday_"))
