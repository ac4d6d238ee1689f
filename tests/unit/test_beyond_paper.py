"""The batched selectors against the per-image reference; oracle objects; object geometry, the
scene-layout head and the label-query head."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import torch
from per_image_selection import per_image_select

from oia_lightning.models.backbones import BackboneOutput, FasterRCNNBackbone, backbone_key
from oia_lightning.models.geometry import ObjectGeometry, box_geometry
from oia_lightning.models.global_module import GlobalModule
from oia_lightning.models.heads import LabelQueryHead, LayoutOIAHead, OIAHead
from oia_lightning.models.oia_module import OIAModule
from oia_lightning.models.selectors import AllObjectsSelector, LocalSelector, RandomSelector, TopKSelector

TINY = "fasterrcnn_mobilenet_v3_large_320_fpn"
COUNTS = [[3], [0], [0, 0], [12, 2, 0], [5, 5], [7, 1, 9, 4]]


def _objects(counts, channels=8, seed=0):
    g = torch.Generator().manual_seed(seed)
    return [torch.randn(n, channels, 7, 7, generator=g) for n in counts]


# ------------------------------------------------------------------- batched == per image
@pytest.mark.parametrize("selector_cls", [TopKSelector, LocalSelector])
@pytest.mark.parametrize("hard", [False, True])
@pytest.mark.parametrize("scene", [True, False])
@pytest.mark.parametrize("counts", COUNTS)
def test_batched_selection_equals_the_per_image_path(selector_cls, hard, scene, counts):
    torch.manual_seed(0)
    sel = selector_cls(k=5, hidden=(16, 8), hard=hard)
    sel.build(8, 4 if scene else 0)
    with torch.no_grad():
        sel.score_net[4].bias.fill_(1.0)  # keep the hard selector's final ReLU off zero: no ties
    objects = _objects(counts)
    g = torch.randn(len(counts), 4, 7, 7) if scene else None
    out = sel(objects, g)
    features, mask, indices, scores = per_image_select(sel, objects, g)
    torch.testing.assert_close(out.features, features, rtol=1e-5, atol=1e-6)
    assert torch.equal(out.mask, mask) and torch.equal(out.indices, indices)
    for i in range(len(counts)):
        torch.testing.assert_close(out.image_scores(i), scores[i], rtol=1e-5, atol=1e-6)


def test_soft_selection_weights_by_hand():
    """Two objects kept of three: weights softmax(s) * 2 scale the whole object-scene slot."""
    sel = TopKSelector(k=2, hidden=(4, 2))
    sel.build(1, 1)
    objects = [torch.tensor([1.0, 2.0, 3.0]).view(3, 1, 1, 1).expand(3, 1, 7, 7).clone()]
    scene = torch.full((1, 1, 7, 7), 10.0)
    sel.score = lambda o, g: torch.tensor([[0.0, 2.0, 1.0]])  # fixed scores: keep objects 1 then 2
    out = sel(objects, scene)
    w = torch.softmax(torch.tensor([2.0, 1.0]), 0) * 2
    assert out.indices.tolist() == [[1, 2]]
    torch.testing.assert_close(out.features[0, :, 0, 0, 0], w * torch.tensor([2.0, 3.0]))
    torch.testing.assert_close(out.features[0, :, 1, 0, 0], w * 10.0)


def test_random_and_all_objects_selectors():
    objects = _objects([6, 0, 2])
    random = RandomSelector(k=4)
    random.build(objects[0].shape[1], 0)
    out = random(objects, None)
    assert out.mask.sum(1).tolist() == [4, 0, 2]
    assert len(set(out.indices[0].tolist())) == 4
    # Only the choice differs from the top-k selector: each kept object is gated as TopKSelector
    # gates its own, by the softmax of the kept objects' scores times how many were kept.
    for i, obj in enumerate(objects):
        idx = out.indices[i][out.mask[i]]
        if len(idx):
            w = torch.softmax(out.scores[i, idx], 0) * len(idx)
            for slot, j in enumerate(idx.tolist()):
                torch.testing.assert_close(out.features[i, slot], obj[j] * w[slot])
    # Evaluation draws by the file name: the same objects for a frame every time, others for another.
    random.eval()
    names = ["a.jpg", "b.jpg", "c.jpg"]
    first = random(objects, None, file_names=names).indices
    assert torch.equal(random(objects, None, file_names=names).indices, first)
    assert torch.equal(random([objects[0]], None, file_names=["a.jpg"]).indices, first[:1])  # whatever the batch
    draws = {tuple(random([objects[0]], None, file_names=[f"{i}.jpg"]).indices[0].tolist()) for i in range(8)}
    assert len(draws) > 1
    random.train()
    assert len({tuple(random([objects[0]], None, file_names=names[:1]).indices[0].tolist()) for _ in range(8)}) > 1
    everything = AllObjectsSelector(k=4)(objects, None)
    assert everything.indices.tolist() == [[0, 1, 2, 3], [-1] * 4, [0, 1, -1, -1]]


# ------------------------------------------------------------------------------ geometry
def test_box_geometry_by_hand():
    boxes = torch.tensor([[[10.0, 20.0, 30.0, 60.0]]])
    g = box_geometry(boxes, torch.tensor([[0.5]]), torch.tensor([[100, 200]]))  # height 100, width 200
    torch.testing.assert_close(g[0, 0], torch.tensor([0.05, 0.2, 0.15, 0.6, 0.1, 0.4, 0.1, 0.4, 0.5]))


def _features(counts, boxes=None):
    objects = _objects(counts)
    boxes = boxes or [torch.rand(n, 4) * 50 for n in counts]
    return BackboneOutput(
        torch.randn(len(counts), 4, 7, 7),
        objects,
        boxes,
        [torch.rand(n) for n in counts],
        [torch.randint(1, 11, (n,)) for n in counts],
        torch.tensor([[64, 112]] * len(counts)),
    )


def test_geometry_moves_with_the_box_and_leaves_empty_slots_empty():
    torch.manual_seed(0)
    feats = _features([3, 0])
    sel = AllObjectsSelector(k=4)
    geo = ObjectGeometry(hidden=8)
    geo.build(sel.build(8, 4), 11)
    plain = sel(feats.object_features, feats.global_features)
    with_geo = geo(sel(feats.object_features, feats.global_features), feats)
    added = (with_geo.features - plain.features)[..., 0, 0]  # (B, k, C): the same over 7x7
    assert added[0, :3].abs().sum(-1).min() > 0 and added[0, 3:].abs().sum() == 0 and added[1].abs().sum() == 0
    moved = BackboneOutput(
        **{**feats.__dict__, "boxes": [feats.boxes[0] + torch.tensor([20.0, 0, 20.0, 0]), feats.boxes[1]]}
    )
    shifted = geo(sel(feats.object_features, feats.global_features), moved)
    assert not torch.allclose(shifted.features[0, :3], with_geo.features[0, :3])


# ---------------------------------------------------------------------------------- heads
def test_layout_head_sees_where_the_scene_is_and_the_paper_head_does_not():
    torch.manual_seed(0)
    feats = _features([5, 2])
    sel = TopKSelector(k=3, hidden=(8, 4))
    channels = sel.build(8, 4)
    mirrored = feats.global_features.flip(-1)  # the same scene values, left and right swapped
    paper_head, layout_head = OIAHead(dropout=0.0).eval(), LayoutOIAHead(dropout=0.0).eval()
    paper_head.build(channels, 3, 4, 49)
    layout_head.build(channels, 3, 4, 49)
    sel.score = lambda o, g: torch.arange(len(o.features), dtype=torch.float32)  # scene-blind, one per object row
    a = sel(feats.object_features, feats.global_features)
    b = sel(feats.object_features, mirrored)
    torch.testing.assert_close(paper_head(a)[0], paper_head(b)[0])  # the average forgets left from right
    assert not torch.allclose(layout_head(a)[0], layout_head(b)[0])


def test_the_scene_read_out_adds_a_linear_map_of_the_scene_means_to_every_logit():
    torch.manual_seed(0)
    feats = _features([5, 2])
    sel = TopKSelector(k=3, hidden=(8, 4))
    channels = sel.build(8, 4)
    plain, direct = LayoutOIAHead(dropout=0.0).eval(), LayoutOIAHead(dropout=0.0, scene_logits=True).eval()
    plain.build(channels, 3, 4, 49)
    direct.build(channels, 3, 4, 49)
    direct.load_state_dict(plain.state_dict(), strict=False)  # the same head; only the read-out is new
    assert set(direct.state_dict()) - set(plain.state_dict()) == {"scene_readout.weight", "scene_readout.bias"}
    selection = sel(feats.object_features, feats.global_features)
    added = direct.scene_readout(selection.scene.mean(dim=(2, 3)))  # (B, 25): actions, then explanations
    (a0, e0), (a1, e1) = plain(selection), direct(selection)
    torch.testing.assert_close(a1, a0 + added[:, :4])
    torch.testing.assert_close(e1, e0 + added[:, 4:])
    assert added[:, :4].abs().min() > 0 and added[:, 4:].abs().min() > 0


def test_the_read_out_alone_predicts_a_share_of_the_training_images_and_none_at_evaluation():
    torch.manual_seed(0)
    feats = _features([5, 2, 3, 4, 1, 2, 3, 5, 4, 2, 3, 1])
    sel = TopKSelector(k=3, hidden=(8, 4))
    channels = sel.build(8, 4)
    head = LayoutOIAHead(dropout=0.0, scene_logits=True, scene_logits_only=0.5)
    head.build(channels, 3, 4, 49)
    selection = sel(feats.object_features, feats.global_features)
    full = head.eval()(selection)
    direct = head.scene_readout(selection.scene.mean(dim=(2, 3)))
    alone = (direct[:, :4], direct[:, 4:])
    torch.testing.assert_close(head(selection)[0], full[0])  # evaluation: every image sees the whole head
    trained = head.train()(selection)
    by_image = [[torch.allclose(trained[i][b], ref[i][b]) for i in (0, 1)] for b in range(12) for ref in (full, alone)]
    whole, read_out = by_image[0::2], by_image[1::2]
    assert all(w == [True, True] or r == [True, True] for w, r in zip(whole, read_out, strict=True))
    assert 0 < sum(r == [True, True] for r in read_out) < 12  # some images, not all
    for bad in ({"scene_logits": True, "scene_logits_only": 1.0}, {"scene_logits_only": 0.5}):
        with pytest.raises(ValueError, match="scene_logits_only"):
            LayoutOIAHead(**bad)


def test_a_residual_read_out_learns_only_from_the_images_it_predicts_alone():
    torch.manual_seed(0)
    feats = _features([5, 2, 3, 4, 1, 2, 3, 5, 4, 2, 3, 1])
    sel = TopKSelector(k=3, hidden=(8, 4))
    channels = sel.build(8, 4)
    head = LayoutOIAHead(dropout=0.0, scene_logits=True, scene_logits_only=0.5, scene_logits_residual=True)
    head.build(channels, 3, 4, 49)
    selection = sel(feats.object_features, feats.global_features)
    direct = head.scene_readout(selection.scene.mean(dim=(2, 3))).detach()
    actions, explanations = head.train()(selection)
    alone = torch.tensor([torch.allclose(explanations[b], direct[b, 4:]) for b in range(12)])
    assert 0 < alone.sum() < 12
    for images, learns in ((~alone, False), (alone, True)):
        head.zero_grad()
        (actions[images].sum() + explanations[images].sum()).backward(retain_graph=True)
        assert (head.scene_readout.weight.grad.abs().sum() > 0) == learns
        if not learns:  # the objects and layout still learn there
            assert head.explanation_branch.weight.grad.abs().sum() > 0
    same = LayoutOIAHead(dropout=0.0, scene_logits=True, scene_logits_only=0.5)  # at evaluation: no difference
    same.build(channels, 3, 4, 49)
    same.load_state_dict(head.state_dict())
    torch.testing.assert_close(head.eval()(selection), same.eval()(selection))
    with pytest.raises(ValueError, match="scene_logits_residual"):
        LayoutOIAHead(scene_logits=True, scene_logits_residual=True)


def test_the_read_out_alone_at_evaluation_drops_the_objects_and_layout_of_a_trained_head():
    torch.manual_seed(0)
    feats = _features([5, 2, 3, 4])
    sel = TopKSelector(k=3, hidden=(8, 4))
    channels = sel.build(8, 4)
    head = LayoutOIAHead(dropout=0.0, scene_logits=True)
    head.build(channels, 3, 4, 49)
    selection = sel(feats.object_features, feats.global_features)
    full = head.eval()(selection)
    alone = LayoutOIAHead(dropout=0.0, scene_logits=True, scene_logits_alone=True)
    alone.build(channels, 3, 4, 49)
    alone.load_state_dict(head.state_dict())  # the same weights: a trained checkpoint tested this way
    direct = head.scene_readout(selection.scene.mean(dim=(2, 3)))
    actions, explanations = alone.eval()(selection)
    torch.testing.assert_close(actions, direct[:, :4])
    torch.testing.assert_close(explanations, direct[:, 4:])
    assert not torch.allclose(actions, full[0])  # the objects and layout did add to the logits
    torch.testing.assert_close(alone.train()(selection)[0], head.train()(selection)[0])  # training unchanged
    with pytest.raises(ValueError, match="scene_logits_alone"):
        LayoutOIAHead(scene_logits_alone=True)


def test_label_query_head_ignores_empty_slots_and_handles_no_objects():
    torch.manual_seed(0)
    head = LabelQueryHead(d_model=16, heads=2, feedforward=32, dropout=0.0).eval()
    sel = AllObjectsSelector(k=4)
    head.build(sel.build(8, 4), 4, 4, 49)
    feats = _features([2, 0])
    selection = sel(feats.object_features, feats.global_features)
    actions, explanations = head(selection)
    assert actions.shape == (2, 4) and explanations.shape == (2, 21) and torch.isfinite(actions).all()
    selection.features[0, 2:] += 100.0  # what sits in the empty slots must not matter
    torch.testing.assert_close(head(selection)[0], actions)
    selection.features[0, 0] += 1.0  # a real object does
    assert not torch.allclose(head(selection)[0][0], actions[0])


@pytest.mark.parametrize(
    "head, selector, geometry",
    [(LayoutOIAHead, TopKSelector, True), (LabelQueryHead, AllObjectsSelector, True), (OIAHead, TopKSelector, True)],
)
def test_beyond_paper_models_train_end_to_end(head, selector, geometry):
    # Seeded: about one random state in ten leaves the tiny global module's ReLUs all off, so that it gets
    # no gradient, and the test would depend on what the tests before it drew.
    torch.manual_seed(0)
    bb = FasterRCNNBackbone(TINY, weights=None, min_objects=3, max_objects=6)
    kwargs = {"d_model": 16, "heads": 2, "feedforward": 32} if head is LabelQueryHead else {}
    model = OIAModule(
        bb,
        head(**kwargs),
        GlobalModule(hidden_channels=8, out_channels=4),
        selector(k=4),
        geometry=ObjectGeometry(hidden=8) if geometry else None,
    )
    batch = {
        "image": torch.randint(0, 255, (2, 3, 64, 96), dtype=torch.uint8),
        "file_name": ["a.jpg", "b.jpg"],
        "actions": torch.ones(2, 4),
        "explanations": torch.zeros(2, 21),
    }
    loss = model.losses(model(batch), batch)["loss"]
    loss.backward()
    assert torch.isfinite(loss)
    for part in (model.head, model.geometry, model.selector, model.global_module):
        assert all(
            p.grad is not None and p.grad.abs().sum() > 0
            for name, p in part.named_parameters()
            if not name.endswith("score_net.4.bias")
        )


# ------------------------------------------------------------------------ oracle objects
@pytest.fixture
def labelled_root(tmp_path):
    """Two 64x96 frames, one with two boxes, one with none; a third frame has no label entry."""
    (tmp_path / "data").mkdir()
    for name in ("a.jpg", "b.jpg", "c.jpg"):
        cv2.imwrite(str(tmp_path / "data" / name), np.full((64, 96, 3), 128, np.uint8))
    frames = [
        {
            "name": "a.jpg",
            "labels": [
                {"category": "car", "box2d": {"x1": 10, "y1": 20, "x2": 30, "y2": 40}},
                {"category": "traffic light", "box2d": {"x1": 50, "y1": 0, "x2": 90, "y2": 60}},
                {"category": "lane/single white", "poly2d": []},
            ],
        },
        {"name": "b.jpg", "labels": []},
    ]
    (tmp_path / "labels" / "det_20").mkdir(parents=True)
    (tmp_path / "labels" / "det_20" / "det_train.json").write_text(json.dumps(frames))
    return tmp_path


def test_oracle_objects_are_the_labelled_boxes(labelled_root):
    from oia_lightning.labels import DETECTION_CLASSES

    detected = FasterRCNNBackbone(TINY, weights=None, min_objects=3, max_objects=6)
    oracle = FasterRCNNBackbone(TINY, weights=None, max_objects=6, objects="labels", object_labels=str(labelled_root))
    images = torch.full((3, 3, 64, 96), 128, dtype=torch.uint8)
    out = oracle(images, file_names=["a.jpg", "b.jpg", "c.jpg"])
    assert out.num_objects == [2, 0, 0]
    # largest box first; in input pixels; class from the label; score 1
    torch.testing.assert_close(out.boxes[0], torch.tensor([[50.0, 0, 90, 60], [10, 20, 30, 40]]))
    assert out.classes[0].tolist() == [DETECTION_CLASSES.index("traffic light") + 1, DETECTION_CLASSES.index("car") + 1]
    assert out.scores[0].tolist() == [1.0, 1.0]
    # ROI features pooled at those boxes from the same frozen feature maps as the detector's
    det = detected.detector
    image_list, _ = det.transform([images[0].float() / 255])
    maps = det.backbone(image_list.tensors)
    expected = det.roi_heads.box_roi_pool(maps, [out.boxes[0]], image_list.image_sizes)
    torch.testing.assert_close(out.object_features[0], expected)
    # half-size input: boxes scaled with it
    small = oracle(torch.full((1, 3, 32, 48), 128, dtype=torch.uint8), file_names=["a.jpg"])
    torch.testing.assert_close(small.boxes[0], torch.tensor([[25.0, 0, 45, 30], [5, 10, 15, 20]]))
    # its own cache key: the objects' source and the label files' digest
    assert backbone_key(oracle) != backbone_key(detected)
    assert len(backbone_key(oracle)["object_labels_sha256"]) == 64


def test_oracle_objects_need_labels(tmp_path):
    with pytest.raises(ValueError, match="object_labels"):
        FasterRCNNBackbone(TINY, weights=None, objects="labels")
    from oia_lightning.data.bdd_oia import DatasetError

    with pytest.raises(DatasetError, match="no detection labels"):
        FasterRCNNBackbone(TINY, weights=None, objects="labels", object_labels=str(tmp_path))
