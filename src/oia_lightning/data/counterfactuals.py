"""The counterfactual scenes' side file: which edited frame is a copy of which frame, and how edited.

``oia data synth`` writes, beside the edited copies of a test split's scenes (the split
``<split>_edits``, in the release's format, relabelled by the label rules), the list
``labels/edits/edits_<split>_edits.json``::

    [{"name": "3f9a1c2e-0b7d44a1-remove_cause.jpg", "original": "3f9a1c2e-0b7d44a1.jpg",
      "edit": "remove_cause"}, ...]

``original`` is a frame of the test split the copy was made from, ``edit`` one of the edit kinds
(``oia_lightning.data.synthetic.edits``). BDD-OIA has no such file. :func:`read_edits` reads it back;
a malformed record raises :class:`~oia_lightning.data.bdd_oia.DatasetError` naming the file and record.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from oia_lightning.data.bdd_oia import DatasetError, load_json

EDITS_FILE = "labels/edits/edits_{split}.json"


def edits_path(root: str | os.PathLike[str], split: str) -> Path:
    """Where the list of the edited frames of the split ``split`` (``test_edits``) is under ``root``."""
    return Path(root) / EDITS_FILE.format(split=split)


@dataclass(frozen=True)
class Edit:
    """One edited frame: its file name, the file name of the frame it copies, the kind of edit."""

    name: str
    original: str
    kind: str


def read_edits(root: str | os.PathLike[str], split: str) -> list[Edit]:
    """The edited frames of ``split`` (an ``<split>_edits`` split) under ``root``, in file order."""
    path = edits_path(root, split)
    if not path.is_file():
        raise DatasetError(
            f"{path}: no list of counterfactual scenes (`oia data synth` writes one for the synthetic scenes)."
        )
    records = load_json(path)
    if not isinstance(records, list):
        raise DatasetError(f"{path}: expected a JSON list of edited frames, got {type(records).__name__}.")
    edits = []
    for i, record in enumerate(records):
        if not isinstance(record, dict) or not all(
            isinstance(record.get(k), str) for k in ("name", "original", "edit")
        ):
            raise DatasetError(f'{path}: record {i} is not {{"name", "original", "edit"}} strings: {record!r}')
        edits.append(Edit(record["name"], record["original"], record["edit"]))
    return edits
