"""BDD100K lane-marking labels: reading them, and rasterising them to the targets of the detector's lane head.

A lane label file (BDD100K: ``labels/lane/polygons/lane_{split}.json``; ``oia data synth`` writes the
same) is a JSON list of frames, each with its lane markings as open ``poly2d`` curves::

    [{"name": "b1c66a42-6f7d68ca.jpg",
      "labels": [{"id": "0", "category": "single white",
                  "attributes": {"laneDirection": "parallel", "laneStyle": "solid", "laneTypes": "single white"},
                  "poly2d": [{"vertices": [[503.7, 438.2], [60.9, 712.4]], "types": "LL", "closed": false}]}]}]

``vertices`` are pixels; ``types`` says per vertex whether it is on the curve (``L``) or a Bezier
control point (``C``). The curve is drawn through all vertices as a polyline (a control point is
close to its curve at the scale of the head's feature map). The categories are BDD100K's
(``LANE_CATEGORIES``); the direction says whether a marking runs along the road (``parallel``:
lane lines, curbs) or across it (``vertical``: stop lines, crosswalks).

What the lane head learns (:data:`LANE_CLASSES`), one binary map each, because a cell can hold
several: the style (solid or dashed) of the parallel markings on the left of the ego vehicle and on
the right, and the vertical ones. The side of a parallel marking is where it meets the bottom of the
frame: left of the image centre is left. Mirroring a frame swaps left and right (:func:`flip_lane_targets`).

Malformed input (not JSON, a frame without a name, a label without a known category, style or
direction, a curve with fewer than two finite vertices) raises
:class:`~oia_lightning.data.bdd_oia.DatasetError` naming the file, the frame and the label.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from oia_lightning.data.bdd_oia import DatasetError, load_json

LANE_FILE = "labels/lane/polygons/lane_{split}.json"
LANE_CATEGORIES = (
    "crosswalk",
    "double other",
    "double white",
    "double yellow",
    "road curb",
    "single other",
    "single white",
    "single yellow",
)
LANE_STYLES = ("solid", "dashed")
LANE_DIRECTIONS = ("parallel", "vertical")
LANE_CLASSES = ("solid_left", "dashed_left", "solid_right", "dashed_right", "crossing")
_FLIP = (2, 3, 0, 1, 4)  # LANE_CLASSES after a horizontal flip


@dataclass(frozen=True)
class LaneMarking:
    """One lane-marking curve: BDD100K's category, style and direction, and its vertices (pixels)."""

    category: str
    style: str
    direction: str
    vertices: tuple[tuple[float, float], ...]

    def lane_class(self, width: float) -> int:
        """Index in :data:`LANE_CLASSES` of this marking in a frame ``width`` pixels wide."""
        if self.direction == "vertical":
            return LANE_CLASSES.index("crossing")
        x_bottom = max(self.vertices, key=lambda v: v[1])[0]
        side = "left" if x_bottom < width / 2 else "right"
        return LANE_CLASSES.index(f"{self.style}_{side}")


def lane_labels_path(root: str | os.PathLike[str], split: str) -> Path:
    """Where BDD100K (and ``oia data synth``) keep the lane labels of ``split`` under ``root``."""
    return Path(root) / LANE_FILE.format(split=split)


def find_lane_file(root: str | os.PathLike[str], split: str, pattern: str | None = None) -> Path | None:
    """The lane label file of ``split`` under ``root`` (``pattern`` with ``{split}`` overrides
    :data:`LANE_FILE`), or None when there is none."""
    path = Path(root) / (pattern or LANE_FILE).format(split=split)
    return path if path.is_file() else None


def _attribute(where: str, label: dict, key: str, allowed: tuple[str, ...]) -> str:
    attributes = label.get("attributes")
    value = attributes.get(key) if isinstance(attributes, dict) else None
    if value not in allowed:
        raise DatasetError(f"{where}: attributes.{key} is {value!r}, expected one of {', '.join(allowed)}.")
    return value


def _vertices(where: str, label: dict) -> list[tuple[tuple[float, float], ...]]:
    curves = label.get("poly2d")
    if not isinstance(curves, list) or not curves:
        raise DatasetError(f"{where}: expected a non-empty 'poly2d' list of curves, got {type(curves).__name__}.")
    out = []
    for c, curve in enumerate(curves):
        vertices = curve.get("vertices") if isinstance(curve, dict) else None
        ok = (
            isinstance(vertices, list)
            and len(vertices) >= 2
            and all(
                isinstance(v, list | tuple)
                and len(v) >= 2
                and all(isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x) for x in v[:2])
                for v in vertices
            )
        )
        if not ok:
            raise DatasetError(f"{where}: poly2d[{c}] needs 'vertices' with at least two finite [x, y] points.")
        out.append(tuple((float(v[0]), float(v[1])) for v in vertices))
    return out


def read_lane_labels(path: str | os.PathLike[str]) -> dict[str, tuple[LaneMarking, ...]]:
    """{frame name: its lane markings} of one lane label file (a frame listed without labels has none).

    Raises:
        DatasetError: the file is malformed (the message names the file, the frame and the label).
    """
    path = Path(path)
    data = load_json(path)
    if isinstance(data, dict) and isinstance(data.get("frames"), list):
        data = data["frames"]
    if not isinstance(data, list):
        raise DatasetError(f"{path}: expected a list of frames ({{'name', 'labels'}}), got {type(data).__name__}.")
    out: dict[str, tuple[LaneMarking, ...]] = {}
    for i, frame in enumerate(data):
        if not isinstance(frame, dict) or not isinstance(frame.get("name"), str) or not frame["name"]:
            raise DatasetError(f"{path}: frame {i}: expected an object with a 'name' string.")
        where = f"{path}: frame {i} ({frame['name']})"
        labels = frame.get("labels") or []
        if not isinstance(labels, list):
            raise DatasetError(f"{where}: 'labels' is {type(labels).__name__}, expected a list.")
        markings = []
        for j, label in enumerate(labels):
            at = f"{where}, label {j}"
            if not isinstance(label, dict) or label.get("category") not in LANE_CATEGORIES:
                got = label.get("category") if isinstance(label, dict) else label
                raise DatasetError(
                    f"{at}: category {got!r} is not a BDD100K lane category ({', '.join(LANE_CATEGORIES)})."
                )
            style = _attribute(at, label, "laneStyle", LANE_STYLES)
            direction = _attribute(at, label, "laneDirection", LANE_DIRECTIONS)
            markings += [LaneMarking(label["category"], style, direction, v) for v in _vertices(at, label)]
        out[frame["name"]] = tuple(markings)
    return out


def lane_targets(
    markings: tuple[LaneMarking, ...], height: int, width: int, thickness: int | None = None
) -> np.ndarray:
    """(height, width, len(LANE_CLASSES)) uint8 0/1: each marking drawn as a polyline into its class's map.

    ``thickness`` in pixels defaults to one 96th of the width (at least 2): thin enough to keep
    neighbouring lines apart, thick enough to survive resizing.
    """
    thickness = max(2, round(width / 96)) if thickness is None else thickness
    maps = np.zeros((len(LANE_CLASSES), height, width), np.uint8)
    for m in markings:
        pts = np.round(np.asarray(m.vertices, np.float64)).astype(np.int32).reshape(-1, 1, 2)
        cv2.polylines(maps[m.lane_class(width)], [pts], isClosed=False, color=1, thickness=thickness)
    return np.ascontiguousarray(maps.transpose(1, 2, 0))


def flip_lane_targets(targets: np.ndarray) -> np.ndarray:
    """The class maps of a mirrored frame whose pixels were already mirrored: left and right swap."""
    return np.ascontiguousarray(targets[..., list(_FLIP)])
