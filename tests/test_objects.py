"""One type for a batch's objects: BatchObjects, packed in the BackboneOutput."""

from __future__ import annotations

import pytest
import torch

from oia_lightning.models.backbones import BackboneOutput
from oia_lightning.models.objects import BatchObjects

COUNTS = [[5, 0, 3], [0, 0], [7], [2, 9, 1, 4]]


def _batch(counts, channels=6, scene_channels=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    return BackboneOutput(
        torch.randn(len(counts), scene_channels, 7, 7, generator=g),
        [torch.randn(n, channels, 7, 7, generator=g) for n in counts],
        [torch.rand(n, 4, generator=g) * 60 for n in counts],
        [torch.rand(n, generator=g) for n in counts],
        [torch.randint(1, 11, (n,), generator=g) for n in counts],
        torch.tensor([[64, 112]] * len(counts)),
    )


# ---------------------------------------------------------------------------- the ragged type
@pytest.mark.parametrize("counts", COUNTS)
def test_a_packed_output_and_one_of_lists_carry_the_same_objects(counts):
    listed = _batch(counts)
    objects = listed.objects
    assert objects.counts == tuple(counts) and len(objects) == sum(counts)
    packed = BackboneOutput.packed(listed.global_features, objects, listed.image_sizes)
    assert packed.objects is objects and packed.num_objects == listed.num_objects == counts
    for name in ("object_features", "boxes", "scores", "classes"):
        for a, b in zip(getattr(packed, name), getattr(listed, name), strict=True):
            assert torch.equal(a, b)
    moved = packed.to("cpu").objects
    assert moved.counts == objects.counts and torch.equal(moved.boxes, objects.boxes)
    assert torch.equal(objects.image, torch.repeat_interleave(torch.arange(len(counts)), torch.tensor(counts)))


def test_rows_gather_and_pad_whatever_their_trailing_shape():
    objects = BatchObjects.of(boxes=[torch.ones(2, 4), torch.zeros(0, 4), torch.full((1, 4), 3.0)])
    assert objects.features is None and objects.mask.shape == (3, 2)
    assert objects.padded(objects.boxes)[:, :, 0].tolist() == [[1, 1], [0, 0], [3, 0]]
    picked = objects.gather(torch.tensor([[1, -1], [-1, -1], [0, -1]]), objects.boxes)
    assert picked[:, :, 0].tolist() == [[1, 0], [0, 0], [3, 0]]
    with pytest.raises(ValueError, match="boxes has 3 rows, the counts 2"):
        BatchObjects(boxes=torch.zeros(3, 4), counts=(1, 1))
