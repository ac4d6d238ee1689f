"""How many objects the OIA models keep: the detector's ``min_objects`` chosen on val.

    python benchmarks/kept_objects.py [--data data/synthetic] [--detector data/detector/demo.pt]
        [--min-objects 2 4 6 10 12] [--seeds 0 1] [--out benchmarks/results/kept_objects.json]

The frozen detector keeps its detections scoring above ``score_threshold`` (0.4), halves the
threshold while fewer than ``min_objects`` survive, and keeps at most ``max_objects`` (12 at demo
scale; ``FasterRCNNBackbone``). For each ``min_objects`` this builds the feature cache of
``configs/demo/demo.yaml`` (the paper's full model at demo scale) with it, counts on the val split the
objects kept per frame and the labelled objects that one of them covers at IoU >= 0.5
(class-agnostic), and trains the model once per seed (``oia fit``, the checkpoint picked on val
action mF1, into the MLflow experiment ``oia-kept-objects``). The record holds each setting's best
val action mF1 and the val explanation mF1 of the same epoch, per seed. The test split is not read.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
from pathlib import Path

import numpy as np
import torch

HERE = Path(__file__).resolve().parent
DEFAULT_OUT = HERE / "results" / "kept_objects.json"
CONFIG = "configs/demo/demo.yaml"
EXPERIMENT = "oia-kept-objects"


def _labelled_boxes(root: str, split: str) -> dict[str, torch.Tensor]:
    """Each frame's labelled boxes (x1, y1, x2, y2) from the scenes' ``det_<split>.json``."""
    frames = json.loads((Path(root) / "labels" / "det_20" / f"det_{split}.json").read_text())
    corners = ("x1", "y1", "x2", "y2")
    return {
        f["name"]: torch.tensor([[b["box2d"][c] for c in corners] for b in f.get("labels") or []]).reshape(-1, 4)
        for f in frames
    }


def kept_on_val(cache: Path, root: str) -> dict[str, float]:
    """Objects kept per val frame, labelled objects per frame, and the labelled ones a kept box covers."""
    from torchvision.ops import box_iou

    labelled = _labelled_boxes(root, "val")
    kept, real, found = [], [], 0
    for shard in sorted((cache / "val").glob("shard-*")):
        names = json.loads((shard / "manifest.json").read_text())["file_names"]
        offsets, boxes = np.load(shard / "offsets.npy"), np.load(shard / "boxes.npy")
        for i, name in enumerate(names):
            ours = torch.from_numpy(boxes[offsets[i] : offsets[i + 1]])
            theirs = labelled.get(name, torch.zeros(0, 4))
            kept.append(len(ours))
            real.append(len(theirs))
            if len(ours) and len(theirs):
                found += int((box_iou(theirs, ours).max(dim=1).values >= 0.5).sum())
    return {"kept": float(np.mean(kept)), "labelled": float(np.mean(real)), "recall": found / max(sum(real), 1)}


def _best_val(run_id: str) -> dict[str, float]:
    """The best val action mF1 of a run and the val explanation mF1 at that epoch."""
    from oia_lightning.runtime import tracking

    client = tracking.client()
    best = max(client.get_metric_history(run_id, "val/action_mf1"), key=lambda m: m.value)
    explanation = {m.step: m.value for m in client.get_metric_history(run_id, "val/explanation_mf1")}
    return {"action_mf1": best.value, "explanation_mf1": explanation.get(best.step)}


def run(min_objects: int, seeds: list[int], root: str, detector: str) -> dict:
    from oia_lightning.cli import cli_main
    from oia_lightning.experiments.cache import ensure_cache

    args = [
        "--config", CONFIG, "--data.root", root, "--model.backbone.init_args.weights", detector,
        "--model.backbone.init_args.min_objects", str(min_objects),
    ]  # fmt: skip
    cache = ensure_cache(args, progress=False)
    row = {"min_objects": min_objects, **kept_on_val(cache, root), "seeds": {}}
    for seed in seeds:
        fit = cli_main(
            ["fit", *args, "--data.features", str(cache), "--seed_everything", str(seed), "--experiment", EXPERIMENT,
             "--run_name", f"min_objects{min_objects}-s{seed}", "--trainer.enable_progress_bar", "false"]
        )  # fmt: skip
        row["seeds"][str(seed)] = _best_val(fit.trainer.logger.run_id)
    row["val_action_mf1"] = float(np.mean([s["action_mf1"] for s in row["seeds"].values()]))
    return row


def main(argv: list[str] | None = None) -> int:
    from oia_lightning.runtime import precision, threads

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", default="data/synthetic")
    parser.add_argument("--detector", default="data/detector/demo.pt")
    parser.add_argument("--min-objects", type=int, nargs="+", default=[2, 4, 6, 10, 12])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    parser.add_argument("--out", default=str(DEFAULT_OUT))
    args = parser.parse_args(argv)
    if not Path(args.detector).is_file():
        parser.error(f"no detector at {args.detector}: `make demo` pre-trains one, or pass --detector FILE")
    out = Path(args.out)
    record = json.loads(out.read_text()) if out.is_file() else {"settings": {}}
    record["machine"] = {"cpu": precision.cpu_name(), "cores": threads.available_cores(), "torch": torch.__version__}
    record["platform"] = platform.platform()
    record["config"], record["detector"], record["data"] = CONFIG, args.detector, args.data
    for m in args.min_objects:
        row = run(m, args.seeds, args.data, args.detector)
        record["settings"][str(m)] = row
        print(f"min_objects {m}: {row['kept']:.1f} kept per frame, recall {row['recall']:.3f}, "
              f"val action mF1 {row['val_action_mf1']:.3f}", flush=True)  # fmt: skip
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(record, indent=1) + "\n")  # after each, so a stopped run keeps the rest
    best = max(record["settings"].values(), key=lambda r: r["val_action_mf1"])
    print(f"Best on val: min_objects {best['min_objects']} ({best['val_action_mf1']:.3f}); record in {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
