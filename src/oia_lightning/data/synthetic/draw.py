"""Drawing what stands on the road: vehicles, pedestrians, riders, obstacles, signs and traffic
lights, each with the pixel bounds of what it drew (its detection box before clipping).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from oia_lightning.data.synthetic.painter import Billboard, Painter, Point, Solid, block, face_at, shadow
from oia_lightning.data.synthetic.scene import EGO, NEAR, Agent, Light, Sign

GLASS = (38, 46, 56)
_TYRE = (24, 24, 26)
_RED_LAMP, _AMBER_LAMP, _GREEN_LAMP = (255, 42, 30), (255, 168, 20), (60, 255, 140)


def _regular(n: int, r: float, cx: float, cy: float, phase: float) -> list[tuple[float, float]]:
    return [
        (cx + r * math.cos(phase + 2 * math.pi * k / n), cy + r * math.sin(phase + 2 * math.pi * k / n))
        for k in range(n)
    ]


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


def draw_vehicle(p: Painter, agent: Agent, x: float) -> tuple[float, float, float, float]:
    w, length, yaw = _vehicle_geometry(agent)
    oncoming = agent.oncoming
    zc = agent.z + length / 2 * abs(math.cos(yaw)) + w / 2 * abs(math.sin(yaw))
    shadow(p, x, zc, yaw, w, length)
    solid = Solid(p)
    brake = agent.region == EGO and agent.z <= NEAR and not oncoming
    tail = _RED_LAMP if (brake or p.night) else (170, 25, 25)
    lamp_side = {"left": (0.0, 0.24), "right": (0.76, 1.0)}

    def car_lights(name: str, f: list[Point], lo: float, hi: float) -> None:
        if name == "rear":
            for side, (u0, u1) in lamp_side.items():
                colour = _AMBER_LAMP if agent.turning == side else tail
                solid.patch(f, u0 + 0.03, u1 - 0.03, lo, hi, p.lamp(colour))
                if agent.turning == side:  # the lit indicator, with a glow seen from afar
                    u, v = p.uv(tuple(np.mean(np.asarray(face_at(f, u0, u1, lo, hi)), axis=0)))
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
        solid.block(block(x, zc, yaw, w - 0.15, length - 0.3, 0.0, 0.45), _TYRE)
        solid.block(block(x, zc, yaw, w, length, 0.3, tall), agent.colour, lambda n, f: car_lights(n, f, 0.5, 0.85))
        cabin = block(x, zc, yaw, w - 0.22, length * 0.52, tall, top, lz0=-0.15 * length)

        def glass(name: str, f: list[Point]) -> None:
            if name in ("rear", "front"):
                solid.patch(f, 0.08, 0.92, 0.08, 0.9, p.lit(GLASS))
            elif name in ("left", "right"):
                solid.patch(f, 0.06, 0.94, 0.12, 0.88, p.lit(GLASS, 0.9))

        solid.block(cabin, agent.colour, glass)
    elif agent.kind == "truck":
        solid.block(block(x, zc, yaw, w - 0.2, length - 0.4, 0.0, 0.75), _TYRE)
        cargo = block(x, zc, yaw, w, 5.8, 0.7, 3.4, lz0=-(length - 5.8) / 2)
        cab = block(x, zc, yaw, w - 0.1, 2.0, 0.6, 2.9, lz0=(length - 2.0) / 2)

        def cargo_details(name: str, f: list[Point]) -> None:
            if name == "rear":
                solid.patch(f, 0.495, 0.505, 0.02, 0.98, p.lit((60, 60, 60)))
                solid.patch(f, 0.02, 0.14, 0.03, 0.1, p.lamp(tail))
                solid.patch(f, 0.86, 0.98, 0.03, 0.1, p.lamp(tail))

        def cab_details(name: str, f: list[Point]) -> None:
            if name == "front":
                solid.patch(f, 0.06, 0.94, 0.55, 0.92, p.lit(GLASS))
                car_lights(name, f, 0.12, 0.25)
            elif name in ("left", "right"):
                solid.patch(f, 0.1, 0.6, 0.55, 0.9, p.lit(GLASS, 0.9))

        parts = [(cargo, agent.colour, cargo_details), (cab, (200, 200, 200), cab_details)]
        if oncoming:  # the cab is the near end
            parts.reverse()
        for faces, colour, details in parts:
            solid.block(faces, colour, details)
    else:  # bus

        def bus_details(name: str, f: list[Point]) -> None:
            if name == "rear":
                solid.patch(f, 0.1, 0.9, 0.6, 0.9, p.lit(GLASS))
                car_lights(name, f, 0.1, 0.22)
            elif name == "front":
                solid.patch(f, 0.05, 0.95, 0.42, 0.93, p.lit(GLASS))
                car_lights(name, f, 0.1, 0.2)
            elif name in ("left", "right"):
                solid.patch(f, 0.04, 0.96, 0.5, 0.86, p.lit(GLASS, 0.9))

        solid.block(block(x, zc, yaw, w - 0.2, length - 0.6, 0.0, 0.4), _TYRE)
        solid.block(block(x, zc, yaw, w, length, 0.35, 3.1), agent.colour, bus_details)
    return solid.bounds()


_TROUSERS = ((30, 35, 60), (25, 25, 28), (150, 130, 95), (90, 90, 95), (60, 70, 120))
_SKIN = ((240, 200, 170), (200, 150, 110), (140, 95, 65), (90, 60, 45))


def draw_person(
    b: Billboard, p: Painter, colour: Sequence[float], pose: float, base: float = 0.0, seated: bool = False
) -> None:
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
            b.poly(
                [(-0.15, shoulder + 0.16), (0.17, shoulder + 0.16), (0.12, shoulder + 0.3), (-0.11, shoulder + 0.3)],
                p.lit((40, 40, 45) if k % 2 else (230, 230, 230)),
            )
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
    b.poly(
        [(-0.12, 0.92 * height), (0.12, 0.92 * height), (0.09, 0.99 * height), (-0.09, 0.99 * height)],
        p.lit((40, 30, 25) if k % 3 else (150, 120, 70)),
    )
    if k % 4 == 0:  # a bag
        b.rect(0.22, hip - 0.05, 0.42, hip + 0.2, p.lit((70, 50, 40)))


def draw_rider(p: Painter, agent: Agent, x: float) -> tuple[tuple, tuple]:
    """Returns the boxes (u0, v0, u1, v1) of the person and of the bicycle / motorcycle."""
    motor = agent.kind == "motorcycle"
    cf = 0.25 + 0.5 * agent.pose / 0.5 if agent.pose < 0.5 else 1.0  # how side-on it is seen
    r = 0.32 if motor else 0.34
    half = (1.4 if motor else 1.05) / 2 * cf
    z = agent.z + 0.6
    p.ellipse(*p.uv((x, 0.0, z)), (half + 0.3) * p.scale(z), 0.12 * p.scale(z), p.lit((0, 0, 0), 0.3))
    bike = Billboard(p, x, z)
    tyre = p.lit(_TYRE)
    thick = max(1, round(0.07 * bike.s))
    for dx in (-half, half):
        u, v = bike.pt(dx, r)
        p.ellipse(u, v, max(0.07, r * cf) * bike.s, r * bike.s, tyre, thickness=thick)
        bike.grow([(u - max(0.07, r * cf) * bike.s, v - r * bike.s), (u + max(0.07, r * cf) * bike.s, v + r * bike.s)])
    frame = p.lit(agent.colour if not motor else (50, 50, 55))
    if motor:
        body = p.lit((max(agent.colour[0] - 60, 20), 40, 45))
        bike.poly(
            [(-half * 0.8, r + 0.05), (half * 0.7, r + 0.1), (half * 0.6, r + 0.5), (-half * 0.6, r + 0.45)], body
        )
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
    person = Billboard(p, x, z)
    draw_person(person, p, agent.colour, agent.pose, base=0.95 if motor else 0.9, seated=True)
    return person.bounds(), bike.bounds()


def draw_obstacle(p: Painter, agent: Agent, x: float) -> tuple[float, float, float, float]:
    if agent.kind == "crate":
        solid = Solid(p)
        yaw = (agent.pose - 0.5) * 0.8
        zc = agent.z + 0.5
        shadow(p, x, zc, yaw, 1.1, 0.9)

        def slats(name: str, f: list[Point]) -> None:
            for v in (0.32, 0.66):
                solid.patch(f, 0.0, 1.0, v, v + 0.06, p.lit(agent.colour, 0.6))

        solid.block(block(x, zc, yaw, 1.1, 0.9, 0.0, 0.85), agent.colour, slats)
        return solid.bounds()
    b = Billboard(p, x, agent.z)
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
        b.poly(
            [(x0, 0.62), (x1, 0.62), (min(x1 + 0.12, width / 2), 1.0), (min(x0 + 0.12, width / 2), 1.0)],
            p.lit(agent.colour),
        )
        dx += step
    return b.bounds()


def draw_sign(p: Painter, sign: Sign, x: float) -> tuple[float, float, float, float]:
    """Draws the pole and face; returns the face's box."""
    b = Billboard(p, x, sign.z)
    b.rect(-0.045, 0.0, 0.045, sign.height, p.lit((130, 130, 135)), box=False)
    face = Billboard(p, x, sign.z)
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
LIGHT_TOP = 5.9  # metres above the road


def draw_light(p: Painter, light: Light) -> tuple[float, float, float, float]:
    b = Billboard(p, light.x, light.z)
    dark = p.lit((28, 30, 30))
    top, (w, h) = LIGHT_TOP, _HOUSING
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
        b.poly(
            [
                (cx - sign * 0.3, cy - 0.08),
                (cx + sign * 0.05, cy - 0.08),
                (cx + sign * 0.05, cy - 0.25),
                (cx + sign * 0.35, cy),
                (cx + sign * 0.05, cy + 0.25),
                (cx + sign * 0.05, cy + 0.08),
                (cx - sign * 0.3, cy + 0.08),
            ],
            lit,
        )
    return b.bounds()


def draw_mast(p: Painter, lights: Sequence[Light], right_edge: float) -> None:
    """The pole at the right road edge and the arm the facing heads hang from."""
    grey = p.lit((95, 98, 100))
    z = lights[0].z
    pole = right_edge + 0.6
    b = Billboard(p, pole, z)
    b.rect(-0.13, 0.0, 0.13, LIGHT_TOP + 0.45, grey, box=False)
    a = p.uv((min(light.x for light in lights) - 0.6, LIGHT_TOP + 0.3, z))
    c = p.uv((pole, LIGHT_TOP + 0.3, z))
    p.line(a, c, max(1.0, 0.14 * p.scale(z)), grey)
