"""Per-class thresholds tuned on val, scored on test under their own names.

The honest protocol picks everything on ``val`` and reports ``test`` once. The test metrics use
0.5 for every label (``test/...``); this callback also scores test with per-class thresholds
chosen on val, each maximising that class's F1 there, and logs the result as ``test_tuned/...``,
so the two are never mixed:

    oia test --config FILE --ckpt_path CKPT --trainer.callbacks+=oia_lightning.evaluation.thresholds.ValTunedThresholds

The thresholds are also written to the run as ``thresholds_val.json`` (the format ``oia predict
--thresholds`` reads). A softmax action head predicts one action by its argmax (its action rule
is not ``thresholded``), so its action thresholds stay 0.5 (tuning them would turn it back into a
multi-label predictor).
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from typing import Any

import torch
from lightning.pytorch import LightningModule, Trainer
from lightning.pytorch.utilities import rank_zero_warn
from torch import Tensor

from oia_lightning.evaluation.evaluator import TestEvaluator
from oia_lightning.labels import ACTION_KEYS, EXPLANATION_KEYS
from oia_lightning.metrics import MultilabelF1Scores

#: Candidate thresholds (probabilities), 0.05 to 0.95 in steps of 0.05.
GRID = tuple(round(0.05 * i, 2) for i in range(1, 20))
TUNED_PREFIX = "test_tuned"
ARTIFACT = "thresholds_val.json"


def val_outputs(trainer: Trainer, pl_module: LightningModule) -> Iterator[tuple[Any, dict]]:
    """The model's outputs on the whole val split, batch by batch (``(output, batch)`` on the
    module's device; eval mode, restored after; ``limit_val_batches`` as an int honoured): on every
    rank the whole split, not the rank's share a DDP evaluation gets."""
    dm = trainer.datamodule
    dm.setup("validate")
    was_training = pl_module.training
    pl_module.eval()
    try:
        loader = dm.split_loader("val") if hasattr(dm, "split_loader") else dm.val_dataloader()
        limit = trainer.limit_val_batches
        for i, batch in enumerate(loader):
            batch = pl_module.transfer_batch_to_device(batch, pl_module.device, 0)
            yield pl_module(batch), batch
            if isinstance(limit, int) and i + 1 >= limit:
                break
    finally:
        pl_module.train(was_training)


def tune_thresholds(probabilities: Tensor, targets: Tensor, grid: tuple[float, ...] = GRID) -> Tensor:
    """Per class, the grid value whose ``probability > t`` gives the highest F1 on these samples.

    ``probabilities`` and ``targets`` (N, C); returns (C,) float. Ties go to the value closest
    to 0.5; a class with no positives and no predictions anywhere keeps 0.5.
    """
    g = torch.tensor(grid, dtype=torch.float64)
    pred = probabilities.double().unsqueeze(-1) > g  # (N, C, G)
    true = (targets > 0.5).unsqueeze(-1)
    tp = (pred & true).sum(0).double()
    fp = (pred & ~true).sum(0).double()
    fn = (~pred & true).sum(0).double()
    denom = 2 * tp + fp + fn
    f1 = torch.where(denom > 0, 2 * tp / denom.clamp(min=1), torch.zeros_like(denom))  # (C, G)
    best = f1.max(dim=1, keepdim=True).values
    distance = torch.where(f1 >= best - 1e-12, (g - 0.5).abs(), torch.full_like(f1, float("inf")))
    return g[distance.argmin(dim=1)].float()


def explanation_scores(pl_module: LightningModule, out) -> Tensor:
    """(B, 21) float: the logits of the explanations' probabilities as the model reports them
    (``OIAModule.explanation_probability_logits``: its loss's class weights undone), or a model's
    plain explanation logits where it has no such method."""
    scores = getattr(pl_module, "explanation_probability_logits", None)
    return out.explanation_logits.float() if scores is None else scores(out)


class ValTunedThresholds(TestEvaluator):
    """At ``oia test``: tune per-class thresholds on the val split, then log test metrics with them
    as ``test_tuned/{action,explanation}_{f1_all,mf1,f1_<key>}`` (single process; under DDP
    every rank tunes on the whole val split, so all ranks agree)."""

    def __init__(self) -> None:
        self.metrics: dict[str, MultilabelF1Scores] = {}
        self.thresholds: dict[str, Tensor] = {}

    @staticmethod
    def _scores(pl_module: LightningModule, out) -> tuple[Tensor, Tensor]:
        actions = pl_module.action_rule.decision_logits(out.action_logits)
        return actions, explanation_scores(pl_module, out)  # thresholds on what oia predict reports

    @torch.no_grad()
    def on_test_start(self, trainer: Trainer, pl_module: LightningModule) -> None:
        dm = trainer.datamodule
        self.metrics = {}
        if dm is None:
            rank_zero_warn("ValTunedThresholds needs a data module with a val split; no tuned metrics are logged.")
            return
        logits: dict[str, list[Tensor]] = {"action": [], "explanation": []}
        targets: dict[str, list[Tensor]] = {"action": [], "explanation": []}
        for out, batch in val_outputs(trainer, pl_module):
            a, e = self._scores(pl_module, out)
            logits["action"].append(a.float().cpu())
            logits["explanation"].append(e.float().cpu())
            targets["action"].append(batch["actions"].cpu())
            targets["explanation"].append(batch["explanations"].cpu())
        for kind in ("action", "explanation"):
            probs, true = torch.sigmoid(torch.cat(logits[kind])), torch.cat(targets[kind])
            if kind == "action" and not pl_module.action_rule.thresholded:
                thr = torch.full((true.shape[1],), 0.5)
            else:
                thr = tune_thresholds(probs, true)
            self.thresholds[kind] = thr
            self.metrics[kind] = MultilabelF1Scores(true.shape[1], threshold=thr).to(pl_module.device)

    def on_test_batch_end(self, trainer, pl_module, outputs, batch, batch_idx, dataloader_idx=0) -> None:
        if not self.metrics:
            return
        if not self.scored(outputs):
            raise RuntimeError("ValTunedThresholds needs test_step to return the model's OIAOutput")
        a, e = self._scores(pl_module, outputs)
        keep = self.kept(batch, len(a), a.device)
        self.metrics["action"].update(a[keep], batch["actions"][keep])
        self.metrics["explanation"].update(e[keep], batch["explanations"][keep])

    def on_test_epoch_end(self, trainer: Trainer, pl_module: LightningModule) -> None:
        if not self.metrics:
            return
        values = {}
        for kind, keys in (("action", ACTION_KEYS), ("explanation", EXPLANATION_KEYS)):
            result = self.metrics[kind].compute()
            values[f"{TUNED_PREFIX}/{kind}_f1_all"] = result["f1_all"]
            values[f"{TUNED_PREFIX}/{kind}_mf1"] = result["mf1"]
            values.update({f"{TUNED_PREFIX}/{kind}_f1_{k}": v for k, v in zip(keys, result["per_class"], strict=True)})
        pl_module.log_dict(values)
        record = {
            "actions": dict(zip(ACTION_KEYS, self.thresholds["action"].tolist(), strict=True)),
            "explanations": dict(zip(EXPLANATION_KEYS, self.thresholds["explanation"].tolist(), strict=True)),
        }
        logger = trainer.logger
        if (
            trainer.is_global_zero
            and logger is not None
            and hasattr(logger, "run_id")
            and hasattr(logger.experiment, "log_text")
        ):
            logger.experiment.log_text(logger.run_id, json.dumps(record, indent=2), ARTIFACT)
