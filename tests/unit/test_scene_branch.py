"""The scene branch: the backbone's reduced frames (inline, cached, resident), the branch beside the
global module, its own learning rate, and clear errors where it cannot run."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from oia_lightning.data.bdd_oia import read_split
from oia_lightning.data.datamodule import OIADataModule
from oia_lightning.data.features import FeatureCache
from oia_lightning.data.resident import ResidentSplit
from oia_lightning.experiments import cache
from oia_lightning.models.backbones import FasterRCNNBackbone, backbone_key
from oia_lightning.models.global_module import GlobalModule
from oia_lightning.models.heads import LayoutOIAHead, OIAHead
from oia_lightning.models.oia_module import OIAModule
from oia_lightning.models.scene_branch import ResNetSceneBranch, SceneBranch
from oia_lightning.models.selectors import TopKSelector

TINY = "fasterrcnn_mobilenet_v3_large_320_fpn"


def _backbone(**kwargs) -> FasterRCNNBackbone:
    return FasterRCNNBackbone(TINY, weights=None, max_objects=6, proposals=20, **kwargs)


def _model(backbone, branch=True, **kwargs) -> OIAModule:
    torch.manual_seed(0)
    return OIAModule(
        backbone,
        LayoutOIAHead(dropout=0.0),
        GlobalModule(hidden_channels=16, out_channels=8),
        TopKSelector(k=3, hidden=(8, 4)),
        scene_branch=SceneBranch((8, 8), out_channels=4) if branch else None,
        **kwargs,
    )


def test_the_backbone_reduces_each_frame_and_keys_only_a_set_size():
    images = torch.randint(0, 256, (2, 3, 64, 112), dtype=torch.uint8)
    out = _backbone(scene_image=[16, 28])(images)
    assert out.scene_image.shape == (2, 3, 16, 28) and out.scene_image.dtype == torch.uint8
    expected = nn.functional.interpolate(images.float(), size=(16, 28), mode="bilinear", antialias=True)
    assert (out.scene_image.float() - expected).abs().max() <= 0.5  # rounded, not truncated
    assert _backbone()(images).scene_image is None
    assert backbone_key(_backbone(scene_image=[16, 28]))["settings"]["scene_image"] == [16, 28]
    assert "scene_image" not in backbone_key(_backbone())["settings"]  # older caches keep their keys
    with pytest.raises(ValueError, match=r"scene_image: \[height, width\]"):
        _backbone(scene_image=[16])


def test_the_branch_adds_its_channels_to_the_scene_and_changes_the_prediction():
    model = _model(_backbone(scene_image=[16, 28])).eval()
    images = torch.randint(0, 256, (2, 3, 64, 112), dtype=torch.uint8)
    feats = model.encode({"image": images})
    assert model.scene(feats).shape == (2, 8 + 4, 7, 7)
    before = model({"image": images}).explanation_logits
    with torch.no_grad():
        model.scene_branch.layers[-3].bias.add_(1.0)  # the 1x1 convolution: the branch's output moves
    assert not torch.allclose(model({"image": images}).explanation_logits, before)


def test_the_branch_trains_at_its_own_learning_rate():
    model = _model(_backbone(scene_image=[16, 28]), scene_branch_lr=0.01)
    optimizer = model.configure_optimizers()["optimizer"]
    groups = optimizer.param_groups
    assert [g["lr"] for g in groups] == [0.001, 0.01]
    assert {id(p) for p in groups[1]["params"]} == {id(p) for p in model.scene_branch.parameters()}
    assert len(groups[0]["params"]) + len(groups[1]["params"]) == len(
        [p for p in model.parameters() if p.requires_grad]
    )
    assert len(_model(_backbone(scene_image=[16, 28])).configure_optimizers()["optimizer"].param_groups) == 1


def test_a_branch_that_cannot_run_is_refused_when_built():
    with pytest.raises(ValueError, match="set model.backbone.init_args.scene_image"):
        _model(_backbone())
    with pytest.raises(ValueError, match="needs a global module"):
        OIAModule(_backbone(scene_image=[16, 28]), OIAHead(), None, TopKSelector(k=3), scene_branch=SceneBranch())


def test_reduced_frames_are_cached_and_served_as_inline(tiny_root, tmp_path):
    backbone = _backbone(scene_image=[16, 28])
    dm = OIADataModule(root=str(tiny_root), batch_size=3, num_workers=0)
    folder = cache.build(tmp_path / "c", backbone, dm, splits=["val"], progress=False)
    inline = OIADataModule(root=str(tiny_root), batch_size=3, num_workers=0)
    cached = OIADataModule(root=str(tiny_root), batch_size=3, num_workers=0, features=str(folder))
    for d in (inline, cached):
        d.setup("validate")
    a, b = next(iter(inline.val_dataloader())), next(iter(cached.val_dataloader()))
    expected = backbone(a["image"]).scene_image
    assert torch.equal(b["features"].scene_image, expected)
    resident = ResidentSplit(FeatureCache(folder).split("val"), read_split(tiny_root, "val").samples, "cpu")
    assert torch.equal(resident.batch(np.arange(3))["features"].scene_image, expected)
    # A cache built without reduced frames gives a clear error to a model with a branch.
    plain = cache.build(tmp_path / "p", _backbone(), dm, splits=["val"], progress=False)
    without = OIADataModule(root=str(tiny_root), batch_size=3, num_workers=0, features=str(plain))
    without.setup("validate")
    with pytest.raises(ValueError, match="a feature cache built without model.backbone.init_args.scene_image"):
        _model(_backbone(scene_image=[16, 28]))(next(iter(without.val_dataloader())))


def test_the_resnet_branch_resizes_its_input_and_pools_to_the_global_grid():
    branch = ResNetSceneBranch("resnet18", out_channels=5, input_size=[32, 56]).eval()
    images = torch.randint(0, 256, (2, 3, 48, 80), dtype=torch.uint8)
    assert branch(images).shape == (2, 5, 7, 7)
    seen = []
    branch.trunk[0].register_forward_hook(lambda module, args, out: seen.append(args[0].shape[-2:]))
    branch(images)
    assert seen == [torch.Size([32, 56])]
