"""The F1 metrics against scikit-learn, on random and edge-case inputs, to 1e-6."""

import numpy as np
import pytest
import torch
from sklearn.metrics import f1_score

from oia_lightning.metrics import MultilabelF1Scores, all_positive_baseline, majority_baseline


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
    for result, predicted in ((majority_baseline(train, test), majority), (all_positive_baseline(test), np.ones(5, int))):
        preds = np.tile(predicted, (len(test), 1))
        expected = f1_score(test.numpy(), preds, average=None, zero_division=0)
        assert np.allclose(result["per_class"].numpy(), expected, atol=1e-6)
        assert abs(float(result["mf1"]) - expected.mean()) < 1e-6
    p = test.mean(0)
    assert torch.allclose(all_positive_baseline(test)["per_class"], 2 * p / (1 + p), atol=1e-6)
