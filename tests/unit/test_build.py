"""One build contract for every lazily built component: built once from the first sizes, a
no-op with the same sizes again, refused with other sizes (the component and both sizes named)."""

from __future__ import annotations

import pytest

from oia_lightning.models.geometry import ObjectGeometry
from oia_lightning.models.global_module import GlobalModule
from oia_lightning.models.heads import GlobalHead, LabelQueryHead, LayoutOIAHead, OIAHead
from oia_lightning.models.selectors import TopKSelector

BUILDS = [
    (lambda: OIAHead(), (12, 5, 4, 49), (12, 6, 4, 49), "OIAHead: head built for 12 channels, 5 objects"),
    (lambda: LayoutOIAHead(), (12, 5, 4, 49), (12, 5, 4, 16), "LayoutOIAHead: head built for .* 49 scene positions"),
    (lambda: LabelQueryHead(d_model=8, heads=2), (12, 5, 4, 49), (10, 5, 4, 49), "LabelQueryHead: head built for 12"),
    (lambda: GlobalHead(), (16, 49), (8, 49), "GlobalHead: head built for 16 channels, inputs give 8 channels"),
    (lambda: GlobalHead(pool="flatten"), (16, 49), (16, 16), "GlobalHead: .* 49 positions, inputs give .* 16 posit"),
    (lambda: GlobalModule(hidden_channels=4, out_channels=2), (16,), (8,), "GlobalModule: global module built for 16"),
    (lambda: ObjectGeometry(hidden=4), (12, 11), (12, 91), "ObjectGeometry: object geometry built for .* 11 classes"),
    (lambda: TopKSelector(k=2, hidden=(4, 2)), (8, 4), (8, 2), "TopKSelector: selector built for 12 channels"),
]


@pytest.mark.parametrize("make, sizes, others, message", BUILDS, ids=[m.split(":")[0] for *_, m in BUILDS])
def test_every_component_builds_once_and_refuses_other_sizes(make, sizes, others, message):
    component = make()
    component.build(*sizes)
    params = {name: p for name, p in component.named_parameters()}
    assert params
    component.build(*sizes)  # the same sizes: nothing is made again
    assert {name: p for name, p in component.named_parameters()} == params
    with pytest.raises(ValueError, match=message) as err:
        component.build(*others)
    assert "inputs give" in str(err.value)
    assert {name: p for name, p in component.named_parameters()} == params


def test_a_component_given_its_sizes_up_front_is_wired_without_a_rebuild():
    head = OIAHead(in_channels=12, num_objects=5)
    layers = head.object_mlp
    head.build(12, 5, 4, 49)  # the OIA module passes the scene's sizes too: the paper's head ignores them
    assert head.object_mlp is layers
    with pytest.raises(ValueError, match="OIAHead: head built for 12 channels, 5 objects, inputs give 12 channels, 3"):
        head.build(12, 3)
