"""Weights and keys: a torchvision model from a weights source, and what identifies a frozen backbone.

A weights source is a torchvision weights name (``DEFAULT``; downloaded on first use), a local
file (a state dict, or the ``oia detector export`` file with its classes, anchors and heads), or
``None`` for random weights, seeded. :func:`build_torchvision_model` builds any of them, for the
detector and the ResNet alike. :func:`backbone_key` is what a frozen backbone's outputs depend
on: the feature cache and checkpoints are keyed on it.
"""

from __future__ import annotations

import inspect
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
import torchvision
from torch import Tensor, nn
from torchvision.models.detection.anchor_utils import AnchorGenerator

from oia_lightning.data.features import CacheError
from oia_lightning.errors import UncacheableBackbone, WeightsError
from oia_lightning.models.detector_architectures import ARCHITECTURES
from oia_lightning.runtime.files import file_sha256, plain_value

# torchvision's COCO detectors predict 91 classes (0 = background).
COCO_NUM_CLASSES = 91

# The name each backbone class is keyed under: the module it was first defined in, so that the
# caches and checkpoints made before it moved keep their keys (a class not listed: where it is).
KEY_NAMES = {
    "oia_lightning.models.detector_backbone.FasterRCNNBackbone": "oia_lightning.models.backbones.FasterRCNNBackbone",
    "oia_lightning.models.resnet.ResNetBackbone": "oia_lightning.models.backbones.ResNetBackbone",
}


def _load_weights_file(path: Path, architecture: str) -> tuple[dict[str, Tensor], dict[str, Any]]:
    """A local weights file: a plain state dict, or the detector export ``{"architecture", "classes",
    "anchor_sizes", "state_dict"}``; returns the state dict and what the export records beside it."""
    if not path.is_file():
        raise WeightsError(f"Detector weights file {path} does not exist.")
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # any unpickling failure means "not a weights file"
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
        raise ValueError(
            f"anchor_sizes: {len(old)} increasing sizes in pixels (the architecture's are {old}), got {list(sizes)}"
        )
    new = dict(zip(old, (int(v) for v in sizes), strict=True))
    detector.rpn.anchor_generator = AnchorGenerator(
        tuple(tuple(new[v] for v in level) for level in generator.sizes), generator.aspect_ratios
    )


def _is_path(weights: str) -> bool:
    return bool(Path(weights).suffix) or Path(weights).exists() or "/" in weights


def backbone_key(backbone: nn.Module) -> dict:
    """What about ``backbone`` decides its outputs: class, settings and weights.

    Class: its import path (for the classes in :data:`KEY_NAMES`, the one they were first keyed
    under). Settings are the constructor's arguments as the built module holds them (``name`` or
    ``_name``), but for those in the class's ``KEY_OPTIONAL`` left at None (settings added later:
    the caches and checkpoints made before them keep their keys). Weights: ``{"sha256": ...}`` of a
    weights file, ``{"torchvision": ...}`` for a torchvision weights name, ``{"random_seed": ...}``
    for a random backbone.

    Raises:
        UncacheableBackbone: the backbone trains (its outputs change as it learns), or a
            setting cannot be read from it.
    """
    cls = type(backbone)
    name = f"{cls.__module__}.{cls.__qualname__}"
    name = KEY_NAMES.get(name, name)  # a moved class keeps the name its caches were keyed under
    if not getattr(backbone, "frozen", False):
        raise UncacheableBackbone(
            f"{cls.__name__} is not frozen (it trains with the model): its outputs cannot be cached."
        )
    settings = {}
    optional = getattr(backbone, "KEY_OPTIONAL", ())
    for arg, param in inspect.signature(cls.__init__).parameters.items():
        if arg in ("self", "weights", "seed") or param.kind in (param.VAR_POSITIONAL, param.VAR_KEYWORD):
            continue
        for attr in (arg, f"_{arg}"):
            if hasattr(backbone, attr):
                value = plain_value(getattr(backbone, attr))
                if not (arg in optional and value is None):  # a later setting, off: older keys still match
                    settings[arg] = value
                break
        else:
            raise UncacheableBackbone(
                f"Cannot key a feature cache on {cls.__name__}: the built module does not hold its `{arg}`."
            )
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
    builder = ARCHITECTURES.get(architecture) or torchvision.models.get_model_builder(architecture)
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
            kwargs["num_classes"] = (
                len(classes) + 1 if classes else state[cls_key].shape[0] if cls_key in state else COCO_NUM_CLASSES
            )
        model = builder(weights=None, **kwargs)
        try:
            model.load_state_dict(state)
        except RuntimeError as err:
            raise WeightsError(f"{weights} does not fit {architecture}: {str(err).splitlines()[0]}") from err
    elif architecture in ARCHITECTURES:
        raise WeightsError(
            f"{architecture} has no named weights ({weights!r}): use a file of `oia detector export`, or null "
            f"to train it from scratch."
        )
    else:
        model, classes = _named_weights(builder, architecture, weights, detector, **kwargs)
    if detector and anchor_sizes:
        set_anchor_sizes(model, anchor_sizes)
    return model, classes


def _named_weights(
    builder, architecture: str, weights: str, detector: bool, **kwargs
) -> tuple[nn.Module, list[str] | None]:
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
    except Exception as err:  # a failed download shows up as many error types
        raise WeightsError(
            f"Could not load the torchvision weights {architecture} {weights} ({type(err).__name__}: {err}); "
            f"they are downloaded on first use, which needs a network. Pass a local file with "
            f"`--model.backbone.init_args.weights /path/to/weights.pt`, or `null` for random weights."
        ) from err
    categories = list(enum.meta.get("categories", []))
    return model, (categories[1:] if detector else categories) or None


def named_weights_enum(architecture: str, weights: str, part: str = "weights"):
    """torchvision's weights entry ``weights`` of ``architecture`` (``part="weights_backbone"``: of
    its backbone, e.g. ResNet-50's ImageNet weights for ``fasterrcnn_resnet50_fpn``)."""
    import typing

    if part == "weights":
        return torchvision.models.get_model_weights(architecture)[weights]
    hint = typing.get_type_hints(torchvision.models.get_model_builder(architecture))[part]
    enum = next(a for a in typing.get_args(hint) if a is not type(None))
    return enum[weights]


def fetch_named_weights(architecture: str, weights: str, part: str = "weights") -> Path:
    """Download (or find in torch's hub cache) torchvision's named weights; returns the cached file.
    Raises WeightsError, naming the file and where it belongs, when it can be neither."""
    enum = named_weights_enum(architecture, weights, part)
    cached = Path(torch.hub.get_dir()) / "checkpoints" / Path(enum.url).name
    try:
        enum.get_state_dict(progress=True)
    except Exception as err:  # a failed download shows up as many error types
        raise WeightsError(f"{architecture} {part} {weights}: {enum.url} ({type(err).__name__}), to {cached}") from err
    return cached


def backbone_cache_key(backbone: nn.Module) -> dict:
    """:func:`backbone_key` for a feature cache: a backbone whose outputs cannot be cached is a
    :class:`~oia_lightning.data.features.CacheError` (the message says why)."""
    try:
        return backbone_key(backbone)
    except UncacheableBackbone as err:
        raise CacheError(str(err)) from err
