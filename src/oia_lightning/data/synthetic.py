"""Procedural first-person road scenes, written in the layout and formats of the BDD-OIA release.

This is the project's built-in data: the demo and the tests run on it. It is not a stand-in
for BDD-OIA, but its labels are decided by objects *and where they are* (which lane, how far),
so a model cannot read them off one global colour: red cars, red signs that are not stop
signs, pedestrians on the sidewalk, cars far away or in other lanes and varying light are
all drawn as distractors.

What :func:`generate` writes (the released layout, docs/BDD-OIA-FACTS.md section 1)::

    <out>/data/<8 hex>-<8 hex>.jpg                    one flat image folder for all splits
    <out>/{train,val,test}_25k_images_actions.json    {"images": [...], "annotations": [...]}
    <out>/{train,val,test}_25k_images_reasons.json    [{"file_name", "reason"}], another order
    <out>/labels/det_20/det_{train,val,test}.json     BDD100K detection boxes (section 7)
    <out>/labels/lane/polygons/lane_{train,val,test}.json   BDD100K lane markings
    <out>/labels/causes/causes_{train,val,test}.json   what makes each explanation true
    <out>/README.md

The detection boxes are at ``detection_labels_path(out, split)``: a list of frames
``{"name", "attributes", "labels": [{"id", "category", "box2d": {"x1","y1","x2","y2"},
"attributes": {"occluded", "truncated", "trafficLightColor"}}]}``, one box per drawn object of a
``labels.DETECTION_CLASSES`` class (a rider gives two: the person, "rider", and the
"bicycle"/"motorcycle"). Cones, crates and barriers ("obstacle: others") get no box: BDD100K
has no class for them, so, as with the real data, only the global view can see them.

The lane markings are at ``lanes.lane_labels_path(out, split)``, in BDD100K's lane format (read by
:func:`oia_lightning.data.lanes.read_lane_labels`): a list of frames ``{"name", "labels": [{"id",
"category", "attributes": {"laneDirection", "laneStyle", "laneTypes"}, "poly2d": [{"vertices",
"types", "closed": false}]}]}``, every frame of the split listed (``"labels": []`` when none is in
view). :func:`lane_markings` computes them from the scene, one label per painted marking: the road
edge lines ("single white", solid), the line between the ego lane and each side lane ("single
white"/"single yellow" dashed or solid, or "double white"/"double yellow" as one curve at the centre
of the pair), the stop line ("single white", vertical) and the crosswalk ("crosswalk", vertical,
dashed: two labels, its near and its far edge). A dashed line is one curve over its whole extent,
gaps included, as BDD100K draws them. Ego-lane arrows are not lane markings and get none. Vertices
are the markings' centre lines, projected as painted and clipped to the image; a marking out of
frame gets no label, one hidden by a vehicle or the bonnet keeps its label.

The causes are at ``causes.causes_path(out, split)`` (:mod:`oia_lightning.data.causes`): for every
explanation that is on, the boxes and lane markings that make it true by the rules below
(:func:`reasons_for`), or ``null`` when it has no single cause. BDD-OIA has no such file.

Geometry is in metres and normalised image units, so one scene renders alike at any size:
a pinhole camera 1.4 m above a flat road, focal length ``FOCAL`` image widths, horizon at
``Scene.horizon`` of the height. ``Agent.z`` is the depth of an object's near end.

Label rules (decided only by :func:`labels_for`; "ahead" = in the ego lane, any depth;
"close" = depth <= ``NEAR`` m; "facing light" = a traffic light turned to the ego lane)

======================  ====================================================================
label                   set when
======================  ====================================================================
s_obstacle_car          a car, truck or bus ahead and close
s_obstacle_person       a pedestrian ahead and close
s_obstacle_rider        a rider (bicycle or motorcycle) ahead and close
s_obstacle_other        cones, a crate or a barrier ahead and close
s_traffic_light         a facing light is red
s_traffic_sign          a stop sign (its face, not its back) at depth <= ``STOP_SIGN_NEAR`` m
**S** (stop)            any ``s_*`` above holds
**F** (forward)         no ``s_*`` holds (so exactly one of F and S is set)
f_road_clear            F, and nothing at all ahead
f_follow_traffic        F, and a vehicle or rider ahead (then beyond ``NEAR``)
f_traffic_light_green   F, and a facing light is green
--- left (right mirrors it, with the right lane, line, arrow and turn) ---
left turn ahead         the ego lane has a left-turn arrow painted, or a facing green light
                        has a left arrow, or the nearest thing ahead is a car turning left
                        (angled to the left, left indicator lit)
left blocked            a left lane exists and anything (vehicle, rider, pedestrian,
                        obstacle) in it is close
**L** possible          not blocked, and (a left turn ahead, or a left lane whose line to the
                        ego lane is dashed)
l_on_turn_lane          L, and a left-turn arrow in the ego lane
l_front_car_turning     L, and the nearest thing ahead is a car turning left
l_traffic_light_allows  L, and a facing green light with a left arrow
no_l_obstacle           left blocked (so not L)
no_l_lane               not L, no left turn ahead and no left lane
no_l_solid_line         not L, no left turn ahead, and the line to the left lane is solid or
                        double
======================  ====================================================================

So L is possible iff no ``no_l_*`` reason holds; an ``l_*`` reason only comes with L.

Quirks of the release mirrored here (the reader handles both): about ``CONFUSE_RATE`` of the
images carry the confuse bit (the reader drops them by default); the train image at position
``ALL_ZERO_INDEX`` has an all-zero action row (its reasons are kept). The annotation list is
shuffled against the image list (join by ``id``) and the reasons are sorted by file name
(join by ``file_name``); neither is ever in image order.
Images are deterministic for a seed: image ``i`` of a split is drawn from
``numpy.random.default_rng([seed, split number, i])`` (:func:`sample_image`), so it does not
depend on the other splits' sizes.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from oia_lightning.data.bdd_oia import ACTIONS_FILE, REASONS_FILE, SPLITS
from oia_lightning.data.causes import cause_entries, causes_path
from oia_lightning.data.lanes import LANE_CATEGORIES, lane_labels_path
from oia_lightning.labels import DETECTION_CLASSES, EXPLANATION_KEYS, NUM_ACTIONS

__all__ = [
    "Agent",
    "Box",
    "Light",
    "Road",
    "Scene",
    "SideLane",
    "Sign",
    "SyntheticImage",
    "check_scene",
    "detection_labels_path",
    "generate",
    "labels_for",
    "lane_markings",
    "render",
    "sample_image",
    "sample_scene",
]

IMAGE_DIR = "data"
DETECTION_FILE = "labels/det_20/det_{split}.json"

NEAR = 18.0  # metres: an object at most this deep is "close" (a stop reason, or blocks a lane)
STOP_SIGN_NEAR = 25.0  # metres: a stop sign up to here asks to stop
CAMERA_HEIGHT = 1.4  # metres above the road
FOCAL = 0.9  # focal length in image widths (about 58 degrees across)
CONFUSE_RATE = 0.015
ALL_ZERO_INDEX = 7
JPEG_QUALITY = 90

# Regions an agent can be in: the three lanes and the two sidewalks.
EGO, LEFT, RIGHT, LEFT_SIDEWALK, RIGHT_SIDEWALK = "ego", "left", "right", "left_sidewalk", "right_sidewalk"
REGIONS = (EGO, LEFT, RIGHT, LEFT_SIDEWALK, RIGHT_SIDEWALK)

VEHICLES = ("car", "truck", "bus")
RIDERS = ("bicycle", "motorcycle")  # a person riding one
PEDESTRIAN = "pedestrian"
OBSTACLES = ("cones", "crate", "barrier")  # "obstacle: others"; no BDD100K class
AGENT_KINDS = VEHICLES + RIDERS + (PEDESTRIAN,) + OBSTACLES
# The BDD100K classes the boxes use; checked against the schema so a renamed class fails loudly.
BOX_CATEGORIES = (*VEHICLES, *RIDERS, PEDESTRIAN, "rider", "traffic light", "traffic sign")
if not set(BOX_CATEGORIES) <= set(DETECTION_CLASSES):
    raise ImportError(f"box categories {set(BOX_CATEGORIES) - set(DETECTION_CLASSES)} not in labels.DETECTION_CLASSES")
SIGN_KINDS = ("stop", "stop_back", "speed", "warning", "no_parking", "info")
LINE_KINDS = ("dashed", "solid", "double")

_SIDEWALK_WIDTH = 3.0
_CURB = 0.3


def detection_labels_path(root: str | os.PathLike[str], split: str) -> Path:
    """Where :func:`generate` writes the BDD100K-format detection boxes of ``split``."""
    return Path(root) / DETECTION_FILE.format(split=split)


# --- What a scene is --------------------------------------------------------------------


@dataclass(frozen=True)
class SideLane:
    """A lane next to the ego lane, and the marking between the two."""

    line: str = "dashed"  # one of LINE_KINDS; only "dashed" may be crossed
    colour: str = "white"  # "white" | "yellow"
    oncoming: bool = False  # its traffic comes towards the camera


@dataclass(frozen=True)
class Road:
    lane_width: float = 3.5
    left: SideLane | None = None
    right: SideLane | None = None
    arrow: str | None = None  # painted in the ego lane: "left" / "right" (turn lanes) or "straight"
    edge_lines: bool = True  # solid white lines along the road edges
    stop_line: float | None = None  # depth of a stop line across the road, metres
    crosswalk: float | None = None  # depth of the near side of a zebra crossing, metres
    asphalt: int = 95  # grey level of the road


@dataclass(frozen=True)
class Agent:
    """A road user or obstacle. ``offset`` is metres right of its region's centre line."""

    kind: str  # one of AGENT_KINDS
    region: str = EGO  # one of REGIONS
    z: float = 12.0  # depth of the near end, metres
    offset: float = 0.0
    colour: tuple[int, int, int] = (200, 200, 200)  # body (vehicles), shirt (people)
    turning: str | None = None  # cars: "left" / "right" (angled, indicator lit)
    oncoming: bool = False  # vehicles: faces the camera (its near end is its front)
    pose: float = 0.5  # 0..1: gait, build, view angle (drawing only)


@dataclass(frozen=True)
class Sign:
    kind: str  # one of SIGN_KINDS; "stop_back" is a stop sign seen from behind
    side: str = "right"  # "left" / "right" sidewalk
    z: float = 15.0
    height: float = 2.4  # centre of the face above the road, metres


@dataclass(frozen=True)
class Light:
    """A traffic light head hung over the road at lateral ``x`` (metres; 0 = ego lane centre)."""

    state: str = "red"  # "red" | "green" | "none" (dark)
    arrow: str | None = None  # green lights: a lit "left" / "right" arrow beside the green lamp
    x: float = 0.0
    z: float = 20.0
    facing: bool = True  # False: a cross-street light seen edge-on, no lamp visible


@dataclass(frozen=True)
class Scene:
    """Everything that decides what is drawn and how it is labelled."""

    road: Road = field(default_factory=Road)
    agents: tuple[Agent, ...] = ()
    signs: tuple[Sign, ...] = ()
    lights: tuple[Light, ...] = ()
    time_of_day: str = "day"  # "day" | "overcast" | "dusk" | "night"
    brightness: float = 1.0  # multiplies lit surfaces (not lamps)
    tint: tuple[float, float, float] = (1.0, 1.0, 1.0)  # white balance, RGB gains
    horizon: float = 0.45  # fraction of the height
    vanishing_shift: float = 0.0  # fraction of the width the vanishing point sits right of centre
    camera_offset: float = 0.0  # metres the camera sits right of the ego lane centre
    surroundings: str = "city"  # "city" (buildings) | "suburb" (trees) | "open" (fields)
    hood: bool = False  # the ego car's bonnet at the bottom of the frame
    noise: float = 2.0  # sensor noise, grey levels (standard deviation)
    detail_seed: int = 0  # buildings, trees, dash phase, noise: drawing only, never labels


@dataclass(frozen=True)
class Box:
    """A detection box in pixels. ``category`` is a DETECTION_CLASSES name, or None (no class)."""

    category: str | None
    x1: float
    y1: float
    x2: float
    y2: float
    source: str  # what drew it: "agent:<i>", "sign:<i>", "light:<i>" (index into the Scene)
    light_colour: str = "none"  # BDD100K trafficLightColor
    occluded: bool = False
    truncated: bool = False

    @property
    def width(self) -> float:
        return self.x2 - self.x1

    @property
    def height(self) -> float:
        return self.y2 - self.y1


# --- Labels -----------------------------------------------------------------------------

_STOP_KEY = {**{k: "s_obstacle_car" for k in VEHICLES}, **{k: "s_obstacle_rider" for k in RIDERS},
             PEDESTRIAN: "s_obstacle_person", **{k: "s_obstacle_other" for k in OBSTACLES}}


def region_x(road: Road, region: str, offset: float = 0.0) -> float:
    """Lateral position (metres, right of the ego lane centre) of a point in ``region``."""
    w = road.lane_width
    left_edge, right_edge = road_edges(road)
    centre = {
        EGO: 0.0,
        LEFT: -w,
        RIGHT: w,
        LEFT_SIDEWALK: left_edge - _CURB - _SIDEWALK_WIDTH / 2,
        RIGHT_SIDEWALK: right_edge + _CURB + _SIDEWALK_WIDTH / 2,
    }[region]
    return centre + offset


def road_edges(road: Road) -> tuple[float, float]:
    """Lateral positions of the left and right road edges, metres."""
    w = road.lane_width
    return -w / 2 - (w if road.left else 0.0), w / 2 + (w if road.right else 0.0)


def check_scene(scene: Scene) -> None:
    """Raise ValueError if ``scene`` names an unknown kind or puts an agent in a missing lane."""
    lanes = {LEFT: scene.road.left, RIGHT: scene.road.right}
    for i, agent in enumerate(scene.agents):
        if agent.kind not in AGENT_KINDS:
            raise ValueError(f"agents[{i}]: unknown kind {agent.kind!r}, expected one of {AGENT_KINDS}")
        if agent.region not in REGIONS:
            raise ValueError(f"agents[{i}]: unknown region {agent.region!r}, expected one of {REGIONS}")
        if agent.region in lanes and lanes[agent.region] is None:
            raise ValueError(f"agents[{i}]: a {agent.kind} in the {agent.region} lane, but the road has none")
    for i, sign in enumerate(scene.signs):
        if sign.kind not in SIGN_KINDS:
            raise ValueError(f"signs[{i}]: unknown kind {sign.kind!r}, expected one of {SIGN_KINDS}")
    for line in (lane.line for lane in lanes.values() if lane is not None):
        if line not in LINE_KINDS:
            raise ValueError(f"unknown lane line {line!r}, expected one of {LINE_KINDS}")


def _decide(scene: Scene) -> tuple[tuple[int, ...], dict[str, tuple[str, ...]]]:
    """The explanations that hold for ``scene`` (the rules in the module docstring), each with what
    makes it hold: the sources of the drawn things (``"agent:<i>"``, ``"light:<i>"``, ``"sign:<i>"``,
    indices into the scene, as :class:`Box` names them) or the lane line (``"line:left"``,
    ``"line:right"``: the marking between the ego lane and that side's lane). An empty tuple: the
    explanation has no single cause (an absence, as "the road is clear" or "no lane on the left",
    or the painted turn arrow, which has no label). Keys in ``EXPLANATION_KEYS`` order. Returns
    the actions too (4 ints in ``labels.ACTIONS`` order), which the same rules decide.
    """
    check_scene(scene)
    reasons: dict[str, tuple[str, ...]] = {}
    ahead = sorted(((i, a) for i, a in enumerate(scene.agents) if a.region == EGO), key=lambda t: t[1].z)
    facing = [(i, light) for i, light in enumerate(scene.lights) if light.facing]

    def add(key: str, sources: list[str]) -> None:
        reasons[key] = tuple(dict.fromkeys(reasons.get(key, ()) + tuple(sources)))

    for i, agent in ahead:
        if agent.z <= NEAR:
            add(_STOP_KEY[agent.kind], [f"agent:{i}"])
    red = [f"light:{i}" for i, light in facing if light.state == "red"]
    if red:
        add("s_traffic_light", red)
    stop_signs = [f"sign:{i}" for i, sign in enumerate(scene.signs) if sign.kind == "stop" and sign.z <= STOP_SIGN_NEAR]
    if stop_signs:
        add("s_traffic_sign", stop_signs)
    stop = bool(reasons)
    forward = not stop
    if forward:
        if not ahead:
            add("f_road_clear", [])
        traffic = [f"agent:{i}" for i, a in ahead if a.kind in VEHICLES + RIDERS]
        if traffic:
            add("f_follow_traffic", traffic)
        green = [f"light:{i}" for i, light in facing if light.state == "green"]
        if green:
            add("f_traffic_light_green", green)

    front = ahead[0] if ahead else None
    possible = {}
    for side, lane in (("left", scene.road.left), ("right", scene.road.right)):
        s = side[0]
        blockers = [f"agent:{i}" for i, a in enumerate(scene.agents) if a.region == side and a.z <= NEAR]
        blocked = lane is not None and bool(blockers)
        on_turn_lane = scene.road.arrow == side
        allowing = [f"light:{i}" for i, light in facing if light.state == "green" and light.arrow == side]
        front_turning = front is not None and front[1].kind == "car" and front[1].turning == side
        turn_ahead = on_turn_lane or bool(allowing) or front_turning
        possible[side] = not blocked and (turn_ahead or (lane is not None and lane.line == "dashed"))
        if possible[side]:
            if on_turn_lane:
                add(f"{s}_on_turn_lane", [])
            if front_turning:
                add(f"{s}_front_car_turning", [f"agent:{front[0]}"])
            if allowing:
                add(f"{s}_traffic_light_allows", allowing)
        else:
            if blocked:
                add(f"no_{s}_obstacle", blockers)
            if not turn_ahead:
                if lane is None:
                    add(f"no_{s}_lane", [])
                else:
                    add(f"no_{s}_solid_line", [f"line:{side}"])
    actions = (int(forward), int(stop), int(possible["left"]), int(possible["right"]))
    return actions, {key: reasons[key] for key in EXPLANATION_KEYS if key in reasons}


def reasons_for(scene: Scene) -> dict[str, tuple[str, ...]]:
    """The explanations that hold for ``scene``, each with the sources that make it hold (see
    :func:`_decide`; an empty tuple: no single cause)."""
    return _decide(scene)[1]


def labels_for(scene: Scene) -> tuple[tuple[int, ...], tuple[int, ...]]:
    """The scene's labels by the rules in the module docstring (decided by :func:`_decide`).

    Returns ``(actions, explanations)``: 4 ints in ``labels.ACTIONS`` order and 21 in
    ``labels.EXPLANATIONS`` order.
    """
    actions, reasons = _decide(scene)
    explanations = tuple(int(key in reasons) for key in EXPLANATION_KEYS)
    return actions, explanations


# --- Sampling ---------------------------------------------------------------------------

_CAR_COLOURS = (  # (colour, weight): red is common on purpose, it must not mean "stop"
    ((190, 28, 30), 0.13), ((120, 18, 24), 0.04), ((228, 228, 225), 0.17), ((25, 25, 28), 0.14),
    ((160, 164, 170), 0.14), ((105, 108, 112), 0.1), ((38, 68, 150), 0.1), ((30, 78, 52), 0.05),
    ((222, 178, 40), 0.05), ((200, 195, 175), 0.05), ((90, 40, 110), 0.03),
)
_BUS_COLOURS = ((222, 178, 40), (230, 230, 228), (40, 80, 160), (185, 30, 32), (40, 120, 70))
_TRUCK_COLOURS = ((235, 235, 232), (150, 155, 160), (40, 70, 140), (180, 32, 30), (230, 200, 60))
_SHIRT_COLOURS = ((200, 30, 35), (30, 60, 150), (240, 240, 235), (30, 30, 30), (60, 130, 60),
                  (230, 180, 40), (130, 130, 130), (150, 60, 130), (230, 110, 40), (90, 150, 200))


def _pick(rng: np.random.Generator, items: Sequence, p: Sequence[float] | None = None):
    if p is not None:
        p = np.asarray(p, dtype=float) / np.sum(p)
    return items[int(rng.choice(len(items), p=p))]


def _car_colour(rng: np.random.Generator) -> tuple[int, int, int]:
    colours, weights = zip(*_CAR_COLOURS, strict=True)
    return _pick(rng, colours, weights)


def _vehicle(rng: np.random.Generator, region: str, z: float, *, oncoming: bool = False,
             kinds: Sequence[str] = VEHICLES, p: Sequence[float] = (0.78, 0.12, 0.1)) -> Agent:
    kind = _pick(rng, kinds, p)
    colour = {"car": _car_colour(rng), "truck": _pick(rng, _TRUCK_COLOURS), "bus": _pick(rng, _BUS_COLOURS)}[kind]
    return Agent(kind, region, z, float(rng.uniform(-0.3, 0.3)), colour, oncoming=oncoming, pose=float(rng.random()))


def _person(rng: np.random.Generator, region: str, z: float, offset: float) -> Agent:
    return Agent(PEDESTRIAN, region, z, offset, _pick(rng, _SHIRT_COLOURS), pose=float(rng.random()))


def _rider(rng: np.random.Generator, region: str, z: float, *, crossing: bool) -> Agent:
    kind = _pick(rng, RIDERS, (0.55, 0.45))
    # pose < 0.5: seen from behind (foreshortened); >= 0.5: crossing, seen from the side.
    pose = float(rng.uniform(0.5, 1.0) if crossing else rng.uniform(0.0, 0.5))
    return Agent(kind, region, z, float(rng.uniform(-0.4, 0.4)), _pick(rng, _SHIRT_COLOURS), pose=pose)


def _obstacle(rng: np.random.Generator, region: str, z: float) -> Agent:
    kind = _pick(rng, OBSTACLES, (0.45, 0.25, 0.3))
    colour = {"cones": (240, 110, 20), "crate": _pick(rng, ((140, 100, 60), (120, 120, 115), (70, 90, 120))),
              "barrier": _pick(rng, ((215, 30, 30), (235, 190, 30), (240, 120, 20)))}[kind]
    return Agent(kind, region, z, float(rng.uniform(-0.5, 0.5)), colour, pose=float(rng.random()))


def _min_visible_z(x: float, camera_offset: float, half_width: float) -> float:
    """The depth from which something ``half_width`` wide at lateral ``x`` is fully in frame."""
    # |x - cam| * FOCAL / z < 0.47 (half the width, less the largest vanishing shift)
    return (abs(x - camera_offset) + half_width) * FOCAL / 0.47 + 0.5


def _side_lane(rng: np.random.Generator, side: str) -> SideLane | None:
    if rng.random() >= 0.6:
        return None
    oncoming = side == "left" and rng.random() < 0.3
    if oncoming:
        line = _pick(rng, LINE_KINDS, (0.3, 0.15, 0.55))
        colour = "yellow" if rng.random() < 0.85 else "white"
    else:
        line = _pick(rng, LINE_KINDS, (0.64, 0.3, 0.06))
        colour = "white" if rng.random() < 0.85 else "yellow"
    return SideLane(line, colour, oncoming)


def sample_scene(rng: np.random.Generator) -> Scene:
    """A random scene. Frequencies aim at the spirit of the real data: F and S common, L and R
    possible in about a third of the scenes, riders and other obstacles a few per cent."""
    time_of_day = _pick(rng, ("day", "overcast", "dusk", "night"), (0.55, 0.15, 0.15, 0.15))
    lo, hi = {"day": (0.85, 1.15), "overcast": (0.7, 0.95), "dusk": (0.55, 0.8), "night": (0.3, 0.45)}[time_of_day]
    brightness = float(rng.uniform(lo, hi))
    warm = {"day": (1.0, 1.0, 1.0), "overcast": (0.98, 1.0, 1.03), "dusk": (1.1, 0.95, 0.82),
            "night": (0.92, 0.96, 1.12)}[time_of_day]
    tint = tuple(float(w * g) for w, g in zip(warm, 1 + rng.normal(0, 0.035, 3), strict=True))
    camera_offset = float(rng.uniform(-0.35, 0.35))

    left, right = _side_lane(rng, "left"), _side_lane(rng, "right")
    u = rng.random()
    arrow = "left" if u < 0.09 else "right" if u < 0.18 else "straight" if u < 0.26 else None
    road = Road(lane_width=float(rng.uniform(3.2, 3.8)), left=left, right=right, arrow=arrow,
                edge_lines=bool(rng.random() < 0.75), asphalt=int(rng.integers(70, 120)))
    agents: list[Agent] = []

    # What is ahead in the ego lane (at most one thing).
    u = rng.random()
    if u < 0.20:
        agents.append(_vehicle(rng, EGO, float(rng.uniform(24, 38))))
    elif u < 0.37:
        agents.append(_vehicle(rng, EGO, float(rng.uniform(6, 15))))
    elif u < 0.44:
        agents.append(_person(rng, EGO, float(rng.uniform(6, 13)), float(rng.uniform(-1.2, 1.2))))
    elif u < 0.48:  # (no riders far ahead: too thin to see at 224x384)
        agents.append(_rider(rng, EGO, float(rng.uniform(6, 13)), crossing=rng.random() < 0.4))
    elif u < 0.52:
        agents.append(_obstacle(rng, EGO, float(rng.uniform(6, 13))))
    if agents and agents[0].kind == "car":
        v = rng.random()
        turning = "left" if v < 0.13 else "right" if v < 0.26 else None
        agents[0] = replace(agents[0], turning=turning)

    # The side lanes: maybe something close (blocking), maybe traffic further away.
    for side, lane in ((LEFT, left), (RIGHT, right)):
        if lane is None:
            continue
        if rng.random() < 0.28:
            z = float(rng.uniform(8, 16))
            v = rng.random()
            if v < 0.9:
                agents.append(_vehicle(rng, side, z, oncoming=lane.oncoming))
            elif v < 0.95:
                agents.append(_rider(rng, side, z, crossing=False))
            else:
                agents.append(_person(rng, side, z, float(rng.uniform(-1.0, 1.0))))
        z = float(rng.uniform(24, 34))
        for _ in range(int(rng.integers(0, 3))):
            agents.append(_vehicle(rng, side, z, oncoming=lane.oncoming))
            z += float(rng.uniform(10, 22))

    # Pedestrians on the sidewalks: people near the road who are not in the way.
    for side in (LEFT_SIDEWALK, RIGHT_SIDEWALK):
        for _ in range(min(3, int(rng.poisson(0.8)))):
            offset = float(rng.uniform(-1.1, 1.1))
            zmin = max(7.0, _min_visible_z(region_x(road, side, offset), camera_offset, 0.35))
            agents.append(_person(rng, side, float(rng.uniform(zmin, max(zmin + 1, 40))), offset))

    # Traffic lights over the road, all heads facing the ego lane showing one state.
    lights: list[Light] = []
    u = rng.random()
    state, light_arrow = (None, None) if u < 0.45 else ("red", None) if u < 0.67 else \
        ("green", None) if u < 0.86 else ("green", "left") if u < 0.93 else ("green", "right")
    left_edge, right_edge = road_edges(road)
    if state is not None:
        z = float(rng.uniform(18, 26))
        lights.append(Light(state, light_arrow, float(rng.uniform(-0.5, 0.5)), z))
        others = [x for x in (-road.lane_width, road.lane_width) if left_edge < x < right_edge]
        if others and rng.random() < 0.5:
            lights.append(Light(state, light_arrow, _pick(rng, others) + float(rng.uniform(-0.3, 0.3)), z))
    if rng.random() < 0.2:  # a cross-street light seen edge-on
        lights.append(Light("none", None, float(rng.uniform(left_edge, right_edge)), float(rng.uniform(24, 40)),
                            facing=False))

    signs: list[Sign] = []
    if rng.random() < 0.07:
        side = "right" if rng.random() < 0.8 else "left"
        signs.append(Sign("stop", side, float(rng.uniform(10, 22)), float(rng.uniform(2.1, 2.7))))
    for _ in range(min(3, int(rng.poisson(0.9)))):
        kind = _pick(rng, SIGN_KINDS[1:], (0.2, 0.25, 0.2, 0.15, 0.2))
        signs.append(Sign(kind, _pick(rng, ("left", "right")), float(rng.uniform(9, 45)),
                          float(rng.uniform(2.0, 3.0))))
    signs = [s for s in signs if s.z >= _min_visible_z(
        (left_edge - 0.8) if s.side == "left" else (right_edge + 0.8), camera_offset, 0.6)]

    stops = [x.z for x in lights if x.facing] + [s.z for s in signs if s.kind == "stop"]
    stop_line = crosswalk = None
    if stops and rng.random() < 0.7:
        stop_line = min(stops) - float(rng.uniform(4, 6))
        if rng.random() < 0.5:
            crosswalk = stop_line + 1.0
    elif rng.random() < 0.08:
        crosswalk = float(rng.uniform(10, 25))
    road = replace(road, stop_line=stop_line, crosswalk=crosswalk)

    return Scene(
        road=road,
        agents=tuple(agents),
        signs=tuple(signs),
        lights=tuple(lights),
        time_of_day=time_of_day,
        surroundings=_pick(rng, ("city", "suburb", "open"), (0.55, 0.3, 0.15)),
        brightness=brightness,
        tint=tint,
        horizon=float(rng.uniform(0.42, 0.5)),
        vanishing_shift=float(rng.uniform(-0.03, 0.03)),
        camera_offset=camera_offset,
        hood=bool(rng.random() < 0.35),
        noise=float(rng.uniform(1.5, 4.0)),
        detail_seed=int(rng.integers(0, 2**31 - 1)),
    )


# --- Drawing ----------------------------------------------------------------------------

Colour = tuple[float, float, float]
Point = tuple[float, float, float]  # world (X right, Y up, Z ahead), metres
_SHIFT = 4  # fixed-point bits for cv2 polygons: sub-pixel edges at any size

_SKY = {  # (top, horizon)
    "day": ((68, 128, 210), (172, 200, 235)),
    "overcast": ((150, 155, 165), (198, 200, 206)),
    "dusk": ((58, 66, 125), (238, 150, 92)),
    "night": ((8, 10, 22), (34, 34, 52)),
}
_GLASS = (38, 46, 56)
_TYRE = (24, 24, 26)
_RED_LAMP, _AMBER_LAMP, _GREEN_LAMP = (255, 42, 30), (255, 168, 20), (60, 255, 140)


class _Painter:
    """Projects world points and fills shapes on one RGB image, lit for the scene."""

    def __init__(self, scene: Scene, height: int, width: int):
        self.scene = scene
        self.h, self.w = height, width
        self.f = FOCAL * width
        self.cx = width * (0.5 + scene.vanishing_shift)
        self.cy = height * scene.horizon
        self.cam_x = scene.camera_offset
        self.gain = np.asarray(scene.tint) * scene.brightness
        self.night = scene.time_of_day == "night"
        self.img = np.zeros((height, width, 3), np.uint8)

    # colours
    def lit(self, rgb: Sequence[float], shade: float = 1.0) -> Colour:
        """A surface colour under the scene's light."""
        c = np.clip(np.asarray(rgb, dtype=float) * self.gain * shade, 0, 255)
        return (float(c[0]), float(c[1]), float(c[2]))

    @staticmethod
    def lamp(rgb: Sequence[float]) -> Colour:
        """A light source: as bright at night as by day."""
        return (float(rgb[0]), float(rgb[1]), float(rgb[2]))

    # geometry
    def uv(self, p: Point) -> tuple[float, float]:
        x, y, z = p
        return self.cx + self.f * (x - self.cam_x) / z, self.cy - self.f * (y - CAMERA_HEIGHT) / z

    def scale(self, z: float) -> float:
        """Pixels per metre at depth ``z``."""
        return self.f / z

    def fill(self, pts: Sequence[tuple[float, float]], colour: Colour) -> None:
        a = np.round(np.asarray(pts, dtype=np.float64) * (1 << _SHIFT)).astype(np.int32)
        cv2.fillPoly(self.img, [a], colour, cv2.LINE_AA, _SHIFT)

    def fill3d(self, pts: Sequence[Point], colour: Colour) -> list[tuple[float, float]]:
        uv = [self.uv(p) for p in pts]
        self.fill(uv, colour)
        return uv

    def ground(self, pts: Sequence[tuple[float, float]], colour: Colour) -> None:
        """A polygon on the road plane, given as (X, Z) points."""
        self.fill3d([(x, 0.0, z) for x, z in pts], colour)

    def disc(self, u: float, v: float, r: float, colour: Colour) -> None:
        s = 1 << _SHIFT
        cv2.circle(self.img, (round(u * s), round(v * s)), max(1, round(r * s)), colour, -1, cv2.LINE_AA, _SHIFT)

    def ellipse(self, u: float, v: float, ru: float, rv: float, colour: Colour, thickness: int = -1) -> None:
        s = 1 << _SHIFT
        cv2.ellipse(self.img, (round(u * s), round(v * s)), (max(1, round(ru * s)), max(1, round(rv * s))),
                    0, 0, 360, colour, thickness, cv2.LINE_AA, _SHIFT)

    def line(self, a: tuple[float, float], b: tuple[float, float], width_px: float, colour: Colour) -> None:
        """A thick segment as a polygon (cv2 line widths are whole pixels)."""
        (u0, v0), (u1, v1) = a, b
        du, dv = u1 - u0, v1 - v0
        n = math.hypot(du, dv) or 1.0
        nu, nv = -dv / n * width_px / 2, du / n * width_px / 2
        self.fill([(u0 + nu, v0 + nv), (u1 + nu, v1 + nv), (u1 - nu, v1 - nv), (u0 - nu, v0 - nv)], colour)


class _Billboard:
    """A flat figure standing at (x, z) facing the camera: draws in metres (dx right, dy up)."""

    def __init__(self, p: _Painter, x: float, z: float):
        self.p = p
        self.u0, self.v0 = p.uv((x, 0.0, z))
        self.s = p.scale(z)
        self.u_min = self.v_min = math.inf
        self.u_max = self.v_max = -math.inf

    def pt(self, dx: float, dy: float) -> tuple[float, float]:
        return self.u0 + dx * self.s, self.v0 - dy * self.s

    def _grow(self, pts: Sequence[tuple[float, float]]) -> None:
        for u, v in pts:
            self.u_min, self.u_max = min(self.u_min, u), max(self.u_max, u)
            self.v_min, self.v_max = min(self.v_min, v), max(self.v_max, v)

    def poly(self, pts: Sequence[tuple[float, float]], colour: Colour, *, box: bool = True) -> None:
        uv = [self.pt(dx, dy) for dx, dy in pts]
        self.p.fill(uv, colour)
        if box:
            self._grow(uv)

    def rect(self, x0: float, y0: float, x1: float, y1: float, colour: Colour, *, box: bool = True) -> None:
        self.poly([(x0, y0), (x1, y0), (x1, y1), (x0, y1)], colour, box=box)

    def disc(self, dx: float, dy: float, r: float, colour: Colour, *, box: bool = True) -> None:
        u, v = self.pt(dx, dy)
        self.p.disc(u, v, r * self.s, colour)
        if box:
            self._grow([(u - r * self.s, v - r * self.s), (u + r * self.s, v + r * self.s)])

    def seg(self, a: tuple[float, float], b: tuple[float, float], width: float, colour: Colour,
            *, box: bool = True) -> None:
        ua, ub = self.pt(*a), self.pt(*b)
        self.p.line(ua, ub, max(1.0, width * self.s), colour)
        if box:
            self._grow([ua, ub])

    def bounds(self) -> tuple[float, float, float, float]:
        return self.u_min, self.v_min, self.u_max, self.v_max


def _regular(n: int, r: float, cx: float, cy: float, phase: float) -> list[tuple[float, float]]:
    return [(cx + r * math.cos(phase + 2 * math.pi * k / n), cy + r * math.sin(phase + 2 * math.pi * k / n))
            for k in range(n)]


# Oriented boxes (vehicles, crates): faces as 4 world corners ordered (u0 v0, u1 v0, u1 v1, u0 v1),
# u across the face as seen from outside it, v upwards.


def _block(x: float, zc: float, yaw: float, w: float, length: float, y0: float, y1: float,
           lz0: float = 0.0) -> dict[str, tuple[list[Point], tuple[float, float, float]]]:
    """Faces (name -> (corners, outward normal)) of a box with footprint centre (x, zc + lz0 along heading).

    ``yaw`` turns the heading from +Z towards +X (negative: turned left).
    """
    c, s = math.cos(yaw), math.sin(yaw)

    def p(lx: float, lz: float, y: float) -> Point:
        lz += lz0
        return (x + lx * c + lz * s, y, zc - lx * s + lz * c)

    hw, hl = w / 2, length / 2
    return {
        "rear": ([p(-hw, -hl, y0), p(hw, -hl, y0), p(hw, -hl, y1), p(-hw, -hl, y1)], (-s, 0.0, -c)),
        "front": ([p(hw, hl, y0), p(-hw, hl, y0), p(-hw, hl, y1), p(hw, hl, y1)], (s, 0.0, c)),
        "left": ([p(-hw, hl, y0), p(-hw, -hl, y0), p(-hw, -hl, y1), p(-hw, hl, y1)], (-c, 0.0, s)),
        "right": ([p(hw, -hl, y0), p(hw, hl, y0), p(hw, hl, y1), p(hw, -hl, y1)], (c, 0.0, -s)),
        "top": ([p(-hw, -hl, y1), p(hw, -hl, y1), p(hw, hl, y1), p(-hw, hl, y1)], (0.0, 1.0, 0.0)),
    }


def _face_at(corners: list[Point], u0: float, u1: float, v0: float, v1: float) -> list[Point]:
    """The sub-rectangle [u0, u1] x [v0, v1] of a planar face, as world corners."""
    a, b, _, d = (np.asarray(q) for q in corners)

    def at(u: float, v: float) -> Point:
        q = a + (b - a) * u + (d - a) * v
        return (float(q[0]), float(q[1]), float(q[2]))

    return [at(u0, v0), at(u1, v0), at(u1, v1), at(u0, v1)]


_FACE_SHADE = {"rear": 1.0, "front": 1.0, "left": 0.78, "right": 0.78, "top": 1.12}


class _Solid:
    """Draws oriented boxes; keeps the pixel bounds of everything it drew."""

    def __init__(self, p: _Painter):
        self.p = p
        self.pts: list[tuple[float, float]] = []
        self.cam = (p.cam_x, CAMERA_HEIGHT, 0.0)

    def block(self, faces: dict, colour: Sequence[float],
              details: Callable[[str, list[Point]], None] | None = None) -> None:
        for name, (corners, n) in faces.items():
            centre = np.mean(np.asarray(corners), axis=0)
            to_cam = np.asarray(self.cam) - centre
            if float(np.dot(n, to_cam)) <= 1e-6:
                continue  # faces away from the camera
            self.pts += self.p.fill3d(corners, self.p.lit(colour, _FACE_SHADE[name]))
            if details is not None:
                details(name, corners)

    def patch(self, corners: list[Point], u0: float, u1: float, v0: float, v1: float, colour: Colour) -> None:
        self.p.fill3d(_face_at(corners, u0, u1, v0, v1), colour)

    def bounds(self) -> tuple[float, float, float, float]:
        a = np.asarray(self.pts)
        return float(a[:, 0].min()), float(a[:, 1].min()), float(a[:, 0].max()), float(a[:, 1].max())


def _shadow(p: _Painter, x: float, zc: float, yaw: float, w: float, length: float) -> None:
    faces = _block(x, zc, yaw, w + 0.3, length + 0.2, 0.0, 0.0)
    p.fill3d(faces["top"][0], p.lit((p.scene.road.asphalt,) * 3, 0.35))


def _vehicle_geometry(agent: Agent) -> tuple[float, float, float]:
    """(width, length, yaw) of a vehicle."""
    w, length = {"car": (1.8, 4.5), "truck": (2.45, 8.0), "bus": (2.55, 11.0)}[agent.kind]
    if agent.kind == "car":
        w += 0.12 * agent.pose - 0.05
    yaw = math.pi if agent.oncoming else 0.0
    if agent.turning == "left":
        yaw = -0.5
    elif agent.turning == "right":
        yaw = 0.5
    return w, length, yaw


def _draw_vehicle(p: _Painter, agent: Agent, x: float) -> tuple[float, float, float, float]:
    w, length, yaw = _vehicle_geometry(agent)
    oncoming = agent.oncoming
    zc = agent.z + length / 2 * abs(math.cos(yaw)) + w / 2 * abs(math.sin(yaw))
    _shadow(p, x, zc, yaw, w, length)
    solid = _Solid(p)
    brake = agent.region == EGO and agent.z <= NEAR and not oncoming
    tail = _RED_LAMP if (brake or p.night) else (170, 25, 25)
    lamp_side = {"left": (0.0, 0.24), "right": (0.76, 1.0)}

    def car_lights(name: str, f: list[Point], lo: float, hi: float) -> None:
        if name == "rear":
            for side, (u0, u1) in lamp_side.items():
                colour = _AMBER_LAMP if agent.turning == side else tail
                solid.patch(f, u0 + 0.03, u1 - 0.03, lo, hi, p.lamp(colour))
                if agent.turning == side:  # the lit indicator, with a glow seen from afar
                    u, v = p.uv(tuple(np.mean(np.asarray(_face_at(f, u0, u1, lo, hi)), axis=0)))
                    p.disc(u, v, max(0.0042 * p.w, 0.13 * p.scale(agent.z)), p.lamp(_AMBER_LAMP))
            solid.patch(f, 0.38, 0.62, 0.22, 0.45, p.lit((225, 225, 215)))  # number plate
        elif name == "front":
            head = (255, 250, 225) if p.night else (225, 225, 215)
            solid.patch(f, 0.04, 0.24, lo, hi, p.lamp(head))
            solid.patch(f, 0.76, 0.96, lo, hi, p.lamp(head))
            solid.patch(f, 0.3, 0.7, 0.3, 0.65, p.lit((40, 40, 42)))

    if agent.kind == "car":
        tall = 1.05 if agent.pose > 0.7 else 0.95  # SUVs and saloons
        top = tall + 0.55
        solid.block(_block(x, zc, yaw, w - 0.15, length - 0.3, 0.0, 0.45), _TYRE)
        solid.block(_block(x, zc, yaw, w, length, 0.3, tall), agent.colour,
                    lambda n, f: car_lights(n, f, 0.5, 0.85))
        cabin = _block(x, zc, yaw, w - 0.22, length * 0.52, tall, top, lz0=-0.15 * length)

        def glass(name: str, f: list[Point]) -> None:
            if name in ("rear", "front"):
                solid.patch(f, 0.08, 0.92, 0.08, 0.9, p.lit(_GLASS))
            elif name in ("left", "right"):
                solid.patch(f, 0.06, 0.94, 0.12, 0.88, p.lit(_GLASS, 0.9))

        solid.block(cabin, agent.colour, glass)
    elif agent.kind == "truck":
        solid.block(_block(x, zc, yaw, w - 0.2, length - 0.4, 0.0, 0.75), _TYRE)
        cargo = _block(x, zc, yaw, w, 5.8, 0.7, 3.4, lz0=-(length - 5.8) / 2)
        cab = _block(x, zc, yaw, w - 0.1, 2.0, 0.6, 2.9, lz0=(length - 2.0) / 2)

        def cargo_details(name: str, f: list[Point]) -> None:
            if name == "rear":
                solid.patch(f, 0.495, 0.505, 0.02, 0.98, p.lit((60, 60, 60)))
                solid.patch(f, 0.02, 0.14, 0.03, 0.1, p.lamp(tail))
                solid.patch(f, 0.86, 0.98, 0.03, 0.1, p.lamp(tail))

        def cab_details(name: str, f: list[Point]) -> None:
            if name == "front":
                solid.patch(f, 0.06, 0.94, 0.55, 0.92, p.lit(_GLASS))
                car_lights(name, f, 0.12, 0.25)
            elif name in ("left", "right"):
                solid.patch(f, 0.1, 0.6, 0.55, 0.9, p.lit(_GLASS, 0.9))

        parts = [(cargo, agent.colour, cargo_details), (cab, (200, 200, 200), cab_details)]
        if oncoming:  # the cab is the near end
            parts.reverse()
        for faces, colour, details in parts:
            solid.block(faces, colour, details)
    else:  # bus

        def bus_details(name: str, f: list[Point]) -> None:
            if name == "rear":
                solid.patch(f, 0.1, 0.9, 0.6, 0.9, p.lit(_GLASS))
                car_lights(name, f, 0.1, 0.22)
            elif name == "front":
                solid.patch(f, 0.05, 0.95, 0.42, 0.93, p.lit(_GLASS))
                car_lights(name, f, 0.1, 0.2)
            elif name in ("left", "right"):
                solid.patch(f, 0.04, 0.96, 0.5, 0.86, p.lit(_GLASS, 0.9))

        solid.block(_block(x, zc, yaw, w - 0.2, length - 0.6, 0.0, 0.4), _TYRE)
        solid.block(_block(x, zc, yaw, w, length, 0.35, 3.1), agent.colour, bus_details)
    return solid.bounds()


_TROUSERS = ((30, 35, 60), (25, 25, 28), (150, 130, 95), (90, 90, 95), (60, 70, 120))
_SKIN = ((240, 200, 170), (200, 150, 110), (140, 95, 65), (90, 60, 45))


def _draw_person(b: _Billboard, p: _Painter, colour: Sequence[float], pose: float, base: float = 0.0,
                 seated: bool = False) -> None:
    """A person standing at the billboard's foot (or seated at ``base`` metres, leaning forward)."""
    k = int(pose * 997)
    height = 1.58 + 0.3 * ((k * 7) % 10) / 10
    skin = p.lit(_SKIN[k % len(_SKIN)])
    trousers = p.lit(_TROUSERS[(k // 4) % len(_TROUSERS)])
    shirt = p.lit(colour)
    if seated:
        hip, shoulder = base + 0.1, base + 0.7
        b.seg((0.0, hip), (0.18, base - 0.45), 0.16, trousers)
        b.seg((0.0, hip), (-0.1, base - 0.5), 0.16, trousers)
        b.poly([(-0.24, hip), (0.22, hip), (0.25, shoulder), (-0.25, shoulder)], shirt)
        b.seg((0.2, shoulder - 0.05), (0.35, shoulder - 0.35), 0.1, shirt)
        b.seg((-0.2, shoulder - 0.05), (-0.3, shoulder - 0.35), 0.1, shirt)
        b.disc(0.02, shoulder + 0.14, 0.13, skin)
        if pose < 0.6 or base > 0.75:  # helmets (always on motorcycles)
            b.poly([(-0.15, shoulder + 0.16), (0.17, shoulder + 0.16), (0.12, shoulder + 0.3),
                    (-0.11, shoulder + 0.3)], p.lit((40, 40, 45) if k % 2 else (230, 230, 230)))
        return
    stride = 0.06 + 0.22 * (k % 13) / 12
    hip, shoulder = 0.52 * height, 0.81 * height
    b.poly([(-0.11, hip), (-0.01, hip), (-stride - 0.02, 0.0), (-stride - 0.15, 0.0)], trousers)
    b.poly([(0.01, hip), (0.11, hip), (stride + 0.13, 0.0), (stride, 0.0)], trousers)
    b.poly([(-0.2, hip - 0.05), (0.2, hip - 0.05), (0.24, shoulder), (-0.24, shoulder)], shirt)
    swing = 0.04 + 0.12 * ((k // 3) % 5) / 4
    b.seg((-0.23, shoulder - 0.03), (-0.3 - swing, hip - 0.02), 0.1, shirt)
    b.seg((0.23, shoulder - 0.03), (0.3 + swing, hip - 0.02), 0.1, shirt)
    b.disc(0.0, 0.91 * height, 0.115, skin)
    b.poly([(-0.12, 0.92 * height), (0.12, 0.92 * height), (0.09, 0.99 * height), (-0.09, 0.99 * height)],
           p.lit((40, 30, 25) if k % 3 else (150, 120, 70)))
    if k % 4 == 0:  # a bag
        b.rect(0.22, hip - 0.05, 0.42, hip + 0.2, p.lit((70, 50, 40)))


def _draw_rider(p: _Painter, agent: Agent, x: float) -> tuple[tuple, tuple]:
    """Returns the boxes (u0, v0, u1, v1) of the person and of the bicycle / motorcycle."""
    motor = agent.kind == "motorcycle"
    cf = 0.25 + 0.5 * agent.pose / 0.5 if agent.pose < 0.5 else 1.0  # how side-on it is seen
    r = 0.32 if motor else 0.34
    half = (1.4 if motor else 1.05) / 2 * cf
    z = agent.z + 0.6
    p.ellipse(*p.uv((x, 0.0, z)), (half + 0.3) * p.scale(z), 0.12 * p.scale(z), p.lit((0, 0, 0), 0.3))
    bike = _Billboard(p, x, z)
    tyre = p.lit(_TYRE)
    thick = max(1, round(0.07 * bike.s))
    for dx in (-half, half):
        u, v = bike.pt(dx, r)
        p.ellipse(u, v, max(0.07, r * cf) * bike.s, r * bike.s, tyre, thickness=thick)
        bike._grow([(u - max(0.07, r * cf) * bike.s, v - r * bike.s), (u + max(0.07, r * cf) * bike.s, v + r * bike.s)])
    frame = p.lit(agent.colour if not motor else (50, 50, 55))
    if motor:
        body = p.lit((max(agent.colour[0] - 60, 20), 40, 45))
        bike.poly([(-half * 0.8, r + 0.05), (half * 0.7, r + 0.1), (half * 0.6, r + 0.5), (-half * 0.6, r + 0.45)], body)
        bike.rect(-0.2, 0.85 * r, 0.2, r + 0.55, body)  # seen from behind the body is a block
        bike.seg((half, r), (half * 0.85, 1.05), 0.07, frame)
        bike.rect(-0.08, 0.55, 0.08, 0.68, p.lamp(_RED_LAMP if p.night else (180, 30, 30)))
    else:
        seat = (-half * 0.35, 0.85)
        bike.seg((-half, r), seat, 0.05, frame)
        bike.seg(seat, (half * 0.7, 0.95), 0.05, frame)
        bike.seg((half * 0.7, 0.95), (half, r), 0.05, frame)
        bike.seg((-half, r), (0.0, r), 0.05, frame)
        bike.seg((0.0, r), seat, 0.05, frame)
        bike.seg((-0.3 * cf - 0.15, 1.02), (0.3 * cf + 0.15, 1.02), 0.05, frame)
    person = _Billboard(p, x, z)
    _draw_person(person, p, agent.colour, agent.pose, base=0.95 if motor else 0.9, seated=True)
    return person.bounds(), bike.bounds()


def _draw_obstacle(p: _Painter, agent: Agent, x: float) -> tuple[float, float, float, float]:
    if agent.kind == "crate":
        solid = _Solid(p)
        yaw = (agent.pose - 0.5) * 0.8
        zc = agent.z + 0.5
        _shadow(p, x, zc, yaw, 1.1, 0.9)

        def slats(name: str, f: list[Point]) -> None:
            for v in (0.32, 0.66):
                solid.patch(f, 0.0, 1.0, v, v + 0.06, p.lit(agent.colour, 0.6))

        solid.block(_block(x, zc, yaw, 1.1, 0.9, 0.0, 0.85), agent.colour, slats)
        return solid.bounds()
    b = _Billboard(p, x, agent.z)
    if agent.kind == "cones":
        n = 2 + int(agent.pose * 2.99)
        for i in range(n):
            dx = (i - (n - 1) / 2) * 0.75
            b.rect(dx - 0.24, 0.0, dx + 0.24, 0.06, p.lit((30, 30, 30)))
            b.poly([(dx - 0.19, 0.06), (dx + 0.19, 0.06), (dx + 0.05, 0.78), (dx - 0.05, 0.78)], p.lit(agent.colour))
            for y0, y1 in ((0.28, 0.36), (0.5, 0.57)):
                wa, wb = 0.19 - 0.14 * y0 / 0.78, 0.19 - 0.14 * y1 / 0.78
                b.poly([(dx - wa, y0), (dx + wa, y0), (dx + wb, y1), (dx - wb, y1)], p.lit((240, 240, 240)))
        return b.bounds()
    # barrier: a striped board on two legs
    width = 1.7 + 0.4 * agent.pose
    leg = p.lit((150, 150, 150))
    for dx in (-width / 2 + 0.1, width / 2 - 0.1):
        b.seg((dx - 0.15, 0.0), (dx, 1.0), 0.07, leg)
        b.seg((dx + 0.15, 0.0), (dx, 1.0), 0.07, leg)
    b.rect(-width / 2, 0.62, width / 2, 1.0, p.lit((240, 240, 240)))
    stripe, step = 0.3, 0.6
    dx = -width / 2
    while dx < width / 2:
        x0, x1 = dx, min(dx + stripe, width / 2)
        b.poly([(x0, 0.62), (x1, 0.62), (min(x1 + 0.12, width / 2), 1.0), (min(x0 + 0.12, width / 2), 1.0)],
               p.lit(agent.colour))
        dx += step
    return b.bounds()


def _draw_sign(p: _Painter, sign: Sign, x: float) -> tuple[float, float, float, float]:
    """Draws the pole and face; returns the face's box."""
    b = _Billboard(p, x, sign.z)
    b.rect(-0.045, 0.0, 0.045, sign.height, p.lit((130, 130, 135)), box=False)
    face = _Billboard(p, x, sign.z)
    y = sign.height
    white, black = p.lit((235, 235, 235)), p.lit((25, 25, 25))
    red, blue = p.lit((200, 22, 28)), p.lit((25, 70, 170))
    if sign.kind == "stop":
        face.poly(_regular(8, 0.55, 0.0, y, math.pi / 8), white)
        face.poly(_regular(8, 0.5, 0.0, y, math.pi / 8), red)
        face.rect(-0.36, y - 0.1, 0.36, y + 0.1, white, box=False)
        for dx in (-0.18, 0.0, 0.18):
            face.rect(dx - 0.02, y - 0.1, dx + 0.02, y + 0.1, red, box=False)
    elif sign.kind == "stop_back":
        face.poly(_regular(8, 0.55, 0.0, y, math.pi / 8), p.lit((150, 152, 150)))
        face.rect(-0.05, y - 0.3, 0.05, y + 0.3, p.lit((110, 110, 110)), box=False)
    elif sign.kind == "speed":
        face.disc(0.0, y, 0.46, red)
        face.disc(0.0, y, 0.36, white, box=False)
        face.rect(-0.17, y - 0.15, -0.03, y + 0.15, black, box=False)
        face.rect(0.03, y - 0.15, 0.17, y + 0.15, black, box=False)
        face.rect(0.07, y - 0.09, 0.13, y + 0.09, white, box=False)
    elif sign.kind == "warning":
        face.poly([(-0.55, y - 0.4), (0.55, y - 0.4), (0.0, y + 0.55)], red)
        face.poly([(-0.38, y - 0.3), (0.38, y - 0.3), (0.0, y + 0.36)], white, box=False)
        face.rect(-0.04, y - 0.1, 0.04, y + 0.18, black, box=False)
        face.rect(-0.04, y - 0.22, 0.04, y - 0.15, black, box=False)
    elif sign.kind == "no_parking":
        face.disc(0.0, y, 0.45, red)
        face.disc(0.0, y, 0.36, blue, box=False)
        face.poly([(-0.3, y + 0.22), (-0.22, y + 0.3), (0.3, y - 0.22), (0.22, y - 0.3)], red, box=False)
    else:  # info: a blue panel with an arrow
        face.rect(-0.55, y - 0.38, 0.55, y + 0.38, blue)
        face.rect(-0.35, y - 0.07, 0.15, y + 0.07, white, box=False)
        face.poly([(0.1, y - 0.22), (0.4, y), (0.1, y + 0.22)], white, box=False)
    return face.bounds()


_HOUSING = (1.0, 2.4)  # traffic light head, metres (generous, so it is visible at 224x384)
_LIGHT_TOP = 5.9  # metres above the road


def _draw_light(p: _Painter, light: Light) -> tuple[float, float, float, float]:
    b = _Billboard(p, light.x, light.z)
    dark = p.lit((28, 30, 30))
    top, (w, h) = _LIGHT_TOP, _HOUSING
    if not light.facing:  # edge-on: a thin housing with its visors sticking out
        b.rect(-0.18, top - h, 0.18, top, dark)
        for k in range(3):
            yk = top - 0.4 - k * 0.8
            b.poly([(0.18, yk + 0.25), (0.42, yk + 0.3), (0.42, yk + 0.22), (0.18, yk - 0.2)], dark)
        return b.bounds()
    b.rect(-w / 2 - 0.08, top - h - 0.08, w / 2 + 0.08, top + 0.08, p.lit((20, 20, 20)))
    b.rect(-w / 2, top - h, w / 2, top, dark)
    r = 0.34
    lamps = (("red", _RED_LAMP), ("amber", _AMBER_LAMP), ("green", _GREEN_LAMP))
    for k, (name, colour) in enumerate(lamps):
        yk = top - 0.4 - k * 0.8
        if name == light.state:
            b.disc(0.0, yk, r * (1.6 if p.night else 1.25), p.lamp(tuple(c * 0.55 for c in colour)), box=False)
            b.disc(0.0, yk, r, p.lamp(colour))
        else:
            b.disc(0.0, yk, r, p.lit((48, 50, 50)))
    if light.arrow is not None:
        sign = -1.0 if light.arrow == "left" else 1.0
        cx, cy = sign * (w / 2 + 0.5), top - 2.0
        b.rect(cx - 0.45, cy - 0.45, cx + 0.45, cy + 0.45, dark)
        lit = p.lamp(_GREEN_LAMP) if light.state == "green" else p.lit((40, 60, 45))
        b.poly([(cx - sign * 0.3, cy - 0.08), (cx + sign * 0.05, cy - 0.08), (cx + sign * 0.05, cy - 0.25),
                (cx + sign * 0.35, cy), (cx + sign * 0.05, cy + 0.25), (cx + sign * 0.05, cy + 0.08),
                (cx - sign * 0.3, cy + 0.08)], lit)
    return b.bounds()


def _draw_mast(p: _Painter, lights: Sequence[Light], right_edge: float) -> None:
    """The pole at the right road edge and the arm the facing heads hang from."""
    grey = p.lit((95, 98, 100))
    z = lights[0].z
    pole = right_edge + 0.6
    b = _Billboard(p, pole, z)
    b.rect(-0.13, 0.0, 0.13, _LIGHT_TOP + 0.45, grey, box=False)
    a = p.uv((min(light.x for light in lights) - 0.6, _LIGHT_TOP + 0.3, z))
    c = p.uv((pole, _LIGHT_TOP + 0.3, z))
    p.line(a, c, max(1.0, 0.14 * p.scale(z)), grey)


def _draw_background(p: _Painter, rng: np.random.Generator) -> None:
    """Sky, terrain, skyline, buildings or trees: decoration that never decides a label."""
    scene, road = p.scene, p.scene.road
    h, w, cy = p.h, p.w, p.cy
    top, low = (np.asarray(c, float) * (1 + rng.normal(0, 0.05, 3)) for c in _SKY[scene.time_of_day])
    horizon_row = max(1, min(h, math.ceil(cy)))
    t = np.linspace(0.0, 1.0, horizon_row)[:, None] ** 1.3
    p.img[:horizon_row] = np.clip(top * (1 - t) + low * t, 0, 255).astype(np.uint8)[:, None, :]
    terrain = _pick(rng, ((78, 112, 52), (128, 118, 88), (138, 138, 132), (96, 104, 70)))
    p.img[horizon_row:] = np.asarray(p.lit(terrain), np.uint8)

    # distant skyline
    u = -w * 0.05
    haze = np.asarray(low) * 0.75 + 25
    while u < w * 1.05:
        bw = w * rng.uniform(0.03, 0.09)
        bh = h * rng.uniform(0.0, 0.07)
        shade = haze * rng.uniform(0.7, 0.95)
        p.fill([(u, cy + 1), (u + bw, cy + 1), (u + bw, cy - bh), (u, cy - bh)], tuple(float(c) for c in shade))
        u += bw

    left_edge, right_edge = road_edges(road)
    style = scene.surroundings
    walk = p.lit((150, 148, 142) if style != "open" else (120, 110, 90))
    curb = p.lit((185, 185, 180))
    for sign in (-1.0, 1.0):
        edge = left_edge if sign < 0 else right_edge
        outer = edge + sign * (_CURB + _SIDEWALK_WIDTH)
        p.ground([(edge, 1.0), (outer, 1.0), (outer, 400.0), (edge, 400.0)], walk)
        p.ground([(edge, 1.0), (edge + sign * _CURB, 1.0), (edge + sign * _CURB, 400.0), (edge, 400.0)], curb)
        if style == "city":
            z = rng.uniform(4, 12)
            blocks = []
            while z < 140:
                length = rng.uniform(8, 26)
                blocks.append((z, z + length, rng.uniform(5, 22), outer + sign * rng.uniform(0.5, 3.0),
                               _pick(rng, ((150, 140, 130), (120, 80, 70), (170, 165, 150), (90, 95, 110),
                                           (185, 175, 160), (140, 60, 50), (110, 120, 115)))))
                z += length + rng.uniform(0, 8)
            for z0, z1, height, xf, colour in reversed(blocks):  # far first
                _draw_building(p, rng, sign, z0, z1, height, xf, colour)
        elif style == "suburb":
            trees = sorted(rng.uniform(5, 90, int(rng.integers(4, 10))), reverse=True)
            for z in trees:
                _draw_tree(p, rng, outer + sign * rng.uniform(0.5, 4.0), float(z))


def _draw_building(p: _Painter, rng: np.random.Generator, sign: float, z0: float, z1: float, height: float,
                   xf: float, colour: Sequence[float]) -> None:
    face = [(xf, 0.0, z1), (xf, 0.0, z0), (xf, height, z0), (xf, height, z1)]
    if sign < 0:
        face = [(xf, 0.0, z0), (xf, 0.0, z1), (xf, height, z1), (xf, height, z0)]
    p.fill3d(face, p.lit(colour, 0.85))
    end = [(xf, 0.0, z0), (xf + sign * 20, 0.0, z0), (xf + sign * 20, height, z0), (xf, height, z0)]
    p.fill3d(end, p.lit(colour))
    window = (255, 220, 140)
    rows, cols = int(height // 3.2), int((z1 - z0) // 3.0)
    if p.scale(z1) * 1.2 < 1.5:
        return
    for i in range(rows):
        for j in range(cols):
            lit = p.night and rng.random() < 0.35
            colour_w = p.lamp(window) if lit else p.lit(_GLASS, 1.2)
            zw0, zw1 = z0 + 0.8 + j * 3.0, z0 + 2.2 + j * 3.0
            yw0, yw1 = 1.2 + i * 3.2, 2.6 + i * 3.2
            p.fill3d([(xf, yw0, zw0), (xf, yw0, zw1), (xf, yw1, zw1), (xf, yw1, zw0)], colour_w)


def _draw_tree(p: _Painter, rng: np.random.Generator, x: float, z: float) -> None:
    b = _Billboard(p, x, z)
    height = rng.uniform(4, 9)
    b.rect(-0.15, 0.0, 0.15, height * 0.55, p.lit((90, 65, 45)))
    green = np.asarray((55, 95, 45)) * rng.uniform(0.7, 1.2)
    for dx, dy, r in ((0.0, 0.7, 0.32), (-0.25, 0.6, 0.22), (0.25, 0.62, 0.22)):
        b.disc(dx * height, dy * height, r * height, p.lit(green * rng.uniform(0.85, 1.1)))


def _draw_markings(p: _Painter, rng: np.random.Generator) -> None:
    road = p.scene.road
    w = road.lane_width
    left_edge, right_edge = road_edges(road)
    white, yellow = p.lit((228, 228, 220)), p.lit((225, 180, 40))
    near, far, lw = 1.0, 160.0, 0.15

    def solid(x: float, colour: Colour) -> None:
        p.ground([(x - lw / 2, near), (x + lw / 2, near), (x + lw / 2, far), (x - lw / 2, far)], colour)

    def dashed(x: float, colour: Colour) -> None:
        z = near - rng.uniform(0, 9.0)
        while z < far:
            z0, z1 = max(z, near), z + 3.0
            if z1 > near:
                p.ground([(x - lw / 2, z0), (x + lw / 2, z0), (x + lw / 2, z1), (x - lw / 2, z1)], colour)
            z += 9.0

    if road.edge_lines:
        solid(left_edge + 0.25, white)
        solid(right_edge - 0.25, white)
    for sign, lane in ((-1.0, road.left), (1.0, road.right)):
        if lane is None:
            continue
        x = sign * w / 2
        colour = yellow if lane.colour == "yellow" else white
        if lane.line == "dashed":
            dashed(x, colour)
        elif lane.line == "solid":
            solid(x, colour)
        else:
            solid(x - 0.12, colour)
            solid(x + 0.12, colour)
    if road.stop_line is not None:  # across the lanes going our way
        x0 = -w / 2 if (road.left is None or road.left.oncoming) else left_edge
        z = road.stop_line
        p.ground([(x0, z), (right_edge, z), (right_edge, z + 0.45), (x0, z + 0.45)], white)
    if road.crosswalk is not None:
        z = road.crosswalk
        x = left_edge + 0.3
        while x < right_edge - 0.5:
            p.ground([(x, z), (x + 0.5, z), (x + 0.5, z + 3.0), (x, z + 3.0)], white)
            x += 1.0
    if road.arrow is not None:
        z0 = 7.0 + 2.0 * rng.random()
        _draw_arrow(p, road.arrow, z0, white)


def _draw_arrow(p: _Painter, kind: str, z0: float, colour: Colour) -> None:
    """A painted lane arrow in the ego lane: a stem with a head ahead, or bent left / right."""
    if kind == "straight":
        p.ground([(-0.15, z0), (0.15, z0), (0.15, z0 + 3.2), (0.45, z0 + 3.2), (0.0, z0 + 5.0),
                  (-0.45, z0 + 3.2), (-0.15, z0 + 3.2)], colour)
        return
    s = -1.0 if kind == "left" else 1.0
    p.ground([(-0.15, z0), (0.15, z0), (0.15, z0 + 2.6), (-0.15, z0 + 3.3)], colour)
    p.ground([(0.15 * s, z0 + 2.2), (0.7 * s, z0 + 2.6), (0.7 * s, z0 + 3.3), (-0.15 * s, z0 + 3.3),
              (-0.15 * s, z0 + 2.2)], colour)
    p.ground([(0.7 * s, z0 + 1.9), (1.3 * s, z0 + 2.95), (0.7 * s, z0 + 4.0)], colour)


def _draw_hood(p: _Painter, rng: np.random.Generator) -> None:
    h, w = p.h, p.w
    depth = h * rng.uniform(0.05, 0.08)
    xs = np.linspace(-0.05 * w, 1.05 * w, 24)
    ys = h - depth + depth * 0.6 * ((xs - w / 2) / (0.6 * w)) ** 2
    pts = [(float(x), float(y)) for x, y in zip(xs, ys, strict=True)] + [(1.05 * w, h + 2.0), (-0.05 * w, h + 2.0)]
    colour = _pick(rng, ((25, 25, 28), (120, 122, 125), (210, 210, 208), (40, 50, 90)))
    p.fill(pts, p.lit(colour, 0.7))
    p.fill([(x, y - 1.0) for x, y in pts[:24]] + [(x, y + 1.0) for x, y in reversed(pts[:24])], p.lit(colour, 1.0))


def _clip_box(u0: float, v0: float, u1: float, v1: float, w: int, h: int) -> tuple[tuple[float, ...], bool]:
    c = (max(0.0, u0), max(0.0, v0), min(float(w), u1), min(float(h), v1))
    return c, c != (u0, v0, u1, v1)


def render(scene: Scene, height: int = 224, width: int = 384, *, noise: bool = True) -> tuple[np.ndarray, list[Box]]:
    """Draw ``scene``.

    Returns an RGB ``uint8`` image of shape (height, width, 3) and the boxes of the drawn objects
    (pixels, clipped to the image) in drawing order, far to near.
    """
    check_scene(scene)
    p = _Painter(scene, height, width)
    rng = np.random.default_rng([scene.detail_seed, 0])  # decoration: independent of the objects
    _draw_background(p, rng)
    road = scene.road
    left_edge, right_edge = road_edges(road)
    asphalt = np.asarray((road.asphalt, road.asphalt, road.asphalt + 4), float)
    p.ground([(left_edge, 1.0), (right_edge, 1.0), (right_edge, 400.0), (left_edge, 400.0)], p.lit(asphalt))
    _draw_markings(p, rng)

    # Everything that stands up, far to near (painter's order).
    items: list[tuple[float, str, int]] = [(a.z, "agent", i) for i, a in enumerate(scene.agents)]
    items += [(s.z, "sign", i) for i, s in enumerate(scene.signs)]
    items += [(light.z - 0.01, "light", i) for i, light in enumerate(scene.lights)]
    items.sort(key=lambda t: -t[0])
    facing = [light for light in scene.lights if light.facing]
    mast_drawn = False
    raw: list[tuple[str | None, tuple[float, float, float, float], str, str]] = []
    for _, what, i in items:
        source = f"{what}:{i}"
        if what == "agent":
            agent = scene.agents[i]
            x = region_x(road, agent.region, agent.offset)
            if agent.kind in VEHICLES:
                raw.append((agent.kind, _draw_vehicle(p, agent, x), source, "none"))
            elif agent.kind in RIDERS:
                person, bike = _draw_rider(p, agent, x)
                raw.append(("rider", person, source, "none"))
                raw.append((agent.kind, bike, source, "none"))
            elif agent.kind == PEDESTRIAN:
                b = _Billboard(p, x, agent.z)
                p.ellipse(*p.uv((x, 0.0, agent.z)), 0.35 * b.s, 0.08 * b.s, p.lit((0, 0, 0), 0.3))
                _draw_person(b, p, agent.colour, agent.pose)
                raw.append(("pedestrian", b.bounds(), source, "none"))
            else:
                raw.append((None, _draw_obstacle(p, agent, x), source, "none"))
        elif what == "sign":
            sign = scene.signs[i]
            x = (left_edge - 0.8) if sign.side == "left" else (right_edge + 0.8)
            raw.append(("traffic sign", _draw_sign(p, sign, x), source, "none"))
        else:
            light = scene.lights[i]
            if light.facing and not mast_drawn:
                _draw_mast(p, facing, right_edge)
                mast_drawn = True
            if not light.facing:
                pole = _Billboard(p, light.x, light.z)
                pole.rect(-0.1, 0.0, 0.1, _LIGHT_TOP, p.lit((95, 98, 100)), box=False)
            colour = light.state if light.facing and light.state in ("red", "green") else "none"
            raw.append(("traffic light", _draw_light(p, light), source, colour))
    if scene.hood:
        _draw_hood(p, rng)

    boxes: list[Box] = []
    clipped = []
    for category, (u0, v0, u1, v1), source, colour in raw:
        c, truncated = _clip_box(u0, v0, u1, v1, width, height)
        clipped.append((c, truncated))
    for k, ((category, _, source, colour), (c, truncated)) in enumerate(zip(raw, clipped, strict=True)):
        if c[2] - c[0] < 1.0 or c[3] - c[1] < 1.0:
            continue  # not in the frame
        area = (c[2] - c[0]) * (c[3] - c[1])
        occluded = False
        for (later, _), (_, _, later_source, _) in zip(clipped[k + 1:], raw[k + 1:], strict=True):
            if later_source == source:
                continue
            iw = min(c[2], later[2]) - max(c[0], later[0])
            ih = min(c[3], later[3]) - max(c[1], later[1])
            if iw > 0 and ih > 0 and iw * ih > 0.1 * area:
                occluded = True
                break
        boxes.append(Box(category, *(round(v, 3) for v in c), source=source, light_colour=colour,
                         occluded=occluded, truncated=truncated))

    img = p.img
    sigma = 0.35 * width / 384
    if sigma > 0.3:
        img = cv2.GaussianBlur(img, (0, 0), sigma)
    if noise and scene.noise > 0:
        noise_rng = np.random.default_rng([scene.detail_seed, 1])
        grain = noise_rng.standard_normal(img.shape, dtype=np.float32) * scene.noise
        img = np.clip(img.astype(np.float32) + grain, 0, 255).astype(np.uint8)
    return img, boxes


# --- Lane-marking labels ----------------------------------------------------------------

# What _draw_markings paints, in metres (repeated here, so the labels follow the painting without
# the drawing code changing): lines run from _LINE_NEAR to _LINE_FAR deep, the edge lines
# _EDGE_INSET inside the road edges, the stop line is _STOP_DEPTH deep, the crosswalk's stripes are
# _ZEBRA_STRIPE wide every _ZEBRA_STEP from _ZEBRA_INSET inside the left edge, and _ZEBRA_DEPTH deep.
# A dashed line's label spans the same depths, gaps included (BDD100K draws one curve over the
# dashes): its nearest dash may start up to 6 m further (its rng phase), so the curve may reach the
# bottom of the frame through a gap, and its last dash may end up to 3 m beyond _LINE_FAR (a twentieth
# of a pixel at 384 wide).
_LINE_NEAR, _LINE_FAR = 1.0, 160.0
_EDGE_INSET = 0.25
_STOP_DEPTH = 0.45
_ZEBRA_INSET, _ZEBRA_STRIPE, _ZEBRA_STEP, _ZEBRA_DEPTH = 0.3, 0.5, 1.0, 3.0
# The BDD100K lane categories the labels use; checked against the schema so a renamed one fails loudly.
_LANE_CATEGORIES = ("single white", "single yellow", "double white", "double yellow", "crosswalk")
if not set(_LANE_CATEGORIES) <= set(LANE_CATEGORIES):
    raise ImportError(f"lane categories {set(_LANE_CATEGORIES) - set(LANE_CATEGORIES)} not in lanes.LANE_CATEGORIES")


def _clip_segment(a: tuple[float, float], b: tuple[float, float], width: int, height: int
                  ) -> tuple[tuple[float, float], tuple[float, float]] | None:
    """The part of the segment ``a``-``b`` in the image, [0, width - 1] x [0, height - 1] (pixel
    centres), or None when none is (Liang-Barsky)."""
    (u0, v0), (u1, v1) = a, b
    du, dv = u1 - u0, v1 - v0
    t0, t1 = 0.0, 1.0
    for q, r in ((-du, u0), (du, width - 1 - u0), (-dv, v0), (dv, height - 1 - v0)):
        if q == 0:
            if r < 0:
                return None  # parallel to this border and outside it
        elif q < 0:
            t0 = max(t0, r / q)
        else:
            t1 = min(t1, r / q)
    if t0 > t1:
        return None
    return (u0 + t0 * du, v0 + t0 * dv), (u0 + t1 * du, v0 + t1 * dv)


def lane_markings(scene: Scene, height: int = 224, width: int = 384, first_id: int = 0,
                  sources: list[str] | None = None) -> list[dict]:
    """The BDD100K lane labels of what :func:`render` paints on the road of ``scene`` at this size.

    One label per marking (see the module docstring), in painting order, with ids ``first_id``,
    ``first_id + 1``, ...: ``{"id", "category", "attributes": {"laneDirection", "laneStyle",
    "laneTypes"}, "poly2d": [{"vertices": [[x, y], [x, y]], "types": "LL", "closed": False}]}``.
    A straight line on the road is a straight segment in the image, so each curve is the centre line
    of its marking, from its near end (or the bottom of the frame) to its far end (or left to right
    for the markings across the road), clipped to the image and rounded to 3 decimals. Depths
    nearer than where the painter starts the lines (1 m) are never projected. ``sources``, when
    given, gets what each label marks, in the same order: ``"edge:left"`` / ``"edge:right"``,
    ``"line:left"`` / ``"line:right"`` (between the ego lane and that side's lane), ``"stop"``,
    ``"crosswalk:near"`` / ``"crosswalk:far"``.
    """
    check_scene(scene)
    p = _Painter(scene, height, width)  # the projection the drawing uses
    road = scene.road
    w = road.lane_width
    left_edge, right_edge = road_edges(road)
    labels: list[dict] = []

    def add(category: str, style: str, direction: str, a: tuple[float, float], b: tuple[float, float], source: str) -> None:
        """A marking from ground point ``a`` to ``b`` ((X, Z), metres, Z >= _LINE_NEAR)."""
        seg = _clip_segment(p.uv((a[0], 0.0, a[1])), p.uv((b[0], 0.0, b[1])), width, height)
        if seg is None:
            return
        vertices = [[round(min(max(u, 0.0), width - 1.0), 3), round(min(max(v, 0.0), height - 1.0), 3)]
                    for u, v in seg]
        if vertices[0] == vertices[1]:
            return  # less than a thousandth of a pixel of it in the frame
        labels.append({
            "id": str(first_id + len(labels)),
            "category": category,
            "attributes": {"laneDirection": direction, "laneStyle": style, "laneTypes": category},
            "poly2d": [{"vertices": vertices, "types": "L" * len(vertices), "closed": False}],
        })
        if sources is not None:
            sources.append(source)

    def along(x: float, category: str, style: str, source: str) -> None:
        add(category, style, "parallel", (x, _LINE_NEAR), (x, _LINE_FAR), source)

    if road.edge_lines:
        along(left_edge + _EDGE_INSET, "single white", "solid", "edge:left")
        along(right_edge - _EDGE_INSET, "single white", "solid", "edge:right")
    for side, sign, lane in (("left", -1.0, road.left), ("right", 1.0, road.right)):
        if lane is None:
            continue
        colour = "yellow" if lane.colour == "yellow" else "white"  # as painted
        if lane.line == "double":  # two solid lines 0.24 m apart: one curve between them
            along(sign * w / 2, f"double {colour}", "solid", f"line:{side}")
        else:
            along(sign * w / 2, f"single {colour}", lane.line, f"line:{side}")
    if road.stop_line is not None:
        x0 = -w / 2 if (road.left is None or road.left.oncoming) else left_edge
        z = road.stop_line + _STOP_DEPTH / 2
        if z >= _LINE_NEAR:
            add("single white", "solid", "vertical", (x0, z), (right_edge, z), "stop")
    if road.crosswalk is not None:
        x0 = x = left_edge + _ZEBRA_INSET
        x1 = None
        while x < right_edge - 0.5:  # the stripes _draw_markings paints (same loop)
            x1 = x + _ZEBRA_STRIPE
            x += _ZEBRA_STEP
        for edge, z in (("near", road.crosswalk), ("far", road.crosswalk + _ZEBRA_DEPTH)):
            if x1 is not None and z >= _LINE_NEAR:
                add("crosswalk", "dashed", "vertical", (x0, z), (x1, z), f"crosswalk:{edge}")
    return labels


# --- Writing the dataset ----------------------------------------------------------------

_TIME_OF_DAY = {"day": "daytime", "overcast": "daytime", "dusk": "dawn/dusk", "night": "night"}
_WEATHER = {"day": "clear", "overcast": "overcast", "dusk": "clear", "night": "clear"}
_SCENE_TYPE = {"city": "city street", "suburb": "residential", "open": "highway"}


@dataclass(frozen=True)
class SyntheticImage:
    """One image of a generated split: its file name, what it shows, and its confuse bit."""

    file_name: str
    scene: Scene
    confuse: bool


def sample_image(seed: int, split: str, index: int, taken: set[str] | None = None) -> SyntheticImage:
    """Image ``index`` of ``split`` as :func:`generate` makes it for ``seed``.

    ``taken`` holds the file names already used (a new name is drawn on a clash, which at 64
    random bits does not happen in practice); the name chosen is added to it.
    """
    rng = np.random.default_rng([seed, SPLITS.index(split), index])
    taken = set() if taken is None else taken
    while True:  # a BDD100K-like video id, e.g. 3f9a1c2e-0b7d44a1
        a, b = (int(v) for v in rng.integers(0, 2**32, size=2, dtype=np.uint64))
        name = f"{a:08x}-{b:08x}.jpg"
        if name not in taken:
            taken.add(name)
            break
    scene = sample_scene(rng)
    return SyntheticImage(name, scene, bool(rng.random() < CONFUSE_RATE))


def _write_json(path: Path, data: object) -> None:
    path.write_text(json.dumps(data) + "\n", encoding="utf-8")


def _readme(summary: dict) -> str:
    splits = ", ".join(f"{s} {summary['splits'][s]['images']}" for s in SPLITS)
    return f"""# Synthetic BDD-OIA scenes

Procedurally rendered first-person road scenes written in the layout and formats of the
released BDD-OIA data. They are not BDD-OIA: every image is drawn, and its labels are decided
by fixed rules from what is drawn (see the docstring of `oia_lightning.data.synthetic`).

Generated by `oia_lightning.data.synthetic.generate` (`oia data synth`) with seed
{summary['seed']}, {summary['width']}x{summary['height']} pixels: {splits} images.
The same seed and sizes give byte-identical files.

* `data/*.jpg`: all images, one flat folder (JPEG quality {JPEG_QUALITY}).
* `{{train,val,test}}_25k_images_actions.json`: `images` and `annotations`, joined by `id`;
  `category` is `[F, S, L, R, confuse]`.
* `{{train,val,test}}_25k_images_reasons.json`: `file_name` and 21 `reason` bits, in another order.
* `labels/det_20/det_{{train,val,test}}.json`: BDD100K-format detection boxes of every drawn
  object of a BDD100K class (cones, crates and barriers have none).
* `labels/lane/polygons/lane_{{train,val,test}}.json`: BDD100K-format lane markings (`poly2d`
  curves) of every painted line in view: road edges, lane lines, stop lines and crosswalks
  (a frame without any is listed with no labels).
* `labels/causes/causes_{{train,val,test}}.json`: for every explanation that is on, the boxes and
  lane markings that make it true, or `null` when it has no single cause (not part of BDD-OIA;
  the format is in the docstring of `oia_lightning.data.causes`).

As in the release, about {CONFUSE_RATE:.1%} of the images have the confuse bit set (the reader drops
them by default) and one train image has an all-zero action row.
"""


def generate(
    out: str | os.PathLike[str],
    *,
    train: int = 800,
    val: int = 200,
    test: int = 300,
    height: int = 224,
    width: int = 384,
    seed: int = 0,
    progress: bool = True,
) -> dict:
    """Render the three splits into ``out`` in the released layout (see the module docstring).

    Returns a summary: ``{"root", "seed", "height", "width", "splits": {split: {"images",
    "confuse", "actions", "reasons", "detections", "lanes", "causes"}}}`` (paths as strings).
    """
    counts = {"train": train, "val": val, "test": test}
    if any(n < 0 for n in counts.values()):
        raise ValueError(f"split sizes must not be negative, got {counts}")
    if seed < 0:
        raise ValueError(f"seed must not be negative, got {seed}")
    if height < 16 or width < 16:
        raise ValueError(f"images must be at least 16x16 pixels, got {height}x{width}")
    root = Path(out)
    images_dir = root / IMAGE_DIR
    images_dir.mkdir(parents=True, exist_ok=True)
    detection_labels_path(root, "train").parent.mkdir(parents=True, exist_ok=True)
    lane_labels_path(root, "train").parent.mkdir(parents=True, exist_ok=True)
    causes_path(root, "train").parent.mkdir(parents=True, exist_ok=True)

    summary: dict = {"root": str(root), "seed": seed, "height": height, "width": width, "splits": {}}
    taken: set[str] = set()
    with tqdm(total=sum(counts.values()), desc="synthetic scenes", unit="img", disable=not progress) as bar:
        for split_no, split in enumerate(SPLITS):
            images, annotations, reasons, frames, lane_frames, cause_frames = [], [], [], [], [], []
            confused = 0
            box_id = lane_id = 0
            for i in range(counts[split]):
                image = sample_image(seed, split, i, taken)
                name, scene, confuse = image.file_name, image.scene, image.confuse
                actions, why = _decide(scene)
                explanations = tuple(int(key in why) for key in EXPLANATION_KEYS)
                category = list(actions) + [int(confuse)]
                if split == "train" and i == ALL_ZERO_INDEX:
                    category = [0] * (NUM_ACTIONS + 1)
                confused += confuse
                img, boxes = render(scene, height, width)
                ok, jpeg = cv2.imencode(".jpg", cv2.cvtColor(img, cv2.COLOR_RGB2BGR),
                                        [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
                if not ok:
                    raise RuntimeError(f"JPEG encoding failed for {name}")
                (images_dir / name).write_bytes(jpeg.tobytes())

                images.append({"file_name": name, "id": i, "width": width, "height": height})
                annotations.append({"id": i, "category": category})
                reasons.append({"file_name": name, "reason": list(explanations)})
                labels = []
                drawn = []  # (source, label id, category, box) of every drawn box, for the causes
                for box in boxes:
                    xyxy = (box.x1, box.y1, box.x2, box.y2)
                    if box.category is None:
                        kind = scene.agents[int(box.source.split(":")[1])].kind if box.source.startswith("agent:") else None
                        drawn.append((box.source, None, kind, xyxy))
                        continue
                    drawn.append((box.source, str(box_id), box.category, xyxy))
                    labels.append({
                        "id": str(box_id),
                        "category": box.category,
                        "attributes": {"occluded": box.occluded, "truncated": box.truncated,
                                       "trafficLightColor": box.light_colour},
                        "box2d": {"x1": box.x1, "y1": box.y1, "x2": box.x2, "y2": box.y2},
                    })
                    box_id += 1
                frames.append({
                    "name": name,
                    "attributes": {"weather": _WEATHER[scene.time_of_day], "scene": _SCENE_TYPE[scene.surroundings],
                                   "timeofday": _TIME_OF_DAY[scene.time_of_day]},
                    "timestamp": 10000,
                    "labels": labels,
                })
                lane_sources: list[str] = []
                lanes = lane_markings(scene, height, width, first_id=lane_id, sources=lane_sources)
                lane_id += len(lanes)
                lane_frames.append({"name": name, "labels": lanes})
                marked = [(src, lane["id"], lane["category"], lane["poly2d"][0]["vertices"])
                          for src, lane in zip(lane_sources, lanes, strict=True)]
                cause_frames.append({"name": name, "explanations": cause_entries(why, drawn, marked)})
                bar.update(1)

            # The release's three lists are in three orders: annotations shuffled against the
            # images (join by id), reasons by file name (join by name). Small splits could come
            # out in image order by chance, so that is ruled out.
            order = list(np.random.default_rng([seed, split_no]).permutation(len(annotations)))
            reasons.sort(key=lambda r: r["file_name"])
            if len(images) > 1 and order == sorted(order):
                order = order[1:] + order[:1]
            if len(images) > 1 and [r["file_name"] for r in reasons] == [img["file_name"] for img in images]:
                reasons = reasons[1:] + reasons[:1]
            paths = {
                "actions": root / ACTIONS_FILE.format(split=split),
                "reasons": root / REASONS_FILE.format(split=split),
                "detections": detection_labels_path(root, split),
                "lanes": lane_labels_path(root, split),
                "causes": causes_path(root, split),
            }
            _write_json(paths["actions"], {"images": images, "annotations": [annotations[j] for j in order]})
            _write_json(paths["reasons"], reasons)
            _write_json(paths["detections"], frames)
            _write_json(paths["lanes"], lane_frames)
            _write_json(paths["causes"], cause_frames)
            summary["splits"][split] = {"images": len(images), "confuse": confused,
                                        **{k: str(v) for k, v in paths.items()}}
    (root / "README.md").write_text(_readme(summary), encoding="utf-8")
    return summary
