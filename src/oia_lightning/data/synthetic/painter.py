"""The drawing primitives of the synthetic scenes: :class:`Painter` projects world points through
the scene's camera and fills shapes on one RGB image, lit for the scene; :class:`Billboard` draws a
flat figure facing the camera in metres; :class:`Solid` draws oriented boxes (vehicles, crates)
from the faces :func:`block` gives. Billboard and Solid keep the pixel bounds of what they drew (the
detection boxes).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import cv2
import numpy as np

from oia_lightning.data.synthetic.scene import CAMERA_HEIGHT, FOCAL, Scene

Colour = tuple[float, float, float]
Point = tuple[float, float, float]  # world (X right, Y up, Z ahead), metres
_SHIFT = 4  # fixed-point bits for cv2 polygons: sub-pixel edges at any size


class Painter:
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
        cv2.ellipse(
            self.img,
            (round(u * s), round(v * s)),
            (max(1, round(ru * s)), max(1, round(rv * s))),
            0,
            0,
            360,
            colour,
            thickness,
            cv2.LINE_AA,
            _SHIFT,
        )

    def line(self, a: tuple[float, float], b: tuple[float, float], width_px: float, colour: Colour) -> None:
        """A thick segment as a polygon (cv2 line widths are whole pixels)."""
        (u0, v0), (u1, v1) = a, b
        du, dv = u1 - u0, v1 - v0
        n = math.hypot(du, dv) or 1.0
        nu, nv = -dv / n * width_px / 2, du / n * width_px / 2
        self.fill([(u0 + nu, v0 + nv), (u1 + nu, v1 + nv), (u1 - nu, v1 - nv), (u0 - nu, v0 - nv)], colour)


class Billboard:
    """A flat figure standing at (x, z) facing the camera: draws in metres (dx right, dy up)."""

    def __init__(self, p: Painter, x: float, z: float):
        self.p = p
        self.u0, self.v0 = p.uv((x, 0.0, z))
        self.s = p.scale(z)
        self.u_min = self.v_min = math.inf
        self.u_max = self.v_max = -math.inf

    def pt(self, dx: float, dy: float) -> tuple[float, float]:
        return self.u0 + dx * self.s, self.v0 - dy * self.s

    def grow(self, pts: Sequence[tuple[float, float]]) -> None:
        """Widen the bounds to take in ``pts`` (pixels) drawn some other way."""
        for u, v in pts:
            self.u_min, self.u_max = min(self.u_min, u), max(self.u_max, u)
            self.v_min, self.v_max = min(self.v_min, v), max(self.v_max, v)

    def poly(self, pts: Sequence[tuple[float, float]], colour: Colour, *, box: bool = True) -> None:
        uv = [self.pt(dx, dy) for dx, dy in pts]
        self.p.fill(uv, colour)
        if box:
            self.grow(uv)

    def rect(self, x0: float, y0: float, x1: float, y1: float, colour: Colour, *, box: bool = True) -> None:
        self.poly([(x0, y0), (x1, y0), (x1, y1), (x0, y1)], colour, box=box)

    def disc(self, dx: float, dy: float, r: float, colour: Colour, *, box: bool = True) -> None:
        u, v = self.pt(dx, dy)
        self.p.disc(u, v, r * self.s, colour)
        if box:
            self.grow([(u - r * self.s, v - r * self.s), (u + r * self.s, v + r * self.s)])

    def seg(
        self, a: tuple[float, float], b: tuple[float, float], width: float, colour: Colour, *, box: bool = True
    ) -> None:
        ua, ub = self.pt(*a), self.pt(*b)
        self.p.line(ua, ub, max(1.0, width * self.s), colour)
        if box:
            self.grow([ua, ub])

    def bounds(self) -> tuple[float, float, float, float]:
        return self.u_min, self.v_min, self.u_max, self.v_max


# Oriented boxes (vehicles, crates): faces as 4 world corners ordered (u0 v0, u1 v0, u1 v1, u0 v1),
# u across the face as seen from outside it, v upwards.


def block(
    x: float, zc: float, yaw: float, w: float, length: float, y0: float, y1: float, lz0: float = 0.0
) -> dict[str, tuple[list[Point], tuple[float, float, float]]]:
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


def face_at(corners: list[Point], u0: float, u1: float, v0: float, v1: float) -> list[Point]:
    """The sub-rectangle [u0, u1] x [v0, v1] of a planar face, as world corners."""
    a, b, _, d = (np.asarray(q) for q in corners)

    def at(u: float, v: float) -> Point:
        q = a + (b - a) * u + (d - a) * v
        return (float(q[0]), float(q[1]), float(q[2]))

    return [at(u0, v0), at(u1, v0), at(u1, v1), at(u0, v1)]


_FACE_SHADE = {"rear": 1.0, "front": 1.0, "left": 0.78, "right": 0.78, "top": 1.12}


class Solid:
    """Draws oriented boxes; keeps the pixel bounds of everything it drew."""

    def __init__(self, p: Painter):
        self.p = p
        self.pts: list[tuple[float, float]] = []
        self.cam = (p.cam_x, CAMERA_HEIGHT, 0.0)

    def block(
        self, faces: dict, colour: Sequence[float], details: Callable[[str, list[Point]], None] | None = None
    ) -> None:
        for name, (corners, n) in faces.items():
            centre = np.mean(np.asarray(corners), axis=0)
            to_cam = np.asarray(self.cam) - centre
            if float(np.dot(n, to_cam)) <= 1e-6:
                continue  # faces away from the camera
            self.pts += self.p.fill3d(corners, self.p.lit(colour, _FACE_SHADE[name]))
            if details is not None:
                details(name, corners)

    def patch(self, corners: list[Point], u0: float, u1: float, v0: float, v1: float, colour: Colour) -> None:
        self.p.fill3d(face_at(corners, u0, u1, v0, v1), colour)

    def bounds(self) -> tuple[float, float, float, float]:
        a = np.asarray(self.pts)
        return float(a[:, 0].min()), float(a[:, 1].min()), float(a[:, 0].max()), float(a[:, 1].max())


def shadow(p: Painter, x: float, zc: float, yaw: float, w: float, length: float) -> None:
    """The dark patch on the road under an oriented box (a vehicle or crate)."""
    faces = block(x, zc, yaw, w + 0.3, length + 0.2, 0.0, 0.0)
    p.fill3d(faces["top"][0], p.lit((p.scene.road.asphalt,) * 3, 0.35))
