"""The LightningDataModule serving BDD100K-format detection frames, with box-aware augmentations.

A batch is a dict of lists (frames may differ in size; torchvision's detectors take lists):

* ``"image"``: B (3, H_i, W_i) uint8 RGB tensors;
* ``"boxes"``: B (N_i, 4) float32, x1, y1, x2, y2 in the served image's pixels (N_i may be 0);
* ``"labels"``: B (N_i,) int64 detector classes (1 = ``labels.DETECTION_CLASSES[0]``);
* ``"colours"``: B (N_i,) int64 traffic-light colours (``data.detection_labels.LIGHT_COLOURS``; 0 for other classes);
* ``"lanes"``: B (len(LANE_CLASSES), H_i, W_i) uint8 lane-marking maps (``data.lanes``), or ``None``
  for a frame without lane labels (a split without a lane label file has none);
* ``"file_name"``: B str.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import albumentations as A
import numpy as np
import torch
from lightning.pytorch import LightningDataModule
from lightning.pytorch.utilities import rank_zero_info
from torch.utils.data import Dataset

from oia_lightning.data.bdd_oia import DatasetError
from oia_lightning.data.datamodule import SplitLoaders
from oia_lightning.data.detection_labels import DetectionFrame, DetectionSplit, read_detection_split
from oia_lightning.data.lanes import (
    LANE_FILE,
    LaneMarking,
    find_lane_file,
    flip_lane_targets,
    lane_targets,
    read_lane_labels,
)
from oia_lightning.data.transforms import FLIP_STEP, AugmentConfig, decode_image, to_tensor, transform_steps
from oia_lightning.labels import DETECTION_CLASSES

_STAGE_SPLITS = {"fit": ("train", "val"), "validate": ("val",), "test": ("test",)}


class Transformed(NamedTuple):
    """A frame after :class:`DetectionTransform`: image (H, W, 3) uint8, boxes (N, 4) float32,
    labels and colours (N,) int64, lane maps (H, W, K) uint8 or None."""

    image: np.ndarray
    boxes: np.ndarray
    labels: np.ndarray
    colours: np.ndarray
    lanes: np.ndarray | None


class DetectionTransform:
    """Resize, augment and (with probability ``hflip``) mirror a frame; its boxes and lane maps follow.

    Boxes that leave the frame are clipped; those left with no area are dropped with their labels
    and colours. A mirrored frame's lane maps swap left and right.

    Args:
        image_size: (H, W) to resize to; None keeps the native size (what the frozen OIA
            backbone sees, which never resizes).
        augment: albumentations entries, as for the OIA data (``oia_lightning.data.transforms``).
        hflip: probability of a horizontal flip (the boxes are mirrored with the image).
        seed: seed of the random transforms; None takes it from torch's seed.
    """

    def __init__(
        self,
        image_size: tuple[int, int] | None = None,
        augment: Sequence[Mapping[str, Any]] | None = None,
        hflip: float = 0.0,
        seed: int | None = None,
    ) -> None:
        steps = transform_steps(image_size, augment, hflip)
        self.compose: A.Compose | None = None
        if steps:
            boxes = A.BboxParams(
                format="pascal_voc", label_fields=["labels", "colours"], clip=True, filter_invalid_bboxes=True
            )
            try:
                self.compose = A.Compose(steps, bbox_params=boxes, strict=True, save_applied_params=True)
            except ValueError as e:
                raise ValueError(f"augment: {e}") from None
            self.set_random_seed(torch.initial_seed() if seed is None else seed)

    def set_random_seed(self, seed: int) -> None:
        """Reseed the random transforms (each DataLoader worker calls this with its own seed)."""
        if self.compose is not None:
            self.compose.set_random_seed(seed % 2**32)

    def __call__(
        self,
        image: np.ndarray,
        boxes: np.ndarray,
        labels: np.ndarray,
        colours: np.ndarray | None = None,
        lanes: np.ndarray | None = None,
    ) -> Transformed:
        """image (H, W, 3) uint8, boxes (N, 4) float32 pixels, labels and colours (N,) (colours
        default to none), lane maps (H, W, K) uint8 or None -> the same after the transform."""
        colours = np.zeros(len(labels), np.int64) if colours is None else colours
        if self.compose is None:
            return Transformed(image, boxes, labels, colours, lanes)
        extra = {} if lanes is None else {"mask": lanes}
        out = self.compose(image=image, bboxes=boxes, labels=labels, colours=colours, **extra)
        kept = np.asarray(out["bboxes"], dtype=np.float32).reshape(-1, 4)
        if lanes is not None:
            lanes = out["mask"]
            if any(name == FLIP_STEP for name, _ in out["applied_transforms"]):
                lanes = flip_lane_targets(lanes)
        labels, colours = (np.asarray(out[k], dtype=np.int64).reshape(-1) for k in ("labels", "colours"))
        return Transformed(out["image"], kept, labels, colours, lanes)


class DetectionDataset(Dataset):
    """The frames of one split.

    Item: ``image`` (3, H, W) uint8, ``boxes`` (N, 4) float32, ``labels`` and ``colours`` (N,) int64,
    ``lanes`` (K, H, W) uint8 or None, ``file_name`` str. ``lanes``: {frame name: its lane markings}
    for the frames that have lane labels (None: no frame has).
    """

    def __init__(
        self,
        frames: Sequence[DetectionFrame],
        transform: DetectionTransform | None = None,
        lanes: Mapping[str, tuple[LaneMarking, ...]] | None = None,
    ) -> None:
        self.frames = list(frames)
        self.transform = transform
        self.lanes = lanes

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, index: int) -> dict[str, Any]:
        frame = self.frames[index]
        image = decode_image(frame.image_path)
        boxes = np.asarray(frame.boxes, dtype=np.float32).reshape(-1, 4)
        labels = np.asarray(frame.classes, dtype=np.int64)
        colours = np.asarray(frame.colours or (0,) * len(labels), dtype=np.int64)
        if image.shape[:2] != (frame.height, frame.width):
            raise DatasetError(
                f"{frame.image_path}: decoded as {image.shape[1]}x{image.shape[0]}, its header says {frame.width}x{frame.height}."
            )
        markings = None if self.lanes is None else self.lanes.get(frame.name)
        lanes = None if markings is None else lane_targets(markings, frame.height, frame.width)
        if self.transform is not None:
            image, boxes, labels, colours, lanes = self.transform(image, boxes, labels, colours, lanes)
        return {
            "image": to_tensor(image),
            "boxes": torch.from_numpy(np.ascontiguousarray(boxes)),
            "labels": torch.from_numpy(np.ascontiguousarray(labels)),
            "colours": torch.from_numpy(np.ascontiguousarray(colours)),
            "lanes": None if lanes is None else torch.from_numpy(np.ascontiguousarray(lanes.transpose(2, 0, 1))),
            "file_name": frame.name,
        }


def collate(items: list[dict[str, Any]]) -> dict[str, list]:
    """Items -> a batch of lists (see the module docstring)."""
    return {key: [item[key] for item in items] for key in ("image", "boxes", "labels", "colours", "lanes", "file_name")}


class DetectionDataModule(SplitLoaders, LightningDataModule):
    """BDD100K detection labels (or the boxes ``oia data synth`` writes) for training the detector.

    Args:
        root: BDD100K (``images/100k/{split}``, ``labels/det_20/det_{split}.json``) or a folder made
            by ``oia data synth``; see ``oia_lightning.data.detection_labels`` for the layouts read.
        batch_size: frames per batch.
        num_workers: DataLoader worker processes (each seeds its own augmentations).
        image_size: (H, W) to resize every frame to; None keeps the native size.
        hflip: probability of mirroring a training frame (boxes follow).
        augment: extra training augmentations (albumentations entries, see
            ``oia_lightning.data.transforms``); boxes follow the geometric ones.
        labels: label file pattern under ``root`` with ``{split}``, for other layouts.
        images: image folder pattern under ``root`` with ``{split}``, for other layouts.
        lanes: lane label file pattern under ``root`` with ``{split}`` (default BDD100K's
            ``labels/lane/polygons/lane_{split}.json``, which ``oia data synth`` writes too); a split
            without that file has no lane maps; ``null`` never reads lane labels.
        pin_memory: pin batches in page-locked memory (for faster copies to a GPU).
    """

    collate_fn = staticmethod(collate)

    def __init__(
        self,
        root: str = "data/synthetic",
        batch_size: int = 4,
        num_workers: int = 2,
        image_size: tuple[int, int] | None = None,
        hflip: float = 0.5,
        augment: AugmentConfig | None = None,
        labels: str | None = None,
        images: str | None = None,
        lanes: str | None = LANE_FILE,
        pin_memory: bool = False,
    ) -> None:
        super().__init__()
        self.save_hyperparameters()
        if batch_size < 1 or num_workers < 0:
            raise ValueError(f"batch_size must be >= 1 and num_workers >= 0, got {batch_size} and {num_workers}")
        self.root = Path(root).expanduser()
        # Built now, so that a bad augment config fails at construction rather than mid-epoch.
        self.train_transform = DetectionTransform(image_size, augment, hflip)
        self.eval_transform = DetectionTransform(image_size)
        self._splits: dict[str, DetectionSplit] = {}
        self._datasets: dict[str, DetectionDataset] = {}

    @property
    def classes(self) -> tuple[str, ...]:
        return DETECTION_CLASSES

    def setup(self, stage: str | None = None) -> None:
        """Read the label files the stage needs (train, val and test when ``stage`` is None)."""
        for split in _STAGE_SPLITS.get(stage or "", ("train", "val", "test")):
            self.dataset(split)

    def split_data(self, split: str) -> DetectionSplit:
        """The parsed labels of ``split`` (read once; what was dropped is reported then)."""
        if split not in self._splits:
            data = read_detection_split(self.root, split, self.hparams.labels, self.hparams.images)
            if not data.frames:
                raise DatasetError(f"{data.label_file}: no usable frames ({data.summary()}).")
            rank_zero_info(f"Detection {split}: {data.summary()}")
            self._splits[split] = data
        return self._splits[split]

    def dataset(self, split: str) -> DetectionDataset:
        if split not in self._datasets:
            transform = self.train_transform if split == "train" else self.eval_transform
            self._datasets[split] = DetectionDataset(self.split_data(split).frames, transform, self.lane_labels(split))
        return self._datasets[split]

    def lane_labels(self, split: str) -> dict[str, tuple[LaneMarking, ...]] | None:
        """The lane markings of ``split``'s frames by name, or None without a lane label file."""
        pattern = self.hparams.lanes
        path = None if pattern is None else find_lane_file(self.root, split, pattern)
        if path is None:
            return None
        lanes = read_lane_labels(path)
        frames = self.split_data(split).frames
        rank_zero_info(
            f"Lane markings {split}: {path}: {sum(f.name in lanes for f in frames)} of {len(frames)} frames labelled"
        )
        return lanes
