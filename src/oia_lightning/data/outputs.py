"""What a backbone gives the trainable part of the network: :class:`BackboneOutput`.

Every backbone maps a batch of images to a :class:`BackboneOutput`:

* ``global_features`` (B, C_g, h, w): a feature map of the whole scene;
* ``objects``: the batch's N_i detected objects per image as one
  :class:`~oia_lightning.data.objects.BatchObjects` (rows of ROI features (R, C_o, 7, 7), boxes
  (R, 4) as x1, y1, x2, y2 in input-image pixels, scores (R,), classes (R,): detector class indices,
  1 = first of ``classes``, 0 is background), or ``None`` for a backbone without objects; the model
  reads the objects from it only. ``object_features[i]`` (N_i, C_o, 7, 7), ``boxes[i]``,
  ``scores[i]`` and ``classes[i]`` are image ``i``'s views of the same rows;
* ``image_sizes`` (B, 2) long: each input image's (height, width), the frame of the boxes;
* ``global_sizes`` (B, 2) long or ``None``: each image's own (h, w) in ``global_features`` when
  images of different sizes share a batch (the rest of its map is zero padding); ``None`` when
  every map fills the tensor;
* ``scene_image`` (B, 3, h, w) uint8 or ``None``: a reduced copy of each frame, for a trainable
  scene branch (``FasterRCNNBackbone(scene_image=[h, w])``; cached with the rest).

Images come in as the data module serves them: a uint8 (B, 3, H, W) tensor, or a list of
uint8 (3, H_i, W_i) tensors when sizes differ. Floats in [0, 1] are accepted too
(:func:`to_float_images`). Every backbone also takes the images' ``file_names`` (a backbone whose
objects come from box labels needs them). The feature cache stores and serves this same type.

Backbones and the cache make it with :meth:`BackboneOutput.packed` from a BatchObjects. One built
from per-image lists instead (``BackboneOutput(g, object_features, boxes, scores, classes)``, as a
test or a benchmark writes a batch by hand) keeps them, is moved one tensor per image, and gives
``objects`` by concatenating them where it is read.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import Tensor

from oia_lightning.data.objects import FIELDS, BatchObjects

# The per-image views of a BackboneOutput, in the order of BatchObjects' fields.
OBJECT_FIELDS = ("object_features", "boxes", "scores", "classes")


@dataclass
class BackboneOutput:
    global_features: Tensor
    object_features: list[Tensor] = field(default_factory=list)
    boxes: list[Tensor] = field(default_factory=list)
    scores: list[Tensor] = field(default_factory=list)
    classes: list[Tensor] = field(default_factory=list)
    image_sizes: Tensor | None = None
    global_sizes: Tensor | None = None
    scene_image: Tensor | None = None
    # Set by :meth:`packed`: the objects as one BatchObjects, the lists being its per-image views.
    packed_objects: BatchObjects | None = field(default=None, repr=False, compare=False)

    @property
    def objects(self) -> BatchObjects | None:
        """The batch's objects (``None`` for a backbone without objects): as packed, or
        concatenated from the per-image lists (a new BatchObjects at each read)."""
        if self.packed_objects is not None:
            return self.packed_objects
        if not self.boxes:
            return None
        return BatchObjects.of(self.object_features or None, self.boxes, self.scores, self.classes)

    @property
    def num_objects(self) -> list[int]:
        return list(self.packed_objects.counts) if self.packed_objects is not None else [len(b) for b in self.boxes]

    @classmethod
    def packed(
        cls,
        global_features: Tensor,
        objects: BatchObjects | None,
        image_sizes: Tensor | None = None,
        scene_image: Tensor | None = None,
        global_sizes: Tensor | None = None,
    ) -> BackboneOutput:
        """A batch whose objects are ``objects`` (``None``: none), the per-image lists its views.
        It is moved, pinned and cast one tensor per field rather than one per image."""
        if objects is None:
            return cls(global_features, image_sizes=image_sizes, global_sizes=global_sizes, scene_image=scene_image)
        rows = [(view, getattr(objects, name)) for view, name in zip(OBJECT_FIELDS, FIELDS)]
        lists = {view: objects.per_image(t) for view, t in rows if t is not None}
        return cls(
            global_features,
            **lists,
            image_sizes=image_sizes,
            global_sizes=global_sizes,
            scene_image=scene_image,
            packed_objects=objects,
        )

    def apply(self, fn, features_fn=None) -> BackboneOutput:
        """``fn`` applied to every tensor (``features_fn``, when given, to the two feature fields
        instead): one call per field when packed, else one per image."""
        feat = features_fn or fn
        sizes = None if self.image_sizes is None else fn(self.image_sizes)
        extents = None if self.global_sizes is None else fn(self.global_sizes)
        scene_image = None if self.scene_image is None else fn(self.scene_image)  # uint8: never cast by features_fn
        if self.packed_objects is not None:
            objects = self.packed_objects.apply(fn, feat)
            return BackboneOutput.packed(feat(self.global_features), objects, sizes, scene_image, extents)
        lists = {k: [(feat if k == "object_features" else fn)(t) for t in getattr(self, k)] for k in OBJECT_FIELDS}
        return BackboneOutput(
            feat(self.global_features), **lists, image_sizes=sizes, global_sizes=extents, scene_image=scene_image
        )

    def to(self, device: torch.device | str, non_blocking: bool | None = None) -> BackboneOutput:
        """On ``device``; copies from pinned memory do not block (Lightning moves a batch with this)."""
        if non_blocking is None:
            non_blocking = self.global_features.is_pinned()
        return self.apply(lambda t: t.to(device, non_blocking=non_blocking))

    def pin_memory(self) -> BackboneOutput:
        """In page-locked memory (the DataLoader's ``pin_memory`` calls this in its pinning thread)."""
        return self.apply(lambda t: t.pin_memory())


def to_float_images(images: Tensor | list[Tensor]) -> list[Tensor]:
    """uint8 or float images, batched or listed -> a list of float (3, H, W) tensors in [0, 1]."""
    out = []
    for img in images:
        out.append(img.float().div_(255) if img.dtype == torch.uint8 else img.float())
    return out
