"""One type for a batch's objects (BatchObjects, packed in the BackboneOutput), and the unweighted
selectors' slots pooled before gathering: equal to the slot maps averaged, never building them."""

from __future__ import annotations

import pytest
import torch
from torch.overrides import TorchFunctionMode

from oia_lightning.data.objects import BatchObjects
from oia_lightning.models.backbones import BackboneOutput
from oia_lightning.models.geometry import ObjectGeometry
from oia_lightning.models.heads import LabelQueryHead, OIAHead
from oia_lightning.models.selectors import AllObjectsPooled, AllObjectsSelector, Selection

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


# -------------------------------------------------------------------- pooled before gathering
def _maps_as_before(objects: list[torch.Tensor], scene, indices, pooled: bool) -> torch.Tensor:
    """The (B, k, C, 7, 7) slots as the unweighted selectors built them before: each kept object's
    map (or, ``pooled``, the mean of the image's maps) beside the scene's, zero in empty slots
    (the scene's part too)."""
    slots = []
    for i, objs in enumerate(objects):
        row = []
        for j in indices[i].tolist():
            obj = (objs.mean(0) if pooled else objs[j]) if j >= 0 else torch.zeros(objs.shape[1:])
            row.append((torch.cat([obj, scene[i]]) if scene is not None else obj) * (j >= 0))
        slots.append(torch.stack(row))
    return torch.stack(slots)


class _SlotMaps(TorchFunctionMode):
    """The shapes of the (B, k, C, 7, 7) tensors any torch function returns inside the block."""

    def __init__(self) -> None:
        super().__init__()
        self.shapes = []

    def __torch_function__(self, func, types, args=(), kwargs=None):
        out = func(*args, **(kwargs or {}))
        for t in out if isinstance(out, tuple) else (out,):
            if isinstance(t, torch.Tensor) and t.dim() == 5 and t.shape[-2:] == (7, 7):
                self.shapes.append(tuple(t.shape))
        return out


@pytest.mark.parametrize("counts", COUNTS)
@pytest.mark.parametrize("selector_cls", [AllObjectsSelector, AllObjectsPooled])
@pytest.mark.parametrize("with_scene", [True, False])
def test_pooled_slots_equal_the_slot_maps_averaged_and_are_never_built(counts, selector_cls, with_scene):
    torch.manual_seed(0)
    feats = _batch(counts)
    scene = feats.global_features if with_scene else None
    sel = AllObjectsPooled() if selector_cls is AllObjectsPooled else AllObjectsSelector(k=8)
    channels = sel.build(6, 3 if with_scene else 0)
    geometry = ObjectGeometry(hidden=8)
    geometry.build(channels, 11)
    oia = OIAHead(dropout=0.0).eval()
    oia.build(channels, sel.k)
    query = LabelQueryHead(d_model=16, heads=2, feedforward=32, dropout=0.0).eval()
    query.build(channels, sel.k, 3, 49)

    with _SlotMaps() as seen:
        plain = sel(feats.objects, scene)
        with_geometry = geometry(sel(feats.objects, scene), feats)
        outputs = [oia(plain), oia(with_geometry)] + ([query(with_geometry)] if with_scene else [])
    assert seen.shapes == [] and not plain.has_maps and not with_geometry.has_maps

    before = _maps_as_before(feats.object_features, scene, plain.indices, selector_cls is AllObjectsPooled)
    geo_before = before + geometry.embed(plain, feats)[..., None, None]
    torch.testing.assert_close(plain.pooled(), before.mean(dim=(-2, -1)), rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(with_geometry.pooled(), geo_before.mean(dim=(-2, -1)), rtol=1e-6, atol=1e-6)
    want = [oia(Selection(before, plain.mask, plain.indices)), oia(Selection(geo_before, plain.mask, plain.indices))]
    if with_scene:
        want.append(query(Selection(geo_before, plain.mask, plain.indices, scene=scene)))
    for got, expected in zip(outputs, want, strict=True):
        for a, b in zip(got, expected, strict=True):
            torch.testing.assert_close(a, b, rtol=1e-6, atol=1e-6)
    # The maps, when something reads them, are made (seen made) as before; then the slots pool them.
    with _SlotMaps() as made:
        maps = with_geometry.features
    assert (len(counts), sel.k, channels, 7, 7) in made.shapes and with_geometry.has_maps
    torch.testing.assert_close(maps, geo_before, rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(with_geometry.pooled(), maps.mean(dim=(-2, -1)), rtol=0, atol=0)
    emptied = with_geometry.emptied(0)
    assert not emptied.mask[:, 0].any() and (emptied.features[:, 0] == 0).all()
    _keeps_all_but_the_slot(emptied, with_geometry, 0)


def _keeps_all_but_the_slot(emptied: Selection, selection: Selection, slot: int) -> None:
    """``emptied`` is ``selection`` but for ``slot``: the same indices, scores, objects and scene,
    the other slots' mask, and the original left as it was."""
    for name in ("indices", "scores", "object_mask", "scene"):
        a, b = getattr(emptied, name), getattr(selection, name)
        assert (a is None) == (b is None) and (a is None or torch.equal(a, b)), name
    others = [j for j in range(selection.mask.shape[1]) if j != slot]
    assert torch.equal(emptied.mask[:, others], selection.mask[:, others])
    assert not emptied.mask[:, slot].any()


def test_an_emptied_slot_of_a_pooled_selection_is_zero_before_its_maps_are_built():
    feats = _batch([3, 1])
    selection = AllObjectsSelector(k=4)(feats.objects, feats.global_features)
    emptied = selection.emptied(1)
    assert (emptied.pooled()[:, 1] == 0).all() and not emptied.has_maps
    torch.testing.assert_close(emptied.pooled()[:, 0], selection.pooled()[:, 0])
    assert (emptied.features[:, 1] == 0).all() and torch.equal(emptied.features[:, 0], selection.features[:, 0])
    _keeps_all_but_the_slot(emptied, selection, 1)
    assert selection.mask[:, 1].any() and (selection.pooled()[:, 1] != 0).any()  # the original keeps its slot
