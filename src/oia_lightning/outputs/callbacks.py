"""Callbacks that turn predictions into files a person or a program reads.

* :class:`PredictionWriter` (``oia predict --output FILE.jsonl [--render DIR] [--thresholds FILE]
  [--feature_maps FILE.png]``): one JSON line per image, written as each batch finishes, so an
  interrupted run leaves a valid JSONL file of the images done so far; optionally one rendered PNG
  per image and the feature-map figure of the first few images.
* the helpers the test figures (:mod:`oia_lightning.evaluation.figures`) share with it: the
  images' paths, the original frame of a record, a render's file name.
"""

from __future__ import annotations

import json
import math
import os
import sys
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
import torch
from lightning.pytorch import Callback, LightningModule, Trainer
from lightning.pytorch.utilities import rank_zero_info, rank_zero_warn
from tqdm import tqdm

from oia_lightning.data.bdd_oia import DatasetError
from oia_lightning.outputs.explain import Thresholds, prediction_record

FEATURE_MAP_IMAGES = 4  # rows of the feature-map figure
TEST_FIGURES_DIR = "figures/test"


def add_predict_arguments(parser) -> None:
    """The ``oia predict`` options (added to the predict subcommand's parser only)."""
    parser.add_argument(
        "--output", type=str | None, default=None, help="write one JSON object per image to this .jsonl file"
    )
    parser.add_argument(
        "--render", type=str | None, default=None, help="write one rendered PNG per image into this folder"
    )
    parser.add_argument(
        "--html",
        type=str | None,
        default=None,
        help="write a static page to browse the predictions into this folder (index.html and images/)",
    )
    parser.add_argument(
        "--thresholds",
        type=str | None,
        default=None,
        help="JSON file of per-label thresholds tuned on val (default: 0.5 for every label, as the test metrics)",
    )
    parser.add_argument(
        "--feature_maps",
        type=str | None,
        default=None,
        help=f"write the feature-map figure (input, mean backbone map, mean global-module output) "
        f"of the first {FEATURE_MAP_IMAGES} images to this PNG",
    )


def add_test_arguments(parser) -> None:
    """The ``oia test`` options (added to the test subcommand's parser only)."""
    parser.add_argument("--num_renders", type=int, default=8, help="rendered test images logged to the MLflow run")
    parser.add_argument(
        "--grounding_cells",
        type=bool,
        default=False,
        help="also score the scene cells' grounding (test/grounding_cell_...; 49 more runs of the "
        "trainable part a batch)",
    )
    parser.add_argument(
        "--conditions",
        type=str | None,
        default=None,
        help="BDD100K detection labels giving each frame's weather, scene and time of day (a root with "
        "labels/det_20, or one det_*.json) for test/condition/...; default: the data root's own",
    )


# ----------------------------------------------------------------------------- helpers
def selects_objects(module: LightningModule) -> bool:
    """Whether the module's selector picks objects (pooling or keeping all of them is no choice)."""
    from oia_lightning.models.selectors import AllObjectsPooled, AllObjectsSelector

    selector = getattr(module, "selector", None)
    return selector is not None and not isinstance(selector, (AllObjectsPooled, AllObjectsSelector))


def detector_classes(module: LightningModule) -> list[str] | None:
    return getattr(getattr(module, "backbone", None), "classes", None)


def image_paths(trainer: Trainer, split: str) -> dict[str, Path]:
    """File name -> image file of the data module's ``split`` dataset, where it can tell."""
    dm = getattr(trainer, "datamodule", None)
    try:
        ds = dm.dataset(split)
    except Exception:  # noqa: BLE001 - another data module, or a dataset without paths
        return {}
    if hasattr(ds, "samples"):
        return {s.file_name: Path(s.image_path) for s in ds.samples}
    if hasattr(ds, "paths"):
        return {Path(p).name: Path(p) for p in ds.paths}
    return {}


def _batch_image(batch: dict, i: int) -> np.ndarray | None:
    images = batch.get("image")
    if images is None:
        return None
    img = images[i]
    if img.dtype != torch.uint8:
        img = (img.float().clamp(0, 1) * 255).to(torch.uint8)
    return img.permute(1, 2, 0).cpu().numpy()


def original_image(record: dict, batch: dict, i: int, paths: dict[str, Path]) -> np.ndarray | None:
    """The image a record's boxes refer to (its original pixels): the file when it can be found,
    else the batch's image resized back to the original size."""
    import cv2

    from oia_lightning.data.transforms import decode_image

    path = paths.get(record["file_name"])
    if path is not None and path.is_file():
        return decode_image(path)
    image = _batch_image(batch, i)
    if image is None:
        return None
    h, w = record["image_size"]
    if image.shape[:2] != (h, w):
        image = cv2.resize(image, (w, h), interpolation=cv2.INTER_LINEAR)
    return image


def png_name(file_name: str) -> str:
    return f"{Path(file_name).stem}.png"


# ----------------------------------------------------------------------- predictions
class LearningRates(Callback):
    """Each optimizer parameter group's learning rate, once at the end of every training epoch
    (``lr/<Optimizer>``, ``/pg<i>`` when there are several groups), at the step of the epoch's
    losses: an interrupted epoch leaves no point behind, so a resumed run repeats none."""

    def on_train_epoch_end(self, trainer: Trainer, pl_module: LightningModule) -> None:
        for optimizer in trainer.optimizers:
            groups = optimizer.param_groups
            for i, group in enumerate(groups):
                name = f"lr/{type(optimizer).__name__}" + (f"/pg{i}" if len(groups) > 1 else "")
                pl_module.log(name, float(group["lr"]), on_step=False, on_epoch=True)


class PredictionWriter(Callback):
    """Writes ``oia predict``'s outputs as each batch finishes.

    Args:
        output: the JSONL file (one :func:`~oia_lightning.outputs.explain.prediction_record` per line),
            truncated at the start. Each batch's lines go out in one write and are synced to disk;
            on an exception the file is cut back to its last complete line. Under several
            processes each writes ``<stem>.rank<r><suffix>``.
        render_dir: folder for one PNG per image (:func:`oia_lightning.outputs.render.render_prediction`).
        thresholds: JSON file of per-label thresholds (see :meth:`Thresholds.load`); None = 0.5.
        feature_maps: PNG path of the feature-map figure of the first ``FEATURE_MAP_IMAGES`` images.
        html_dir: folder for the page that browses the predictions (:mod:`oia_lightning.outputs.html`),
            written at the end, and on an exception with the frames predicted so far.

    On a video (``--data.images drive.mp4``), each line also has the frame's ``frame_index`` and
    ``time_s``, and the frames, annotated (:func:`oia_lightning.outputs.annotate.annotate_frame`), go to an
    MP4 beside ``output`` (``<stem>.mp4``) at the rate of the frames predicted; it is closed, with the
    frames done, also when predicting stops early.

    A file that cannot be read (another extension in the folder, empty, cut short, not an image)
    is skipped with one line naming it and the reason, and counted in the summary at the end;
    when no image at all could be read, predicting fails (:class:`DatasetError`) after the summary.
    """

    def __init__(
        self,
        output: str | None = None,
        render_dir: str | None = None,
        thresholds: str | None = None,
        feature_maps: str | None = None,
        html_dir: str | None = None,
    ) -> None:
        self.output = Path(output) if output else None
        self.render_dir = Path(render_dir) if render_dir else None
        self.thresholds = Thresholds.load(thresholds) if thresholds else Thresholds()
        self.feature_maps = Path(feature_maps) if feature_maps else None
        self.html_dir = Path(html_dir) if html_dir else None
        self._page = None
        self._video = None
        self._fd: int | None = None
        self._written = 0
        self.count = 0
        self.skipped: list[tuple[str, str]] = []  # (file name, reason)
        self._maps: list = []

    # --- the JSONL file ----------------------------------------------------------
    def _path(self, trainer: Trainer) -> Path:
        assert self.output is not None
        if trainer.world_size > 1:
            return self.output.with_name(f"{self.output.stem}.rank{trainer.global_rank}{self.output.suffix}")
        return self.output

    def _write(self, data: bytes) -> None:
        view = memoryview(data)
        while view:
            n = os.write(self._fd, view)
            view = view[n:]
        os.fsync(self._fd)
        self._written += len(data)

    def _close(self, cut: bool = False) -> None:
        if self._fd is None:
            return
        if cut:  # an interruption inside a write must not leave half a line
            os.ftruncate(self._fd, self._written)
        os.close(self._fd)
        self._fd = None

    # --- hooks -------------------------------------------------------------------
    def _skip(self, trainer: Trainer, skipped: list[tuple[str, str]]) -> None:
        self.skipped += skipped
        if trainer.is_global_zero:
            for name, reason in skipped:
                tqdm.write(f"oia predict: skipped {name}: {reason}", file=sys.stderr)

    def on_predict_start(self, trainer: Trainer, pl_module: LightningModule) -> None:
        self.count, self._written, self._maps, self.skipped = 0, 0, [], []
        dataset = getattr(getattr(trainer, "datamodule", None), "dataset", lambda _: None)("predict")
        self._skip(trainer, list(getattr(dataset, "skipped", [])))  # files of other kinds in the folder
        self._classes = detector_classes(pl_module)
        self._selects = selects_objects(pl_module)
        self._paths = image_paths(trainer, "predict") if self.render_dir or self.html_dir else {}
        if self.html_dir is not None and trainer.is_global_zero:
            from oia_lightning.outputs.html import Page

            self._page = Page(self.html_dir)
        if self.output is not None:
            path = self._path(trainer)
            path.parent.mkdir(parents=True, exist_ok=True)
            self._fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        if self.render_dir is not None:
            self.render_dir.mkdir(parents=True, exist_ok=True)
        from oia_lightning.data.video import VideoFrames

        if isinstance(dataset, VideoFrames) and self.output is not None and trainer.is_global_zero:
            from oia_lightning.outputs.annotate import VideoOut

            self._video = VideoOut(self._path(trainer).with_suffix(".mp4"), dataset.fps / dataset.step)

    def on_predict_batch_end(
        self,
        trainer: Trainer,
        pl_module: LightningModule,
        outputs: Any,
        batch: Any,
        batch_idx: int,
        dataloader_idx: int = 0,
    ) -> None:
        self._skip(trainer, batch.get("unreadable", []))
        records = [prediction_record(row, self.thresholds, self._classes, self._selects) for row in outputs]
        if self._fd is not None:
            self._write("".join(json.dumps(r, allow_nan=False) + "\n" for r in records).encode("utf-8"))
        self.count += len(records)
        if self.render_dir is not None:
            from oia_lightning.outputs.render import render_prediction

            for i, record in enumerate(records):
                image = original_image(record, batch, i, self._paths)
                if image is None:
                    rank_zero_warn(f"--render: no image for {record['file_name']}; skipped")
                    continue
                render_prediction(image, record, self.render_dir / png_name(record["file_name"]))
        if self._page is not None:
            for i, record in enumerate(records):
                self._page.add(record, original_image(record, batch, i, self._paths))
        if self._video is not None:
            from oia_lightning.outputs.annotate import annotate_frame

            for i, record in enumerate(records):
                image = original_image(record, batch, i, self._paths)
                if image is not None:
                    self._video.write(annotate_frame(image, record))
        if self.feature_maps is not None and len(self._maps) < FEATURE_MAP_IMAGES:
            self._maps += feature_map_items(pl_module, batch, FEATURE_MAP_IMAGES - len(self._maps))

    def on_predict_end(self, trainer: Trainer, pl_module: LightningModule) -> None:
        self._close()
        if self.feature_maps is not None and self._maps:
            from oia_lightning.outputs.render import feature_map_figure

            feature_map_figure(self._maps, self.feature_maps)
        done = [f"{self.count} images"]
        if self.skipped:
            reasons = Counter(reason.split(" (")[0] for _, reason in self.skipped)
            done[0] += f", {len(self.skipped)} skipped ({', '.join(f'{n} {why}' for why, n in reasons.most_common())})"
        if self.output is not None:
            done.append(f"predictions in {self._path(trainer)}")
        if self.render_dir is not None:
            done.append(f"renders in {self.render_dir}")
        if self.feature_maps is not None:
            done.append(f"feature maps in {self.feature_maps}")
        if self._page is not None:
            done.append(f"a page to browse them at {self._page.write()}")
        if self._video is not None:
            self._video.close()
            done.append(f"the annotated video in {self._video.path} ({self._video.frames} frames)")
        threshold = "0.5" if self.thresholds.source == "default" else f"thresholds of {self.thresholds.source}"
        if self.thresholds.source == "default" and pl_module.prior.uses_odds:
            # Its probabilities undo its loss's weights w; its decisions are logit + log d > 0.
            threshold += (
                "; the explanations above 1 / (1 + w d), w their weight in its loss and d in its decisions:"
                " docs/explanations.md"
            )
        rank_zero_info(f"oia predict: {', '.join(done)} (labels predicted above {threshold}).")
        if self.count == 0 and self.skipped:
            raise DatasetError(
                f"oia predict: none of the {len(self.skipped)} files could be read (each is named above)."
            )

    def on_exception(self, trainer: Trainer, pl_module: LightningModule, exception: BaseException) -> None:
        self._close(cut=True)
        if self._video is not None:
            self._video.close()  # the frames done stay playable
        if self._page is not None and self._page.records:
            self._page.write()  # the frames predicted so far


@torch.no_grad()
def feature_map_items(module: LightningModule, batch: dict, limit: int) -> list:
    """Up to ``limit`` ``(name, image, backbone map (h, w), global-module map (p, p) or None)``
    for :func:`oia_lightning.outputs.render.feature_map_figure`. A map is the mean absolute activation over
    channels, cropped to its image's part of a padded batch."""
    if "image" not in batch or limit <= 0:
        return []
    feats = module.encode(batch)
    g = feats.global_features
    scene = module.global_module(g) if getattr(module, "global_module", None) is not None else None
    sizes = [tuple(img.shape[-2:]) for img in batch["image"]]
    # A detector pads the batch to its largest image (rounded up): crop each map to its image.
    divisible = getattr(getattr(getattr(module.backbone, "detector", None), "transform", None), "size_divisible", None)
    pad_h, pad_w = (max(s[0] for s in sizes), max(s[1] for s in sizes))
    if divisible:
        pad_h, pad_w = math.ceil(pad_h / divisible) * divisible, math.ceil(pad_w / divisible) * divisible
    items = []
    for i in range(min(limit, len(sizes))):
        fmap = g[i].float().abs().mean(0)
        if divisible:
            rows = max(1, round(fmap.shape[0] * sizes[i][0] / pad_h))
            cols = max(1, round(fmap.shape[1] * sizes[i][1] / pad_w))
            fmap = fmap[:rows, :cols]
        s = scene[i].float().abs().mean(0).cpu().numpy() if scene is not None else None
        items.append((batch["file_name"][i], _batch_image(batch, i), fmap.cpu().numpy(), s))
    return items


# ------------------------------------------------------------------------- test figures
