"""The BDD-OIA label schema: the one place that knows label names and their order.

Index ``i`` of an action or explanation vector in the released files is ``ACTIONS[i]`` or
``EXPLANATIONS[i]``. The explanation order is the one stored in the files (and in the
dataset's own readme), which is *not* the row order of the paper's Table 1.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum


class Group(str, Enum):
    """Which action an explanation argues for (or against)."""

    FORWARD = "F"
    STOP = "S"
    LEFT = "L"  # turning / changing lane left is possible because ...
    RIGHT = "R"
    NOT_LEFT = "not L"  # turning / changing lane left is not possible because ...
    NOT_RIGHT = "not R"


class CausedBy(str, Enum):
    """What makes an explanation true in a frame: the synthetic scenes' rules and BDD-OIA's
    sentences agree on it (``oia data synth`` writes each frame's causes: oia_lightning.data.causes)."""

    OBJECTS = "objects"  # things a detector can box: a car, a person, a light, a sign, an obstacle
    LANES = "lane markings"  # the solid or double line towards a side lane
    NOTHING = "no single cause"  # an absence ("the road is clear", "no lane") or the painted turn arrow


@dataclass(frozen=True)
class Action:
    key: str
    short: str  # the paper's letter
    sentence: str  # how the decision reads in a sentence


@dataclass(frozen=True)
class Explanation:
    key: str
    sentence: str  # a clause a person can read ("the traffic light is red")
    group: Group
    caused_by: CausedBy


ACTIONS: tuple[Action, ...] = (
    Action("forward", "F", "Move forward"),
    Action("stop", "S", "Stop or slow down"),
    Action("left", "L", "Turn or change lane left"),
    Action("right", "R", "Turn or change lane right"),
)

EXPLANATIONS: tuple[Explanation, ...] = (
    Explanation("f_follow_traffic", "follow the traffic", Group.FORWARD, CausedBy.OBJECTS),
    Explanation("f_road_clear", "the road is clear", Group.FORWARD, CausedBy.NOTHING),
    Explanation("f_traffic_light_green", "the traffic light is green", Group.FORWARD, CausedBy.OBJECTS),
    Explanation("s_obstacle_car", "a car is in the way", Group.STOP, CausedBy.OBJECTS),
    Explanation("s_obstacle_person", "a pedestrian is in the way", Group.STOP, CausedBy.OBJECTS),
    Explanation("s_obstacle_rider", "a rider is in the way", Group.STOP, CausedBy.OBJECTS),
    Explanation("s_obstacle_other", "another obstacle is in the way", Group.STOP, CausedBy.OBJECTS),
    Explanation("s_traffic_light", "the traffic light is red", Group.STOP, CausedBy.OBJECTS),
    Explanation("s_traffic_sign", "a traffic sign says so", Group.STOP, CausedBy.OBJECTS),
    Explanation("l_front_car_turning", "the car in front is turning left", Group.LEFT, CausedBy.OBJECTS),
    Explanation("l_on_turn_lane", "on the left-turn lane", Group.LEFT, CausedBy.NOTHING),
    Explanation("l_traffic_light_allows", "the traffic light allows a left turn", Group.LEFT, CausedBy.OBJECTS),
    Explanation("r_front_car_turning", "the car in front is turning right", Group.RIGHT, CausedBy.OBJECTS),
    Explanation("r_on_turn_lane", "on the right-turn lane", Group.RIGHT, CausedBy.NOTHING),
    Explanation("r_traffic_light_allows", "the traffic light allows a right turn", Group.RIGHT, CausedBy.OBJECTS),
    Explanation("no_l_obstacle", "obstacles on the left lane", Group.NOT_LEFT, CausedBy.OBJECTS),
    Explanation("no_l_lane", "no lane on the left", Group.NOT_LEFT, CausedBy.NOTHING),
    Explanation("no_l_solid_line", "solid line on the left", Group.NOT_LEFT, CausedBy.LANES),
    Explanation("no_r_obstacle", "obstacles on the right lane", Group.NOT_RIGHT, CausedBy.OBJECTS),
    Explanation("no_r_lane", "no lane on the right", Group.NOT_RIGHT, CausedBy.NOTHING),
    Explanation("no_r_solid_line", "solid line on the right", Group.NOT_RIGHT, CausedBy.LANES),
)

NUM_ACTIONS = len(ACTIONS)
NUM_EXPLANATIONS = len(EXPLANATIONS)
ACTION_KEYS: tuple[str, ...] = tuple(a.key for a in ACTIONS)
EXPLANATION_KEYS: tuple[str, ...] = tuple(e.key for e in EXPLANATIONS)
#: The explanations made true by objects (14 of the 21), in file order: the ones a model induced by
#: its objects must lose when its objects are taken away.
OBJECT_CAUSED: tuple[int, ...] = tuple(i for i, e in enumerate(EXPLANATIONS) if e.caused_by == CausedBy.OBJECTS)

# Sentence heads used when explanations are grouped under the action they speak for.
GROUP_HEADINGS: dict[Group, str] = {
    Group.FORWARD: "Move forward",
    Group.STOP: "Stop or slow down",
    Group.LEFT: "Turn left is possible",
    Group.RIGHT: "Turn right is possible",
    Group.NOT_LEFT: "Turn left is not possible",
    Group.NOT_RIGHT: "Turn right is not possible",
}

# Mirror images swap left and right: each group is exchanged with its mirror,
# keeping the order of the explanations inside the group.
_MIRROR_GROUP = {
    Group.FORWARD: Group.FORWARD,
    Group.STOP: Group.STOP,
    Group.LEFT: Group.RIGHT,
    Group.RIGHT: Group.LEFT,
    Group.NOT_LEFT: Group.NOT_RIGHT,
    Group.NOT_RIGHT: Group.NOT_LEFT,
}


def explanation_indices(group: Group) -> list[int]:
    """Indices of the explanations of ``group``, in file order."""
    return [i for i, e in enumerate(EXPLANATIONS) if e.group == group]


def _flip_explanations() -> tuple[int, ...]:
    perm = list(range(NUM_EXPLANATIONS))
    for group, mirror in _MIRROR_GROUP.items():
        for i, j in zip(explanation_indices(group), explanation_indices(mirror), strict=True):
            perm[i] = j
    return tuple(perm)


#: ``flipped[i] = original[ACTION_FLIP[i]]`` for a horizontally flipped image.
ACTION_FLIP: tuple[int, ...] = tuple(
    ACTION_KEYS.index({"left": "right", "right": "left"}.get(k, k)) for k in ACTION_KEYS
)
#: ``flipped[i] = original[EXPLANATION_FLIP[i]]``: swaps 9-11 with 12-14 and 15-17 with 18-20.
EXPLANATION_FLIP: tuple[int, ...] = _flip_explanations()


def keys_of(vector, keys: tuple[str, ...]) -> list[str]:
    """The keys whose entry in a 0/1 (or boolean) vector is set."""
    return [k for k, v in zip(keys, vector, strict=True) if v]


# --- One action per image (the paper's Table 6, "single action") ---

#: How :func:`single_action` reads "the action the driver took" from the possible actions, in order.
SINGLE_ACTION_RULE = (
    "stop if stop/slow down is set; else left if left is possible and the car is on the left-turn lane "
    "(l_on_turn_lane), right likewise (r_on_turn_lane); else forward if set; else left, then right, "
    "if possible; else (no action set) forward"
)


def single_action(actions, explanations) -> int:
    """The one action index of an image whose labels are the 0/1 vectors ``actions`` (4,) and
    ``explanations`` (21,), by :data:`SINGLE_ACTION_RULE`.

    The paper took the single action from BDD100K's IMU data (what the car did), which the
    release lacks. The rule stands in for it: a scene that calls for stopping is one where the car
    slows; a car on a turn lane that may turn, turns; otherwise it keeps going.
    """
    a = dict(zip(ACTION_KEYS, (bool(v) for v in actions), strict=True))
    e = dict(zip(EXPLANATION_KEYS, (bool(v) for v in explanations), strict=True))
    if a["stop"]:
        return ACTION_KEYS.index("stop")
    for turn, lane in (("left", "l_on_turn_lane"), ("right", "r_on_turn_lane")):
        if a[turn] and e[lane]:
            return ACTION_KEYS.index(turn)
    for key in ("forward", "left", "right"):
        if a[key]:
            return ACTION_KEYS.index(key)
    return ACTION_KEYS.index("forward")


# --- Object detection (BDD100K detection labels, used to pre-train the detector) ---

#: The 10 BDD100K detection classes; a detector's class ``i + 1`` is ``DETECTION_CLASSES[i]``
#: (0 is background, as in torchvision's Faster R-CNN).
DETECTION_CLASSES: tuple[str, ...] = (
    "pedestrian",
    "rider",
    "car",
    "truck",
    "bus",
    "train",
    "motorcycle",
    "bicycle",
    "traffic light",
    "traffic sign",
)

#: Names used by older BDD100K releases, mapped to the current ones.
DETECTION_CLASS_ALIASES: dict[str, str] = {"person": "pedestrian", "bike": "bicycle", "motor": "motorcycle"}
