"""Table 6's single action: the derivation rule, the label file on the data module, the softmax head."""

from __future__ import annotations

import json

import pytest
import torch
from fixtures_oia import actions, make_root, reasons
from torch.nn import functional as F

from oia_lightning.data.bdd_oia import DatasetError
from oia_lightning.data.datamodule import OIADataModule
from oia_lightning.evaluation.thresholds import tune_thresholds
from oia_lightning.labels import ACTION_KEYS, single_action
from oia_lightning.models.backbones import ResNetBackbone
from oia_lightning.models.heads import GlobalHead
from oia_lightning.models.oia_module import OIAModule, OIAOutput


def _idx(key: str) -> int:
    return ACTION_KEYS.index(key)


@pytest.mark.parametrize(
    ("acts", "why", "expected"),
    [
        (("stop", "left"), ("l_on_turn_lane",), "stop"),  # stopping overrides everything
        (("forward", "left"), ("l_on_turn_lane",), "left"),  # on the turn lane and allowed: turns
        (("forward", "left"), ("l_front_car_turning",), "forward"),  # may turn, not on the lane: goes on
        (("forward", "right"), ("r_on_turn_lane",), "right"),
        (("left", "right"), (), "left"),  # neither forward nor stop: the first possible turn
        (("right",), (), "right"),
        ((), (), "forward"),  # an all-zero row
    ],
)
def test_single_action_rule(acts, why, expected):
    assert single_action(actions(*acts), reasons(*why)) == _idx(expected)


def test_label_file_is_served_and_flipped_with_the_image(tmp_path):
    root = make_root(tmp_path / "root")
    dm = OIADataModule(str(root), num_workers=0)
    names = [s.file_name for s in dm.split_data("train").samples]
    labels = tmp_path / "single.json"
    labels.write_text(json.dumps({names[0]: "left", names[1]: "S"}))  # keys or letters; others unknown

    plain = OIADataModule(str(root), num_workers=0, single_action_labels=str(labels)).dataset("train")
    flipped = OIADataModule(str(root), num_workers=0, hflip=1.0, single_action_labels=str(labels)).dataset("train")
    by_name = {
        plain[i]["file_name"]: (plain[i]["single_action"], flipped[i]["single_action"]) for i in range(len(plain))
    }
    assert by_name[names[0]] == (_idx("left"), _idx("right"))  # mirrored with the frame
    assert by_name[names[1]] == (_idx("stop"), _idx("stop"))
    assert by_name[names[2]] == (-1, -1)  # not in the file: no action target

    batch = next(
        iter(OIADataModule(str(root), batch_size=4, num_workers=0, single_action_labels=str(labels)).train_dataloader())
    )
    assert batch["single_action"].dtype == torch.long and batch["single_action"].shape == (4,)


def test_bad_label_file_is_named(tmp_path):
    labels = tmp_path / "single.json"
    labels.write_text(json.dumps({"a.jpg": "reverse"}))
    with pytest.raises(DatasetError, match="single.json.*a.jpg.*reverse"):
        OIADataModule(str(tmp_path), single_action_labels=str(labels))


@pytest.fixture(scope="module")
def softmax_model():
    return OIAModule(
        ResNetBackbone("resnet18", weights=None, input_size=(32, 32)), GlobalHead(hidden=None), action_loss="softmax"
    )


def _batch(n=3):
    acts = torch.tensor([actions("stop", "left"), actions("forward", "left"), actions("forward")], dtype=torch.float32)[
        :n
    ]
    why = torch.tensor([reasons(), reasons("l_on_turn_lane"), reasons()], dtype=torch.float32)[:n]
    return {"actions": acts, "explanations": why}


def test_softmax_loss_is_cross_entropy_on_the_derived_action(softmax_model):
    logits = torch.randn(3, 4)
    out = OIAOutput(logits, torch.zeros(3, 21), features=None)
    loss = softmax_model.losses(out, _batch())["action_loss"]
    expected = F.cross_entropy(logits, torch.tensor([_idx("stop"), _idx("left"), _idx("forward")]))
    assert torch.allclose(loss, expected)

    # A label file's targets win; -1 (a frame it does not name) takes no part; none known -> 0.
    batch = {**_batch(), "single_action": torch.tensor([_idx("right"), -1, _idx("forward")])}
    loss = softmax_model.losses(out, batch)["action_loss"]
    assert torch.allclose(loss, F.cross_entropy(logits[[0, 2]], torch.tensor([_idx("right"), _idx("forward")])))
    batch["single_action"] = torch.full((3,), -1)
    assert softmax_model.losses(out, batch)["action_loss"].item() == 0


def test_softmax_prediction_is_the_one_hot_argmax(softmax_model):
    logits = torch.tensor([[0.1, 2.0, -1.0, 0.0], [-5.0, -6.0, -4.0, -7.0]])
    decided = softmax_model.action_decision_logits(OIAOutput(logits, torch.zeros(2, 21), features=None))
    assert decided.tolist() == [[-1, 1, -1, -1], [-1, -1, 1, -1]]
    assert (decided > 0).sum(dim=1).tolist() == [1, 1]  # exactly one action predicted per image


def test_tuned_thresholds_maximise_f1_per_class():
    probs = torch.tensor([[0.9, 0.30], [0.8, 0.20], [0.35, 0.6], [0.1, 0.7]])
    true = torch.tensor([[1, 0], [1, 0], [1, 1], [0, 0]])
    thr = tune_thresholds(probs, true)
    # class 0: any t in [0.1, 0.35) catches the three positives and not the negative (F1 = 1); 0.3 is closest to 0.5
    # class 1: the positive (0.6) is below a negative (0.7): the best is both predicted (F1 = 2/3) for any
    # t in [0.3, 0.6); of those 0.5 is closest to 0.5
    assert thr.tolist() == pytest.approx([0.30, 0.50])
    # nothing to find (no positives, no predictions at any t >= max prob): keeps 0.5
    assert tune_thresholds(torch.tensor([[0.01]]), torch.tensor([[0]])).tolist() == pytest.approx([0.5])


def _rows(action_loss: str, action_logits: list[float]):
    from oia_lightning.models.backbones import BackboneOutput, ResNetBackbone
    from oia_lightning.models.heads import GlobalHead
    from oia_lightning.models.oia_module import OIAModule, OIAOutput

    model = OIAModule(
        ResNetBackbone("resnet18", weights=None, input_size=(32, 32)), GlobalHead(hidden=None), action_loss=action_loss
    )
    out = OIAOutput(
        torch.tensor([action_logits]), torch.tensor([[1e-9] + [-3.0] * 20]), BackboneOutput(torch.zeros(1, 512, 1, 1))
    )
    (row,) = model.prediction_rows(out, {"file_name": ["a.jpg"]})
    return model, out, row


def _scored(model, out) -> tuple[list[str], list[str]]:
    """The actions and explanations the test metrics count as predicted (true positives against all-ones)."""
    from oia_lightning.labels import ACTION_KEYS, EXPLANATION_KEYS
    from oia_lightning.metrics import MultilabelF1Scores

    found = []
    for keys, logits in ((ACTION_KEYS, model.action_decision_logits(out)), (EXPLANATION_KEYS, out.explanation_logits)):
        metric = MultilabelF1Scores(len(keys))
        metric.update(logits, torch.ones_like(logits))
        found.append([k for k, tp in zip(keys, metric.tp.tolist()) if tp])
    return found[0], found[1]


def test_predict_writes_the_softmax_heads_argmax_and_softmax():
    from oia_lightning.outputs.explain import prediction_record

    model, out, row = _rows("softmax", [2.0, 1.0, 3.0, -1.0])  # every sigmoid but R's is above 0.5
    record = prediction_record(row)
    torch.testing.assert_close(
        torch.tensor(list(record["actions"].values())),
        torch.softmax(torch.tensor([2.0, 1.0, 3.0, -1.0]), 0),
        atol=1e-6,
        rtol=0,
    )
    assert record["predicted_actions"] == ["left"] == _scored(model, out)[0]
    assert record["text"].startswith("Turn or change lane left") and "Move forward" not in record["text"]


def test_predict_writes_what_the_metrics_score_at_the_edge():
    from oia_lightning.outputs.explain import prediction_record

    # A logit of 1e-9 is a prediction for the metrics (logit > 0); its float32 sigmoid is exactly 0.5.
    model, out, row = _rows("bce", [1e-9, -1e-9, 0.0, 5.0])
    assert float(row.actions[0]) == 0.5
    record = prediction_record(row)
    actions, explanations = _scored(model, out)
    assert record["predicted_actions"] == actions == ["forward", "right"]
    assert record["predicted_explanations"] == explanations == ["f_follow_traffic"]


def test_the_action_rule_follows_the_config_key_and_answers_its_readers():
    from oia_lightning.evaluation.calibration import Calibration
    from oia_lightning.evaluation.thresholds import ValTunedThresholds
    from oia_lightning.models.action_rule import MULTI_LABEL, SINGLE_ACTION, action_rule

    assert action_rule("bce") is MULTI_LABEL and action_rule("softmax") is SINGLE_ACTION
    with pytest.raises(ValueError, match="action_loss must be one of bce, softmax, got 'sigmoid'"):
        action_rule("sigmoid")
    logits = torch.tensor([[0.1, 2.0, -1.0, 0.0]])
    assert MULTI_LABEL.thresholded and not SINGLE_ACTION.thresholded
    torch.testing.assert_close(MULTI_LABEL.probabilities(logits), torch.sigmoid(logits))
    torch.testing.assert_close(SINGLE_ACTION.probabilities(logits), torch.softmax(logits, 1))
    assert MULTI_LABEL.decisions(logits).tolist() == [[True, True, False, False]]
    assert SINGLE_ACTION.decisions(logits).tolist() == [[False, True, False, False]]
    # The module and the test-time callbacks ask the rule the config names.
    out = OIAOutput(logits, torch.zeros(1, 21), features=None)
    for loss, rule in (("bce", MULTI_LABEL), ("softmax", SINGLE_ACTION)):
        model = OIAModule(
            ResNetBackbone("resnet18", weights=None, input_size=(32, 32)), GlobalHead(hidden=None), action_loss=loss
        )
        assert model.action_rule is rule and model.hparams.action_loss == loss  # the config key stays
        torch.testing.assert_close(model.action_probabilities(out), rule.probabilities(logits))
        calibrated, _ = Calibration._logits(model, out)
        assert (calibrated is None) == (loss == "softmax")  # no per-action probability to calibrate
        torch.testing.assert_close(ValTunedThresholds._scores(model, out)[0], rule.decision_logits(logits))
