"""Object geometry: where each kept object is, what it is and how sure the detector was.

The paper's ROI features are position-free: a car's 7x7 feature looks the same in the ego lane
and in the next one, near or far. :class:`ObjectGeometry` gives every kept slot its box, class and
score, embedded to the slot's width and added to its features, so a head can tell "a close car
ahead" from "a car far away on the left".
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from oia_lightning.data.outputs import BackboneOutput
from oia_lightning.models.lazy import build_once
from oia_lightning.models.selectors import Selection

#: Per-box inputs: x1, y1, x2, y2, centre x, centre y, width, height (each over the image's
#: width or height, so in [0, 1]) and the detector's score.
GEOMETRY_FEATURES = 9


def box_geometry(boxes: Tensor, scores: Tensor, image_sizes: Tensor) -> Tensor:
    """(B, k, 4) x1, y1, x2, y2 pixel boxes, (B, k) scores, (B, 2) (height, width) ->
    (B, k, ``GEOMETRY_FEATURES``)."""
    h = image_sizes[:, 0].to(boxes.dtype)[:, None]
    w = image_sizes[:, 1].to(boxes.dtype)[:, None]
    x1, y1, x2, y2 = boxes.unbind(-1)
    x1, x2, y1, y2 = x1 / w, x2 / w, y1 / h, y2 / h
    return torch.stack([x1, y1, x2, y2, (x1 + x2) / 2, (y1 + y2) / 2, x2 - x1, y2 - y1, scores.to(boxes.dtype)], dim=-1)


class ObjectGeometry(nn.Module):
    """Embeds each kept object's box, score (an MLP) and class (a lookup) and adds them to its slot.

    ``forward(selection, features)``: the selector's :class:`Selection` and the backbone's
    :class:`BackboneOutput` (its ``objects``' boxes, scores and classes, and ``image_sizes``) ->
    the selection with the (B, k, C) embedding added to every slot, over its whole 7x7 map (zero in
    empty slots; :meth:`Selection.add`). C, and the number of classes, follow the inputs (``build``).
    """

    def __init__(self, hidden: int = 64, channels: int | None = None, num_classes: int | None = None) -> None:
        super().__init__()
        self.hidden = hidden
        self.channels = channels
        self.num_classes = num_classes
        self.box_mlp: nn.Module | None = None
        if channels is not None and num_classes is not None:
            self.build(channels, num_classes)

    def build(self, channels: int, num_classes: int) -> None:
        sizes = {"channels": channels, "classes": num_classes}
        build_once(self, "object geometry", sizes, lambda: self._build(channels, num_classes))

    def _build(self, channels: int, num_classes: int) -> None:
        self.channels, self.num_classes = channels, num_classes
        self.box_mlp = nn.Sequential(
            nn.Linear(GEOMETRY_FEATURES, self.hidden), nn.ReLU(inplace=True), nn.Linear(self.hidden, channels)
        )
        self.class_embedding = nn.Embedding(num_classes, channels)
        nn.init.normal_(self.class_embedding.weight, std=0.02)

    def embed(self, selection: Selection, features: BackboneOutput) -> Tensor:
        """(B, k, C): the kept objects' geometry embeddings (zero in empty slots)."""
        if features.image_sizes is None:
            raise ValueError("ObjectGeometry needs the input image sizes (BackboneOutput.image_sizes)")
        objects, idx = features.objects, selection.indices
        geometry = box_geometry(
            objects.gather(idx, objects.boxes.float()),
            objects.gather(idx, objects.scores.float()),
            features.image_sizes.to(idx.device),
        )
        cls = objects.gather(idx, objects.classes.long()).clamp(0, self.num_classes - 1)
        out = self.box_mlp(geometry.to(selection.dtype)) + self.class_embedding(cls)
        return out * selection.mask.unsqueeze(-1)

    def forward(self, selection: Selection, features: BackboneOutput) -> Selection:
        selection.add(self.embed(selection, features))
        return selection
