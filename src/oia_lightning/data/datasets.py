"""The datasets and batches the data module serves: a split's labelled frames, a folder of images,
the padding DDP's evaluation adds, and how a batch is collated (its keys:
:mod:`oia_lightning.data.datamodule`)."""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset, DistributedSampler

from oia_lightning.data.bdd_oia import DatasetError, Sample
from oia_lightning.data.features import CachedSplit, collate_features
from oia_lightning.data.transforms import OIATransform, UnreadableImage, chw_view, decode_image, stack_images
from oia_lightning.labels import ACTION_FLIP, ACTIONS

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")


def _load(
    path: Path,
    transform: OIATransform | None,
    actions: np.ndarray | None = None,
    explanations: np.ndarray | None = None,
    single_action: int | None = None,
    features: CachedSplit | None = None,
    corrupt: Callable[[np.ndarray, str], np.ndarray] | None = None,
) -> dict[str, Any]:
    """Decode and transform one frame into an item; labels (4,) and (21,) float32 or None;
    ``single_action`` an action index (-1 for unknown) or None. With ``features``, the frame's
    cached backbone outputs stand in for it (no decoding, no transform). ``corrupt(frame, file
    name)`` changes the decoded frame first (``oia test --corruptions``)."""
    if features is not None:
        item: dict[str, Any] = features.item(path.name)
    else:
        try:
            image = decode_image(path)
        except UnreadableImage as err:  # reported in the main process: see collate
            return {"file_name": path.name, "unreadable": err.reason}
        orig_size = torch.tensor(image.shape[:2], dtype=torch.long)
        if corrupt is not None:
            image = corrupt(image, path.name)
        if transform is not None:
            out = transform(image, actions, explanations)
            image, actions, explanations = out.image, out.actions, out.explanations
            if out.flipped and single_action is not None and single_action >= 0:
                single_action = ACTION_FLIP.index(single_action)
        # A view of the decoded frame: collate writes it, planar, straight into the batch.
        item = {"image": chw_view(image), "file_name": path.name, "orig_size": orig_size}
    if single_action is not None:
        item["single_action"] = single_action
    if actions is not None:
        item["actions"] = torch.from_numpy(np.ascontiguousarray(actions))
        item["explanations"] = torch.from_numpy(np.ascontiguousarray(explanations))
    return item


class OIADataset(Dataset):
    """The labelled samples of one split.

    Item: ``image`` (3, H, W) uint8, ``actions`` (4,) float32, ``explanations`` (21,) float32,
    ``file_name`` str, ``orig_size`` (2,) long (height, width before resizing). ``corrupt(frame,
    file name) -> frame``, if given, changes each decoded frame before the transform.
    """

    def __init__(
        self,
        samples: Sequence[Sample],
        transform: OIATransform | None = None,
        single_actions: dict[str, int] | None = None,
        features: CachedSplit | None = None,
        corrupt: Callable[[np.ndarray, str], np.ndarray] | None = None,
    ) -> None:
        self.samples = list(samples)
        self.transform = transform
        self.single_actions = single_actions
        self.features = features  # cached backbone outputs served instead of the frames
        self.corrupt = corrupt

    def __len__(self) -> int:
        return len(self.samples)

    def __getitem__(self, index: int) -> dict[str, Any]:
        s = self.samples[index]
        actions = np.asarray(s.actions, dtype=np.float32)
        explanations = np.asarray(s.explanations, dtype=np.float32)
        single = None if self.single_actions is None else self.single_actions.get(s.file_name, -1)
        return _load(s.image_path, self.transform, actions, explanations, single, self.features, self.corrupt)


class ImageFolderDataset(Dataset):
    """The images (JPEG or PNG, any size, any case of extension) directly in ``folder``, sorted
    by name; no labels. Other files are listed in ``skipped`` as (name, reason); hidden files and
    sub-folders are passed over.

    Item: ``image`` (3, H, W) uint8, ``file_name`` str, ``orig_size`` (2,) long; for a file that
    cannot be decoded, ``file_name`` and ``unreadable`` (the reason) instead.
    """

    def __init__(self, folder: str | os.PathLike[str], transform: OIATransform | None = None) -> None:
        folder = Path(folder).expanduser()
        if not folder.is_dir():
            raise DatasetError(f"Image folder {folder} does not exist.")
        files = sorted(p for p in folder.iterdir() if p.is_file() and not p.name.startswith("."))
        self.paths = [p for p in files if p.suffix.lower() in IMAGE_SUFFIXES]
        other = f"not a {', '.join(IMAGE_SUFFIXES)} file"
        self.skipped = [(p.name, other) for p in files if p.suffix.lower() not in IMAGE_SUFFIXES]
        if not self.paths:
            listed = f" ({len(self.skipped)} other files)" if self.skipped else ""
            raise DatasetError(f"Image folder {folder} holds no {', '.join(IMAGE_SUFFIXES)} files{listed}.")
        self.transform = transform

    def __len__(self) -> int:
        return len(self.paths)

    def __getitem__(self, index: int) -> dict[str, Any]:
        return _load(self.paths[index], self.transform)


class EvalShardSampler(DistributedSampler):
    """One DDP rank's share of an evaluation split, in which every sample counts exactly once.

    Like :class:`~torch.utils.data.DistributedSampler` (no shuffling), the split is dealt round
    the ranks, sample ``i`` to rank ``i % world size``, and padded with the first samples again so
    that every rank runs the same number of batches (DDP's forward is a collective). A padding
    sample's index is given as ``index + len(dataset)``: :class:`PaddingMarked` serves it with
    ``padding=True``, which the model's metrics and loss skip. Lightning keeps a sampler that is a
    ``DistributedSampler`` as it is.
    """

    def __init__(self, dataset: Dataset, num_replicas: int, rank: int) -> None:
        super().__init__(dataset, num_replicas=num_replicas, rank=rank, shuffle=False, drop_last=False)

    def __iter__(self):
        n = len(self.dataset)
        positions = range(self.rank, self.total_size, self.num_replicas)
        return iter(p if p < n else p % n + n for p in positions)


class PaddingMarked(Dataset):
    """``dataset`` read through an :class:`EvalShardSampler`: items carry ``padding`` (bool)."""

    def __init__(self, dataset: Dataset) -> None:
        self.dataset = dataset

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, index: int) -> dict[str, Any]:
        n = len(self.dataset)
        item = dict(self.dataset[index % n])
        item["padding"] = index >= n
        return item


def collate(items: list[dict[str, Any]]) -> dict[str, Any]:
    """Items -> a batch (see the module docstring): images stacked when they share a size;
    frames that could not be decoded are left out and listed under ``unreadable``."""
    unreadable = [(item["file_name"], item["unreadable"]) for item in items if "unreadable" in item]
    items = [item for item in items if "unreadable" not in item]
    batch: dict[str, Any] = {
        "file_name": [item["file_name"] for item in items],
        "orig_size": torch.stack([item["orig_size"] for item in items])
        if items
        else torch.empty((0, 2), dtype=torch.long),
    }
    if unreadable:
        batch["unreadable"] = unreadable
    if not items:
        return batch
    if "image" in items[0]:
        images = [item["image"] for item in items]
        same_size = all(im.shape == images[0].shape for im in images)
        batch["image"] = stack_images(images) if same_size else [im.contiguous() for im in images]
    if "features" in items[0]:
        batch["features"] = collate_features([item["features"] for item in items])
    if "actions" in items[0]:
        batch["actions"] = torch.stack([item["actions"] for item in items])
        batch["explanations"] = torch.stack([item["explanations"] for item in items])
    if "single_action" in items[0]:
        batch["single_action"] = torch.tensor([item["single_action"] for item in items], dtype=torch.long)
    if "padding" in items[0]:
        batch["padding"] = torch.tensor([item["padding"] for item in items], dtype=torch.bool)
    if "frame_index" in items[0]:  # frames of a video
        batch["frame_index"] = [item["frame_index"] for item in items]
        batch["time_s"] = [item["time_s"] for item in items]
    return batch


def check_readable(batch: dict[str, Any], root: str | os.PathLike[str]) -> None:
    """Refuse a batch of a labelled split with a frame that could not be decoded: a split is
    trained and scored whole, so one silently left out would change what the numbers mean.

    Raises:
        DatasetError: naming the file, the reason and the command that lists every such file.
    """
    if batch.get("unreadable"):
        name, reason = batch["unreadable"][0]
        more = len(batch["unreadable"]) - 1
        raise DatasetError(
            f"{name}: {reason}{f' (and {more} more in the same batch)' if more else ''}. Run "
            f"`oia data check --root {root}` to list every such image, then replace or remove them."
        )


def read_single_actions(path: str | os.PathLike[str]) -> dict[str, int]:
    """A single-action label file: a JSON object ``{file_name: action}``, the action an
    :data:`~oia_lightning.labels.ACTIONS` key (``"forward"``) or letter (``"F"``). -> {file_name: index}."""
    path = Path(path).expanduser()
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise DatasetError(f"Cannot read the single-action label file {path}: {err}") from err
    if not isinstance(data, dict):
        raise DatasetError(f"{path}: expected a JSON object {{file_name: action}}, got {type(data).__name__}")
    index = {name: i for i, a in enumerate(ACTIONS) for name in (a.key, a.short)}
    out = {}
    for name, action in data.items():
        if action not in index:
            raise DatasetError(f"{path}: {name}: unknown action {action!r}; expected one of {', '.join(index)}")
        out[name] = index[action]
    return out


def frame_batch(paths: Sequence[str | os.PathLike[str]], transform: OIATransform | None) -> dict[str, Any]:
    """The batch ``oia predict`` makes of these image files: each decoded and transformed as the
    data module's frames are, then collated (an undecodable one listed under ``unreadable``)."""
    return collate([_load(Path(p), transform) for p in paths])
