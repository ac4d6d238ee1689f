"""Image corruptions at five severities: the weather, light, lens and compression faults a camera meets.

Ten kinds (:data:`KINDS`), each an albumentations transform whose strength rises with the
severity (1 to 5, :data:`SEVERITIES`) as ImageNet-C's do (Hendrycks and Dietterich, ICLR 2019):

=================  ==============================================================================
``fog``            ``RandomFog``: fog coefficient 0.3 .. 0.9
``rain``           ``RandomRain``: drizzle to torrential, darker and blurrier
``snow``           ``RandomSnow``: the frame's darker parts bleached, lightness x1.3 .. x2.5
``sun_flare``      ``RandomSunFlare`` (physics-based) in the top half: radius 8% .. 40% of the width
``shadow``         ``RandomShadow`` on the bottom half (the road): 1 .. 3 shadows, 0.3 .. 0.9 dark
``brightness``     ``RandomBrightnessContrast``: +0.1 .. +0.5 of the full scale (over-exposure)
``gaussian_blur``  ``GaussianBlur``: sigma 1, 2, 3, 4, 6 pixels at 224 pixels of height (ImageNet-C's)
``motion_blur``    ``MotionBlur`` in a random direction: 7 .. 23 pixels at 224 pixels of height
``gaussian_noise`` ``GaussNoise``: standard deviation 0.08 .. 0.38 of the full scale (ImageNet-C's)
``jpeg``           ``ImageCompression``: JPEG quality 25, 18, 15, 10, 7 (ImageNet-C's)
=================  ==============================================================================

Sizes in pixels are given at a frame height of :data:`REFERENCE_HEIGHT` and scaled with the
frame's own height, so a severity blurs a 720x1280 BDD100K frame as much, relative to its
content, as a 224x384 synthetic one.

:func:`corrupt` is deterministic: the random parts (where the rain falls, the shadows' corners,
the noise) are drawn from a seed made of the frame's file name, the kind and the severity
(:func:`corruption_seed`, sha256; never Python's salted ``hash``), so a frame corrupted twice is
the same image, on any machine and in any process. :class:`RandomCorruptions` is the training
policy: each frame, with a probability, one kind at one severity drawn at random.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence

import albumentations as A
import numpy as np

SEVERITIES = (1, 2, 3, 4, 5)
REFERENCE_HEIGHT = 224  # the height at which the sizes in pixels below are given (ImageNet-C's)
ALL = "all"  # ``--corruptions all``: every kind


def _odd(pixels: float) -> int:
    """The odd kernel size nearest ``pixels`` (at least 3)."""
    return max(3, int(round(pixels)) // 2 * 2 + 1)


def _fog(s: int, height: int, width: int) -> A.BasicTransform:
    c = (0.3, 0.45, 0.6, 0.75, 0.9)[s - 1]
    return A.RandomFog(alpha_coef=0.1, fog_coef_range=(c, c), p=1.0)


def _rain(s: int, height: int, width: int) -> A.BasicTransform:
    kind = ("drizzle", "default", "heavy", "heavy", "torrential")[s - 1]
    blur = (2, 3, 3, 4, 5)[s - 1] * height / REFERENCE_HEIGHT
    dark = (0.9, 0.8, 0.7, 0.6, 0.5)[s - 1]
    return A.RandomRain(rain_type=kind, blur_value=max(1, round(blur)), brightness_coefficient=dark, p=1.0)


def _snow(s: int, height: int, width: int) -> A.BasicTransform:
    brighter = (1.3, 1.6, 1.9, 2.2, 2.5)[s - 1]
    return A.RandomSnow(snow_point_range=(0.3, 0.3), brightness_coeff=brighter, method="bleach", p=1.0)


def _sun_flare(s: int, height: int, width: int) -> A.BasicTransform:
    radius = max(2, round((0.08, 0.16, 0.24, 0.32, 0.40)[s - 1] * width))
    circles = (2 * s, 2 * s + 2)
    return A.RandomSunFlare(
        flare_roi=(0, 0, 1, 0.5), src_radius=radius, num_flare_circles_range=circles, method="physics_based", p=1.0
    )


def _shadow(s: int, height: int, width: int) -> A.BasicTransform:
    n = (1, 1, 2, 2, 3)[s - 1]
    dark = (0.3, 0.45, 0.6, 0.75, 0.9)[s - 1]
    return A.RandomShadow(
        shadow_roi=(0, 0.5, 1, 1), num_shadows_limit=(n, n), shadow_intensity_range=(dark, dark), p=1.0
    )


def _brightness(s: int, height: int, width: int) -> A.BasicTransform:
    b = (0.1, 0.2, 0.3, 0.4, 0.5)[s - 1]
    return A.RandomBrightnessContrast(brightness_limit=(b, b), contrast_limit=(0, 0), p=1.0)


def _gaussian_blur(s: int, height: int, width: int) -> A.BasicTransform:
    sigma = (1, 2, 3, 4, 6)[s - 1] * height / REFERENCE_HEIGHT
    return A.GaussianBlur(blur_limit=(0, 0), sigma_limit=(sigma, sigma), p=1.0)  # kernel size from sigma


def _motion_blur(s: int, height: int, width: int) -> A.BasicTransform:
    k = _odd((7, 11, 15, 19, 23)[s - 1] * height / REFERENCE_HEIGHT)
    return A.MotionBlur(blur_limit=(k, k), allow_shifted=False, p=1.0)


def _gaussian_noise(s: int, height: int, width: int) -> A.BasicTransform:
    std = (0.08, 0.12, 0.18, 0.26, 0.38)[s - 1]
    return A.GaussNoise(std_range=(std, std), p=1.0)


def _jpeg(s: int, height: int, width: int) -> A.BasicTransform:
    q = (25, 18, 15, 10, 7)[s - 1]
    return A.ImageCompression(compression_type="jpeg", quality_range=(q, q), p=1.0)


#: kind -> its transform at (severity, frame height, frame width), in the order reports list them.
KINDS = {
    "fog": _fog,
    "rain": _rain,
    "snow": _snow,
    "sun_flare": _sun_flare,
    "shadow": _shadow,
    "brightness": _brightness,
    "gaussian_blur": _gaussian_blur,
    "motion_blur": _motion_blur,
    "gaussian_noise": _gaussian_noise,
    "jpeg": _jpeg,
}


def parse_kinds(text: str) -> tuple[str, ...]:
    """``"all"`` or a comma-separated list of kinds (``"fog,rain"``) -> the kinds, in :data:`KINDS` order.

    Raises:
        ValueError: naming an unknown kind and listing the known ones.
    """
    names = [n.strip() for n in text.split(",") if n.strip()]
    if names == [ALL]:
        return tuple(KINDS)
    unknown = [n for n in names if n not in KINDS]
    if unknown or not names:
        raise ValueError(
            f"unknown corruption {', '.join(unknown) or repr(text)}: expected {ALL} or some of {', '.join(KINDS)}"
        )
    return tuple(k for k in KINDS if k in names)


def corruption_seed(file_name: str, kind: str, severity: int) -> int:
    """A 32-bit seed from the frame's file name, the kind and the severity (sha256: the same everywhere)."""
    digest = hashlib.sha256(f"{file_name}|{kind}|{severity}".encode()).digest()
    return int.from_bytes(digest[:4], "little")


def apply(image: np.ndarray, kind: str, severity: int, seed: int) -> np.ndarray:
    """``image`` (H, W, 3) uint8 RGB corrupted by ``kind`` at ``severity`` (1-5), its random parts
    drawn from ``seed`` -> (H, W, 3) uint8."""
    if kind not in KINDS:
        raise ValueError(f"unknown corruption {kind!r}: expected one of {', '.join(KINDS)}")
    if severity not in SEVERITIES:
        raise ValueError(f"severity is one of {SEVERITIES}, got {severity!r}")
    transform = KINDS[kind](severity, *image.shape[:2])
    transform.set_random_seed(seed)
    return transform(image=np.ascontiguousarray(image))["image"]


def corrupt(image: np.ndarray, file_name: str, kind: str, severity: int) -> np.ndarray:
    """The frame ``file_name`` ((H, W, 3) uint8 RGB) as :func:`apply` corrupts it, seeded by
    :func:`corruption_seed`: the same on every run."""
    return apply(image, kind, severity, corruption_seed(file_name, kind, severity))


class FrameCorruption:
    """One kind at one severity, for every frame: ``(image, file_name) -> image`` (:func:`corrupt`)."""

    def __init__(self, kind: str, severity: int) -> None:
        if kind not in KINDS or severity not in SEVERITIES:
            raise ValueError(f"no corruption {kind!r} at severity {severity!r}")
        self.kind, self.severity = kind, severity

    def __call__(self, image: np.ndarray, file_name: str) -> np.ndarray:
        return corrupt(image, file_name, self.kind, self.severity)

    def __repr__(self) -> str:
        return f"FrameCorruption({self.kind!r}, {self.severity})"


class RandomCorruptions:
    """The training policy: with probability ``p`` a frame gets one of ``kinds`` (every kind by
    default) at one severity, both drawn uniformly; ``(image) -> image``, (H, W, 3) uint8.

    Its generator is seeded by ``seed``; DataLoader workers reseed it (:meth:`set_random_seed`).
    """

    def __init__(self, p: float, seed: int = 0, kinds: Sequence[str] | None = None) -> None:
        if not 0.0 <= p <= 1.0:
            raise ValueError(f"corruption_augment is a probability, got {p}")
        self.p = p
        self.kinds = tuple(KINDS) if kinds is None else parse_kinds(",".join(kinds))
        self.set_random_seed(seed)

    def set_random_seed(self, seed: int) -> None:
        self.rng = np.random.default_rng(seed % 2**32)

    def __call__(self, image: np.ndarray) -> np.ndarray:
        if self.p == 0 or self.rng.random() >= self.p:
            return image
        kind = self.kinds[int(self.rng.integers(len(self.kinds)))]
        severity = SEVERITIES[int(self.rng.integers(len(SEVERITIES)))]
        return apply(image, kind, severity, int(self.rng.integers(2**32)))
