"""A checkpoint records the frozen detector its heads were trained on, and is refused with another."""

from __future__ import annotations

import pytest
import torch

from oia_lightning.errors import DetectorMismatchError
from oia_lightning.models.backbones import FasterRCNNBackbone
from oia_lightning.models.detector_record import DETECTOR_KEY
from oia_lightning.models.global_module import GlobalModule
from oia_lightning.models.heads import OIAHead
from oia_lightning.models.oia_module import OIAModule
from oia_lightning.models.selectors import TopKSelector

TINY = "fasterrcnn_mobilenet_v3_large_320_fpn"
HEAD_KEY = "head.action_branch.0.weight"
BOX_KEY = "detector.roi_heads.box_predictor.cls_score.weight"


@pytest.fixture(scope="module")
def detector_files(tmp_path_factory):
    """Two exported detectors of the same architecture: a.pt (seed 1) and b.pt (seed 2)."""
    folder = tmp_path_factory.mktemp("detectors")
    files = {}
    for name, seed in (("a", 1), ("b", 2)):
        det = FasterRCNNBackbone(TINY, weights=None, seed=seed).detector
        files[name] = folder / f"{name}.pt"
        torch.save({"architecture": TINY, "state_dict": det.state_dict()}, files[name])
    return files


def _model(weights, seed: int = 0) -> OIAModule:
    torch.manual_seed(seed)
    return OIAModule(
        FasterRCNNBackbone(TINY, weights=None if weights is None else str(weights), seed=seed),
        OIAHead(),
        GlobalModule(),
        TopKSelector(k=3),
    )


def _saved(model: OIAModule) -> dict:
    ckpt = {"state_dict": {k: v.clone() for k, v in model.state_dict().items()}}
    model.on_save_checkpoint(ckpt)
    return ckpt


def test_checkpoint_is_rebuilt_from_its_detector_file(detector_files):
    trained = _model(detector_files["a"], seed=0)
    ckpt = _saved(trained)
    assert not any(k.startswith("backbone.") for k in ckpt["state_dict"])  # the file holds the detector
    assert ckpt[DETECTOR_KEY]["architecture"] == TINY and ckpt[DETECTOR_KEY]["file"] == "a.pt"
    assert set(ckpt[DETECTOR_KEY]["weights"]) == {"sha256"}  # by content

    fresh = _model(detector_files["a"], seed=7)  # another process: other heads, the detector from a.pt
    assert not torch.equal(fresh.state_dict()[HEAD_KEY], trained.state_dict()[HEAD_KEY])
    fresh.on_load_checkpoint(ckpt)
    fresh.load_state_dict(ckpt["state_dict"])  # strict: the backbone was filled back in
    torch.testing.assert_close(fresh.state_dict()[HEAD_KEY], trained.state_dict()[HEAD_KEY], rtol=0, atol=0)
    from_file = torch.load(detector_files["a"], weights_only=True)["state_dict"][BOX_KEY.removeprefix("detector.")]
    torch.testing.assert_close(fresh.backbone.state_dict()[BOX_KEY], from_file, rtol=0, atol=0)


def test_another_detector_file_is_refused_with_both_named(detector_files):
    ckpt = _saved(_model(detector_files["a"]))
    other = _model(detector_files["b"])
    with pytest.raises(
        DetectorMismatchError, match=r"trained on .*a\.pt .*configured with .*b\.pt.*--allow_other_detector"
    ):
        other.on_load_checkpoint(ckpt)
    other.allow_other_detector = True
    with pytest.warns(UserWarning, match=r"a\.pt.*b\.pt"):
        other.on_load_checkpoint(ckpt)


def test_a_random_detector_of_another_seed_is_refused():
    ckpt = _saved(_model(None, seed=0))
    assert ckpt[DETECTOR_KEY]["weights"] == {"random_seed": 0}
    _model(None, seed=0).on_load_checkpoint(ckpt)  # the same detector: accepted
    with pytest.raises(DetectorMismatchError, match="seed 0.*seed 3"):
        _model(None, seed=3).on_load_checkpoint(ckpt)


def test_an_old_checkpoint_without_a_record_is_loaded_with_a_warning(detector_files):
    ckpt = _saved(_model(detector_files["a"]))
    del ckpt[DETECTOR_KEY]
    with pytest.warns(UserWarning, match="does not record its detector"):
        _model(detector_files["b"]).on_load_checkpoint(ckpt)


def test_a_renamed_detector_file_is_the_same_detector(detector_files, tmp_path):
    import shutil

    ckpt = _saved(_model(detector_files["a"]))
    renamed = tmp_path / "renamed-copy.pt"
    shutil.copy(detector_files["a"], renamed)
    _model(renamed).on_load_checkpoint(ckpt)  # accepted: same content
    older = {**ckpt, DETECTOR_KEY: {**ckpt[DETECTOR_KEY], "weights": {"file": "a.pt", **ckpt[DETECTOR_KEY]["weights"]}}}
    older[DETECTOR_KEY].pop("file")
    _model(renamed).on_load_checkpoint(older)  # a record that kept the name among the weights: accepted too
    with pytest.raises(DetectorMismatchError, match=r"a\.pt"):
        _model(detector_files["b"]).on_load_checkpoint(older)


#: The component class paths the shipped configs named before the package was split into layers
#: (commit 74ce6d5), which the checkpoints and MLflow config artifacts of that time record.
RECORDED_CLASS_PATHS = (
    "oia_lightning.models.backbones.FasterRCNNBackbone",
    "oia_lightning.models.backbones.ResNetBackbone",
    "oia_lightning.models.geometry.ObjectGeometry",
    "oia_lightning.models.global_module.GlobalModule",
    "oia_lightning.models.heads.GlobalHead",
    "oia_lightning.models.heads.LabelQueryHead",
    "oia_lightning.models.heads.LayoutOIAHead",
    "oia_lightning.models.heads.OIAHead",
    "oia_lightning.models.object_tokens.ObjectTokenHead",
    "oia_lightning.models.scene_branch.ResNetSceneBranch",
    "oia_lightning.models.scene_branch.SceneBranch",
    "oia_lightning.models.selectors.AllObjectsSelector",
    "oia_lightning.models.selectors.LocalSelector",
    "oia_lightning.models.selectors.RandomSelector",
    "oia_lightning.models.selectors.TopKSelector",
    "oia_lightning.models.oia_module.OIAModule",
    "oia_lightning.data.datamodule.OIADataModule",
)


def test_the_class_paths_older_checkpoints_record_still_name_their_classes():
    import importlib

    from torch import nn

    for path in RECORDED_CLASS_PATHS:
        module, _, name = path.rpartition(".")
        cls = getattr(importlib.import_module(module), name)
        assert isinstance(cls, type) and cls.__name__ == name, path
        assert issubclass(cls, nn.Module) or name == "OIADataModule", path
