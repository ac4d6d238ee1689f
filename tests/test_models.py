"""Component contracts: shapes for N < k, N = 0, batch of 1 and of several; frozen detector."""

import pytest
import torch

from oia_lightning.models.backbones import FasterRCNNBackbone, ResNetBackbone, WeightsError
from oia_lightning.models.global_module import GlobalModule
from oia_lightning.models.heads import GlobalHead, OIAHead
from oia_lightning.models.oia_module import OIAModule
from oia_lightning.models.selectors import AllObjectsPooled, LocalSelector, RandomSelector, TopKSelector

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


def test_topk_keeps_highest_scores_and_learns():
    sel = TopKSelector(k=2)
    sel.build(8, 0)
    objs = _objects([6])
    out = sel(objs, None)
    scores = out.image_scores(0)
    assert set(out.indices[0].tolist()) == set(scores.topk(2).indices.tolist())
    out.features.sum().backward()
    # Every weight learns; the last bias cannot: the softmax weighting is shift-invariant.
    last_bias = sel.score_net[4].bias
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in sel.parameters() if p is not last_bias)


def test_hard_topk_gives_the_score_net_no_gradient():
    sel = TopKSelector(k=2, hard=True)
    sel.build(8, 0)
    out = sel(_objects([6]), None)
    assert not out.features.requires_grad


def test_all_objects_pooled_is_one_mean_slot():
    sel = AllObjectsPooled()
    sel.build(8, 4)
    objs = _objects([4, 0])
    out = sel(objs, torch.zeros(2, 4, 7, 7))
    assert out.features.shape == (2, 1, 12, 7, 7)
    torch.testing.assert_close(out.features[0, 0, :8], objs[0].mean(0))
    assert out.mask.tolist() == [[True], [False]]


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


def test_frozen_backbone_left_out_of_checkpoint(detector):
    model = OIAModule(FasterRCNNBackbone(TINY, weights=None), OIAHead(), GlobalModule(), TopKSelector(k=3))
    ckpt = {"state_dict": model.state_dict()}
    model.on_save_checkpoint(ckpt)
    # A random detector cannot be rebuilt from a file, so it is kept.
    assert any(k.startswith("backbone.") for k in ckpt["state_dict"])

    model.backbone.weights = "some/file.pt"  # as if loaded from a file: rebuilt, not stored
    ckpt = {"state_dict": model.state_dict()}
    model.on_save_checkpoint(ckpt)
    assert not any(k.startswith("backbone.") for k in ckpt["state_dict"])
    model.on_load_checkpoint(ckpt)
    model.load_state_dict(ckpt["state_dict"])  # strict: the backbone was filled back in
