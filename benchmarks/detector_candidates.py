"""Detector candidates for the synthetic scenes, side by side: val mAP per CPU-minute.

    python benchmarks/detector_candidates.py [--data data/synthetic] [--steps 400]
        [--only NAME ...] [--out benchmarks/results/detector_candidates.json]

Each candidate is a torchvision Faster R-CNN trained from scratch on the scenes' boxes (no light
or lane heads: the boxes alone) at their native 224x384, with the same loop: batches of 8 frames
drawn at random (half mirrored), AdamW at 2e-3 with 50 warm-up steps and a cosine decay over the
run, ``prepare_for_cpu_training``, the CPU's threads. After 50, 100, 200 and 400 steps (those up to
``--steps``) it scores the val split (``oia_lightning.detector.metrics.DetectionScores``: mAP@0.5,
class-agnostic AP@0.5, AP@0.5 of the small objects, recall among the 12 best boxes). The times
are the training steps' alone (evaluation excluded), on the CPU the record names. Candidates:

* ``mobilenet_torchvision``: torchvision's MobileNetV3-Large 320 FPN as the demo used it (anchors
  8-128 px on both of its levels, which are at stride 32; 16 box samples a frame);
* ``mobilenet_s8``: the same trunk with its stride 8, 16 and 32 stages returned (an FPN of 128
  channels), one anchor size a level, a box head of 256;
* ``resnet18_s8``: torchvision's ResNet-18 the same way;
* ``small_s8``: ``fasterrcnn_small_fpn`` (``oia_lightning.models.detector_architectures``), the demo's;
* ``small_s4``: its trunk with a stride-4 level added (anchors 8-128 px).

Every candidate but the first samples 64 boxes a frame. Each is a separate process-free run in
turn (never two at once: on 2 cores they slow each other far more than twice); the record keeps
earlier candidates' results when ``--only`` runs a few again.
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import os
import platform
import sys
import time
from collections import OrderedDict
from pathlib import Path

import numpy as np
import torch
from torch import nn

HERE = Path(__file__).resolve().parent
DEFAULT_OUT = HERE / "results" / "detector_candidates.json"
EVAL_STEPS = (50, 100, 200, 400)
RECALL_K = 12
SAMPLING = {
    "box_batch_size_per_image": 64,
    "rpn_pre_nms_top_n_train": 600,
    "rpn_post_nms_top_n_train": 300,
    "rpn_pre_nms_top_n_test": 300,
    "rpn_post_nms_top_n_test": 100,
}


def _fpn_detector(body: nn.Module, stages: dict[str, int], fpn_channels: int, anchors: tuple[int, ...]):
    """A Faster R-CNN on ``body``'s stages {module name: channels}, one anchor size a level."""
    from torchvision.models.detection import FasterRCNN
    from torchvision.models.detection.anchor_utils import AnchorGenerator
    from torchvision.models.detection.backbone_utils import BackboneWithFPN
    from torchvision.models.detection.faster_rcnn import FastRCNNPredictor, TwoMLPHead
    from torchvision.models.detection.rpn import RPNHead
    from torchvision.ops import MultiScaleRoIAlign
    from torchvision.ops.feature_pyramid_network import LastLevelMaxPool

    from oia_lightning.labels import DETECTION_CLASSES

    names = [str(i) for i in range(len(stages))]
    backbone = BackboneWithFPN(
        body, dict(zip(stages, names, strict=True)), list(stages.values()), fpn_channels, LastLevelMaxPool()
    )
    return FasterRCNN(
        backbone,
        rpn_anchor_generator=AnchorGenerator(tuple((a,) for a in anchors), ((0.5, 1.0, 2.0),) * len(anchors)),
        rpn_head=RPNHead(fpn_channels, 3),
        box_roi_pool=MultiScaleRoIAlign(names, 7, 2),
        box_head=TwoMLPHead(fpn_channels * 49, 256),
        box_predictor=FastRCNNPredictor(256, len(DETECTION_CLASSES) + 1),
        min_size=224,
        max_size=384,
        **SAMPLING,
    )


def _mobilenet_torchvision():
    from oia_lightning.detector.module import build_detector

    return build_detector(
        "fasterrcnn_mobilenet_v3_large_320_fpn",
        anchor_sizes=[8, 16, 32, 64, 128],
        box_batch_size_per_image=16,
        **{k: v for k, v in SAMPLING.items() if k != "box_batch_size_per_image"},
    )


def _mobilenet_s8():
    from torchvision.models import mobilenet_v3_large

    features = mobilenet_v3_large(norm_layer=functools.partial(nn.BatchNorm2d, momentum=0.1)).features
    return _fpn_detector(features, {"6": 40, "12": 112, "16": 960}, 128, (16, 32, 64, 128))


def _resnet18_s8():
    from torchvision.models import resnet18

    r = resnet18(norm_layer=functools.partial(nn.BatchNorm2d, momentum=0.1))
    names = ("conv1", "bn1", "relu", "maxpool", "layer1", "layer2", "layer3", "layer4")
    body = nn.Sequential(OrderedDict((n, getattr(r, n)) for n in names))
    return _fpn_detector(body, {"layer2": 128, "layer3": 256, "layer4": 512}, 128, (16, 32, 64, 128))


def _small(stages: tuple[int, ...], anchors: tuple[int, ...]):
    from oia_lightning.models import detector_architectures as arch

    if stages == arch.SMALL_FPN_STAGES:
        from oia_lightning.detector.module import build_detector

        return build_detector(arch.SMALL_FPN, **SAMPLING)
    channels = {f"s{k}": arch.SMALL_STAGES[k - 1][0] for k in stages}
    return _fpn_detector(arch.small_trunk(), channels, arch.SMALL_FPN_CHANNELS, anchors)


CANDIDATES = {
    "mobilenet_torchvision": _mobilenet_torchvision,
    "mobilenet_s8": _mobilenet_s8,
    "resnet18_s8": _resnet18_s8,
    "small_s8": functools.partial(_small, (3, 4, 5), (16, 32, 64, 128)),
    "small_s4": functools.partial(_small, (2, 3, 4, 5), (8, 16, 32, 64, 128)),
}


def _frames(root: str, split: str) -> tuple[list[torch.Tensor], list[dict[str, torch.Tensor]]]:
    import cv2

    from oia_lightning.data.detection_labels import read_detection_split

    images, targets = [], []
    for frame in read_detection_split(root, split).frames:
        bgr = cv2.imread(str(frame.image_path))
        images.append(torch.from_numpy(np.ascontiguousarray(bgr[..., ::-1])).permute(2, 0, 1).contiguous())
        boxes = torch.tensor(frame.boxes, dtype=torch.float32).reshape(-1, 4)
        targets.append({"boxes": boxes, "labels": torch.tensor(frame.classes, dtype=torch.long)})
    return images, targets


def _no_resize(model: nn.Module) -> nn.Module:
    from oia_lightning.models.detector_backbone import NoResizeTransform

    t = model.transform
    model.transform = NoResizeTransform(t.image_mean, t.image_std, t.size_divisible)
    return model


@torch.no_grad()
def _score(model: nn.Module, images: list[torch.Tensor], targets: list[dict]) -> dict[str, float]:
    from oia_lightning.detector.metrics import DetectionScores
    from oia_lightning.labels import DETECTION_CLASSES

    model.eval()
    scores = DetectionScores(DETECTION_CLASSES, recall_at=[RECALL_K])
    for i in range(0, len(images), 16):
        scores.update(model([x.float() / 255 for x in images[i : i + 16]]), targets[i : i + 16])
    model.train()
    values = scores.compute()
    keys = ("map_50", "ap50_agnostic", "ap50_small", f"recall50_top{RECALL_K}")
    return {k: round(float(values[k]), 4) for k in keys}


def run(name: str, root: str, steps: int, seed: int = 0) -> dict:
    """Train candidate ``name`` for ``steps`` and score it at the evaluation steps."""
    from oia_lightning.detector.cpu_training import prepare_for_cpu_training

    torch.manual_seed(seed)
    model = prepare_for_cpu_training(_no_resize(CANDIDATES[name]()))
    train, val = _frames(root, "train"), _frames(root, "val")
    params = [p for p in model.parameters() if p.requires_grad]
    optimizer = torch.optim.AdamW(params, lr=2e-3, weight_decay=1e-4)
    warmup = 50
    schedule = torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda s: min(1.0, (s + 1) / warmup) * 0.5 * (1 + math.cos(math.pi * min(s, steps) / steps))
    )
    generator = torch.Generator().manual_seed(seed)
    model.train()
    seconds, curve = 0.0, []
    for step in range(1, steps + 1):
        start = time.perf_counter()
        images, targets = [], []
        for i in torch.randint(len(train[0]), (8,), generator=generator).tolist():
            image, target = train[0][i].float() / 255, dict(train[1][i])
            if torch.rand(1, generator=generator) < 0.5:
                b, width = target["boxes"], image.shape[-1]
                image = image.flip(-1)
                target["boxes"] = torch.stack([width - b[:, 2], b[:, 1], width - b[:, 0], b[:, 3]], 1)
            images.append(image)
            targets.append(target)
        loss = sum(model(images, targets).values())
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        schedule.step()
        seconds += time.perf_counter() - start
        if step in EVAL_STEPS or step == steps:
            curve.append({"step": step, "train_seconds": round(seconds, 1), **_score(model, *val)})
            print(f"{name} {curve[-1]}", flush=True)
    return {
        "parameters_m": round(sum(p.numel() for p in model.parameters()) / 1e6, 2),
        "seconds_per_step": round(seconds / steps, 3),
        "curve": curve,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", default="data/synthetic", help="scenes of `oia data synth` (default: %(default)s)")
    parser.add_argument("--steps", type=int, default=400)
    parser.add_argument("--only", nargs="+", choices=sorted(CANDIDATES), help="these candidates (default: all)")
    parser.add_argument("--out", default=str(DEFAULT_OUT))
    args = parser.parse_args(argv)
    from oia_lightning.runtime import precision, threads

    torch.set_num_threads(threads.available_cores())
    out = Path(args.out)
    record = json.loads(out.read_text()) if out.is_file() else {"candidates": {}}
    record["machine"] = {"cpu": precision.cpu_name(), "cores": threads.available_cores(), "torch": torch.__version__}
    record["platform"] = platform.platform()
    names = args.only or list(CANDIDATES)
    command = "python benchmarks/detector_candidates.py" + "".join(
        f" {flag} {value}"
        for flag, value in (("--data", args.data), ("--steps", args.steps), ("--only", " ".join(names)))
        if value != parser.get_default(flag.strip("-")) and not (flag == "--only" and args.only is None)
    )
    for name in names:
        record["candidates"][name] = {"command": command, "steps": args.steps, **run(name, args.data, args.steps)}
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(record, indent=1) + "\n")  # after each, so a stopped run keeps the rest
    print(f"Wrote {out}")
    return 0


if __name__ == "__main__":
    os.environ.setdefault("NO_ALBUMENTATIONS_UPDATE", "1")
    sys.exit(main())
