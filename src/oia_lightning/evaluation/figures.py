"""The test figures: at the end of ``oia test``, the first rendered test images, the per-class F1
bar chart, precision-recall curves per action and the split's label-frequency chart, logged to the
run under ``figures/test/`` (added to ``oia test`` by :mod:`oia_lightning.evaluation.measurements`)."""

from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Any

import torch
from lightning.pytorch import LightningModule, Trainer

from oia_lightning.data.datamodule import test_split_of
from oia_lightning.evaluation.evaluator import TestEvaluator
from oia_lightning.labels import ACTION_KEYS, EXPLANATION_KEYS
from oia_lightning.outputs.callbacks import (
    TEST_FIGURES_DIR,
    detector_classes,
    image_paths,
    original_image,
    png_name,
    selects_objects,
)
from oia_lightning.outputs.explain import prediction_record


class TestFigures(TestEvaluator):
    """At the end of ``oia test``, logs figures to the MLflow run of ``logger`` (rank 0 only).

    Under ``figures/test/``: ``renders/<image>.png`` for the first ``num_renders`` test images,
    ``f1_per_class.png`` (the logged per-class test F1), ``pr_curves.png`` (per action, from the
    probabilities of every test image, gathered from every rank) and ``label_frequency.png`` (the split's
    labels). Needs the module's ``test_step`` to return its :class:`~oia_lightning.models.oia_module.OIAOutput`.
    """

    __test__ = False  # not a pytest test class, despite the name
    NEEDS = "action_logits"

    def __init__(self, logger, num_renders: int = 8) -> None:
        self.logger = logger
        self.num_renders = num_renders

    def on_test_start(self, trainer: Trainer, pl_module: LightningModule) -> None:
        self.start_collecting()
        self._scores: dict[str, torch.Tensor] = {}
        self._dir = tempfile.TemporaryDirectory(prefix="oia-figures-")
        self._rendered = 0
        self._paths = image_paths(trainer, test_split_of(trainer.datamodule)) if self.num_renders > 0 else {}

    def on_test_batch_end(
        self,
        trainer: Trainer,
        pl_module: LightningModule,
        outputs: Any,
        batch: Any,
        batch_idx: int,
        dataloader_idx: int = 0,
    ) -> None:
        if not self.scored(outputs):
            return
        probs = pl_module.action_rule.probabilities(outputs.action_logits)  # the softmax head's are a softmax
        self.collect(batch, probs=probs, targets=batch["actions"], explanations=batch["explanations"])
        if not trainer.is_global_zero or self._rendered >= self.num_renders:
            return
        from oia_lightning.outputs.render import render_prediction

        rows = pl_module.prediction_rows(outputs, batch)
        classes, selects = detector_classes(pl_module), selects_objects(pl_module)
        for i, row in enumerate(rows[: self.num_renders - self._rendered]):
            record = prediction_record(row, None, classes, selects)
            image = original_image(record, batch, i, self._paths)
            if image is not None:
                render_prediction(image, record, Path(self._dir.name) / "renders" / png_name(record["file_name"]))
                self._rendered += 1

    def on_test_epoch_end(self, trainer: Trainer, pl_module: LightningModule) -> None:
        self._scores = self.gathered(trainer, pl_module)  # every rank takes part in the gather

    def on_test_end(self, trainer: Trainer, pl_module: LightningModule) -> None:
        try:
            if trainer.is_global_zero and self._scores:
                self._plots(trainer)
                self.logger.experiment.log_artifacts(self.logger.run_id, self._dir.name, TEST_FIGURES_DIR)
        finally:
            self._dir.cleanup()

    def on_exception(self, trainer: Trainer, pl_module: LightningModule, exception: BaseException) -> None:
        if hasattr(self, "_dir"):
            self._dir.cleanup()

    def _plots(self, trainer: Trainer) -> None:
        from oia_lightning.outputs.charts import f1_bar_chart, label_frequency_chart, pr_curves

        out = Path(self._dir.name)
        metrics = trainer.callback_metrics
        f1 = {
            kind: {k: float(metrics[f"test/{kind}_f1_{k}"]) for k in keys if f"test/{kind}_f1_{k}" in metrics}
            for kind, keys in (("action", ACTION_KEYS), ("explanation", EXPLANATION_KEYS))
        }
        if f1["action"] and f1["explanation"]:
            f1_bar_chart(f1["action"], f1["explanation"], "Test per-class F1 (threshold 0.5)", out / "f1_per_class.png")
        probs, targets = self._scores["probs"].float().numpy(), self._scores["targets"].numpy()
        pr_curves(probs, targets, path=out / "pr_curves.png")
        try:  # the whole split, as the reader has it
            from oia_lightning.data.inspect import LabelStats

            stats = LabelStats.of(trainer.datamodule.split_data(test_split_of(trainer.datamodule)).samples)
            counts = (stats.samples, stats.actions, stats.explanations)
        except AttributeError:  # a data module without the reader: the labels this test saw
            expl = self._scores["explanations"]
            counts = (len(targets), (targets > 0.5).sum(0).tolist(), (expl > 0.5).sum(0).tolist())
        label_frequency_chart({"test": counts}, "Label frequency of the test split", out / "label_frequency.png")
