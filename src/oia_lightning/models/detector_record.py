"""Which frozen detector a checkpoint's heads were trained on: the record a checkpoint keeps, and
the check that refuses it with another detector (the heads learnt that detector's outputs)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from lightning.pytorch.utilities import rank_zero_warn
from torch import nn

from oia_lightning.errors import DetectorMismatchError
from oia_lightning.models.weights import backbone_key, file_sha256

# Where a checkpoint records the frozen detector its heads were trained on (see detector_record).
DETECTOR_KEY = "oia_detector"


def detector_record(backbone: nn.Module) -> dict | None:
    """What identifies a frozen backbone's outputs, for a checkpoint: class, architecture and
    weights (``{"sha256"}`` of a file's content, ``{"torchvision": name}`` or ``{"random_seed":
    seed}``), the optional heads the detector was trained with (``heads``, e.g. ``["colour",
    "lanes"]``), and the weights file's name (``file``, for messages only: a renamed copy is the
    same detector). ``None`` for a backbone that trains with the model (its weights are in the
    checkpoint)."""
    if not getattr(backbone, "frozen", False):
        return None
    key = backbone_key(backbone)
    weights = getattr(backbone, "weights", None)
    from_file = "sha256" in key["weights"]
    return {
        "class": key["class"],
        "architecture": key["settings"].get("architecture"),
        "weights": key["weights"],
        "heads": key.get("detector_heads", []),
        "file": Path(weights).name if from_file else None,
        "path": str(Path(weights).resolve()) if from_file else None,  # where it was: found there again
    }


def find_recorded_detector(record: dict | None, folders: Sequence[str | Path] = ()) -> Path | None:
    """The weights file a checkpoint's detector ``record`` names, found by its content: the path
    it was trained from, else a file of its name in one of ``folders``, whichever has the recorded
    sha256. None for a record of no file (random or torchvision weights) or when none matches."""
    if not record or "sha256" not in record.get("weights", {}):
        return None
    name = record.get("file") or record["weights"].get("file")
    candidates = [Path(record["path"])] if record.get("path") else []
    candidates += [Path(folder) / name for folder in folders if name]
    for candidate in candidates:
        if candidate.is_file() and file_sha256(candidate) == record["weights"]["sha256"]:
            return candidate
    return None


def _identity(record: dict) -> tuple:
    """What must match between two detector records (a file's name does not; older records kept it
    among the weights)."""
    weights = {k: v for k, v in record["weights"].items() if k != "file"}
    return record["class"], record["architecture"], weights, tuple(record.get("heads", ()))


def _describe_detector(record: dict) -> str:
    weights = record["weights"]
    if "sha256" in weights:
        name = record.get("file") or weights.get("file")
        source = f"weights {name} (sha256 {weights['sha256'][:12]})"
    elif "torchvision" in weights:
        source = f"torchvision weights {weights['torchvision']}"
    else:
        source = f"random weights of seed {weights.get('random_seed')}"
    return f"{record['architecture'] or record['class'].rsplit('.', 1)[-1]} with {source}"


def check_detector(checkpoint: dict, backbone: nn.Module, allow_other: bool = False) -> None:
    """Refuse ``checkpoint`` when it was trained on another frozen detector than ``backbone``
    (architecture, weights or heads), unless ``allow_other`` (``--allow_other_detector``); a
    checkpoint that records none (an older one) is loaded with a warning."""
    saved, current = checkpoint.get(DETECTOR_KEY), detector_record(backbone)
    if current is None:
        return
    if saved is None:
        if checkpoint.get("oia_backbone_omitted"):
            rank_zero_warn(
                f"The checkpoint does not record its detector: it is used with {_describe_detector(current)}, "
                f"which nothing checks is the one it was trained on."
            )
        return
    if _identity(saved) == _identity(current):
        return
    if allow_other:
        rank_zero_warn(
            f"The checkpoint was trained on {_describe_detector(saved)}; it runs with {_describe_detector(current)} "
            f"as --allow_other_detector asks."
        )
        return
    raise DetectorMismatchError(
        f"The checkpoint was trained on {_describe_detector(saved)}, but the model is configured with "
        f"{_describe_detector(current)}: its heads were trained on that detector's outputs. Pass the detector it "
        f"was trained on (model.backbone.init_args.weights / architecture / seed), or --allow_other_detector true "
        f"to use it with this one anyway."
    )
