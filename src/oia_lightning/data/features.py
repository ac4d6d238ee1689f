"""Reading the feature cache: a split's cached backbone outputs, served instead of its frames.

The cache is built by ``oia cache`` (:mod:`oia_lightning.experiments.cache`, which documents the folder's
layout); this module is what training reads. :class:`FeatureCache` opens a folder and checks
that it fits the config (its key); :class:`CachedSplit` serves one split's images by file name
from memory-mapped shards, each shard opened once per process; :func:`collate_features` makes a
batch's :class:`~oia_lightning.data.outputs.BackboneOutput` with its objects one
:class:`~oia_lightning.data.objects.BatchObjects`, every object field one tensor (so that
pinning and the copy to a GPU are one operation per field, not per image);
:class:`ResidentSplit` holds a whole split in (GPU) memory and serves batches by index there.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import resource
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from oia_lightning.data.bdd_oia import DatasetError, Sample
from oia_lightning.data.objects import BatchObjects
from oia_lightning.data.outputs import BackboneOutput
from oia_lightning.runtime.files import file_sha256, plain_value

FORMAT_VERSION = 1
DTYPES = ("float16", "float32")
KEY_FILE = "key.json"
PLAN_FILE = "plan.json"
MANIFEST_FILE = "manifest.json"
ARRAYS = ("global", "objects", "boxes", "scores", "classes", "offsets", "scene")  # "scene": uint8 frames, when kept
# File descriptors left free for everything else a process opens beside the memory maps.
_SPARE_FILES = 256


class CacheError(DatasetError):
    """A feature cache is missing, incomplete, or was built from something else; the message says what to do."""


# ------------------------------------------------------------------------------- the key
def cache_key(backbone: dict, image_size: Sequence[int] | None, dtype: str = "float16") -> dict:
    """The key of the cache a backbone of key ``backbone`` (:func:`~oia_lightning.models.weights.backbone_cache_key`)
    makes of images resized to ``image_size`` (None: native)."""
    if dtype not in DTYPES:
        raise CacheError(f"dtype must be one of {', '.join(DTYPES)}, got {dtype!r}")
    return {
        "format": FORMAT_VERSION,
        "backbone": backbone,
        "image_size": plain_value(list(image_size)) if image_size is not None else None,
        "dtype": dtype,
    }


def key_digest(key: dict) -> str:
    return hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()


def describe_difference(stored: Any, current: Any, prefix: str = "") -> list[str]:
    """The leaves where two keys differ, as ``path: cache X, config Y``."""
    if isinstance(stored, dict) and isinstance(current, dict):
        out = []
        for k in sorted(set(stored) | set(current), key=str):
            out += describe_difference(stored.get(k), current.get(k), f"{prefix}{k}.")
        return out
    if stored != current:
        return [f"{prefix.rstrip('.')}: cache {stored!r}, config {current!r}"]
    return []


# ---------------------------------------------------------------------------- the shards
def split_dir(folder: Path, split: str) -> Path:
    return folder / split


def shard_dir(folder: Path, split: str, index: int) -> Path:
    return split_dir(folder, split) / f"shard-{index:05d}"


def check_shard(path: Path, names: list[str], full: bool) -> str | None:
    """Why the shard at ``path`` cannot be used (``None``: it can). ``full`` also checks sha256."""
    if not path.is_dir():
        return "missing"
    try:
        manifest = json.loads((path / MANIFEST_FILE).read_text())
    except (OSError, ValueError):
        return "no readable manifest"
    if manifest.get("file_names") != names:
        return "holds other images than the plan"
    for name, info in manifest["arrays"].items():
        file = path / f"{name}.npy"
        if not file.is_file():
            return f"{file.name} missing"
        size = file.stat().st_size
        if size != info["bytes"]:
            return f"{file.name} is {size} bytes, {info['bytes']} expected (truncated?)"
        if full and file_sha256(file) != info["sha256"]:
            return f"{file.name} does not match its checksum (corrupt)"
    return None


class _Shard:
    """One shard's arrays, memory-mapped read-only."""

    def __init__(self, path: Path) -> None:
        manifest = json.loads((path / MANIFEST_FILE).read_text())
        self.orig_sizes = manifest["orig_sizes"]
        self.arrays = {name: np.load(path / f"{name}.npy", mmap_mode="r") for name in manifest["arrays"]}
        self.exponents = {name: info.get("exponent", 0) for name, info in manifest["arrays"].items()}
        self.offsets = np.asarray(self.arrays["offsets"])

    def _read(self, name: str, index) -> Tensor:
        t = torch.from_numpy(np.array(self.arrays[name][index]))  # a copy: the map stays untouched
        k = self.exponents[name]
        return t.float() * 2.0**k if k else t

    def item(self, row: int) -> dict[str, Tensor]:
        a, b = int(self.offsets[row]), int(self.offsets[row + 1])
        out = {
            "global_features": self._read("global", row),
            "boxes": self._read("boxes", slice(a, b)),
            "scores": self._read("scores", slice(a, b)),
            "classes": self._read("classes", slice(a, b)),
        }
        if "objects" in self.arrays:
            out["object_features"] = self._read("objects", slice(a, b))
        if "scene" in self.arrays:
            out["scene_image"] = self._read("scene", row)
        return out


def _allow_open_files(needed: int) -> None:
    """Raise this process's soft limit on open files to fit ``needed`` more (up to the hard limit).

    Raises:
        CacheError: the hard limit is too low, naming both numbers and the fix."""
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    in_use = len(os.listdir("/proc/self/fd")) if os.path.isdir("/proc/self/fd") else 0
    want = in_use + needed + _SPARE_FILES
    if want <= soft:
        return
    if hard != resource.RLIM_INFINITY and want > hard:
        raise CacheError(
            f"The feature cache needs {needed} open memory maps, but this process may open at most {hard} files "
            f"(`ulimit -Hn`). Raise the limit, or rebuild the cache with a larger --shard-size (fewer, larger shards)."
        )
    resource.setrlimit(resource.RLIMIT_NOFILE, (want, hard))


class CachedSplit:
    """The cached backbone outputs of one split, looked up by image file name.

    Opening checks that every shard of the plan is there at its recorded size. Each shard is
    memory-mapped when first read and kept open (once per process: a shuffled epoch never
    reopens one); the soft limit on open files is raised to fit them.
    """

    def __init__(self, folder: Path, split: str, image_size: Sequence[int] | None = None) -> None:
        self.folder = folder
        self.split = split
        # The cached images' size (the boxes' frame): the key's image_size, or else each original size.
        self.image_size = None if image_size is None else torch.tensor(list(image_size), dtype=torch.long)
        plan_path = split_dir(folder, split) / PLAN_FILE
        if not plan_path.is_file():
            raise CacheError(
                f"Feature cache {folder} has no {split} split. Build it with "
                f"`oia cache --config FILE --out {folder} --splits {split}` (the config that trains)."
            )
        plan = json.loads(plan_path.read_text())
        self.shard_size = plan["shard_size"]
        self.sizes = {e["file_name"]: e["bytes"] for e in plan["images"]}
        self.names = [e["file_name"] for e in plan["images"]]
        self.index = {name: i for i, name in enumerate(self.names)}
        self.num_shards = math.ceil(len(self.names) / self.shard_size)
        bad = []
        for s in range(self.num_shards):
            why = check_shard(
                shard_dir(folder, split, s), self.names[s * self.shard_size : (s + 1) * self.shard_size], full=False
            )
            if why is not None:
                bad.append(f"shard-{s:05d}: {why}")
        if bad:
            shown = "; ".join(bad[:3]) + (f"; and {len(bad) - 3} more" if len(bad) > 3 else "")
            raise CacheError(
                f"Feature cache {folder}, {split} split: {len(bad)} shard(s) unusable ({shown}). Run `oia cache` "
                f"with the same config and --out {folder} to finish or repair it."
            )
        self._open: dict[int, _Shard] = {}

    def __len__(self) -> int:
        return len(self.index)

    def __contains__(self, file_name: str) -> bool:
        return file_name in self.index

    def check_samples(self, samples: Sequence[Sample]) -> None:
        """Every sample must be cached, from an image file of the same byte size."""
        missing = [s.file_name for s in samples if s.image_path.name not in self.index]
        changed = [s.file_name for s in samples if s.image_path.name in self.index and self._changed(s)]
        if missing or changed:
            what = []
            if missing:
                what.append(f"{len(missing)} image(s) not cached (e.g. {missing[0]})")
            if changed:
                what.append(f"{len(changed)} image file(s) changed since caching (e.g. {changed[0]})")
            raise CacheError(
                f"Feature cache {self.folder}, {self.split} split: {' and '.join(what)}. Rebuild it with "
                f"`oia cache --config FILE --out {self.folder} --overwrite`, or point data.features at the cache of this data."
            )

    def _changed(self, sample: Sample) -> bool:
        try:
            return sample.image_path.stat().st_size != self.sizes[sample.image_path.name]
        except OSError:
            return False  # the image is not needed: its features are cached

    def shard(self, index: int) -> _Shard:
        """Shard ``index``, opened on first use and kept open."""
        shard = self._open.get(index)
        if shard is None:
            if not self._open:  # first read in this process: make room for every shard's maps
                _allow_open_files(self.num_shards * len(ARRAYS))
            shard = self._open[index] = _Shard(shard_dir(self.folder, self.split, index))
        return shard

    def item(self, file_name: str) -> dict[str, Any]:
        """``{"features": {...}, "file_name", "orig_size"}`` for one image (tensors copied out of the maps)."""
        i = self.index[file_name]
        shard, row = self.shard(i // self.shard_size), i % self.shard_size
        orig_size = torch.tensor(shard.orig_sizes[row], dtype=torch.long)
        features = shard.item(row)
        features["image_size"] = orig_size if self.image_size is None else self.image_size
        return {"features": features, "file_name": file_name, "orig_size": orig_size}

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_open"] = {}  # memory maps are reopened in each DataLoader worker
        return state


def collate_features(items: list[dict[str, Tensor]]) -> BackboneOutput:
    """Cached items (``CachedSplit.item(...)["features"]``) -> a batch's BackboneOutput (as stored:
    float16, or float32 for a float32 cache or a rescaled shard), each object field packed into
    one tensor (the per-image lists are views of it)."""
    has_objects = "object_features" in items[0]
    dtypes = {it["global_features"].dtype for it in items}
    dtype = dtypes.pop() if len(dtypes) == 1 else torch.float32
    global_features = torch.stack([it["global_features"].to(dtype) for it in items])
    sizes = torch.stack([it["image_size"] for it in items]) if "image_size" in items[0] else None
    scene_image = torch.stack([it["scene_image"] for it in items]) if "scene_image" in items[0] else None
    if not has_objects:
        return BackboneOutput(global_features, image_sizes=sizes, scene_image=scene_image)
    objects = BatchObjects(
        *(torch.cat([it[name] for it in items]) for name in ("object_features", "boxes", "scores", "classes")),
        counts=[len(it["scores"]) for it in items],
    )
    return BackboneOutput.packed(global_features, objects, sizes, scene_image)


class FeatureCache:
    """A cache folder, for reading: its key and its splits."""

    def __init__(self, folder: str | os.PathLike[str]) -> None:
        self.folder = Path(folder).expanduser()
        key_path = self.folder / KEY_FILE
        if not key_path.is_file():
            raise CacheError(
                f"{self.folder} is not a feature cache (no {KEY_FILE}). Build one with "
                f"`oia cache --config FILE --out {self.folder}`."
            )
        stored = json.loads(key_path.read_text())
        self.key: dict = stored["key"]
        self.command: str | None = stored.get("command")
        if self.key.get("format") != FORMAT_VERSION:
            raise CacheError(
                f"Feature cache {self.folder} has format {self.key.get('format')}; this version reads {FORMAT_VERSION}: rebuild it."
            )
        self._splits: dict[str, CachedSplit] = {}

    def split(self, name: str) -> CachedSplit:
        if name not in self._splits:
            self._splits[name] = CachedSplit(self.folder, name, self.key["image_size"])
        return self._splits[name]

    def _refuse(self, what: str, diffs: list[str]) -> None:
        built = f" It was built with: {self.command}." if self.command else ""
        raise CacheError(
            f"Feature cache {self.folder} was built with another {what} ({'; '.join(diffs)}).{built} "
            f"Build the cache of this config with `oia cache --config FILE` (it prints the folder), "
            f"or point data.features at the matching cache."
        )

    def check_image_size(self, image_size: Sequence[int] | None) -> None:
        current = plain_value(list(image_size)) if image_size is not None else None
        if current != self.key["image_size"]:
            self._refuse("image size", [f"image_size: cache {self.key['image_size']}, config {current}"])

    def check_backbone(self, current: dict) -> None:
        """Refuse the cache unless a backbone of key ``current`` would produce its content."""
        diffs = describe_difference(self.key["backbone"], current, "backbone.")
        if diffs:
            self._refuse("backbone", diffs)


# ------------------------------------------------------------------ resident in (GPU) memory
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
