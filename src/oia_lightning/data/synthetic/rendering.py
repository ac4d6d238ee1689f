"""Rendering a scene: :func:`render` draws the background (sky, terrain, sidewalks, buildings or
trees), the road and its markings, then everything that stands up, far to near, and the bonnet,
and returns the image with the detection boxes of what it drew.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import cv2
import numpy as np

from oia_lightning.data.synthetic.draw import (
    GLASS,
    LIGHT_TOP,
    draw_light,
    draw_mast,
    draw_obstacle,
    draw_person,
    draw_rider,
    draw_sign,
    draw_vehicle,
)
from oia_lightning.data.synthetic.painter import Billboard, Colour, Painter
from oia_lightning.data.synthetic.sampling import pick
from oia_lightning.data.synthetic.scene import (
    CURB,
    PEDESTRIAN,
    RIDERS,
    SIDEWALK_WIDTH,
    VEHICLES,
    Box,
    Scene,
    check_scene,
    region_x,
    road_edges,
)

_SKY = {  # (top, horizon)
    "day": ((68, 128, 210), (172, 200, 235)),
    "overcast": ((150, 155, 165), (198, 200, 206)),
    "dusk": ((58, 66, 125), (238, 150, 92)),
    "night": ((8, 10, 22), (34, 34, 52)),
}


def _draw_background(p: Painter, rng: np.random.Generator) -> None:
    """Sky, terrain, skyline, buildings or trees: decoration that never decides a label."""
    scene, road = p.scene, p.scene.road
    h, w, cy = p.h, p.w, p.cy
    top, low = (np.asarray(c, float) * (1 + rng.normal(0, 0.05, 3)) for c in _SKY[scene.time_of_day])
    horizon_row = max(1, min(h, math.ceil(cy)))
    t = np.linspace(0.0, 1.0, horizon_row)[:, None] ** 1.3
    p.img[:horizon_row] = np.clip(top * (1 - t) + low * t, 0, 255).astype(np.uint8)[:, None, :]
    terrain = pick(rng, ((78, 112, 52), (128, 118, 88), (138, 138, 132), (96, 104, 70)))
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
        outer = edge + sign * (CURB + SIDEWALK_WIDTH)
        p.ground([(edge, 1.0), (outer, 1.0), (outer, 400.0), (edge, 400.0)], walk)
        p.ground([(edge, 1.0), (edge + sign * CURB, 1.0), (edge + sign * CURB, 400.0), (edge, 400.0)], curb)
        if style == "city":
            z = rng.uniform(4, 12)
            blocks = []
            while z < 140:
                length = rng.uniform(8, 26)
                blocks.append(
                    (
                        z,
                        z + length,
                        rng.uniform(5, 22),
                        outer + sign * rng.uniform(0.5, 3.0),
                        pick(
                            rng,
                            (
                                (150, 140, 130),
                                (120, 80, 70),
                                (170, 165, 150),
                                (90, 95, 110),
                                (185, 175, 160),
                                (140, 60, 50),
                                (110, 120, 115),
                            ),
                        ),
                    )
                )
                z += length + rng.uniform(0, 8)
            for z0, z1, height, xf, colour in reversed(blocks):  # far first
                _draw_building(p, rng, sign, z0, z1, height, xf, colour)
        elif style == "suburb":
            trees = sorted(rng.uniform(5, 90, int(rng.integers(4, 10))), reverse=True)
            for z in trees:
                _draw_tree(p, rng, outer + sign * rng.uniform(0.5, 4.0), float(z))


def _draw_building(
    p: Painter,
    rng: np.random.Generator,
    sign: float,
    z0: float,
    z1: float,
    height: float,
    xf: float,
    colour: Sequence[float],
) -> None:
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
            colour_w = p.lamp(window) if lit else p.lit(GLASS, 1.2)
            zw0, zw1 = z0 + 0.8 + j * 3.0, z0 + 2.2 + j * 3.0
            yw0, yw1 = 1.2 + i * 3.2, 2.6 + i * 3.2
            p.fill3d([(xf, yw0, zw0), (xf, yw0, zw1), (xf, yw1, zw1), (xf, yw1, zw0)], colour_w)


def _draw_tree(p: Painter, rng: np.random.Generator, x: float, z: float) -> None:
    b = Billboard(p, x, z)
    height = rng.uniform(4, 9)
    b.rect(-0.15, 0.0, 0.15, height * 0.55, p.lit((90, 65, 45)))
    green = np.asarray((55, 95, 45)) * rng.uniform(0.7, 1.2)
    for dx, dy, r in ((0.0, 0.7, 0.32), (-0.25, 0.6, 0.22), (0.25, 0.62, 0.22)):
        b.disc(dx * height, dy * height, r * height, p.lit(green * rng.uniform(0.85, 1.1)))


def draw_markings(p: Painter, rng: np.random.Generator) -> None:
    """The road markings: edge lines, lane lines, the stop line, the crosswalk and the ego lane's arrow."""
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


def _draw_arrow(p: Painter, kind: str, z0: float, colour: Colour) -> None:
    """A painted lane arrow in the ego lane: a stem with a head ahead, or bent left / right."""
    if kind == "straight":
        p.ground(
            [
                (-0.15, z0),
                (0.15, z0),
                (0.15, z0 + 3.2),
                (0.45, z0 + 3.2),
                (0.0, z0 + 5.0),
                (-0.45, z0 + 3.2),
                (-0.15, z0 + 3.2),
            ],
            colour,
        )
        return
    s = -1.0 if kind == "left" else 1.0
    p.ground([(-0.15, z0), (0.15, z0), (0.15, z0 + 2.6), (-0.15, z0 + 3.3)], colour)
    p.ground(
        [(0.15 * s, z0 + 2.2), (0.7 * s, z0 + 2.6), (0.7 * s, z0 + 3.3), (-0.15 * s, z0 + 3.3), (-0.15 * s, z0 + 2.2)],
        colour,
    )
    p.ground([(0.7 * s, z0 + 1.9), (1.3 * s, z0 + 2.95), (0.7 * s, z0 + 4.0)], colour)


def _draw_hood(p: Painter, rng: np.random.Generator) -> None:
    h, w = p.h, p.w
    depth = h * rng.uniform(0.05, 0.08)
    xs = np.linspace(-0.05 * w, 1.05 * w, 24)
    ys = h - depth + depth * 0.6 * ((xs - w / 2) / (0.6 * w)) ** 2
    pts = [(float(x), float(y)) for x, y in zip(xs, ys, strict=True)] + [(1.05 * w, h + 2.0), (-0.05 * w, h + 2.0)]
    colour = pick(rng, ((25, 25, 28), (120, 122, 125), (210, 210, 208), (40, 50, 90)))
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
    p = Painter(scene, height, width)
    rng = np.random.default_rng([scene.detail_seed, 0])  # decoration: independent of the objects
    _draw_background(p, rng)
    road = scene.road
    left_edge, right_edge = road_edges(road)
    asphalt = np.asarray((road.asphalt, road.asphalt, road.asphalt + 4), float)
    p.ground([(left_edge, 1.0), (right_edge, 1.0), (right_edge, 400.0), (left_edge, 400.0)], p.lit(asphalt))
    draw_markings(p, rng)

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
                raw.append((agent.kind, draw_vehicle(p, agent, x), source, "none"))
            elif agent.kind in RIDERS:
                person, bike = draw_rider(p, agent, x)
                raw.append(("rider", person, source, "none"))
                raw.append((agent.kind, bike, source, "none"))
            elif agent.kind == PEDESTRIAN:
                b = Billboard(p, x, agent.z)
                p.ellipse(*p.uv((x, 0.0, agent.z)), 0.35 * b.s, 0.08 * b.s, p.lit((0, 0, 0), 0.3))
                draw_person(b, p, agent.colour, agent.pose)
                raw.append(("pedestrian", b.bounds(), source, "none"))
            else:
                raw.append((None, draw_obstacle(p, agent, x), source, "none"))
        elif what == "sign":
            sign = scene.signs[i]
            x = (left_edge - 0.8) if sign.side == "left" else (right_edge + 0.8)
            raw.append(("traffic sign", draw_sign(p, sign, x), source, "none"))
        else:
            light = scene.lights[i]
            if light.facing and not mast_drawn:
                draw_mast(p, facing, right_edge)
                mast_drawn = True
            if not light.facing:
                pole = Billboard(p, light.x, light.z)
                pole.rect(-0.1, 0.0, 0.1, LIGHT_TOP, p.lit((95, 98, 100)), box=False)
            colour = light.state if light.facing and light.state in ("red", "green") else "none"
            raw.append(("traffic light", draw_light(p, light), source, colour))
    if scene.hood:
        _draw_hood(p, rng)

    boxes: list[Box] = []
    clipped = []
    for _category, (u0, v0, u1, v1), _source, _colour in raw:
        c, truncated = _clip_box(u0, v0, u1, v1, width, height)
        clipped.append((c, truncated))
    for k, ((category, _, source, colour), (c, truncated)) in enumerate(zip(raw, clipped, strict=True)):
        if c[2] - c[0] < 1.0 or c[3] - c[1] < 1.0:
            continue  # not in the frame
        area = (c[2] - c[0]) * (c[3] - c[1])
        occluded = False
        for (later, _), (_, _, later_source, _) in zip(clipped[k + 1 :], raw[k + 1 :], strict=True):
            if later_source == source:
                continue
            iw = min(c[2], later[2]) - max(c[0], later[0])
            ih = min(c[3], later[3]) - max(c[1], later[1])
            if iw > 0 and ih > 0 and iw * ih > 0.1 * area:
                occluded = True
                break
        boxes.append(
            Box(
                category,
                *(round(v, 3) for v in c),
                source=source,
                light_colour=colour,
                occluded=occluded,
                truncated=truncated,
            )
        )

    img = p.img
    sigma = 0.35 * width / 384
    if sigma > 0.3:
        img = cv2.GaussianBlur(img, (0, 0), sigma)
    if noise and scene.noise > 0:
        noise_rng = np.random.default_rng([scene.detail_seed, 1])
        grain = noise_rng.standard_normal(img.shape, dtype=np.float32) * scene.noise
        img = np.clip(img.astype(np.float32) + grain, 0, 255).astype(np.uint8)
    return img, boxes
