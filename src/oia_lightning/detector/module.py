"""The detector stage: a torchvision Faster R-CNN trained on BDD100K's 10 box classes, and its export.

The paper trains its detector on BDD100K detection labels, then trains the OIA network with it
frozen (docs/BDD-OIA-FACTS.md sections 5 and 7). :class:`DetectorModule` is that first stage;
:func:`export_weights` writes the file the OIA backbone loads
(``--model.backbone.init_args.weights FILE``)::

    {"architecture": "fasterrcnn_mobilenet_v3_large_320_fpn",
     "classes": ["pedestrian", ..., "traffic sign"],
     "anchor_sizes": [8, 16, 32, 64, 128],                 # when set
     "state_dict": <the torchvision model's state dict>,
     "heads": {"colour": <state dict>, "lanes": <state dict>}}   # the optional heads it had, if any

Evaluation logs :class:`~oia_lightning.detector.metrics.DetectionScores` as ``{stage}/<score>``:
COCO-style mAP (``map``, ``map_50``, by size, per class ``ap_<class>`` and ``ap50_<class>``), AP@0.5
of the small objects (``ap50_small``) and of every box whatever its class (``ap50_agnostic``), and
the share of labelled objects among each image's k best boxes (``recall50_top<k>``).

Optional heads (``oia_lightning.detector.heads``), each switched on by its loss weight: with
``colour_weight`` > 0 a traffic-light colour head on the lights' RoI features, logged as
``{stage}/colour_acc`` (accuracy over the labelled lights), ``{stage}/colour_acc_detected`` (over
the detected lights that overlap a labelled one, as the OIA model sees lights), ``{stage}/lights_detected``
(the share of labelled lights so detected) and ``train/colour_loss``; with
``lane_weight`` > 0 a lane-marking head on the global feature map, logged as ``{stage}/lane_iou_<class>``
and ``{stage}/lane_miou`` (cells, logit > 0) and ``train/lane_loss``. A frame without lane labels adds
no lane loss. The export records the heads and keeps their weights under ``"heads"``.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Literal

import torch
from lightning.pytorch import LightningModule
from lightning.pytorch.cli import LRSchedulerCallable, OptimizerCallable
from torch import Tensor, nn
from torchvision.models.detection.faster_rcnn import FastRCNNPredictor

from oia_lightning.data.detection_labels import LIGHT_CLASS
from oia_lightning.data.outputs import to_float_images
from oia_lightning.detector.cpu_training import prepare_for_cpu_training
from oia_lightning.detector.heads import LaneHead, LaneIoU, LightColourHead, lane_cells
from oia_lightning.detector.metrics import DetectionScores, match_labels
from oia_lightning.errors import NonFiniteLossError, WeightsError
from oia_lightning.labels import DETECTION_CLASSES
from oia_lightning.models.detector_backbone import DetectorArchitecture, NoResizeTransform, global_level
from oia_lightning.models.weights import build_torchvision_model
from oia_lightning.runtime.compat import cli_hyperparameters

STATE_PREFIX = "detector."
HEADS_PREFIX = "heads."
ANCHORS_KEY = "anchor_sizes"  # in a checkpoint of DetectorModule


def build_detector(
    architecture: str,
    weights: str | None = None,
    weights_backbone: str | None = None,
    min_size: int | None = None,
    max_size: int | None = None,
    seed: int = 0,
    anchor_sizes: list[int] | None = None,
    **kwargs: Any,
) -> nn.Module:
    """A torchvision Faster R-CNN predicting ``DETECTION_CLASSES`` (+ background).

    ``weights``: None (random, seeded), a local file (a detector export or a state dict) or a
    torchvision weights name; when the loaded classes differ from BDD100K's, the box predictor is
    replaced by a new one. ``weights_backbone``: ImageNet weights for a random detector's backbone
    (a torchvision name; downloaded on first use). ``min_size``/``max_size``: torchvision's resize;
    None for none (the frame is used at its served size, as the OIA backbone uses it).
    ``anchor_sizes``: the RPN's anchor sizes in pixels (five, smallest first) instead of the
    architecture's 32-512; the export records them and the OIA backbone uses them.
    ``kwargs``: other builder arguments (e.g. ``box_batch_size_per_image``).
    """
    if (min_size is None) != (max_size is None):
        raise ValueError(f"min_size and max_size are given together (or both null), got {min_size} and {max_size}")
    if min_size is not None:
        kwargs.update(min_size=min_size, max_size=max_size)
    if weights_backbone is not None:
        kwargs["weights_backbone"] = weights_backbone
    classes = list(DETECTION_CLASSES)
    try:
        model, loaded = build_torchvision_model(
            architecture, weights, seed, classes if weights is None else None, anchor_sizes, **kwargs
        )
    except WeightsError:
        raise
    except Exception as err:  # a failed download shows up as many error types
        if weights_backbone is None:
            raise
        raise WeightsError(
            f"Could not load the backbone weights {weights_backbone!r} for {architecture} ({type(err).__name__}: {err}). "
            f"torchvision downloads them on first use, which needs a network; use `weights_backbone: null` to train "
            f"from scratch, or `weights: FILE` to start from a local detector."
        ) from err
    predictor = model.roi_heads.box_predictor
    if weights is not None and (loaded != classes or predictor.cls_score.out_features != len(classes) + 1):
        # Another label set (e.g. COCO's): keep the features, learn a new BDD100K box predictor.
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            model.roi_heads.box_predictor = FastRCNNPredictor(predictor.cls_score.in_features, len(classes) + 1)
    if min_size is None:
        t = model.transform
        model.transform = NoResizeTransform(t.image_mean, t.image_std, t.size_divisible)
    return model


class DetectorModule(LightningModule):
    """Faster R-CNN on BDD100K-format boxes: the detector the OIA network later uses frozen.

    Batches are the detection data module's (lists of uint8 images, boxes and labels).

    Args:
        architecture: a torchvision Faster R-CNN builder name (the ones the OIA backbone accepts).
        weights: where to start: None (random, seeded by ``seed``), a local file (an export of
            this stage or a state dict), or a torchvision weights name (needs a network once).
        weights_backbone: ImageNet weights for the backbone of a random detector (a torchvision
            name such as ``IMAGENET1K_V1``; needs a network once); None trains from scratch.
        min_size: torchvision's resize (shorter side); None (with ``max_size`` None) keeps the
            served size, which is what the frozen OIA backbone sees.
        max_size: torchvision's resize (longer side).
        anchor_sizes: the RPN's five anchor sizes in pixels, smallest first (default the
            architecture's 32-512); smaller ones suit small objects. Recorded in the export.
        model_kwargs: other builder arguments that leave the weights' shapes alone, e.g. the
            training samplers ``rpn_batch_size_per_image``, ``box_batch_size_per_image``.
        optimizer: builds the optimiser from the parameters (default SGD, lr 0.01, momentum 0.9,
            weight decay 1e-4).
        lr_scheduler: builds the schedule (default: constant), stepped every ``scheduler_interval``.
        scheduler_interval: ``"epoch"`` or ``"step"`` (then e.g. a cosine's ``T_max`` is in steps).
        warmup_steps: linear learning-rate warm-up over the first optimiser steps (0 for none),
            multiplying the schedule's rate (PyTorch's step, multi-step and cosine schedules chain).
        colour_weight: weight of the traffic-light colour head's loss (cross-entropy over the
            labelled lights); 0 for no colour head.
        lane_weight: weight of the lane-marking head's loss (binary cross-entropy per cell and
            class); 0 for no lane head.
        lane_pos_weight: weight of a lane cell that is on, against one that is off (markings are thin).
        recall_at: the box counts k at which ``{stage}/recall50_top<k>`` is logged, the share of
            labelled objects among an image's k best boxes (default 5 and 10; set it to the OIA
            model's number of kept objects).
    """

    def __init__(
        self,
        architecture: DetectorArchitecture = "fasterrcnn_resnet50_fpn",
        weights: str | None = None,
        weights_backbone: str | None = None,
        min_size: int | None = None,
        max_size: int | None = None,
        anchor_sizes: list[int] | None = None,
        model_kwargs: dict[str, Any] | None = None,
        seed: int = 0,
        optimizer: OptimizerCallable | None = None,
        lr_scheduler: LRSchedulerCallable | None = None,
        scheduler_interval: Literal["epoch", "step"] = "epoch",
        warmup_steps: int = 0,
        colour_weight: float = 0.0,
        lane_weight: float = 0.0,
        lane_pos_weight: float = 4.0,
        recall_at: list[int] | None = None,
    ) -> None:
        super().__init__()
        if colour_weight < 0 or lane_weight < 0 or lane_pos_weight <= 0:
            raise ValueError(
                f"colour_weight and lane_weight must be >= 0 (0: no head) and lane_pos_weight > 0, "
                f"got {colour_weight}, {lane_weight}, {lane_pos_weight}"
            )
        # As in OIAModule: under the CLI the hparams are the parsed config; from Python, the
        # callables are not hyper-parameters.
        callables = ["optimizer", "lr_scheduler"]
        self.save_hyperparameters(ignore=None if cli_hyperparameters() is not None else callables, logger=False)
        self.architecture = architecture
        self.classes = list(DETECTION_CLASSES)
        self.detector = build_detector(
            architecture, weights, weights_backbone, min_size, max_size, seed, anchor_sizes, **(model_kwargs or {})
        )
        channels = self.detector.backbone.out_channels
        self.heads = nn.ModuleDict()
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            if colour_weight > 0:
                self.heads["colour"] = LightColourHead(channels)
            if lane_weight > 0:
                self.heads["lanes"] = LaneHead(channels)
        self.loss_weights = {"colour": colour_weight, "lanes": lane_weight}
        self.lane_pos_weight = lane_pos_weight
        prepare_for_cpu_training(self.detector)  # same weights and detections, faster to train on CPU
        self.optimizer_factory = optimizer
        self.scheduler_factory = lr_scheduler
        self.scheduler_interval = scheduler_interval
        self.warmup_steps = warmup_steps
        self.metrics = nn.ModuleDict(
            {stage: DetectionScores(self.classes, recall_at or (5, 10)) for stage in ("val", "test")}
        )
        self.lane_iou = nn.ModuleDict({stage: LaneIoU() for stage in ("val", "test")})
        # right, labelled lights; then right and matched among the lights the detector found
        self._colour_counts = {stage: [0, 0, 0, 0] for stage in ("val", "test")}

    # ------------------------------------------------------------------- forward
    def forward(self, images: list[Tensor]) -> list[dict[str, Tensor]]:
        """Detections per image: ``boxes`` (N, 4) in input pixels, ``scores`` (N,), ``labels`` (N,)."""
        return self.detector(to_float_images(images))

    def _run(
        self, batch: dict, with_targets: bool
    ) -> tuple[dict[str, Tensor], list[dict[str, Tensor]], dict[str, Tensor]]:
        """torchvision's Faster R-CNN forward, step by step, so that the heads see its features.

        Returns the detector's losses (training) or its detections in input pixels (evaluation),
        and the heads' outputs on the transformed frames: ``colour`` (N, colours) logits of the
        labelled lights with ``colour_target`` (N,), ``lanes`` (B', K, h, w) logits of the frames
        with lane labels with ``lane_target`` and ``lane_valid``.
        """
        det = self.detector
        images = to_float_images(batch["image"])
        original_sizes = [tuple(im.shape[-2:]) for im in images]
        targets = None
        if with_targets:
            targets = [{"boxes": b, "labels": c} for b, c in zip(batch["boxes"], batch["labels"], strict=True)]
        image_list, targets_t = det.transform(images, targets)
        features = det.backbone(image_list.tensors)
        proposals, proposal_losses = det.rpn(image_list, features, targets_t if self.training else None)
        detections, detector_losses = det.roi_heads(
            features, proposals, image_list.image_sizes, targets_t if self.training else None
        )
        heads: dict[str, Tensor] = {}
        if not self.training and "colour" in self.heads and targets_t is not None:
            heads.update(self._detected_light_colours(features, image_list.image_sizes, detections, targets_t, batch))
        if not self.training:
            detections = det.transform.postprocess(detections, image_list.image_sizes, original_sizes)
        if "colour" in self.heads and targets_t is not None:
            lights = [t["boxes"][t["labels"] == LIGHT_CLASS] for t in targets_t]
            colours = [c[lab == LIGHT_CLASS] for c, lab in zip(batch["colours"], batch["labels"], strict=True)]
            if sum(len(b) for b in lights):
                pooled = det.roi_heads.box_roi_pool(features, lights, image_list.image_sizes)
                heads["colour"] = self.heads["colour"](pooled)
                heads["colour_target"] = torch.cat(colours)
        if "lanes" in self.heads:
            lanes = batch.get("lanes") or [None] * len(images)
            have = [i for i, t in enumerate(lanes) if t is not None]
            if have:
                fmap = features[global_level(features, image_list.tensors.shape[-2])]
                stride = image_list.tensors.shape[-2] / fmap.shape[-2]
                cells = [lane_cells(lanes[i], image_list.image_sizes[i], stride, tuple(fmap.shape[-2:])) for i in have]
                heads["lanes"] = self.heads["lanes"](fmap[have])
                heads["lane_target"] = torch.stack([c for c, _ in cells])
                heads["lane_valid"] = torch.stack([v for _, v in cells])
        return {**proposal_losses, **detector_losses}, detections, heads

    def _detected_light_colours(
        self, features: dict[str, Tensor], sizes: list, detections: list[dict], targets: list[dict], batch: dict
    ) -> dict[str, Tensor]:
        """The colour head on the detected lights that overlap a labelled one (IoU >= 0.5, the
        detection overlapping it most), as the OIA model sees a light: ``colour_detected`` (M, colours)
        logits and ``colour_detected_target`` (M,)."""
        boxes, colours = [], []
        for d, t, c, lab in zip(detections, targets, batch["colours"], batch["labels"], strict=True):
            lights = t["boxes"][t["labels"] == LIGHT_CLASS]
            found = d["boxes"][d["labels"] == LIGHT_CLASS]
            matched, index = match_labels(lights, found)
            boxes.append(found[index[matched]])
            colours.append(c[lab == LIGHT_CLASS][matched])
        out = {}
        if sum(len(b) for b in boxes):
            pooled = self.detector.roi_heads.box_roi_pool(features, boxes, sizes)
            out["colour_detected"] = self.heads["colour"](pooled)
            out["colour_detected_target"] = torch.cat(colours)
        return out

    def _head_losses(self, heads: dict[str, Tensor]) -> dict[str, Tensor]:
        """{head name: its loss} of the heads that had labels in the batch."""
        losses = {}
        if "colour" in heads:
            losses["colour"] = nn.functional.cross_entropy(heads["colour"].float(), heads["colour_target"])
        if "lanes" in heads:
            logits, target, valid = heads["lanes"].float(), heads["lane_target"], heads["lane_valid"]
            pos = logits.new_tensor(self.lane_pos_weight)
            per_cell = nn.functional.binary_cross_entropy_with_logits(logits, target, pos_weight=pos, reduction="none")
            mask = valid[:, None].expand_as(per_cell)
            losses["lanes"] = per_cell[mask].mean()
        return losses

    def training_step(self, batch: dict, batch_idx: int) -> Tensor:
        losses, _, heads = self._run(batch, with_targets=True)
        extra = self._head_losses(heads)
        loss = sum(losses.values()) + sum(self.loss_weights[name] * v for name, v in extra.items())
        losses.update({f"{name.removesuffix('s')}_loss": v for name, v in extra.items()})
        if not torch.isfinite(loss):
            raise NonFiniteLossError(
                f"The training loss became {loss.item()} at step {self.global_step} "
                f"(epoch {self.current_epoch}, batch {batch_idx}); the run stops, earlier checkpoints are kept."
            )
        bs = len(batch["image"])
        # As in OIAModule: the epoch's losses once an epoch, the step's loss every log_every_n_steps.
        self.log_dict({f"train/{k}": v for k, v in losses.items()}, on_step=False, on_epoch=True, batch_size=bs)
        self.log("train/loss", loss, on_step=False, on_epoch=True, batch_size=bs)
        self.log("train/loss_step", loss, on_step=True, on_epoch=False, batch_size=bs)
        self.log("loss", loss, prog_bar=True, logger=False, on_step=True, on_epoch=False, batch_size=bs)
        return loss

    def _eval_step(self, batch: dict, stage: str) -> None:
        # Evaluated in float32 whatever the trainer's precision: the OIA backbone runs it so by default.
        with torch.autocast(self.device.type, enabled=False):
            _, preds, heads = self._run(batch, with_targets=bool(self.heads))
        targets = [{"boxes": b, "labels": c} for b, c in zip(batch["boxes"], batch["labels"], strict=True)]
        self.metrics[stage].update(preds, targets)
        counts = self._colour_counts[stage]
        if "colour" in heads:
            counts[0] += int((heads["colour"].argmax(1) == heads["colour_target"]).sum())
            counts[1] += len(heads["colour_target"])
        if "colour_detected" in heads:
            counts[2] += int((heads["colour_detected"].argmax(1) == heads["colour_detected_target"]).sum())
            counts[3] += len(heads["colour_detected_target"])
        if "lanes" in heads:
            self.lane_iou[stage].update(heads["lanes"], heads["lane_target"], heads["lane_valid"])

    def _log_metrics(self, stage: str) -> None:
        metric = self.metrics[stage]
        values = {f"{stage}/{k}": v for k, v in metric.compute().items()}
        metric.reset()
        right, lights, right_found, found = self._colour_counts[stage]
        if lights:
            values[f"{stage}/colour_acc"] = right / lights  # on the labelled boxes
            # on the detected lights, as the OIA model sees them, and the share of lights detected
            values[f"{stage}/colour_acc_detected"] = right_found / found if found else 0.0
            values[f"{stage}/lights_detected"] = found / lights
        self._colour_counts[stage] = [0, 0, 0, 0]
        if "lanes" in self.heads:
            ious = self.lane_iou[stage].compute()
            self.lane_iou[stage].reset()
            values.update({f"{stage}/lane_{'miou' if c == 'mean' else 'iou_' + c}": v for c, v in ious.items()})
        self.log_dict({k: torch.as_tensor(v, dtype=torch.float32) for k, v in values.items()})

    def validation_step(self, batch: dict, batch_idx: int) -> None:
        self._eval_step(batch, "val")

    def on_validation_epoch_end(self) -> None:
        self._log_metrics("val")

    def test_step(self, batch: dict, batch_idx: int) -> None:
        self._eval_step(batch, "test")

    def on_test_epoch_end(self) -> None:
        self._log_metrics("test")

    def predict_step(self, batch: dict, batch_idx: int) -> list[dict]:
        """Per image: ``file_name``, ``boxes``, ``scores``, ``labels`` (tensors on CPU)."""
        preds = self(batch["image"])
        return [
            {"file_name": n, **{k: v.cpu() for k, v in p.items()}}
            for n, p in zip(batch["file_name"], preds, strict=True)
        ]

    # ----------------------------------------------------------------- optimiser
    def configure_optimizers(self):
        params = [p for p in self.parameters() if p.requires_grad]
        if self.optimizer_factory is None:
            optimizer = torch.optim.SGD(params, lr=0.01, momentum=0.9, weight_decay=1e-4)
        else:
            optimizer = self.optimizer_factory(params)
        schedulers = []
        if self.warmup_steps > 0:
            warmup = torch.optim.lr_scheduler.LinearLR(
                optimizer, 1.0 / self.warmup_steps, total_iters=self.warmup_steps
            )
            schedulers.append({"scheduler": warmup, "interval": "step"})
        if self.scheduler_factory is not None:
            schedulers.append({"scheduler": self.scheduler_factory(optimizer), "interval": self.scheduler_interval})
        return [optimizer], schedulers

    # -------------------------------------------------------------------- export
    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        # The anchors the model runs with (given, or read from a starting export): not a weight.
        checkpoint[ANCHORS_KEY] = anchor_sizes(self.detector)

    def export_state(self) -> dict[str, Any]:
        """The export (see the module docstring) of the weights in memory."""
        heads = {name: head.state_dict() for name, head in self.heads.items()}
        return export_state(
            self.architecture, self.classes, self.detector.state_dict(), anchor_sizes(self.detector), heads
        )


def anchor_sizes(detector: nn.Module) -> list[int]:
    """A torchvision Faster R-CNN's anchor sizes in pixels, smallest first."""
    return sorted({int(v) for level in detector.rpn.anchor_generator.sizes for v in level})


def export_state(
    architecture: str,
    classes: list[str],
    state_dict: dict[str, Tensor],
    anchors: list[int] | None = None,
    heads: dict[str, dict[str, Tensor]] | None = None,
) -> dict[str, Any]:
    """The export of a detector's state dict, in the layout of a detector built without
    pretrained backbone weights (the OIA backbone's): torchvision freezes the batch norm of an
    ImageNet backbone, which drops their ``num_batches_tracked`` buffers; they are put back.
    ``heads``: {name: state dict} of the optional heads it was trained with (``"heads"`` in the export)."""
    state = {k: v.detach().cpu().clone() for k, v in state_dict.items()}
    for key in [k for k in state if k.endswith(".running_mean")]:
        state.setdefault(key.removesuffix("running_mean") + "num_batches_tracked", torch.tensor(0, dtype=torch.long))
    export = {"architecture": architecture, "classes": list(classes), "state_dict": state}
    if anchors is not None:
        export["anchor_sizes"] = list(anchors)
    if heads:
        export["heads"] = {
            name: {k: v.detach().cpu().clone() for k, v in sd.items()} for name, sd in sorted(heads.items())
        }
    return export


def export_checkpoint(ckpt_path: str | os.PathLike[str], out: str | os.PathLike[str]) -> Path:
    """Write the export of a ``DetectorModule`` checkpoint to ``out``; returns ``out``.

    Raises:
        WeightsError: the file is not a detector checkpoint.
    """
    path = Path(ckpt_path)
    if not path.is_file():
        raise WeightsError(f"Checkpoint {path} does not exist.")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # any unpickling failure means "not a checkpoint"
        raise WeightsError(f"{path} is not a loadable checkpoint ({type(err).__name__}: {err}).") from err
    hparams = ckpt.get("hyper_parameters") if isinstance(ckpt, dict) else None
    state = ckpt.get("state_dict") if isinstance(ckpt, dict) else None
    if not isinstance(hparams, dict) or "architecture" not in hparams or not isinstance(state, dict):
        raise WeightsError(f"{path} is not a checkpoint of `oia detector fit` (no detector architecture in it).")
    detector = {k.removeprefix(STATE_PREFIX): v for k, v in state.items() if k.startswith(STATE_PREFIX)}
    anchors = ckpt.get(ANCHORS_KEY, hparams.get("anchor_sizes"))  # the key: those the model used
    heads: dict[str, dict[str, Tensor]] = {}
    for k, v in state.items():
        if k.startswith(HEADS_PREFIX):
            name, _, rest = k.removeprefix(HEADS_PREFIX).partition(".")
            heads.setdefault(name, {})[rest] = v
    return save_export(export_state(hparams["architecture"], list(DETECTION_CLASSES), detector, anchors, heads), out)


def save_export(export: dict[str, Any], out: str | os.PathLike[str]) -> Path:
    """``torch.save`` to ``out`` through a temporary file, so an interrupted write leaves no file."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    torch.save(export, tmp)
    os.replace(tmp, out)
    return out
