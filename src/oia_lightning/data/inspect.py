"""``oia data check`` and ``oia data stats``: validate a BDD-OIA folder and count its labels.

:func:`check` returns a :class:`CheckReport` (what is wrong, per split); :func:`stats` returns a
:class:`StatsReport` (label counts by true index, per split and overall). Both format themselves
as text (``to_text``); the stats also as one JSON object (``to_dict``).
"""

from __future__ import annotations

import os
from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from oia_lightning.data.bdd_oia import (
    DROP_MISSING_IMAGE,
    DatasetError,
    Problem,
    Sample,
    SplitData,
    available_splits,
    image_dir,
    no_label_files_message,
    read_split,
    require_root,
)
from oia_lightning.data.transforms import damage
from oia_lightning.labels import ACTION_KEYS, EXPLANATION_KEYS, NUM_ACTIONS, NUM_EXPLANATIONS

# --- Reading image headers cheaply -----------------------------------------------------

_SOI = b"\xff\xd8"
# Start-of-frame markers carry the image size (C4, C8 and CC are other segments).
_SOF_MARKERS = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}
_HEAD_BYTES = 64 * 1024  # the SOF segment comes after EXIF/APP segments, well inside this
_TAIL_BYTES = 64


def jpeg_size(data: bytes) -> tuple[int, int] | None:
    """(height, width) from a JPEG's start-of-frame segment; None when ``data`` holds none."""
    if data[:2] != _SOI:
        return None
    i = 2
    while i + 4 <= len(data):
        if data[i] != 0xFF:
            return None  # not at a marker: corrupt header
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
        elif marker == 0x01 or 0xD0 <= marker <= 0xD7:  # markers without a length
            i += 2
        elif marker in (0xD9, 0xDA):  # end of image or start of scan before any frame header
            return None
        elif marker in _SOF_MARKERS:
            if i + 9 > len(data):
                return None
            return int.from_bytes(data[i + 5 : i + 7], "big"), int.from_bytes(data[i + 7 : i + 9], "big")
        else:
            i += 2 + int.from_bytes(data[i + 2 : i + 4], "big")
    return None


def _read_ends(path: Path, whole: bool) -> tuple[bytes, bytes, bytes | None]:
    """(head, tail, whole file or None): the start and end of a file, and all of it if asked."""
    if whole:
        data = path.read_bytes()
        return data[:_HEAD_BYTES], data[-_TAIL_BYTES:], data
    with open(path, "rb") as f:
        head = f.read(_HEAD_BYTES)
        f.seek(max(0, os.fstat(f.fileno()).st_size - _TAIL_BYTES))
        return head, f.read(), None


def probe_image(path: Path, decode: bool = True) -> tuple[tuple[int, int] | None, str | None]:
    """``((height, width), None)`` for a readable image, ``(None, why)`` otherwise.

    A JPEG or PNG must end with its end marker (:func:`~oia_lightning.data.transforms.damage`:
    OpenCV may decode a truncated JPEG without an error, the missing part grey). With
    ``decode`` the whole image is then decoded (about 3 ms for a 720p frame), which also
    catches damage inside the file; without it a JPEG's size is read from its frame header.
    """
    try:
        head, tail, data = _read_ends(path, whole=decode)
    except OSError as e:
        return None, f"cannot be read ({e.strerror or e})"
    problem = damage(head, tail)
    if problem is not None:
        return None, problem
    if head[:2] == _SOI:
        hw = None if decode else jpeg_size(head) or jpeg_size(path.read_bytes())
        if hw is not None and min(hw) > 0:
            return hw, None
    if data is None:
        data = path.read_bytes()
    image = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR)
    if image is None:
        return None, "cannot be decoded as an image"
    return (int(image.shape[0]), int(image.shape[1])), None


def _wxh(hw: tuple[int, int]) -> str:
    return f"{hw[1]}x{hw[0]}"


# --- check -----------------------------------------------------------------------------


@dataclass
class SplitCheck:
    """What ``check`` found in one split."""

    split: str
    label_files: list[Path] = field(default_factory=list)
    records: int = 0  # distinct file names in the label files
    samples: int = 0  # usable samples
    dropped: dict[str, int] = field(default_factory=dict)  # reason -> count
    problems: list[Problem] = field(default_factory=list)
    sizes: Counter[tuple[int, int]] = field(default_factory=Counter)  # (height, width) -> images
    unreadable: int = 0
    failure: str | None = None  # why the split could not be read at all

    @property
    def errors(self) -> list[Problem]:
        return [p for p in self.problems if p.severity == "error"]

    @property
    def warnings(self) -> list[Problem]:
        return [p for p in self.problems if p.severity == "warning"]

    @property
    def num_errors(self) -> int:
        return len(self.errors) + (self.failure is not None)


@dataclass
class CheckReport:
    """The result of :func:`check`; ``ok`` means the data can be trained on (warnings allowed)."""

    root: Path
    image_dir: Path
    splits: dict[str, SplitCheck]
    problems: list[Problem] = field(default_factory=list)  # across splits

    @property
    def num_errors(self) -> int:
        return sum(s.num_errors for s in self.splits.values()) + sum(p.severity == "error" for p in self.problems)

    @property
    def num_warnings(self) -> int:
        return sum(len(s.warnings) for s in self.splits.values()) + sum(p.severity == "warning" for p in self.problems)

    @property
    def ok(self) -> bool:
        return self.num_errors == 0

    def first_error(self) -> str | None:
        for s in self.splits.values():
            if s.failure:
                return s.failure
            if s.errors:
                return str(s.errors[0])
        return next((str(p) for p in self.problems if p.severity == "error"), None)

    def to_text(self, limit: int = 10) -> str:
        """A readable report; at most ``limit`` lines of errors and of warnings per split."""
        lines = [f"BDD-OIA check of {self.root} (images in {self.image_dir})", ""]
        for s in self.splits.values():
            lines += _split_lines(s, limit)
        if self.problems:
            lines.append("across splits:")
            lines += _problem_lines(self.problems, limit)
        lines.append("")
        counts = f"{self.num_errors} errors, {self.num_warnings} warnings"
        lines.append(f"OK: {counts}; the data can be trained on." if self.ok else f"FAILED: {counts}.")
        return "\n".join(lines)


def _problem_lines(problems: list[Problem], limit: int) -> list[str]:
    lines = []
    for severity in ("error", "warning"):
        found = [p for p in problems if p.severity == severity]
        lines += [f"  {severity}: {p}" for p in found[:limit]]
        if len(found) > limit:
            lines.append(f"  ... and {len(found) - limit} more {severity}s")
    return lines


def _split_lines(s: SplitCheck, limit: int) -> list[str]:
    files = ", ".join(p.name for p in s.label_files)
    if s.failure:
        return [f"{s.split}: cannot be read ({files})", f"  error: {s.failure}"]
    lines = [f"{s.split}: {s.samples} samples of {s.records} records ({files})"]
    if s.dropped:
        why = ", ".join(f"{reason} {n}" for reason, n in sorted(s.dropped.items()))
        lines.append(f"  dropped {sum(s.dropped.values())}: {why}")
    if s.sizes or s.unreadable:
        shown = ", ".join(f"{_wxh(hw)} ({n})" for hw, n in s.sizes.most_common(3))
        more = f", {len(s.sizes) - 3} other sizes" if len(s.sizes) > 3 else ""
        lines.append(f"  images: {s.sizes.total()} read, {s.unreadable} unreadable; sizes {shown}{more}")
    return lines + _problem_lines(s.problems, limit)


def _check_images(report: SplitCheck, samples: list[Sample], label_file: Path, bar: tqdm, decode: bool) -> None:
    """Probe each image: unreadable ones are errors, unexpected sizes warnings."""
    sizes: dict[Path, tuple[int, int]] = {}
    for sample in samples:
        hw, error = probe_image(sample.image_path, decode)
        bar.update()
        if error:
            report.problems.append(Problem(sample.image_path, "", error))
            report.unreadable += 1
            continue
        sizes[sample.image_path] = hw
        recorded = (sample.height, sample.width)
        if None not in recorded and recorded != hw:
            report.problems.append(
                Problem(
                    sample.image_path, "", f"is {_wxh(hw)} but {label_file.name} records {_wxh(recorded)}", "warning"
                )
            )
    report.sizes = Counter(sizes.values())
    if len(report.sizes) > 1:
        common = report.sizes.most_common(1)[0][0]
        for path, hw in sizes.items():
            if hw != common:
                msg = f"is {_wxh(hw)}, most images of the {report.split} split are {_wxh(common)}"
                report.problems.append(Problem(path, "", msg, "warning"))


def _check_split(
    root: Path, split: str, *, strict: bool, keep_confused: bool, decode: bool, bar: tqdm
) -> tuple[SplitCheck, SplitData | None]:
    report = SplitCheck(split)
    try:
        data = read_split(root, split, keep_confused=keep_confused)
    except DatasetError as e:
        report.failure = str(e)
        return report, None
    report.label_files = data.label_files
    report.records = data.num_records
    report.samples = len(data.samples)
    report.dropped = {reason: len(names) for reason, names in data.dropped.items()}
    # --strict: everything the strict reader would refuse is an error.
    report.problems = [Problem(p.file, p.record, p.message, "error") if strict else p for p in data.problems]
    bar.set_description(split)
    bar.total = (bar.total or 0) + len(data.samples)
    bar.refresh()
    _check_images(report, data.samples, data.label_files[0], bar, decode)
    if not data.samples:
        report.problems.append(Problem(data.label_files[0], "", f"the {split} split has no usable samples"))
    return report, data


def _cross_split_problems(read: dict[str, SplitData]) -> list[Problem]:
    """An image in two splits is a leak between training and evaluation."""
    first: dict[str, str] = {}
    problems = []
    for split, data in read.items():
        for sample in data.samples:
            if sample.file_name in first:
                msg = f"{sample.file_name} is in both the {first[sample.file_name]} and the {split} split"
                problems.append(Problem(data.label_files[0], sample.file_name, msg, "warning"))
            else:
                first[sample.file_name] = split
    return problems


#: The released BDD-OIA's records per split (docs/data.md), which ``check(release=True)`` compares.
RELEASE_SIZES = {"train": 16082, "val": 2270, "test": 4572}
#: With ``release``, the share of a split's records whose image is missing above which it is an
#: error: the release lacks a few images, which the authors' loader drops; more is a broken download.
MAX_MISSING_SHARE = 0.01


def _release_problems(root: Path, report: CheckReport) -> list[Problem]:
    """What ``check(release=True)`` adds: a missing split is an error; a split whose size differs from
    the release's is named (a warning); images missing above ``MAX_MISSING_SHARE`` are an error."""
    problems = []
    for split, size in RELEASE_SIZES.items():
        s = report.splits.get(split)
        if s is None:
            problems.append(Problem(root, "", no_label_files_message(root, split)))
            continue
        if s.failure is None and s.records != size:
            problems.append(
                Problem(root, "", f"the {split} split has {s.records} records, the release {size}", "warning")
            )
        missing = s.dropped.get(DROP_MISSING_IMAGE, 0)
        if s.records and missing / s.records > MAX_MISSING_SHARE:
            names = [p.file.name for p in s.problems if p.message.endswith("is missing")][:5]
            problems.append(
                Problem(
                    root,
                    "",
                    f"{missing} of the {split} split's {s.records} images are missing ({missing / s.records:.1%}, more "
                    f"than the {MAX_MISSING_SHARE:.0%} the release lacks): an incomplete download or extraction? "
                    f"First: {', '.join(names) or 'see the warnings'}",
                )
            )
    return problems


def check(
    root: str | os.PathLike[str],
    *,
    strict: bool = False,
    keep_confused: bool = False,
    decode: bool = True,
    progress: bool = True,
    release: bool = False,
) -> CheckReport:
    """Validate a BDD-OIA folder: labels, label files against each other, and every image.

    Args:
        strict: images missing on disk (and every other reader problem) count as errors.
        keep_confused: check as if confused samples were kept.
        decode: decode every image fully; False reads only JPEG headers and end markers.
        progress: show a progress bar on stderr (only when stderr is a terminal).
        release: check it as the released BDD-OIA (what ``make paper`` trains on): every split
            required, each split's size against the release's, missing images above
            ``MAX_MISSING_SHARE`` of a split an error.

    Raises:
        DatasetError: the root is missing or holds no label files at all.
    """
    root = require_root(root)
    splits = available_splits(root)
    if not splits:
        raise DatasetError(no_label_files_message(root))
    report = CheckReport(root, image_dir(root), {})
    read: dict[str, SplitData] = {}
    with tqdm(unit="img", disable=None if progress else True, leave=False) as bar:
        for split in splits:
            report.splits[split], data = _check_split(
                root, split, strict=strict, keep_confused=keep_confused, decode=decode, bar=bar
            )
            if data is not None:
                read[split] = data
    report.problems = _cross_split_problems(read) + (_release_problems(root, report) if release else [])
    return report


# --- stats -----------------------------------------------------------------------------


@dataclass
class LabelStats:
    """Label counts of a set of samples, by true index (``labels.ACTIONS`` / ``EXPLANATIONS``)."""

    samples: int = 0
    actions: list[int] = field(default_factory=lambda: [0] * NUM_ACTIONS)
    explanations: list[int] = field(default_factory=lambda: [0] * NUM_EXPLANATIONS)
    no_action: int = 0  # samples with an all-zero action vector

    @classmethod
    def of(cls, samples: Iterable[Sample]) -> LabelStats:
        stats = cls()
        for s in samples:
            stats.samples += 1
            stats.actions = [c + v for c, v in zip(stats.actions, s.actions, strict=True)]
            stats.explanations = [c + v for c, v in zip(stats.explanations, s.explanations, strict=True)]
            stats.no_action += not any(s.actions)
        return stats

    def __add__(self, other: LabelStats) -> LabelStats:
        return LabelStats(
            self.samples + other.samples,
            [a + b for a, b in zip(self.actions, other.actions, strict=True)],
            [a + b for a, b in zip(self.explanations, other.explanations, strict=True)],
            self.no_action + other.no_action,
        )

    @property
    def action_cardinality(self) -> float:
        """Mean number of positive actions per sample."""
        return sum(self.actions) / self.samples if self.samples else 0.0

    @property
    def explanation_cardinality(self) -> float:
        """Mean number of positive explanations per sample."""
        return sum(self.explanations) / self.samples if self.samples else 0.0

    def to_dict(self) -> dict:
        return {
            "samples": self.samples,
            "actions": dict(zip(ACTION_KEYS, self.actions, strict=True)),
            "explanations": dict(zip(EXPLANATION_KEYS, self.explanations, strict=True)),
            "no_action": self.no_action,
            "action_cardinality": self.action_cardinality,
            "explanation_cardinality": self.explanation_cardinality,
        }


@dataclass
class StatsReport:
    """The result of :func:`stats`: counts per split (samples as read: dropped ones excluded)."""

    root: Path
    splits: dict[str, LabelStats]
    dropped: dict[str, dict[str, int]] = field(default_factory=dict)  # split -> reason -> count

    @property
    def overall(self) -> LabelStats:
        return sum(self.splits.values(), LabelStats())

    def to_dict(self) -> dict:
        """``{"splits": {split: {...}}, "overall": {...}}`` (see :meth:`LabelStats.to_dict`)."""
        return {"splits": {k: v.to_dict() for k, v in self.splits.items()}, "overall": self.overall.to_dict()}

    def to_text(self) -> str:
        columns = {**self.splits, "total": self.overall}
        head = "".join(f"{name:>9}" for name in columns)
        width = 4 + 26

        def row(label: str, values: Iterable[object]) -> str:
            return f"{label:<{width}}" + "".join(f"{v:>9}" for v in values)

        lines = [f"BDD-OIA label statistics of {self.root}", "", f"{'':<{width}}{head}"]
        lines.append(row("samples", (s.samples for s in columns.values())))
        for split, reasons in self.dropped.items():
            if reasons:
                lines.append(f"  ({split}: dropped " + ", ".join(f"{r} {n}" for r, n in sorted(reasons.items())) + ")")
        lines.append(row("no positive action", (s.no_action for s in columns.values())))
        lines.append(row("actions per sample", (f"{s.action_cardinality:.3f}" for s in columns.values())))
        lines.append(row("explanations per sample", (f"{s.explanation_cardinality:.3f}" for s in columns.values())))
        tables = (("actions", ACTION_KEYS), ("explanations", EXPLANATION_KEYS))
        for attr, keys in tables:
            lines += ["", f"{'idx':>3} {attr:<26}{head}"]
            for i, key in enumerate(keys):
                lines.append(f"{i:>3} {key:<26}" + "".join(f"{getattr(s, attr)[i]:>9}" for s in columns.values()))
        return "\n".join(lines)


def stats(root: str | os.PathLike[str], *, keep_confused: bool = False) -> StatsReport:
    """Count every action and explanation per split (by true index) and overall.

    Raises:
        DatasetError: the root is missing, holds no label files, or a label file is malformed.
    """
    root = require_root(root)
    splits = available_splits(root)
    if not splits:
        raise DatasetError(no_label_files_message(root))
    report = StatsReport(root, {})
    for split in splits:
        data = read_split(root, split, keep_confused=keep_confused)
        report.splits[split] = LabelStats.of(data.samples)
        report.dropped[split] = {reason: len(names) for reason, names in data.dropped.items()}
    return report
