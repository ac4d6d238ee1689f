"""Whether a probability means what it says: expected calibration error and a temperature fitted on val.

A label predicted with probability 0.9 should hold about nine times in ten. The expected
calibration error (ECE) measures how far from that the model is: the labels' probabilities are
put in ``BINS`` equal-width bins over [0, 1], and ECE is the mean over bins, weighted by how many
probabilities each holds, of |share of those labels that hold - mean probability in the bin|
(Guo et al., ICML 2017, here per label as each is a yes/no decision). :class:`Calibration` logs,
at ``oia test``:

* ``test/ece_<group>``: the model's probabilities as they are, per group (``actions``,
  ``explanations``, each explanation group ``F``, ``S``, ``L``, ``R``, ``not_L``, ``not_R``, and
  ``all`` 25 labels);
* ``val_temperature/{action,explanation}``: one temperature per kind, fitted on **val** (the
  logits divided by it minimise the binary cross-entropy there), logged apart, like the
  val-tuned thresholds; ``test_calibrated/ece_<group>`` the test ECE with them;
* the reliability diagram, before and after, as ``figures/test/reliability.png``.

A softmax action head (one action; its action rule is not ``thresholded``) has no per-action
probability to calibrate: its actions are left out.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import torch
from lightning.pytorch import LightningModule, Trainer
from torch import Tensor

from oia_lightning.evaluation.evaluator import TestEvaluator
from oia_lightning.evaluation.thresholds import explanation_scores, val_outputs
from oia_lightning.labels import EXPLANATIONS, Group

BINS = 15
TEMPERATURE_PREFIX = "val_temperature"
CALIBRATED_PREFIX = "test_calibrated"
FIGURE = "reliability.png"
_GROUP_NAME = {
    Group.FORWARD: "F",
    Group.STOP: "S",
    Group.LEFT: "L",
    Group.RIGHT: "R",
    Group.NOT_LEFT: "not_L",
    Group.NOT_RIGHT: "not_R",
}


def reliability(probabilities: Tensor, targets: Tensor, bins: int = BINS) -> tuple[Tensor, Tensor, Tensor]:
    """Per bin of equal width over [0, 1]: (count, mean probability, share of positives) of the
    flattened ``probabilities`` against 0/1 ``targets`` (empty bins: zeros)."""
    p = probabilities.detach().double().flatten()
    t = (targets.detach().flatten() > 0.5).double()
    index = (p * bins).long().clamp(0, bins - 1)
    count = torch.zeros(bins, dtype=torch.float64).index_add_(0, index, torch.ones_like(p))
    conf = torch.zeros(bins, dtype=torch.float64).index_add_(0, index, p)
    hits = torch.zeros(bins, dtype=torch.float64).index_add_(0, index, t)
    safe = count.clamp(min=1)
    return count, conf / safe, hits / safe


def expected_calibration_error(probabilities: Tensor, targets: Tensor, bins: int = BINS) -> float:
    """ECE (module docstring) of ``probabilities`` against ``targets``, any equal shapes."""
    count, conf, share = reliability(probabilities, targets, bins)
    if count.sum() == 0:
        return float("nan")
    return float((count * (conf - share).abs()).sum() / count.sum())


def fit_temperature(logits: Tensor, targets: Tensor, steps: int = 100) -> float:
    """The temperature T > 0 for which ``sigmoid(logits / T)`` has the least binary cross-entropy
    against ``targets`` (LBFGS on log T, from T = 1); 1.0 when there is nothing to fit."""
    # Fitted with autograd even when called under no_grad or inference mode (as in ``oia test``).
    with torch.inference_mode(False), torch.enable_grad():
        x, y = logits.detach().clone().double().flatten(), (targets.detach().clone().flatten() > 0.5).double()
        if x.numel() == 0 or not torch.isfinite(x).all():
            return 1.0
        log_t = torch.zeros(1, dtype=torch.float64, requires_grad=True)
        opt = torch.optim.LBFGS([log_t], lr=0.5, max_iter=steps, line_search_fn="strong_wolfe")

        def closure() -> Tensor:
            opt.zero_grad()
            loss = torch.nn.functional.binary_cross_entropy_with_logits(x / log_t.exp(), y)
            loss.backward()
            return loss

        opt.step(closure)
        value = float(log_t.detach().exp())
    return value if 1e-3 < value < 1e3 else 1.0


def group_columns() -> dict[str, list[int]]:
    """Explanation columns of each explanation group, by :data:`_GROUP_NAME`."""
    return {name: [i for i, e in enumerate(EXPLANATIONS) if e.group == group] for group, name in _GROUP_NAME.items()}


def group_errors(
    actions: tuple[Tensor, Tensor] | None, explanations: tuple[Tensor, Tensor], bins: int = BINS
) -> dict[str, float]:
    """``ece_<group>`` of (probabilities, targets) pairs: actions (None: left out), explanations."""
    p_e, t_e = explanations
    out = {"ece_explanations": expected_calibration_error(p_e, t_e, bins)}
    for name, cols in group_columns().items():
        out[f"ece_{name}"] = expected_calibration_error(p_e[:, cols], t_e[:, cols], bins)
    if actions is not None:
        p_a, t_a = actions
        out["ece_actions"] = expected_calibration_error(p_a, t_a, bins)
        out["ece_all"] = expected_calibration_error(torch.cat([p_a, p_e], 1), torch.cat([t_a, t_e], 1), bins)
    else:
        out["ece_all"] = out["ece_explanations"]
    return out


class Calibration(TestEvaluator):
    """At ``oia test``: the ECE of the test split before and after temperatures fitted on val, and
    the reliability diagram (module docstring). ``logger``: where the figure goes (an MLflow logger
    with ``run_id``; None: no figure). Under DDP every rank's share is gathered, DDP's padding
    dropped, so that the whole test split is scored once, as by one process."""

    def __init__(self, logger=None, bins: int = BINS) -> None:
        self.logger = logger
        self.bins = bins

    @staticmethod
    def _logits(pl_module: LightningModule, out) -> tuple[Tensor | None, Tensor]:
        actions = out.action_logits.float() if pl_module.action_rule.thresholded else None
        return actions, explanation_scores(pl_module, out)

    @torch.no_grad()
    def on_test_start(self, trainer: Trainer, pl_module: LightningModule) -> None:
        self.temperatures: dict[str, float] = {"action": 1.0, "explanation": 1.0}
        self.start_collecting()
        dm = trainer.datamodule
        if dm is None or not hasattr(dm, "split_loader"):
            return
        logits: dict[str, list[Tensor]] = {"action": [], "explanation": [], "action_t": [], "explanation_t": []}
        for out, batch in val_outputs(trainer, pl_module):
            a, e = self._logits(pl_module, out)
            if a is not None:
                logits["action"].append(a.cpu())
                logits["action_t"].append(batch["actions"].cpu())
            logits["explanation"].append(e.cpu())
            logits["explanation_t"].append(batch["explanations"].cpu())
        for kind in ("action", "explanation"):
            if logits[kind]:
                self.temperatures[kind] = fit_temperature(torch.cat(logits[kind]), torch.cat(logits[f"{kind}_t"]))

    def on_test_batch_end(self, trainer, pl_module, outputs, batch, batch_idx, dataloader_idx=0) -> None:
        if not self.scored(outputs):
            return
        a, e = self._logits(pl_module, outputs)
        actions = {} if a is None else {"action": a, "action_t": batch["actions"]}  # a softmax head's: none
        self.collect(batch, explanation=e, explanation_t=batch["explanations"], **actions)

    def _pairs(
        self, scores: dict[str, Tensor], temperature: bool
    ) -> tuple[tuple[Tensor, Tensor] | None, tuple[Tensor, Tensor]]:
        def pair(kind: str) -> tuple[Tensor, Tensor] | None:
            if kind not in scores:
                return None
            t = self.temperatures[kind] if temperature else 1.0
            return torch.sigmoid(scores[kind] / t), scores[f"{kind}_t"]

        return pair("action"), pair("explanation")

    def on_test_epoch_end(self, trainer: Trainer, pl_module: LightningModule) -> None:
        scores = self.gathered(trainer, pl_module)
        if "explanation" not in scores:
            return
        raw, calibrated = self._pairs(scores, False), self._pairs(scores, True)
        values = {f"test/{k}": v for k, v in group_errors(*raw, self.bins).items()}
        values.update({f"{CALIBRATED_PREFIX}/{k}": v for k, v in group_errors(*calibrated, self.bins).items()})
        values.update({f"{TEMPERATURE_PREFIX}/{kind}": t for kind, t in self.temperatures.items() if kind in scores})
        pl_module.log_dict(values, sync_dist=False)
        logger = self.logger
        if trainer.is_global_zero and logger is not None and hasattr(logger, "run_id"):
            from oia_lightning.outputs.callbacks import TEST_FIGURES_DIR
            from oia_lightning.outputs.charts import reliability_diagram

            with tempfile.TemporaryDirectory(prefix="oia-calibration-") as tmp:
                curves = {}
                for label, (a, e) in (("as trained", raw), ("val temperature", calibrated)):
                    p = torch.cat([a[0], e[0]], 1) if a is not None else e[0]
                    t = torch.cat([a[1], e[1]], 1) if a is not None else e[1]
                    curves[label] = (reliability(p, t, self.bins), expected_calibration_error(p, t, self.bins))
                reliability_diagram(curves, Path(tmp) / FIGURE)
                logger.experiment.log_artifact(logger.run_id, str(Path(tmp) / FIGURE), TEST_FIGURES_DIR)
