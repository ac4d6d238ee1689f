"""A batch's objects, whatever each image's number of them: :class:`BatchObjects`.

Image i of a batch of B has its own number N_i of detected objects (0 included). A BatchObjects
holds the objects of all B images as R = sum N_i rows, image 0's first, then image 1's, ..., one
tensor per per-object field:

* ``features`` (R, C_o, 7, 7): each object's ROI feature;
* ``boxes`` (R, 4): x1, y1, x2, y2 in input-image pixels;
* ``scores`` (R,): the detector's score; ``classes`` (R,): its class index (1 = first class; 0 is
  background);
* ``counts``: N_i of each image, on the host, so that no shape waits for the device.

A field may be ``None`` (a selector given only the features, say). Derived from ``counts``, on the
rows' device: ``starts`` (B,) each image's first row, ``mask`` (B, N_max) bool its real object slots
(N_max = the largest N_i, at least 1, so that an all-empty batch still has a slot to index) and
``image`` (R,) the image of each row.

It is the one type that carries a batch's objects: what a backbone gives
(:attr:`BackboneOutput.objects <oia_lightning.data.outputs.BackboneOutput.objects>`), what the
feature cache serves (one slice of rows per field), what the selectors score and :meth:`gather`
their slots from, what :class:`~oia_lightning.models.geometry.ObjectGeometry` reads the kept boxes
from, and what prediction rows split per image (:meth:`per_image`). Padding to (B, N_max, ...)
happens only where a per-image ranking needs it (:meth:`padded`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from functools import cached_property

import torch
from torch import Tensor

#: The per-object fields, in the order of :class:`BatchObjects`' arguments.
FIELDS = ("features", "boxes", "scores", "classes")


@dataclass(eq=False)
class BatchObjects:
    features: Tensor | None = None
    boxes: Tensor | None = None
    scores: Tensor | None = None
    classes: Tensor | None = None
    counts: tuple[int, ...] = field(default=(), kw_only=True)

    def __post_init__(self) -> None:
        self.counts = tuple(int(n) for n in self.counts)
        rows = sum(self.counts)
        for name, t in self.fields().items():
            if len(t) != rows:
                raise ValueError(f"BatchObjects: {name} has {len(t)} rows, the counts {rows}")

    @classmethod
    def of(
        cls,
        features: Sequence[Tensor] | None = None,
        boxes: Sequence[Tensor] | None = None,
        scores: Sequence[Tensor] | None = None,
        classes: Sequence[Tensor] | None = None,
    ) -> BatchObjects:
        """From per-image lists: B tensors (N_i, ...) per field given (all of the same B)."""
        given = [t for t in (features, boxes, scores, classes) if t is not None]
        if not given:
            raise ValueError("BatchObjects.of needs at least one per-image list")
        counts = tuple(len(t) for t in given[0])
        return cls(*(None if t is None else _concat(t) for t in (features, boxes, scores, classes)), counts=counts)

    # ------------------------------------------------------------------ layout
    def fields(self) -> dict[str, Tensor]:
        """The fields that are set, by name."""
        return {name: getattr(self, name) for name in FIELDS if getattr(self, name) is not None}

    @property
    def num_images(self) -> int:
        return len(self.counts)

    def __len__(self) -> int:
        """R, the number of rows (objects) of the whole batch."""
        return sum(self.counts)

    @property
    def device(self) -> torch.device:
        first = next(iter(self.fields().values()), None)
        return first.device if first is not None else torch.device("cpu")

    @cached_property
    def _counts(self) -> Tensor:
        return torch.tensor(self.counts, dtype=torch.long, device=self.device)

    @cached_property
    def starts(self) -> Tensor:
        """(B,) long: each image's first row."""
        return torch.cumsum(self._counts, 0) - self._counts

    @cached_property
    def mask(self) -> Tensor:
        """(B, N_max) bool: which of an image's N_max slots hold an object."""
        n_max = max(max(self.counts, default=0), 1)  # from the host's counts: no wait for the device
        return torch.arange(n_max, device=self.device)[None, :] < self._counts[:, None]

    @cached_property
    def image(self) -> Tensor:
        """(R,) long: the image of each row."""
        arange = torch.arange(self.num_images, device=self.device)
        return torch.repeat_interleave(arange, self._counts, output_size=len(self))

    # -------------------------------------------------------------- operations
    def gather(self, indices: Tensor, rows: Tensor | None = None, zero_empty: bool = True) -> Tensor:
        """The rows of (B, k) per-image indices (-1 = empty: zeros, or, with ``zero_empty=False``,
        any row, for a caller that zeroes the slot itself) -> (B, k, ...). ``rows`` (R, ...) are
        any per-row values (default: ``features``)."""
        rows = self.features if rows is None else rows
        b, k = indices.shape
        if len(rows) == 0:
            return rows.new_zeros(b, k, *rows.shape[1:])
        # An empty slot reads some real row (the last one at most).
        picked = rows[(self.starts[:, None] + indices.clamp(min=0)).clamp(max=len(rows) - 1)]
        return picked * (indices >= 0).view(b, k, *([1] * (rows.dim() - 1))) if zero_empty else picked

    def padded(self, values: Tensor) -> Tensor:
        """(R, ...) per-row values -> (B, N_max, ...), zero where there is no object."""
        out = values.new_zeros(*self.mask.shape, *values.shape[1:])
        out[self.mask] = values
        return out

    def image_means(self, values: Tensor) -> Tensor:
        """(R, ...) per-row values -> (B, ...): each image's mean over its rows (zero without any)."""
        sums = values.new_zeros(self.num_images, *values.shape[1:]).index_add_(0, self.image, values)
        return sums / self._counts.clamp(min=1).to(sums.dtype).view(-1, *([1] * (values.dim() - 1)))

    def per_image(self, rows: Tensor) -> list[Tensor]:
        """(R, ...) per-row values -> B views (N_i, ...), for code that reads one image at a time."""
        return list(torch.split(rows, list(self.counts)))

    def apply(
        self, fn: Callable[[Tensor], Tensor], features_fn: Callable[[Tensor], Tensor] | None = None
    ) -> BatchObjects:
        """``fn`` applied to every field (``features_fn``, when given, to ``features``), one call per
        field; the derived ``starts``, ``mask`` and ``image`` are made again where they are read."""
        feat = features_fn or fn
        mapped = {name: (feat if name == "features" else fn)(t) for name, t in self.fields().items()}
        return BatchObjects(**mapped, counts=self.counts)


def _concat(tensors: Sequence[Tensor]) -> Tensor:
    return torch.cat(list(tensors)) if len(tensors) != 1 else tensors[0]
