"""What makes each explanation true: the cause side file of the synthetic scenes, written and read.

BDD-OIA has no cause annotations; the synthetic scenes know them, because their labels are decided
by rules over the drawn objects (:func:`oia_lightning.data.synthetic.reasons_for`). ``oia data
synth`` writes them beside the other labels, at ``labels/causes/causes_{split}.json``: a JSON list of
frames, every frame of the split listed, each with the explanations that are on::

    [{"name": "3f9a1c2e-0b7d44a1.jpg",
      "explanations": {
        "s_traffic_light": {"objects": [{"id": "12", "category": "traffic light",
                                         "box2d": {"x1": 180.2, "y1": 40.0, "x2": 188.9, "y2": 61.3}}],
                            "lanes": []},
        "no_l_solid_line": {"objects": [], "lanes": [{"id": "7", "category": "single white",
                                                      "vertices": [[150.2, 80.4], [12.0, 223.0]]}]},
        "f_road_clear": null}}]

* ``objects``: the drawn things that make it true, each with its BDD100K box label ``id`` in
  ``labels/det_20/det_{split}.json`` and that box (pixels); a cone, crate or barrier ("obstacle:
  others") has no BDD100K class, hence ``"id": null`` and its drawn box;
* ``lanes``: the lane markings (ids in ``labels/lane/polygons/lane_{split}.json``, with their
  curve's vertices, pixels) that make it true: the solid or double line towards a side lane;
* ``null``: the explanation has no single cause: an absence ("the road is clear", "no lane on the
  left") or the painted turn arrow, which has no label.

An explanation whose causes are all out of the frame keeps its entry with empty lists.
:func:`read_causes` reads the file back; malformed records raise
:class:`~oia_lightning.data.bdd_oia.DatasetError` naming the file, the frame and the explanation.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from oia_lightning.data.bdd_oia import DatasetError, load_json
from oia_lightning.labels import EXPLANATION_KEYS

CAUSES_FILE = "labels/causes/causes_{split}.json"

Box = tuple[float, float, float, float]


def causes_path(root: str | os.PathLike[str], split: str) -> Path:
    """Where ``oia data synth`` writes the causes of ``split`` under the data root ``root``."""
    return Path(root) / CAUSES_FILE.format(split=split)


@dataclass(frozen=True)
class Cause:
    """The causes of one explanation in one frame: the boxes (pixels) of the objects that make it
    true, their BDD100K label ids (None: no BDD100K class), and the ids and curves (vertices in
    pixels) of the lane markings."""

    boxes: tuple[Box, ...] = ()
    object_ids: tuple[str | None, ...] = ()
    lane_ids: tuple[str, ...] = ()
    lanes: tuple[tuple[tuple[float, float], ...], ...] = ()


def cause_entries(
    reasons: Mapping[str, Sequence[str]],
    objects: Sequence[tuple[str, str | None, str | None, Box]],
    lanes: Sequence[tuple[str, str, str, Sequence[Sequence[float]]]],
) -> dict:
    """One frame's ``"explanations"`` object (the format above).

    ``reasons``: each explanation that is on, with the sources that make it true (empty: no single
    cause); ``objects``: the frame's drawn boxes as ``(source, label id or None, category, box)``;
    ``lanes``: its lane labels as ``(source, id, category, vertices)``. A source that drew several boxes (a
    rider and its bicycle) gives each of them.
    """
    entries: dict = {}
    for key in EXPLANATION_KEYS:
        if key not in reasons:
            continue
        sources = list(reasons[key])
        if not sources:
            entries[key] = None
            continue
        entries[key] = {
            "objects": [
                {
                    "id": label_id,
                    "category": category,
                    "box2d": {"x1": box[0], "y1": box[1], "x2": box[2], "y2": box[3]},
                }
                for source, label_id, category, box in objects
                if source in sources
            ],
            "lanes": [
                {"id": lane_id, "category": category, "vertices": [list(v) for v in vertices]}
                for source, lane_id, category, vertices in lanes
                if source in sources
            ],
        }
    return entries


def _box(where: str, item: object) -> Box:
    box = item.get("box2d") if isinstance(item, dict) else None
    try:
        values = tuple(float(box[k]) for k in ("x1", "y1", "x2", "y2"))  # type: ignore[index]
    except (TypeError, KeyError, ValueError):
        raise DatasetError(f"{where}: expected 'box2d' with numbers x1, y1, x2, y2, got {box!r}.") from None
    if not all(math.isfinite(v) for v in values) or values[2] < values[0] or values[3] < values[1]:
        raise DatasetError(f"{where}: box2d {box!r} is not a box (x1 <= x2, y1 <= y2, finite).")
    return values  # type: ignore[return-value]


def _vertices(where: str, vertices: object) -> tuple[tuple[float, float], ...]:
    try:
        points = tuple((float(x), float(y)) for x, y in vertices)  # type: ignore[union-attr]
    except (TypeError, ValueError):
        raise DatasetError(f"{where}: 'vertices' must be a list of [x, y] numbers, got {vertices!r}.") from None
    if not all(math.isfinite(v) for p in points for v in p):
        raise DatasetError(f"{where}: 'vertices' must be finite, got {vertices!r}.")
    return points


def read_causes(path: str | os.PathLike[str]) -> dict[str, dict[str, Cause | None]]:
    """The cause file at ``path``: {frame name: {explanation key: :class:`Cause`, or None for no
    single cause}}, with only the explanations that are on.

    Raises:
        DatasetError: the file is malformed (the message names the file, the frame and the explanation).
    """
    path = Path(path)
    data = load_json(path)
    if not isinstance(data, list):
        raise DatasetError(
            f"{path}: expected a list of frames ({{'name', 'explanations'}}), got {type(data).__name__}."
        )
    frames: dict[str, dict[str, Cause | None]] = {}
    for i, frame in enumerate(data):
        if not isinstance(frame, dict) or not isinstance(frame.get("name"), str):
            raise DatasetError(f"{path}: frame {i}: expected an object with a 'name' string.")
        where = f"{path}: frame {frame['name']}"
        entries = frame.get("explanations")
        if not isinstance(entries, dict):
            raise DatasetError(f"{where}: 'explanations' is {type(entries).__name__}, expected an object.")
        causes: dict[str, Cause | None] = {}
        for key, entry in entries.items():
            at = f"{where}: {key}"
            if key not in EXPLANATION_KEYS:
                raise DatasetError(f"{at}: not an explanation key ({', '.join(EXPLANATION_KEYS)}).")
            if entry is None:
                causes[key] = None
                continue
            objects, lanes = (entry.get(k) if isinstance(entry, dict) else None for k in ("objects", "lanes"))
            if not isinstance(objects, list) or not isinstance(lanes, list):
                raise DatasetError(f"{at}: expected null or an object with 'objects' and 'lanes' lists.")
            ids = []
            for j, item in enumerate(objects):
                label_id = item.get("id") if isinstance(item, dict) else None
                if label_id is not None and not isinstance(label_id, str):
                    raise DatasetError(f"{at}: objects[{j}]: 'id' is {label_id!r}, expected a string or null.")
                ids.append(label_id)
            boxes = tuple(_box(f"{at}: objects[{j}]", item) for j, item in enumerate(objects))
            lane_ids, curves = [], []
            for j, item in enumerate(lanes):
                if not isinstance(item, dict) or not isinstance(item.get("id"), str):
                    raise DatasetError(f"{at}: lanes[{j}]: expected an object with an 'id' string.")
                lane_ids.append(item["id"])
                curves.append(_vertices(f"{at}: lanes[{j}]", item.get("vertices", [])))
            causes[key] = Cause(boxes, tuple(ids), tuple(lane_ids), tuple(curves))
        frames[frame["name"]] = causes
    return frames
