"""The paper's frozen detector as a backbone: :class:`FasterRCNNBackbone`.

A torchvision Faster R-CNN (COCO weights, an ``oia detector export`` file, or random) run on the
frame as served, without torchvision's resize: its FPN map closest to stride 16 is the global
feature map, its detections (or, for *oracle objects*, the boxes of detection labels) the objects,
their ROI features pooled from the same maps. It gives a :class:`~oia_lightning.data.outputs.BackboneOutput`.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any, Literal

import torch
from torch import Tensor, nn
from torchvision.models.detection.transform import GeneralizedRCNNTransform

from oia_lightning.data.objects import FIELDS, BatchObjects
from oia_lightning.data.outputs import BackboneOutput, to_float_images
from oia_lightning.labels import DETECTION_CLASSES
from oia_lightning.models.weights import build_torchvision_model

if TYPE_CHECKING:
    from oia_lightning.data.object_labels import OracleObjects

DetectorArchitecture = Literal[
    "fasterrcnn_resnet50_fpn",
    "fasterrcnn_resnet50_fpn_v2",
    "fasterrcnn_mobilenet_v3_large_fpn",
    "fasterrcnn_mobilenet_v3_large_320_fpn",
    "fasterrcnn_small_fpn",  # the project's, for small frames (oia_lightning.models.detector_architectures)
]


def global_level(features: dict[str, Tensor], padded_height: int, level: str | None = None) -> str:
    """The FPN level the global module reads: ``level`` when given, else the one closest to stride 16
    (the detector's lane head reads the same one)."""
    if level is not None:
        return level
    return min(features, key=lambda k: abs(features[k].shape[-2] * 16 - padded_height))


class NoResizeTransform(GeneralizedRCNNTransform):
    """Normalises and pads to a batch, without torchvision's resize (boxes stay in input pixels)."""

    def __init__(self, image_mean, image_std, size_divisible: int = 32) -> None:
        super().__init__(
            min_size=1, max_size=1, image_mean=image_mean, image_std=image_std, size_divisible=size_divisible
        )

    def resize(self, image, target=None):
        return image, target

    def postprocess(self, result, image_shapes, original_image_sizes):
        return result


class FasterRCNNBackbone(nn.Module):
    """A frozen torchvision Faster R-CNN: global feature map plus the detected objects' ROI features.

    Objects follow the authors' adaptive rule: keep detections scoring above
    ``score_threshold``; while fewer than ``min_objects`` survive, halve the threshold (down to
    ``min_score``); keep at most ``max_objects``. Images are not resized (the paper feeds the
    720x1280 frame as is): resizing is the data module's ``image_size``.

    Args:
        architecture: a torchvision Faster R-CNN builder name.
        weights: ``"DEFAULT"`` (or another torchvision weights name) for COCO weights, a path to
            a local checkpoint (a state dict or an ``oia detector export`` file), or ``None`` for
            a randomly initialised detector (seeded by ``seed``).
        classes: class names for a local checkpoint trained on another label set; read from the
            export file when it records them. ``None`` with a plain state dict infers the count.
        global_level: FPN level used as the global feature map; ``None`` picks the stride-16 level.
        precision: ``"32"``, or ``"bf16"`` to run the detector under bfloat16 autocast (about twice
            as fast on CPUs with AMX and on recent GPUs, together with the model's ``channels_last``;
            detections change slightly). The detector keeps its own precision whatever the trainer's,
            so that cached and inline features agree; outputs are always float32.
        objects: ``"detected"``, the detector's detections (the paper), or ``"labels"``: *oracle
            objects*, the boxes of BDD100K-format detection labels (``object_labels``) instead,
            their ROI features pooled from the same frozen feature maps, the class from the label,
            score 1. How far object-induced reasoning gets when detection is perfect. At most
            ``max_objects`` per image, the largest boxes first; a frame without labels has none.
            The boxes are in the label file's pixels, scaled to the input image; a mirrored frame
            would need mirrored boxes, so training with ``hflip`` is refused.
        proposals: region proposals per image that the box head scores (``None``: the
            architecture's, 1000, or 150 for the 320 variant). Fewer make the box head and its
            RoI Align, most of a small detector's time, cheaper; the detections are the best
            scored among them.
        object_labels: with ``objects: labels``: a data root holding ``labels/det_20/det_{split}.json``
            (as ``oia data synth`` writes, and BDD100K's layout), or one such JSON file. The ``oia``
            commands fill in the run's ``data.root`` when it is left out.
        scene_image: ``[h, w]``: also output each frame reduced to h x w (uint8, antialiased), the
            input of a trainable scene branch (``oia_lightning.models.scene_branch``); cached with
            the detector's outputs. ``None`` (the paper) for none.
    """

    def __init__(
        self,
        architecture: DetectorArchitecture = "fasterrcnn_resnet50_fpn",
        weights: str | None = "DEFAULT",
        classes: list[str] | None = None,
        score_threshold: float = 0.4,
        min_objects: int = 10,
        max_objects: int = 100,
        min_score: float = 0.01,
        nms_threshold: float = 0.5,
        global_level: str | None = None,
        seed: int = 0,
        precision: Literal["32", "bf16"] = "32",
        objects: Literal["detected", "labels"] = "detected",
        object_labels: str | None = None,
        proposals: int | None = None,
        scene_image: list[int] | None = None,
    ) -> None:
        super().__init__()
        if scene_image is not None and (len(scene_image) != 2 or min(scene_image) < 8):
            raise ValueError(f"scene_image: [height, width] of at least 8 pixels each, got {scene_image}")
        self.scene_image = None if scene_image is None else [int(v) for v in scene_image]
        if objects == "labels" and not object_labels:
            raise ValueError(
                "objects: labels needs object_labels (a data root with labels/det_20/, or a label JSON file)"
            )
        self.objects = objects
        self.object_labels = object_labels
        self._oracle: OracleObjects | None = None
        if objects == "labels":
            # Oracle objects read a data root's box labels: the one thing here that reads data files.
            from oia_lightning.data.object_labels import OracleObjects

            self._oracle = OracleObjects(object_labels)
        self.architecture = architecture
        self.weights = weights
        self.score_threshold = score_threshold
        self.min_objects = min_objects
        self.max_objects = max_objects
        self.min_score = min_score
        self.nms_threshold = nms_threshold
        self.seed = seed
        self.precision = precision
        export: dict[str, Any] = {}
        self.detector, self.classes = build_torchvision_model(architecture, weights, seed, classes, export=export)
        # The optional heads the detector was trained with (`oia detector fit`): they shaped its
        # features, so they are part of what identifies it (the backbone itself never runs them).
        self.detector_heads = sorted(export.get("heads") or {})
        # No resize, no box filtering beyond `min_score`: the adaptive rule below decides.
        t = self.detector.transform
        self.detector.transform = NoResizeTransform(t.image_mean, t.image_std, t.size_divisible)
        rh = self.detector.roi_heads
        rh.score_thresh = min_score
        rh.nms_thresh = nms_threshold
        rh.detections_per_img = max_objects
        self.proposals = proposals
        if proposals is not None:
            if proposals < 1:
                raise ValueError(f"proposals: at least 1, got {proposals}")
            rpn = self.detector.rpn  # torchvision keeps the count per mode in this dict
            rpn._post_nms_top_n = {**rpn._post_nms_top_n, "testing": proposals}
        self._global_level = global_level
        self.requires_grad_(False)
        self.eval()

    KEY_OPTIONAL = ("scene_image",)
    global_size = None  # its feature map follows each image's size (the backbone contract)

    # A frozen detector can be rebuilt from its weights, so checkpoints leave it out;
    # a random one cannot, so it is saved with the model.
    @property
    def frozen(self) -> bool:
        return True

    @property
    def persistent(self) -> bool:
        return self.weights is None

    @property
    def global_channels(self) -> int:
        return self.detector.backbone.out_channels

    @property
    def object_channels(self) -> int:
        return self.detector.backbone.out_channels

    def train(self, mode: bool = True) -> FasterRCNNBackbone:
        # Frozen: batch norm statistics and dropout stay in inference mode whatever the caller says.
        return super().train(False)

    def _select(self, boxes: Tensor, scores: Tensor, labels: Tensor) -> Tensor:
        """Indices kept by the adaptive threshold (``scores`` is sorted, highest first)."""
        thr = self.score_threshold
        keep = scores > thr
        while int(keep.sum()) < self.min_objects and thr / 2 >= self.min_score:
            thr /= 2
            keep = scores > thr
        if int(keep.sum()) < self.min_objects:
            keep = scores >= self.min_score
        return keep.nonzero().flatten()[: self.max_objects]

    def _pick_level(self, features: dict[str, Tensor], padded_height: int) -> str:
        return global_level(features, padded_height, self._global_level)

    @property
    def num_classes(self) -> int:
        """Class indices its objects can carry (background included)."""
        n = self.detector.roi_heads.box_predictor.cls_score.out_features
        return max(n, len(DETECTION_CLASSES) + 1) if self._oracle is not None else n

    def labels_digest(self) -> str | None:
        """sha256 of the oracle objects' label files (None for detected objects): part of the cache key."""
        return None if self._oracle is None else self._oracle.digest

    @torch.no_grad()
    def forward(self, images: Tensor | list[Tensor], file_names: Sequence[str] | None = None) -> BackboneOutput:
        device = images.device if isinstance(images, Tensor) else images[0].device
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=self.precision == "bf16"):
            out = self._by_size(images, file_names)
        out.scene_image = self._scene_images(images)  # once per frame, whatever batch it was detected in
        if self.precision != "32":
            objects = out.objects
            floats = {k: getattr(objects, k).float() for k in ("features", "boxes", "scores")}
            out = BackboneOutput.packed(
                out.global_features.float(),
                BatchObjects(**floats, classes=objects.classes, counts=objects.counts),
                out.image_sizes,
                out.scene_image,
                out.global_sizes,
            )
        return out

    def _by_size(self, images: Tensor | list[Tensor], file_names: Sequence[str] | None) -> BackboneOutput:
        """Images of one size as one batch; of several sizes, one batch per size, so that no frame
        is padded to a larger batch-mate (its features and detections are then those it has
        alone). The global maps are zero-padded to the largest, their own extents recorded."""
        if isinstance(images, Tensor) or len({tuple(im.shape[-2:]) for im in images}) <= 1:
            return self._detect(images, file_names)
        groups: dict[tuple[int, int], list[int]] = {}
        for i, im in enumerate(images):
            groups.setdefault(tuple(im.shape[-2:]), []).append(i)
        parts = [
            (idx, self._detect([images[i] for i in idx], None if file_names is None else [file_names[i] for i in idx]))
            for idx in groups.values()
        ]
        b = len(images)
        maps = [out.global_features for _, out in parts]
        h, w = max(m.shape[-2] for m in maps), max(m.shape[-1] for m in maps)
        global_features = maps[0].new_zeros((b, maps[0].shape[1], h, w))
        extents = torch.zeros(b, 2, dtype=torch.long)
        image_sizes = torch.zeros(b, 2, dtype=torch.long)
        lists: dict[str, list] = {k: [None] * b for k in FIELDS}
        for idx, out in parts:
            gh, gw = out.global_features.shape[-2:]
            per_image = {k: out.objects.per_image(getattr(out.objects, k)) for k in FIELDS}
            for j, i in enumerate(idx):
                global_features[i, :, :gh, :gw] = out.global_features[j]
                extents[i] = torch.tensor([gh, gw])
                image_sizes[i] = out.image_sizes[j]
                for k in FIELDS:
                    lists[k][i] = per_image[k][j]
        return BackboneOutput.packed(global_features, BatchObjects.of(**lists), image_sizes, global_sizes=extents)

    def _scene_images(self, images: Tensor | list[Tensor]) -> Tensor | None:
        """(B, 3, h, w) uint8: each frame reduced to ``scene_image`` (antialiased), or None."""
        if self.scene_image is None:
            return None
        out = []
        for img in images:
            x = img.float() if img.dtype == torch.uint8 else img.float() * 255.0
            x = nn.functional.interpolate(
                x[None], size=tuple(self.scene_image), mode="bilinear", antialias=True, align_corners=False
            )
            out.append(x[0].round_().clamp_(0, 255).to(torch.uint8))
        return torch.stack(out)

    def _detect(self, images: Tensor | list[Tensor], file_names: Sequence[str] | None) -> BackboneOutput:
        det = self.detector
        image_list, _ = det.transform(to_float_images(images))
        features = det.backbone(image_list.tensors)
        if self._oracle is not None:
            if file_names is None:
                raise ValueError("objects: labels looks the boxes up by file name: pass the images' file_names")
            boxes, classes = self._oracle.lookup(
                file_names, image_list.image_sizes, self.max_objects, features["0"].device
            )
            scores = [torch.ones(len(b), device=b.device) for b in boxes]
        else:
            proposals, _ = det.rpn(image_list, features)
            detections, _ = det.roi_heads(features, proposals, image_list.image_sizes)
            boxes, scores, classes = [], [], []
            for d in detections:
                idx = self._select(d["boxes"], d["scores"], d["labels"])
                boxes.append(d["boxes"][idx])
                scores.append(d["scores"][idx])
                classes.append(d["labels"][idx])
        pooled = det.roi_heads.box_roi_pool(features, boxes, image_list.image_sizes)  # (R, C_o, 7, 7), image by image
        level = self._pick_level(features, image_list.tensors.shape[-2])
        objects = BatchObjects(
            pooled, torch.cat(boxes), torch.cat(scores), torch.cat(classes), counts=[len(b) for b in boxes]
        )
        return BackboneOutput.packed(
            features[level], objects, image_sizes=torch.tensor(image_list.image_sizes, dtype=torch.long)
        )
