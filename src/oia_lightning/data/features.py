"""Reading the feature cache: a split's cached backbone outputs, served instead of its frames.

The cache is built by ``oia cache`` (:mod:`oia_lightning.experiments.cache`, which documents the folder's
layout); this module is what training reads. :class:`FeatureCache` opens a folder and checks
that it fits the config (its key); :class:`CachedSplit` serves one split's images by file name
from memory-mapped shards, each shard opened once per process; :func:`collate_features` makes a
batch's :class:`~oia_lightning.data.outputs.BackboneOutput` with its objects one
:class:`~oia_lightning.data.objects.BatchObjects`, every object field one tensor (so that
pinning and the copy to a GPU are one operation per field, not per image). Holding a whole split
in (GPU) memory instead: :mod:`oia_lightning.data.resident`.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import resource
from collections.abc import Sequence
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
