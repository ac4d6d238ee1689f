"""``make bench-gpu``: the paper's setting on one CUDA card (720x1280 frames, ResNet-50-FPN
detector, top-10 head, paper widths; detector in bf16, training in bf16-mixed, channels_last).

    python benchmarks/gpu.py [--quick] [--skip-fit] [--fit-max-minutes M] [--only cache train predict fit]
                             [--out benchmarks/results/gpu.json]

Each benchmark runs in its own process, so that the GPU's memory starts empty; its peak
(``torch.cuda.max_memory_allocated``, reset before each measurement) is recorded per measurement.
Training rates are those of the median step after warm-up (the mean rate is recorded beside it).

* cache: images/s of ``oia cache`` (:func:`oia_lightning.experiments.cache.build`) with the detector on the
  GPU, batches of 8 read by DataLoader workers; the steady rate is taken between the detector's
  calls after the first two. And the detector alone, bf16 + channels_last vs float32, alternating;
* train: images/s of Lightning training steps from the feature cache at batch sizes 32, 64, 128
  and 256, side by side (a) from the cache held on the GPU (``data.features_device: cuda``) and
  (b) from the memory-mapped cache (DataLoader workers, pinned memory); medians after warm-up,
  step times read from CUDA events (no host sync per step); and bf16-mixed vs 32-true at batch 64;
* predict: per-frame latency of ``oia predict``, batch 1, detector included (decode and writing
  too), p50 and p95;
* fit: ``oia fit`` of the top-10 model, 50 epochs with validation after each, from the cache held
  on the GPU at BDD-OIA's size (16,082 training and 2,270 validation frames), seconds per epoch.
  The total is its wall time plus the extraction of those frames at the measured cache rate.
  ``--fit-max-minutes`` (default 3, so that the whole script takes about 8 minutes on an H100)
  stops it early; the remaining epochs are then projected from the measured ones, and marked so.

The detector is random (``weights: null``): its cost does not depend on its weights, and it needs
no download. Training's cost does not depend on the features' values either: the training and fit
caches hold generated features of the real shapes (the global map and ROI features of a real
cache built here, so the detector's own FPN level at 720x1280) and object counts drawn uniformly
between the detector's ``min_objects`` and ``max_objects`` (10..100), written in the cache's own
format with its writer and its key. Their shards are hard links to a few generated ones (the
values repeat, the shapes and counts are right), so the 50 GB cache of the fit takes 1 GB of disk;
the memory-mapped figures are therefore those of a cache in the page cache, not read from disk.

``--quick`` runs the same code at tiny sizes on the CPU (96x160 frames, the tests' small
MobileNet detector, batches of 2 and 4, the resident cache on the CPU standing in for the GPU, a
2-epoch fit over 64 generated frames) and writes ``benchmarks/results/gpu-quick.json``.
``--quick --device cuda`` is the same smoke run on a GPU, to check a machine before the full run.
"""

from __future__ import annotations

import argparse
import gc
import json
import math
import os
import shutil
import statistics
import subprocess
import sys
import time
import traceback
from dataclasses import asdict, dataclass
from pathlib import Path

from bench import machine, peak_rss_mb

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
CONFIGS = ROOT / "configs"

# BDD-OIA's released split sizes (docs: 16,082 train, 2,270 val).
PAPER_TRAIN, PAPER_VAL = 16082, 2270
PAPER_FRAME = (720, 1280)

# The paper's full model with a random ResNet-50-FPN detector on native frames, bf16 where it helps.
MODEL = [
    "--config",
    str(CONFIGS / "paper/top10.yaml"),
    "--model.backbone.init_args.weights",
    "null",
    "--model.backbone.init_args.precision",
    "bf16",
    "--model.channels_last",
    "true",
    "--data.image_size",
    "null",
    "--data.num_workers",
    "0",
]
PRECISION = "bf16-mixed"
# --quick: the tests' small random detector (tests/support/tiny.py TINY_DETECTOR).
TINY_DETECTOR = [
    "--model.backbone.init_args.architecture",
    "fasterrcnn_mobilenet_v3_large_320_fpn",
    "--model.backbone.init_args.max_objects",
    "12",
]


@dataclass(frozen=True)
class Settings:
    """Sizes of one mode (full: the paper's scale on a GPU; quick: a CPU smoke run)."""

    height: int
    width: int
    frames: dict  # synthetic frames per split: the cache is built of train, predict reads test
    extract_batch: int  # oia cache's batch size
    extract_workers: int
    detector_rounds: int  # rounds of the detector's float32 vs bf16 comparison
    batch_sizes: tuple[int, ...]
    warmup: int  # training steps left out of the medians
    steps: int  # training steps measured per run
    precision_batch: int  # batch size of the bf16-mixed vs 32-true comparison
    rate_frames: dict  # generated train/val frames of the training-rate cache
    loader_workers: int  # DataLoader workers of the memory-mapped cache (capped by /dev/shm)
    predict_skip: int
    fit_frames: dict  # generated train/val frames of the fit
    fit_epochs: int
    fit_batch: int
    templates: int  # distinct generated shards the generated caches link to
    model: tuple[str, ...]


FULL = Settings(
    height=PAPER_FRAME[0],
    width=PAPER_FRAME[1],
    frames={"train": 96, "val": 2, "test": 24},
    extract_batch=8,
    extract_workers=6,
    detector_rounds=3,
    batch_sizes=(32, 64, 128, 256),
    warmup=5,
    steps=20,
    precision_batch=64,
    rate_frames={"train": 2048, "val": 64},
    loader_workers=8,
    predict_skip=4,
    fit_frames={"train": PAPER_TRAIN, "val": PAPER_VAL},
    fit_epochs=50,
    fit_batch=64,
    templates=8,
    model=tuple(MODEL),
)
QUICK = Settings(
    height=96,
    width=160,
    frames={"train": 8, "val": 2, "test": 6},
    extract_batch=2,
    extract_workers=0,
    detector_rounds=1,
    batch_sizes=(2, 4),
    warmup=1,
    steps=3,
    precision_batch=2,
    rate_frames={"train": 16, "val": 4},
    loader_workers=0,
    predict_skip=1,
    fit_frames={"train": 64, "val": 16},
    fit_epochs=2,
    fit_batch=8,
    templates=2,
    model=tuple(MODEL + TINY_DETECTOR),
)


# ------------------------------------------------------------------------ measurements
try:
    from lightning.pytorch import Callback
except ImportError:  # the parent process needs no Lightning
    Callback = object


def _cuda(trainer) -> bool:
    return trainer.strategy.root_device.type == "cuda"


class StepTimer(Callback):
    """Marks the start of each training or prediction step (and the end of the last): on a GPU
    with a CUDA event on its stream, so that no step waits for the host, read after a
    ``torch.cuda.synchronize()``; on a CPU with the clock. Also counts each step's images and,
    on the host, how long the loop waited for each next batch."""

    def __init__(self) -> None:
        self.marks: list = []
        self.images: list[int] = []
        self.starts: list[float] = []  # host clock at each step's start
        self.ends: list[float] = []  # host clock at each step's end

    def _mark(self, trainer) -> None:
        import torch

        if _cuda(trainer):
            event = torch.cuda.Event(enable_timing=True)
            event.record()
            self.marks.append(event)
        else:
            self.marks.append(time.perf_counter())

    def seconds(self, skip: int) -> list[float]:
        """Seconds of each step (start to next start) after the first ``skip``."""
        import torch

        if self.marks and not isinstance(self.marks[0], float):
            torch.cuda.synchronize()
            out = [a.elapsed_time(b) / 1000 for a, b in zip(self.marks, self.marks[1:])]
        else:
            out = [b - a for a, b in zip(self.marks, self.marks[1:])]
        return out[skip:]

    def rates(self, skip: int) -> tuple[float, float, list[float]]:
        """Over the steps after the first ``skip``: images/s of the median step, images/s over all
        of them (a loader's occasional stall shows here), and their seconds."""
        seconds = self.seconds(skip)
        images = self.images[skip : skip + len(seconds)]
        return statistics.median(images) / statistics.median(seconds), sum(images) / sum(seconds), seconds

    def fetch_seconds(self, skip: int) -> list[float]:
        """Per step, the host's wait between the previous step's end and this one's start (the loader's share)."""
        return [start - end for start, end in zip(self.starts[1:], self.ends)][skip:]

    def _start(self, trainer, batch) -> None:
        self.images.append(len(batch["file_name"]))
        self.starts.append(time.perf_counter())
        self._mark(trainer)

    def on_train_batch_start(self, trainer, module, batch, *args) -> None:
        self._start(trainer, batch)

    def on_train_batch_end(self, *args) -> None:
        self.ends.append(time.perf_counter())

    def on_train_end(self, trainer, module) -> None:
        self._mark(trainer)

    def on_predict_batch_start(self, trainer, module, batch, *args) -> None:
        self._start(trainer, batch)

    def on_predict_batch_end(self, *args) -> None:
        self.ends.append(time.perf_counter())

    def on_predict_end(self, trainer, module) -> None:
        self._mark(trainer)


class EpochTimer(Callback):
    """Marks each training epoch's start and end, its validation's start and end, and counts its
    batches; the GPU is synchronised before each mark (a few per epoch: the steps run undisturbed)."""

    def __init__(self) -> None:
        self.epochs: list[dict] = []
        self.end: float | None = None

    @staticmethod
    def _now(trainer) -> float:
        import torch

        if _cuda(trainer):
            torch.cuda.synchronize(trainer.strategy.root_device)
        return time.perf_counter()

    def on_train_epoch_start(self, trainer, module) -> None:
        self.epochs.append(
            {
                "epoch": trainer.current_epoch,
                "start": self._now(trainer),
                "batches": 0,
                "expected_batches": trainer.num_training_batches,
            }
        )

    def on_train_batch_end(self, *args) -> None:
        self.epochs[-1]["batches"] += 1

    def on_validation_start(self, trainer, module) -> None:
        if not trainer.sanity_checking and self.epochs:
            self.epochs[-1]["val_start"] = self._now(trainer)

    def on_validation_end(self, trainer, module) -> None:
        if not trainer.sanity_checking and self.epochs:
            self.epochs[-1]["val_end"] = self._now(trainer)

    def on_train_epoch_end(self, trainer, module) -> None:
        self.epochs[-1]["end"] = self._now(trainer)

    def on_train_end(self, trainer, module) -> None:
        self.end = self._now(trainer)


class GpuMemory:
    """Peak GPU memory of one measurement (None on a CPU): ``with GpuMemory(device) as m: ...; m.peak_mb``."""

    def __init__(self, device) -> None:
        self.cuda = device.type == "cuda"
        self.peak_mb: float | None = None

    def __enter__(self) -> GpuMemory:
        if self.cuda:
            import torch

            gc.collect()
            torch.cuda.empty_cache()
            torch.cuda.reset_peak_memory_stats()
        return self

    def __exit__(self, *exc) -> None:
        if self.cuda:
            import torch

            torch.cuda.synchronize()
            self.peak_mb = torch.cuda.max_memory_allocated() / 2**20


def _release() -> None:
    """Free what the last measurement left on the GPU (its model, its resident cache)."""
    import torch

    gc.collect()
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        torch.cuda.empty_cache()


def _trainer(steps: int, timer: StepTimer, accelerator: str, precision: str):
    from lightning.pytorch import Trainer

    return Trainer(
        accelerator=accelerator,
        devices=1,
        max_steps=steps,
        limit_val_batches=0,
        num_sanity_val_steps=0,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        callbacks=[timer],
        precision=precision,
    )


def _percentile(values: list[float], q: float) -> float:
    """The ``q``-th percentile, nearest rank (a value that occurred)."""
    ordered = sorted(values)
    return ordered[max(0, math.ceil(q / 100 * len(ordered)) - 1)]


def _model_args(s: Settings, accelerator: str) -> list[str]:
    return [*s.model, "--trainer.accelerator", accelerator, "--trainer.devices", "1", "--trainer.precision", PRECISION]


def _components(args: list[str]):
    from oia_lightning.experiments.cache import load_components

    return load_components(args)


# -------------------------------------------------------------------- the real cache
def build_real_cache(work: Path, s: Settings, device) -> dict:
    """``oia cache`` of the synthetic frames' training split into ``work/cache``, timed after a
    warm-up pass of the detector; its calls are timed too (a forward pre-hook), for the steady rate."""
    import torch

    from oia_lightning.experiments import cache

    folder = work / "cache"
    if folder.exists():
        shutil.rmtree(folder)
    accelerator = "gpu" if device.type == "cuda" else "cpu"
    model, dm = _components(
        [
            *_model_args(s, accelerator),
            "--data.root",
            str(work / "frames"),
            "--data.batch_size",
            str(s.extract_batch),
            "--data.num_workers",
            str(s.extract_workers),
        ]
    )
    det = model.backbone.to(device)
    frames = torch.zeros(s.extract_batch, 3, s.height, s.width, dtype=torch.uint8, device=device)
    with torch.inference_mode():
        det(frames)  # warm-up: CUDA context and cuDNN (or oneDNN) kernels
    calls: list[tuple[float, int]] = []

    def note(module, args, kwargs) -> None:
        calls.append((time.perf_counter(), len(args[0])))  # build copies each batch's outputs to the host: in step

    hook = det.register_forward_pre_hook(note, with_kwargs=True)
    n = len(dm.split_data("train").samples)
    with GpuMemory(device) as memory:
        start = time.perf_counter()
        cache.build(folder, det, dm, splits=["train"], device=device, progress=False)
        if device.type == "cuda":
            torch.cuda.synchronize()
        seconds = time.perf_counter() - start
    hook.remove()
    # Steady rate: from the third call to the last one's start, the images of the calls in between.
    steady = None
    if len(calls) >= 4:
        steady = sum(k for _, k in calls[2:-1]) / (calls[-1][0] - calls[2][0])
    return {
        "model": model,
        "dm": dm,
        "folder": folder,
        "images": n,
        "seconds": seconds,
        "images_per_s": n / seconds,
        "steady_images_per_s": steady,
        "detector_calls": len(calls),
        "peak_gpu_mb": memory.peak_mb,
    }


def template_cache(work: Path, s: Settings, device) -> Path:
    """A real cache of this configuration (``work/cache``, built by the cache benchmark, or now)."""
    from oia_lightning.data.features import KEY_FILE

    folder = work / "cache"
    if not (folder / KEY_FILE).is_file() or not (folder / "train" / "shard-00000").is_dir():
        build_real_cache(work, s, device)
    return folder


# --------------------------------------------------------------- generated caches
def _write_labels(root: Path, split: str, names: list[str], rng, height: int, width: int) -> None:
    """Random labels of ``names`` in the released format, and an empty image file for each (the
    reader wants the frame on disk; the cache serves its features)."""
    images = root / "data"
    images.mkdir(parents=True, exist_ok=True)
    for name in names:
        (images / name).touch()
    actions = rng.integers(0, 2, (len(names), 4))
    reasons = rng.integers(0, 2, (len(names), 21))
    (root / f"{split}_25k_images_actions.json").write_text(
        json.dumps(
            {
                "images": [{"file_name": n, "id": i, "width": width, "height": height} for i, n in enumerate(names)],
                "annotations": [{"id": i, "category": [int(v) for v in a]} for i, a in enumerate(actions)],
            }
        )
    )
    (root / f"{split}_25k_images_reasons.json").write_text(
        json.dumps([{"file_name": n, "reason": [int(v) for v in r]} for n, r in zip(names, reasons, strict=True)])
    )


def _template_shard(pool: Path, rows: int, index: int, shapes: dict, rng) -> Path:
    """A generated shard of ``rows`` frames, written by the cache's own writer: scene maps
    ``shapes["global"]`` and per frame N objects ``shapes["objects"]``, N uniform in ``shapes["counts"]``."""
    import numpy as np

    from oia_lightning.experiments import cache_writer

    path = pool / f"rows{rows}-{index}"
    if path.is_dir():
        return path
    height, width = shapes["orig_size"]
    lo, hi = shapes["counts"]
    records = []
    for i in range(rows):
        n = int(rng.integers(lo, hi + 1))
        x = np.sort(rng.uniform(0, width, (n, 2)), axis=1)
        y = np.sort(rng.uniform(0, height, (n, 2)), axis=1)
        records.append(
            {
                "file_name": f"template-{i}.jpg",
                "orig_size": [height, width],
                "global": rng.standard_normal(shapes["global"], dtype=np.float32),
                "objects": rng.standard_normal((n, *shapes["objects"]), dtype=np.float32),
                "boxes": np.stack([x[:, 0], y[:, 0], x[:, 1], y[:, 1]], axis=1).astype(np.float32),
                "scores": np.sort(rng.uniform(0.4, 1.0, n))[::-1].astype(np.float32),
                "classes": rng.integers(1, 11, n),
            }
        )
    cache_writer.write_shard(path, records, shapes["dtype"])
    return path


def _link_shard(template: Path, path: Path, names: list[str], orig_size: list[int]) -> None:
    """Shard ``path`` of frames ``names``: the template's arrays (hard links), its own manifest."""
    from oia_lightning.data.features import MANIFEST_FILE

    manifest = json.loads((template / MANIFEST_FILE).read_text())
    if len(manifest["file_names"]) != len(names):
        raise ValueError(f"{template} holds {len(manifest['file_names'])} frames, not {len(names)}")
    path.mkdir(parents=True)
    for file in template.glob("*.npy"):
        try:
            os.link(file, path / file.name)
        except OSError:  # a file system without hard links
            shutil.copyfile(file, path / file.name)
    manifest.update(file_names=names, orig_sizes=[orig_size] * len(names))
    (path / MANIFEST_FILE).write_text(json.dumps(manifest))


def generated_cache(work: Path, name: str, s: Settings, device, frames: dict) -> dict:
    """A data root of ``frames`` (split -> count) empty frames with random labels, and a feature
    cache of them with the real cache's key and shapes, in its format (key.json, plan.json and
    shards as :func:`oia_lightning.experiments.cache.build` writes them); reused when already made."""
    import numpy as np

    from oia_lightning.data.features import KEY_FILE, MANIFEST_FILE, PLAN_FILE, shard_dir, split_dir
    from oia_lightning.experiments import cache, cache_writer

    template = template_cache(work, s, device)
    key = json.loads((template / KEY_FILE).read_text())["key"]
    manifest = json.loads((shard_dir(template, "train", 0) / MANIFEST_FILE).read_text())
    settings = key["backbone"]["settings"]
    shapes = {
        "global": manifest["arrays"]["global"]["shape"][1:],
        "objects": manifest["arrays"]["objects"]["shape"][1:],
        "dtype": key["dtype"],
        "orig_size": manifest["orig_sizes"][0],
        "counts": [min(settings["min_objects"], settings["max_objects"]), settings["max_objects"]],
    }
    root, folder = work / f"{name}-data", work / f"{name}-cache"
    spec = {"key": key, "shapes": shapes, "frames": frames, "templates": s.templates}
    done = folder / "generated.json"
    start = time.perf_counter()
    if not (done.is_file() and json.loads(done.read_text()) == spec):
        for path in (root, folder):
            shutil.rmtree(path, ignore_errors=True)
        pool = work / "generated-shards" / cache.key_digest(spec | {"frames": None})[:12]
        pool.mkdir(parents=True, exist_ok=True)
        size = cache.DEFAULT_SHARD_SIZE
        folder.mkdir(parents=True)
        cache_writer.write_json(
            folder / KEY_FILE,
            {"key": key, "command": f"benchmarks/gpu.py: generated features of the shapes of {template}"},
        )
        rng = np.random.default_rng(0)
        for split, n in frames.items():
            names = [f"{split}-{i:06d}.jpg" for i in range(n)]
            _write_labels(root, split, names, rng, *shapes["orig_size"])
            split_dir(folder, split).mkdir(parents=True)
            cache_writer.write_json(
                split_dir(folder, split) / PLAN_FILE,
                {"shard_size": size, "images": [{"file_name": f, "bytes": 0} for f in names]},
            )
            for index in range(math.ceil(n / size)):
                part = names[index * size : (index + 1) * size]
                shard = _template_shard(
                    pool,
                    len(part),
                    index % s.templates,
                    shapes,
                    np.random.default_rng([len(part), index % s.templates]),
                )
                _link_shard(shard, shard_dir(folder, split, index), part, shapes["orig_size"])
        done.write_text(json.dumps(spec))
    objects = {}
    for split in frames:
        offsets = [np.load(p / "offsets.npy") for p in sorted(split_dir(folder, split).glob("shard-*"))]
        counts = np.concatenate([np.diff(o) for o in offsets])
        objects[split] = {
            "frames": len(counts),
            "mean": float(counts.mean()),
            "min": int(counts.min()),
            "max": int(counts.max()),
        }
    return {
        "root": root,
        "folder": folder,
        "shapes": shapes,
        "objects": objects,
        "seconds": time.perf_counter() - start,
    }


def resident_bytes(frames: int, objects_per_frame: float, shapes: dict) -> float:
    """Bytes a split takes held on a device (as :class:`~oia_lightning.data.resident.ResidentSplit`
    counts them): per frame the scene map and the labels, per object its ROI features, box, score and class."""
    itemsize = 2 if shapes["dtype"] == "float16" else 4
    per_frame = math.prod(shapes["global"]) * itemsize + (4 + 21 + 2) * 4
    per_object = math.prod(shapes["objects"]) * itemsize + 4 * 4 + 4 + 8
    return frames * (per_frame + objects_per_frame * per_object)


# ----------------------------------------------------------------------- benchmarks
def bench_cache(work: Path, s: Settings, device) -> dict:
    """Images/s of ``oia cache`` with the detector on the device; then the detector alone on a
    batch of frames, float32 vs bf16 + channels_last, alternating round by round."""
    import torch

    built = build_real_cache(work, s, device)
    det, dm = built.pop("model").backbone, built.pop("dm")
    folder = built.pop("folder")
    manifest = json.loads((folder / "train" / "shard-00000" / "manifest.json").read_text())
    images = torch.stack([dm.dataset("train")[i]["image"] for i in range(s.extract_batch)]).to(device)
    modes = {"float32": ("32", torch.contiguous_format), "bf16_channels_last": ("bf16", torch.channels_last)}
    times: dict[str, list[float]] = {m: [] for m in modes}
    with torch.inference_mode():
        for r in range(s.detector_rounds + 1):  # round 0 warms each mode up
            for mode, (precision, layout) in modes.items():
                det.precision = precision
                det.to(memory_format=layout)
                if device.type == "cuda":
                    torch.cuda.synchronize()
                t = time.perf_counter()
                det(images)
                if device.type == "cuda":
                    torch.cuda.synchronize()
                if r:
                    times[mode].append(time.perf_counter() - t)
    return {
        **built,
        "bytes_per_image": sum(f.stat().st_size for f in folder.rglob("*") if f.is_file()) / built["images"],
        "global_shape": manifest["arrays"]["global"]["shape"][1:],
        "object_shape": manifest["arrays"]["objects"]["shape"][1:],
        "objects_per_image": manifest["arrays"]["objects"]["shape"][0] / len(manifest["file_names"]),
        "batch_size": s.extract_batch,
        "workers": s.extract_workers,
        "detector_batch_seconds": times,
        "detector_bf16_speedup": statistics.median(times["float32"]) / statistics.median(times["bf16_channels_last"]),
    }


def _loader_workers(s: Settings, batch_bytes: float) -> int:
    """DataLoader workers for the memory-mapped cache: ``s.loader_workers``, fewer when /dev/shm
    cannot hold the batches in flight (each worker keeps 2 ready; a container's is often small)."""
    workers = min(s.loader_workers, max((os.cpu_count() or 1) - 2, 0))
    try:
        free = shutil.disk_usage("/dev/shm").free
    except OSError:
        return workers
    while workers > 0 and (2 * workers + 1) * batch_bytes > 0.8 * free:
        workers -= 1
    return workers


def _train_run(
    args: list[str], steps: int, warmup: int, accelerator: str, precision: str, device, resident: bool
) -> dict:
    """One Lightning training run from a cache: images/s (of the median step after warm-up), peak memory."""
    model, dm = _components(args)
    timer = StepTimer()
    with GpuMemory(device) as memory:
        _trainer(warmup + steps, timer, accelerator, precision).fit(model, datamodule=dm)
    median, mean, seconds = timer.rates(warmup)
    out = {
        "images_per_s": median,
        "mean_images_per_s": mean,
        "step_seconds": seconds,
        "fetch_seconds_median": statistics.median(timer.fetch_seconds(warmup)),
        "peak_gpu_mb": memory.peak_mb,
        "workers": dm.hparams.num_workers,
    }
    if resident:
        out["cache_gb"] = dm.resident_split("train").nbytes / 1e9
    return out


def bench_train(work: Path, s: Settings, device, strict: bool) -> dict:
    """Training steps from a generated cache at each batch size: held on the device vs
    memory-mapped, side by side; then bf16-mixed vs 32-true (held on the device) at one size."""
    gen = generated_cache(work, "rate", s, device, s.rate_frames)
    accelerator = "gpu" if device.type == "cuda" else "cpu"
    base = [*_model_args(s, accelerator), "--data.root", str(gen["root"]), "--data.features", str(gen["folder"])]
    frame_bytes = resident_bytes(1, gen["objects"]["train"]["mean"], gen["shapes"])
    runs: dict[str, dict[str, dict]] = {"resident": {}, "memory_mapped": {}}

    def run(source: str, batch: int, precision: str = PRECISION) -> dict:
        resident = source == "resident"
        workers = 0 if resident else _loader_workers(s, batch * frame_bytes)
        args = [*base, "--data.batch_size", str(batch), "--data.num_workers", str(workers)]
        args += ["--data.features_device", device.type] if resident else []
        try:
            return _train_run(args, s.steps, s.warmup, accelerator, precision, device, resident)
        except Exception as err:  # on a GPU run, one failure (e.g. out of memory) must not cost the others
            if strict:
                raise
            return {"error": f"{type(err).__name__}: {err}", "traceback": traceback.format_exc()[-3000:]}
        finally:
            _release()

    for batch in s.batch_sizes:
        for source in runs:  # side by side at each size
            runs[source][str(batch)] = run(source, batch)
    precision = {
        "bf16-mixed": runs["resident"].get(str(s.precision_batch)) or run("resident", s.precision_batch),
        "32-true": run("resident", s.precision_batch, "32-true"),
    }
    rates = {p: r.get("images_per_s") for p, r in precision.items()}
    return {
        **runs,
        "precision": {
            "batch_size": s.precision_batch,
            "32-true": precision["32-true"],
            "bf16_speedup": rates["bf16-mixed"] / rates["32-true"] if all(rates.values()) else None,
        },
        "objects": gen["objects"],
        "shapes": gen["shapes"],
        "generate_seconds": gen["seconds"],
        "warmup_steps": s.warmup,
        "measured_steps": s.steps,
    }


def bench_predict(work: Path, s: Settings, device) -> dict:
    """Per-frame latency of `oia predict`, batch 1, detector included (decode and writing too)."""
    sys.path.insert(0, str(HERE))
    from oia_lightning.cli import cli_main

    accelerator = "gpu" if device.type == "cuda" else "cpu"
    args = [
        *_model_args(s, accelerator),
        "--data.root",
        str(work / "frames"),
        "--data.batch_size",
        "1",
        "--data.predict_split",
        "test",
        "--output",
        str(work / "predictions.jsonl"),
        "--trainer.callbacks+=gpu.StepTimer",
    ]
    with GpuMemory(device) as memory:
        cli = cli_main(["predict", *args])
    timer = next(c for c in cli.trainer.callbacks if type(c).__name__ == "StepTimer")
    ms = [1000 * x for x in timer.seconds(s.predict_skip)]
    return {
        "latency_ms_p50": statistics.median(ms),
        "latency_ms_p95": _percentile(ms, 95),
        "latency_ms_max": max(ms),
        "frames": len(ms),
        "warmup_frames": s.predict_skip,
        "peak_gpu_mb": memory.peak_mb,
    }


def bench_fit(work: Path, s: Settings, device, epochs: int, batch: int, max_minutes: float | None) -> dict:
    """`oia fit` of the top-10 model from a generated cache of the dataset's size held on the
    device, validation every epoch; seconds per epoch (training, validation, what follows it)."""
    sys.path.insert(0, str(HERE))
    from oia_lightning.cli import cli_main

    gen = generated_cache(work, "fit", s, device, s.fit_frames)
    accelerator = "gpu" if device.type == "cuda" else "cpu"
    args = [
        *_model_args(s, accelerator),
        "--data.root",
        str(gen["root"]),
        "--data.features",
        str(gen["folder"]),
        "--data.features_device",
        device.type,
        "--data.batch_size",
        str(batch),
        "--trainer.max_epochs",
        str(epochs),
        "--trainer.enable_progress_bar",
        "false",
        "--trainer.enable_model_summary",
        "false",
        "--experiment",
        "bench-gpu",
        "--trainer.callbacks+=gpu.EpochTimer",
    ]
    if max_minutes:
        seconds = int(max_minutes * 60)
        args += ["--trainer.max_time", f"00:{seconds // 3600:02d}:{seconds // 60 % 60:02d}:{seconds % 60:02d}"]
    with GpuMemory(device) as memory:
        start = time.perf_counter()
        cli = cli_main(["fit", *args])
        wall = time.perf_counter() - start
    timer = next(c for c in cli.trainer.callbacks if type(c).__name__ == "EpochTimer")
    dm = cli.datamodule
    epochs_out = []
    for i, e in enumerate(timer.epochs):
        nxt = timer.epochs[i + 1]["start"] if i + 1 < len(timer.epochs) else timer.end
        row = {
            "epoch": e["epoch"],
            "seconds": nxt - e["start"],
            "batches": e["batches"],
            "complete": e["batches"] == e["expected_batches"] and "val_end" in e,
        }
        if "val_start" in e:
            row["train_seconds"] = e["val_start"] - e["start"]
        if "val_end" in e:
            row["val_seconds"] = e["val_end"] - e["val_start"]
            row["after_val_seconds"] = (
                nxt - e["val_end"]
            )  # checkpoints (the random detector is saved with them), logging
        epochs_out.append(row)
    done = [e for e in epochs_out if e["complete"]]
    setup = (
        timer.epochs[0]["start"] - start if timer.epochs else None
    )  # build, hold the splits on the device, sanity check
    out = {
        "epochs_target": epochs,
        "epochs_completed": len(done),
        "complete": len(done) == epochs,
        "batch_size": batch,
        "max_minutes": max_minutes,
        "wall_seconds": wall,
        "setup_seconds": setup,
        "epochs": epochs_out,
        "median_epoch_seconds": statistics.median(e["seconds"] for e in done) if done else None,
        "median_val_seconds": statistics.median(e["val_seconds"] for e in done) if done else None,
        "train_images_per_s": len(done) * s.fit_frames["train"] / sum(e["train_seconds"] for e in done)
        if done
        else None,
        "frames": s.fit_frames,
        "objects": gen["objects"],
        "shapes": gen["shapes"],
        "generate_seconds": gen["seconds"],
        "resident_gb": {split: dm.resident_split(split).nbytes / 1e9 for split in ("train", "val")},
        # The formula the README's sizes come from, at these frames' object counts: it must match.
        "resident_formula_gb": {
            split: resident_bytes(o["frames"], o["mean"], gen["shapes"]) / 1e9 for split, o in gen["objects"].items()
        },
        "peak_gpu_mb": memory.peak_mb,
        "precision": PRECISION,
    }
    out["resident_formula_matches"] = all(
        math.isclose(out["resident_formula_gb"][split], gb, rel_tol=1e-9) for split, gb in out["resident_gb"].items()
    )
    if done and not out["complete"]:
        # Stopped by --fit-max-minutes: the remaining epochs at the steady epoch time (after the first).
        steady = statistics.median(e["seconds"] for e in done[1:]) if len(done) > 1 else done[0]["seconds"]
        out["projected_wall_seconds"] = setup + sum(e["seconds"] for e in done) + (epochs - len(done)) * steady
    return out


# ------------------------------------------------------------------------ the runner
def run_one(name: str, work: Path, s: Settings, device, args) -> dict:
    import torch

    if device.type == "cuda":
        torch.cuda.set_device(device)
    benches = {
        "cache": lambda: bench_cache(work, s, device),
        "train": lambda: bench_train(work, s, device, strict=args.quick),
        "predict": lambda: bench_predict(work, s, device),
        "fit": lambda: bench_fit(
            work,
            s,
            device,
            args.fit_epochs or s.fit_epochs,
            args.fit_batch_size or s.fit_batch,
            None if args.quick else args.fit_max_minutes,
        ),
    }
    start = time.perf_counter()
    result = benches[name]()
    result["seconds"] = time.perf_counter() - start
    result["peak_rss_mb"] = peak_rss_mb()  # of the process: with --quick, of every benchmark so far
    return result


def prepare(work: Path, s: Settings) -> None:
    """Synthetic frames at the mode's size (regenerated when the sizes differ)."""
    from oia_lightning.data.synthetic import generate

    frames = work / "frames"
    spec = {"height": s.height, "width": s.width, **s.frames}
    marker = frames / "sizes.json"
    if not (marker.is_file() and json.loads(marker.read_text()) == spec):
        shutil.rmtree(frames, ignore_errors=True)
        generate(frames, height=s.height, width=s.width, seed=0, progress=False, **s.frames)
        marker.write_text(json.dumps(spec))


def summary(results: dict, s: Settings) -> dict:
    """The headline figures of the benchmarks' results (None where one did not run or failed)."""
    get = lambda name, *keys: _dig(results.get(name), keys)  # noqa: E731
    out: dict = {
        "cache_extract_images_per_s": get("cache", "images_per_s"),
        "cache_extract_steady_images_per_s": get("cache", "steady_images_per_s"),
        "cache_peak_gpu_mb": get("cache", "peak_gpu_mb"),
        "detector_bf16_speedup": get("cache", "detector_bf16_speedup"),
        "train_images_per_s": {
            src: {b: get("train", src, str(b), "images_per_s") for b in s.batch_sizes}
            for src in ("resident", "memory_mapped")
        },
        "train_peak_gpu_mb": {
            src: {b: get("train", src, str(b), "peak_gpu_mb") for b in s.batch_sizes}
            for src in ("resident", "memory_mapped")
        },
        "train_bf16_speedup": get("train", "precision", "bf16_speedup"),
        "predict_latency_ms_p50": get("predict", "latency_ms_p50"),
        "predict_latency_ms_p95": get("predict", "latency_ms_p95"),
        "predict_peak_gpu_mb": get("predict", "peak_gpu_mb"),
    }
    fit = results.get("fit")
    rate = out["cache_extract_steady_images_per_s"] or out["cache_extract_images_per_s"]
    if fit and "error" not in fit:
        frames = sum(fit["frames"].values())
        extraction = frames / rate if rate else None
        measured = fit["complete"]
        fit_seconds = fit["wall_seconds"] if measured else fit.get("projected_wall_seconds")
        out["fit"] = {
            "epochs": fit["epochs_target"],
            "epochs_completed": fit["epochs_completed"],
            "measured": measured,
            "batch_size": fit["batch_size"],
            "median_epoch_seconds": fit["median_epoch_seconds"],
            "median_val_seconds": fit["median_val_seconds"],
            "setup_seconds": fit["setup_seconds"],
            "fit_seconds": fit_seconds,
            "extraction_frames": frames,
            "extraction_seconds_estimated": extraction,
            "total_seconds": fit_seconds + extraction if fit_seconds is not None and extraction is not None else None,
            "peak_gpu_mb": fit["peak_gpu_mb"],
            "resident_gb": fit["resident_gb"],
        }
    shapes = _dig(results.get("train"), ("shapes",)) or _dig(fit, ("shapes",))
    if shapes:
        # The GPU-held cache of BDD-OIA's train + val splits with this detector, from the formula.
        frames = PAPER_TRAIN + PAPER_VAL
        out["paper_scale_resident_gb"] = {
            "frames": frames,
            "global_shape": shapes["global"],
            "object_shape": shapes["objects"],
            "dtype": shapes["dtype"],
            f"{shapes['counts'][1]}_objects": resident_bytes(frames, shapes["counts"][1], shapes) / 1e9,
            "mean_of_uniform_counts": resident_bytes(frames, sum(shapes["counts"]) / 2, shapes) / 1e9,
        }
    return out


def _dig(d, keys):
    for k in keys:
        if not isinstance(d, dict) or k not in d:
            return None
        d = d[k]
    return d


def table(r: dict, s: Settings) -> str:
    def f(v, digits=1):
        return "-" if v is None else f"{v:.{digits}f}"

    rows = [
        (
            "cache: oia cache, detector on the device, images/s (steady)",
            f(r["cache_extract_steady_images_per_s"]),
            f(r["cache_peak_gpu_mb"], 0),
            f"whole build {f(r['cache_extract_images_per_s'])}, batches of {s.extract_batch}",
        ),
        ("detector alone, bf16 + channels_last vs float32 (speed-up)", f(r["detector_bf16_speedup"], 2), "", ""),
    ]
    for src, label in (("resident", "held on the device"), ("memory_mapped", "memory-mapped")):
        for b in s.batch_sizes:
            run = _dig(r.get("details"), ("train", src, str(b))) or {}
            if "error" in run:
                note = run["error"][:70]
            elif run:
                where = f"{run['cache_gb']:.2f} GB held" if "cache_gb" in run else f"{run['workers']} workers"
                note = f"mean {f(run['mean_images_per_s'])}; {where}"
            else:
                note = ""
            rows.append(
                (
                    f"train: cache {label}, batch {b}, images/s",
                    f(r["train_images_per_s"][src][b]),
                    f(r["train_peak_gpu_mb"][src][b], 0),
                    note,
                )
            )
    rows += [
        (f"train: bf16-mixed vs 32-true, batch {s.precision_batch} (speed-up)", f(r["train_bf16_speedup"], 2), "", ""),
        (
            "predict: per-frame latency, batch 1, detector included, ms p50",
            f(r["predict_latency_ms_p50"]),
            f(r["predict_peak_gpu_mb"], 0),
            f"p95 {f(r['predict_latency_ms_p95'])}",
        ),
    ]
    fit = r.get("fit")
    if fit:
        how = "measured" if fit["measured"] else f"projected from {fit['epochs_completed']} epochs"
        rows += [
            (
                f"fit: {fit['epochs']} epochs, batch {fit['batch_size']}, median s per epoch",
                f(fit["median_epoch_seconds"], 2),
                f(fit["peak_gpu_mb"], 0),
                f"validation {f(fit['median_val_seconds'], 2)} s of it",
            ),
            ("fit: wall time, s", f(fit["fit_seconds"], 0), "", f"{how}; setup {f(fit['setup_seconds'], 0)} s"),
            (
                f"fit: + extraction of its {fit['extraction_frames']} frames (estimated), s",
                f(fit["total_seconds"], 0),
                "",
                f"extraction {f(fit['extraction_seconds_estimated'], 0)} s",
            ),
        ]
    paper = r.get("paper_scale_resident_gb")
    if paper:
        most = next(k for k in paper if k.endswith("_objects"))
        rows.append(
            (
                f"cache held on a GPU at BDD-OIA's size ({paper['frames']} frames), GB",
                f(paper[most], 1),
                "",
                f"{most.replace('_', ' ')} per frame; {f(paper['mean_of_uniform_counts'], 1)} at the mean count",
            )
        )
    width = max(len(a) for a, *_ in rows)
    lines = [f"{'benchmark':<{width}}  {'value':>9}  {'peak MB':>8}  note", "-" * (width + 40)]
    lines += [f"{a:<{width}}  {b:>9}  {c:>8}  {d}" for a, b, c, d in rows]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument(
        "--out", help="results file (default: benchmarks/results/gpu.json, gpu-quick.json with --quick)"
    )
    parser.add_argument(
        "--work", help="frames and caches made for the benchmarks (default: benchmarks/results/gpu-work[-quick])"
    )
    parser.add_argument("--quick", action="store_true", help="tiny sizes on the CPU (a smoke run; no GPU needed)")
    parser.add_argument("--device", choices=("cpu", "cuda"), help="where to run (default: cuda; cpu with --quick)")
    parser.add_argument("--skip-fit", action="store_true", help="leave out the 50-epoch fit")
    parser.add_argument(
        "--fit-max-minutes",
        type=float,
        default=3.0,
        help="stop the fit after this much training and project the rest (0: no limit; default %(default)s)",
    )
    parser.add_argument("--fit-epochs", type=int, help="epochs of the fit (default: 50; 2 with --quick)")
    parser.add_argument("--fit-batch-size", type=int, help="batch size of the fit (default: 64; 8 with --quick)")
    parser.add_argument(
        "--only", nargs="+", choices=("cache", "train", "predict", "fit"), help="run only these benchmarks"
    )
    parser.add_argument("--one", help=argparse.SUPPRESS)  # internal: run these benchmarks (a,b,...) in this process
    args = parser.parse_args(argv)
    import torch

    device_name = args.device or ("cpu" if args.quick else "cuda")
    if device_name == "cuda" and not torch.cuda.is_available():
        hint = (
            ""
            if args.quick
            else " For the smoke run on a CPU: make bench-gpu BENCH_ARGS=--quick (python benchmarks/gpu.py --quick)."
        )
        print(
            f"error: benchmarks/gpu.py needs a CUDA GPU and torch sees none (torch {torch.__version__}).{hint}",
            file=sys.stderr,
        )
        return 2
    if device_name == "cpu" and not args.quick:
        print("error: the full GPU benchmark runs on a GPU: use --quick for the CPU smoke run.", file=sys.stderr)
        return 2
    device = (
        torch.device(device_name, 0) if device_name == "cuda" else torch.device("cpu")
    )  # set_device needs the index
    s = QUICK if args.quick else FULL
    suffix = "-quick" if args.quick else ""
    work = Path(args.work or HERE / "results" / f"gpu-work{suffix}").resolve()
    out = Path(args.out or HERE / "results" / f"gpu{suffix}.json")
    os.environ.setdefault("NO_ALBUMENTATIONS_UPDATE", "1")
    os.environ.setdefault("MLFLOW_TRACKING_URI", f"sqlite:///{work / 'mlflow.db'}")
    if args.one:
        for name in args.one.split(","):
            print(f"BENCH-RESULT {name} " + json.dumps(run_one(name, work, s, device, args), default=float), flush=True)
        return 0

    work.mkdir(parents=True, exist_ok=True)
    start = time.time()
    prepare(work, s)
    order = [n for n in ("cache", "train", "predict", "fit") if not (args.only and n not in args.only)]
    order = [n for n in order if not (n == "fit" and args.skip_fit)]
    results: dict[str, dict] = {}
    failed = []
    passed = list(argv if argv is not None else sys.argv[1:])
    # One process per benchmark (its own GPU memory and peak RSS); --quick runs them in one, since
    # there the imports would be most of the time.
    for group in [order] if args.quick else [[n] for n in order]:
        cmd = [sys.executable, str(Path(__file__).resolve()), *passed, "--one", ",".join(group), "--work", str(work)]
        proc = subprocess.run(cmd, cwd=work, capture_output=True, text=True)
        for line in proc.stdout.splitlines():
            if line.startswith("BENCH-RESULT "):
                name, _, payload = line[len("BENCH-RESULT ") :].partition(" ")
                results[name] = res = json.loads(payload)
                errors = [
                    f"{src} {b}"
                    for src in ("resident", "memory_mapped")
                    for b, v in res.get(src, {}).items()
                    if "error" in v
                ]
                failed += [f"{name} {e}" for e in errors]
                if res.get("resident_formula_matches") is False:
                    failed.append(f"{name}: the resident size formula differs from ResidentSplit.nbytes")
                print(
                    f"{name}: {res['seconds']:.0f} s" + (f" (failed: {', '.join(errors)})" if errors else ""),
                    flush=True,
                )
        for name in group:
            if name not in results:
                print(
                    f"{name}: FAILED (exit {proc.returncode})\n{proc.stdout[-2000:]}\n{proc.stderr[-4000:]}",
                    file=sys.stderr,
                )
                results[name] = {"error": f"exit {proc.returncode}", "stderr": proc.stderr[-4000:]}
                failed.append(name)

    r: dict = {
        "machine": machine(),
        "quick": args.quick,
        "device": device_name,
        "settings": asdict(s),
        "command": "make bench-gpu" + (f" BENCH_ARGS='{' '.join(passed)}'" if passed else ""),
    }
    if device.type == "cuda":
        props = torch.cuda.get_device_properties(device)
        r["machine"].update(
            gpu=torch.cuda.get_device_name(device), gpu_memory_gb=props.total_memory / 1e9, cuda=torch.version.cuda
        )
    r.update(summary(results, s))
    r["peak_rss_mb"] = {name: res.get("peak_rss_mb") for name, res in results.items()}
    r["details"] = results
    r["failed"] = failed
    r["seconds"] = time.time() - start
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(r, indent=1, default=float))
    print("\n" + table(r, s))
    where = r["machine"]["gpu"] or f"{r['machine']['cpu']} ({r['machine']['cores']} cores)"
    print(f"\n{out} written in {r['seconds'] / 60:.1f} min on {where}.")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
