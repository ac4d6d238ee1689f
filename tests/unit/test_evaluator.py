"""The test-time measures' base: the rows that count, and what is collected comes back without
DDP's padding (one process here; two in tests/integration/test_ddp.py)."""

from __future__ import annotations

from types import SimpleNamespace

import torch

from oia_lightning.evaluation.evaluator import TestEvaluator


def test_kept_drops_the_padding_and_keeps_every_row_without_it():
    assert TestEvaluator.kept({}, 3).tolist() == [True, True, True]
    assert TestEvaluator.kept({"padding": torch.tensor([False, True, False])}, 3).tolist() == [True, False, True]


def test_what_is_collected_is_gathered_in_order_without_the_padding():
    evaluator, trainer = TestEvaluator(), SimpleNamespace(world_size=1)
    pad = {"padding": torch.tensor([False, True, False])}
    evaluator.collect(pad, scores=torch.tensor([1.0, 2.0, 3.0]), targets=torch.tensor([0, 1, 1]))
    evaluator.collect({}, scores=torch.tensor([4.0]), targets=torch.tensor([1]))
    out = evaluator.gathered(trainer, None)
    assert out["scores"].tolist() == [1.0, 3.0, 4.0] and out["targets"].tolist() == [0, 1, 1]
    assert evaluator.gathered(trainer, None) == {}  # emptied: the next test starts afresh
    assert TestEvaluator.summed(trainer, torch.tensor([2.0])).tolist() == [2.0]
    assert not evaluator.scored(None) and evaluator.scored(SimpleNamespace(explanation_logits=0))
