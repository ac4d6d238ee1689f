"""Does the prediction follow the scene? The test frames against their counterfactual copies.

``oia data synth`` writes, beside each test split, edited copies of its scenes (the split
``<split>_edits``; :mod:`oia_lightning.data.synthetic.edits`): the object causing a stop removed, a
light's colour switched, the car in front moved out of the lane, an object that causes nothing
removed, each re-rendered and relabelled by the same rules. At ``oia test``, :class:`Counterfactuals`
predicts every original that has copies and every copy, and compares each pair label by label
(the 4 actions and 21 explanations, with the model's own decisions):

* **flip accuracy**: of the labels the edit changes, the share whose prediction changes with it to
  the new label (for a yes/no label: right on the original and right on the copy);
* **stability**: of the labels the edit leaves, the share whose prediction stays as it was (right
  or wrong).

Logged as ``test/counterfactual/{flip_accuracy, stability}`` (every pair and label), the same with
``action_`` and ``explanation_`` in front (the actions' or the explanations' labels only), and per
edit kind ``test/counterfactual/<kind>/{flip_accuracy, stability, pairs}``. A kind whose edits change
no label (``remove_bystander``) has no flip accuracy; one with no pairs logs nothing. The
definition, and what it does not say, is in ``docs/explanations.md``.

On data without counterfactual copies (BDD-OIA), nothing is logged. The pairs are predicted on
every process (the whole split, not a DDP rank's share), so every rank logs the same values.
"""

from __future__ import annotations

from collections.abc import Iterator

import torch
from lightning.pytorch import Callback, LightningModule, Trainer
from lightning.pytorch.utilities import rank_zero_info

from oia_lightning.data.bdd_oia import DatasetError, edits_split, find_label_files
from oia_lightning.data.counterfactuals import Edit, edits_path, read_edits
from oia_lightning.data.datamodule import test_split_of
from oia_lightning.labels import NUM_ACTIONS
from oia_lightning.metrics import predicted_labels

PREFIX = "test/counterfactual/"
PARTS = {"": slice(None), "action_": slice(0, NUM_ACTIONS), "explanation_": slice(NUM_ACTIONS, None)}


def pair_scores(
    before: torch.Tensor, after: torch.Tensor, true_before: torch.Tensor, true_after: torch.Tensor
) -> dict[str, float]:
    """Flip accuracy and stability of (P, L) bool predictions and labels of P pairs: ``flip_accuracy``
    (None when no label changes), ``stability`` (None when every label changes), and the counts of
    ``changed`` and ``kept`` labels."""
    changed = true_before != true_after
    followed = (before == true_before) & (after == true_after)
    stayed = before == after
    n_changed, n_kept = int(changed.sum()), int((~changed).sum())
    return {
        "flip_accuracy": float(followed[changed].float().mean()) if n_changed else None,
        "stability": float(stayed[~changed].float().mean()) if n_kept else None,
        "changed": n_changed,
        "kept": n_kept,
    }


def counterfactual_metrics(
    edits: list[Edit], predicted: dict[str, torch.Tensor], labels: dict[str, torch.Tensor]
) -> dict[str, float]:
    """The logged metrics (module docstring) from ``predicted`` and ``labels`` ((25,) bool per file
    name, actions then explanations) of the edited frames and their originals. Pairs with a frame
    missing from either (dropped by the reader) are left out."""
    pairs = [e for e in edits if e.name in predicted and e.original in predicted]
    values: dict[str, float] = {}
    if not pairs:
        return values

    def stacked(frames: list[str], table: dict[str, torch.Tensor]) -> torch.Tensor:
        return torch.stack([table[f] for f in frames])

    def add(prefix: str, chosen: list[Edit], parts: dict[str, slice]) -> None:
        originals, copies = [e.original for e in chosen], [e.name for e in chosen]
        tensors = [
            stacked(originals, predicted),
            stacked(copies, predicted),
            stacked(originals, labels),
            stacked(copies, labels),
        ]
        for part, columns in parts.items():
            scores = pair_scores(*(t[:, columns] for t in tensors))
            for name in ("flip_accuracy", "stability"):
                if scores[name] is not None:
                    values[f"{prefix}{part}{name}"] = scores[name]

    add(PREFIX, pairs, PARTS)
    values[f"{PREFIX}pairs"] = float(len(pairs))
    for kind in dict.fromkeys(e.kind for e in pairs):
        chosen = [e for e in pairs if e.kind == kind]
        add(f"{PREFIX}{kind}/", chosen, {"": slice(None)})
        values[f"{PREFIX}{kind}/pairs"] = float(len(chosen))
    return values


class Counterfactuals(Callback):
    """At ``oia test``: the metrics of the module docstring, when the test split has edited copies."""

    @torch.no_grad()
    def on_test_epoch_end(self, trainer: Trainer, pl_module: LightningModule) -> None:
        dm = trainer.datamodule
        root, split = getattr(dm, "root", None), test_split_of(dm)
        if root is None or not hasattr(dm, "split_loader"):
            return
        edited = edits_split(split)
        if find_label_files(root, edited) is None or not edits_path(root, edited).is_file():
            rank_zero_info(f"No counterfactual scores: {root} has no {edited} split (`oia data synth` writes one).")
            return
        try:
            edits = read_edits(root, edited)
        except DatasetError as err:
            rank_zero_info(f"No counterfactual scores: {err}")
            return
        wanted = {e.original for e in edits}
        predicted: dict[str, torch.Tensor] = {}
        labels: dict[str, torch.Tensor] = {}
        for which in (split, edited):
            for names, decided, true in self._decisions(dm, pl_module, which):
                for name, d, t in zip(names, decided, true, strict=True):
                    if which == edited or name in wanted:
                        predicted[name], labels[name] = d, t
        values = counterfactual_metrics(edits, predicted, labels)
        if values:
            pl_module.log_dict(values, sync_dist=False)

    @staticmethod
    def _decisions(
        dm, pl_module: LightningModule, split: str
    ) -> Iterator[tuple[list[str], torch.Tensor, torch.Tensor]]:
        """Per batch of ``split`` (whole, in order): file names, the (B, 25) decisions and labels."""
        was_training = pl_module.training
        pl_module.eval()
        try:
            for batch in dm.split_loader(split):
                batch = pl_module.transfer_batch_to_device(batch, pl_module.device, 0)
                out = pl_module(batch)
                logits = torch.cat(
                    [pl_module.action_decision_logits(out), pl_module.explanation_decision_logits(out)], 1
                )
                true = torch.cat([batch["actions"], batch["explanations"]], 1) > 0.5
                yield list(batch["file_name"]), predicted_labels(logits).cpu(), true.cpu()
        finally:
            pl_module.train(was_training)
