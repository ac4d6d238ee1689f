"""The F1 metrics against scikit-learn, on random and edge-case inputs, to 1e-6."""

import math

import numpy as np
import pytest
import torch
from sklearn.metrics import f1_score

from oia_lightning.metrics import (
    MultilabelF1Scores,
    SplitMeans,
    all_positive_baseline,
    majority_baseline,
    predicted_labels,
)


def _sklearn(pred: np.ndarray, true: np.ndarray) -> dict:
    return {
        "f1_all": f1_score(true, pred, average="samples", zero_division=0),
        "mf1": f1_score(true, pred, average="macro", zero_division=0),
        "per_class": f1_score(true, pred, average=None, zero_division=0),
    }


def _ours(logits: torch.Tensor, true: torch.Tensor, batches: int = 3) -> dict:
    metric = MultilabelF1Scores(true.shape[1])
    for lo, tr in zip(logits.chunk(batches), true.chunk(batches)):
        metric.update(lo, tr)
    return {k: v.numpy() for k, v in metric.compute().items()}


def _check(logits: torch.Tensor, true: torch.Tensor) -> None:
    ours = _ours(logits, true)
    ref = _sklearn((logits > 0).int().numpy(), true.int().numpy())
    np.testing.assert_allclose(ours["f1_all"], ref["f1_all"], atol=1e-6)
    np.testing.assert_allclose(ours["mf1"], ref["mf1"], atol=1e-6)
    np.testing.assert_allclose(ours["per_class"], ref["per_class"], atol=1e-6)


@pytest.mark.parametrize("num_labels", [4, 21])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_random_inputs_match_sklearn(num_labels, seed):
    g = torch.Generator().manual_seed(seed)
    true = (torch.rand(97, num_labels, generator=g) < 0.3).float()
    logits = torch.randn(97, num_labels, generator=g) + (true - 0.5)
    _check(logits, true)


def test_all_zero_rows_score_zero():
    true = torch.tensor([[0, 0, 0, 0], [1, 0, 0, 1], [0, 0, 0, 0]]).float()
    logits = torch.tensor([[-1, -1, -1, -1], [1, -1, -1, 1], [1, -1, -1, -1]]).float()
    _check(logits, true)
    # The empty/empty row counts as 0, so F1_all is (0 + 1 + 0) / 3.
    assert _ours(logits, true)["f1_all"] == pytest.approx(1 / 3)


def test_class_never_present_scores_zero():
    true = torch.tensor([[1, 0, 0, 0], [1, 1, 0, 0], [0, 1, 0, 0]]).float()
    logits = torch.tensor([[1, -1, -1, -1], [1, 1, -1, -1], [-1, 1, -1, 1]]).float()
    _check(logits, true)
    per_class = _ours(logits, true)["per_class"]
    assert per_class[2] == 0 and per_class[3] == 0


def test_all_predicted_positive():
    g = torch.Generator().manual_seed(3)
    true = (torch.rand(40, 21, generator=g) < 0.2).float()
    _check(torch.full((40, 21), 5.0), true)


def test_threshold_is_strict_and_configurable():
    true = torch.tensor([[1.0, 0.0]])
    at_half = torch.tensor([[0.0, 0.0]])  # sigmoid = 0.5 exactly: not predicted
    metric = MultilabelF1Scores(2)
    metric.update(at_half, true)
    assert metric.compute()["f1_all"] == 0
    tuned = MultilabelF1Scores(2, threshold=torch.tensor([0.4, 0.9]))
    tuned.update(at_half, true)
    assert tuned.compute()["per_class"][0] == 1


def test_shape_mismatch_is_an_error():
    with pytest.raises(ValueError, match="expected logits and target"):
        MultilabelF1Scores(4).update(torch.zeros(2, 3), torch.zeros(2, 3))


def test_constant_baselines_match_sklearn():
    rng = np.random.default_rng(3)
    train = torch.from_numpy(rng.random((50, 5)) < [0.9, 0.6, 0.4, 0.1, 0.5]).float()
    test = torch.from_numpy(rng.random((40, 5)) < [0.9, 0.6, 0.4, 0.1, 0.5]).float()
    test[:, 3] = 0  # a label never present: its F1 is 0
    majority = (train.mean(0) > 0.5).numpy().astype(int)
    for result, predicted in (
        (majority_baseline(train, test), majority),
        (all_positive_baseline(test), np.ones(5, int)),
    ):
        preds = np.tile(predicted, (len(test), 1))
        expected = f1_score(test.numpy(), preds, average=None, zero_division=0)
        assert np.allclose(result["per_class"].numpy(), expected, atol=1e-6)
        assert abs(float(result["mf1"]) - expected.mean()) < 1e-6
    p = test.mean(0)
    assert torch.allclose(all_positive_baseline(test)["per_class"], 2 * p / (1 + p), atol=1e-6)


def test_a_single_image_is_averaged_over_one():
    # One image, predicted exactly: F1_all = 1 (not 1/2, nor anything else from the clamp that guards 0 images).
    metric = MultilabelF1Scores(4)
    metric.update(torch.tensor([[1.0, -1.0, 1.0, -1.0]]), torch.tensor([[1.0, 0.0, 1.0, 0.0]]))
    assert metric.compute()["f1_all"] == 1


def test_batch_sizes_that_differ_are_an_error_not_a_broadcast():
    # A (1, 4) row against (3, 4) targets would broadcast and count that row three times.
    expected = r"expected logits and target of shape \(B, 4\), got \(1, 4\) and \(3, 4\)"
    with pytest.raises(ValueError, match=expected):
        MultilabelF1Scores(4).update(torch.zeros(1, 4), torch.zeros(3, 4))


def test_probability_thresholds_cut_exactly_at_their_logit():
    # p > t  <=>  logit > log(t / (1 - t)), in float64: the logit of t itself is not predicted, the next
    # double above it is. t = 0.3 has no exact float32 value, so a float32 cut would miss one side.
    t = 0.3
    cut = torch.tensor(math.log(t / (1 - t)), dtype=torch.float64)
    above = torch.nextafter(cut, torch.tensor(math.inf, dtype=torch.float64))
    logits = torch.stack([cut, above]).view(2, 1)
    metric = MultilabelF1Scores(1, threshold=t)
    metric.update(logits, torch.ones(2, 1))
    assert metric.tp.item() == 1 and metric.fn.item() == 1
    # The shared rule with a float cut of its own (0.1 has no exact float32 value either).
    tenth = torch.tensor(0.1, dtype=torch.float64)
    just_above = torch.nextafter(tenth, torch.tensor(1.0, dtype=torch.float64))
    assert predicted_labels(torch.stack([tenth, just_above]), 0.1).tolist() == [False, True]


def test_a_checkpoint_holds_no_metric_state():
    # The thresholds and the sums are not saved: a checkpoint loads into a metric with other thresholds.
    assert MultilabelF1Scores(4, threshold=0.3).state_dict() == {}


def test_an_epoch_of_many_batches_does_not_drift():
    # The test split's 4,572 images in batches of 2: each batch one image at F1 2/3 (4 predicted, 2 true,
    # both found) and one at 2/5 (1 predicted, 4 true, found), so F1_all = (2/3 + 2/5) / 2 = 8/15.
    logits = torch.tensor([[1.0, 1.0, 1.0, 1.0], [1.0, -1.0, -1.0, -1.0]])
    target = torch.tensor([[1.0, 1.0, 0.0, 0.0], [1.0, 1.0, 1.0, 1.0]])
    metric = MultilabelF1Scores(4)
    for _ in range(4572 // 2):
        metric.update(logits, target)
    assert abs(metric.compute()["f1_all"].item() - 8 / 15) < 1e-7


def test_two_processes_sum_to_the_metric_of_all_samples():
    # DDP's gather, faked: compute() on rank 0 gathers each state from both ranks and reduces it. The
    # result must be the metric of the two shards together.
    g = torch.Generator().manual_seed(4)
    true = (torch.rand(30, 5, generator=g) < 0.4).float()
    logits = torch.randn(30, 5, generator=g) + (true - 0.5)
    other: dict[int, torch.Tensor] = {}  # id of a rank-0 state -> the same state on rank 1

    def gather(state, group=None):
        return [state, other[id(state)]]

    ranks = [MultilabelF1Scores(5, dist_sync_fn=gather, distributed_available_fn=lambda: True), MultilabelF1Scores(5)]
    ranks[0].update(logits[:13], true[:13])
    ranks[1].update(logits[13:], true[13:])
    other.update({id(ranks[0].metric_state[k]): ranks[1].metric_state[k] for k in ranks[0].metric_state})
    synced = ranks[0].compute()
    whole = MultilabelF1Scores(5)
    whole.update(logits, true)
    for key, value in whole.compute().items():
        torch.testing.assert_close(synced[key], value, msg=key)


def test_a_label_set_in_exactly_half_the_training_images_is_not_a_majority():
    # Half is no majority: like a probability of exactly 0.5 (facts sheet: predicted when > 0.5), not predicted.
    train = torch.tensor([[1.0, 1.0], [0.0, 1.0]])  # label 0 in 1 of 2 images, label 1 in both
    test = torch.tensor([[1.0, 1.0], [1.0, 0.0]])
    result = majority_baseline(train, test)
    # label 0 never predicted: F1 0; label 1 always predicted, present in 1 of 2: F1 2 * 1 / (2 + 1) = 2/3
    assert torch.allclose(result["per_class"], torch.tensor([0.0, 2 / 3]))


def _term(total: float, count: float) -> tuple[torch.Tensor, torch.Tensor]:
    return torch.tensor(total, dtype=torch.float64), torch.tensor(count, dtype=torch.float64)


def test_split_means_weigh_every_sample_once_and_sum_across_ranks():
    # Batches of 2 samples (sum 4) and 1 sample (sum 5): the split's mean is 9 / 3, not the batch means' 3.5.
    means = SplitMeans(("loss",))
    means.update({"loss": _term(4.0, 2)})
    means.update({"loss": _term(5.0, 1)})
    assert means.compute()["loss"].item() == 3.0
    one = SplitMeans(("loss",))
    one.update({"loss": _term(7.0, 1)})  # a single sample: its own value
    assert one.compute()["loss"].item() == 7.0
    # DDP's gather, faked as above: rank 0 holds 2 samples (sum 4), rank 1 one (sum 5) and a term with none.
    other: dict[int, torch.Tensor] = {}
    ranks = [
        SplitMeans(
            ("loss", "empty"),
            dist_sync_fn=lambda s, group=None: [s, other[id(s)]],
            distributed_available_fn=lambda: True,
        ),
        SplitMeans(("loss", "empty")),
    ]
    ranks[0].update({"loss": _term(4.0, 2), "empty": _term(0.0, 0)})
    ranks[1].update({"loss": _term(5.0, 1), "empty": _term(0.0, 0)})
    other.update({id(ranks[0].metric_state[k]): ranks[1].metric_state[k] for k in ranks[0].metric_state})
    synced = ranks[0].compute()
    assert synced["loss"].item() == 3.0 and synced["empty"].item() == 0.0


def test_split_means_count_past_float32():
    # Two batches, each exact in float32: 2**24 samples summing to 2**24, then 1 sample of 3. In
    # float32 the running sum 2**24 + 3 rounds to 2**24 + 4 and the count 2**24 + 1 to 2**24, so
    # the mean would be 1 + 2**-22; summed in float64 it is (2**24 + 3) / (2**24 + 1).
    means = SplitMeans(("loss",))
    means.update({"loss": _term(2.0**24, 2**24)})
    means.update({"loss": _term(3.0, 1)})
    mean = means.compute()["loss"].item()
    assert mean == (2**24 + 3) / (2**24 + 1) and mean != 1 + 2**-22
