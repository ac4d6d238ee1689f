"""Random scenes: :func:`sample_scene` draws one from a generator. Its frequencies aim at the spirit
of the real data, and it draws distractors: red cars, red signs that are not stop signs,
pedestrians on the sidewalk, cars far away or in other lanes, and varying light.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace

import numpy as np

from oia_lightning.data.synthetic.scene import (
    EGO,
    FOCAL,
    LEFT,
    LEFT_SIDEWALK,
    LINE_KINDS,
    OBSTACLES,
    PEDESTRIAN,
    RIDERS,
    RIGHT,
    RIGHT_SIDEWALK,
    SIGN_KINDS,
    VEHICLES,
    Agent,
    Light,
    Road,
    Scene,
    SideLane,
    Sign,
    region_x,
    road_edges,
)

_CAR_COLOURS = (  # (colour, weight): red is common on purpose, it must not mean "stop"
    ((190, 28, 30), 0.13),
    ((120, 18, 24), 0.04),
    ((228, 228, 225), 0.17),
    ((25, 25, 28), 0.14),
    ((160, 164, 170), 0.14),
    ((105, 108, 112), 0.1),
    ((38, 68, 150), 0.1),
    ((30, 78, 52), 0.05),
    ((222, 178, 40), 0.05),
    ((200, 195, 175), 0.05),
    ((90, 40, 110), 0.03),
)
_BUS_COLOURS = ((222, 178, 40), (230, 230, 228), (40, 80, 160), (185, 30, 32), (40, 120, 70))
_TRUCK_COLOURS = ((235, 235, 232), (150, 155, 160), (40, 70, 140), (180, 32, 30), (230, 200, 60))
_SHIRT_COLOURS = (
    (200, 30, 35),
    (30, 60, 150),
    (240, 240, 235),
    (30, 30, 30),
    (60, 130, 60),
    (230, 180, 40),
    (130, 130, 130),
    (150, 60, 130),
    (230, 110, 40),
    (90, 150, 200),
)


def pick(rng: np.random.Generator, items: Sequence, p: Sequence[float] | None = None):
    """One of ``items``, drawn with the weights ``p`` (normalised; None: all alike)."""
    if p is not None:
        p = np.asarray(p, dtype=float) / np.sum(p)
    return items[int(rng.choice(len(items), p=p))]


def _car_colour(rng: np.random.Generator) -> tuple[int, int, int]:
    colours, weights = zip(*_CAR_COLOURS, strict=True)
    return pick(rng, colours, weights)


def _vehicle(
    rng: np.random.Generator,
    region: str,
    z: float,
    *,
    oncoming: bool = False,
    kinds: Sequence[str] = VEHICLES,
    p: Sequence[float] = (0.78, 0.12, 0.1),
) -> Agent:
    kind = pick(rng, kinds, p)
    colour = {"car": _car_colour(rng), "truck": pick(rng, _TRUCK_COLOURS), "bus": pick(rng, _BUS_COLOURS)}[kind]
    return Agent(kind, region, z, float(rng.uniform(-0.3, 0.3)), colour, oncoming=oncoming, pose=float(rng.random()))


def _person(rng: np.random.Generator, region: str, z: float, offset: float) -> Agent:
    return Agent(PEDESTRIAN, region, z, offset, pick(rng, _SHIRT_COLOURS), pose=float(rng.random()))


def _rider(rng: np.random.Generator, region: str, z: float, *, crossing: bool) -> Agent:
    kind = pick(rng, RIDERS, (0.55, 0.45))
    # pose < 0.5: seen from behind (foreshortened); >= 0.5: crossing, seen from the side.
    pose = float(rng.uniform(0.5, 1.0) if crossing else rng.uniform(0.0, 0.5))
    return Agent(kind, region, z, float(rng.uniform(-0.4, 0.4)), pick(rng, _SHIRT_COLOURS), pose=pose)


def _obstacle(rng: np.random.Generator, region: str, z: float) -> Agent:
    kind = pick(rng, OBSTACLES, (0.45, 0.25, 0.3))
    colour = {
        "cones": (240, 110, 20),
        "crate": pick(rng, ((140, 100, 60), (120, 120, 115), (70, 90, 120))),
        "barrier": pick(rng, ((215, 30, 30), (235, 190, 30), (240, 120, 20))),
    }[kind]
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
        line = pick(rng, LINE_KINDS, (0.3, 0.15, 0.55))
        colour = "yellow" if rng.random() < 0.85 else "white"
    else:
        line = pick(rng, LINE_KINDS, (0.64, 0.3, 0.06))
        colour = "white" if rng.random() < 0.85 else "yellow"
    return SideLane(line, colour, oncoming)


def sample_scene(rng: np.random.Generator) -> Scene:
    """A random scene. Frequencies aim at the spirit of the real data: F and S common, L and R
    possible in about a third of the scenes, riders and other obstacles a few per cent."""
    time_of_day = pick(rng, ("day", "overcast", "dusk", "night"), (0.55, 0.15, 0.15, 0.15))
    lo, hi = {"day": (0.85, 1.15), "overcast": (0.7, 0.95), "dusk": (0.55, 0.8), "night": (0.3, 0.45)}[time_of_day]
    brightness = float(rng.uniform(lo, hi))
    warm = {
        "day": (1.0, 1.0, 1.0),
        "overcast": (0.98, 1.0, 1.03),
        "dusk": (1.1, 0.95, 0.82),
        "night": (0.92, 0.96, 1.12),
    }[time_of_day]
    tint = tuple(float(w * g) for w, g in zip(warm, 1 + rng.normal(0, 0.035, 3), strict=True))
    camera_offset = float(rng.uniform(-0.35, 0.35))

    left, right = _side_lane(rng, "left"), _side_lane(rng, "right")
    u = rng.random()
    arrow = "left" if u < 0.09 else "right" if u < 0.18 else "straight" if u < 0.26 else None
    road = Road(
        lane_width=float(rng.uniform(3.2, 3.8)),
        left=left,
        right=right,
        arrow=arrow,
        edge_lines=bool(rng.random() < 0.75),
        asphalt=int(rng.integers(70, 120)),
    )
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
    state, light_arrow = (
        (None, None)
        if u < 0.45
        else ("red", None)
        if u < 0.67
        else ("green", None)
        if u < 0.86
        else ("green", "left")
        if u < 0.93
        else ("green", "right")
    )
    left_edge, right_edge = road_edges(road)
    if state is not None:
        z = float(rng.uniform(18, 26))
        lights.append(Light(state, light_arrow, float(rng.uniform(-0.5, 0.5)), z))
        others = [x for x in (-road.lane_width, road.lane_width) if left_edge < x < right_edge]
        if others and rng.random() < 0.5:
            lights.append(Light(state, light_arrow, pick(rng, others) + float(rng.uniform(-0.3, 0.3)), z))
    if rng.random() < 0.2:  # a cross-street light seen edge-on
        lights.append(
            Light("none", None, float(rng.uniform(left_edge, right_edge)), float(rng.uniform(24, 40)), facing=False)
        )

    signs: list[Sign] = []
    if rng.random() < 0.07:
        side = "right" if rng.random() < 0.8 else "left"
        signs.append(Sign("stop", side, float(rng.uniform(10, 22)), float(rng.uniform(2.1, 2.7))))
    for _ in range(min(3, int(rng.poisson(0.9)))):
        kind = pick(rng, SIGN_KINDS[1:], (0.2, 0.25, 0.2, 0.15, 0.2))
        signs.append(Sign(kind, pick(rng, ("left", "right")), float(rng.uniform(9, 45)), float(rng.uniform(2.0, 3.0))))
    signs = [
        s
        for s in signs
        if s.z >= _min_visible_z((left_edge - 0.8) if s.side == "left" else (right_edge + 0.8), camera_offset, 0.6)
    ]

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
        surroundings=pick(rng, ("city", "suburb", "open"), (0.55, 0.3, 0.15)),
        brightness=brightness,
        tint=tint,
        horizon=float(rng.uniform(0.42, 0.5)),
        vanishing_shift=float(rng.uniform(-0.03, 0.03)),
        camera_offset=camera_offset,
        hood=bool(rng.random() < 0.35),
        noise=float(rng.uniform(1.5, 4.0)),
        detail_seed=int(rng.integers(0, 2**31 - 1)),
    )
