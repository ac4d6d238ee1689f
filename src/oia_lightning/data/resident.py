"""A cached split held whole in (GPU) memory, its batches served by index there.

:class:`ResidentSplit` copies a split of the feature cache (:mod:`oia_lightning.data.features`)
onto a device once, refusing one the device cannot hold; :class:`ResidentLoader` serves its
batches (shuffled by seed and epoch, sharded over DDP ranks) without a DataLoader's workers.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from oia_lightning.data.bdd_oia import Sample
from oia_lightning.data.features import ARRAYS, CachedSplit, CacheError
from oia_lightning.data.objects import BatchObjects
from oia_lightning.data.outputs import BackboneOutput


def _gigabytes(n: int) -> str:
    return f"{n / 1e9:.2f} GB"


def _free_bytes(device: torch.device) -> int:
    """Memory that ``device`` can still give: free GPU memory, or available host memory."""
    if device.type == "cuda":
        return torch.cuda.mem_get_info(device)[0]
    return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")


@dataclass
class _Rows:
    """Where each image's objects are: rows ``offsets[i]:offsets[i + 1]`` (host, int64)."""

    offsets: np.ndarray

    def of(self, images: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The object rows of ``images`` in order, and each image's count."""
        starts, counts = self.offsets[images], np.diff(self.offsets)[images]
        total = int(counts.sum())
        # rows = start of each image repeated count times, plus 0, 1, ... within the image.
        within = np.arange(total) - np.repeat(np.cumsum(counts) - counts, counts)
        return np.repeat(starts, counts) + within, counts


class ResidentSplit:
    """One split's cached features (and labels) held whole on ``device`` in the stored dtype
    (float16 by default), serving batches by index there: no worker processes, no reads.

    Only what the model reads is kept: the scene maps, the objects' ROI features, boxes, scores
    and classes, the images' sizes and the labels; file names stay on the host. Features of a
    shard stored scaled (a random detector's tiny values) are multiplied back per image and per
    object row when a batch is taken.

    Raises:
        CacheError: the split does not fit in what ``device`` has free (both sizes named).
    """

    def __init__(
        self,
        cached: CachedSplit,
        samples: Sequence[Sample],
        device: torch.device | str,
        single_actions: dict[str, int] | None = None,
    ) -> None:
        device = torch.device(device)
        self.device = device
        self.file_names = [s.image_path.name for s in samples]
        order = np.array([cached.index[name] for name in self.file_names], dtype=np.int64)
        shards = [cached.shard(s) for s in range(cached.num_shards)]
        # Sizes first (from the maps' shapes), so that a split that cannot fit is refused before any copy.
        arrays = [n for n in ARRAYS if n != "offsets" and n in shards[0].arrays]
        need = sum(sum(s.arrays[n].nbytes for s in shards) for n in arrays) + len(samples) * (4 + 21 + 2) * 4
        free = _free_bytes(device)
        if need > free:
            raise CacheError(
                f"The {cached.split} split's cached features take {_gigabytes(need)}, but {device} has "
                f"{_gigabytes(free)} free: serve them from the memory-mapped cache (data.features_device: null), or free memory."
            )
        self.nbytes = need

        def concat(name: str) -> np.ndarray:
            return np.concatenate([np.asarray(s.arrays[name]) for s in shards])

        counts = np.concatenate([np.diff(s.offsets) for s in shards])
        offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        # Images in sample order: scene maps gathered by row; objects stay in cache order, found by offsets.
        self._rows = _Rows(offsets)
        self._order = order
        self.global_features = torch.from_numpy(concat("global")[order]).to(device)
        self.scene_image = torch.from_numpy(concat("scene")[order]).to(device) if "scene" in arrays else None
        self.has_objects = "objects" in arrays
        self.objects = {}
        if self.has_objects:
            self.objects = {  # BatchObjects' fields
                "features": torch.from_numpy(concat("objects")).to(device),
                "boxes": torch.from_numpy(concat("boxes")).to(device),
                "scores": torch.from_numpy(concat("scores")).to(device),
                "classes": torch.from_numpy(concat("classes")).to(device),
            }
        # Scale of each image's scene map and each object row (1 unless a shard was stored scaled).
        image_exp = np.concatenate([np.full(len(s.offsets) - 1, s.exponents.get("global", 0)) for s in shards])[order]
        row_exp = np.concatenate([np.full(int(s.offsets[-1]), s.exponents.get("objects", 0)) for s in shards])
        self._scene_scale = (
            torch.from_numpy(np.exp2(image_exp).astype(np.float32)).to(device) if image_exp.any() else None
        )
        self._row_scale = torch.from_numpy(np.exp2(row_exp).astype(np.float32)).to(device) if row_exp.any() else None
        orig = np.concatenate([np.asarray(s.orig_sizes, dtype=np.int64).reshape(-1, 2) for s in shards])[order]
        self.orig_sizes = torch.from_numpy(orig)
        self.image_sizes = (
            self.orig_sizes if cached.image_size is None else cached.image_size.expand(len(order), 2)
        ).to(device)
        self.actions = torch.tensor(
            np.asarray([s.actions for s in samples], dtype=np.float32).reshape(-1, 4), device=device
        )
        self.explanations = torch.tensor(
            np.asarray([s.explanations for s in samples], dtype=np.float32).reshape(-1, 21), device=device
        )
        self.single_actions = None
        if single_actions is not None:
            self.single_actions = torch.tensor(
                [single_actions.get(s.file_name, -1) for s in samples], dtype=torch.long, device=device
            )

    def __len__(self) -> int:
        return len(self.file_names)

    def batch(self, images: np.ndarray, padding: np.ndarray | None = None) -> dict[str, Any]:
        """The batch of samples ``images`` (host indices into the split), as the data module's
        collate makes it, on the device."""
        index = torch.from_numpy(images).to(self.device, non_blocking=True)
        scene = self.global_features[index]
        if self._scene_scale is not None:
            scene = scene.float() * self._scene_scale[index].view(-1, 1, 1, 1)
        sizes = self.image_sizes[index]
        scene_image = None if self.scene_image is None else self.scene_image[index]
        if self.has_objects:
            rows, counts = self._rows.of(self._order[images])
            rows_t = torch.from_numpy(rows).to(self.device, non_blocking=True)
            flat = {name: t[rows_t] for name, t in self.objects.items()}
            if self._row_scale is not None:
                flat["features"] = flat["features"].float() * self._row_scale[rows_t].view(-1, 1, 1, 1)
            if self._scene_scale is not None or self._row_scale is not None:  # one dtype for both, as collate does
                scene, flat["features"] = scene.float(), flat["features"].float()
            features = BackboneOutput.packed(scene, BatchObjects(**flat, counts=counts.tolist()), sizes, scene_image)
        else:
            features = BackboneOutput(scene, image_sizes=sizes, scene_image=scene_image)
        batch = {
            "features": features,
            "file_name": [self.file_names[i] for i in images],
            "orig_size": self.orig_sizes[images],
            "actions": self.actions[index],
            "explanations": self.explanations[index],
        }
        if self.single_actions is not None:
            batch["single_action"] = self.single_actions[index]
        if padding is not None:
            batch["padding"] = torch.from_numpy(padding).to(self.device)
        return batch


class ResidentLoader:
    """Batches of a :class:`ResidentSplit`, in place of a DataLoader.

    ``shuffle``: a new permutation each epoch (from ``seed`` and the epoch: the trainer's, given
    as ``epoch``, else how many times it was iterated). Under DDP
    (``world_size`` > 1) each rank takes every ``world_size``-th sample: for training, of an
    epoch's permutation cut to a multiple of the world size (every rank runs the same number of
    steps); for evaluation, of the split padded to a multiple with the first samples again,
    marked ``padding`` so that they are not scored (see ``EvalShardSampler``).
    """

    def __init__(
        self,
        split: ResidentSplit,
        batch_size: int,
        shuffle: bool = False,
        seed: int = 0,
        rank: int = 0,
        world_size: int = 1,
        epoch: Callable[[], int] | None = None,
    ) -> None:
        self.split, self.batch_size, self.shuffle, self.seed = split, batch_size, shuffle, seed
        self.rank, self.world_size = rank, world_size
        self._epoch = epoch  # the trainer's epoch (so that a resumed run sees the same orders), else a count
        self._iterations = 0

    @property
    def epoch(self) -> int:
        return self._epoch() if self._epoch is not None else self._iterations

    def _indices(self) -> tuple[np.ndarray, np.ndarray | None]:
        n = len(self.split)
        if self.shuffle:
            order = np.random.default_rng([self.seed, self.epoch]).permutation(n)
            order = order[: n - n % self.world_size] if self.world_size > 1 else order
            return order[self.rank :: self.world_size], None
        if self.world_size == 1:
            return np.arange(n), None
        total = math.ceil(n / self.world_size) * self.world_size
        positions = np.arange(self.rank, total, self.world_size)
        return positions % n, positions >= n

    def __len__(self) -> int:
        return math.ceil(len(self._indices()[0]) / self.batch_size)

    def __iter__(self) -> Iterator[dict[str, Any]]:
        indices, padding = self._indices()
        self._iterations += 1
        for start in range(0, len(indices), self.batch_size):
            part = slice(start, start + self.batch_size)
            yield self.split.batch(indices[part], None if padding is None else padding[part])
