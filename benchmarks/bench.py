"""``make bench``: where the time goes, at the paper's setting (720x1280 frames, ResNet-50-FPN
detector, top-10 head), as ratios measured side by side on one machine.

    python benchmarks/bench.py [--quick] [--out benchmarks/results/latest.json]

Each benchmark runs in its own process (peak RSS only grows, so it is measured per process) on
synthetic frames made for the purpose; timings are medians over repeated steps after warm-up.

* data: decode + transform images/s of one DataLoader worker vs a bare ``cv2.imdecode`` of the same files;
* cache: images/s of ``oia cache`` (the detector's pass); the detector alone in the fast precision
  + channels_last vs float32, alternating;
* training: images/s of Lightning training steps with the detector inline; and, alternating round
  by round in one process, from the feature cache, from the same batches already in memory (the
  limit), and in memory under the fast precision + channels_last; same model, batches of 2;
* detector training: seconds per step of the demo's detector (MobileNetV3-FPN, 224x384 frames,
  batches of 8, the demo's precision) with torchvision's CPU kernels vs ``prepare_for_cpu_training``,
  alternating round by round;
* predict: per-frame latency of ``oia predict`` (detector included), batch 1;
* suite: detector forward passes per image per cache key over a shortened ablation suite, counted by a
  forward hook in every process the suite starts (``benchmarks/hooks/sitecustomize.py``).

The fast precision is bf16 where the CPU runs it natively and float32 elsewhere (emulated bf16 is
about 11x slower: :mod:`oia_lightning.runtime.precision`); the results and the table say which ran. The
detector is random (``weights: null``): its cost does not depend on its weights, and it
needs no download. Absolute times on shared machines are noisy; the ratios are the result.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from functools import partial
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
CONFIGS = ROOT / "configs"
HOOKS = HERE / "hooks"

# The paper's full model on native frames with a random ResNet-50-FPN detector; no workers, so
# that every benchmark's work happens in the process it measures.
MODEL = [
    "--config",
    str(CONFIGS / "paper/top10.yaml"),
    "--model.backbone.init_args.weights",
    "null",
    "--data.image_size",
    "null",
    "--data.batch_size",
    "2",
    "--data.num_workers",
    "0",
    "--trainer.accelerator",
    "cpu",
]
SIZES = {"full": {"train": 6, "val": 2, "test": 4}, "quick": {"train": 4, "val": 2, "test": 3}}
# The shortened suite: small random detector, tiny frames, one seed, one short epoch per run.
SUITE_DATA = {"train": 16, "val": 8, "test": 8, "height": 96, "width": 160}
DETECTOR_DATA = {"train": 24, "val": 2, "test": 2, "height": 224, "width": 384}  # the demo's frames
SUITE_ABLATIONS = ["top10", "top5", "random10", "local_selector", "lambda_0"]
SUITE_EXTRA = [
    "--model.backbone.init_args.architecture",
    "fasterrcnn_mobilenet_v3_large_320_fpn",
    "--model.backbone.init_args.weights",
    "null",
    "--model.backbone.init_args.max_objects",
    "12",
    "--data.batch_size",
    "4",
    "--data.num_workers",
    "0",
    "--trainer.accelerator",
    "cpu",
    "--trainer.max_epochs",
    "1",
    "--trainer.limit_train_batches",
    "2",
]


# ------------------------------------------------------------------------ measurements
def rss_mb() -> dict[str, float]:
    """Resident memory now: total, anonymous (heap) and file-backed (e.g. memory maps), MB."""
    out = {}
    with open("/proc/self/status") as f:
        for line in f:
            key, _, value = line.partition(":")
            if key in ("VmRSS", "RssAnon", "RssFile"):
                out[key] = int(value.split()[0]) / 1024
    return out


def peak_rss_mb() -> float:
    """This process's peak RSS since it started (VmHWM; unlike ru_maxrss it does not carry over
    the parent's peak through fork and exec)."""
    with open("/proc/self/status") as f:
        return next(int(line.split()[1]) / 1024 for line in f if line.startswith("VmHWM:"))


def _rate(timer: StepTimer, skip: int) -> tuple[float, list[float]]:
    """Images/s over the steps after the first ``skip``, and those steps' seconds."""
    seconds = [b - a for a, b in zip(timer.times, timer.times[1:])][skip:]
    return sum(timer.images[skip:]) / sum(seconds), seconds


try:
    from lightning.pytorch import Callback
except ImportError:  # the parent process needs no Lightning
    Callback = object


class StepTimer(Callback):
    """Times each training or prediction step start to start (data loading included), counts its
    images and samples RSS."""

    def __init__(self) -> None:
        self.times: list[float] = []
        self.ends: list[float] = []
        self.images: list[int] = []
        self.rss: list[dict[str, float]] = []

    def fetch_seconds(self, skip: int) -> list[float]:
        """Per step, the time between the previous step's end and this one's start: the loader's share."""
        return [start - end for start, end in zip(self.times[1:], self.ends)][skip:]

    def _tick(self) -> None:
        self.times.append(time.perf_counter())
        self.rss.append(rss_mb())

    def on_train_batch_start(self, trainer, module, batch, *args) -> None:
        self.images.append(len(batch["file_name"]))
        self._tick()

    def on_train_batch_end(self, *args) -> None:
        self.ends.append(time.perf_counter())

    def on_train_end(self, *args) -> None:
        self._tick()

    def on_predict_batch_start(self, trainer, module, batch, *args) -> None:
        self.images.append(len(batch["file_name"]))
        self._tick()

    def on_predict_end(self, *args) -> None:
        self._tick()


def _trainer(steps: int, timer: StepTimer, precision: str | None = None):
    from lightning.pytorch import Trainer

    return Trainer(
        accelerator="cpu",
        devices=1,
        max_steps=steps,
        limit_val_batches=0,
        num_sanity_val_steps=0,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        callbacks=[timer],
        precision=precision or "32-true",
    )


def _components(args: list[str]):
    from oia_lightning.experiments.cache import load_components

    return load_components(args)


def _precision(args: list[str]) -> str | None:
    return args[args.index("--trainer.precision") + 1] if "--trainer.precision" in args else None


# ----------------------------------------------------------------------- benchmarks
def bench_data(work: Path, repeats: int) -> dict:
    """Images/s of one worker: bare cv2.imdecode vs the data module's decode + transform + collate."""
    import cv2
    import numpy as np
    import torch

    from oia_lightning.data.datamodule import OIADataModule
    from oia_lightning.data.datasets import collate
    from oia_lightning.data.transforms import keep_freed_frames

    cv2.setNumThreads(1)  # as in a DataLoader worker
    torch.set_num_threads(1)
    keep_freed_frames()  # as the data module's worker_init_fn does
    dm = OIADataModule(root=str(work / "frames"), batch_size=2, num_workers=0)
    dm.setup(None)
    datasets = [dm.dataset(s) for s in ("train", "val", "test")]
    items = [(ds, i) for ds in datasets for i in range(len(ds))]
    files = [ds.samples[i].image_path for ds, i in items]

    def bare() -> None:
        for f in files:
            cv2.imdecode(np.fromfile(f, dtype=np.uint8), cv2.IMREAD_COLOR)

    def pipeline() -> None:
        batch = []
        for ds, i in items:
            batch.append(ds[i])
            if len(batch) == 2:
                collate(batch)
                batch = []

    files, items = files * 4, items * 4  # enough frames per pass for a stable rate
    rates: dict[str, list[float]] = {"bare": [], "pipeline": []}
    for _ in range(repeats):  # interleaved, so that both see the same machine load
        for name, fn in (("bare", bare), ("pipeline", pipeline)):
            t = time.perf_counter()
            fn()
            rates[name].append(len(files) / (time.perf_counter() - t))
    return {
        "decode_images_per_s": statistics.median(rates["bare"]),
        "pipeline_images_per_s": statistics.median(rates["pipeline"]),
        "images_per_pass": len(files),
        "frame": list(datasets[0][0]["image"].shape[1:]),
        "repeats": repeats,
    }


def bench_cache(work: Path, rounds: int) -> dict:
    """Build the cache of the training and validation splits (images/s of the detector's pass),
    then time the detector alone in float32 and in the fast precision + channels_last, alternating."""
    import shutil

    import torch

    from oia_lightning.experiments import cache
    from oia_lightning.runtime import precision

    folder = work / "cache"
    if folder.exists():
        shutil.rmtree(folder)
    model, dm = _components([*MODEL, "--data.root", str(work / "frames")])
    det = model.backbone
    splits = ("train", "val")
    n = sum(len(dm.split_data(s).samples) for s in splits)
    frame = torch.zeros(1, 3, 720, 1280, dtype=torch.uint8)
    with torch.inference_mode():
        det(frame)  # warm-up: oneDNN builds its kernels on the first pass
    t = time.perf_counter()
    cache.build(folder, det, dm, splits=splits, progress=False)
    seconds = time.perf_counter() - t

    image = dm.dataset("train")[0]["image"][None]
    fast, _ = precision.detector_precision()
    modes = {"float32": ("32", torch.contiguous_format), "fast_channels_last": (fast, torch.channels_last)}
    times: dict[str, list[float]] = {m: [] for m in modes}
    with torch.inference_mode():
        for r in range(rounds + 1):  # round 0 warms each mode up
            for mode, (mode_precision, layout) in modes.items():
                det.precision = mode_precision
                det.to(memory_format=layout)
                t = time.perf_counter()
                det(image)
                if r:
                    times[mode].append(time.perf_counter() - t)
    return {
        "images_per_s": n / seconds,
        "images": n,
        "bytes_per_image": _size(folder) / n,
        "detector_seconds": times,
        "fast_precision": fast,
        "fast_channels_last_speedup": statistics.median(times["float32"])
        / statistics.median(times["fast_channels_last"]),
    }


def _size(folder: Path) -> int:
    return sum(f.stat().st_size for f in folder.rglob("*") if f.is_file())


def bench_train_inline(work: Path, steps: int, skip: int) -> dict:
    """Lightning training steps with the detector inline (frames decoded in the loop)."""
    model, dm = _components([*MODEL, "--data.root", str(work / "frames")])
    timer = StepTimer()
    _trainer(steps, timer).fit(model, datamodule=dm)
    rate, seconds = _rate(timer, skip)
    return {
        "images_per_s": rate,
        "step_seconds": seconds,
        "step_images": timer.images[skip:],
        "objects_per_image": model.backbone.max_objects,
    }


def bench_train_side_by_side(work: Path, rounds: int, steps: int, skip: int) -> dict:
    """The same model's training steps, alternating round by round: from the feature cache, from
    the same batches already in memory (the limit), and in memory under the fast precision + channels_last."""
    import torch
    from torch.utils.data import DataLoader

    from oia_lightning.runtime import precision

    model, dm = _components([*MODEL, "--data.root", str(work / "frames"), "--data.features", str(work / "cache")])
    dm.setup("fit")
    in_memory = DataLoader(list(dm.train_dataloader()), batch_size=None, shuffle=False)
    modes = {
        "cached": (None, torch.contiguous_format),
        "in_memory": (None, torch.contiguous_format),
        "in_memory_fast_channels_last": (precision.choose("cpu")[0], torch.channels_last),
    }
    # Memory first (it warms up too): three epochs from the cache, RSS after each step.
    epoch = len(in_memory)
    timer = StepTimer()
    _trainer(3 * epoch, timer).fit(model, datamodule=dm)
    rss = [r["VmRSS"] for r in timer.rss]
    memory = {
        "epochs": 3,
        "steps_per_epoch": epoch,
        "rss_mb": rss,
        "growth_mb_epoch_1_to_3": rss[-1] - rss[epoch],
    }  # after the first epoch's allocations

    rates: dict[str, list[float]] = {m: [] for m in modes}
    seconds: dict[str, list[list[float]]] = {m: [] for m in modes}
    fetch: dict[str, list[float]] = {m: [] for m in modes}
    for _ in range(rounds):
        for mode, (mode_precision, layout) in modes.items():
            model.to(memory_format=layout)
            timer = StepTimer()
            trainer = _trainer(steps, timer, mode_precision)
            if mode == "cached":
                trainer.fit(model, datamodule=dm)
            else:
                trainer.fit(model, train_dataloaders=in_memory)
            rate, secs = _rate(timer, skip)
            rates[mode].append(rate)
            seconds[mode].append(secs)
            fetch[mode] += timer.fetch_seconds(skip)
    out = {f"{m}_images_per_s": statistics.median(v) for m, v in rates.items()}
    step = statistics.median([x for run in seconds["cached"] for x in run])
    out.update(
        round_images_per_s=rates,
        step_seconds=seconds,
        # The time the cached loader adds to a step (next batch fetched, in the training process),
        # against the in-memory one: what the cache costs beside the model's own work.
        fetch_seconds_median={m: statistics.median(v) for m, v in fetch.items()},
        cached_fetch_share_of_step=statistics.median(fetch["cached"]) / step,
        objects_per_image=model.backbone.max_objects,
        cached_memory=memory,
        cached_rss_growth_mb=memory["growth_mb_epoch_1_to_3"],
    )
    return out


DEMO = [
    "--config",
    str(CONFIGS / "demo/demo.yaml"),
    "--model.backbone.init_args.weights",
    "null",
    "--trainer.accelerator",
    "cpu",
]


def _demo_batches(work: Path, batch: int, count: int):
    """The demo's model (random detector) and ``count`` in-memory batches of ``batch`` cached
    images at its widths: scene maps and object features of the detector's shapes (its output on a
    224x384 frame), 0 to ``max_objects`` objects per image, random labels."""
    import torch

    from oia_lightning.models.backbones import BackboneOutput

    model, _ = _components([*DEMO, "--data.root", str(work / "detector-frames")])
    bb = model.backbone
    with torch.no_grad():
        probe = bb(torch.zeros(1, 3, 224, 384, dtype=torch.uint8))
    g = torch.Generator().manual_seed(0)
    scale = float(probe.global_features.abs().mean()) or 1.0
    batches = []
    for _ in range(count):
        counts = torch.randint(0, bb.max_objects + 1, (batch,), generator=g).tolist()
        obj = [torch.randn(n, bb.object_channels, 7, 7, generator=g) * scale for n in counts]
        features = BackboneOutput(
            torch.randn(batch, *probe.global_features.shape[1:], generator=g) * scale,
            obj,
            [torch.rand(n, 4, generator=g) * 200 for n in counts],
            [torch.rand(n, generator=g) for n in counts],
            [torch.randint(1, 10, (n,), generator=g) for n in counts],
            torch.tensor([[224, 384]] * batch),
        )
        batches.append(
            {
                "features": features,
                "file_name": [f"{i}.jpg" for i in range(batch)],
                "actions": torch.randint(0, 2, (batch, 4), generator=g).float(),
                "explanations": torch.randint(0, 2, (batch, 21), generator=g).float(),
            }
        )
    return model, batches


def _per_image_forward(selector):
    """``selector.forward`` the earlier way, image by image (tests/support/per_image_selection.py)."""
    sys.path.insert(0, str(ROOT / "tests" / "support"))
    from per_image_selection import per_image_select

    from oia_lightning.models.selectors import Selection, as_objects

    def forward(objects, global_features):
        rows = as_objects(objects)  # the model passes the batch's BatchObjects: its images' rows one by one
        features, mask, indices, _ = per_image_select(selector, rows.per_image(rows.features), global_features)
        return Selection(features, mask.to(features.device), indices.to(features.device), scene=global_features)

    return forward


def _step_times(model, optimizer, batches) -> list[float]:
    """Seconds of each training step (forward, loss, backward, optimiser step) over ``batches``."""
    times = []
    for b in batches:
        start = time.perf_counter()
        loss = model.losses(model(b), b)["loss"]
        loss.backward()
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)
        times.append(time.perf_counter() - start)
    return times


def bench_trainable(work: Path, rounds: int, steps: int, batch: int = 128) -> dict:
    """The trainable part at the demo's widths (global module, top-k selector, head; forward,
    loss, backward, optimizer step) on in-memory cached batches of ``batch``: the per-image
    selection path against the batched one, alternating round by round; same model, same outputs."""
    import torch

    model, batches = _demo_batches(work, batch, steps + 1)
    model.train()
    optimizer = torch.optim.SGD([p for p in model.parameters() if p.requires_grad], lr=1e-4)
    batched, per_image = model.selector.forward, _per_image_forward(model.selector)
    with torch.no_grad():  # the same outputs both ways (dropout off for the check)
        model.eval()
        want = model(batches[0]).action_logits
        model.selector.forward = per_image
        got = model(batches[0]).action_logits
        model.selector.forward = batched
        model.train()
    max_diff = float((got - want).abs().max())
    torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-5)

    def run(forward) -> float:
        model.selector.forward = forward
        times = _step_times(model, optimizer, batches)
        model.selector.forward = batched
        return statistics.median(times[1:])  # the first step warms up

    seconds: dict[str, list[float]] = {"per_image": [], "batched": []}
    for _ in range(rounds):
        seconds["per_image"].append(run(per_image))
        seconds["batched"].append(run(batched))
    step = {k: statistics.median(v) for k, v in seconds.items()}
    return {
        "batch": batch,
        "objects_per_image_max": model.backbone.max_objects,
        "k": model.selector.k,
        "per_image_images_per_s": batch / step["per_image"],
        "batched_images_per_s": batch / step["batched"],
        "speedup": step["per_image"] / step["batched"],
        "per_image_overhead_ms_per_image": 1000 * (step["per_image"] - step["batched"]) / batch,
        "round_step_seconds": seconds,
        "outputs_max_abs_difference": max_diff,
    }


def bench_fused_optimizer(work: Path, rounds: int, steps: int, batch: int = 16) -> dict:
    """A training step of the demo's model (``configs/demo/demo.yaml``: Adam, ``fused: true``) on
    in-memory cached batches of ``batch`` (the demo's batch size), with the config's optimizer
    against the same one unfused (torch's default on CPU, one tensor at a time), alternating
    round by round; and the optimizer step alone over the demo detector's parameters (AdamW)."""
    import torch

    from oia_lightning.detector.module import build_detector

    model, batches = _demo_batches(work, batch, steps + 1)
    model.train()
    params = [p for p in model.parameters() if p.requires_grad]
    optimizers = {"fused": model.configure_optimizers()["optimizer"]}
    assert optimizers["fused"].defaults.get("fused"), "configs/paper/top10.yaml no longer asks for the fused optimizer"
    optimizers["default"] = torch.optim.Adam(params, **{**optimizers["fused"].defaults, "fused": None})
    detector = [p for p in build_detector("fasterrcnn_mobilenet_v3_large_320_fpn").parameters() if p.requires_grad]
    for p in detector:
        p.grad = torch.zeros_like(p)
    alone = {"fused": torch.optim.AdamW(detector, lr=1e-4, fused=True), "default": torch.optim.AdamW(detector, lr=1e-4)}
    step: dict[str, list[float]] = {m: [] for m in optimizers}
    detector_step: dict[str, list[float]] = {m: [] for m in optimizers}
    for _ in range(rounds):
        for name in optimizers:
            step[name].append(
                statistics.median(_step_times(model, optimizers[name], batches)[1:])
            )  # the first warms up
            times = []
            for _ in range(steps):
                start = time.perf_counter()
                alone[name].step()
                times.append(time.perf_counter() - start)
            detector_step[name].append(statistics.median(times[1:]))
    median = {m: statistics.median(v) for m, v in step.items()}
    detector_median = {m: statistics.median(v) for m, v in detector_step.items()}
    return {
        "batch": batch,
        "round_step_seconds": step,
        "step_seconds": median,
        "speedup": median["default"] / median["fused"],
        "detector_optimizer_step_seconds": detector_median,
        "detector_optimizer_speedup": detector_median["default"] / detector_median["fused"],
        "trainable_parameters": sum(p.numel() for p in params),
        "detector_parameters": sum(p.numel() for p in detector),
    }


BRANCH = [
    "--config",
    str(CONFIGS / "demo/demo_branch.yaml"),
    "--model.backbone.init_args.weights",
    "null",
    "--trainer.accelerator",
    "cpu",
]


#: The scene benchmarks' demo configs: the frozen scene, the light branch, the ResNet-18 branch.
SCENE_CONFIGS = {
    "scene_frozen": "demo/demo_beyond.yaml",
    "scene_branch": "demo/demo_branch.yaml",
    "scene_resnet": "demo/demo_resnet.yaml",
}


def bench_scene_branch(work: Path, steps: int, batch: int = 16, variant: str = "scene_branch") -> dict:
    """A training step of a demo model from in-memory cached batches of ``batch`` (the demo's batch
    size) with the cached half-size frames, for each :data:`SCENE_CONFIGS` variant: the
    scene-layout model's frozen scene (``demo_beyond.yaml``), with the light scene branch
    (``demo_branch.yaml``) or with the ResNet-18 branch (``demo_resnet.yaml``): seconds per step,
    seconds per demo epoch (800 scenes); this process's peak RSS is the memory it took
    (``run_one`` records it)."""
    import torch

    config = CONFIGS / SCENE_CONFIGS[variant]
    model, _ = _components(["--config", str(config), *BRANCH[2:], "--data.root", str(work / "detector-frames")])
    _, batches = _demo_batches(work, batch, steps + 1)
    g = torch.Generator().manual_seed(1)
    for b in batches:
        b["features"].scene_image = torch.randint(0, 256, (batch, 3, 112, 192), dtype=torch.uint8, generator=g)
    model.train()
    times = _step_times(model, model.configure_optimizers()["optimizer"], batches)
    step = statistics.median(times[1:])  # the first step warms up
    return {"batch": batch, "step_seconds": step, "epoch_seconds_800": step * 800 / batch, "steps": times}


def _fit_rate(work: Path, steps: int) -> float:
    """Images/s of the demo config's training (Lightning, DataLoader workers as configured) from
    its feature cache, over the steps after the first epoch's."""
    model, dm = _components(
        [*DEMO, "--data.root", str(work / "detector-frames"), "--data.features", str(work / "demo-cache")]
    )
    from oia_lightning.runtime import threads

    threads.configure()  # as `oia fit` sets it
    timer = StepTimer()
    _trainer(steps, timer).fit(model, datamodule=dm)
    return _rate(timer, 2)[0]


def bench_two_at_once(work: Path, steps: int) -> dict:
    """Two trainings at once on this machine, each one's images/s over one alone: the demo config
    from its cache, each in its own process, started together; the solo figure measured before
    and after them (its median is the reference)."""
    from oia_lightning.experiments import cache

    folder = work / "demo-cache"
    model, dm = _components([*DEMO, "--data.root", str(work / "detector-frames")])
    cache.build(folder, model.backbone, dm, splits=["train", "val"], progress=False)  # once: later builds find it whole

    def launch(n: int) -> list[float]:
        cmd = [
            sys.executable,
            str(Path(__file__).resolve()),
            "--one",
            "fit_rate",
            "--work",
            str(work),
            "--steps",
            str(steps),
        ]
        procs = [
            subprocess.Popen(cmd, cwd=work, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for _ in range(n)
        ]
        rates = []
        for proc in procs:
            out, err = proc.communicate()
            line = next((x for x in out.splitlines() if x.startswith("BENCH-RESULT ")), None)
            if proc.returncode != 0 or line is None:
                raise RuntimeError(f"fit_rate failed:\n{err[-3000:]}")
            rates.append(json.loads(line[len("BENCH-RESULT ") :])["images_per_s"])
        return rates

    solo = launch(1)
    pair = launch(2)
    solo += launch(1)
    reference = statistics.median(solo)
    return {
        "solo_images_per_s": solo,
        "pair_images_per_s": pair,
        "ratios": [r / reference for r in pair],
        "two_at_once_ratio": min(pair) / reference,
        "steps": steps,
        "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY"),
    }


def bench_detector_train(work: Path, rounds: int, steps: int) -> dict:
    """Training steps of the demo's detector, torchvision's CPU kernels vs the faster ones, alternating."""
    import torch
    from omegaconf import OmegaConf

    from oia_lightning.detector.cpu_training import prepare_for_cpu_training
    from oia_lightning.detector.datamodule import DetectionDataModule
    from oia_lightning.detector.module import build_detector
    from oia_lightning.models.backbones import to_float_images
    from oia_lightning.runtime import precision

    config = OmegaConf.to_container(OmegaConf.load(CONFIGS / "detector" / "demo.yaml"))  # the demo's settings
    batch_size = config["data"]["batch_size"]
    dm = DetectionDataModule(root=str(work / "detector-frames"), batch_size=batch_size, num_workers=0)
    dm.setup("fit")
    batches = list(dm.train_dataloader())
    det = config["model"]

    def build():  # the demo's detector as configured (a config without anchor sizes: the architecture's)
        return build_detector(det["architecture"], anchor_sizes=det.get("anchor_sizes"), **det.get("model_kwargs", {}))

    models = {"torchvision": build(), "prepared": prepare_for_cpu_training(build())}
    optimizers = {m: torch.optim.AdamW(model.parameters(), lr=1e-4) for m, model in models.items()}
    times: dict[str, list[float]] = {m: [] for m in models}
    bf16 = precision.choose("cpu")[0] == precision.BF16  # as `precision: auto` trains the demo's detector
    for r in range(rounds + 1):  # round 0 warms each variant up
        for name, model in models.items():
            model.train()
            for i in range(steps):
                batch = batches[i % len(batches)]
                targets = [{"boxes": b, "labels": c} for b, c in zip(batch["boxes"], batch["labels"], strict=True)]
                t = time.perf_counter()
                with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                    loss = sum(model(to_float_images(batch["image"]), targets).values())
                optimizers[name].zero_grad()
                loss.backward()
                optimizers[name].step()
                if r:
                    times[name].append(time.perf_counter() - t)
    median = {m: statistics.median(v) for m, v in times.items()}
    return {
        "step_seconds": times,
        "median_step_seconds": median,
        "batch_size": batch_size,
        "bf16": bf16,
        "speedup": median["torchvision"] / median["prepared"],
    }


def bench_predict(work: Path, skip: int) -> dict:
    """Per-frame latency of `oia predict`, batch 1, detector included (decode and writing too)."""
    sys.path.insert(0, str(HERE))
    from oia_lightning.cli import cli_main

    args = [
        *MODEL,
        "--data.root",
        str(work / "frames"),
        "--data.batch_size",
        "1",
        "--data.predict_split",
        "test",
        "--output",
        str(work / "predictions.jsonl"),
        "--trainer.callbacks+=bench.StepTimer",
    ]
    cli = cli_main(["predict", *args])
    timer = next(c for c in cli.trainer.callbacks if type(c).__name__ == "StepTimer")
    intervals = [b - a for a, b in zip(timer.times, timer.times[1:])][skip:]
    ms = sorted(1000 * x for x in intervals)
    return {"latency_ms_p50": statistics.median(ms), "latency_ms_max": ms[-1], "frames": len(ms)}


def bench_suite(work: Path, quick: bool) -> dict:
    """Detector passes over a shortened ablation suite, counted in every process it starts."""
    import shutil

    from oia_lightning.data.datamodule import OIADataModule

    root = work / "suite-frames"
    counts = work / "detector-passes.jsonl"
    counts.unlink(missing_ok=True)
    shutil.rmtree(work / "data" / "cache", ignore_errors=True)  # the suite builds its cache itself
    env = {
        **os.environ,
        "OIA_COUNT_DETECTOR_PASSES": str(counts),
        "NO_ALBUMENTATIONS_UPDATE": "1",
        "PYTHONPATH": os.pathsep.join([str(HOOKS), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep),
        "MLFLOW_TRACKING_URI": f"sqlite:///{work / 'suite-mlflow.db'}",
    }
    ablations = SUITE_ABLATIONS[:3] if quick else SUITE_ABLATIONS
    cmd = [
        sys.executable,
        "-m",
        "oia_lightning.experiments.ablations",
        "--data",
        str(root),
        "--seeds",
        "0",
        "--only",
        *ablations,
        "--experiment",
        "bench-suite",
        "--suite",
        f"bench-{int(time.time())}",
        "--no-report",
        "--",
        *SUITE_EXTRA,
    ]
    start = time.perf_counter()
    proc = subprocess.run(cmd, cwd=work, env=env, capture_output=True, text=True)
    seconds = time.perf_counter() - start
    if proc.returncode != 0:
        raise RuntimeError(
            f"the ablation suite failed ({proc.returncode}):\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
        )
    passes: dict[str, int] = {}
    processes, peak = 0, 0.0
    for line in counts.read_text().splitlines():
        rec = json.loads(line)
        processes += 1
        peak = max(peak, rec["peak_rss_mb"])
        for key, n in rec["images"].items():
            passes[key] = passes.get(key, 0) + n
    dm = OIADataModule(root=str(root), batch_size=1, num_workers=0)
    images = sum(len(dm.split_data(s).samples) for s in ("train", "val", "test"))
    total = sum(passes.values())
    return {
        "suite_detector_passes_per_image": total / (images * max(len(passes), 1)),
        "runs": len(ablations),
        "ablations": ablations,
        "images": images,
        "detector_images": total,
        "cache_keys": len(passes),
        "processes_counted": processes,
        "seconds": seconds,
        "peak_rss_of_its_processes_mb": peak,
        "source": "oia_lightning.experiments.ablations",
    }


# ------------------------------------------------------------------------ the runner
def run_one(name: str, work: Path, quick: bool, steps: int | None = None) -> dict:
    rounds = 3
    benches = {
        "data": lambda: bench_data(work, 5 if quick else 9),
        "cache": lambda: bench_cache(work, 2),
        "train_inline": lambda: bench_train_inline(work, 3 if quick else 4, 1),
        "train_cached": lambda: bench_train_side_by_side(work, rounds, 3 if quick else 4, 1),
        "detector_train": lambda: bench_detector_train(work, 2 if quick else 3, 3 if quick else 5),
        "trainable": lambda: bench_trainable(work, 2 if quick else 3, 3 if quick else 6, 32 if quick else 128),
        "fused_optimizer": lambda: bench_fused_optimizer(work, 2 if quick else 3, 4 if quick else 12),
        "two_at_once": lambda: bench_two_at_once(work, 8 if quick else 40),
        "fit_rate": lambda: {"images_per_s": _fit_rate(work, steps or (8 if quick else 40))},
        "predict": lambda: bench_predict(work, 1),
        **{v: partial(bench_scene_branch, work, 4 if quick else 12, variant=v) for v in SCENE_CONFIGS},
        "suite": lambda: bench_suite(work, quick),
    }
    result = benches[name]()
    result["peak_rss_mb"] = max(peak_rss_mb(), result.get("peak_rss_of_its_processes_mb", 0.0))
    return result


def machine() -> dict:
    import torch

    from oia_lightning.runtime.precision import cpu_name

    cpu = cpu_name()
    commit = subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True
    ).stdout.strip()
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "gpu": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
        "git_commit": commit,
    }


def prepare(work: Path, quick: bool) -> None:
    from oia_lightning.data.synthetic import generate

    frames = work / "frames"
    sizes = SIZES["quick" if quick else "full"]
    if not (frames / "train_25k_images_actions.json").is_file():
        generate(frames, height=720, width=1280, seed=0, progress=False, **sizes)
    if not (work / "suite-frames" / "train_25k_images_actions.json").is_file():
        generate(work / "suite-frames", seed=1, progress=False, **SUITE_DATA)
    if not (work / "detector-frames" / "train_25k_images_actions.json").is_file():
        generate(work / "detector-frames", seed=2, progress=False, **DETECTOR_DATA)
    if not (work / "configs").exists():  # the suite runs in the work folder and reads configs/ from there
        (work / "configs").symlink_to(CONFIGS)


def table(r: dict) -> str:
    def f(key, digits=2):
        v = r.get(key)
        return "-" if v is None else f"{v:.{digits}f}"

    fast = r.get("fast_precision", {}).get("trainer", "bf16-mixed")
    rows = [
        ("data: bare cv2.imdecode, images/s per worker", f("decode_images_per_s", 1), ""),
        (
            "data: decode + transform + collate, images/s per worker",
            f("pipeline_images_per_s", 1),
            f"{r['pipeline_vs_decode']:.2f} x bare decode",
        ),
        ("cache: detector pass (oia cache), images/s", f("cache_extract_images_per_s", 3), ""),
        (
            f"detector alone, {fast} + channels_last vs float32 (speed-up)",
            f("detector_fast_channels_last_speedup", 2),
            "",
        ),
        ("train: detector inline, images/s", f("train_inline_images_per_s", 3), ""),
        (
            "train: from the feature cache, images/s",
            f("train_cached_images_per_s", 3),
            f"{r['cached_vs_inline']:.2f} x inline",
        ),
        (
            "train: batches already in memory (the limit), images/s",
            f("train_in_memory_images_per_s", 3),
            f"cached = {r['cached_vs_in_memory']:.2f} x this",
        ),
        ("train: cached loader's time per step, share of the step", f("cached_fetch_share_of_step", 4), ""),
        (
            f"trainable part, demo widths, batch {r['details'].get('trainable', {}).get('batch', '-')}: per-image selection, images/s",
            f("train_per_image_images_per_s", 1),
            "",
        ),
        (
            "trainable part, batched selection, images/s",
            f("train_batched_images_per_s", 1),
            f"{r['train_batched_vs_per_image']:.2f} x per-image" if r.get("train_batched_vs_per_image") else "",
        ),
        (
            "trainable part, per-image path's Python overhead, ms per image",
            f("train_per_image_overhead_ms_per_image", 3),
            "",
        ),
        ("two demo trainings at once, each one's images/s over one alone (min)", f("train_two_at_once_ratio", 2), ""),
        (
            "demo training step, batch 16, fused Adam (configs/paper/top10.yaml), s",
            f"{r['fused_step_s']['fused']:.3f}" if r.get("fused_step_s") else "-",
            f"{r['fused_speedup']:.2f} x unfused; detector's AdamW step alone {r['fused_detector_optimizer_speedup']:.2f} x"
            if r.get("fused_speedup")
            else "",
        ),
        ("train: RSS growth over epochs 2-3 from the cache, MB", f("cached_rss_growth_mb", 0), ""),
        (
            f"train: in memory, {fast} + channels_last, images/s",
            f("train_in_memory_fast_channels_last_images_per_s", 3),
            f"{r['in_memory_fast_speedup']:.2f} x float32",
        ),
        (
            f"detector training (demo's, {fast}), s per step of 8, faster CPU kernels",
            f"{r['detector_train_step_s']['prepared']:.3f}" if r.get("detector_train_step_s") else "-",
            f"{r['detector_train_speedup']:.2f} x torchvision's" if r.get("detector_train_speedup") else "",
        ),
        ("predict: per-frame latency, batch 1, detector included, ms (p50)", f("predict_latency_ms_p50", 0), ""),
        (
            "demo epoch from the cache, scene layout model (frozen scene), s",
            f("scene_frozen_epoch_s", 1),
            f"peak RSS {f('scene_frozen_peak_rss_mb', 0)} MB",
        ),
        (
            "demo epoch from the cache, + trainable scene branch, s",
            f("scene_branch_epoch_s", 1),
            (f"{r['scene_branch_epoch_vs_frozen']:.2f} x frozen; " if r.get("scene_branch_epoch_vs_frozen") else "")
            + f"peak RSS {f('scene_branch_peak_rss_mb', 0)} MB",
        ),
        (
            "demo epoch from the cache, + ResNet-18 scene branch, s",
            f("scene_resnet_epoch_s", 1),
            (f"{r['scene_resnet_epoch_vs_frozen']:.2f} x frozen; " if r.get("scene_resnet_epoch_vs_frozen") else "")
            + f"peak RSS {f('scene_resnet_peak_rss_mb', 0)} MB",
        ),
        (
            "suite: detector passes per image per cache key",
            f("suite_detector_passes_per_image", 2),
            f"{r['suite']['runs']} runs, {r['suite']['cache_keys']} key(s)" if r.get("suite") else "",
        ),
    ]
    width = max(len(a) for a, _, _ in rows)
    lines = [f"{'benchmark':<{width}}  {'value':>9}  ratio", "-" * (width + 30)]
    lines += [f"{a:<{width}}  {b:>9}  {c}" for a, b, c in rows]
    lines.append("peak RSS, MB: " + ", ".join(f"{k} {v:.0f}" for k, v in r["peak_rss_mb"].items()))
    return "\n".join(lines)


DEFAULT_OUT = HERE / "results" / "latest.json"


def recorded_command(args: argparse.Namespace) -> str:
    """The `make bench` line that makes this record again, every flag that shaped it or placed it."""
    flags = " ".join(
        (["--quick"] if args.quick else [])
        + ([f"--threads {args.threads}"] if args.threads else [])
        + ([f"--only {' '.join(args.only)}"] if args.only else [])
        + ([f"--out {args.out}"] if Path(args.out).resolve() != DEFAULT_OUT else [])
    )
    return "make bench" + (f" BENCH_ARGS='{flags}'" if flags else "")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default=str(DEFAULT_OUT))
    parser.add_argument(
        "--work", default=str(HERE / "results" / "work"), help="frames, caches and stores made for the benchmarks"
    )
    parser.add_argument("--quick", action="store_true", help="fewer frames and steps (a smoke run)")
    parser.add_argument(
        "--threads",
        type=int,
        default=None,
        help="torch threads per benchmark process (default: torch's, one per core); 1 is steadier on a shared machine",
    )
    parser.add_argument("--only", nargs="+", help="run only these benchmarks (the JSON then lacks the others)")
    parser.add_argument("--one", help=argparse.SUPPRESS)  # internal: run one benchmark in this process
    parser.add_argument("--steps", type=int, default=None, help=argparse.SUPPRESS)  # internal: fit_rate's steps
    args = parser.parse_args(argv)
    work = Path(args.work).resolve()
    os.environ.setdefault("NO_ALBUMENTATIONS_UPDATE", "1")
    os.environ.setdefault("MLFLOW_TRACKING_URI", f"sqlite:///{work / 'mlflow.db'}")
    if args.threads:
        os.environ["OMP_NUM_THREADS"] = str(args.threads)  # also for the processes the suite starts
    if args.one:
        if args.threads:
            import torch

            torch.set_num_threads(args.threads)
        print("BENCH-RESULT " + json.dumps(run_one(args.one, work, args.quick, args.steps)), flush=True)
        return 0

    from oia_lightning.runtime import precision

    chosen, why = precision.choose("cpu")
    print(f"fast precision: {chosen} ({why})", flush=True)
    work.mkdir(parents=True, exist_ok=True)
    start = time.time()
    load_start = os.getloadavg()
    prepare(work, args.quick)
    order = [
        "data",
        "cache",
        "train_inline",
        "train_cached",
        "trainable",
        "fused_optimizer",
        "two_at_once",
        "detector_train",
        "predict",
        "scene_frozen",
        "scene_branch",
        "scene_resnet",
        "suite",
    ]
    results: dict[str, dict] = {}
    for name in order:
        if args.only and name not in args.only:
            continue
        t = time.time()
        cmd = [sys.executable, str(Path(__file__).resolve()), "--one", name, "--work", str(work)] + (
            ["--quick"] if args.quick else []
        )
        cmd += ["--threads", str(args.threads)] if args.threads else []
        proc = subprocess.run(cmd, cwd=work, capture_output=True, text=True)
        line = next((x for x in proc.stdout.splitlines() if x.startswith("BENCH-RESULT ")), None)
        if proc.returncode != 0 or line is None:
            print(f"{name}: FAILED\n{proc.stdout[-2000:]}\n{proc.stderr[-4000:]}", file=sys.stderr)
            return 1
        results[name] = json.loads(line[len("BENCH-RESULT ") :])
        print(f"{name}: {time.time() - t:.0f} s", flush=True)

    r: dict = {
        "machine": machine(),
        "quick": args.quick,
        "threads": args.threads,
        "fast_precision": {"trainer": chosen, "why": why},
        "command": recorded_command(args),
    }
    get = lambda name, key: results.get(name, {}).get(key)  # noqa: E731
    r.update(
        decode_images_per_s=get("data", "decode_images_per_s"),
        pipeline_images_per_s=get("data", "pipeline_images_per_s"),
        cache_extract_images_per_s=get("cache", "images_per_s"),
        detector_fast_channels_last_speedup=get("cache", "fast_channels_last_speedup"),
        train_inline_images_per_s=get("train_inline", "images_per_s"),
        train_cached_images_per_s=get("train_cached", "cached_images_per_s"),
        train_in_memory_images_per_s=get("train_cached", "in_memory_images_per_s"),
        train_in_memory_fast_channels_last_images_per_s=get(
            "train_cached", "in_memory_fast_channels_last_images_per_s"
        ),
        cached_fetch_share_of_step=get("train_cached", "cached_fetch_share_of_step"),
        cached_rss_growth_mb=get("train_cached", "cached_rss_growth_mb"),
        train_per_image_images_per_s=get("trainable", "per_image_images_per_s"),
        train_batched_images_per_s=get("trainable", "batched_images_per_s"),
        train_batched_vs_per_image=get("trainable", "speedup"),
        train_per_image_overhead_ms_per_image=get("trainable", "per_image_overhead_ms_per_image"),
        train_two_at_once_ratio=get("two_at_once", "two_at_once_ratio"),
        fused_step_s=get("fused_optimizer", "step_seconds"),
        fused_speedup=get("fused_optimizer", "speedup"),
        fused_detector_optimizer_speedup=get("fused_optimizer", "detector_optimizer_speedup"),
        detector_train_step_s=get("detector_train", "median_step_seconds"),
        detector_train_speedup=get("detector_train", "speedup"),
        predict_latency_ms_p50=get("predict", "latency_ms_p50"),
        suite_detector_passes_per_image=get("suite", "suite_detector_passes_per_image"),
        scene_frozen_epoch_s=get("scene_frozen", "epoch_seconds_800"),
        scene_branch_epoch_s=get("scene_branch", "epoch_seconds_800"),
        scene_frozen_peak_rss_mb=get("scene_frozen", "peak_rss_mb"),
        scene_branch_peak_rss_mb=get("scene_branch", "peak_rss_mb"),
        scene_resnet_epoch_s=get("scene_resnet", "epoch_seconds_800"),
        scene_resnet_peak_rss_mb=get("scene_resnet", "peak_rss_mb"),
    )
    ratio = lambda a, b: (r[a] / r[b]) if r.get(a) and r.get(b) else None  # noqa: E731
    r.update(
        pipeline_vs_decode=ratio("pipeline_images_per_s", "decode_images_per_s"),
        cached_vs_inline=ratio("train_cached_images_per_s", "train_inline_images_per_s"),
        cached_vs_in_memory=ratio("train_cached_images_per_s", "train_in_memory_images_per_s"),
        in_memory_fast_speedup=ratio("train_in_memory_fast_channels_last_images_per_s", "train_in_memory_images_per_s"),
        scene_branch_epoch_vs_frozen=ratio("scene_branch_epoch_s", "scene_frozen_epoch_s"),
        scene_resnet_epoch_vs_frozen=ratio("scene_resnet_epoch_s", "scene_frozen_epoch_s"),
    )
    r["peak_rss_mb"] = {name: res["peak_rss_mb"] for name, res in results.items()}
    r["suite"] = results.get("suite")
    r["details"] = results
    r["machine"]["load_average_start"] = load_start
    r["machine"]["load_average_end"] = os.getloadavg()
    r["seconds"] = time.time() - start
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(r, indent=1, default=float))
    try:
        print("\n" + table(r))
    except (KeyError, TypeError):  # a partial run (--only)
        print(json.dumps({k: v for k, v in r.items() if k != "details"}, indent=1, default=float))
    print(f"\n{out} written in {r['seconds'] / 60:.1f} min on {r['machine']['cpu']} ({r['machine']['cores']} cores).")
    return 0


if __name__ == "__main__":
    sys.exit(main())
