"""Backbones: what the trainable part of the network sees of an image.

Every backbone maps a batch of images to a :class:`BackboneOutput`:

* ``global_features`` (B, C_g, h, w): a feature map of the whole scene;
* per image ``i``, the N_i detected objects: ``object_features[i]`` (N_i, C_o, 7, 7),
  ``boxes[i]`` (N_i, 4) as x1, y1, x2, y2 in input-image pixels, ``scores[i]`` (N_i,),
  ``classes[i]`` (N_i,) detector class indices (1 = first of ``classes``; 0 is background);
* ``image_sizes`` (B, 2) long: each input image's (height, width), the frame of the boxes;
* ``global_sizes`` (B, 2) long or ``None``: each image's own (h, w) in ``global_features`` when
  images of different sizes share a batch (the rest of its map is zero padding); ``None`` when
  every map fills the tensor;
* ``scene_image`` (B, 3, h, w) uint8 or ``None``: a reduced copy of each frame, for a trainable
  scene branch (``FasterRCNNBackbone(scene_image=[h, w])``; cached with the rest).

Images come in as the data module serves them: a uint8 (B, 3, H, W) tensor, or a list of
uint8 (3, H_i, W_i) tensors when sizes differ. Floats in [0, 1] are accepted too. Every backbone
also takes the images' ``file_names`` (a backbone whose objects come from box labels needs them).

:class:`FasterRCNNBackbone` is the paper's frozen detector; :class:`ResNetBackbone` is the
paper's image-only baseline (no objects).
"""

from __future__ import annotations

import hashlib
import inspect
import json
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import torch
import torchvision
from torch import Tensor, nn
from torchvision.models.detection.anchor_utils import AnchorGenerator
from torchvision.models.detection.transform import GeneralizedRCNNTransform

from oia_lightning.errors import UncacheableBackbone, WeightsError
from oia_lightning.labels import DETECTION_CLASSES

DetectorArchitecture = Literal[
    "fasterrcnn_resnet50_fpn",
    "fasterrcnn_resnet50_fpn_v2",
    "fasterrcnn_mobilenet_v3_large_fpn",
    "fasterrcnn_mobilenet_v3_large_320_fpn",
]

# torchvision's COCO detectors predict 91 classes (0 = background).
COCO_NUM_CLASSES = 91


_OBJECT_FIELDS = ("object_features", "boxes", "scores", "classes")


@dataclass
class BackboneOutput:
    global_features: Tensor
    object_features: list[Tensor] = field(default_factory=list)
    boxes: list[Tensor] = field(default_factory=list)
    scores: list[Tensor] = field(default_factory=list)
    classes: list[Tensor] = field(default_factory=list)
    image_sizes: Tensor | None = None
    global_sizes: Tensor | None = None
    scene_image: Tensor | None = None
    # Set by :meth:`packed`: each object field as one tensor, the lists being views of it.
    flat: dict[str, Tensor] | None = field(default=None, repr=False, compare=False)

    @property
    def num_objects(self) -> list[int]:
        return [len(b) for b in self.boxes]

    @classmethod
    def packed(
        cls, global_features: Tensor, flat: dict[str, Tensor], counts: Sequence[int], image_sizes: Tensor | None = None,
        scene_image: Tensor | None = None,
    ) -> BackboneOutput:
        """A batch whose per-image lists are views of one tensor per field (``flat[name]``: the
        objects of image 0, then of image 1, ...; ``counts`` per image). It is moved, pinned and
        cast one tensor per field rather than one per image."""
        counts = list(counts)
        lists = {name: list(torch.split(t, counts)) for name, t in flat.items()}
        return cls(global_features, **lists, image_sizes=image_sizes, scene_image=scene_image, flat=flat)

    def apply(self, fn, features_fn=None) -> BackboneOutput:
        """``fn`` applied to every tensor (``features_fn``, when given, to the two feature fields
        instead): one call per field when packed, else one per image."""
        feat = features_fn or fn
        sizes = None if self.image_sizes is None else fn(self.image_sizes)
        extents = None if self.global_sizes is None else fn(self.global_sizes)
        scene_image = None if self.scene_image is None else fn(self.scene_image)  # uint8: never cast by features_fn
        if self.flat is not None:
            flat = {k: (feat if k == "object_features" else fn)(v) for k, v in self.flat.items()}
            out = BackboneOutput.packed(feat(self.global_features), flat, self.num_objects, sizes, scene_image)
            out.global_sizes = extents
            return out
        lists = {k: [(feat if k == "object_features" else fn)(t) for t in getattr(self, k)] for k in _OBJECT_FIELDS}
        return BackboneOutput(feat(self.global_features), **lists, image_sizes=sizes, global_sizes=extents, scene_image=scene_image)

    def to(self, device: torch.device | str, non_blocking: bool | None = None) -> BackboneOutput:
        """On ``device``; copies from pinned memory do not block (Lightning moves a batch with this)."""
        if non_blocking is None:
            non_blocking = self.global_features.is_pinned()
        return self.apply(lambda t: t.to(device, non_blocking=non_blocking))

    def pin_memory(self) -> BackboneOutput:
        """In page-locked memory (the DataLoader's ``pin_memory`` calls this in its pinning thread)."""
        return self.apply(lambda t: t.pin_memory())


def to_float_images(images: Tensor | list[Tensor]) -> list[Tensor]:
    """uint8 or float images, batched or listed -> a list of float (3, H, W) tensors in [0, 1]."""
    out = []
    for img in images:
        out.append(img.float().div_(255) if img.dtype == torch.uint8 else img.float())
    return out


def file_sha256(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _load_weights_file(path: Path, architecture: str) -> tuple[dict[str, Tensor], dict[str, Any]]:
    """A local weights file: a plain state dict, or the detector export ``{"architecture", "classes",
    "anchor_sizes", "state_dict"}``; returns the state dict and what the export records beside it."""
    if not path.is_file():
        raise WeightsError(f"Detector weights file {path} does not exist.")
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # noqa: BLE001 - any unpickling failure means "not a weights file"
        raise WeightsError(f"{path} is not a loadable weights file ({type(err).__name__}: {err}).") from err
    meta: dict[str, Any] = {}
    if isinstance(obj, dict) and "state_dict" in obj:
        saved_arch = obj.get("architecture")
        if saved_arch is not None and saved_arch != architecture:
            raise WeightsError(
                f"{path} holds a {saved_arch} detector, but the backbone is configured as {architecture}: "
                f"set `architecture: {saved_arch}` or pass weights for {architecture}."
            )
        meta = {k: v for k, v in obj.items() if k != "state_dict"}
        obj = obj["state_dict"]
    if not isinstance(obj, dict):
        raise WeightsError(f"{path} does not hold a state dict.")
    return obj, meta


def set_anchor_sizes(detector: nn.Module, sizes: Sequence[int]) -> None:
    """Replace a torchvision Faster R-CNN's anchor sizes, in pixels, smallest first.

    The architectures have five sizes (32 to 512): one per FPN level (ResNet) or all five on each
    level (MobileNetV3). ``sizes`` replaces them in that order, so the number of anchors per
    location, and with it every weight's shape, stays the same. Smaller anchors suit small objects.
    """
    generator = detector.rpn.anchor_generator
    old = sorted({v for level in generator.sizes for v in level})
    if len(sizes) != len(old) or list(sizes) != sorted(sizes) or min(sizes) <= 0:
        raise ValueError(f"anchor_sizes: {len(old)} increasing sizes in pixels (the architecture's are {old}), got {list(sizes)}")
    new = dict(zip(old, (int(v) for v in sizes), strict=True))
    detector.rpn.anchor_generator = AnchorGenerator(
        tuple(tuple(new[v] for v in level) for level in generator.sizes), generator.aspect_ratios
    )


def _is_path(weights: str) -> bool:
    return bool(Path(weights).suffix) or Path(weights).exists() or "/" in weights


def _plain(value: Any) -> Any:
    """JSON's view of a value (tuples become lists), so a stored key compares equal to a fresh one."""
    return json.loads(json.dumps(value))


def backbone_key(backbone: nn.Module) -> dict:
    """What about ``backbone`` decides its outputs: class, settings and weights.

    Settings are the constructor's arguments as the built module holds them (``name`` or
    ``_name``), but for those in the class's ``KEY_OPTIONAL`` left at None (settings added later:
    the caches and checkpoints made before them keep their keys). Weights: ``{"sha256": ...}`` of a weights file, ``{"torchvision": ...}`` for a
    torchvision weights name, ``{"random_seed": ...}`` for a random backbone.

    Raises:
        UncacheableBackbone: the backbone trains (its outputs change as it learns), or a
            setting cannot be read from it.
    """
    cls = type(backbone)
    name = f"{cls.__module__}.{cls.__qualname__}"
    if not getattr(backbone, "frozen", False):
        raise UncacheableBackbone(f"{cls.__name__} is not frozen (it trains with the model): its outputs cannot be cached.")
    settings = {}
    optional = getattr(backbone, "KEY_OPTIONAL", ())
    for arg, param in inspect.signature(cls.__init__).parameters.items():
        if arg in ("self", "weights", "seed") or param.kind in (param.VAR_POSITIONAL, param.VAR_KEYWORD):
            continue
        for attr in (arg, f"_{arg}"):
            if hasattr(backbone, attr):
                value = _plain(getattr(backbone, attr))
                if not (arg in optional and value is None):  # a later setting, off: older keys still match
                    settings[arg] = value
                break
        else:
            raise UncacheableBackbone(f"Cannot key a feature cache on {cls.__name__}: the built module does not hold its `{arg}`.")
    weights = getattr(backbone, "weights", None)
    if weights is None:
        source: dict[str, Any] = {"random_seed": getattr(backbone, "seed", None)}
    elif _is_path(weights):
        source = {"sha256": file_sha256(weights)}  # by content: a renamed or copied file is the same detector
    else:
        source = {"torchvision": str(torchvision.models.get_model_weights(backbone.architecture)[weights])}
    key = {"class": name, "settings": settings, "weights": source}
    heads = getattr(backbone, "detector_heads", None)
    if heads:  # the detector's training heads (see FasterRCNNBackbone): with none, older keys still match
        key["detector_heads"] = list(heads)
    digest = getattr(backbone, "labels_digest", lambda: None)()
    if digest is not None:  # oracle objects: the boxes come from these label files
        key["object_labels_sha256"] = digest
    return key


def build_torchvision_model(
    architecture: str,
    weights: str | None,
    seed: int = 0,
    classes: list[str] | None = None,
    anchor_sizes: Sequence[int] | None = None,
    export: dict[str, Any] | None = None,
    **kwargs,
) -> tuple[nn.Module, list[str] | None]:
    """Build a torchvision model from a weights name, a local file, or ``None`` (random, seeded).

    Returns the model and its class names when known. Never downloads a backbone for a random
    model; a failed download of named weights becomes a :class:`WeightsError` saying what to do.
    ``anchor_sizes`` (detectors, see :func:`set_anchor_sizes`): None keeps the architecture's, or
    those a detector export records. ``export``: a dict that receives what a local export file
    records beside its state dict (classes, anchors, its heads' weights).
    """
    builder = torchvision.models.get_model_builder(architecture)
    detector = architecture.startswith("fasterrcnn")
    if detector:
        kwargs.setdefault("weights_backbone", None)
    if weights is None:
        if detector:
            kwargs["num_classes"] = len(classes) + 1 if classes else COCO_NUM_CLASSES
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            model = builder(weights=None, **kwargs)
    elif _is_path(weights):
        state, meta = _load_weights_file(Path(weights), architecture)
        if export is not None:
            export.update(meta)
        classes = meta.get("classes") or classes
        anchor_sizes = anchor_sizes or meta.get("anchor_sizes")
        if detector:
            cls_key = "roi_heads.box_predictor.cls_score.weight"
            kwargs["num_classes"] = len(classes) + 1 if classes else state[cls_key].shape[0] if cls_key in state else COCO_NUM_CLASSES
        model = builder(weights=None, **kwargs)
        try:
            model.load_state_dict(state)
        except RuntimeError as err:
            raise WeightsError(f"{weights} does not fit {architecture}: {str(err).splitlines()[0]}") from err
    else:
        model, classes = _named_weights(builder, architecture, weights, detector, **kwargs)
    if detector and anchor_sizes:
        set_anchor_sizes(model, anchor_sizes)
    return model, classes


def _named_weights(builder, architecture: str, weights: str, detector: bool, **kwargs) -> tuple[nn.Module, list[str] | None]:
    """A model with torchvision's named weights (downloaded on first use), and its class names."""
    try:
        enum = torchvision.models.get_model_weights(architecture)[weights]
    except KeyError as err:
        raise WeightsError(
            f"Unknown weights {weights!r} for {architecture}: use a torchvision weights name "
            f"(e.g. DEFAULT), a path to a local file, or null."
        ) from err
    try:
        model = builder(weights=enum, **kwargs)
    except Exception as err:  # noqa: BLE001 - a failed download shows up as many error types
        raise WeightsError(
            f"Could not load the torchvision weights {architecture} {weights} ({type(err).__name__}: {err}); "
            f"they are downloaded on first use, which needs a network. Pass a local file with "
            f"`--model.backbone.init_args.weights /path/to/weights.pt`, or `null` for random weights."
        ) from err
    categories = list(enum.meta.get("categories", []))
    return model, (categories[1:] if detector else categories) or None


def global_level(features: dict[str, Tensor], padded_height: int, level: str | None = None) -> str:
    """The FPN level the global module reads: ``level`` when given, else the one closest to stride 16
    (the detector's lane head reads the same one)."""
    if level is not None:
        return level
    return min(features, key=lambda k: abs(features[k].shape[-2] * 16 - padded_height))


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
            raise ValueError("objects: labels needs object_labels (a data root with labels/det_20/, or a label JSON file)")
        self.objects = objects
        self.object_labels = object_labels
        self._oracle: OracleObjects | None = OracleObjects(object_labels) if objects == "labels" else None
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
        self.detector.transform = _NoResizeTransform(t.image_mean, t.image_std, t.size_divisible)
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
            out.global_features = out.global_features.float()
            out.object_features = [o.float() for o in out.object_features]
            out.boxes = [b.float() for b in out.boxes]
            out.scores = [s.float() for s in out.scores]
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
        parts = [(idx, self._detect([images[i] for i in idx], None if file_names is None else [file_names[i] for i in idx]))
                 for idx in groups.values()]
        b = len(images)
        maps = [out.global_features for _, out in parts]
        h, w = max(m.shape[-2] for m in maps), max(m.shape[-1] for m in maps)
        global_features = maps[0].new_zeros((b, maps[0].shape[1], h, w))
        extents = torch.zeros(b, 2, dtype=torch.long)
        image_sizes = torch.zeros(b, 2, dtype=torch.long)
        lists: dict[str, list] = {k: [None] * b for k in _OBJECT_FIELDS}
        for idx, out in parts:
            gh, gw = out.global_features.shape[-2:]
            for j, i in enumerate(idx):
                global_features[i, :, :gh, :gw] = out.global_features[j]
                extents[i] = torch.tensor([gh, gw])
                image_sizes[i] = out.image_sizes[j]
                for k in _OBJECT_FIELDS:
                    lists[k][i] = getattr(out, k)[j]
        return BackboneOutput(global_features, **lists, image_sizes=image_sizes, global_sizes=extents)

    def _scene_images(self, images: Tensor | list[Tensor]) -> Tensor | None:
        """(B, 3, h, w) uint8: each frame reduced to ``scene_image`` (antialiased), or None."""
        if self.scene_image is None:
            return None
        out = []
        for img in images:
            x = img.float() if img.dtype == torch.uint8 else img.float() * 255.0
            x = nn.functional.interpolate(x[None], size=tuple(self.scene_image), mode="bilinear", antialias=True, align_corners=False)
            out.append(x[0].round_().clamp_(0, 255).to(torch.uint8))
        return torch.stack(out)

    def _detect(self, images: Tensor | list[Tensor], file_names: Sequence[str] | None) -> BackboneOutput:
        det = self.detector
        image_list, _ = det.transform(to_float_images(images))
        features = det.backbone(image_list.tensors)
        if self._oracle is not None:
            if file_names is None:
                raise ValueError("objects: labels looks the boxes up by file name: pass the images' file_names")
            boxes, classes = self._oracle.lookup(file_names, image_list.image_sizes, self.max_objects, features["0"].device)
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
        pooled = det.roi_heads.box_roi_pool(features, boxes, image_list.image_sizes)
        level = self._pick_level(features, image_list.tensors.shape[-2])
        return BackboneOutput(
            global_features=features[level],
            object_features=list(pooled.split([len(b) for b in boxes])),
            boxes=boxes,
            scores=scores,
            classes=classes,
            image_sizes=torch.tensor(image_list.image_sizes, dtype=torch.long),
        )


class OracleObjects:
    """Box labels by file name, for :class:`FasterRCNNBackbone` ``objects: labels``.

    Reads every ``labels/det_20/det_{split}.json`` under a data root (or one JSON file) with the
    detector stage's reader (both class-name sets, boxes clipped to the image, unknown categories
    dropped). ``lookup`` gives each image's boxes scaled to its input size, largest first.
    """

    @staticmethod
    def label_files(source: str) -> list[tuple[Path, Path]]:
        """The detection label files ``source`` names, each with the data root it belongs to
        (a data root's ``labels/det_20/det_{split}.json``, or one such file); empty when none."""
        from oia_lightning.data.bdd_oia import SPLITS
        from oia_lightning.detector.labels import find_label_file

        path = Path(source).expanduser()
        if path.is_file():
            return [(path, path.parent.parent.parent if path.parent.name == "det_20" else path.parent)]
        if path.is_dir():
            return [(f, path) for f in (find_label_file(path, s) for s in SPLITS) if f is not None]
        return []

    def __init__(self, source: str) -> None:
        from oia_lightning.errors import DatasetError
        from oia_lightning.detector.labels import find_image_dir, read_detection_labels

        files = self.label_files(source)
        if not files:
            raise DatasetError(
                f"object_labels {source}: no detection labels there (expected a data root with "
                f"labels/det_20/det_{{split}}.json, or a label JSON file)"
            )
        self.frames: dict[str, tuple[tuple[int, int], Tensor, Tensor]] = {}
        h = hashlib.sha256()
        for file, root in files:
            h.update(file.read_bytes())
            split = file.stem.removeprefix("det_")
            try:
                image_dir = find_image_dir(root, split)
            except DatasetError:
                image_dir = root
            for f in read_detection_labels(file, image_dir, split).frames:
                boxes = torch.tensor(f.boxes, dtype=torch.float32).reshape(-1, 4)
                order = ((boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])).argsort(descending=True, stable=True)
                self.frames[f.name] = ((f.height, f.width), boxes[order], torch.tensor(f.classes, dtype=torch.long)[order])
        self.digest = h.hexdigest()
        self.source = str(source)
        self._missing: set[str] = set()

    def lookup(self, file_names: Sequence[str], image_sizes: Sequence[tuple[int, int]], limit: int, device) -> tuple[list[Tensor], list[Tensor]]:
        """Per image: boxes (N_i, 4) in the input image's pixels and classes (N_i,), N_i <= ``limit``."""
        boxes, classes = [], []
        for name, (h, w) in zip(file_names, image_sizes, strict=True):
            frame = self.frames.get(name)
            if frame is None:
                if name not in self._missing:
                    self._missing.add(name)
                    if len(self._missing) <= 3:
                        print(f"oracle objects: {name} has no box labels in {self.source}: no objects", file=sys.stderr)
                boxes.append(torch.zeros(0, 4, device=device))
                classes.append(torch.zeros(0, dtype=torch.long, device=device))
                continue
            (fh, fw), b, c = frame
            scale = torch.tensor([w / fw, h / fh, w / fw, h / fh])
            boxes.append((b[:limit] * scale).to(device))
            classes.append(c[:limit].to(device))
        return boxes, classes


class _NoResizeTransform(GeneralizedRCNNTransform):
    """Normalises and pads to a batch, without torchvision's resize (boxes stay in input pixels)."""

    def __init__(self, image_mean, image_std, size_divisible: int = 32) -> None:
        super().__init__(min_size=1, max_size=1, image_mean=image_mean, image_std=image_std, size_divisible=size_divisible)

    def resize(self, image, target=None):
        return image, target

    def postprocess(self, result, image_shapes, original_image_sizes):
        return result


ResNetArchitecture = Literal["resnet18", "resnet34", "resnet50", "resnet101", "resnet152"]


class ResNetBackbone(nn.Module):
    """An ImageNet ResNet on a resized image: the paper's baseline (global features, no objects).

    Returns ``global_features`` (B, 2048, h, w) (512 for resnet18/34) and no objects. The image
    is resized to ``input_size`` (the paper: 224x224) and normalised here.
    """

    def __init__(
        self,
        architecture: ResNetArchitecture = "resnet101",
        weights: str | None = "DEFAULT",
        input_size: tuple[int, int] = (224, 224),
        frozen: bool = False,
        seed: int = 0,
    ) -> None:
        super().__init__()
        self.architecture = architecture
        self.weights = weights
        self.input_size = tuple(input_size)
        self._frozen = frozen
        self.seed = seed
        net, _ = build_torchvision_model(architecture, weights, seed)
        self.body = nn.Sequential(*list(net.children())[:-2])  # drop avgpool + fc
        self._channels = net.fc.in_features
        self.register_buffer("mean", torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1), persistent=False)
        if frozen:
            self.requires_grad_(False)
            self.eval()

    @property
    def frozen(self) -> bool:
        return self._frozen

    @property
    def persistent(self) -> bool:
        return not self._frozen or self.weights is None

    @property
    def global_channels(self) -> int:
        return self._channels

    @property
    def object_channels(self) -> int:
        return 0

    @property
    def global_size(self) -> tuple[int, int]:
        """(h, w) of the global feature map (stride 32)."""
        return (-(-self.input_size[0] // 32), -(-self.input_size[1] // 32))

    def train(self, mode: bool = True) -> ResNetBackbone:
        return super().train(mode and not self._frozen)

    def forward(self, images: Tensor | list[Tensor], file_names: Sequence[str] | None = None) -> BackboneOutput:
        if isinstance(images, Tensor):  # one resize for the whole batch
            x = images.float().div_(255) if images.dtype == torch.uint8 else images.float()
            x = nn.functional.interpolate(x, size=self.input_size, mode="bilinear", antialias=True)
        else:
            x = torch.stack(
                [nn.functional.interpolate(i[None], size=self.input_size, mode="bilinear", antialias=True)[0]
                 for i in to_float_images(images)]
            )
        with torch.set_grad_enabled(torch.is_grad_enabled() and not self._frozen):
            feats = self.body((x - self.mean) / self.std)
        return BackboneOutput(global_features=feats)
