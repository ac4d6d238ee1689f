"""Dashcam video in: every Nth frame of a video file that OpenCV reads, as predict items.

``oia predict ... --data.images drive.mp4 --data.frame_step 5`` predicts frames 0, 5, 10, ...;
each item is named ``<video stem>_<frame index, 6 digits>.jpg`` and carries its ``frame_index``
and ``time_s`` (index / the video's frame rate). A file OpenCV cannot open raises
:class:`~oia_lightning.data.bdd_oia.DatasetError` naming it; a video whose frames stop before the
count its header gives ends with one unreadable item naming it (``oia predict`` prints it as a
skipped line), after every frame it could read.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from torch.utils.data import IterableDataset

from oia_lightning.data.bdd_oia import DatasetError
from oia_lightning.data.transforms import OIATransform, chw_view

VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v")


def is_video(path: str | os.PathLike[str]) -> bool:
    """Whether ``path`` is a file with a video extension (any case)."""
    path = Path(path).expanduser()
    return path.is_file() and path.suffix.lower() in VIDEO_SUFFIXES


def _open(path: Path) -> cv2.VideoCapture:
    capture = cv2.VideoCapture(str(path))
    if not capture.isOpened():
        capture.release()
        raise DatasetError(f"{path}: OpenCV cannot open it as a video.")
    return capture


class VideoFrames(IterableDataset):
    """Every ``step``-th frame of the video at ``path``, decoded in order (one process reads it).

    Item: ``image`` (3, H, W) uint8 (after ``transform``), ``file_name``, ``orig_size`` (2,),
    ``frame_index`` int, ``time_s`` float; at the end, when the video stopped early, one item
    ``{"file_name": <video name>, "unreadable": <why>}``.
    """

    def __init__(self, path: str | os.PathLike[str], step: int = 1, transform: OIATransform | None = None) -> None:
        if step < 1:
            raise ValueError(f"frame_step must be at least 1, got {step}")
        self.path = Path(path).expanduser()
        self.step = step
        self.transform = transform
        capture = _open(self.path)
        self.fps = float(capture.get(cv2.CAP_PROP_FPS)) or 30.0
        self.frame_count = max(int(capture.get(cv2.CAP_PROP_FRAME_COUNT)), 0)  # 0: unknown
        capture.release()
        self.skipped: list[tuple[str, str]] = []

    def __len__(self) -> int:  # the frames it means to give (the header's count)
        return (self.frame_count + self.step - 1) // self.step

    def frame_name(self, index: int) -> str:
        return f"{self.path.stem}_{index:06d}.jpg"

    def __iter__(self) -> Iterator[dict[str, Any]]:
        capture = _open(self.path)
        index = 0
        try:
            while True:
                ok, frame = capture.read()
                if not ok:
                    break
                if index % self.step == 0:
                    yield self._item(cv2.cvtColor(frame, cv2.COLOR_BGR2RGB), index)
                index += 1
        finally:
            capture.release()
        if self.frame_count and index < self.frame_count:
            yield {
                "file_name": self.path.name,
                "unreadable": f"the video ends early: frame {index} of the {self.frame_count} its header gives could not be read",
            }

    def _item(self, image: np.ndarray, index: int) -> dict[str, Any]:
        orig_size = torch.tensor(image.shape[:2], dtype=torch.long)
        if self.transform is not None:
            image = self.transform(image, None, None).image
        return {
            "image": chw_view(image),
            "file_name": self.frame_name(index),
            "orig_size": orig_size,
            "frame_index": index,
            "time_s": round(index / self.fps, 4),
        }
