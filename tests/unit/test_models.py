"""Component contracts: shapes for N < k, N = 0, batch of 1 and of several; frozen detector; the
evaluation loss of a split whatever its batches and DDP shares."""

import math
from types import SimpleNamespace

import pytest
import torch
from torch.nn import functional as F

from oia_lightning.data.datasets import EvalShardSampler
from oia_lightning.data.objects import BatchObjects
from oia_lightning.metrics import MultilabelF1Scores
from oia_lightning.models.backbones import FasterRCNNBackbone, ResNetBackbone, WeightsError
from oia_lightning.models.explanation_prior import ExplanationPrior
from oia_lightning.models.global_module import GlobalModule
from oia_lightning.models.heads import GlobalHead, OIAHead
from oia_lightning.models.oia_module import OIAModule, explanation_pos_weight
from oia_lightning.models.selectors import (
    AllObjectsPooled,
    AllObjectsSelector,
    LocalSelector,
    RandomSelector,
    TopKSelector,
)

TINY = "fasterrcnn_mobilenet_v3_large_320_fpn"


def _objects(counts, channels=8):
    return [torch.randn(n, channels, 7, 7) for n in counts]


@pytest.mark.parametrize("selector_cls", [TopKSelector, LocalSelector, RandomSelector])
@pytest.mark.parametrize("counts", [[3], [0], [12, 2, 0], [5, 5]])
def test_selector_shapes_with_few_or_no_objects(selector_cls, counts):
    sel = selector_cls(k=5)
    channels = sel.build(8, 4)
    assert channels == 12
    scene = torch.randn(len(counts), 4, 7, 7)
    out = sel(_objects(counts), scene)
    assert out.features.shape == (len(counts), 5, 12, 7, 7)
    assert out.mask.sum(1).tolist() == [min(n, 5) for n in counts]
    assert out.indices.shape == (len(counts), 5)
    for i, n in enumerate(counts):
        kept = out.indices[i][out.mask[i]]
        assert ((kept >= 0) & (kept < max(n, 1))).all()
        assert (out.indices[i][~out.mask[i]] == -1).all()
        assert out.features[i][~out.mask[i]].abs().sum() == 0


class FixedScores(torch.nn.Module):
    """A stand-in for a selector's ``score``: returns ``scores`` (one per object row) whatever it is given."""

    def __init__(self, scores):
        super().__init__()
        self.scores = torch.nn.Parameter(torch.tensor(scores))

    def forward(self, objects, scene):
        return self.scores * 1.0


def _fix_scores(sel, scores) -> FixedScores:
    """Make ``sel`` score its objects ``scores`` (set on the instance: it shadows the method)."""
    fixed = FixedScores(scores)
    sel.__dict__["score"] = fixed
    return fixed


def _constant_objects():
    """4 objects of 2 channels, object j filled with j + 1; a scene of 1 channel filled with 10."""
    objects = torch.stack([torch.full((2, 7, 7), j + 1.0) for j in range(4)])
    return [objects], torch.full((1, 1, 7, 7), 10.0)


def test_topk_gathers_the_best_and_weights_them_by_softmax():
    sel = TopKSelector(k=2)
    sel.build(2, 1)
    objects, scene = _constant_objects()
    # The score network sees each object beside the scene, divided by sqrt(C) = sqrt(3).
    by_hand = torch.cat([objects[0], scene.expand(4, -1, -1, -1)], dim=1) / math.sqrt(3)
    torch.testing.assert_close(sel.score(BatchObjects.of(objects), scene), sel.score_net(by_hand).flatten())
    fixed = _fix_scores(sel, [0.1, 2.0, -1.0, 1.0])
    out = sel(objects, scene)
    assert out.indices.tolist() == [[1, 3]]  # the two best, best first
    # softmax over the kept scores (2, 1), times the number kept: 2 e^2 / (e^2 + e) and 2 e / (e^2 + e)
    e = math.e
    w = [2 * e**2 / (e**2 + e), 2 * e / (e**2 + e)]
    for slot, (obj, weight) in enumerate(zip([2.0, 4.0], w)):
        torch.testing.assert_close(out.features[0, slot, :2], torch.full((2, 7, 7), obj * weight))
        torch.testing.assert_close(out.features[0, slot, 2], torch.full((7, 7), 10.0 * weight))
    out.features.sum().backward()
    assert fixed.scores.grad.abs().sum() > 0  # the selector learns from the loss


def test_local_selector_scores_the_objects_alone():
    sel = LocalSelector(k=3)
    assert sel.build(2, 1) == 3
    objects, scene = _constant_objects()
    by_hand = objects[0] / math.sqrt(2)  # no scene channel
    torch.testing.assert_close(sel.score(BatchObjects.of(objects), scene), sel.score_net(by_hand).flatten())
    _fix_scores(sel, [0.0, 0.0, 5.0, 1.0])
    out = sel(objects, scene)
    assert out.indices[0, :2].tolist() == [2, 3] and out.features.shape == (1, 3, 3, 7, 7)


def test_topk_keeps_highest_scores_and_learns():
    torch.manual_seed(0)
    sel = TopKSelector(k=2)
    sel.build(8, 0)
    objs = _objects([6])
    out = sel(objs, None)
    scores = out.image_scores(0)
    assert out.indices[0].tolist() == scores.topk(2).indices.tolist()
    out.features.sum().backward()
    # Every weight learns; the last bias cannot: the softmax weighting is shift-invariant.
    last_bias = sel.score_net[4].bias
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in sel.parameters() if p is not last_bias)


def test_hard_topk_gives_the_score_net_no_gradient():
    sel = TopKSelector(k=2, hard=True)
    sel.build(2, 1)
    # The authors' release: no weighting, so the features are the chosen objects as they are.
    assert not any(p.requires_grad for p in sel.parameters())  # frozen: DDP trains without it
    _fix_scores(sel, [0.1, 2.0, -1.0, 1.0]).requires_grad_(False)
    objects, scene = _constant_objects()
    out = sel(objects, scene)
    assert out.indices.tolist() == [[1, 3]]
    torch.testing.assert_close(out.features[0, 0, :2], torch.full((2, 7, 7), 2.0))
    torch.testing.assert_close(out.features[0, 1, 2], torch.full((7, 7), 10.0))
    assert not out.features.requires_grad


def test_all_objects_pooled_is_one_mean_slot():
    sel = AllObjectsPooled()
    sel.build(8, 4)
    objs = _objects([4, 0])
    out = sel(objs, torch.zeros(2, 4, 7, 7))
    assert out.features.shape == (2, 1, 12, 7, 7)
    torch.testing.assert_close(out.features[0, 0, :8], objs[0].mean(0))
    assert out.mask.tolist() == [[True], [False]]


def test_scores_are_padded_to_the_largest_object_count_only():
    # scores (B, N_max), N_max the batch's largest N_i: here 1 (the image without objects adds no slot).
    sel = TopKSelector(k=3)
    sel.build(8, 0)
    out = sel(_objects([1, 0]), None)
    assert out.scores.shape == (2, 1) and out.object_mask.tolist() == [[True], [False]]
    assert out.indices.tolist() == [[0, -1, -1], [-1, -1, -1]]


def test_all_objects_pooled_of_one_object_is_that_object():
    sel = AllObjectsPooled()
    objs = _objects([1, 0, 3])
    out = sel(objs, None)
    torch.testing.assert_close(out.features[0, 0], objs[0][0])
    torch.testing.assert_close(out.features[2, 0], objs[2].mean(0))
    assert out.indices.tolist() == [[0], [-1], [0]]  # -1: the empty slot of the image without objects
    assert out.mask.tolist() == [[True], [False], [True]]


@pytest.mark.parametrize(
    "selector_cls", [TopKSelector, LocalSelector, RandomSelector, AllObjectsSelector, AllObjectsPooled]
)
def test_every_selector_returns_the_channels_it_builds_and_the_scene(selector_cls):
    sel = selector_cls() if selector_cls is AllObjectsPooled else selector_cls(k=3)
    channels = sel.build(8, 4)
    scene = torch.randn(2, 4, 7, 7)
    out = sel(_objects([5, 2]), scene)
    assert channels == 12 and out.features.shape[2] == 12
    assert out.scene is scene  # what heads that look at the scene layout read


@pytest.mark.parametrize("selector_cls", [TopKSelector, LocalSelector, AllObjectsSelector])
def test_k_of_one_keeps_one_object_and_zero_is_refused(selector_cls):
    sel = selector_cls(k=1)
    sel.build(2, 1)
    if selector_cls is not AllObjectsSelector:
        _fix_scores(sel, [0.1, 2.0, -1.0, 1.0])
    objects, scene = _constant_objects()
    out = sel(objects, scene)
    assert out.indices.tolist() == [[0 if selector_cls is AllObjectsSelector else 1]]
    with pytest.raises(ValueError, match="k must be at least 1, got 0"):
        selector_cls(k=0)


def test_score_network_given_its_channels_up_front():
    sel = TopKSelector(k=2, in_channels=3)  # built at construction (a checkpoint's hyper-parameters)
    assert sel.score_net is not None
    assert sel.build(2, 1) == 3
    with pytest.raises(ValueError, match="selector built for 3 channels, inputs give 4"):
        sel.build(2, 2)
    assert LocalSelector(k=2, in_channels=2).build(2, 5) == 7  # the local score ignores the scene


@pytest.mark.parametrize("hard", [False, True])
def test_score_network_by_hand(hard):
    """The paper's score network, every weight 1 and bias 0, on an object of 4 channels each 1 at the centre.

    Input / sqrt(4): conv1 sums 4 x 0.5 over the centre's 3x3 block: 2 there, 0 elsewhere. conv2: each cell
    sums its 3x3 neighbours, 2 a(r) a(c) with a = (0, 1, 2, 3, 2, 1, 0); total 2 x 9 x 9 = 162. conv3: every
    non-zero cell lies at least one cell inside the 7x7 map, so it reaches 9 outputs: total 1458. The
    average pool over 49 cells: 1458 / 49. (The final ReLU of ``hard`` leaves it, being positive.)
    """
    sel = TopKSelector(k=1, hidden=(1, 1), hard=hard)
    sel.build(4, 0)
    with torch.no_grad():
        for layer in sel.score_net:
            if isinstance(layer, torch.nn.Conv2d):
                layer.weight.fill_(1.0)
                layer.bias.zero_()
    obj = torch.zeros(1, 4, 7, 7)
    obj[..., 3, 3] = 1.0
    torch.testing.assert_close(sel.score(BatchObjects.of([obj]), None), torch.tensor([1458 / 49]))


@pytest.mark.parametrize("batch", [1, 3])
def test_head_shapes(batch):
    head = OIAHead(dropout=0.0)
    head.build(12, 5)
    sel = TopKSelector(k=5)
    sel.build(8, 4)
    a, e = head(sel(_objects([7] * batch), torch.randn(batch, 4, 7, 7)))
    assert a.shape == (batch, 4) and e.shape == (batch, 21)


@pytest.mark.parametrize("pool", ["avg", "flatten"])
def test_global_head(pool):
    head = GlobalHead(pool=pool)
    head.build(16, 49)
    a, e = head(torch.randn(2, 16, 7, 7))
    assert a.shape == (2, 4) and e.shape == (2, 21)


def test_global_module_pools_to_7x7():
    gm = GlobalModule(in_channels=16, hidden_channels=8, out_channels=4)
    assert gm(torch.randn(2, 16, 23, 40)).shape == (2, 4, 7, 7)


@pytest.fixture(scope="module")
def detector():
    return FasterRCNNBackbone(TINY, weights=None, min_objects=3, max_objects=6)


@pytest.mark.parametrize("batch", [1, 2])
def test_detector_contract(detector, batch):
    images = torch.randint(0, 255, (batch, 3, 64, 96), dtype=torch.uint8)
    out = detector(images)
    assert out.global_features.shape[:2] == (batch, detector.global_channels)
    assert len(out.boxes) == batch
    for feats, boxes, scores, classes in zip(out.object_features, out.boxes, out.scores, out.classes):
        n = len(boxes)
        assert 3 <= n <= 6
        assert feats.shape == (n, detector.object_channels, 7, 7)
        assert scores.shape == (n,) and classes.shape == (n,)
        assert (boxes[:, 2] <= 96).all() and (boxes[:, 3] <= 64).all()


def test_detector_accepts_mixed_sizes(detector):
    out = detector([torch.randint(0, 255, (3, 64, 96), dtype=torch.uint8), torch.rand(3, 48, 80)])
    assert len(out.boxes) == 2


def test_detector_with_no_detections():
    bb = FasterRCNNBackbone(TINY, weights=None, score_threshold=0.9, min_score=0.9)
    model = OIAModule(bb, OIAHead(), GlobalModule(), TopKSelector(k=4))
    out = model({"image": torch.randint(0, 255, (2, 3, 64, 96), dtype=torch.uint8)})
    assert out.features.num_objects == [0, 0]
    assert out.action_logits.shape == (2, 4) and torch.isfinite(out.action_logits).all()


def test_detector_stays_frozen_and_in_eval(detector):
    model = OIAModule(detector, OIAHead(), GlobalModule(), TopKSelector(k=3))
    model.train()
    assert not model.backbone.training
    assert not any(p.requires_grad for p in model.backbone.parameters())
    opt = model.configure_optimizers()["optimizer"]
    n_opt = sum(p.numel() for g in opt.param_groups for p in g["params"])
    assert n_opt == sum(p.numel() for p in model.parameters() if p.requires_grad) > 0


def test_random_detector_is_seeded():
    a = FasterRCNNBackbone(TINY, weights=None, seed=1).state_dict()
    b = FasterRCNNBackbone(TINY, weights=None, seed=1).state_dict()
    c = FasterRCNNBackbone(TINY, weights=None, seed=2).state_dict()
    key = "detector.roi_heads.box_predictor.cls_score.weight"
    assert torch.equal(a[key], b[key]) and not torch.equal(a[key], c[key])


def test_missing_weights_say_what_to_do(monkeypatch, tmp_path):
    monkeypatch.setenv("TORCH_HOME", str(tmp_path))  # empty cache: named weights need a download

    def no_network(*args, **kwargs):
        raise OSError("network unreachable")

    import torchvision.models._api

    monkeypatch.setattr(torchvision.models._api, "load_state_dict_from_url", no_network)
    with pytest.raises(WeightsError, match="weights null|`null`"):
        FasterRCNNBackbone(TINY, weights="DEFAULT")
    with pytest.raises(WeightsError, match="does not exist"):
        FasterRCNNBackbone(TINY, weights=str(tmp_path / "nope.pt"))


def test_resnet_baseline_shapes():
    bb = ResNetBackbone("resnet18", weights=None, input_size=(64, 64))
    model = OIAModule(bb, GlobalHead(hidden=None))
    out = model({"image": torch.randint(0, 255, (2, 3, 72, 128), dtype=torch.uint8)})
    assert out.action_logits.shape == (2, 4) and out.explanation_logits.shape == (2, 21)


def _eval_batches(split: dict, world: int, batch_size: int) -> list[dict]:
    """``split``'s evaluation batches on every rank (in turn), dealt and padded as under DDP."""
    n = len(split["file_name"])
    shares = (
        [list(range(n))] if world == 1 else [list(EvalShardSampler(range(n), world, rank)) for rank in range(world)]
    )
    batches = []
    for positions in shares:
        for start in range(0, len(positions), batch_size):
            chunk = positions[start : start + batch_size]
            index = torch.tensor([p % n for p in chunk])
            batch = {k: v[index] if torch.is_tensor(v) else [v[i] for i in index] for k, v in split.items()}
            if world > 1:
                batch["padding"] = torch.tensor([p >= n for p in chunk])
            batches.append(batch)
    return batches


@pytest.mark.parametrize("action_loss", ["bce", "softmax"])
@pytest.mark.parametrize("world, batch_size", [(1, 2), (1, 3), (2, 2), (2, 3), (4, 1)])
def test_evaluation_loss_is_the_split_objective_whatever_the_batches(action_loss, world, batch_size):
    # 7 images: short last batches, a padded batch and (4 ranks of batch 1) batches of padding alone.
    torch.manual_seed(0)
    model = OIAModule(
        ResNetBackbone("resnet18", weights=None, input_size=(32, 32)), GlobalHead(hidden=None), action_loss=action_loss
    ).eval()
    split = {
        "image": torch.randint(0, 255, (7, 3, 32, 32), dtype=torch.uint8),
        "file_name": [f"{i}.jpg" for i in range(7)],
        "actions": (torch.rand(7, 4) > 0.5).float(),
        "explanations": (torch.rand(7, 21) > 0.7).float(),
        "single_action": torch.tensor([0, 1, -1, 2, 3, -1, 1]),
    }
    with torch.no_grad():
        whole = model.losses(model(split), split)["loss"]
        for i, batch in enumerate(_eval_batches(split, world, batch_size)):
            model.validation_step(batch, i)
        # The ranks' states are summed by the sync: one module fed every rank's batches holds the same.
        logged = {}
        model.log = lambda name, value, **kwargs: logged.setdefault(name, float(value))
        model.on_validation_epoch_end()
        if action_loss == "bce":  # every image has all its labels: the mean of the images' own losses
            per_image = [model.losses(model(b), b)["loss"] for b in _eval_batches(split, 1, 1)]
            assert whole.item() == pytest.approx(torch.stack(per_image).mean().item(), rel=1e-6)
    assert logged["val/loss"] == pytest.approx(whole.item(), rel=1e-6)


def test_frozen_backbone_left_out_of_checkpoint():
    model = OIAModule(FasterRCNNBackbone(TINY, weights=None), OIAHead(), GlobalModule(), TopKSelector(k=3))
    ckpt = {"state_dict": model.state_dict()}
    model.on_save_checkpoint(ckpt)
    # A random detector cannot be rebuilt from a file, so it is kept.
    assert any(k.startswith("backbone.") for k in ckpt["state_dict"])


def test_batch_objects_are_rows_image_after_image():
    objects = [torch.full((2, 1), 1.0), torch.zeros(0, 1), torch.tensor([[3.0], [4.0], [5.0]]), torch.zeros(0, 1)]
    rows = BatchObjects.of(objects)
    assert rows.features.flatten().tolist() == [1.0, 1.0, 3.0, 4.0, 5.0]
    assert rows.starts.tolist() == [0, 2, 2, 5] and rows.image.tolist() == [0, 0, 2, 2, 2]
    assert rows.mask.tolist() == [[True, True, False], [False] * 3, [True] * 3, [False] * 3]
    picked = rows.gather(torch.tensor([[1, -1], [-1, -1], [2, 0], [-1, -1]]))
    assert picked.squeeze(-1).tolist() == [[1.0, 0.0], [0.0, 0.0], [5.0, 3.0], [0.0, 0.0]]
    assert rows.padded(torch.tensor([1.0, 2.0, 3.0, 4.0, 5.0])).tolist() == [[1, 2, 0], [0, 0, 0], [3, 4, 5], [0, 0, 0]]
    assert BatchObjects.of([torch.zeros(0, 1)] * 2).gather(torch.tensor([[-1], [-1]])).shape == (2, 1, 1)


def test_batch_objects_pad_to_the_largest_count_and_take_one_image():
    rows = BatchObjects.of([torch.ones(1, 2), torch.zeros(0, 2)])
    padded, mask = rows.padded(rows.features), rows.mask
    assert padded.shape == (2, 1, 2) and mask.tolist() == [[True], [False]]
    rows = BatchObjects.of([torch.arange(6.0).view(3, 2)])  # a batch of one image
    padded, mask = rows.padded(rows.features), rows.mask
    assert padded.tolist() == [[[0, 1], [2, 3], [4, 5]]] and mask.tolist() == [[True] * 3]


def test_proposals_bound_what_the_box_head_scores():
    scored = []
    det = FasterRCNNBackbone(TINY, weights=None, max_objects=100, min_objects=1, proposals=7)
    det.detector.roi_heads.box_head.register_forward_hook(lambda m, args, out: scored.append(out.shape[0]))
    det(torch.randint(0, 255, (2, 3, 64, 112), dtype=torch.uint8))
    assert scored == [14]  # 7 proposals for each of the 2 images
    assert (
        det.detector.rpn.training is False and det.detector.rpn._post_nms_top_n["training"] == 2000
    )  # training untouched
    default = FasterRCNNBackbone(TINY, weights=None, max_objects=100, min_objects=1)
    assert default.detector.rpn.post_nms_top_n() == 150  # the architecture's own
    with pytest.raises(ValueError, match="proposals"):
        FasterRCNNBackbone(TINY, weights=None, proposals=0)


def test_a_frame_outputs_do_not_depend_on_its_batch_mates_sizes():
    """Frames of different sizes in one batch (`oia predict` on a mixed folder): each frame's
    detections, scene and predictions are those it has alone."""
    torch.manual_seed(0)
    model = OIAModule(
        FasterRCNNBackbone(TINY, weights=None, max_objects=6, min_objects=3),
        OIAHead(),
        GlobalModule(hidden_channels=16, out_channels=8),
        TopKSelector(k=2, hidden=(8, 4)),
    ).eval()
    g = torch.Generator().manual_seed(1)
    small = torch.randint(0, 255, (3, 64, 112), dtype=torch.uint8, generator=g)
    large = torch.randint(0, 255, (3, 96, 192), dtype=torch.uint8, generator=g)
    with torch.no_grad():
        mixed = model({"image": [small, large, small.flip(-1)]})
        alone = [model({"image": [im]}) for im in (small, large, small.flip(-1))]
    assert mixed.features.global_sizes.tolist() == [[2, 4], [3, 6], [2, 4]]
    scenes = model.scene(mixed.features)
    for i, one in enumerate(alone):
        torch.testing.assert_close(
            mixed.features.global_features[i, :, : 2 + (i == 1), : 4 + 2 * (i == 1)],
            one.features.global_features[0],
            rtol=1e-4,
            atol=1e-5,
        )  # the frame's own map
        torch.testing.assert_close(
            scenes[i], model.scene(one.features)[0], rtol=1e-4, atol=1e-6
        )  # pooled over it alone
        torch.testing.assert_close(mixed.action_logits[i], one.action_logits[0], rtol=1e-4, atol=1e-5)
        torch.testing.assert_close(mixed.explanation_logits[i], one.explanation_logits[0], rtol=1e-4, atol=1e-5)
        torch.testing.assert_close(mixed.features.boxes[i], one.features.boxes[0], rtol=1e-4, atol=1e-4)
        assert mixed.features.image_sizes[i].tolist() == list(one.features.image_sizes[0])


class _Samples:
    """A data module's stand-in: ``split_data("train").samples`` with these explanation vectors."""

    def __init__(self, explanations: list[list[int]]) -> None:
        self.explanations = explanations

    def split_data(self, split: str):
        assert split == "train"
        samples = [SimpleNamespace(explanations=e) for e in self.explanations]
        return SimpleNamespace(samples=samples)


def test_explanation_balance_weighs_each_label_by_its_training_odds():
    # 4 frames: label 0 on in 1 (odds 3), label 1 in 2 (odds 1), label 2 never, label 3 always.
    rows = [[0] * 21 for _ in range(4)]
    rows[0][0] = 1
    rows[0][1] = rows[1][1] = 1
    for r in rows:
        r[3] = 1
    weights = explanation_pos_weight(_Samples(rows), 0.5)
    assert weights.shape == (21,)
    assert weights[0].item() == pytest.approx(3**0.5)
    assert weights[1].item() == pytest.approx(1.0) and weights[2].item() == 1.0 and weights[3].item() == 1.0
    assert explanation_pos_weight(_Samples(rows), 1.0)[0].item() == pytest.approx(3.0)
    with pytest.raises(ValueError, match="split_data"):
        explanation_pos_weight(object(), 0.5)
    with pytest.raises(ValueError, match="explanation_balance"):
        OIAModule(ResNetBackbone("resnet18", weights=None, input_size=(32, 32)), GlobalHead(), explanation_balance=-1)


def test_explanation_loss_weighs_positives_by_the_balance():
    torch.manual_seed(0)
    model = OIAModule(
        ResNetBackbone("resnet18", weights=None, input_size=(32, 32)), GlobalHead(hidden=None), explanation_balance=1.0
    ).eval()
    rows = [[0] * 21 for _ in range(4)]
    rows[0][0] = 1
    model.trainer = SimpleNamespace(datamodule=_Samples(rows))  # what fitting gives setup
    model.setup("fit")
    assert model.explanation_pos_weight[0].item() == pytest.approx(3.0)
    batch = {
        "image": torch.randint(0, 255, (3, 3, 32, 32), dtype=torch.uint8),
        "actions": (torch.rand(3, 4) > 0.5).float(),
        "explanations": (torch.rand(3, 21) > 0.5).float(),
    }
    with torch.no_grad():
        out = model(batch)
        loss = model.losses(out, batch)["explanation_loss"]
    x, y = out.explanation_logits, batch["explanations"]
    weight = model.explanation_pos_weight
    expected = (-(weight * y * F.logsigmoid(x) + (1 - y) * F.logsigmoid(-x))).mean()
    assert loss.item() == pytest.approx(expected.item(), rel=1e-5)
    assert loss.item() != pytest.approx(F.binary_cross_entropy_with_logits(x, y).item(), rel=1e-3)


def test_balanced_probabilities_undo_the_weights_and_keep_the_decisions():
    from oia_lightning.evaluation.calibration import Calibration
    from oia_lightning.evaluation.thresholds import ValTunedThresholds

    torch.manual_seed(0)
    model = OIAModule(
        ResNetBackbone("resnet18", weights=None, input_size=(32, 32)), GlobalHead(hidden=None), explanation_balance=1.0
    ).eval()
    weights = torch.linspace(1.0, 5.0, 21)
    model.explanation_pos_weight.copy_(weights)
    batch = {"image": torch.randint(0, 255, (2, 3, 32, 32), dtype=torch.uint8), "file_name": ["a.jpg", "b.jpg"]}
    with torch.no_grad():
        out = model(batch)
        rows = model.prediction_rows(out, batch)
    logits = out.explanation_logits.float()
    expected = torch.sigmoid(logits - weights.log())
    assert torch.allclose(model.explanation_probabilities(out), expected)
    assert torch.allclose(torch.stack([r.explanations for r in rows]), expected)
    # The decisions the metrics score stay logit > 0, whatever the weights.
    assert torch.equal(torch.stack([r.explanation_decisions for r in rows]), logits > 0)
    assert torch.allclose(rows[0].explanation_cuts, 1 / (1 + weights))  # the probability each decision cuts
    # Calibration scores the same probabilities, and val-tuned thresholds cut them (as oia predict does).
    assert torch.allclose(torch.sigmoid(Calibration._logits(model, out)[1]), expected)
    assert torch.allclose(torch.sigmoid(ValTunedThresholds._scores(model, out)[1]), expected)


def test_a_checkpoint_keeps_the_explanation_weights():
    backbone = ResNetBackbone("resnet18", weights=None, input_size=(32, 32))
    model = OIAModule(backbone, GlobalHead(hidden=None), explanation_balance=0.5)
    model.explanation_pos_weight.copy_(torch.full((21,), 3.0))
    state = model.state_dict()
    assert torch.equal(state["explanation_pos_weight"], torch.full((21,), 3.0))
    fresh = OIAModule(ResNetBackbone("resnet18", weights=None, input_size=(32, 32)), GlobalHead(hidden=None))
    fresh.load_state_dict(state)
    assert torch.equal(fresh.explanation_pos_weight, torch.full((21,), 3.0))
    # A checkpoint from before the weights were kept loads, with the weights counted at setup.
    old = {"state_dict": {k: v for k, v in state.items() if k != "explanation_pos_weight"}}
    fresh.explanation_pos_weight.copy_(torch.full((21,), 2.0))
    fresh.on_load_checkpoint(old)
    fresh.load_state_dict(old["state_dict"])
    assert torch.equal(fresh.explanation_pos_weight, torch.full((21,), 2.0))


def test_outside_fitting_a_data_module_without_a_training_split_keeps_the_weights():
    model = OIAModule(
        ResNetBackbone("resnet18", weights=None, input_size=(32, 32)), GlobalHead(hidden=None), explanation_balance=0.5
    )
    model.explanation_pos_weight.copy_(torch.full((21,), 4.0))
    model.trainer = SimpleNamespace(datamodule=object())
    model.setup("test")
    assert torch.equal(model.explanation_pos_weight, torch.full((21,), 4.0))
    with pytest.raises(ValueError, match="split_data"):
        model.setup("fit")


def test_logit_adjustment_moves_only_the_explanation_decisions():
    torch.manual_seed(0)
    backbone = ResNetBackbone("resnet18", weights=None, input_size=(32, 32))
    model = OIAModule(backbone, GlobalHead(hidden=None), explanation_adjustment=1.0).eval()
    rows = [[0] * 21 for _ in range(4)]
    rows[0][0] = 1  # label 0 on in 1 frame of 4: odds 3
    model.trainer = SimpleNamespace(datamodule=_Samples(rows))
    model.setup("fit")
    assert model.explanation_odds[0].item() == pytest.approx(3.0)
    assert torch.equal(model.explanation_pos_weight, torch.ones(21))  # the loss is the paper's
    model.explanation_odds.copy_(torch.linspace(0.2, 5.0, 21))
    model.prior = ExplanationPrior(adjustment=0.5)
    d = model.explanation_odds**0.5
    batch = {
        "image": torch.randint(0, 255, (3, 3, 32, 32), dtype=torch.uint8),
        "file_name": ["a.jpg", "b.jpg", "c.jpg"],
        "actions": (torch.rand(3, 4) > 0.5).float(),
        "explanations": (torch.rand(3, 21) > 0.5).float(),
    }
    with torch.no_grad():
        out = model(batch)
        pred = model.prediction_rows(out, batch)
        loss = model.losses(out, batch)["explanation_loss"]
        model._eval_step(batch, "val")
    logits = out.explanation_logits.float()
    assert loss.item() == pytest.approx(F.binary_cross_entropy_with_logits(logits, batch["explanations"]).item())
    decided = logits + d.log() > 0
    assert not torch.equal(decided, logits > 0)  # the check below can tell them apart
    assert torch.equal(torch.stack([r.explanation_decisions for r in pred]), decided)
    assert torch.allclose(torch.stack([r.explanations for r in pred]), torch.sigmoid(logits))
    assert torch.allclose(pred[0].explanation_cuts, 1 / (1 + d))
    # The metrics score the moved decisions; the actions' are untouched.
    scored = model.metrics["val_explanation"].compute()
    expected = MultilabelF1Scores(21)
    expected.update(decided.float() * 2 - 1, batch["explanations"])
    assert torch.allclose(scored["per_class"], expected.compute()["per_class"])
    assert torch.equal(model.explanation_decision_logits(out) > 0, decided)
    assert torch.equal(model.action_decision_logits(out), out.action_logits)
    with pytest.raises(ValueError, match="explanation_adjustment"):
        OIAModule(
            ResNetBackbone("resnet18", weights=None, input_size=(32, 32)), GlobalHead(), explanation_adjustment=-1
        )


def test_a_checkpoint_keeps_the_training_odds_for_any_adjustment():
    def model(adjustment: float) -> OIAModule:
        backbone = ResNetBackbone("resnet18", weights=None, input_size=(32, 32))
        return OIAModule(backbone, GlobalHead(hidden=None), explanation_adjustment=adjustment)

    # Fitting counts the odds whatever the adjustment, so a model trained without one keeps them.
    trained = model(0.0)
    rows = [[0] * 21 for _ in range(4)]
    rows[0][0] = 1
    trained.trainer = SimpleNamespace(datamodule=_Samples(rows))
    trained.setup("fit")
    assert trained.explanation_odds[0].item() == pytest.approx(3.0)
    state = trained.state_dict()
    # Evaluated at another adjustment, it decides with the odds it was trained on.
    fresh = model(1.0)
    fresh.load_state_dict(state)
    assert fresh.explanation_odds[0].item() == pytest.approx(3.0)
    assert fresh.explanation_cuts()[0].item() == pytest.approx(1 / 4)
    # A checkpoint from before the odds were kept loads, with the odds counted at setup.
    old = {"state_dict": {k: v for k, v in state.items() if k != "explanation_odds"}}
    fresh.explanation_odds.copy_(torch.full((21,), 2.0))
    fresh.on_load_checkpoint(old)
    fresh.load_state_dict(old["state_dict"])
    assert torch.equal(fresh.explanation_odds, torch.full((21,), 2.0))
