"""Are the explanations induced by the objects? The test split again, with every object taken away.

A model is *object-induced* only if what its objects cause goes when its objects go. At ``oia
test`` :class:`ObjectsRemoved` scores every test frame twice: as the model sees it, and with every
object the backbone gave the model removed (:func:`without_objects`: none detected, so nothing to
select; the scene map and everything else the same), and logs beside the usual metrics:

* ``test/object_explanation_mf1``: the mean F1 of the 14 explanations objects cause
  (:data:`~oia_lightning.labels.OBJECT_CAUSED`: a car in the way, the red light, obstacles on the
  left lane ...), and ``test/object_explanation_rate``, the share of (frame, such explanation)
  pairs the model predicts;
* ``test/objects_removed/{action_mf1, explanation_mf1, object_explanation_mf1,
  object_explanation_rate}``: the same with the objects removed;
* ``test/objects_kept``: the mean number of objects a frame's model had (0: a model without objects,
  such as the ResNet baseline, for which removing them changes nothing).

A model induced by its objects loses its object-caused explanations without them (its rate falls
to about 0, its F1 with it); one that reads them from the scene map beside the objects keeps them.
The decisions are the model's own (``explanation_decision_logits``: with an adjustment, the
adjusted cut). Removed objects are not the same as objects erased from the frame: the scene map
still shows them (the counterfactual scenes of ``oia data synth`` erase them).
"""

from __future__ import annotations

import torch
from lightning.pytorch import LightningModule, Trainer

from oia_lightning.data.objects import FIELDS, BatchObjects
from oia_lightning.data.outputs import BackboneOutput
from oia_lightning.evaluation.evaluator import TestEvaluator
from oia_lightning.labels import NUM_ACTIONS, NUM_EXPLANATIONS, OBJECT_CAUSED
from oia_lightning.metrics import MultilabelF1Scores, predicted_labels

PREFIX = "test/objects_removed/"


def without_objects(features: BackboneOutput) -> BackboneOutput:
    """The same batch with no objects in any image (every other field shared, not copied)."""
    objects = features.objects
    if objects is None:
        return features
    empty = {name: None if t is None else t[:0] for name, t in zip(FIELDS, (getattr(objects, f) for f in FIELDS))}
    return BackboneOutput.packed(
        features.global_features,
        BatchObjects(**empty, counts=(0,) * objects.num_images),
        features.image_sizes,
        features.scene_image,
        features.global_sizes,
    )


class ObjectsRemoved(TestEvaluator):
    """At ``oia test``: the metrics of the module docstring (one more run of the trainable part a
    batch, the frozen backbone's outputs reused). Sums are reduced over DDP ranks."""

    SEEN = ("as seen", "removed")
    NEEDS = "features"  # the backbone's outputs, to take the objects from

    def on_test_start(self, trainer: Trainer, pl_module: LightningModule) -> None:
        device = pl_module.device
        self.scores = {
            (seen, kind): MultilabelF1Scores(n).to(device)
            for seen in self.SEEN
            for kind, n in (("action", NUM_ACTIONS), ("explanation", NUM_EXPLANATIONS))
        }
        # frames, objects kept, object-caused explanations predicted as seen and removed
        self.sums = torch.zeros(4, dtype=torch.float64, device=device)

    @torch.no_grad()
    def on_test_batch_end(self, trainer, pl_module, outputs, batch, batch_idx, dataloader_idx=0) -> None:
        if not self.scored(outputs):
            return
        if outputs.selection is None:  # no objects to remove: the model's outputs as they are
            removed = outputs
        else:  # the scene the selection was made with, not computed again
            removed = pl_module.decide(
                without_objects(outputs.features), outputs.selection.scene, batch.get("file_name")
            )
        keep = self.kept(batch, len(batch["actions"]), self.sums.device)
        predicted = []
        for seen, out in zip(self.SEEN, (outputs, removed), strict=True):
            explanations = pl_module.explanation_decision_logits(out)[keep]
            self.scores[seen, "action"].update(pl_module.action_decision_logits(out)[keep], batch["actions"][keep])
            self.scores[seen, "explanation"].update(explanations, batch["explanations"][keep])
            predicted.append(predicted_labels(explanations)[:, list(OBJECT_CAUSED)].sum())
        kept = outputs.selection.mask[keep].sum() if outputs.selection is not None else keep.new_zeros(())
        self.sums += torch.stack([keep.sum(), kept, *predicted]).to(self.sums)

    def on_test_epoch_end(self, trainer: Trainer, pl_module: LightningModule) -> None:
        sums = self.summed(trainer, self.sums)
        frames = float(sums[0].clamp(min=1))
        values = {"test/objects_kept": float(sums[1]) / frames}
        for n, (seen, prefix) in enumerate(zip(self.SEEN, ("test/", PREFIX), strict=True)):
            result = self.scores[seen, "explanation"].compute()
            values[f"{prefix}object_explanation_mf1"] = float(result["per_class"][list(OBJECT_CAUSED)].mean())
            values[f"{prefix}object_explanation_rate"] = float(sums[2 + n]) / (frames * len(OBJECT_CAUSED))
            if seen == "removed":
                values[f"{prefix}explanation_mf1"] = float(result["mf1"])
                values[f"{prefix}action_mf1"] = float(self.scores[seen, "action"].compute()["mf1"])
        pl_module.log_dict(values, sync_dist=False)
