"""The OIA LightningModule: backbone -> global module + selector -> head -> loss and metrics.

One image's path: the frozen backbone gives a global feature map and N objects; the global module turns the map
into scene context (B, C_g, 7, 7); the selector scores each object-scene tensor and keeps the k action-inducing
objects; the head predicts 4 action and 21 explanation logits. Loss: ``action_weight * L_A + lambda * L_E``
(both BCE with logits; actions weighted per class by ``action_pos_weight``, or a softmax's cross-entropy:
:mod:`~oia_lightning.models.action_rule`; explanations, optionally, by how rare each is in the training
split, whose odds may also move their decisions after training: :mod:`~oia_lightning.models.explanation_prior`).
``lambda = 0`` trains actions only; "lambda = infinity" (explanations only) is ``action_weight: 0``.

Each component states what the module reads of it (:mod:`~oia_lightning.models.contracts`, checked
when the model is built); the occlusion evidence and the prediction rows are in
:mod:`~oia_lightning.models.evidence` and :mod:`~oia_lightning.models.prediction`.

Ablations are configurations: ``selector: null`` with a :class:`GlobalHead` is the only-global
branch (and, with a :class:`ResNetBackbone`, the paper's baseline); ``global_module: null``
drops the scene context from the object tensors (only-local, local selector).
"""

from __future__ import annotations

from typing import Literal

import torch
from lightning.pytorch import LightningModule
from lightning.pytorch.cli import LRSchedulerCallable, OptimizerCallable
from torch import Tensor, nn
from torch.nn import functional as F

from oia_lightning.data.outputs import BackboneOutput
from oia_lightning.errors import NonFiniteLossError
from oia_lightning.labels import ACTION_KEYS, EXPLANATION_KEYS, NUM_ACTIONS, NUM_EXPLANATIONS
from oia_lightning.metrics import MultilabelF1Scores, SplitMeans
from oia_lightning.models.action_rule import action_rule, masked_sum
from oia_lightning.models.contracts import wire_components
from oia_lightning.models.detector_record import DETECTOR_KEY, check_detector, detector_record
from oia_lightning.models.explanation_prior import ExplanationPrior
from oia_lightning.models.label_odds import explanation_pos_weight
from oia_lightning.models.non_finite import NON_FINITE_CHECK_EVERY, NonFiniteWatch
from oia_lightning.models.output import OIAOutput
from oia_lightning.models.prediction import PredictionRow, prediction_rows
from oia_lightning.models.selectors import AllObjectsPooled
from oia_lightning.models.weights import backbone_cache_key
from oia_lightning.runtime.compat import cli_hyperparameters

# Importable from here as before (tests and older code name them by this module).
__all__ = [
    "LOSS_TERMS",
    "NON_FINITE_CHECK_EVERY",
    "NonFiniteLossError",
    "OIAModule",
    "OIAOutput",
    "explanation_pos_weight",
]

# The loss terms, L_A and L_E, as :meth:`OIAModule.losses` names them.
LOSS_TERMS = ("action_loss", "explanation_loss")


class OIAModule(LightningModule):
    """The paper's network with swappable components.

    Args:
        backbone: a :mod:`~oia_lightning.models.backbones` module (frozen detector or ResNet).
        head: :class:`~oia_lightning.models.heads.OIAHead` after a selector, or
            :class:`~oia_lightning.models.heads.GlobalHead` without one.
        global_module: scene context for the object tensors; ``None`` for none.
        selector: a :mod:`~oia_lightning.models.selectors` module; ``None`` predicts from
            the (global-module or backbone) scene features alone.
        geometry: :class:`~oia_lightning.models.geometry.ObjectGeometry` to add each kept
            object's box, class and score to its slot before the head; ``None`` (the paper) for none.
        scene_branch: :class:`~oia_lightning.models.scene_branch.SceneBranch`, a light network
            trained with the OIA loss on the backbone's reduced frames (``scene_image``), its map
            concatenated to the global module's; needs a global module. ``None`` (the paper) for none.
        scene_branch_lr: the scene branch's own learning rate (a parameter group of the
            optimiser); ``None`` for the optimiser's.
        explanation_weight: lambda, the weight of the explanation loss.
        action_weight: weight of the action loss (0 = explanations only).
        action_pos_weight: BCE positive-class weight per action (F, S, L, R).
        explanation_balance: each explanation's BCE positive-class weight is (negatives /
            positives) ** ``explanation_balance`` in the training split, counted when fitting
            starts and kept in the checkpoint (0, the paper: 1 for every label; 0.5: the square
            root of the odds, so that a label on in 4% of the frames weighs about 5 times a common
            one). Rare labels are otherwise never predicted at the 0.5 threshold the metrics use.
            The probabilities undo the weights; the decisions stay ``logit > 0``
            (:class:`~oia_lightning.models.explanation_prior.ExplanationPrior`).
        explanation_adjustment: post-hoc logit adjustment (Menon et al., ICLR 2021): each
            explanation is decided when ``logit + explanation_adjustment * log d > 0``, d the
            training split's odds against it (``explanation_odds``, counted when fitting starts,
            kept in the checkpoint); 0 (the paper): ``logit > 0``. Only which explanations are
            predicted moves, and a checkpoint can be evaluated at another value
            (``--model.explanation_adjustment A``).
        action_loss: ``"bce"``, the paper's multiple actions (one sigmoid each), or ``"softmax"``,
            its Table 6 single action: a 4-way softmax trained with cross-entropy on one action per
            image, predicted by its one-hot argmax, scored against the multi-label truth
            (:mod:`~oia_lightning.models.action_rule`; the module's ``action_rule``).
        channels_last: keep 4-D weights (and so activations) in the channels-last memory layout,
            which oneDNN (CPU) and cuDNN run faster, above all under bf16 autocast
            (``trainer.precision: bf16-mixed``).
        optimizer: builds the optimiser from the trainable parameters (default: the paper's
            Adam, lr 1e-3, weight decay 1e-4).
        lr_scheduler: builds the schedule (default: the paper's StepLR, step 10 epochs, gamma 0.1).
    """

    def __init__(
        self,
        backbone: nn.Module,
        head: nn.Module,
        global_module: nn.Module | None = None,
        selector: nn.Module | None = None,
        geometry: nn.Module | None = None,
        scene_branch: nn.Module | None = None,
        scene_branch_lr: float | None = None,
        explanation_weight: float = 1.0,
        action_weight: float = 1.0,
        action_pos_weight: list[float] = [1.0, 1.0, 2.0, 2.0],  # noqa: B006 - read only; jsonargparse needs a literal
        explanation_balance: float = 0.0,
        explanation_adjustment: float = 0.0,
        action_loss: Literal["bce", "softmax"] = "bce",
        channels_last: bool = False,
        optimizer: OptimizerCallable | None = None,
        lr_scheduler: LRSchedulerCallable | None = None,
    ) -> None:
        super().__init__()
        # Under the Lightning CLI the hparams are the parsed config (class paths and plain values),
        # kept whole so a checkpoint records its architecture; built from Python, modules and
        # callables are not hyper-parameters. Parameters are logged by the tracking callback.
        components = [
            "backbone",
            "head",
            "global_module",
            "selector",
            "geometry",
            "scene_branch",
            "optimizer",
            "lr_scheduler",
        ]
        self.save_hyperparameters(ignore=None if cli_hyperparameters() is not None else components, logger=False)
        self.backbone = backbone
        self.global_module = global_module
        self.selector = selector
        self.geometry = geometry
        self.scene_branch = scene_branch
        self.scene_branch_lr = scene_branch_lr
        self.head = head
        self.explanation_weight = explanation_weight
        self.action_weight = action_weight
        self.action_rule = action_rule(action_loss)
        self.register_buffer(
            "action_pos_weight", torch.tensor(action_pos_weight, dtype=torch.float32), persistent=False
        )
        self.prior = ExplanationPrior(explanation_balance, explanation_adjustment)
        # The prior's tensors, set from the training split's label counts when fitting starts (see
        # setup), 1 until then: the loss's weights w and the odds d, raised to the adjustment at use
        # (a checkpoint can be evaluated at another explanation_adjustment).
        self.register_buffer("explanation_pos_weight", torch.ones(NUM_EXPLANATIONS))
        self.register_buffer("explanation_odds", torch.ones(NUM_EXPLANATIONS))
        self.optimizer_factory = optimizer
        self.scheduler_factory = lr_scheduler
        # Set (by `oia ... --allow_other_detector true`) to load a checkpoint whose detector differs.
        self.allow_other_detector = False
        # The first training step whose loss was not finite, kept on the device (checked every
        # NON_FINITE_CHECK_EVERY steps), so that no step waits for the host.
        self.non_finite = NonFiniteWatch()
        # Each component as its contract states, built from the sizes the others give.
        wire_components(backbone, head, global_module, selector, geometry, scene_branch)
        self.metrics = nn.ModuleDict(
            {
                f"{stage}_{kind}": MultilabelF1Scores(n)
                for stage in ("val", "test")
                for kind, n in (("action", NUM_ACTIONS), ("explanation", NUM_EXPLANATIONS))
            }
        )
        # The evaluation loss terms as sums and counts over the split, summed across ranks: a mean
        # of per-batch (or per-rank) means would weigh a short last batch like a full one. (Not
        # torchmetrics' MeanMetric: with nan_strategy="disable" it drops the weights given to it,
        # Lightning-AI/torchmetrics#3434, and so averaged the batch means.)
        self.eval_losses = nn.ModuleDict({stage: SplitMeans(LOSS_TERMS) for stage in ("val", "test")})
        if channels_last:
            self.to(memory_format=torch.channels_last)

    # ----------------------------------------------------------------- forward
    def encode(self, batch: dict) -> BackboneOutput:
        """Backbone outputs for a batch: ``batch["features"]`` when the data module serves the
        feature cache (the frozen backbone does not run), else the backbone run on ``image``."""
        if "features" in batch:
            # Stored in float16: the feature maps in the model's own dtype (one cast per field when packed).
            return batch["features"].apply(lambda t: t, features_fn=lambda t: t.to(self.dtype))
        return self.backbone(batch["image"], file_names=batch.get("file_name"))

    def setup(self, stage: str) -> None:
        # Features cached by another backbone than this one are refused, never silently used.
        datamodule = getattr(self.trainer, "datamodule", None)
        needed = self.prior.uses_odds
        if stage == "fit" or needed:  # fitting always counts the odds (kept for any later adjustment)
            self.count_explanation_weights(datamodule, required=stage == "fit" and needed)
        cache = getattr(datamodule, "feature_cache", None)
        if cache is not None:
            cache.check_backbone(backbone_cache_key(self.backbone))
        # Oracle objects come from box labels of the unmirrored frame.
        if self.backbone.objects == "labels" and stage == "fit":
            if (getattr(getattr(datamodule, "hparams", None), "hflip", 0) or 0) > 0:
                raise ValueError(
                    "objects: labels (oracle objects) cannot train with data.hflip: the label boxes are not mirrored"
                )

    def count_explanation_weights(self, datamodule, required: bool) -> None:
        """Set ``explanation_odds`` and, with ``explanation_balance``, ``explanation_pos_weight`` from
        ``datamodule``'s training split; without one, raise when ``required``, else leave them: a
        checkpoint restores its own (:meth:`on_load_checkpoint`)."""
        odds = self.prior.training_odds(datamodule, required)
        if odds is None:
            return
        self.explanation_odds.copy_(odds)
        weights = self.prior.pos_weight(odds)
        if weights is not None:
            self.explanation_pos_weight.copy_(weights)

    def explanation_probabilities(self, out: OIAOutput) -> Tensor:
        """(B, 21) the explanations' probabilities: ``sigmoid(logit - log w)`` with w the loss's
        positive-class weights (1, the paper's, leaves the logits as they are). Calibrated when the
        loss was: the decisions (``logit > 0``) are not changed by it."""
        return torch.sigmoid(self.explanation_probability_logits(out))

    def explanation_probability_logits(self, out: OIAOutput) -> Tensor:
        """(B, 21) float: the logits of :meth:`explanation_probabilities`."""
        return self.prior.probability_logits(out.explanation_logits, self.explanation_pos_weight)

    def explanation_decision_logits(self, out: OIAOutput) -> Tensor:
        """(B, 21) scores the explanation metrics threshold at 0: the logits plus
        ``explanation_adjustment * log(explanation_odds)`` (the paper's: the logits)."""
        return self.prior.decision_logits(out.explanation_logits, self.explanation_odds)

    def explanation_cuts(self) -> Tensor:
        """(21,) the probability (:meth:`explanation_probabilities`) above which each explanation is
        decided: 1 / (1 + w d), w the loss's weights, d the decisions' (the paper's: 0.5)."""
        return self.prior.cuts(self.explanation_pos_weight, self.explanation_odds)

    def scene(self, feats: BackboneOutput) -> Tensor | None:
        """The global module's output (B, C, 7, 7), each image's from its own part of the feature
        map (``global_sizes``), so that a larger batch-mate's zero padding is never pooled with it."""
        if self.global_module is None:
            return None
        if feats.global_sizes is None:
            scene = self.global_module(feats.global_features)
        else:
            extents = feats.global_sizes.tolist()
            out: list[Tensor | None] = [None] * len(extents)
            for h, w in dict.fromkeys(map(tuple, extents)):
                idx = [i for i, e in enumerate(extents) if tuple(e) == (h, w)]
                for i, s in zip(idx, self.global_module(feats.global_features[idx, :, :h, :w]), strict=True):
                    out[i] = s
            scene = torch.stack(out)
        if self.scene_branch is not None:
            if feats.scene_image is None:
                raise ValueError(
                    "the scene branch needs the backbone's reduced frames, and this batch has none "
                    "(a feature cache built without model.backbone.init_args.scene_image?)"
                )
            scene = torch.cat([scene, self.scene_branch(feats.scene_image).to(scene.dtype)], dim=1)
        return scene

    def forward(self, batch: dict) -> OIAOutput:
        feats = self.encode(batch)
        return self.decide(feats, self.scene(feats), batch.get("file_name"))

    def decide(self, feats: BackboneOutput, scene: Tensor | None, file_names: list[str] | None = None) -> OIAOutput:
        """Everything after the scene: select the objects (with the scene), add their geometry, and
        the head's logits."""
        if self.selector is None:
            actions, explanations = self.head(scene if scene is not None else feats.global_features)
            return OIAOutput(actions, explanations, feats)
        if self.selector.takes_file_names:  # e.g. RandomSelector: draws seeded by the frames' names
            selection = self.selector(feats.objects, scene, file_names=file_names)
        else:
            selection = self.selector(feats.objects, scene)
        if self.geometry is not None:
            selection = self.geometry(selection, feats)
        actions, explanations = self.head(selection)
        return OIAOutput(actions, explanations, feats, selection)

    def losses(self, out: OIAOutput, batch: dict, keep: Tensor | None = None) -> dict[str, Tensor]:
        """The loss terms, means over the images of ``batch`` (only those where ``keep`` (B,) bool
        is set: an evaluation batch's padding under DDP is left out), and ``"loss"``, their
        weighted sum; an empty selection gives 0."""
        means = {name: total / count.clamp(min=1) for name, (total, count) in self.loss_sums(out, batch, keep).items()}
        return {"loss": self.objective(means), **means}

    def loss_sums(self, out: OIAOutput, batch: dict, keep: Tensor | None = None) -> dict[str, tuple[Tensor, Tensor]]:
        """Each of :data:`LOSS_TERMS` as (sum (), count ()) over the images of ``batch`` where
        ``keep`` (B,) bool is set (all when ``None``): ``action_loss`` over the action labels (one
        per image for the softmax head, with an unknown action counted nowhere),
        ``explanation_loss`` over the 21 explanation labels. Masked, not indexed, so that no step
        waits for the host."""
        rows = (
            torch.ones(len(out.action_logits), dtype=torch.bool, device=out.action_logits.device)
            if keep is None
            else keep
        )
        action = self.action_rule.loss_sum(out.action_logits, batch, rows, self.action_pos_weight)
        per_label = F.binary_cross_entropy_with_logits(
            out.explanation_logits, batch["explanations"], pos_weight=self.explanation_pos_weight, reduction="none"
        )
        return {"action_loss": action, "explanation_loss": masked_sum(per_label, rows[:, None].expand_as(per_label))}

    def objective(self, means: dict[str, Tensor]) -> Tensor:
        """``action_weight * L_A + lambda * L_E`` from the terms' means (a batch's or a split's)."""
        return self.action_weight * means["action_loss"] + self.explanation_weight * means["explanation_loss"]

    def action_probabilities(self, out: OIAOutput) -> Tensor:
        """(B, 4) action probabilities: one sigmoid per action, or the softmax head's softmax."""
        return self.action_rule.probabilities(out.action_logits)

    def action_decision_logits(self, out: OIAOutput) -> Tensor:
        """(B, 4) scores the action metrics threshold at 0: the logits, or for the softmax head its
        one-hot argmax as +1 (predicted) / -1 (not)."""
        return self.action_rule.decision_logits(out.action_logits)

    # ---------------------------------------------------------------- training
    def training_step(self, batch: dict, batch_idx: int) -> Tensor:
        out = self(batch)
        losses = self.losses(out, batch)
        self.non_finite.note(losses["loss"].detach(), self.global_step, self.current_epoch, batch_idx)
        if (batch_idx + 1) % NON_FINITE_CHECK_EVERY == 0 or batch_idx + 1 == self.trainer.num_training_batches:
            self.non_finite.check(self.all_gather)
        bs = len(batch["file_name"])
        # The epoch's losses as one point each (an interrupted epoch leaves none behind, so a
        # resumed run repeats no point), and the step's loss every ``log_every_n_steps``.
        self.log_dict(
            {f"train/{k}": v for k, v in losses.items()}, on_step=False, on_epoch=True, batch_size=bs, sync_dist=True
        )
        self.log("train/loss_step", losses["loss"], on_step=True, on_epoch=False, batch_size=bs)
        self.log("loss", losses["loss"], prog_bar=True, logger=False, on_step=True, on_epoch=False, batch_size=bs)
        return losses["loss"]

    def on_validation_start(self) -> None:
        # Before validation, and so before the checkpoints it triggers: never save diverged weights.
        if self.trainer.state.fn == "fit":
            self.non_finite.check(self.all_gather)

    def _eval_step(self, batch: dict, stage: str) -> OIAOutput:
        out = self(batch)
        # Under DDP an evaluation split is padded to equal shares; padding counts nowhere.
        keep = ~batch["padding"] if "padding" in batch else None
        self.eval_losses[stage].update(self.loss_sums(out, batch, keep))
        actions, explanations = self.action_decision_logits(out), self.explanation_decision_logits(out)
        if keep is not None:
            actions, explanations = actions[keep], explanations[keep]
        self.metrics[f"{stage}_action"].update(actions, batch["actions"] if keep is None else batch["actions"][keep])
        self.metrics[f"{stage}_explanation"].update(
            explanations, batch["explanations"] if keep is None else batch["explanations"][keep]
        )
        return out

    def _log_metrics(self, stage: str) -> None:
        # Computed and reset here, as the F1s: the sanity check's batches never count. The loss is
        # the objective of the whole split, each term a mean over all its images' labels.
        self.log(f"{stage}/loss", self.objective(self.eval_losses[stage].compute()).float(), sync_dist=True)
        self.eval_losses[stage].reset()
        for kind, keys in (("action", ACTION_KEYS), ("explanation", EXPLANATION_KEYS)):
            metric = self.metrics[f"{stage}_{kind}"]
            result = metric.compute()
            values = {f"{stage}/{kind}_f1_all": result["f1_all"], f"{stage}/{kind}_mf1": result["mf1"]}
            values.update({f"{stage}/{kind}_f1_{k}": v for k, v in zip(keys, result["per_class"])})
            # Already the same on every DDP rank (the metric syncs its states); sync_dist=True only
            # tells Lightning so (a mean of equal values).
            self.log_dict(values, prog_bar=False, sync_dist=True)
            metric.reset()

    def validation_step(self, batch: dict, batch_idx: int) -> None:
        self._eval_step(batch, "val")

    def on_validation_epoch_end(self) -> None:
        self._log_metrics("val")

    def test_step(self, batch: dict, batch_idx: int) -> OIAOutput:
        return self._eval_step(batch, "test")  # the outputs feed the test figures

    def on_test_epoch_end(self) -> None:
        self._log_metrics("test")

    @property
    def has_object_slots(self) -> bool:
        """Whether each slot the head reads is one object (a selector that keeps objects, not one
        that pools them): then :mod:`~oia_lightning.models.evidence` says what each kept object does."""
        return self.selector is not None and not isinstance(self.selector, AllObjectsPooled)

    def predict_step(self, batch: dict, batch_idx: int) -> list[PredictionRow]:
        """Per image: probabilities, detected objects, which were selected and their evidence, the
        scene cells' evidence (tensors on CPU)."""
        if not batch["file_name"]:  # every image of the batch was unreadable (the writer says which)
            return []
        return self.prediction_rows(self(batch), batch, cells=True)

    def prediction_rows(self, out: OIAOutput, batch: dict, cells: bool = False) -> list[PredictionRow]:
        """``out`` of ``batch`` as one :class:`~oia_lightning.models.prediction.PredictionRow` per
        image; ``cells``: with each image's scene-cell evidence, as ``oia predict`` writes."""
        return prediction_rows(self, out, batch, cells)

    # --------------------------------------------------------------- optimiser
    def configure_optimizers(self):
        params: list = [p for p in self.parameters() if p.requires_grad]
        if self.scene_branch is not None and self.scene_branch_lr is not None:
            own = {id(p) for p in self.scene_branch.parameters()}
            params = [
                {"params": [p for p in params if id(p) not in own]},
                {"params": [p for p in params if id(p) in own], "lr": self.scene_branch_lr},
            ]
        if self.optimizer_factory is None:
            optimizer = torch.optim.Adam(params, lr=1e-3, weight_decay=1e-4)
        else:
            optimizer = self.optimizer_factory(params)
        if self.scheduler_factory is None:
            scheduler = torch.optim.lr_scheduler.StepLR(optimizer, step_size=10, gamma=0.1)
        else:
            scheduler = self.scheduler_factory(optimizer)
        return {"optimizer": optimizer, "lr_scheduler": {"scheduler": scheduler, "interval": "epoch"}}

    # ------------------------------------------------------------- checkpoints
    def on_save_checkpoint(self, checkpoint: dict) -> None:
        # A frozen backbone with reloadable weights is rebuilt from them, not stored.
        if not self.backbone.persistent:
            state = checkpoint["state_dict"]
            for key in [k for k in state if k.startswith("backbone.")]:
                del state[key]
            checkpoint["oia_backbone_omitted"] = True

        record = detector_record(self.backbone)
        if record is not None:
            checkpoint[DETECTOR_KEY] = record

    def on_load_checkpoint(self, checkpoint: dict) -> None:
        self.check_detector(checkpoint)
        # A checkpoint saved before the loss weights were kept: those counted at setup, else 1.
        checkpoint["state_dict"].setdefault("explanation_pos_weight", self.explanation_pos_weight.clone())
        checkpoint["state_dict"].setdefault("explanation_odds", self.explanation_odds.clone())
        if checkpoint.get("oia_backbone_omitted"):
            state = checkpoint["state_dict"]
            for key, value in self.backbone.state_dict().items():
                state.setdefault(f"backbone.{key}", value)

    def check_detector(self, checkpoint: dict) -> None:
        """Refuse ``checkpoint`` when it was trained on another frozen detector than this model's
        (:func:`~oia_lightning.models.detector_record.check_detector`)."""
        check_detector(checkpoint, self.backbone, self.allow_other_detector)
