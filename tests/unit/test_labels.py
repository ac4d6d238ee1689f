"""The label schema against the facts sheet: the explanation groups, the flip permutation, and
vectors of the wrong length."""

from __future__ import annotations

import pytest
from fixtures_oia import actions, reasons

from oia_lightning import labels
from oia_lightning.labels import (
    ACTION_FLIP,
    ACTION_KEYS,
    EXPLANATION_FLIP,
    EXPLANATION_KEYS,
    Group,
    explanation_indices,
    keys_of,
    single_action,
)


def test_explanation_groups_follow_the_file_order():
    # docs/BDD-OIA-FACTS.md section 2: F=[0:3], S=[3:9], L=[9:12], R=[12:15], not L=[15:18], not R=[18:21].
    assert explanation_indices(Group.FORWARD) == [0, 1, 2]
    assert explanation_indices(Group.STOP) == [3, 4, 5, 6, 7, 8]
    assert explanation_indices(Group.LEFT) == [9, 10, 11]
    assert explanation_indices(Group.RIGHT) == [12, 13, 14]
    assert explanation_indices(Group.NOT_LEFT) == [15, 16, 17]
    assert explanation_indices(Group.NOT_RIGHT) == [18, 19, 20]


def test_flip_swaps_9_11_with_12_14_and_15_17_with_18_20():
    expected = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 13, 14, 9, 10, 11, 18, 19, 20, 15, 16, 17)
    # Built at import time: call the builder too, so that what it computes is checked, not a cached value.
    assert labels._flip_explanations() == expected
    assert EXPLANATION_FLIP == expected
    assert ACTION_FLIP == (0, 1, 3, 2)  # F, S, R, L


def test_flip_refuses_a_schema_whose_mirrored_groups_differ_in_size(monkeypatch):
    # Without no_r_solid_line, "not R" has two explanations and "not L" three: no mirror exists.
    monkeypatch.setattr(labels, "EXPLANATIONS", labels.EXPLANATIONS[:-1])
    monkeypatch.setattr(labels, "NUM_EXPLANATIONS", 20)
    with pytest.raises(ValueError):
        labels._flip_explanations()


def test_keys_of_names_the_set_entries():
    assert keys_of([0, 1, 1, 0], ACTION_KEYS) == ["stop", "left"]
    assert keys_of(reasons("s_traffic_light", "no_r_lane"), EXPLANATION_KEYS) == ["s_traffic_light", "no_r_lane"]


@pytest.mark.parametrize(
    ("vector", "keys"),
    [
        (actions("forward", confuse=1), ACTION_KEYS),  # the release's 5-bit category, confuse bit still on
        (reasons("f_road_clear")[:20], EXPLANATION_KEYS),
    ],
)
def test_keys_of_refuses_a_vector_of_the_wrong_length(vector, keys):
    with pytest.raises(ValueError):
        keys_of(vector, keys)


@pytest.mark.parametrize(
    ("acts", "why"),
    [
        (actions("forward", confuse=0), reasons()),  # 5 action bits
        (actions("left"), reasons("l_on_turn_lane")[:20]),  # 20 explanation bits
        (actions("left"), [*reasons("l_on_turn_lane"), 0]),  # 22 explanation bits
    ],
)
def test_single_action_refuses_vectors_of_the_wrong_length(acts, why):
    with pytest.raises(ValueError):
        single_action(acts, why)
