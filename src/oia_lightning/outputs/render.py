"""The render of one prediction, and its feature maps.

* :func:`render_prediction`: the paper's qualitative figure for one image: every detected object
  in yellow, the k selected (action-inducing) objects in red with their rank, each predicted
  explanation's strongest evidence dashed in its own colour with a letter tag, and a side panel
  (so no text covers the boxes) with predicted vs true actions and the explanations coloured
  green (true positive), red (false positive) or grey (missed).
* :func:`feature_map_figure`: input, mean backbone feature map, mean global-module output.
"""

from __future__ import annotations

import os
import textwrap
from collections.abc import Sequence

import numpy as np
from matplotlib.figure import Figure
from matplotlib.patches import Patch, Rectangle

from oia_lightning.labels import ACTION_KEYS, ACTIONS, EXPLANATION_KEYS, EXPLANATIONS, GROUP_HEADINGS
from oia_lightning.outputs.explain import EVIDENCE_COLOURS
from oia_lightning.outputs.viz import DETECTED, FALSE_POSITIVE, MISSED, PREDICTED, SELECTED, TRUE_POSITIVE, save

_ACTION_NAME = {a.key: a.sentence for a in ACTIONS}
_EXPLANATION = {e.key: e for e in EXPLANATIONS}


def _outcome_colour(predicted: bool, true: bool | None) -> str | None:
    """Green TP, red FP, grey missed; ``PREDICTED`` when there are no labels; None when neither."""
    if true is None:
        return PREDICTED if predicted else None
    if predicted:
        return TRUE_POSITIVE if true else FALSE_POSITIVE
    return MISSED if true else None


def _draw_objects(ax, objects: Sequence[dict], width: int, height: int) -> None:
    """Yellow boxes for all detections, red ones with a rank tag for the selected, on top."""
    unselected = [o for o in objects if not o.get("selected")]
    selected = sorted((o for o in objects if o.get("selected")), key=lambda o: o.get("rank") or 0, reverse=True)
    line = max(1.0, min(width, height) / 300)
    for obj in unselected:
        x1, y1, x2, y2 = obj["box"]
        ax.add_patch(Rectangle((x1, y1), x2 - x1, y2 - y1, fill=False, edgecolor=DETECTED, linewidth=line, alpha=0.8))
    tag_size = 9.5
    for obj in selected:  # the best ranked drawn last, so its tag stays readable
        x1, y1, x2, y2 = obj["box"]
        ax.add_patch(Rectangle((x1, y1), x2 - x1, y2 - y1, fill=False, edgecolor=SELECTED, linewidth=2 * line))
        if obj.get("rank") is not None:
            # The tag sits just above the box (inside it when the box touches the top edge).
            above = y1 > height * 0.06
            ax.text(
                max(x1, 0),
                y1 if above else max(y1, 0),
                str(obj["rank"]),
                color="white",
                fontsize=tag_size,
                fontweight="bold",
                va="bottom" if above else "top",
                ha="left",
                bbox={"boxstyle": "square,pad=0.15", "facecolor": SELECTED, "edgecolor": "none"},
                clip_on=True,
            )


def top_evidence(record: dict) -> list[tuple[str, str, int, float]]:
    """Each predicted explanation whose strongest evidence argues for it (weight > 0), as
    ``(tag, explanation key, object index, weight)``, tags "a", "b", ... in explanation order."""
    tops = []
    for key, ranked in record.get("evidence", {}).items():
        if ranked and ranked[0]["weight"] > 0:
            tops.append(
                (chr(ord("a") + len(tops)) if len(tops) < 26 else "*", key, ranked[0]["object"], ranked[0]["weight"])
            )
    return tops


def _draw_evidence(ax, record: dict, width: int, height: int) -> None:
    """Each explanation's top evidence box, dashed, in its own colour, tagged with its letter below."""
    line = max(1.0, min(width, height) / 300)
    for n, (tag, _, index, _) in enumerate(top_evidence(record)):
        colour = EVIDENCE_COLOURS[n % len(EVIDENCE_COLOURS)]
        x1, y1, x2, y2 = record["objects"][index]["box"]
        inset = 1.5 * line * (n % 3)  # explanations sharing a box stay apart
        ax.add_patch(
            Rectangle(
                (x1 - inset, y1 - inset),
                x2 - x1 + 2 * inset,
                y2 - y1 + 2 * inset,
                fill=False,
                edgecolor=colour,
                linewidth=1.6 * line,
                linestyle="--",
            )
        )
        ax.text(
            x1 - inset + 9 * line * (n % 3),
            min(y2 + inset, height),
            tag,
            color="white",
            fontsize=8.5,
            fontweight="bold",
            va="top",
            ha="left",
            clip_on=True,
            bbox={"boxstyle": "square,pad=0.12", "facecolor": colour, "edgecolor": "none"},
        )


def _panel_lines(record: dict) -> list[tuple[str, str, dict]]:
    """The side panel as (text, colour, text options) lines, top to bottom."""
    labelled = "true_actions" in record
    true_a = set(record.get("true_actions", []))
    true_e = set(record.get("true_explanations", []))
    pred_a = set(record["predicted_actions"])
    pred_e = set(record["predicted_explanations"])
    bold = {"fontweight": "bold"}
    lines: list[tuple[str, str, dict]] = [(record["file_name"], "black", {"fontsize": 9, "family": "monospace"})]

    lines.append(("", "black", {}))
    heading = f"{'Actions':<26} {'p':>5}  " + ("predicted / true" if labelled else "predicted")
    lines.append((heading, "black", {**bold, "family": "monospace"}))
    for key in ACTION_KEYS:
        p = record["actions"][key]
        marks = ("yes" if key in pred_a else "no") + (f" / {'yes' if key in true_a else 'no'}" if labelled else "")
        colour = _outcome_colour(key in pred_a, (key in true_a) if labelled else None) or "#424242"
        lines.append((f"{_ACTION_NAME[key]:<26} {p:5.3f}  {marks}", colour, {"family": "monospace"}))

    lines.append(("", "black", {}))
    lines.append(("Explanations", "black", bold))
    shown = [k for k in EXPLANATION_KEYS if k in pred_e or k in true_e]
    if not shown:
        lines.append(("(none predicted)", MISSED, {}))
    group = None
    for key in shown:
        e = _EXPLANATION[key]
        if e.group != group:
            group = e.group
            lines.append((GROUP_HEADINGS[group], "#424242", {"fontstyle": "italic"}))
        colour = _outcome_colour(key in pred_e, (key in true_e) if labelled else None)
        lines.append((f"  {e.sentence} ({record['explanations'][key]:.3f})", colour, {}))

    selected = sorted((o for o in record.get("objects", []) if o.get("selected")), key=lambda o: o["rank"] or 0)
    if record.get("objects"):
        lines.append(("", "black", {}))
        n = len(record["objects"])
        lines.append((f"Action-inducing objects ({len(selected)} of {n} detected)", "black", bold))
        for obj in selected:
            sel = obj.get("selection_score")
            sel_text = f", selector {sel:.2f}" if sel is not None else ""
            lines.append((f"  {obj['rank']:>2}  {obj['class']} (detector {obj['score']:.2f}{sel_text})", SELECTED, {}))
    tops = top_evidence(record)
    if tops:
        lines.append(("", "black", {}))
        lines.append(("Evidence: the object each explanation leans on most", "black", bold))
        for n, (tag, key, index, weight) in enumerate(tops):
            obj = record["objects"][index]
            rank = f" #{obj['rank']}" if obj.get("rank") else ""
            lines.append(
                (
                    f"  [{tag}] {_EXPLANATION[key].sentence}: {obj['class']}{rank} (logit -{weight:.2f} without it)",
                    EVIDENCE_COLOURS[n % len(EVIDENCE_COLOURS)],
                    {},
                )
            )
    return lines


def render_prediction(image: np.ndarray, record: dict, path: str | os.PathLike[str] | None = None) -> Figure:
    """The qualitative figure of one prediction.

    Args:
        image: (H, W, 3) uint8 RGB, the original image (``record``'s boxes are in its pixels).
        record: one :func:`oia_lightning.outputs.explain.prediction_record` (a line of ``oia predict``).
        path: where to write the PNG, or None.
    """
    height, width = image.shape[:2]
    panel_in, fig_h = 4.6, 5.6
    image_in = min(fig_h * width / height, 11.0)
    image_h = image_in * height / width
    fig = Figure(figsize=(image_in + panel_in, fig_h), facecolor="white")
    # Image on the left (vertically centred), panel on the right: the text never covers a box.
    left = 0.01
    img_w = image_in / (image_in + panel_in)
    ax = fig.add_axes((left, 0.5 - image_h / fig_h / 2 + 0.05, img_w - 0.02, image_h / fig_h * 0.9))
    ax.imshow(image)
    ax.set_xlim(0, width)
    ax.set_ylim(height, 0)
    ax.axis("off")
    _draw_objects(ax, record.get("objects", []), width, height)
    _draw_evidence(ax, record, width, height)

    panel = fig.add_axes((img_w + 0.005, 0.0, 1 - img_w - 0.01, 1.0))
    panel.axis("off")
    lines = _panel_lines(record)
    wrapped = textwrap.fill(record.get("text", ""), width=60)
    step = min(0.04, 0.92 / max(len(lines) + wrapped.count("\n") + 3, 1))
    y = 0.97
    for text, colour, options in lines:
        if text:
            panel.text(
                0.02, y, text, color=colour, fontsize=options.pop("fontsize", 8.5), va="top", ha="left", **options
            )
        y -= step
    # The sentence a person reads, wrapped, under the lists.
    panel.text(
        0.03,
        y - step * 0.6,
        wrapped,
        fontsize=8.5,
        va="top",
        ha="left",
        color="black",
        linespacing=1.35,
        bbox={"boxstyle": "round,pad=0.4", "facecolor": "#f5f5f5", "edgecolor": "#bdbdbd"},
    )
    legend = [Patch(facecolor=c, label=n) for c, n in ((DETECTED, "detected"), (SELECTED, "selected (rank)"))]
    if top_evidence(record):
        legend.append(Patch(facecolor="white", edgecolor=EVIDENCE_COLOURS[0], linestyle="--", label="evidence [tag]"))
    if "true_actions" in record:
        legend += [
            Patch(facecolor=c, label=n)
            for c, n in ((TRUE_POSITIVE, "true positive"), (FALSE_POSITIVE, "false positive"), (MISSED, "missed"))
        ]
    fig.legend(
        handles=legend, loc="lower left", ncol=len(legend), fontsize=7.5, frameon=False, bbox_to_anchor=(left, 0.0)
    )
    return save(fig, path)


# ------------------------------------------------------------------------ feature maps
def feature_map_figure(
    items: Sequence[tuple[str, np.ndarray, np.ndarray, np.ndarray | None]], path: str | os.PathLike[str] | None = None
) -> Figure:
    """Input, mean backbone feature map and mean global-module output, side by side, one row per image.

    Args:
        items: per image ``(name, image (H, W, 3) uint8, backbone_map (h, w), global_map (p, p)
            or None)``, each map the mean absolute activation over channels (a signed mean of
            FPN features cancels out). A network without a global module has no third panel.
    """
    rows = max(len(items), 1)
    cols = 3 if any(g is not None for *_, g in items) else 2
    h0, w0 = items[0][1].shape[:2] if items else (1, 1)
    cell_w = 3.4
    cell_h = cell_w * h0 / w0
    fig = Figure(figsize=(cell_w * cols, cell_h * rows + 0.8), facecolor="white", layout="constrained")
    axes = fig.subplots(rows, cols, squeeze=False)
    titles = ["input", "backbone feature map", "global module output"]
    for r, (name, image, backbone, scene) in enumerate(items):
        h, w = image.shape[:2]
        axes[r][0].imshow(image)
        axes[r][0].set_ylabel(name, fontsize=7)
        for c, fmap in ((1, backbone), (2, scene)):
            if c >= cols:
                continue
            if fmap is None:
                axes[r][c].axis("off")
                continue
            # Shown over the image's extent (a 7x7 map reads as coarse cells of the same scene),
            # each map scaled to its own range: brighter = stronger.
            axes[r][c].imshow(
                fmap,
                cmap="magma",
                extent=(0, w, h, 0),
                interpolation="nearest",
                aspect="auto",
                vmin=float(np.min(fmap)),
                vmax=float(np.max(fmap)) + 1e-12,
            )
        for c in range(cols):
            axes[r][c].set_xticks([])
            axes[r][c].set_yticks([])
            if r == 0:
                axes[r][c].set_title(titles[c], fontsize=9)
    fig.suptitle(
        "Mean |activation| over channels, each map scaled to its own range (brighter = stronger)", fontsize=8.5
    )
    return save(fig, path)
