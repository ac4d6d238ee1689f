"""What a backbone gives the trainable part of the network: :class:`BackboneOutput`.

Every backbone maps a batch of images to a :class:`BackboneOutput`:

* ``global_features`` (B, C_g, h, w): a feature map of the whole scene;
* per image ``i``, the N_i detected objects: ``object_features[i]`` (N_i, C_o, 7, 7),
  ``boxes[i]`` (N_i, 4) as x1, y1, x2, y2 in input-image pixels, ``scores[i]`` (N_i,),
  ``classes[i]`` (N_i,) detector class indices (1 = first of ``classes``; 0 is background);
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
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import torch
from torch import Tensor

# The per-object fields of a BackboneOutput: one list of per-image tensors each.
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
    # Set by :meth:`packed`: each object field as one tensor, the lists being views of it.
    flat: dict[str, Tensor] | None = field(default=None, repr=False, compare=False)

    @property
    def num_objects(self) -> list[int]:
        return [len(b) for b in self.boxes]

    @classmethod
    def packed(
        cls,
        global_features: Tensor,
        flat: dict[str, Tensor],
        counts: Sequence[int],
        image_sizes: Tensor | None = None,
        scene_image: Tensor | None = None,
    ) -> BackboneOutput:
        """A batch whose per-image lists are views of one tensor per field (``flat[name]``: the
        objects of image 0, then of image 1, ...; ``counts`` per image). It is moved, pinned and
        cast one tensor per field rather than one per image."""
        counts = list(counts)
        lists = {name: list(torch.split(t, counts)) for name, t in flat.items()}
        return cls(global_features, **lists, image_sizes=image_sizes, scene_image=scene_image, flat=flat)

    def apply(self, fn, features_fn=None) -> BackboneOutput:
        """``fn`` applied to every tensor (``features_fn``, when given, to the two feature fields
        instead): one call per field when packed, else one per image."""
        feat = features_fn or fn
        sizes = None if self.image_sizes is None else fn(self.image_sizes)
        extents = None if self.global_sizes is None else fn(self.global_sizes)
        scene_image = None if self.scene_image is None else fn(self.scene_image)  # uint8: never cast by features_fn
        if self.flat is not None:
            flat = {k: (feat if k == "object_features" else fn)(v) for k, v in self.flat.items()}
            out = BackboneOutput.packed(feat(self.global_features), flat, self.num_objects, sizes, scene_image)
            out.global_sizes = extents
            return out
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
