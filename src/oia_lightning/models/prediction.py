"""One image's prediction as the model makes it: :class:`PredictionRow`, and the rows of a batch.

The model writes the rows (:func:`prediction_rows`, ``OIAModule.predict_step``); their readers are
``oia predict``'s JSON record (:func:`~oia_lightning.outputs.explain.prediction_record`), the test
renders (:class:`~oia_lightning.evaluation.figures.TestFigures`) and the grounding score
(:mod:`oia_lightning.evaluation.grounding`).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from oia_lightning.metrics import predicted_labels
from oia_lightning.models.action_rule import MULTI_LABEL, ActionRule
from oia_lightning.models.evidence import cell_evidence, object_attention, object_evidence
from oia_lightning.models.output import OIAOutput

# What a row carries of each image's objects (BatchObjects fields).
DETECTIONS = ("boxes", "scores", "classes")


@dataclass
class PredictionRow:
    """One image's prediction, tensors on the CPU (N detected objects, n <= k of them kept).

    Always: ``file_name``; ``actions`` (4,) and ``explanations`` (21,) probabilities (the softmax
    head's actions: its softmax; the explanations with the loss's class weights undone). The
    model's rows also have the decisions the metrics score, ``action_decisions`` (4,) and
    ``explanation_decisions`` (21,) bool (by ``action_rule``), ``explanation_logits`` (21,) and
    ``explanation_cuts`` (21,), the probability above which each explanation is decided (0.5, or
    1 / (1 + w d), :mod:`oia_lightning.models.explanation_prior`). The rest is ``None`` when the
    model or the batch has none of it.
    """

    file_name: str
    actions: Tensor
    explanations: Tensor
    explanation_logits: Tensor | None = None
    action_decisions: Tensor | None = None
    explanation_decisions: Tensor | None = None
    explanation_cuts: Tensor | None = None
    action_rule: ActionRule = MULTI_LABEL
    # The detected objects, boxes (N, 4) in the model's input pixels, scores and classes (N,).
    boxes: Tensor | None = None
    scores: Tensor | None = None
    classes: Tensor | None = None
    # The selector's: the kept objects' indices (n,) in rank order, every object's score (N,).
    selected: Tensor | None = None
    selection_scores: Tensor | None = None
    # A head reading one object per slot: the kept objects (n,) in rank order, the occlusion
    # evidence of each on each explanation logit (n, 21) (:mod:`~oia_lightning.models.evidence`),
    # and for a head that attends over them, each explanation query's attention on each (n, 21).
    evidence_objects: Tensor | None = None
    evidence: Tensor | None = None
    attention: Tensor | None = None
    # With a global module, when asked: each scene cell's evidence (h*w, 21) on its grid (h, w).
    cell_evidence: Tensor | None = None
    cell_grid: tuple[int, int] | None = None
    # (height, width) (2,) of the original image and of the backbone's input (the boxes' frame).
    orig_size: Tensor | None = None
    input_size: Tensor | None = None
    # A video's frame: where it is in the video.
    frame_index: int | None = None
    time_s: float | None = None
    # The labels, 0/1 (4,) and (21,), when the image has them.
    true_actions: Tensor | None = None
    true_explanations: Tensor | None = None


def prediction_rows(model, out: OIAOutput, batch: dict, cells: bool = False) -> list[PredictionRow]:
    """``out`` of ``batch`` as one :class:`PredictionRow` per image; ``cells``: with each image's
    scene-cell evidence (as ``oia predict`` writes). ``model``: the
    :class:`~oia_lightning.models.oia_module.OIAModule` that computed ``out``."""
    a = model.action_probabilities(out).cpu()
    logits_e = out.explanation_logits.float().cpu()
    e = model.explanation_probabilities(out).cpu()
    # The decisions the metrics score (logit > 0, or the softmax head's argmax), beside the
    # probabilities: a probability rounded to 0.5 in float32 must not flip a decision.
    decided_a = model.action_rule.decisions(out.action_logits).cpu()
    decided_e = predicted_labels(model.explanation_decision_logits(out)).cpu()
    cuts = model.explanation_cuts().cpu()  # the probability above which each is decided
    objects = out.features.objects
    evidence = object_evidence(model, out) if objects is not None else None
    attention = object_attention(model, out) if evidence is not None else None
    per_cell = cell_evidence(model, out, batch.get("file_name")) if cells else None
    grid = None if per_cell is None else (model.global_module.pool_size,) * 2
    # Each image's detections: one copy to the host per field, then views per image.
    detections = {} if objects is None else {k: objects.per_image(getattr(objects, k).cpu()) for k in DETECTIONS}
    sel = out.selection
    rows = []
    for i, name in enumerate(batch["file_name"]):
        row = PredictionRow(name, a[i], e[i], logits_e[i], decided_a[i], decided_e[i], cuts, model.action_rule)
        for key, per_image in detections.items():
            setattr(row, key, per_image[i])
        if evidence is not None:  # per kept object (rank order)
            row.evidence_objects = sel.indices[i][sel.mask[i]].cpu()
            row.evidence = evidence[i][sel.mask[i]].cpu()
        if attention is not None:
            row.attention = attention[i][sel.mask[i]].cpu()
        if per_cell is not None:
            row.cell_evidence, row.cell_grid = per_cell[i].cpu(), grid
        if sel is not None:
            row.selected = sel.indices[i][sel.mask[i]].cpu()
            if sel.scores is not None:
                row.selection_scores = sel.image_scores(i).detach().cpu()
        if "orig_size" in batch:
            row.orig_size = batch["orig_size"][i].cpu()
        if "frame_index" in batch:
            row.frame_index, row.time_s = batch["frame_index"][i], batch["time_s"][i]
        # The boxes' frame, inline or cached (a cached batch has no image): the backbone's input size.
        if out.features.image_sizes is not None:
            row.input_size = out.features.image_sizes[i].cpu()
        elif "image" in batch:
            row.input_size = torch.tensor(batch["image"][i].shape[-2:])
        if "actions" in batch:
            row.true_actions = batch["actions"][i].cpu()
        if "explanations" in batch:
            row.true_explanations = batch["explanations"][i].cpu()
        rows.append(row)
    return rows
