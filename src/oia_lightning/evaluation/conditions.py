"""Where the model fails: the test metrics per driving condition (weather, scene, time of day).

BDD100K's detection labels record each frame's conditions (``labels/det_20/det_<split>.json``: a
frame's ``attributes`` ``weather``, ``scene``, ``timeofday``); BDD-OIA's frames are BDD100K's, so
they join by file name, and ``oia data synth`` writes the same attributes for what it draws. At
``oia test`` :class:`ConditionScores` reads them for the test split's frames (from the data root's
``labels/det_20``, or ``--conditions PATH``: another root or one such file) and logs, for each
attribute value present, ``test/condition/<attribute>_<value>/{action_mf1, explanation_mf1,
frames}`` (the value lower-cased, spaces and ``/`` as ``_``: ``timeofday_dawn_dusk``), and
``test/condition/unlabelled_frames``: the test frames no label file gives conditions for, counted,
never guessed. The decisions are the model's own; sums are reduced over DDP ranks.
"""

from __future__ import annotations

import re
from pathlib import Path

import torch
from lightning.pytorch import LightningModule, Trainer
from lightning.pytorch.utilities import rank_zero_info

from oia_lightning.data.bdd_oia import DatasetError, load_json
from oia_lightning.data.datamodule import test_split_of
from oia_lightning.evaluation.evaluator import TestEvaluator
from oia_lightning.labels import NUM_ACTIONS, NUM_EXPLANATIONS
from oia_lightning.metrics import MultilabelF1Scores

PREFIX = "test/condition/"
ATTRIBUTES = ("weather", "scene", "timeofday")
DET_FILE = "labels/det_20/det_{split}.json"


def group_name(attribute: str, value: str) -> str:
    """``timeofday_dawn_dusk`` for ("timeofday", "dawn/dusk")."""
    return f"{attribute}_{re.sub(r'[^a-z0-9]+', '_', value.lower()).strip('_')}"


def read_conditions(source: Path, split: str) -> dict[str, dict[str, str]]:
    """File name -> {attribute: value} of the frames a BDD100K detection label file lists with
    attributes (``source``: such a file, or a data root whose ``labels/det_20`` holds the split's;
    a root's train and val files too, since BDD-OIA's frames come from all of BDD100K's splits)."""
    files = (
        [source]
        if source.is_file()
        else [source / DET_FILE.format(split=s) for s in dict.fromkeys((split, "train", "val"))]
    )
    out: dict[str, dict[str, str]] = {}
    for path in files:
        if not path.is_file():
            continue
        frames = load_json(path)
        if not isinstance(frames, list):
            raise DatasetError(f"{path}: expected a list of frames, got {type(frames).__name__}")
        for frame in frames:
            attributes = frame.get("attributes") if isinstance(frame, dict) else None
            if isinstance(attributes, dict) and "name" in frame:
                kept = {a: str(attributes[a]) for a in ATTRIBUTES if attributes.get(a) not in (None, "", "undefined")}
                if kept:
                    out.setdefault(str(frame["name"]), kept)
    return out


class ConditionScores(TestEvaluator):
    """At ``oia test``: the metrics per condition of the module docstring, when the test frames have any."""

    def __init__(self, source: str | None = None) -> None:
        self.source = source

    def on_test_start(self, trainer: Trainer, pl_module: LightningModule) -> None:
        self.conditions: dict[str, dict[str, str]] = {}
        dm = trainer.datamodule
        root = getattr(dm, "root", None)
        source = Path(self.source) if self.source else (Path(root) if root is not None else None)
        if source is None or not hasattr(dm, "split_data"):
            return
        split = test_split_of(dm)
        names = {s.file_name for s in dm.split_data(split).samples}
        conditions = {n: c for n, c in read_conditions(source, split).items() if n in names}
        if not conditions:
            rank_zero_info(f"No per-condition scores: no frame of the {split} split has conditions in {source}.")
            return
        self.conditions = conditions
        groups = sorted({group_name(a, v) for c in conditions.values() for a, v in c.items()})
        device = pl_module.device
        self.scores = {
            g: (MultilabelF1Scores(NUM_ACTIONS).to(device), MultilabelF1Scores(NUM_EXPLANATIONS).to(device))
            for g in groups
        }
        self.frames = torch.zeros(len(groups) + 1, dtype=torch.float64, device=device)  # per group, and unlabelled
        self.groups = groups

    @torch.no_grad()
    def on_test_batch_end(self, trainer, pl_module, outputs, batch, batch_idx, dataloader_idx=0) -> None:
        if not self.conditions or not self.scored(outputs):
            return
        actions = pl_module.action_decision_logits(outputs)
        explanations = pl_module.explanation_decision_logits(outputs)
        kept = self.kept(batch, len(batch["file_name"])).tolist()
        for i, name in enumerate(batch["file_name"]):
            if not kept[i]:
                continue
            frame = self.conditions.get(name)
            if frame is None:
                self.frames[-1] += 1
                continue
            for attribute, value in frame.items():
                g = group_name(attribute, value)
                action_f1, explanation_f1 = self.scores[g]
                action_f1.update(actions[i : i + 1], batch["actions"][i : i + 1])
                explanation_f1.update(explanations[i : i + 1], batch["explanations"][i : i + 1])
                self.frames[self.groups.index(g)] += 1

    def on_test_epoch_end(self, trainer: Trainer, pl_module: LightningModule) -> None:
        if not self.conditions:
            return
        frames = self.summed(trainer, self.frames)
        values = {f"{PREFIX}unlabelled_frames": float(frames[-1])}
        for n, g in enumerate(self.groups):
            action_f1, explanation_f1 = self.scores[g]  # torchmetrics reduces their states over ranks
            values[f"{PREFIX}{g}/frames"] = float(frames[n])
            if frames[n] > 0:
                values[f"{PREFIX}{g}/action_mf1"] = float(action_f1.compute()["mf1"])
                values[f"{PREFIX}{g}/explanation_mf1"] = float(explanation_f1.compute()["mf1"])
        pl_module.log_dict(values, sync_dist=False)
