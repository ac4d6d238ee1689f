"""The scene model of the synthetic data: what a scene is (road, agents, signs, lights, light and
camera), the geometry constants the labels and the drawing share, and where each region lies.

Geometry is in metres and normalised image units, so one scene renders alike at any size:
a pinhole camera ``CAMERA_HEIGHT`` m above a flat road, focal length ``FOCAL`` image widths,
horizon at ``Scene.horizon`` of the height. ``Agent.z`` is the depth of an object's near end.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from oia_lightning.labels import DETECTION_CLASSES

NEAR = 18.0  # metres: an object at most this deep is "close" (a stop reason, or blocks a lane)
STOP_SIGN_NEAR = 25.0  # metres: a stop sign up to here asks to stop
CAMERA_HEIGHT = 1.4  # metres above the road
FOCAL = 0.9  # focal length in image widths (about 58 degrees across)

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

SIDEWALK_WIDTH = 3.0  # metres, beyond the curb on each side of the road
CURB = 0.3  # metres between the road edge and the sidewalk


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


# --- Where things are -------------------------------------------------------------------


def region_x(road: Road, region: str, offset: float = 0.0) -> float:
    """Lateral position (metres, right of the ego lane centre) of a point in ``region``."""
    w = road.lane_width
    left_edge, right_edge = road_edges(road)
    centre = {
        EGO: 0.0,
        LEFT: -w,
        RIGHT: w,
        LEFT_SIDEWALK: left_edge - CURB - SIDEWALK_WIDTH / 2,
        RIGHT_SIDEWALK: right_edge + CURB + SIDEWALK_WIDTH / 2,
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
