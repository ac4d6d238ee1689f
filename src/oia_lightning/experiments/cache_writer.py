"""Writing the feature cache's files: one shard at a time, whole or not at all.

A shard is written into a temporary folder, its files synced to disk, and renamed into place
(:func:`write_shard`), so that after a crash a shard in place is whole; JSON files likewise
(:func:`write_json`). The format is :mod:`oia_lightning.experiments.cache`'s docstring; the reader
is :mod:`oia_lightning.data.features`.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np

from oia_lightning.data.features import MANIFEST_FILE, CacheError
from oia_lightning.data.outputs import BackboneOutput
from oia_lightning.models.weights import file_sha256


def encode(array: np.ndarray, dtype: str, where: Path) -> tuple[np.ndarray, int]:
    """``array`` in ``dtype``, and the power of two it was divided by first (0 unless needed).

    float16 holds ordinary feature magnitudes to 0.05%; a random detector's features can lie far
    outside its range (a random MobileNet's are ~1e-7), so such an array is scaled by a power of
    two (exact) to bring its largest value near 1, and read back in float32."""
    if not np.isfinite(array).all():
        raise CacheError(f"The backbone produced non-finite outputs (NaN or inf) for images of {where.parent.parent}.")
    scale = float(np.abs(array).max()) if array.size else 0.0
    exponent = 0
    for _ in range(2):
        out = (array * np.float32(2.0**-exponent)).astype(dtype)
        err = float(np.abs(out.astype(np.float32) * np.float32(2.0**exponent) - array).max()) if array.size else 0.0
        if dtype == "float32" or err <= 1e-3 * scale:
            return out, exponent
        exponent = int(np.floor(np.log2(scale)))
    raise CacheError(
        f"Backbone outputs do not fit {dtype} in {where.parent.parent}: build the cache with --dtype float32."
    )


def sync_to_disk(path: Path) -> None:
    """Flush a file's (or a folder's entries') data to disk."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_shard(path: Path, records: list[dict], dtype: str) -> None:
    """Write one shard atomically: into a temporary folder, synced, then renamed to ``path``."""
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    counts = [len(r["scores"]) for r in records]
    arrays = {
        "global": np.stack([r["global"] for r in records]),
        "boxes": np.concatenate([r["boxes"] for r in records]).astype(np.float32).reshape(-1, 4),
        "scores": np.concatenate([r["scores"] for r in records]).astype(np.float32),
        "classes": np.concatenate([r["classes"] for r in records]).astype(np.int64),
        "offsets": np.concatenate([[0], np.cumsum(counts)]).astype(np.int64),
    }
    if records[0]["objects"] is not None:
        arrays["objects"] = np.concatenate([r["objects"] for r in records])
    if records[0].get("scene") is not None:  # the frames a scene branch reads, as uint8
        arrays["scene"] = np.stack([r["scene"] for r in records])
    exponents = {}
    for name in ("global", "objects"):
        if name in arrays:
            arrays[name], exponents[name] = encode(arrays[name], dtype, path)
    info = {}
    for name, array in arrays.items():
        file = tmp / f"{name}.npy"
        np.save(file, array)
        info[name] = {
            "shape": list(array.shape),
            "dtype": str(array.dtype),
            "bytes": file.stat().st_size,
            "sha256": file_sha256(file),
        }
        if exponents.get(name):
            info[name]["exponent"] = exponents[name]  # stored values are value / 2**exponent
    manifest = {
        "file_names": [r["file_name"] for r in records],
        "orig_sizes": [r["orig_size"] for r in records],
        "arrays": info,
    }
    (tmp / MANIFEST_FILE).write_text(json.dumps(manifest))
    # On disk before the rename: after a crash a shard in place is whole, never a name on empty files.
    for file in tmp.iterdir():
        sync_to_disk(file)
    sync_to_disk(tmp)
    if path.exists():
        shutil.rmtree(path)
    os.replace(tmp, path)
    sync_to_disk(path.parent)


def record_bytes(records: list[dict], dtype: str) -> int:
    """About what ``records`` take on disk: the feature maps in ``dtype``, the rest as written."""
    item = np.dtype(dtype).itemsize
    total = 0
    for r in records:
        total += sum(r[k].size * item for k in ("global", "objects") if r.get(k) is not None)
        total += r["boxes"].size * 4 + r["scores"].size * 4 + r["classes"].size * 8 + 8
        total += r["scene"].nbytes if r.get("scene") is not None else 0
    return total


def check_free_disk(folder: Path, need: int, what: str) -> None:
    """Refuse, before writing, a cache that the disk under ``folder`` cannot hold (both sizes named)."""
    free = shutil.disk_usage(folder).free
    if need > free:
        raise CacheError(
            f"{folder}: {what} needs about {need / 1e9:.1f} GB more and {free / 1e9:.1f} GB are free: free some "
            f"space, or put the cache on a larger disk (--out)"
        )


def backbone_records(out: BackboneOutput, batch: dict) -> list[dict]:
    """One batch of backbone outputs -> per-image numpy records (float32; cast when written)."""
    objects = out.objects
    has_objects = objects is not None
    if has_objects:  # each field to the host once, then each image's rows
        rows = {k: getattr(objects, k).cpu() for k in ("features", "boxes", "scores", "classes")}
        per_image = {
            k: [r.numpy() for r in objects.per_image(t if k == "classes" else t.float())] for k, t in rows.items()
        }
    recs = []
    for i, name in enumerate(batch["file_name"]):
        recs.append(
            {
                "file_name": name,
                "orig_size": [int(v) for v in batch["orig_size"][i]],
                "global": out.global_features[i].float().cpu().numpy(),
                "objects": per_image["features"][i] if has_objects else None,
                "boxes": per_image["boxes"][i] if has_objects else np.zeros((0, 4), np.float32),
                "scores": per_image["scores"][i] if has_objects else np.zeros(0, np.float32),
                "classes": per_image["classes"][i] if has_objects else np.zeros(0, np.int64),
                "scene": None if out.scene_image is None else out.scene_image[i].cpu().numpy(),
            }
        )
    return recs


def write_json(path: Path, data: dict) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(json.dumps(data, indent=1))
    sync_to_disk(tmp)
    os.replace(tmp, path)
    sync_to_disk(path.parent)
