"""The feature cache: the frozen backbone runs once per image, every run after it reads its outputs.

    oia cache --config configs/paper/top10.yaml [--data.root DIR] [--out DIR] [--splits train val]
    oia fit   --config configs/paper/top10.yaml --data.features DIR

The same config (and command-line overrides) that trains builds the cache. Per image it holds
what the trainable part needs, the :class:`~oia_lightning.data.outputs.BackboneOutput`:
the global feature map and the N detected objects' ROI features (float16 by default), boxes,
scores and classes. Reads are memory-mapped, so memory does not grow with the dataset. This module
builds a cache; :mod:`oia_lightning.data.features` reads it.

Layout of a cache folder::

    key.json                what made the content: see :func:`cache_key`
    <split>/plan.json       the split's images (name and byte size) in cache order, shard size
    <split>/shard-00000/    images [0, shard_size) of the plan, written whole or not at all
        global.npy          (n, C_g, h, w)   float16 (or float32)
        objects.npy         (sum N_i, C_o, 7, 7)   (absent for a backbone without objects)
        boxes.npy           (sum N_i, 4) float32, in the cached image's pixels
        scores.npy          (sum N_i,) float32
        classes.npy         (sum N_i,) int64
        offsets.npy         (n + 1,) int64: image i's objects are rows offsets[i]:offsets[i+1]
        manifest.json       file names, original sizes, and each array's shape, byte size, sha256

A shard is written into a temporary folder, its files synced to disk, and renamed into place,
so an interrupted build (or a power cut) leaves only whole shards and the next build resumes
after them. A build holds a lock on its folder (``.<folder name>.lock`` beside it, the
``filelock`` package): a second builder of the same folder waits, saying for whom, and nothing
a live builder is writing is ever deleted. Every build checks the shards
it finds (byte sizes and sha256) and rebuilds a truncated or corrupt one; training checks that
every shard is there at its recorded size and refuses the cache otherwise.

The key records everything that changes the content: the backbone's class and settings (for the
detector: architecture, object thresholds, ``max_objects``, NMS, feature level, precision), its
weights (the sha256 of a weights file, the torchvision weights name, or the seed of a random
one), the image size and the storage dtype. A cache whose key differs from the config's is
refused with the differences named, never used.
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import json
import math
import os
import shutil
import socket
import sys
from collections.abc import Sequence
from pathlib import Path

import torch
from torch import Tensor, nn

from oia_lightning.data.bdd_oia import ALL_SPLITS, DEV_SPLITS, Sample, edits_split
from oia_lightning.data.datamodule import test_split_of
from oia_lightning.data.features import (
    DTYPES,
    KEY_FILE,
    PLAN_FILE,
    CacheError,
    cache_key,
    check_shard,
    describe_difference,
    key_digest,
    shard_dir,
    split_dir,
)
from oia_lightning.errors import KNOWN_ERRORS
from oia_lightning.experiments.cache_writer import (
    backbone_records,
    check_free_disk,
    record_bytes,
    write_json,
    write_shard,
)
from oia_lightning.models.weights import backbone_cache_key

DEFAULT_SHARD_SIZE = 32
DEFAULT_ROOT = Path("data") / "cache"


def lock_path(folder: Path) -> Path:
    """The lock file of a cache folder: beside it, so that replacing the folder keeps the lock."""
    return folder.with_name(f".{folder.name}.lock")


@contextlib.contextmanager
def _build_lock(folder: Path, command: str | None):
    """Hold the build lock of ``folder``; a builder that finds it held says whose and waits."""
    from filelock import FileLock, Timeout

    folder.parent.mkdir(parents=True, exist_ok=True)
    path = lock_path(folder)
    owner = path.with_name(path.name + ".owner")  # who holds it (the lock file itself is truncated by each try)
    lock = FileLock(path)
    try:
        lock.acquire(timeout=0)
    except Timeout:
        try:
            holder = owner.read_text().strip()
        except OSError:
            holder = "another process"
        print(
            f"cache: waiting for the build of {folder} by {holder} to finish (lock {path})", file=sys.stderr, flush=True
        )
        lock.acquire()
    try:
        owner.write_text(f"process {os.getpid()} on {socket.gethostname()}" + (f" ({command})" if command else ""))
        yield
    finally:
        lock.release()


def build(
    folder: str | os.PathLike[str],
    backbone: nn.Module,
    datamodule,
    splits: Sequence[str] | None = None,
    dtype: str = "float16",
    shard_size: int = DEFAULT_SHARD_SIZE,
    device: str | torch.device = "cpu",
    verify: bool = True,
    overwrite: bool = False,
    progress: bool = True,
    command: str | None = None,
) -> Path:
    """Run ``backbone`` over the splits of ``datamodule`` not yet in the cache at ``folder``.

    Images are read as the data module's evaluation transform serves them (resized to its
    ``image_size``; no augmentation), ``batch_size`` at a time with its ``num_workers``.
    Existing shards are checked (sha256 too when ``verify``) and kept, or rebuilt when damaged.

    Raises:
        CacheError: ``folder`` holds a cache with another key, or of other images (unless
            ``overwrite``, which deletes it first).

    One build at a time per folder: another build of it waits for the first to finish (and then
    finds its shards done).
    """
    folder = Path(folder).expanduser()
    key = cache_key(backbone_cache_key(backbone), datamodule.hparams.image_size, dtype)
    with _build_lock(folder, command):
        _build_locked(
            folder, key, backbone, datamodule, splits, dtype, shard_size, device, verify, overwrite, progress, command
        )
    return folder


def _build_locked(
    folder, key, backbone, datamodule, splits, dtype, shard_size, device, verify, overwrite, progress, command
) -> None:
    """:func:`build`, with the folder's lock held: whatever else is in the folder, no live builder writes it."""
    from torch.utils.data import DataLoader
    from tqdm.auto import tqdm

    from oia_lightning.data.bdd_oia import available_splits
    from oia_lightning.data.datasets import OIADataset, check_readable, collate

    key_path = folder / KEY_FILE
    if key_path.is_file():
        stored = json.loads(key_path.read_text())
        if stored.get("key") != key:
            if not overwrite:
                diffs = describe_difference(stored.get("key"), key)
                raise CacheError(
                    f"{folder} holds a feature cache with another key ({'; '.join(diffs)}). "
                    f"Use another --out, or --overwrite to replace it."
                )
            shutil.rmtree(folder)
    elif folder.is_dir() and any(folder.iterdir()):
        if not overwrite:
            raise CacheError(
                f"{folder} exists and is not a feature cache: use another --out, or --overwrite to replace it."
            )
        shutil.rmtree(folder)
    folder.mkdir(parents=True, exist_ok=True)
    if not key_path.is_file():
        write_json(key_path, {"key": key, "command": command})

    if splits is None:  # what the config reads: the dev splits, and the sealed ones when it tests on them
        tested = test_split_of(datamodule)
        wanted = DEV_SPLITS if tested in DEV_SPLITS else (*DEV_SPLITS, tested, edits_split(tested))
        splits = available_splits(datamodule.root, wanted)
    splits = list(splits)
    backbone = backbone.to(device).eval()
    for split in splits:
        if split not in ALL_SPLITS:
            raise CacheError(f"Unknown split {split!r}: expected some of {', '.join(ALL_SPLITS)}")
        samples = datamodule.split_data(split).samples
        images = [{"file_name": s.image_path.name, "bytes": s.image_path.stat().st_size} for s in samples]
        split_folder = split_dir(folder, split)
        plan_path = split_folder / PLAN_FILE
        if plan_path.is_file():
            plan = json.loads(plan_path.read_text())
            if plan["images"] != images:
                if not overwrite:
                    raise CacheError(
                        f"{folder}, {split} split: cached from other images than {datamodule.root} holds now. "
                        f"Use another --out, or --overwrite to rebuild it."
                    )
                shutil.rmtree(split_folder)
                plan = None
        else:
            plan = None
        if plan is None:
            split_folder.mkdir(parents=True, exist_ok=True)
            plan = {"shard_size": shard_size, "images": images}
            write_json(plan_path, plan)
        size = plan["shard_size"]
        for stale in split_folder.glob(".shard-*.tmp-*"):  # left by an interrupted build (the lock is ours)
            shutil.rmtree(stale, ignore_errors=True)

        todo: list[tuple[int, list[Sample]]] = []
        for s in range(math.ceil(len(samples) / size)):
            part = samples[s * size : (s + 1) * size]
            why = check_shard(shard_dir(folder, split, s), [p.image_path.name for p in part], full=verify)
            if why is not None:
                if why != "missing":
                    print(f"cache: {split} shard-{s:05d} {why}; rebuilding it", file=sys.stderr)
                todo.append((s, part))
        if not todo:
            continue
        flat = [p for _, part in todo for p in part]
        loader = DataLoader(
            OIADataset(flat, datamodule.eval_transform),
            batch_size=datamodule.hparams.batch_size,
            num_workers=datamodule.hparams.num_workers,
            collate_fn=collate,
        )
        pending = iter(todo)
        shard_index, shard_samples = next(pending)
        buffer: list[dict] = []
        bar = tqdm(total=len(flat), desc=f"cache {split}", unit="img", disable=not progress)
        with torch.inference_mode():
            for batch in loader:
                check_readable(batch, datamodule.root)
                images_in = batch["image"]
                images_in = (
                    images_in.to(device) if isinstance(images_in, Tensor) else [im.to(device) for im in images_in]
                )
                records = backbone_records(backbone(images_in, file_names=batch["file_name"]), batch)
                if bar.n == 0:  # sized from the first batch, before any shard is written
                    need = record_bytes(records, dtype) * len(flat) // max(len(records), 1)
                    check_free_disk(folder, need, f"the {split} split's cache ({len(flat)} frames)")
                buffer += records
                bar.update(len(batch["file_name"]))
                while shard_index is not None and len(buffer) >= len(shard_samples):
                    n = len(shard_samples)
                    write_shard(shard_dir(folder, split, shard_index), buffer[:n], dtype)
                    buffer = buffer[n:]
                    shard_index, shard_samples = next(pending, (None, None))
        bar.close()


# ------------------------------------------------------------------ from a training config
def load_components(config_args: Sequence[str]):
    """The model and data module a training config (``--config FILE`` plus overrides) builds."""
    from oia_lightning.cli.lightning import OIACLI, build_cli

    class ConfigOnly(OIACLI):
        def instantiate_trainer(self, **kwargs):  # the cache needs no trainer (nor an MLflow run)
            return None

    cli = build_cli(config_args, cli_class=ConfigOnly, run=False)
    return cli.model, cli.datamodule


def default_folder(key: dict, data_root: Path, max_samples: int | None = None) -> Path:
    """``data/cache/<dataset folder>-<digest>``: one folder per key and dataset (and per
    ``data.max_samples``, whose cache holds fewer frames)."""
    what = key_digest(key) + str(Path(data_root).resolve()) + ("" if max_samples is None else f":{max_samples}")
    digest = hashlib.sha256(what.encode()).hexdigest()[:12]
    return DEFAULT_ROOT / f"{Path(data_root).resolve().name}-{digest}"


def _device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def ensure_cache(
    config_args: Sequence[str],
    out: str | os.PathLike[str] | None = None,
    splits: Sequence[str] | None = None,
    dtype: str = "float16",
    shard_size: int = DEFAULT_SHARD_SIZE,
    device: str = "auto",
    verify: bool = True,
    overwrite: bool = False,
    progress: bool = True,
) -> Path:
    """Build (or finish, or check) the feature cache of a training config; returns its folder.

    ``config_args`` are the arguments a training command would get (``["--config", FILE,
    "--data.root", DIR, ...]``); every config that shares the backbone, its weights and the image
    size shares the cache. Pass the folder on with ``--data.features FOLDER``. Without ``out``
    the folder is :func:`default_folder` (under ``data/cache/``).
    """
    # The cache being built is not read meanwhile: a `--data.features` among the arguments is dropped.
    model, datamodule = load_components([*config_args, "--data.features", "null"])
    key = cache_key(backbone_cache_key(model.backbone), datamodule.hparams.image_size, dtype)
    folder = Path(out) if out is not None else default_folder(key, datamodule.root, datamodule.hparams.max_samples)
    command = " ".join(["oia cache", *config_args] + (["--out", str(folder)] if out is not None else []))
    return build(
        folder,
        model.backbone,
        datamodule,
        splits,
        dtype,
        shard_size,
        _device(device),
        verify,
        overwrite,
        progress,
        command,
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="oia cache",
        description="Run the frozen backbone of a training config once over the dataset and store its outputs. "
        "Other arguments (--config FILE, --data.root DIR, --model.backbone.init_args.weights FILE, ...) "
        "are those of `oia fit`.",
    )
    parser.add_argument("--out", help="cache folder (default: data/cache/<dataset>-<key digest>)")
    parser.add_argument(
        "--splits",
        nargs="+",
        choices=ALL_SPLITS,
        help="splits to cache (default: those of train, val, test and test_edits that exist; the sealed ones by name)",
    )
    parser.add_argument(
        "--dtype", choices=DTYPES, default="float16", help="storage dtype of the feature maps (default: %(default)s)"
    )
    parser.add_argument(
        "--shard_size", type=int, default=DEFAULT_SHARD_SIZE, help="images per shard (default: %(default)s)"
    )
    parser.add_argument(
        "--device", default="auto", help="where the backbone runs: auto, cpu, cuda, cuda:1, ... (default: %(default)s)"
    )
    parser.add_argument("--no_verify", action="store_true", help="check existing shards by size only, not by sha256")
    parser.add_argument("--overwrite", action="store_true", help="replace a cache with another key or of other images")
    parser.add_argument("--no_progress", action="store_true", help="no progress bar")
    args, config_args = parser.parse_known_args(argv)
    if not any(a == "--config" or a.startswith("--config=") for a in config_args):
        parser.error("--config FILE is required (the config that trains)")
    try:
        folder = ensure_cache(
            config_args,
            out=args.out,
            splits=args.splits,
            dtype=args.dtype,
            shard_size=args.shard_size,
            device=args.device,
            verify=not args.no_verify,
            overwrite=args.overwrite,
            progress=not args.no_progress,
        )
    except (*KNOWN_ERRORS, CacheError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    print(f"Feature cache in {folder}. Train from it with:  oia fit {' '.join(config_args)} --data.features {folder}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
