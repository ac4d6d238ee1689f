"""Explanations a person and a program can read: thresholds, sentences, one JSON record per image.

* :class:`Thresholds`: the per-label probability cut that turns probabilities into decisions
  (0.5 everywhere by default, the test metrics' threshold; or values tuned on val, from a file).
* :func:`explanation_text`: a plain sentence from predicted action and explanation keys, grouped
  by action, e.g. "Stop or slow down: the traffic light is red; a pedestrian is in the way.
  Turn left is not possible: solid line on the left."
* :func:`prediction_record`: one image's prediction (a
  :class:`~oia_lightning.models.prediction.PredictionRow` of ``OIAModule.predict_step``) as the
  JSON object ``oia predict`` writes (schema in the function's docstring).
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import torch

from oia_lightning.labels import ACTION_KEYS, ACTIONS, EXPLANATION_KEYS, EXPLANATIONS, GROUP_HEADINGS, Group, keys_of
from oia_lightning.models.prediction import PredictionRow

DEFAULT_THRESHOLD = 0.5  # sigmoid(logit) > 0.5, as the metrics decide
CELLS = 3  # scene cells listed per explanation
#: One colour per explanation shown with its evidence (renders, the page, the annotated video), in order.
EVIDENCE_COLOURS = ("#1e88e5", "#8e24aa", "#00897b", "#f4511e", "#3949ab", "#6d4c41", "#d81b60", "#7cb342")

# The explanations that argue for each action, and against it ("... is not possible").
_FOR_ACTION = {"forward": Group.FORWARD, "stop": Group.STOP, "left": Group.LEFT, "right": Group.RIGHT}
_AGAINST_ACTION = {"left": Group.NOT_LEFT, "right": Group.NOT_RIGHT}
_SENTENCE = {e.key: e.sentence for e in EXPLANATIONS}
_GROUP = {e.key: e.group for e in EXPLANATIONS}


# ------------------------------------------------------------------------------ thresholds
@dataclass(frozen=True)
class Thresholds:
    """Per-label thresholds: a label is predicted when its probability is greater than its value.

    ``source`` says where the values come from: ``"default"`` (0.5 everywhere) or a file name.
    """

    actions: dict[str, float] = field(default_factory=lambda: dict.fromkeys(ACTION_KEYS, DEFAULT_THRESHOLD))
    explanations: dict[str, float] = field(default_factory=lambda: dict.fromkeys(EXPLANATION_KEYS, DEFAULT_THRESHOLD))
    source: str = "default"

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> Thresholds:
        """Read thresholds tuned on val from a JSON file.

        The file holds ``{"actions": {key: t}, "explanations": {key: t}}`` or one flat
        ``{key: t}`` object (keys are unique across actions and explanations); labels it does
        not name keep 0.5. Raises ``ValueError`` for an unknown key or a value outside (0, 1).
        """
        path = Path(path)
        try:
            data = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as err:
            raise ValueError(f"Cannot read thresholds file {path}: {err}") from err
        if not isinstance(data, dict):
            raise ValueError(f"{path}: expected a JSON object of thresholds, got {type(data).__name__}")
        flat: dict = {}
        for key, value in data.items():
            if key in ("actions", "explanations") and isinstance(value, dict):
                flat.update(value)
            else:
                flat[key] = value
        actions = dict.fromkeys(ACTION_KEYS, DEFAULT_THRESHOLD)
        explanations = dict.fromkeys(EXPLANATION_KEYS, DEFAULT_THRESHOLD)
        for key, value in flat.items():
            target = actions if key in actions else explanations if key in explanations else None
            if target is None:
                raise ValueError(
                    f"{path}: unknown label {key!r}; labels are {', '.join(ACTION_KEYS + EXPLANATION_KEYS)}"
                )
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0 < value < 1:
                raise ValueError(f"{path}: the threshold of {key} must be a number in (0, 1), got {value!r}")
            target[key] = float(value)
        return cls(actions, explanations, source=str(path))

    def to_dict(self) -> dict:
        return {"source": self.source, "actions": dict(self.actions), "explanations": dict(self.explanations)}

    def predicted(self, probabilities: Sequence[float], kind: str) -> list[str]:
        """The keys of ``kind`` ("actions" or "explanations") whose probability exceeds its threshold."""
        keys, cuts = (ACTION_KEYS, self.actions) if kind == "actions" else (EXPLANATION_KEYS, self.explanations)
        if len(probabilities) != len(keys):
            raise ValueError(f"expected {len(keys)} {kind} probabilities, got {len(probabilities)}")
        return [k for k, p in zip(keys, probabilities) if float(p) > cuts[k]]


# ------------------------------------------------------------------------------- sentences
def _clauses(keys: Iterable[str]) -> str:
    return "; ".join(_SENTENCE[k] for k in keys)


def explanation_text(actions: Iterable[str], explanations: Iterable[str]) -> str:
    """A plain sentence from predicted action keys and explanation keys, grouped by action.

    Each predicted action (in label order) reads "<action>: <its explanations>." For left and
    right when they are *not* predicted, their not-possible explanations read
    "Turn left is not possible: <explanations>." Every explanation is said exactly once:
    one that goes with neither (e.g. "the road is clear" without "move forward") is listed
    at the end under its group, so the text never hides what the model predicted.
    """
    actions = set(actions)
    explanations = list(explanations)
    unknown = (actions - set(ACTION_KEYS)) | (set(explanations) - set(EXPLANATION_KEYS))
    if unknown:
        raise ValueError(f"unknown label keys: {', '.join(sorted(unknown))}")
    said: set[str] = set()
    sentences = []

    def of_group(group: Group) -> list[str]:
        return [k for k in EXPLANATION_KEYS if k in explanations and _GROUP[k] == group]

    for action in ACTIONS:
        if action.key in actions:
            keys = of_group(_FOR_ACTION[action.key])
            sentences.append(f"{action.sentence}: {_clauses(keys)}." if keys else f"{action.sentence}.")
        elif action.key in _AGAINST_ACTION:
            group = _AGAINST_ACTION[action.key]
            keys = of_group(group)
            if not keys:
                continue
            sentences.append(f"{GROUP_HEADINGS[group]}: {_clauses(keys)}.")
        else:
            continue
        said.update(keys)
    rest = [k for k in EXPLANATION_KEYS if k in explanations and k not in said]
    if rest:
        listed = "; ".join(f"{_SENTENCE[k]} ({GROUP_HEADINGS[_GROUP[k]].lower()})" for k in rest)
        sentences.append(f"Also predicted: {listed}.")
    return " ".join(sentences) if sentences else "No action predicted."


# --------------------------------------------------------------------------------- records
def _floats(values, digits: int = 6) -> list[float]:
    return [round(float(v), digits) for v in values]


def class_name(index: int, classes: Sequence[str] | None) -> str:
    """A detector class index (1 = first of ``classes``, 0 = background) as a name; the index
    itself as a string when the names are unknown (a randomly initialised COCO-sized detector)."""
    if classes is not None and 1 <= index <= len(classes):
        return str(classes[index - 1])
    return str(index)


def _shown_thresholds(row: PredictionRow, thresholds: Thresholds) -> dict:
    """The thresholds a record says it used: at the default ones, the probability above which the
    model decides each explanation (``row.explanation_cuts``: 0.5, or 1 / (1 + w d) for a model
    whose loss weighs an explanation's positives w times and whose decisions move its logit by
    log d), else the thresholds file's."""
    shown = thresholds.to_dict()
    cuts = row.explanation_cuts
    if thresholds.source == "default" and cuts is not None:
        shown["explanations"] = dict(zip(EXPLANATION_KEYS, (round(float(v), 4) for v in cuts), strict=True))
    return shown


def _predicted(row: PredictionRow, thresholds: Thresholds, kind: str) -> list[str]:
    """The predicted keys of ``kind``: the model's own decisions (``row.action_decisions``, what
    the metrics score) at the default thresholds and always for the actions of a rule that no
    threshold cuts (the softmax head's argmax: one action, whatever a thresholds file says), else
    the thresholds' cut."""
    if kind == "actions":
        keys, decisions, probabilities = ACTION_KEYS, row.action_decisions, row.actions
        argmax = not row.action_rule.thresholded
    else:
        keys, decisions, probabilities = EXPLANATION_KEYS, row.explanation_decisions, row.explanations
        argmax = False
    if decisions is not None and (argmax or thresholds.source == "default"):
        return keys_of([bool(v) for v in decisions.tolist()], keys)
    return thresholds.predicted(probabilities, kind)


def prediction_record(
    row: PredictionRow,
    thresholds: Thresholds | None = None,
    classes: Sequence[str] | None = None,
    selects_objects: bool = True,
) -> dict:
    """One image's prediction as a JSON-ready dict.

    ``row`` is one element of ``OIAModule.predict_step``'s list (its fields:
    :class:`~oia_lightning.models.prediction.PredictionRow`). Its decisions, those the metrics
    score, are the predictions at the default thresholds, and always for the actions of a rule
    that no threshold cuts (argmax). ``selects_objects=False`` for a selector whose "selection" is
    not a choice among the objects (all objects pooled): none is marked selected.

    Returns::

        {"file_name", "image_size": [H, W] (original),
         "actions": {key: p}, "explanations": {key: p},
         "predicted_actions": [keys], "predicted_explanations": [keys],
         "objects": [{"box": [x1, y1, x2, y2] (original-image pixels), "score", "class",
                      "selected": bool, "rank": 1..k or None, "selection_score": float or None}],
         "evidence": {key: [{"object": index in "objects", "weight": logit drop without it}, ...]},
         "text": "...", "thresholds": {"source", "actions", "explanations"},
         "true_actions": [keys], "true_explanations": [keys],   # these two when labelled
         "frame_index": int, "time_s": float}                  # these two for a video's frames

    ``evidence`` (for a model whose head reads one object per slot, else ``{}``): for each predicted
    explanation, every kept object ranked by its weight, highest first: how much the explanation's
    logit falls when that object is removed (negative: the object argues against it). A head that
    attends over its objects (``LabelQueryHead``, ``row.attention``) adds ``"attention"``, the same
    lists ranked by the explanation query's attention on each object (its share of the query's
    attention, averaged over heads and layers; the scene's tokens take the rest). A model with a
    global module (``row.cell_evidence``, ``oia predict``) adds ``"cells"``: for each predicted
    explanation the ``CELLS`` scene cells ([row, column] of ``"cell_grid"``, 7x7) whose occlusion
    lowers its logit most, with that drop.
    """
    thresholds = thresholds or Thresholds()
    actions = _floats(row.actions)
    explanations = _floats(row.explanations)
    predicted_actions = _predicted(row, thresholds, "actions")
    predicted_explanations = _predicted(row, thresholds, "explanations")

    orig = [int(v) for v in row.orig_size] if row.orig_size is not None else None
    inp = [int(v) for v in row.input_size] if row.input_size is not None else None
    # Boxes come in the model's input pixels: map them back when the data module resized.
    sy, sx = (orig[0] / inp[0], orig[1] / inp[1]) if orig and inp else (1.0, 1.0)
    objects = []
    boxes = row.boxes
    if boxes is not None:
        selected = [int(i) for i in row.selected] if selects_objects and row.selected is not None else []
        rank = {idx: r + 1 for r, idx in enumerate(selected)}
        sel_scores = row.selection_scores
        for i, box in enumerate(boxes.tolist()):
            x1, y1, x2, y2 = box
            objects.append(
                {
                    "box": [round(x1 * sx, 1), round(y1 * sy, 1), round(x2 * sx, 1), round(y2 * sy, 1)],
                    "score": round(float(row.scores[i]), 4),
                    "class": class_name(int(row.classes[i]), classes),
                    "selected": i in rank,
                    "rank": rank.get(i),
                    "selection_score": None
                    if sel_scores is None or not math.isfinite(s := float(sel_scores[i]))
                    else round(s, 4),
                }
            )

    def ranked(weights) -> dict:
        """For each predicted explanation, the kept objects ranked by their weight, highest first."""
        kept = [int(i) for i in row.evidence_objects]
        per_object = weights.tolist()
        out = {}
        for key in predicted_explanations:
            j = EXPLANATION_KEYS.index(key)
            order = sorted(zip(kept, (w[j] for w in per_object), strict=True), key=lambda t: -t[1])
            out[key] = [{"object": obj, "weight": round(float(w), 4)} for obj, w in order]
        return out

    evidence = ranked(row.evidence) if row.evidence is not None and boxes is not None else {}
    cells = {}
    if row.cell_evidence is not None:  # the scene's cells, top CELLS of each predicted explanation
        _, w = row.cell_grid
        per_cell = row.cell_evidence
        for key in predicted_explanations:
            column = per_cell[:, EXPLANATION_KEYS.index(key)]
            top = torch.argsort(column, descending=True, stable=True)[:CELLS].tolist()
            cells[key] = [{"cell": [c // w, c % w], "weight": round(float(column[c]), 4)} for c in top]
    attention = ranked(row.attention) if row.attention is not None and boxes is not None else {}
    record = {
        "file_name": row.file_name,
        "image_size": orig or inp,
        "actions": dict(zip(ACTION_KEYS, actions)),
        "explanations": dict(zip(EXPLANATION_KEYS, explanations)),
        "predicted_actions": predicted_actions,
        "predicted_explanations": predicted_explanations,
        "objects": objects,
        "evidence": evidence,
        **({"attention": attention} if row.attention is not None else {}),
        **({"cells": cells, "cell_grid": list(row.cell_grid)} if row.cell_evidence is not None else {}),
        "text": explanation_text(predicted_actions, predicted_explanations),
        "thresholds": _shown_thresholds(row, thresholds),
    }
    if row.frame_index is not None:  # a video's frame: where it is in the video
        record["frame_index"], record["time_s"] = int(row.frame_index), float(row.time_s)
    if row.true_actions is not None:
        record["true_actions"] = keys_of([v > 0.5 for v in row.true_actions.tolist()], ACTION_KEYS)
        record["true_explanations"] = keys_of([v > 0.5 for v in row.true_explanations.tolist()], EXPLANATION_KEYS)
    return record
