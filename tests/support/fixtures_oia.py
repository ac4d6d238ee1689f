"""Tiny BDD-OIA folders written in the released formats (for the data-layer tests).

Labels are built from keys (``labels.ACTION_KEYS`` / ``EXPLANATION_KEYS``), never from indices.
"""

from __future__ import annotations

import json
import random
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from oia_lightning.data.bdd_oia import ACTIONS_FILE, GT_FILE, REASONS_FILE
from oia_lightning.labels import ACTION_KEYS, EXPLANATION_KEYS

H, W = 32, 48  # tiny frames keep the tests fast


def actions(*keys: str, confuse: int | None = None) -> list[int]:
    """A 4-bit action vector with ``keys`` set; 5 bits when ``confuse`` is given."""
    bits = [int(k in keys) for k in ACTION_KEYS]
    return bits if confuse is None else [*bits, confuse]


def reasons(*keys: str) -> list[int]:
    """A 21-bit explanation vector with ``keys`` set."""
    return [int(k in keys) for k in EXPLANATION_KEYS]


@dataclass
class Rec:
    """One image's labels as the release stores them."""

    name: str
    category: list[int] = field(default_factory=lambda: actions("forward"))
    reason: list[int] = field(default_factory=lambda: reasons("f_road_clear"))
    width: int = W
    height: int = H


def write_jpeg(path: Path, height: int = H, width: int = W, *, mark_left: bool = False, value: int = 90) -> Path:
    """A flat grey JPEG; ``mark_left`` makes the left half white and the right half black."""
    image = np.full((height, width, 3), value, np.uint8)
    if mark_left:
        image[:, : width // 2] = 255
        image[:, width // 2 :] = 0
    path.parent.mkdir(parents=True, exist_ok=True)
    ok, data = cv2.imencode(".jpg", image)
    assert ok
    path.write_bytes(data.tobytes())
    return path


def write_release(folder: Path, split: str, recs: list[Rec], *, seed: int = 0) -> tuple[Path, Path]:
    """The release's actions/reasons pair, with ``images``, ``annotations`` and the reasons
    list each in a different order and ids that are not list positions."""
    rng = random.Random(seed)
    ids = [100 + 7 * i for i in range(len(recs))]
    images = [{"file_name": r.name, "id": i, "width": r.width, "height": r.height} for r, i in zip(recs, ids)]
    annotations = [{"id": i, "category": r.category} for r, i in zip(recs, ids)]
    rng.shuffle(images)
    rng.shuffle(annotations)
    reason_list = [{"file_name": r.name, "reason": r.reason} for r in reversed(recs)]
    folder.mkdir(parents=True, exist_ok=True)
    a = folder / ACTIONS_FILE.format(split=split)
    b = folder / REASONS_FILE.format(split=split)
    a.write_text(json.dumps({"images": images, "annotations": annotations}))
    b.write_text(json.dumps(reason_list))
    return a, b


def write_gt(folder: Path, split: str, recs: list[Rec]) -> Path:
    """The ``gt_4a_21r_{split}.json`` variant, keyed by image stem."""
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / GT_FILE.format(split=split)
    path.write_text(json.dumps({Path(r.name).stem: {"actions": r.category, "reason": r.reason} for r in recs}))
    return path


def default_recs(split: str, n: int = 4) -> list[Rec]:
    """``n`` varied records of ``split`` (mixed 4- and 5-bit categories, no confuse bit set)."""
    kinds = [
        (actions("forward"), reasons("f_road_clear")),
        (actions("stop", confuse=0), reasons("s_obstacle_car", "s_traffic_light")),
        (actions("forward", "left"), reasons("f_follow_traffic", "l_on_turn_lane", "no_r_lane")),
        (actions("stop", "right", confuse=0), reasons("s_obstacle_person", "r_front_car_turning", "no_l_solid_line")),
    ]
    return [Rec(f"{split}{i:03d}-0000000{i % 10}.jpg", *kinds[i % len(kinds)]) for i in range(n)]


def make_root(
    root: Path,
    splits: dict[str, list[Rec]] | None = None,
    *,
    labels_in_data: bool = False,
    gt: bool = False,
    write_images: bool = True,
) -> Path:
    """A dataset folder: images in ``root/data``, label files at the root (or in ``data/``)."""
    splits = splits if splits is not None else {s: default_recs(s) for s in ("train", "val", "test")}
    label_dir = root / "data" if labels_in_data else root
    for split, recs in splits.items():
        if gt:
            write_gt(label_dir, split, recs)
        else:
            write_release(label_dir, split, recs)
        if write_images:
            for r in recs:
                write_jpeg(root / "data" / r.name, r.height, r.width)
    return root
