"""The LightningDataModule serving BDD-OIA frames (or a folder of unlabelled JPEGs) as batches.

A batch is a dict:

* ``"image"``: (B, 3, H, W) uint8 RGB — or, when the frames of a batch differ in size (only with
  ``image_size=None``), a list of B (3, H_i, W_i) uint8 tensors;
* ``"actions"``: (B, 4) float32 and ``"explanations"``: (B, 21) float32, in ``labels`` order
  (absent for unlabelled images);
* ``"single_action"``: (B,) long, one action index per frame (-1 where unknown), only when the
  data module has a ``single_action_labels`` file;
* ``"file_name"``: list of B str;
* ``"orig_size"``: (B, 2) long, (height, width) of the image file before any resize;
* ``"unreadable"``: list of (file name, reason) of the batch's frames that could not be decoded
  (left out of the batch; only when there are some). Predicting skips them, and says so;
  training, validating and testing stop with an error naming the file (:func:`check_readable`).
* ``"padding"``: (B,) bool, only in val/test batches under DDP: set for the samples that pad a
  rank's share to the others' size, which the metrics and the loss leave out (see
  :class:`EvalShardSampler`).

With ``features`` (a folder made by ``oia cache``) the splits' batches carry ``"features"``, the
frozen backbone's cached :class:`~oia_lightning.data.outputs.BackboneOutput` (float16), in
place of ``"image"``: nothing is decoded and the model skips its backbone (but for the train split
with ``corruption_augment``: the corruptions act on frames, so those are decoded and detected).
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from lightning.pytorch import LightningDataModule
from lightning.pytorch.utilities import rank_zero_info
from torch.utils.data import DataLoader, Dataset, DistributedSampler, IterableDataset

from oia_lightning.data.bdd_oia import (
    ALL_SPLITS,
    TEST_SPLITS,
    DatasetError,
    SplitData,
    available_splits,
    no_label_files_message,
    read_split,
)
from oia_lightning.data.datasets import (
    EvalShardSampler,
    ImageFolderDataset,
    OIADataset,
    PaddingMarked,
    check_readable,
    collate,
    read_single_actions,
)
from oia_lightning.data.features import FeatureCache
from oia_lightning.data.resident import ResidentLoader, ResidentSplit
from oia_lightning.data.transforms import AugmentConfig, OIATransform, seed_worker
from oia_lightning.data.video import VideoFrames, is_video
from oia_lightning.runtime.threads import single_threaded_workers

PREDICT = "predict"

_STAGE_SPLITS = {"fit": ("train", "val"), "validate": ("val",), "test": ("test",)}


def test_split_of(datamodule: Any) -> str:
    """The split ``oia test`` scores on ``datamodule``: its ``test_split`` hyperparameter, or
    ``test`` for a data module without one."""
    hparams = getattr(datamodule, "hparams", None)
    return getattr(hparams, "test_split", None) or "test"


class SplitLoaders:
    """The train/val/test DataLoaders of a data module that has ``dataset(split)`` and the hparams
    ``batch_size``, ``num_workers`` and ``pin_memory``; ``collate_fn`` makes its batches."""

    collate_fn = staticmethod(collate)

    def _loader(self, split: str, shuffle: bool = False, sampler: DistributedSampler | None = None) -> DataLoader:
        dataset = self.dataset(split)
        workers = (
            0 if isinstance(dataset, IterableDataset) else self.hparams.num_workers
        )  # a video: read once, in order
        single_threaded_workers(workers)
        return DataLoader(
            dataset if sampler is None else PaddingMarked(dataset),
            batch_size=self.hparams.batch_size,
            shuffle=shuffle,
            sampler=sampler,
            num_workers=workers,
            collate_fn=self.collate_fn,
            pin_memory=self._pin_memory(),
            worker_init_fn=seed_worker,
            persistent_workers=workers > 0,
        )

    def _pin_memory(self) -> bool:
        """``pin_memory`` as given, or (None) whether batches go to a GPU."""
        if self.hparams.pin_memory is not None:
            return self.hparams.pin_memory
        trainer = getattr(self, "trainer", None)
        return trainer is not None and trainer.strategy.root_device.type == "cuda"

    def train_dataloader(self) -> DataLoader:
        return self._loader("train", shuffle=True)

    def val_dataloader(self) -> DataLoader:
        return self._loader("val")

    def test_dataloader(self) -> DataLoader:
        return self._loader("test")


class OIADataModule(SplitLoaders, LightningDataModule):
    """BDD-OIA train/val/test splits, and prediction on a split or a folder of images.

    Args:
        root: the dataset folder (label files at its top or in ``data/``; images in ``data/``
            when it exists, else next to the label files).
        batch_size: frames per batch (the paper uses 2).
        num_workers: DataLoader worker processes (each seeds its own augmentations).
        image_size: (H, W) to resize every frame to; None keeps the native size (the paper's).
        hflip: probability of mirroring a training frame; its labels are permuted with it.
        augment: training augmentations, a list of ``{name: <albumentations transform>, ...}``
            (see ``oia_lightning.data.transforms``); None for none (the paper's).
        corruption_augment: the probability that a training frame gets one of ``oia test
            --corruptions``' image corruptions, a kind and a severity at random
            (:mod:`oia_lightning.data.corruptions`); 0 (the default, the paper's): none. With
            ``features``, the train split is then served as frames (the detector runs on each).
        keep_confused: keep samples whose confuse bit is set (dropped by default, as the authors do).
        strict: refuse data with any problem (missing images, records in one label file only, ...)
            instead of dropping those records.
        predict_split: the split served by ``predict_dataloader`` when ``images`` is not given (any
            split the data has, the counterfactual ``test_edits`` included).
        max_samples: at most this many samples of each split, its first in label-file order: a first
            look (``make paper QUICK=1``), never a table's. None (the default): every sample.
        test_split: the split ``oia test`` scores: ``test`` (the split to iterate on) or ``sealed``
            (the sealed test split, for the final tables of a finished piece of work only).
        images: a folder of unlabelled images (any size) to predict on instead of a split, or a
            video file (:mod:`oia_lightning.data.video`: ``.mp4``, ``.avi``, ``.mov``, ...).
        frame_step: for a video in ``images``, predict every ``frame_step``-th frame (1: all).
        pin_memory: pin batches in page-locked memory (for faster copies to a GPU); None (the
            default): when the trainer runs on a GPU.
        features: a feature cache folder (``oia cache``) to serve the splits from instead of
            the frames; it must hold every sample, at this ``image_size``, from the model's
            backbone (checked). Augmentations and ``hflip`` act on frames, so they are refused.
        features_device: with ``features``, hold each split's cached features whole on this
            device (``cuda``: the trainer's GPU; ``cpu``) and serve shuffled batches by index there,
            without worker processes; refused, with the sizes, when a split does not fit. None
            (the default): read them from the memory-mapped cache.
        single_action_labels: a JSON file ``{file_name: action}`` of one action per frame (the
            paper's Table 6; see :func:`read_single_actions`); batches then carry ``single_action``
            (-1 for a frame the file does not name). Without it, a softmax action head derives the
            action from the labels (:func:`oia_lightning.labels.single_action`).
    """

    def __init__(
        self,
        root: str = "data/synthetic",
        batch_size: int = 2,
        num_workers: int = 2,
        image_size: tuple[int, int] | None = None,
        hflip: float = 0.0,
        augment: AugmentConfig | None = None,
        keep_confused: bool = False,
        strict: bool = False,
        predict_split: str = "test",
        images: str | None = None,
        pin_memory: bool | None = None,
        single_action_labels: str | None = None,
        features: str | None = None,
        features_device: str | None = None,
        frame_step: int = 1,
        test_split: str = "test",
        max_samples: int | None = None,
        corruption_augment: float = 0.0,
    ) -> None:
        super().__init__()
        self.save_hyperparameters(logger=False)  # logged as flat `data.*` params by the tracking callback
        if predict_split not in ALL_SPLITS:
            raise ValueError(f"predict_split must be one of {', '.join(ALL_SPLITS)}, got {predict_split!r}")
        if test_split not in TEST_SPLITS:
            raise ValueError(f"test_split must be one of {', '.join(TEST_SPLITS)}, got {test_split!r}")
        if batch_size < 1 or num_workers < 0:
            raise ValueError(f"batch_size must be >= 1 and num_workers >= 0, got {batch_size} and {num_workers}")
        self.root = Path(root).expanduser()
        # Built now, so that a bad augment config fails at construction rather than mid-epoch.
        self.train_transform = OIATransform(image_size, augment, hflip, corruption_augment=corruption_augment)
        self.eval_transform = OIATransform(image_size)
        self._splits: dict[str, SplitData] = {}
        self._datasets: dict[str, Dataset] = {}
        self._single_actions = None if single_action_labels is None else read_single_actions(single_action_labels)
        if features is not None and (augment or hflip > 0):
            raise ValueError(
                "data.features serves cached features of unaugmented frames: set augment: null and hflip: 0"
            )
        if features_device is not None and features is None:
            raise ValueError(
                "data.features_device holds a feature cache in memory: set data.features to the cache folder too"
            )
        if features_device is not None and torch.device(features_device).type not in ("cuda", "cpu"):
            raise ValueError(f"data.features_device must be cuda or cpu, got {features_device!r}")
        self.feature_cache = FeatureCache(features) if features is not None else None
        self._resident: dict[str, ResidentSplit] = {}
        if self.feature_cache is not None:
            self.feature_cache.check_image_size(image_size)

    def setup(self, stage: str | None = None) -> None:
        """Read the labels the stage needs (all available splits when ``stage`` is None)."""
        if stage == PREDICT:
            self.dataset(PREDICT)
            return
        if stage == "test":
            splits: Sequence[str] = (self.hparams.test_split,)
        elif stage in _STAGE_SPLITS:
            splits = _STAGE_SPLITS[stage]
        else:
            splits = available_splits(self.root)
            if not splits:
                raise DatasetError(no_label_files_message(self.root))
        for split in splits:
            self.dataset(split)

    def split_data(self, split: str) -> SplitData:
        """The reader's view of ``split``: samples, and what was dropped and why (read once)."""
        if split not in self._splits:
            data = read_split(self.root, split, keep_confused=self.hparams.keep_confused, strict=self.hparams.strict)
            if not data.samples:
                raise DatasetError(
                    f"{data.label_files[0]}: the {split} split has no usable samples "
                    f"({data.num_dropped} dropped). Run `oia data check --root {self.root}` for details."
                )
            if data.dropped:
                why = ", ".join(f"{reason} {len(names)}" for reason, names in sorted(data.dropped.items()))
                rank_zero_info(f"BDD-OIA {split}: {len(data.samples)} samples, {data.num_dropped} dropped ({why})")
            limit = self.hparams.max_samples
            if limit is not None and len(data.samples) > limit:
                rank_zero_info(
                    f"BDD-OIA {split}: the first {limit} of its {len(data.samples)} samples (data.max_samples)"
                )
                data = dataclasses.replace(data, samples=data.samples[:limit])
            self._splits[split] = data
        return self._splits[split]

    def dataset(self, split: str) -> Dataset:
        """The dataset of ``split`` (one of ``ALL_SPLITS``), or of ``"predict"``."""
        if split not in self._datasets:
            if split == PREDICT:
                if self.hparams.images is not None and is_video(self.hparams.images):
                    ds: Dataset = VideoFrames(self.hparams.images, self.hparams.frame_step, self.eval_transform)
                elif self.hparams.images is not None:
                    ds = ImageFolderDataset(self.hparams.images, self.eval_transform)
                else:
                    ds = self.dataset(self.hparams.predict_split)
            elif split in ALL_SPLITS:
                transform = self.train_transform if split == "train" else self.eval_transform
                samples = self.split_data(split).samples
                frames = split == "train" and self.hparams.corruption_augment  # corruptions act on frames
                cached = self.feature_cache.split(split) if self.feature_cache is not None and not frames else None
                if cached is not None:
                    cached.check_samples(samples)
                ds = OIADataset(samples, transform, self._single_actions, cached)
            else:
                raise ValueError(f"Unknown split {split!r}: expected one of {', '.join(ALL_SPLITS)} or {PREDICT!r}")
            self._datasets[split] = ds
        return self._datasets[split]

    def predict_dataloader(self) -> DataLoader:
        return self._loader(PREDICT)

    def on_before_batch_transfer(self, batch: Any, dataloader_idx: int) -> Any:
        # In the main process: an unreadable frame raises here, not as a worker's traceback.
        if not self.trainer.predicting:
            check_readable(batch, self.root)
        return batch

    def train_dataloader(self) -> DataLoader | ResidentLoader:
        if self.hparams.features_device is not None and not self.hparams.corruption_augment:
            return self._resident_loader("train", shuffle=True)
        return super().train_dataloader()

    def val_dataloader(self) -> DataLoader | ResidentLoader:
        if self.hparams.features_device is not None:
            return self._resident_loader("val")
        return self._loader("val", sampler=self._eval_sampler("val"))

    def test_dataloader(self) -> DataLoader | ResidentLoader:
        split = self.hparams.test_split
        if self.hparams.features_device is not None:
            return self._resident_loader(split)
        return self._loader(split, sampler=self._eval_sampler(split))

    def split_loader(self, split: str) -> DataLoader:
        """The whole of ``split`` in order, in every process (not a DDP rank's share)."""
        return self._loader(split)

    def _eval_sampler(self, split: str) -> EvalShardSampler | None:
        """Under DDP, this rank's share of ``split``, every sample counted once; else ``None``
        (Lightning's own sampler would repeat samples to even out the shares)."""
        trainer = self.trainer
        if trainer is None or trainer.world_size == 1:
            return None
        return EvalShardSampler(self.dataset(split), trainer.world_size, trainer.global_rank)

    def resident_split(self, split: str) -> ResidentSplit:
        """``split``'s cached features held on ``features_device`` (loaded once, size reported)."""
        if split not in self._resident:
            device = torch.device(self.hparams.features_device)
            trainer = getattr(self, "trainer", None)
            if (
                device.type == "cuda"
                and device.index is None
                and trainer is not None
                and trainer.strategy.root_device.type == "cuda"
            ):
                device = trainer.strategy.root_device  # this rank's GPU
            if device.type == "cuda" and not torch.cuda.is_available():
                raise DatasetError("data.features_device: cuda, but no GPU is available: use cpu, or leave it unset")
            cached = self.feature_cache.split(split)
            samples = self.split_data(split).samples
            cached.check_samples(samples)
            self._resident[split] = resident = ResidentSplit(cached, samples, device, self._single_actions)
            rank_zero_info(
                f"Feature cache, {split} split: {len(resident)} images held on {device} ({resident.nbytes / 1e9:.2f} GB)"
            )
        return self._resident[split]

    def _resident_loader(self, split: str, shuffle: bool = False) -> ResidentLoader:
        trainer = getattr(self, "trainer", None)
        world, rank = (trainer.world_size, trainer.global_rank) if trainer is not None else (1, 0)
        seed = int(os.environ.get("PL_GLOBAL_SEED", 0))
        epoch = (lambda: trainer.current_epoch) if trainer is not None else None
        return ResidentLoader(self.resident_split(split), self.hparams.batch_size, shuffle, seed, rank, world, epoch)
