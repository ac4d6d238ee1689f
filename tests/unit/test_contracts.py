"""The component contracts: every component a shipped config names states what the OIA module reads
of it, and a component that lacks a member is refused when the model is built, by name."""

from __future__ import annotations

import importlib

import pytest
import torch
import yaml
from tiny import CONFIGS

from oia_lightning.models.contracts import CONTRACTS, ObjectClasses, check_component, members
from oia_lightning.models.geometry import ObjectGeometry
from oia_lightning.models.global_module import GlobalModule
from oia_lightning.models.heads import GlobalHead, OIAHead
from oia_lightning.models.oia_module import OIAModule
from oia_lightning.models.selectors import TopKSelector

# Constructor arguments that keep a component small and offline (no weights to download).
SMALL = {
    "FasterRCNNBackbone": {"architecture": "fasterrcnn_mobilenet_v3_large_320_fpn", "weights": None},
    "ResNetBackbone": {"architecture": "resnet18", "weights": None, "input_size": (32, 32)},
}


def _config_components() -> set[tuple[str, str]]:
    """(role, class path) of every component that a shipped config's ``model:`` names."""
    found = set()
    for path in sorted(CONFIGS.rglob("*.yaml")):
        model = (yaml.safe_load(path.read_text()) or {}).get("model")
        if not isinstance(model, dict):
            continue
        for role in CONTRACTS:
            value = model.get(role)
            if isinstance(value, dict) and "class_path" in value:
                found.add((role, value["class_path"]))
    return found


def _build(class_path: str):
    module, _, name = class_path.rpartition(".")
    return getattr(importlib.import_module(module), name)(**SMALL.get(name, {}))


# Shipped, and named by no config (the tests' pooled selector).
UNNAMED = {("selector", "oia_lightning.models.selectors.AllObjectsPooled")}
COMPONENTS = sorted(_config_components() | UNNAMED)


def test_the_configs_name_a_component_of_every_kind():
    found = _config_components()
    assert {role for role, _ in found} == set(CONTRACTS)
    assert len(found) >= 14  # backbones, heads, selectors, ...: every class the configs use


@pytest.mark.parametrize(("role", "class_path"), COMPONENTS, ids=[c for _, c in COMPONENTS])
def test_every_component_of_a_shipped_config_states_its_contract(role, class_path):
    component = _build(class_path)
    check_component(role, component, CONTRACTS[role])  # raises naming what it lacks
    assert isinstance(component, CONTRACTS[role])
    if role == "backbone" and component.object_channels > 0:  # one that detects: a geometry can embed its classes
        check_component(role, component, ObjectClasses)


def test_the_contracts_name_what_the_module_reads():
    assert members(CONTRACTS["backbone"]) == [
        "global_channels",
        "object_channels",
        "global_size",
        "scene_image",
        "persistent",
        "objects",
    ]
    assert members(CONTRACTS["selector"]) == ["k", "takes_file_names", "build"]
    assert members(CONTRACTS["head"]) == ["attention", "build"]


class _Backbone(torch.nn.Module):
    """A backbone of 4 channels that states the whole contract (each test deletes one member)."""

    global_channels = object_channels = 4
    global_size = scene_image = None
    persistent = True
    objects = "detected"


def _without(cls: type, name: str) -> type:
    """A subclass of ``cls`` whose instances lack the class attribute ``name``."""

    def lacking(self):
        raise AttributeError(name)

    return type(f"{cls.__name__}Without_{name}", (cls,), {name: property(lacking)})


@pytest.mark.parametrize("missing", members(CONTRACTS["backbone"]))
def test_a_backbone_that_lacks_a_member_is_refused_by_name(missing):
    backbone = _without(_Backbone, missing)()
    with pytest.raises(TypeError, match=rf"model\.backbone: _BackboneWithout_{missing} lacks {missing}\b"):
        OIAModule(backbone, OIAHead(), GlobalModule(), TopKSelector(k=2))


def test_a_selector_head_or_geometry_that_lacks_a_member_is_refused_by_name():
    no_flag = _without(TopKSelector, "takes_file_names")
    with pytest.raises(
        TypeError, match=r"model\.selector: TopKSelectorWithout_takes_file_names lacks takes_file_names"
    ):
        OIAModule(_Backbone(), OIAHead(), GlobalModule(), no_flag(k=2))
    no_attention = _without(GlobalHead, "attention")
    with pytest.raises(TypeError, match=r"model\.head: GlobalHeadWithout_attention lacks attention"):
        OIAModule(_Backbone(), no_attention())
    # A geometry embeds the objects' classes: the backbone must say how many there are.
    with pytest.raises(TypeError, match=r"model\.backbone: _Backbone lacks num_classes, .* with a geometry"):
        OIAModule(_Backbone(), OIAHead(), GlobalModule(), TopKSelector(k=2), geometry=ObjectGeometry())


def test_a_backbone_that_states_its_contract_is_wired():
    model = OIAModule(
        _Backbone(), OIAHead(hidden=8), GlobalModule(hidden_channels=8, out_channels=8), TopKSelector(k=2)
    )
    assert model.head.in_channels == 4 + 8  # the object's channels and the scene's
