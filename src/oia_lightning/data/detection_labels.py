"""Reading BDD100K detection labels (docs/BDD-OIA-FACTS.md section 7) for training the detector.

A label file is a JSON list of frames (or a Scalabel object ``{"frames": [...]}``)::

    [{"name": "b1c66a42-6f7d68ca.jpg",
      "labels": [{"category": "car", "box2d": {"x1": 45.2, "y1": 254.5, "x2": 357.8, "y2": 487.9}}, ...]}]

Both class-name sets are read: the current one (``labels.DETECTION_CLASSES``) and the older
releases' ("person", "bike", "motor", through ``labels.DETECTION_CLASS_ALIASES``). A frame with
no labels is kept: it is a negative (background only).

A traffic light's ``attributes.trafficLightColor`` is read into :data:`LIGHT_COLOURS` (the detector's
colour head learns it): BDD100K's documented names (``red``, ``green``, ``yellow``, ``none``) and the
short codes its det_20 files use (``R``, ``G``, ``Y``, ``NA``), any case. A light without the
attribute has colour ``none``; another value is malformed.

Bad input, counted per split and reported once (:meth:`DetectionSplit.summary`):

* a box reaching outside its image is clipped to it (the image size is read from the image
  file's header);
* a box with no area (after clipping) is dropped;
* a label of another category (BDD100K's "other vehicle", "trailer", the old releases' "lane" and
  "drivable area", ...) is dropped;
* a frame whose image is missing, or listed twice, is dropped.

Anything malformed (not JSON, a frame without a name, a box2d without four numbers, ...) raises
:class:`~oia_lightning.data.bdd_oia.DatasetError` naming the file and the frame.

Where the files are under a data root (the first that exists):

* labels: ``labels/det_20/det_{split}.json`` (BDD100K 2020 and ``oia data synth``), then
  ``labels/bdd100k_labels_images_{split}.json`` (the older release);
* images: ``images/100k/{split}`` (BDD100K), then ``data`` (``oia data synth``), then the root.
"""

from __future__ import annotations

import json
import math
import os
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from PIL import Image

from oia_lightning.data.bdd_oia import DatasetError, load_json
from oia_lightning.labels import DETECTION_CLASS_ALIASES, DETECTION_CLASSES

LABEL_FILES = ("labels/det_20/det_{split}.json", "labels/bdd100k_labels_images_{split}.json")
IMAGE_DIRS = ("images/100k/{split}", "data", ".")
BOX_KEYS = ("x1", "y1", "x2", "y2")

# Why a box or a frame is left out, or changed (the keys of ``DetectionSplit.counts``).
CLIPPED = "boxes clipped to the image"
ZERO_AREA = "zero-area boxes dropped"
UNKNOWN_CATEGORY = "labels of other categories dropped"
MISSING_IMAGE = "frames without an image dropped"
DUPLICATE = "duplicate frames dropped"

LIGHT_COLOURS = ("none", "red", "green", "yellow")  # the colour head's classes, in this order
_COLOUR_NAMES = {"none": 0, "na": 0, "n/a": 0, "red": 1, "r": 1, "green": 2, "g": 2, "yellow": 3, "y": 3}

#: Category name (either naming) -> detector class index (1-based; 0 is background).
CLASS_INDEX: dict[str, int] = {name: i + 1 for i, name in enumerate(DETECTION_CLASSES)}
CLASS_INDEX.update({old: CLASS_INDEX[new] for old, new in DETECTION_CLASS_ALIASES.items()})
LIGHT_CLASS = CLASS_INDEX["traffic light"]


@dataclass(frozen=True)
class DetectionFrame:
    """One image and its boxes.

    ``boxes`` are (x1, y1, x2, y2) pixels inside the image (positive area); ``classes`` the
    detector class of each (1 = ``DETECTION_CLASSES[0]``; 0 is background). Both empty for a
    frame without objects. ``colours``: per box, its traffic-light colour as an index in
    ``LIGHT_COLOURS`` (0, ``none``, for every other class).
    """

    name: str
    image_path: Path
    width: int
    height: int
    boxes: tuple[tuple[float, float, float, float], ...] = ()
    classes: tuple[int, ...] = ()
    colours: tuple[int, ...] = ()


@dataclass
class DetectionSplit:
    """The usable frames of one label file, and what was changed or left out."""

    split: str
    label_file: Path
    image_dir: Path
    frames: list[DetectionFrame]
    counts: Counter = field(default_factory=Counter)  # CLIPPED, ZERO_AREA, ... -> how many
    other_categories: Counter = field(default_factory=Counter)  # dropped category name -> labels

    @property
    def num_boxes(self) -> int:
        return sum(len(f.boxes) for f in self.frames)

    def summary(self) -> str:
        """One line: frames and boxes kept, then each kind of change or drop with its count."""
        negatives = sum(1 for f in self.frames if not f.boxes)
        line = f"{self.label_file}: {len(self.frames)} frames ({negatives} without objects), {self.num_boxes} boxes"
        notes = []
        for key in (CLIPPED, ZERO_AREA, UNKNOWN_CATEGORY, MISSING_IMAGE, DUPLICATE):
            if self.counts[key]:
                note = f"{self.counts[key]} {key}"
                if key == UNKNOWN_CATEGORY:
                    note += " (" + ", ".join(f"{n} {c}" for c, n in self.other_categories.most_common()) + ")"
                notes.append(note)
        return line + ("; " + "; ".join(notes) if notes else "")


# ----------------------------------------------------------------------------- files
def find_label_file(root: str | os.PathLike[str], split: str, pattern: str | None = None) -> Path | None:
    """The detection label file of ``split`` under ``root``: ``pattern`` (with ``{split}``) when
    given, else the first of ``LABEL_FILES`` that exists; None when there is none."""
    root = Path(root)
    for p in (pattern,) if pattern else LABEL_FILES:
        path = root / p.format(split=split)
        if path.is_file():
            return path
    return None


def find_image_dir(root: str | os.PathLike[str], split: str, pattern: str | None = None) -> Path:
    """The folder of ``split``'s images: ``pattern`` (with ``{split}``) when given, else the first
    of ``IMAGE_DIRS`` that exists."""
    root = Path(root)
    for p in (pattern,) if pattern else IMAGE_DIRS:
        path = root / p.format(split=split)
        if path.is_dir():
            return path
    raise DatasetError(f"No image folder for the {split} split under {root} (looked for {', '.join(IMAGE_DIRS)}).")


# --------------------------------------------------------------------------- parsing
def _load_frames(path: Path) -> list[Any]:
    data = load_json(path)
    if isinstance(data, dict) and isinstance(data.get("frames"), list):
        data = data["frames"]
    if not isinstance(data, list):
        raise DatasetError(f"{path}: expected a list of frames ({{'name', 'labels'}}), got {type(data).__name__}.")
    return data


def _image_size(path: Path) -> tuple[int, int] | None:
    """(width, height) from the image file's header, or None when it cannot be read."""
    try:
        with Image.open(path) as im:
            return im.size
    except (OSError, ValueError):
        return None


def _box(where: str, label: dict) -> tuple[float, float, float, float]:
    box = label.get("box2d")
    if not isinstance(box, dict):
        raise DatasetError(f"{where}: a {label['category']!r} label without a box2d object.")
    values = []
    for key in BOX_KEYS:
        v = box.get(key)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise DatasetError(f"{where}: box2d.{key} is {json.dumps(v)}, expected a finite number.")
        values.append(float(v))
    return tuple(values)  # type: ignore[return-value]


def _light_colour(where: str, label: dict) -> int:
    attributes = label.get("attributes")
    value = attributes.get("trafficLightColor") if isinstance(attributes, dict) else None
    if value is None:
        return 0
    index = _COLOUR_NAMES.get(value.lower()) if isinstance(value, str) else None
    if index is None:
        raise DatasetError(
            f"{where}: trafficLightColor is {json.dumps(value)}, expected one of red, green, yellow, none "
            f"(or BDD100K's short codes R, G, Y, NA)."
        )
    return index


def read_detection_labels(
    label_file: str | os.PathLike[str], image_dir: str | os.PathLike[str], split: str = ""
) -> DetectionSplit:
    """Parse one BDD100K detection label file whose images are in ``image_dir``.

    Raises:
        DatasetError: the file is malformed (the message names the file and the frame).
    """
    path, image_dir = Path(label_file), Path(image_dir)
    out = DetectionSplit(split, path, image_dir, frames=[])
    seen: set[str] = set()
    for i, frame in enumerate(_load_frames(path)):
        if not isinstance(frame, dict) or not isinstance(frame.get("name"), str) or not frame["name"]:
            raise DatasetError(
                f"{path}: frame {i}: expected an object with a 'name' string, got {json.dumps(frame)[:80]}."
            )
        name = frame["name"]
        where = f"{path}: frame {i} ({name})"
        labels = frame.get("labels") or []  # null or absent: a frame without objects
        if not isinstance(labels, list):
            raise DatasetError(f"{where}: 'labels' is {type(labels).__name__}, expected a list.")
        raw = []  # checked before the image: a malformed file is reported whatever is on disk
        for j, label in enumerate(labels):
            at = f"{where}, label {j}"
            if not isinstance(label, dict) or not isinstance(label.get("category"), str):
                raise DatasetError(f"{at}: expected an object with a 'category' string, got {json.dumps(label)[:80]}.")
            cls = CLASS_INDEX.get(label["category"])
            colour = _light_colour(at, label) if cls == LIGHT_CLASS else 0
            raw.append((label["category"], cls, None if cls is None else _box(at, label), colour))
        if name in seen:
            out.counts[DUPLICATE] += 1
            continue
        seen.add(name)
        image_path = image_dir / name
        size = _image_size(image_path)
        if size is None:
            out.counts[MISSING_IMAGE] += 1
            continue
        width, height = size
        boxes, classes, colours = [], [], []
        for category, cls, box, colour in raw:
            if cls is None:
                out.counts[UNKNOWN_CATEGORY] += 1
                out.other_categories[category] += 1
                continue
            x1, y1, x2, y2 = box
            clipped = (
                min(max(x1, 0.0), width),
                min(max(y1, 0.0), height),
                min(max(x2, 0.0), width),
                min(max(y2, 0.0), height),
            )
            if clipped[2] <= clipped[0] or clipped[3] <= clipped[1]:
                out.counts[ZERO_AREA] += 1
                continue
            if clipped != box:
                out.counts[CLIPPED] += 1
            boxes.append(clipped)
            classes.append(cls)
            colours.append(colour)
        out.frames.append(DetectionFrame(name, image_path, width, height, tuple(boxes), tuple(classes), tuple(colours)))
    return out


def read_detection_split(
    root: str | os.PathLike[str], split: str, labels: str | None = None, images: str | None = None
) -> DetectionSplit:
    """The detection frames of ``split`` under a data root (see the module docstring for where
    files are looked for; ``labels`` and ``images`` are patterns with ``{split}`` that override it)."""
    root = Path(root).expanduser()
    if not root.is_dir():
        raise DatasetError(
            f"Detection data root {root} does not exist: expected BDD100K, or a folder made by `oia data synth`."
        )
    label_file = find_label_file(root, split, labels)
    if label_file is None:
        tried = [labels] if labels else list(LABEL_FILES)
        raise DatasetError(
            f"No detection labels for the {split} split under {root}: expected "
            + " or ".join(p.format(split=split) for p in tried)
            + f". `oia data synth --out {root}` writes synthetic scenes with boxes."
        )
    return read_detection_labels(label_file, find_image_dir(root, split, images), split)
