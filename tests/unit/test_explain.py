"""The sentence builder for every explanation key, thresholds files, and the JSON record of one image."""

import json
from dataclasses import replace
from pathlib import Path

import pytest
import torch

from oia_lightning.labels import ACTION_KEYS, ACTIONS, EXPLANATION_KEYS, EXPLANATIONS, GROUP_HEADINGS, Group
from oia_lightning.models.action_rule import SINGLE_ACTION
from oia_lightning.models.prediction import PredictionRow
from oia_lightning.outputs.explain import Thresholds, class_name, explanation_text, prediction_record

_ACTION_OF = {
    Group.FORWARD: "forward",
    Group.STOP: "stop",
    Group.LEFT: "left",
    Group.RIGHT: "right",
    Group.NOT_LEFT: "left",
    Group.NOT_RIGHT: "right",
}
_SENTENCE_OF = {a.key: a.sentence for a in ACTIONS}
# The JSON lines oia predict wrote for the rows of _full_rows when a row was a dict of optional keys.
GOLDEN = Path(__file__).with_name("golden_prediction_records.jsonl")


@pytest.mark.parametrize("explanation", EXPLANATIONS, ids=lambda e: e.key)
def test_every_explanation_reads_under_its_action(explanation):
    action = _ACTION_OF[explanation.group]
    if explanation.group in (Group.NOT_LEFT, Group.NOT_RIGHT):
        # "X is not possible" when X is not predicted (here: stop is)
        text = explanation_text(["stop"], [explanation.key])
        assert text == f"Stop or slow down. {GROUP_HEADINGS[explanation.group]}: {explanation.sentence}."
        # with X predicted it contradicts the action: still said, marked as such
        text = explanation_text([action], [explanation.key])
        assert text == (
            f"{_SENTENCE_OF[action]}. Also predicted: {explanation.sentence} "
            f"({GROUP_HEADINGS[explanation.group].lower()})."
        )
    else:
        assert explanation_text([action], [explanation.key]) == f"{_SENTENCE_OF[action]}: {explanation.sentence}."
        # without its action the explanation is not dropped
        other = "stop" if action != "stop" else "forward"
        text = explanation_text([other], [explanation.key])
        assert text.startswith(f"{_SENTENCE_OF[other]}. Also predicted: {explanation.sentence} (")


def test_the_issue_example():
    text = explanation_text(["stop"], ["s_traffic_light", "s_obstacle_person", "no_l_solid_line"])
    assert text == (
        "Stop or slow down: a pedestrian is in the way; the traffic light is red. "
        "Turn left is not possible: solid line on the left."
    )


def test_every_explanation_is_said_once():
    text = explanation_text(ACTION_KEYS, EXPLANATION_KEYS)
    for e in EXPLANATIONS:
        assert text.count(e.sentence) == 1, e.key
    # grouped in action order
    positions = [text.index(a.sentence) for a in ACTIONS]
    assert positions == sorted(positions)


def test_nothing_predicted_and_unknown_keys():
    assert explanation_text([], []) == "No action predicted."
    assert explanation_text(["forward"], []) == "Move forward."
    with pytest.raises(ValueError, match="fly"):
        explanation_text(["fly"], [])


def test_thresholds_file(tmp_path):
    path = tmp_path / "t.json"
    path.write_text(json.dumps({"actions": {"left": 0.3}, "no_r_lane": 0.7}))
    t = Thresholds.load(path)
    assert t.actions["left"] == 0.3 and t.actions["forward"] == 0.5 and t.explanations["no_r_lane"] == 0.7
    assert t.source == str(path)
    assert t.predicted([0.5, 0.51, 0.31, 0.2], "actions") == ["stop", "left"]  # strictly greater
    for bad, match in (({"lefty": 0.3}, "unknown label"), ({"left": 1.5}, r"\(0, 1\)"), ([0.5], "object")):
        path.write_text(json.dumps(bad))
        with pytest.raises(ValueError, match=match):
            Thresholds.load(path)


def _row(**extra) -> PredictionRow:
    explanations = torch.tensor([0.1] * 21)
    explanations[EXPLANATION_KEYS.index("f_road_clear")] = 0.8
    row = PredictionRow(
        "a.jpg",
        torch.tensor([0.9, 0.2, 0.6, 0.1]),
        explanations,
        boxes=torch.tensor([[10.0, 20.0, 30.0, 40.0], [0.0, 0.0, 56.0, 32.0], [5.0, 5.0, 6.0, 6.0]]),
        scores=torch.tensor([0.9, 0.8, 0.3]),
        classes=torch.tensor([3, 9, 1]),
        selected=torch.tensor([1, 0]),
        selection_scores=torch.tensor([0.5, 2.0, -1.0]),
        orig_size=torch.tensor([64, 112]),
        input_size=torch.tensor([32, 56]),
    )
    return replace(row, **extra)


def test_record_schema_boxes_in_original_pixels_and_ranks():
    from oia_lightning.labels import DETECTION_CLASSES

    rec = prediction_record(_row(), classes=list(DETECTION_CLASSES))
    json.dumps(rec, allow_nan=False)
    assert rec["image_size"] == [64, 112]
    assert rec["predicted_actions"] == ["forward", "left"]
    assert rec["predicted_explanations"] == ["f_road_clear"]
    assert rec["text"] == "Move forward: the road is clear. Turn or change lane left."
    assert list(rec["actions"]) == list(ACTION_KEYS) and list(rec["explanations"]) == list(EXPLANATION_KEYS)
    boxes = [o["box"] for o in rec["objects"]]
    assert boxes[0] == [20.0, 40.0, 60.0, 80.0]  # input 32x56 -> original 64x112: twice as large
    assert boxes[1] == [0.0, 0.0, 112.0, 64.0]
    assert [o["class"] for o in rec["objects"]] == ["car", "traffic light", "pedestrian"]
    assert [(o["selected"], o["rank"]) for o in rec["objects"]] == [(True, 2), (True, 1), (False, None)]
    assert [o["selection_score"] for o in rec["objects"]] == [0.5, 2.0, -1.0]
    assert rec["thresholds"]["source"] == "default" and set(rec["thresholds"]["actions"].values()) == {0.5}
    assert "true_actions" not in rec


def test_record_with_labels_unknown_classes_and_no_selection():
    true_a = torch.tensor([1.0, 0.0, 0.0, 1.0])
    true_e = torch.zeros(21)
    true_e[EXPLANATION_KEYS.index("no_l_lane")] = 1
    rec = prediction_record(
        _row(true_actions=true_a, true_explanations=true_e, selection_scores=None), classes=None, selects_objects=False
    )
    assert rec["true_actions"] == ["forward", "right"] and rec["true_explanations"] == ["no_l_lane"]
    assert [o["class"] for o in rec["objects"]] == ["3", "9", "1"]
    assert not any(o["selected"] for o in rec["objects"]) and all(o["selection_score"] is None for o in rec["objects"])
    assert class_name(0, ["car"]) == "0" and class_name(1, ["car"]) == "car"


def test_record_without_objects():
    row = replace(_row(), boxes=None, scores=None, classes=None, selected=None, selection_scores=None)
    rec = prediction_record(row)
    assert rec["objects"] == []


def test_a_record_names_the_cut_its_models_decisions_make():
    # A model whose loss weighs an explanation's positives w times decides it above 1 / (1 + w).
    cuts = torch.full((21,), 0.5)
    cuts[0] = 0.2
    decisions = torch.zeros(21, dtype=torch.bool)
    decisions[0] = True
    rec = prediction_record(_row(explanation_cuts=cuts, explanation_decisions=decisions))
    assert rec["predicted_explanations"] == [EXPLANATION_KEYS[0]]
    assert rec["thresholds"]["explanations"][EXPLANATION_KEYS[0]] == 0.2
    assert rec["thresholds"]["explanations"]["f_road_clear"] == 0.5 and rec["thresholds"]["source"] == "default"
    # A thresholds file decides instead, and is what the record names.
    tuned = Thresholds(explanations=dict.fromkeys(EXPLANATION_KEYS, 0.05), source="t.json")
    assert prediction_record(_row(explanation_cuts=cuts), thresholds=tuned)["thresholds"]["explanations"][
        EXPLANATION_KEYS[0]
    ] == pytest.approx(0.05)


def _full_rows() -> tuple[PredictionRow, PredictionRow]:
    """A row with every field set (a video frame of a model with evidence, attention and cells),
    and one with the required fields alone."""
    g = torch.Generator().manual_seed(0)
    e = torch.rand(21, generator=g) * 0.6
    logits = torch.logit(e)
    cuts = torch.full((21,), 0.5)
    cuts[3] = 0.25
    row = PredictionRow(
        file_name="frame.jpg",
        actions=torch.tensor([0.9, 0.2, 0.6, 0.1]),
        explanations=e,
        explanation_logits=logits,
        action_decisions=torch.tensor([True, False, True, False]),
        explanation_decisions=logits > 0,
        explanation_cuts=cuts,
        boxes=torch.tensor([[10.0, 20.0, 30.0, 40.0], [0.0, 0.0, 56.0, 32.0], [5.0, 5.0, 6.0, 6.0]]),
        scores=torch.tensor([0.9, 0.8, 0.3]),
        classes=torch.tensor([3, 9, 1]),
        selected=torch.tensor([1, 0]),
        selection_scores=torch.tensor([0.5, 2.0, float("-inf")]),
        evidence_objects=torch.tensor([1, 0]),
        evidence=torch.randn(2, 21, generator=g),
        attention=torch.rand(2, 21, generator=g),
        cell_evidence=torch.randn(6, 21, generator=g),
        cell_grid=(2, 3),
        orig_size=torch.tensor([64, 112]),
        input_size=torch.tensor([32, 56]),
        frame_index=torch.tensor(6),
        time_s=torch.tensor(0.6, dtype=torch.float64),
        true_actions=torch.tensor([1.0, 0.0, 0.0, 1.0]),
        true_explanations=(torch.rand(21, generator=g) > 0.7).float(),
    )
    return row, PredictionRow("bare.jpg", torch.tensor([0.2, 0.7, 0.1, 0.6]), e.flip(0))


def test_the_typed_row_writes_the_json_lines_the_dict_row_wrote():
    row, bare = _full_rows()
    tuned = Thresholds(
        actions={"forward": 0.95, "stop": 0.1, "left": 0.5, "right": 0.5},
        explanations=dict.fromkeys(EXPLANATION_KEYS, 0.45),
        source="t.json",
    )
    records = [
        prediction_record(row, None, ["car", "bus", "person", "x", "y", "z", "a", "b", "light"]),
        # The softmax head's actions are its argmax whatever a thresholds file says; pooled objects: none selected.
        prediction_record(replace(row, action_rule=SINGLE_ACTION), tuned, None, selects_objects=False),
        prediction_record(row, tuned),
        prediction_record(bare),
    ]
    lines = "".join(json.dumps(r, allow_nan=False) + "\n" for r in records)
    assert lines == GOLDEN.read_text()  # byte for byte
    assert records[1]["predicted_actions"] == ["forward", "left"] and records[2]["predicted_actions"] == [
        "stop",
        "left",
    ]
