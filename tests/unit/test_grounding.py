"""Evidence per explanation (occlusion of one kept object), the grounding score against the causes,
and calibration (ECE, the val temperature): the numbers on hand-made inputs."""

from __future__ import annotations

import math
from dataclasses import replace
from types import SimpleNamespace

import pytest
import torch

from oia_lightning.data.causes import Cause
from oia_lightning.evaluation.calibration import (
    Calibration,
    expected_calibration_error,
    fit_temperature,
    group_errors,
    reliability,
)
from oia_lightning.evaluation.grounding import ALL as ALL_NAMES
from oia_lightning.evaluation.grounding import RECALL_NAMES, explanation_scores, frame_scores, near_boxes, recall_scores
from oia_lightning.labels import EXPLANATION_KEYS
from oia_lightning.models.action_rule import MULTI_LABEL
from oia_lightning.models.evidence import cell_evidence, object_attention, object_evidence
from oia_lightning.models.oia_module import OIAOutput
from oia_lightning.models.prediction import PredictionRow
from oia_lightning.models.selectors import Selection

RED = EXPLANATION_KEYS.index("s_traffic_light")
CLEAR = EXPLANATION_KEYS.index("f_road_clear")
LEFT_SOLID = EXPLANATION_KEYS.index("no_l_solid_line")


# --- evidence ------------------------------------------------------------------------------------


class SumHead(torch.nn.Module):
    """Explanation logits = sum over slots of (slot j's mean feature x weight j + bias j if the slot
    is real): it reads both the features (as OIAHead) and the mask (as LabelQueryHead)."""

    attention = None  # it does not attend (the head contract)

    def __init__(self, weights: torch.Tensor, bias: torch.Tensor) -> None:
        super().__init__()
        self.weights, self.bias = weights, bias  # (k, 21) each

    def forward(self, sel: Selection):
        per_slot = sel.features.mean(dim=(2, 3, 4))[..., None] * self.weights + sel.mask[..., None] * self.bias
        return per_slot.sum(1)[:, :4], per_slot.sum(1)


def test_the_evidence_of_a_slot_is_what_removing_it_does_to_each_logit() -> None:
    torch.manual_seed(0)
    k = 3
    features = torch.rand(2, k, 4, 7, 7)
    mask = torch.tensor([[True, True, True], [True, True, False]])
    features[1, 2] = 0  # an empty slot, as the selectors leave it
    sel = Selection(features, mask, torch.tensor([[0, 2, 1], [1, 0, -1]]))
    head = SumHead(torch.randn(k, 21), torch.randn(k, 21))
    _, logits = head(sel)
    module = SimpleNamespace(selector=object(), head=head, has_object_slots=True)
    evidence = object_evidence(module, OIAOutput(logits[:, :4], logits, None, sel))
    expected = (features.mean(dim=(2, 3, 4))[..., None] * head.weights + head.bias) * mask[
        ..., None
    ]  # each slot's own term
    assert evidence.shape == (2, k, 21)
    torch.testing.assert_close(evidence, expected)
    assert (evidence[1, 2] == 0).all()
    module.has_object_slots = False
    assert object_evidence(module, OIAOutput(logits[:, :4], logits, None, sel)) is None


# --- the grounding score ---------------------------------------------------------------------------


def test_hit_at_1_and_3_the_references_and_the_deletion_drop() -> None:
    boxes = torch.tensor([[0.0, 0, 10, 10], [50, 50, 60, 60], [100, 0, 110, 10]])
    cause = torch.tensor([[1.0, 1, 10, 10]])  # IoU 0.81 with box 0, none with the others
    weights = torch.tensor([0.5, 2.0, -1.0])  # the model's top evidence is box 1: a miss
    scores = torch.tensor([0.9, 0.5, 0.7])  # the detector's best box is box 0: a hit
    got = explanation_scores(boxes, scores, weights, logit=1.0, cause_boxes=cause)
    assert got["hit1"] == 0.0 and got["hit3"] == 1.0
    assert got["hit1_random"] == pytest.approx(1 / 3) and got["hit1_score"] == 1.0
    sig = lambda x: 1 / (1 + math.exp(-x))  # noqa: E731
    assert got["deletion_top"] == pytest.approx(sig(1.0) - sig(1.0 - 2.0))
    assert got["deletion_random"] == pytest.approx(sum(sig(1.0) - sig(1.0 - w) for w in (0.5, 2.0, -1.0)) / 3)
    # IoU below 0.5 is no hit
    assert explanation_scores(boxes, scores, weights, 1.0, torch.tensor([[0.0, 0, 10, 30]]))["hit3"] == 0.0


def _row(decided: list[int], true: list[int]) -> PredictionRow:
    e = torch.zeros(21)
    decisions = torch.zeros(21, dtype=torch.bool)
    truth = torch.zeros(21)
    decisions[decided] = True
    truth[true] = 1
    evidence = torch.zeros(2, 21)
    evidence[:, RED] = torch.tensor([0.1, 3.0])  # kept object 1 (the light) argues for the red light
    return PredictionRow(
        "a.jpg",
        torch.full((4,), 0.5),
        torch.sigmoid(e),
        explanation_logits=e,
        explanation_decisions=decisions,
        true_explanations=truth,
        boxes=torch.tensor([[5.0, 5, 10, 10], [20, 2, 24, 12], [0, 0, 1, 1]]),
        scores=torch.tensor([0.9, 0.8, 0.3]),
        evidence_objects=torch.tensor([0, 1]),
        evidence=evidence,
        orig_size=torch.tensor([40, 60]),
        input_size=torch.tensor([20, 30]),  # the model saw half size
    )


def test_a_frame_scores_its_true_predicted_explanations_with_a_cause_in_the_frame_s_pixels() -> None:
    causes = {"s_traffic_light": Cause(boxes=((40.0, 4.0, 48.0, 24.0),)), "f_road_clear": None}
    scored = frame_scores(_row([RED, CLEAR], [RED, CLEAR]), causes)
    assert [key for key, _ in scored] == ["s_traffic_light"]  # road clear has no single cause
    assert scored[0][1]["hit1"] == 1.0  # box 1 at twice its size is the cause box
    # Not predicted: scored in the one set every model shares (the recall form) only.
    ((key, values),) = frame_scores(_row([], [RED]), causes)
    assert key == "s_traffic_light" and set(values) == set(RECALL_NAMES)
    assert values["all_hit1"] == 1.0 and values["all_hit1_random"] == 0.5  # its evidence still points at the light
    assert frame_scores(_row([RED], []), causes) == []  # not true
    assert frame_scores(_row([RED], [RED]), {"s_traffic_light": Cause()}) == []  # its cause is out of the frame


# --- calibration -----------------------------------------------------------------------------------


def test_ece_is_zero_when_probabilities_are_frequencies_and_the_gap_when_overconfident() -> None:
    p = torch.tensor([0.3] * 10 + [0.8] * 10)
    t = torch.tensor([1.0] * 3 + [0.0] * 7 + [1.0] * 8 + [0.0] * 2)
    assert expected_calibration_error(p, t) == pytest.approx(0.0, abs=1e-6)  # float32 0.3 and 0.8
    assert expected_calibration_error(torch.full((10,), 0.9), torch.tensor([1.0, 0.0] * 5)) == pytest.approx(0.4)
    count, conf, share = reliability(p, t, bins=10)
    assert count.sum() == 20 and count[3] == 10 and share[8] == pytest.approx(0.8)


def test_the_val_temperature_undoes_an_overconfident_scale() -> None:
    g = torch.Generator().manual_seed(0)
    z = torch.randn(20000, generator=g) * 2
    targets = (torch.rand(20000, generator=g) < torch.sigmoid(z)).float()
    assert fit_temperature(3 * z, targets) == pytest.approx(3.0, rel=0.1)
    raw = expected_calibration_error(torch.sigmoid(3 * z), targets)
    fixed = expected_calibration_error(torch.sigmoid(3 * z / fit_temperature(3 * z, targets)), targets)
    assert fixed < 0.02 < raw


def test_group_errors_name_every_group_and_leave_out_a_softmax_head_s_actions() -> None:
    e = (torch.rand(8, 21), torch.ones(8, 21))
    with_actions = group_errors((torch.rand(8, 4), torch.zeros(8, 4)), e)
    assert set(with_actions) == {
        "ece_actions",
        "ece_explanations",
        "ece_all",
        "ece_F",
        "ece_S",
        "ece_L",
        "ece_R",
        "ece_not_L",
        "ece_not_R",
    }
    assert "ece_actions" not in group_errors(None, e)


class _Logged(SimpleNamespace):
    """A module with the one attribute and the one method the callback uses."""

    def log_dict(self, values, sync_dist=False) -> None:
        self.values = values


def _test_ece(batches: list[dict], world_size: int = 1) -> dict[str, float]:
    callback, module = Calibration(), _Logged(action_rule=MULTI_LABEL, all_gather=lambda t: t[None])
    trainer = SimpleNamespace(datamodule=None, world_size=world_size, is_global_zero=True)
    callback.on_test_start(trainer, module)
    for i, batch in enumerate(batches):
        out = SimpleNamespace(action_logits=batch["a"], explanation_logits=batch["e"])
        callback.on_test_batch_end(
            trainer,
            module,
            out,
            {
                "actions": batch["ta"],
                "explanations": batch["te"],
                **({"padding": batch["padding"]} if "padding" in batch else {}),
            },
            i,
        )
    callback.on_test_epoch_end(trainer, module)
    return module.values


def test_the_test_ece_counts_every_frame_once_and_ddp_padding_never() -> None:
    g = torch.Generator().manual_seed(0)
    frames = {
        "a": torch.randn(6, 4, generator=g),
        "e": torch.randn(6, 21, generator=g) * 3,
        "ta": (torch.rand(6, 4, generator=g) > 0.5).float(),
        "te": (torch.rand(6, 21, generator=g) > 0.5).float(),
    }
    whole = _test_ece([frames])
    halves = _test_ece([{k: v[:4] for k, v in frames.items()}, {k: v[4:] for k, v in frames.items()}])
    # A padded copy of two frames with their labels flipped: only the padding flag keeps them out.
    padded = {k: torch.cat([v, 1 - v[:2] if k.startswith("t") else v[:2]]) for k, v in frames.items()}
    padded["padding"] = torch.tensor([False] * 6 + [True] * 2)
    for other in (halves, _test_ece([padded]), _test_ece([padded], world_size=2)):
        assert other == pytest.approx(whole)
    assert whole["test/ece_all"] > 0.1 and set(whole) >= {"test/ece_actions", "test_calibrated/ece_all"}


def test_label_queries_attention_is_the_decoder_s_own_pass_and_skips_empty_slots() -> None:
    from oia_lightning.models.heads import LabelQueryHead

    torch.manual_seed(0)
    head = LabelQueryHead(d_model=16, heads=2, layers=2, feedforward=32)
    head.build(in_channels=6, num_objects=3, scene_channels=5, scene_size=49)
    head.eval()
    mask = torch.tensor([[True, True, True], [True, False, False]])
    sel = Selection(
        torch.rand(2, 3, 6, 7, 7) * mask[..., None, None, None],
        mask,
        torch.tensor([[0, 1, 2], [0, -1, -1]]),
        scene=torch.rand(2, 5, 7, 7),
    )
    weights, (actions, explanations) = head.attention(sel)
    want_a, want_e = head(sel)
    torch.testing.assert_close(actions, want_a)
    torch.testing.assert_close(explanations, want_e)  # the same pass as forward, layer by layer
    assert weights.shape == (2, 25, 3 + 49)
    torch.testing.assert_close(weights.sum(-1), torch.ones(2, 25))
    assert (weights[1, :, 1:3] == 0).all()  # the empty slots get no attention
    module = SimpleNamespace(selector=object(), head=head, has_object_slots=True)
    per_object = object_attention(module, OIAOutput(want_a, want_e, None, sel))
    assert per_object.shape == (2, 3, 21)
    torch.testing.assert_close(per_object[0], weights[0, 4:, :3].T)
    assert (
        object_attention(
            SimpleNamespace(
                selector=object(), head=SumHead(torch.zeros(3, 21), torch.zeros(3, 21)), has_object_slots=True
            ),
            OIAOutput(want_a, want_e, None, sel),
        )
        is None
    )


def test_a_record_ranks_the_objects_by_evidence_and_by_attention_for_each_predicted_explanation() -> None:
    from oia_lightning.outputs.explain import prediction_record

    e = torch.full((21,), 0.1)
    e[RED] = 0.9
    evidence, attention = torch.zeros(2, 21), torch.zeros(2, 21)
    evidence[:, RED] = torch.tensor([0.2, 1.5])  # object 2 matters more when removed
    attention[:, RED] = torch.tensor([0.6, 0.1])  # but object 0 is looked at more
    row = PredictionRow(
        "a.jpg",
        torch.full((4,), 0.2),
        e,
        boxes=torch.tensor([[0.0, 0, 5, 5], [1, 1, 2, 2], [3, 3, 9, 9]]),
        scores=torch.tensor([0.9, 0.5, 0.4]),
        classes=torch.tensor([1, 2, 3]),
        evidence_objects=torch.tensor([0, 2]),
        evidence=evidence,
        attention=attention,
    )
    record = prediction_record(row)
    assert record["predicted_explanations"] == ["s_traffic_light"]
    assert record["evidence"] == {"s_traffic_light": [{"object": 2, "weight": 1.5}, {"object": 0, "weight": 0.2}]}
    assert record["attention"] == {"s_traffic_light": [{"object": 0, "weight": 0.6}, {"object": 2, "weight": 0.1}]}
    assert "attention" not in prediction_record(replace(row, attention=None))


def test_the_evidence_of_a_scene_cell_is_what_zeroing_it_does_after_the_scene() -> None:
    torch.manual_seed(0)
    scene = torch.rand(2, 3, 7, 7)
    weights = torch.randn(3, 49, 21)

    def decide(feats, hidden, file_names=None):  # logits linear in the scene, cell by cell
        e = torch.einsum("bcn,cnk->bk", hidden.flatten(2), weights)
        return OIAOutput(e[:, :4], e, feats)

    module = SimpleNamespace(global_module=object(), decide=decide, scene=lambda feats: scene)
    base = decide(None, scene)
    out = OIAOutput(
        base.action_logits,
        base.explanation_logits,
        None,
        Selection(
            torch.zeros(2, 1, 1, 7, 7),
            torch.ones(2, 1, dtype=torch.bool),
            torch.zeros(2, 1, dtype=torch.long),
            scene=scene,
        ),
    )
    cells = cell_evidence(module, out)
    torch.testing.assert_close(cells, torch.einsum("bcn,cnk->bnk", scene.flatten(2), weights))
    module.global_module = None
    assert cell_evidence(module, out) is None


def test_the_cells_of_a_cause_are_those_its_box_overlaps_or_its_curve_passes() -> None:
    from oia_lightning.evaluation.grounding import cause_cells

    # a 70x140 frame on a 7x7 grid: cells 10 high, 20 wide
    assert cause_cells(Cause(boxes=((25.0, 15.0, 45.0, 18.0),)), (7, 7), (70, 140)) == {1 * 7 + 1, 1 * 7 + 2}
    diagonal = cause_cells(Cause(lanes=(((0.0, 0.0), (139.0, 69.0)),)), (7, 7), (70, 140))
    assert {0, 8, 16, 24, 32, 40, 48} <= diagonal and 6 not in diagonal  # corner to corner, not the other corner


def test_a_frame_scores_the_top_cell_against_a_lane_cause() -> None:
    row = _row([LEFT_SOLID], [LEFT_SOLID])
    row.cell_grid = (7, 7)
    cells = torch.zeros(49, 21)
    cells[7 * 6 + 0, LEFT_SOLID] = 2.0  # bottom-left cell, where the left line is
    row.cell_evidence = cells
    line = Cause(
        lane_ids=("3",), lanes=(((25.0, 20.0), (0.0, 39.0)),)
    )  # in the 40x60 frame, from mid-left to bottom-left
    scored = dict(frame_scores(row, {"no_l_solid_line": line}))
    assert (
        scored["no_l_solid_line"]["cell_hit1"] == 1.0 and "hit1" not in scored["no_l_solid_line"]
    )  # no box: no object score
    assert 0 < scored["no_l_solid_line"]["cell_hit1_random"] < 0.3
    cells[7 * 0 + 6, LEFT_SOLID] = 3.0  # the top-right cell wins: a miss
    assert dict(frame_scores(row, {"no_l_solid_line": line}))["no_l_solid_line"]["cell_hit1"] == 0.0


def test_the_pointing_game_counts_a_box_whose_centre_is_within_15_px_of_a_cause() -> None:
    cause = torch.tensor([[100.0, 100, 120, 140]])
    boxes = torch.tensor([
        [105.0, 110, 115, 120],  # centre inside
        [130.0, 110, 140, 120],  # centre 15 px right of the box: within
        [131.0, 110, 141, 120],  # 16 px: out
        [125.0, 150, 135, 160],  # centre (130, 155): sqrt(10^2 + 15^2) = 18 px diagonally: out
    ])  # fmt: skip
    assert near_boxes(boxes, cause).tolist() == [True, True, False, False]
    weights = torch.tensor([0.0, 2.0, 1.0, 3.0])  # the top evidence is the far diagonal box
    got = recall_scores(boxes, weights, cause)
    assert got == {"all_hit1": 0.0, "all_hit1_random": 0.0, "all_point1": 0.0, "all_point1_random": 0.5}
    assert recall_scores(None, None, cause) == dict.fromkeys(RECALL_NAMES, 0.0)  # no kept object: a miss


def test_every_true_explanation_counts_once_and_the_label_mean_weighs_labels_alike() -> None:
    from types import SimpleNamespace

    from oia_lightning.evaluation.grounding import GroundingScore

    callback = GroundingScore()
    callback.causes = {}
    callback.sums = torch.zeros(21, len(ALL_NAMES), dtype=torch.float64)
    callback.counts = torch.zeros(21, len(ALL_NAMES), dtype=torch.float64)
    callback.cells = False
    n = ALL_NAMES.index("all_hit1")
    red, car = EXPLANATION_KEYS.index("s_traffic_light"), EXPLANATION_KEYS.index("s_obstacle_car")
    callback.sums[red, n], callback.counts[red, n] = 9, 9  # 9 lights, all hit
    callback.sums[car, n], callback.counts[car, n] = 0, 1  # 1 car, missed
    logged = {}
    module = SimpleNamespace(device=torch.device("cpu"), log_dict=lambda values, sync_dist: logged.update(values))
    callback.on_test_epoch_end(SimpleNamespace(world_size=1), module)
    assert logged["test/grounding_all_count"] == 10
    assert logged["test/grounding_all_hit1"] == pytest.approx(0.9)  # per instance
    assert logged["test/grounding_all_hit1_label_mean"] == pytest.approx(0.5)  # per label


def test_a_deletion_curve_removes_objects_in_each_order_and_reads_the_deciding_probability() -> None:
    from oia_lightning.evaluation.grounding import deletion_curves

    # One image, 4 slots (the last empty); the explanation's logit is the sum of the kept slots' values - 2.
    values = torch.tensor([[3.0, 1.0, 0.5, 7.0]])
    mask = torch.tensor([[True, True, True, False]])
    sel = Selection(values[:, :, None, None, None].expand(-1, -1, 1, 7, 7), mask, torch.arange(4)[None])

    def head(s: Selection):
        logit = (s.pooled()[..., 0] * s.mask).sum(dim=1, keepdim=True) - 2
        return torch.zeros(len(logit), 4), logit.expand(-1, len(EXPLANATION_KEYS))

    module = SimpleNamespace(head=head, explanation_decision_logits=lambda out: out.explanation_logits + 1)
    out = OIAOutput(torch.zeros(1, 4), torch.zeros(1, len(EXPLANATION_KEYS)), None, sel)
    keys = torch.tensor([[[3.0, 1.0, 0.5, 9.0], [0.5, 1.0, 3.0, 9.0]]])  # biggest first; reversed
    curves = deletion_curves(module, out, [(0, RED)], keys, steps=4)
    sums = torch.tensor([[4.5, 1.5, 0.5, 0.0, 0.0], [4.5, 4.0, 3.0, 0.0, 0.0]])  # the empty slot never removed
    assert torch.allclose(curves[0], torch.sigmoid(sums - 1), atol=1e-6)
    assert curves[0, 0].mean() < curves[0, 1].mean()  # the order of what the logit rests on falls sooner
