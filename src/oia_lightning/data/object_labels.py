"""Oracle objects' boxes: the detection labels of a data root, by file name.

``FasterRCNNBackbone(objects: labels, object_labels: ROOT)`` takes each frame's objects from its
box labels instead of the detector's detections; :class:`OracleObjects` reads them (the detector
stage's reader, :mod:`oia_lightning.data.detection_labels`) and serves them by file name, scaled to the
input image. ``oia ablations`` reads them too, to count the frames that have labels.
"""

from __future__ import annotations

import hashlib
import sys
from collections.abc import Sequence
from pathlib import Path

import torch
from torch import Tensor

from oia_lightning.data.bdd_oia import ALL_SPLITS
from oia_lightning.data.detection_labels import find_image_dir, find_label_file, read_detection_labels
from oia_lightning.errors import DatasetError


class OracleObjects:
    """Box labels by file name, for :class:`~oia_lightning.models.backbones.FasterRCNNBackbone` ``objects: labels``.

    Reads every ``labels/det_20/det_{split}.json`` under a data root (or one JSON file) with the
    detector stage's reader (both class-name sets, boxes clipped to the image, unknown categories
    dropped). ``lookup`` gives each image's boxes scaled to its input size, largest first.
    """

    @staticmethod
    def label_files(source: str) -> list[tuple[Path, Path]]:
        """The detection label files ``source`` names, each with the data root it belongs to
        (a data root's ``labels/det_20/det_{split}.json``, or one such file); empty when none."""
        path = Path(source).expanduser()
        if path.is_file():
            return [(path, path.parent.parent.parent if path.parent.name == "det_20" else path.parent)]
        if path.is_dir():
            return [(f, path) for f in (find_label_file(path, s) for s in ALL_SPLITS) if f is not None]
        return []

    def __init__(self, source: str) -> None:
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
                order = ((boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])).argsort(
                    descending=True, stable=True
                )
                self.frames[f.name] = (
                    (f.height, f.width),
                    boxes[order],
                    torch.tensor(f.classes, dtype=torch.long)[order],
                )
        self.digest = h.hexdigest()
        self.source = str(source)
        self._missing: set[str] = set()

    def lookup(
        self, file_names: Sequence[str], image_sizes: Sequence[tuple[int, int]], limit: int, device
    ) -> tuple[list[Tensor], list[Tensor]]:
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


def box_label_coverage(label_root: Path, data_root: Path | None = None) -> tuple[int, int]:
    """(frames of ``data_root``'s splits with box labels under ``label_root``, frames in all).

    The box labels are BDD100K's ``labels/det_20/det_{split}.json`` layout (as ``oia data synth``
    writes it), or one such JSON file, read as the oracle rows read them (:class:`OracleObjects`);
    frames are matched by file name. Malformed label files are reported as the oracle run would."""
    from oia_lightning.data.bdd_oia import available_splits, read_split

    data_root = label_root if data_root is None else data_root
    names = set(OracleObjects(str(label_root)).frames) if OracleObjects.label_files(str(label_root)) else set()
    frames = [s.file_name for split in available_splits(data_root) for s in read_split(data_root, split).samples]
    return sum(n in names for n in frames), len(frames)
