"""Decoding and augmenting BDD-OIA frames; the horizontal flip that carries the labels along.

One frame goes: JPEG file -> :func:`decode_image` (OpenCV, RGB, (H, W, 3) uint8) ->
:class:`OIATransform` (optional image corruptions at random, :mod:`oia_lightning.data.corruptions`,
on the frame as decoded; optional resize to ``image_size``, optional augmentations, optional
horizontal flip with the label permutation) -> :func:`to_tensor` ((3, H, W) uint8).

The paper trains on the native 720x1280 frame with no augmentation, which is the default here.

Augmentation config
-------------------
``augment`` is a list of albumentations transforms, each a mapping with the class ``name`` and
its constructor arguments; composites (``OneOf``, ``SomeOf``, ``Sequential``) take their children
under ``transforms``. In YAML::

    augment:
      - name: RandomBrightnessContrast
        brightness_limit: 0.2
        contrast_limit: 0.2
        p: 0.5
      - name: OneOf
        p: 0.3
        transforms:
          - {name: GaussNoise}
          - {name: MotionBlur, blur_limit: 5}

Unknown transforms and unknown or invalid arguments are errors (``Compose(strict=True)``).
Transforms that mirror or rotate the frame by 90 degrees (``HorizontalFlip``, ``Transpose``,
``D4``, ``SquareSymmetry``, ``RandomRotate90``) are refused: left and right would change without
the labels following. Use ``hflip`` for the flip: it permutes the labels (``labels.ACTION_FLIP``,
``labels.EXPLANATION_FLIP``) whenever it flips the image.
"""

from __future__ import annotations

import ctypes
import os
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import albumentations as A
import cv2
import numpy as np
import torch

from oia_lightning.data.corruptions import RandomCorruptions
from oia_lightning.labels import ACTION_FLIP, EXPLANATION_FLIP
from oia_lightning.runtime.compat import shared_empty

#: The ``augment`` option: a list of ``{"name": <albumentations class>, **arguments}`` mappings.
AugmentConfig = list[dict[str, Any]]

_MIRRORING = frozenset({"HorizontalFlip", "Transpose", "D4", "SquareSymmetry", "RandomRotate90"})
FLIP_STEP = "HorizontalFlip"  # the flip step's name among the applied transforms
# OpenCV >= 4.10 decodes straight to RGB, which saves a colour conversion per frame.
_IMREAD_RGB = getattr(cv2, "IMREAD_COLOR_RGB", None)


class UnreadableImage(ValueError):
    """An image file that cannot be read, cut short or not decodable; ``reason`` says which."""

    def __init__(self, path: str | os.PathLike[str], reason: str) -> None:
        super().__init__(f"{path}: {reason}")
        self.path, self.reason = Path(path), reason


_JPEG_START, _JPEG_END = b"\xff\xd8", b"\xff\xd9"
_PNG_START, _PNG_END = b"\x89PNG\r\n\x1a\n", b"IEND\xaeB`\x82"


def damage(head: bytes, tail: bytes) -> str | None:
    """Why a file starting with ``head`` and ending with ``tail`` (its last 64 bytes) is not a
    whole image, seen from those bytes alone: empty, or a JPEG or PNG cut short. None otherwise.

    Depending on the version, OpenCV decodes a truncated JPEG without an error (the missing part
    comes out grey), so the end marker is what tells.
    """
    if not head:
        return "empty file"
    if head.startswith(_JPEG_START) and not tail.rstrip(b"\0").endswith(_JPEG_END):  # some encoders pad with NULs
        return "truncated JPEG (the file does not end with the end-of-image marker FF D9)"
    if head.startswith(_PNG_START) and not tail.endswith(_PNG_END):
        return "truncated PNG (the file does not end with its IEND chunk)"
    return None


def decode_image(path: str | os.PathLike[str]) -> np.ndarray:
    """Decode an image file with OpenCV into an (H, W, 3) uint8 RGB array, upright.

    Any file OpenCV reads: grayscale and RGBA images come out RGB (alpha dropped), 16-bit ones
    scaled to 8 bits, and a JPEG's EXIF orientation is applied, so that the array (and every box
    predicted on it) is the frame as a viewer shows it.

    Raises:
        UnreadableImage: the file cannot be read, is empty or cut short, or cannot be decoded.
    """
    try:
        data = np.fromfile(path, dtype=np.uint8)  # imdecode, unlike imread, copes with any path
    except OSError as e:
        raise UnreadableImage(path, f"cannot be read ({e.strerror or e})") from None
    problem = damage(data[:16].tobytes(), data[-64:].tobytes())
    if problem is not None:
        raise UnreadableImage(path, problem)
    # OpenCV's own log line about a broken file is hushed: the error raised here names the file.
    log_level = cv2.utils.logging.getLogLevel()
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
    try:
        image = cv2.imdecode(data, _IMREAD_RGB if _IMREAD_RGB is not None else cv2.IMREAD_COLOR)
    finally:
        cv2.utils.logging.setLogLevel(log_level)
    if image is None:
        raise UnreadableImage(path, "cannot be decoded as an image")
    return image if _IMREAD_RGB is not None else cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def to_tensor(image: np.ndarray) -> torch.Tensor:
    """(H, W, 3) uint8 -> (3, H, W) uint8 tensor (no scaling: the model converts to float)."""
    # cv2.split writes the three planes about 4x faster than numpy's strided transpose copy.
    planes = np.empty((image.shape[2], *image.shape[:2]), dtype=image.dtype)
    cv2.split(np.ascontiguousarray(image), list(planes))
    return torch.from_numpy(planes)


def chw_view(image: np.ndarray) -> torch.Tensor:
    """(H, W, 3) uint8 -> a (3, H, W) view of it, without a copy (the channels stay interleaved
    in memory); :func:`stack_images` then writes the planar batch in a single copy."""
    return torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1)


def _is_chw_view(image: torch.Tensor) -> bool:
    c, _, w = image.shape
    return image.dtype == torch.uint8 and image.stride() == (1, w * c, c)


def stack_images(images: Sequence[torch.Tensor]) -> torch.Tensor:
    """Same-size (3, H, W) images, views of (H, W, 3) frames or not -> a contiguous (B, 3, H, W)
    batch, each image written once (cv2.split for a view). Inside a DataLoader worker the batch is
    made in shared memory, so handing it to the training process copies nothing more."""
    first = images[0]
    if torch.utils.data.get_worker_info() is not None:
        out = shared_empty(first, (len(images), *first.shape))
    else:
        out = torch.empty((len(images), *first.shape), dtype=first.dtype)
    for dst, image in zip(out, images):
        if _is_chw_view(image):
            cv2.split(image.permute(1, 2, 0).numpy(), list(dst.numpy()))
        else:
            dst.copy_(image)
    return out


def flip_labels(actions: np.ndarray, explanations: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The labels of the mirrored frame: (4,) and (21,) -> (4,) and (21,), left and right swapped."""
    return actions[list(ACTION_FLIP)], explanations[list(EXPLANATION_FLIP)]


def build_augmentations(config: Sequence[Mapping[str, Any]] | None, where: str = "augment") -> list[Any]:
    """Albumentations transforms from ``augment`` entries (see the module docstring).

    Raises:
        ValueError: naming the entry (``augment[1]``) that is not a valid transform.
    """
    if config is None:
        return []
    if isinstance(config, (str, bytes)) or not isinstance(config, Sequence):
        raise ValueError(f"{where}: expected a list of {{name: <transform>, ...}} entries, got {config!r}")
    built = []
    for i, entry in enumerate(config):
        at = f"{where}[{i}]"
        if not isinstance(entry, Mapping) or not isinstance(entry.get("name"), str):
            raise ValueError(f"{at}: expected a mapping with the transform's 'name', got {entry!r}")
        kwargs = dict(entry)
        name = kwargs.pop("name")
        if name in _MIRRORING:
            raise ValueError(
                f"{at}: {name} would mirror or rotate the frame without permuting the labels; "
                "use the hflip option for horizontal flips"
            )
        cls = getattr(A, name, None)
        if not (isinstance(cls, type) and issubclass(cls, (A.BasicTransform, A.BaseCompose))):
            raise ValueError(f"{at}: {name!r} is not an albumentations transform")
        if "transforms" in kwargs:
            kwargs["transforms"] = build_augmentations(kwargs["transforms"], f"{at}.transforms")
        try:
            # Unknown arguments only warn here; Compose(strict=True) then refuses them.
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", UserWarning)
                built.append(cls(**kwargs))
        except (TypeError, ValueError) as e:
            raise ValueError(f"{at} ({name}): {e}") from None
    return built


@dataclass
class Transformed:
    """One transformed frame: image (H, W, 3) uint8; labels (4,) and (21,) or None."""

    image: np.ndarray
    actions: np.ndarray | None
    explanations: np.ndarray | None
    flipped: bool


class OIATransform:
    """Resize, augment and (with probability ``hflip``) mirror a frame, keeping labels in step.

    Args:
        image_size: (H, W) to resize to; None keeps the native size (as the paper does).
        augment: albumentations entries (see the module docstring); None for none.
        hflip: probability of a horizontal flip, which also permutes the labels.
        corruption_augment: probability that a frame gets one of the test-time image corruptions
            (:class:`~oia_lightning.data.corruptions.RandomCorruptions`: a kind and a severity at
            random), before the resize; 0 for none.
        seed: seed of the random transforms; None takes it from torch's seed, so
            ``seed_everything`` governs it. DataLoader workers reseed it (:func:`seed_worker`).
    """

    def __init__(
        self,
        image_size: tuple[int, int] | None = None,
        augment: Sequence[Mapping[str, Any]] | None = None,
        hflip: float = 0.0,
        seed: int | None = None,
        corruption_augment: float = 0.0,
    ) -> None:
        steps = transform_steps(image_size, augment, hflip)
        self.image_size = image_size
        self.hflip = hflip
        self.compose: A.Compose | None = None
        self.corruptions = RandomCorruptions(corruption_augment) if corruption_augment else None
        if steps:
            try:
                # save_applied_params: the applied steps are reported, so a flip is known for sure.
                self.compose = A.Compose(steps, strict=True, save_applied_params=True)
            except ValueError as e:
                raise ValueError(f"augment: {e}") from None
        if steps or self.corruptions is not None:
            self.set_random_seed(torch.initial_seed() if seed is None else seed)

    def set_random_seed(self, seed: int) -> None:
        """Reseed the random transforms (each DataLoader worker calls this with its own seed)."""
        if self.compose is not None:
            self.compose.set_random_seed(seed % 2**32)
        if self.corruptions is not None:
            self.corruptions.set_random_seed(seed + 1)  # a stream apart from the compose's

    def __call__(
        self, image: np.ndarray, actions: np.ndarray | None = None, explanations: np.ndarray | None = None
    ) -> Transformed:
        """image (H, W, 3) uint8 RGB -> (H', W', 3); labels permuted when the image is flipped."""
        if self.corruptions is not None:
            image = self.corruptions(image)
        if self.compose is None:
            return Transformed(image, actions, explanations, flipped=False)
        out = self.compose(image=image)
        flipped = any(name == FLIP_STEP for name, _ in out["applied_transforms"])
        if flipped and actions is not None and explanations is not None:
            actions, explanations = flip_labels(actions, explanations)
        return Transformed(out["image"], actions, explanations, flipped)


def transform_steps(
    image_size: Sequence[int] | None, augment: Sequence[Mapping[str, Any]] | None, hflip: float
) -> list[A.BasicTransform]:
    """The albumentations steps of a training or evaluation transform: the resize (if any), the
    configured augmentations, then the horizontal flip (if ``hflip`` > 0)."""
    if not 0.0 <= hflip <= 1.0:
        raise ValueError(f"hflip is a probability, got {hflip}")
    steps = []
    if image_size is not None:
        height, width = check_size(image_size)
        steps.append(A.Resize(height, width, interpolation=cv2.INTER_AREA))
    steps += build_augmentations(augment)
    if hflip > 0:
        steps.append(A.HorizontalFlip(p=hflip))
    return steps


def check_size(size: Sequence[int]) -> tuple[int, int]:
    """``(height, width)`` in pixels, checked."""
    if len(size) != 2 or not all(isinstance(v, int) and v > 0 for v in size):
        raise ValueError(f"image_size is (height, width) in pixels, got {size!r}")
    return int(size[0]), int(size[1])


def keep_freed_frames() -> None:
    """Have glibc keep freed frame-sized buffers for reuse (a DataLoader worker's setting).

    By default each freed buffer above the mmap threshold goes back to the OS and the next frame's
    is faulted in afresh, page by page: at 720x1280 that costs about a tenth of a worker's time.
    A no-op where the C library is not glibc."""
    try:
        libc = ctypes.CDLL("libc.so.6")
        libc.mallopt(-3, 64 << 20)  # M_MMAP_THRESHOLD: buffers up to 64 MB come from the heap
        libc.mallopt(-1, 128 << 20)  # M_TRIM_THRESHOLD: keep up to 128 MB of freed heap
    except (OSError, AttributeError):
        pass


def seed_worker(worker_id: int) -> None:
    """DataLoader ``worker_init_fn``: give each worker's transform torch's per-worker seed.

    Without it every worker starts from the same copy of albumentations' generator and the
    workers repeat each other's augmentations.
    """
    keep_freed_frames()
    info = torch.utils.data.get_worker_info()
    transform = getattr(info.dataset, "transform", None) if info is not None else None
    if hasattr(transform, "set_random_seed"):  # OIATransform, or the detector's DetectionTransform
        transform.set_random_seed(info.seed)
