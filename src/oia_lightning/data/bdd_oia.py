"""The one reader of BDD-OIA's released label files, with every quirk of the release.

Two formats are read (see ``docs/BDD-OIA-FACTS.md`` section 1):

* the release's pair per split, ``{split}_25k_images_actions.json`` (COCO-like: ``images``
  joined to ``annotations`` by ``id``; ``category`` holds 4 bits ``[F, S, L, R]`` or 5 with a
  trailing *confuse* bit) and ``{split}_25k_images_reasons.json`` (a list joined by
  ``file_name``, in another order);
* ``gt_4a_21r_{split}.json``: one object keyed by image stem, ``{"actions": [...], "reason": [...]}``.

Label files sit at the root or in ``root/data``; images are in ``root/data`` when it exists,
else in the root. Reading never decodes an image: the image folder is listed once.

Records that cannot be used are left out and counted in ``SplitData.dropped``; what is wrong
with the files is described in ``SplitData.problems`` (``oia data check`` prints them).
With ``strict=True`` any problem raises :class:`DatasetError` instead.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from oia_lightning.errors import DatasetError
from oia_lightning.labels import NUM_ACTIONS, NUM_EXPLANATIONS

SPLITS: tuple[str, ...] = ("train", "val", "test")  # the release's
# Beyond the release, in the same format (``oia data synth`` writes them): the sealed test split,
# scenes no one trains or tunes on, read only by the final tables of a finished piece of work; and
# the counterfactual copies of each test split's scenes (``<split>_edits``).
SEALED_SPLIT = "sealed"
TEST_SPLITS: tuple[str, ...] = ("test", SEALED_SPLIT)
EDITS_SUFFIX = "_edits"


def edits_split(split: str) -> str:
    """The split holding the counterfactual copies of the test split ``split``: ``test_edits``."""
    return f"{split}{EDITS_SUFFIX}"


ALL_SPLITS: tuple[str, ...] = SPLITS + (SEALED_SPLIT,) + tuple(edits_split(s) for s in TEST_SPLITS)
# What one iterates on: the release's splits and the test split's counterfactual copies (the
# sealed split and its copies are read only when asked for by name).
DEV_SPLITS: tuple[str, ...] = SPLITS + (edits_split("test"),)

ACTIONS_FILE = "{split}_25k_images_actions.json"
REASONS_FILE = "{split}_25k_images_reasons.json"
GT_FILE = "gt_4a_21r_{split}.json"
IMAGE_SUFFIX = ".jpg"

# Why a record is left out (the keys of ``SplitData.dropped``).
DROP_CONFUSE = "confuse"
DROP_MISSING_IMAGE = "missing image"
DROP_NO_EXPLANATION = "no explanation"  # in the actions file only
DROP_NO_ACTIONS = "no actions"  # in the reasons file only
DROP_BAD_LABEL = "bad label"
DROP_DUPLICATE = "duplicate"

Severity = Literal["error", "warning"]


@dataclass(frozen=True)
class Sample:
    """One labelled frame.

    ``actions`` has ``NUM_ACTIONS`` (4) ints in ``labels.ACTIONS`` order, the confuse bit
    removed; ``explanations`` has ``NUM_EXPLANATIONS`` (21) ints in ``labels.EXPLANATIONS`` order.
    """

    file_name: str
    image_path: Path
    actions: tuple[int, ...]
    explanations: tuple[int, ...]
    confuse: bool = False
    width: int | None = None  # as recorded in the label file, if it records it
    height: int | None = None


@dataclass(frozen=True)
class Problem:
    """Something wrong in the files: ``file`` and ``record`` say where, ``message`` what."""

    file: Path
    record: str
    message: str
    severity: Severity = "error"

    def __str__(self) -> str:
        where = f"{self.file}: {self.record}" if self.record else str(self.file)
        return f"{where}: {self.message}"


@dataclass(frozen=True)
class LabelFiles:
    """The label files of one split: the actions/reasons pair, or one ``gt_4a_21r`` file."""

    split: str
    actions: Path | None = None
    reasons: Path | None = None
    gt: Path | None = None

    @property
    def paths(self) -> list[Path]:
        return [p for p in (self.actions, self.reasons, self.gt) if p is not None]


@dataclass
class SplitData:
    """The usable samples of one split, and what was left out and why."""

    split: str
    samples: list[Sample]
    dropped: dict[str, list[str]]  # reason (DROP_*) -> file names dropped for it
    label_files: list[Path]
    image_dir: Path
    problems: list[Problem] = field(default_factory=list)
    num_records: int = 0  # distinct file names found in the label files

    @property
    def num_dropped(self) -> int:
        return sum(len(names) for names in self.dropped.values())

    @property
    def errors(self) -> list[Problem]:
        return [p for p in self.problems if p.severity == "error"]


# --- Where the files are ---------------------------------------------------------------


def _hint(root: Path) -> str:
    return f"Run `oia data check --root {root}` for details, or `oia data synth --out {root}` to make synthetic scenes."


def no_label_files_message(root: str | os.PathLike[str], split: str | None = None) -> str:
    """The one-line message for a root (or split) without label files."""
    root = Path(root)
    s = split or "train"
    expected = f"{ACTIONS_FILE.format(split=s)} and {REASONS_FILE.format(split=s)} (or {GT_FILE.format(split=s)})"
    if split is None:
        return (
            f"No BDD-OIA label files in {root}: expected {expected}, and the same for val and test, "
            f"at the root or in data/. {_hint(root)}"
        )
    return (
        f"No BDD-OIA label files for the {split} split in {root}: expected {expected} "
        f"at the root or in data/. {_hint(root)}"
    )


def require_root(root: str | os.PathLike[str]) -> Path:
    """``root`` as a Path; a DatasetError when it is not an existing folder."""
    path = Path(root).expanduser()
    if not path.is_dir():
        what = "is not a folder" if path.exists() else "does not exist"
        raise DatasetError(f"Dataset root {path} {what}: expected a folder holding BDD-OIA label files. {_hint(path)}")
    return path


def _label_dirs(root: Path) -> list[Path]:
    return [root, root / "data"]


def _locate(root: Path, split: str) -> tuple[LabelFiles | None, Path | None]:
    """The split's label files, and a lone half of an actions/reasons pair if one was seen."""
    half = None
    for folder in _label_dirs(root):
        actions = folder / ACTIONS_FILE.format(split=split)
        reasons = folder / REASONS_FILE.format(split=split)
        if actions.is_file() and reasons.is_file():
            return LabelFiles(split, actions=actions, reasons=reasons), None
        if half is None and (actions.is_file() or reasons.is_file()):
            half = actions if actions.is_file() else reasons
        gt = folder / GT_FILE.format(split=split)
        if gt.is_file():
            return LabelFiles(split, gt=gt), None
    return None, half


def find_label_files(root: str | os.PathLike[str], split: str) -> LabelFiles | None:
    """The label files of ``split`` under ``root`` (or ``root/data``); None when there are none.

    Raises DatasetError when only one file of an actions/reasons pair exists.
    """
    if split not in ALL_SPLITS:
        raise DatasetError(f"Unknown split {split!r}: expected one of {', '.join(ALL_SPLITS)}.")
    found, half = _locate(Path(root), split)
    if found is None and half is not None:
        other = REASONS_FILE if half.name.endswith("actions.json") else ACTIONS_FILE
        raise DatasetError(f"{half}: found, but its partner {other.format(split=split)} is not next to it.")
    return found


def image_dir(root: str | os.PathLike[str]) -> Path:
    """Where the images are: ``root/data`` when it exists, else ``root``."""
    root = Path(root)
    return root / "data" if (root / "data").is_dir() else root


def available_splits(root: str | os.PathLike[str], splits: Sequence[str] = SPLITS) -> list[str]:
    """Those of ``splits`` (the release's three unless given) with label files under ``root`` (a
    lone half of a pair counts: it is reported)."""
    root = require_root(root)
    return [s for s in splits if any(_locate(root, s))]


# --- Parsing ---------------------------------------------------------------------------


@dataclass
class _Labels:
    """What one label file says about one image, and where it says it."""

    record: str
    actions: tuple[int, ...] | None = None  # 4 bits, confuse removed
    confuse: bool = False
    explanations: tuple[int, ...] | None = None
    width: int | None = None
    height: int | None = None


@dataclass
class _Parsed:
    path: Path
    labels: dict[str, _Labels] = field(default_factory=dict)
    bad: set[str] = field(default_factory=set)  # names whose record is unusable (already reported)
    duplicates: list[str] = field(default_factory=list)


def load_json(path: Path, object_pairs_hook: Any = None) -> Any:
    """The JSON in ``path``; a DatasetError naming the file (and line) when it cannot be read."""
    try:
        text = path.read_bytes().decode("utf-8")
        return json.loads(text, object_pairs_hook=object_pairs_hook)
    except json.JSONDecodeError as e:
        raise DatasetError(f"{path}: not valid JSON: {e.msg} (line {e.lineno}, column {e.colno}).") from None
    except UnicodeDecodeError:
        raise DatasetError(f"{path}: not valid JSON: not UTF-8 text.") from None
    except OSError as e:
        raise DatasetError(f"{path}: cannot be read: {e.strerror or e}.") from None


def _vector_error(name: str, value: Any, lengths: tuple[int, ...]) -> str | None:
    """Why ``value`` is not a 0/1 list of one of ``lengths``; None when it is."""
    expected = " or ".join(str(n) for n in lengths)
    if not isinstance(value, list):
        return f"{name} is {type(value).__name__}, expected a list of {expected} zeros and ones"
    if len(value) not in lengths:
        return f"{name} has {len(value)} values, expected {expected}"
    for i, v in enumerate(value):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or v not in (0, 1):
            return f"{name}[{i}] is {json.dumps(v)}, expected 0 or 1"
    return None


def _int_or_none(value: Any) -> int | None:
    return value if isinstance(value, int) and not isinstance(value, bool) and value > 0 else None


def _add(parsed: _Parsed, name: str, labels: _Labels, problems: list[Problem]) -> None:
    """Keep the first record of a file name; later ones are duplicates."""
    if name in parsed.labels or name in parsed.bad:
        first = parsed.labels[name].record if name in parsed.labels else "an earlier record"
        problems.append(Problem(parsed.path, labels.record, f"duplicate file name {name} (first at {first})"))
        parsed.duplicates.append(name)
        return
    parsed.labels[name] = labels


def _bad(parsed: _Parsed, name: str | None, record: str, message: str, problems: list[Problem]) -> None:
    problems.append(Problem(parsed.path, record, message))
    if name is not None and name not in parsed.labels:
        parsed.bad.add(name)


def _split_actions(bits: list[Any]) -> tuple[tuple[int, ...], bool]:
    """``[F, S, L, R]`` or ``[F, S, L, R, confuse]`` -> (4 bits, confuse)."""
    return tuple(int(b) for b in bits[:NUM_ACTIONS]), len(bits) > NUM_ACTIONS and bool(bits[NUM_ACTIONS])


_ACTION_LENGTHS = (NUM_ACTIONS, NUM_ACTIONS + 1)


def _parse_actions(path: Path, problems: list[Problem]) -> _Parsed:
    """The COCO-like actions file: ``images`` joined to ``annotations`` by ``id``."""
    data = load_json(path)
    if not (isinstance(data, dict) and all(isinstance(data.get(k), list) for k in ("images", "annotations"))):
        raise DatasetError(f"{path}: expected a COCO-like object with 'images' and 'annotations' lists.")
    parsed = _Parsed(path)

    by_id: dict[Any, tuple[int, Any]] = {}  # annotation id -> (position, category)
    for j, ann in enumerate(data["annotations"]):
        # The release pairs an annotation with the image of the same ``id``; a COCO-style
        # ``image_id``, where present, is the more specific join key.
        key = ann.get("image_id", ann.get("id")) if isinstance(ann, dict) else None
        if key is None or "category" not in ann:
            problems.append(Problem(path, f"annotations[{j}]", "expected an object with 'id' and 'category'"))
        elif key in by_id:
            problems.append(
                Problem(path, f"annotations[{j}] (id {key})", f"duplicate id (first at annotations[{by_id[key][0]}])")
            )
        else:
            by_id[key] = (j, ann["category"])

    used: set[Any] = set()
    for i, img in enumerate(data["images"]):
        name = img.get("file_name") if isinstance(img, dict) else None
        if not isinstance(name, str) or "id" not in img:
            _bad(parsed, None, f"images[{i}]", "expected an object with 'file_name' and 'id'", problems)
            continue
        record = f"images[{i}] (id {img['id']}, {name})"
        if img["id"] not in by_id:
            _bad(parsed, name, record, "no annotation with this id", problems)
            continue
        j, category = by_id[img["id"]]
        used.add(img["id"])
        record = f"{record} / annotations[{j}]"
        error = _vector_error("category", category, _ACTION_LENGTHS)
        if error:
            _bad(parsed, name, record, error, problems)
            continue
        actions, confuse = _split_actions(category)
        width, height = _int_or_none(img.get("width")), _int_or_none(img.get("height"))
        labels = _Labels(record, actions, confuse, width=width, height=height)
        _add(parsed, name, labels, problems)

    for key, (j, _) in by_id.items():
        if key not in used:
            problems.append(Problem(path, f"annotations[{j}] (id {key})", "no image with this id", "warning"))
    return parsed


def _parse_reasons(path: Path, problems: list[Problem]) -> _Parsed:
    """The reasons file: a list of ``{"file_name", "reason"}`` records."""
    data = load_json(path)
    if not isinstance(data, list):
        raise DatasetError(f"{path}: expected a list of {{'file_name', 'reason'}} records.")
    parsed = _Parsed(path)
    for i, rec in enumerate(data):
        name = rec.get("file_name") if isinstance(rec, dict) else None
        if not isinstance(name, str) or "reason" not in rec:
            _bad(parsed, None, f"[{i}]", "expected an object with 'file_name' and 'reason'", problems)
            continue
        record = f"[{i}] ({name})"
        error = _vector_error("reason", rec["reason"], (NUM_EXPLANATIONS,))
        if error:
            _bad(parsed, name, record, error, problems)
            continue
        _add(parsed, name, _Labels(record, explanations=tuple(int(v) for v in rec["reason"])), problems)
    return parsed


def _gt_name(stem: str) -> str:
    """The image file of a ``gt_4a_21r`` key: ``<stem>.jpg`` (a key that is already a name stays)."""
    return stem if stem.lower().endswith((".jpg", ".jpeg")) else stem + IMAGE_SUFFIX


def _parse_gt(path: Path, problems: list[Problem]) -> _Parsed:
    """``gt_4a_21r_{split}.json``: ``{stem: {"actions": [...], "reason": [...]}}``."""
    repeated: list[str] = []

    def keep_first(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
        # json.loads would silently keep the last of two equal keys: a duplicate image name.
        out: dict[str, Any] = {}
        for key, value in pairs:
            if key in out:
                repeated.append(key)
            else:
                out[key] = value
        return out

    data = load_json(path, object_pairs_hook=keep_first)
    if not isinstance(data, dict):
        raise DatasetError(f"{path}: expected an object keyed by image name.")
    parsed = _Parsed(path)
    for stem in (k for k in repeated if k in data):
        problems.append(Problem(path, f"[{json.dumps(stem)}]", f"duplicate image name {stem} (the first is kept)"))
        parsed.duplicates.append(_gt_name(stem))
    for stem, rec in data.items():
        name = _gt_name(stem)
        record = f"[{json.dumps(stem)}]"
        if not isinstance(rec, dict) or "actions" not in rec or not ({"reason", "reasons"} & rec.keys()):
            _bad(parsed, name, record, "expected an object with 'actions' and 'reason'", problems)
            continue
        reason = rec.get("reason", rec.get("reasons"))
        error = _vector_error("actions", rec["actions"], _ACTION_LENGTHS) or _vector_error(
            "reason", reason, (NUM_EXPLANATIONS,)
        )
        if error:
            _bad(parsed, name, record, error, problems)
            continue
        actions, confuse = _split_actions(rec["actions"])
        _add(parsed, name, _Labels(record, actions, confuse, tuple(int(v) for v in reason)), problems)
    return parsed


def list_image_names(folder: Path) -> set[str]:
    """The names of the files in ``folder``, listed once (no per-file stat)."""
    try:
        with os.scandir(folder) as entries:
            return {e.name for e in entries if not e.is_dir()}
    except OSError:
        return set()


# --- Joining ---------------------------------------------------------------------------


def _join(
    split: str, actions: _Parsed, reasons: _Parsed, images: Path, keep_confused: bool, problems: list[Problem]
) -> SplitData:
    """Pair the two label sources by file name and keep the records that can be used."""
    on_disk = list_image_names(images)
    dropped: dict[str, list[str]] = {}
    samples: list[Sample] = []
    bad = actions.bad | reasons.bad
    names = sorted(actions.labels.keys() | reasons.labels.keys() | bad)
    for name in names:
        a, r = actions.labels.get(name), reasons.labels.get(name)
        if name in bad:
            reason = DROP_BAD_LABEL
        elif r is None or r.explanations is None:
            reason = DROP_NO_EXPLANATION
            problems.append(Problem(actions.path, a.record, f"no record for {name} in {reasons.path.name}"))
        elif a is None or a.actions is None:
            reason = DROP_NO_ACTIONS
            problems.append(Problem(reasons.path, r.record, f"no record for {name} in {actions.path.name}"))
        elif a.confuse and not keep_confused:
            reason = DROP_CONFUSE
        elif name not in on_disk:
            reason = DROP_MISSING_IMAGE
            problems.append(Problem(images / name, "", f"image listed in {actions.path.name} is missing", "warning"))
        else:
            samples.append(
                Sample(name, images / name, a.actions, r.explanations, a.confuse, width=a.width, height=a.height)
            )
            continue
        dropped.setdefault(reason, []).append(name)
    for parsed in {id(actions): actions, id(reasons): reasons}.values():
        if parsed.duplicates:
            dropped.setdefault(DROP_DUPLICATE, []).extend(parsed.duplicates)
    label_files = sorted({actions.path, reasons.path})
    return SplitData(split, samples, dropped, label_files, images, problems, num_records=len(names))


def read_split(
    root: str | os.PathLike[str], split: str, *, keep_confused: bool = False, strict: bool = False
) -> SplitData:
    """Read the labels of one split.

    Args:
        root: the dataset folder (label files at its top or in ``data/``).
        split: one of ``SPLITS``.
        keep_confused: keep samples whose confuse bit is set (the authors drop them).
        strict: raise on any problem (missing image, bad label vector, record in one file only,
            duplicate) instead of dropping the record and reporting it in ``problems``.

    Raises:
        DatasetError: missing root, no label files, malformed JSON, or (strict) any problem.
    """
    root = require_root(root)
    files = find_label_files(root, split)
    if files is None:
        if not available_splits(root):
            raise DatasetError(no_label_files_message(root))
        raise DatasetError(no_label_files_message(root, split))
    problems: list[Problem] = []
    if files.gt is not None:
        actions = reasons = _parse_gt(files.gt, problems)
    else:
        actions = _parse_actions(files.actions, problems)
        reasons = _parse_reasons(files.reasons, problems)
    data = _join(split, actions, reasons, image_dir(root), keep_confused, problems)
    if strict and problems:
        more = f" (and {len(problems) - 1} more problems)" if len(problems) > 1 else ""
        raise DatasetError(f"{problems[0]}{more}.")
    return data
