"""What each kept object, and each cell of the scene, does to each explanation: occlusion evidence.

The evidence of a part is the explanation's logit minus its logit with that part removed,
everything else unchanged: positive, the part argues for the explanation. An object's slot is
emptied (zero features, masked, as a slot past the last object is) and only the head runs again,
once per slot; a scene cell is zeroed in every channel and everything after the scene runs again
(the selector too, as it scores the objects with the scene). A head that attends over its objects
(``LabelQueryHead``) also gives each explanation query's attention on each kept object.

``model`` is the :class:`~oia_lightning.models.oia_module.OIAModule` (its ``head``,
``has_object_slots``, ``global_module``, ``scene`` and ``decide``).
"""

from __future__ import annotations

import torch
from torch import Tensor

from oia_lightning.labels import NUM_ACTIONS
from oia_lightning.models.output import OIAOutput


@torch.no_grad()
def object_evidence(model, out: OIAOutput) -> Tensor | None:
    """(B, k, 21): each kept object's occlusion evidence on each explanation logit (module
    docstring); zero in empty slots; ``None`` without object slots (no selector, or one that pools
    the objects)."""
    sel = out.selection
    if sel is None or not model.has_object_slots:
        return None
    base = out.explanation_logits.float()
    deltas = [base - model.head(sel.emptied(j))[1].float() for j in range(sel.mask.shape[1])]
    return torch.stack(deltas, dim=1) * sel.mask[..., None]


@torch.no_grad()
def cell_evidence(model, out: OIAOutput, file_names: list[str] | None = None) -> Tensor | None:
    """(B, h*w, 21): each cell of the scene map's (the global module's 7x7, with the scene
    branch's) occlusion evidence on each explanation logit (module docstring); ``None`` without a
    global module."""
    if model.global_module is None:
        return None
    scene = (
        out.selection.scene
        if out.selection is not None and out.selection.scene is not None
        else model.scene(out.features)
    )
    base = out.explanation_logits.float()
    h, w = scene.shape[-2:]
    deltas = []
    for cell in range(h * w):
        hidden = scene.clone()
        hidden[:, :, cell // w, cell % w] = 0
        deltas.append(base - model.decide(out.features, hidden, file_names).explanation_logits.float())
    return torch.stack(deltas, dim=1)


@torch.no_grad()
def object_attention(model, out: OIAOutput) -> Tensor | None:
    """(B, k, 21): for a head that attends over its objects (its ``attention`` is not None), each
    explanation query's attention on each kept object (zero in empty slots); else ``None``."""
    if out.selection is None or model.head.attention is None or not model.has_object_slots:
        return None
    weights, _ = model.head.attention(out.selection)
    k = out.selection.mask.shape[1]
    return weights[:, NUM_ACTIONS:, :k].transpose(1, 2) * out.selection.mask[..., None]
