"""The lane-marking labels of the synthetic scenes: :func:`lane_markings` gives, in BDD100K's lane
format, one label per marking that :func:`~oia_lightning.data.synthetic.rendering.render` paints
on the road (the markings and the format are in :mod:`oia_lightning.data.synthetic`).
"""

from __future__ import annotations

from oia_lightning.data.lanes import LANE_CATEGORIES
from oia_lightning.data.synthetic.painter import Painter
from oia_lightning.data.synthetic.scene import Scene, check_scene, road_edges

# What rendering.draw_markings paints, in metres (repeated here, so the labels follow the painting
# without the drawing code changing): lines run from _LINE_NEAR to _LINE_FAR deep, the edge lines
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


def _clip_segment(
    a: tuple[float, float], b: tuple[float, float], width: int, height: int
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


def lane_markings(
    scene: Scene, height: int = 224, width: int = 384, first_id: int = 0, sources: list[str] | None = None
) -> list[dict]:
    """The BDD100K lane labels of what :func:`render` paints on the road of ``scene`` at this size.

    One label per marking (see :mod:`oia_lightning.data.synthetic`), in painting order, with ids
    ``first_id``, ``first_id + 1``, ...: ``{"id", "category", "attributes": {"laneDirection",
    "laneStyle", "laneTypes"}, "poly2d": [{"vertices": [[x, y], [x, y]], "types": "LL", "closed": False}]}``.
    A straight line on the road is a straight segment in the image, so each curve is the centre line
    of its marking, from its near end (or the bottom of the frame) to its far end (or left to right
    for the markings across the road), clipped to the image and rounded to 3 decimals. Depths
    nearer than where the painter starts the lines (1 m) are never projected. ``sources``, when
    given, gets what each label marks, in the same order: ``"edge:left"`` / ``"edge:right"``,
    ``"line:left"`` / ``"line:right"`` (between the ego lane and that side's lane), ``"stop"``,
    ``"crosswalk:near"`` / ``"crosswalk:far"``.
    """
    check_scene(scene)
    p = Painter(scene, height, width)  # the projection the drawing uses
    road = scene.road
    w = road.lane_width
    left_edge, right_edge = road_edges(road)
    labels: list[dict] = []

    def add(
        category: str, style: str, direction: str, a: tuple[float, float], b: tuple[float, float], source: str
    ) -> None:
        """A marking from ground point ``a`` to ``b`` ((X, Z), metres, Z >= _LINE_NEAR)."""
        seg = _clip_segment(p.uv((a[0], 0.0, a[1])), p.uv((b[0], 0.0, b[1])), width, height)
        if seg is None:
            return
        vertices = [[round(min(max(u, 0.0), width - 1.0), 3), round(min(max(v, 0.0), height - 1.0), 3)] for u, v in seg]
        if vertices[0] == vertices[1]:
            return  # less than a thousandth of a pixel of it in the frame
        labels.append(
            {
                "id": str(first_id + len(labels)),
                "category": category,
                "attributes": {"laneDirection": direction, "laneStyle": style, "laneTypes": category},
                "poly2d": [{"vertices": vertices, "types": "L" * len(vertices), "closed": False}],
            }
        )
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
        while x < right_edge - 0.5:  # the stripes rendering.draw_markings paints (same loop)
            x1 = x + _ZEBRA_STRIPE
            x += _ZEBRA_STEP
        for edge, z in (("near", road.crosswalk), ("far", road.crosswalk + _ZEBRA_DEPTH)):
            if x1 is not None and z >= _LINE_NEAR:
                add("crosswalk", "dashed", "vertical", (x0, z), (x1, z), f"crosswalk:{edge}")
    return labels
