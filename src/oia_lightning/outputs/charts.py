"""Evaluation charts: F1 bars, PR curves, label counts, reliability, grounding, the paper's tables.

* :func:`f1_bar_chart`, :func:`pr_curves`, :func:`label_frequency_chart`: evaluation plots.
* :func:`reliability_diagram`: predicted probability against how often the label holds.
* :func:`grounding_chart`: each model's grounding beside its references.
* :func:`table_chart`: one of the paper's tables as bars, each row's score beside the paper's.
"""

from __future__ import annotations

import os
import textwrap
from collections.abc import Mapping, Sequence

import numpy as np
from matplotlib.figure import Figure
from matplotlib.patches import Patch

from oia_lightning.labels import ACTION_KEYS, ACTIONS, EXPLANATIONS
from oia_lightning.outputs.viz import ACTION_COLOURS, MISSED, ROW_COLOURS, save

_EXPLANATION = {e.key: e for e in EXPLANATIONS}


def f1_bar_chart(
    action_f1: Mapping[str, float],
    explanation_f1: Mapping[str, float],
    title: str = "",
    path: str | os.PathLike[str] | None = None,
) -> Figure:
    """Per-class F1 of the actions (top) and explanations (bottom), with the mean (mF1) marked."""
    fig = Figure(figsize=(8.5, 8.0), facecolor="white", layout="constrained")
    ax_a, ax_e = fig.subplots(2, 1, height_ratios=[len(action_f1) + 1.5, len(explanation_f1) + 1])
    for ax, values, names, kind in (
        (ax_a, action_f1, {a.key: f"{a.short}  {a.sentence}" for a in ACTIONS}, "Actions"),
        (ax_e, explanation_f1, {e.key: f"{i:>2} {e.key}" for i, e in enumerate(EXPLANATIONS)}, "Explanations"),
    ):
        keys = list(values)
        scores = [float(values[k]) for k in keys]
        y = np.arange(len(keys))
        colours = [ACTION_COLOURS[ACTION_KEYS.index(k)] if k in ACTION_KEYS else _group_colour(k) for k in keys]
        ax.barh(y, scores, color=colours, height=0.7)
        for yi, s in zip(y, scores):
            inside = s > 0.88  # no room right of the bar
            ax.text(
                s - 0.01 if inside else s + 0.01,
                yi,
                f"{s:.3f}",
                va="center",
                ha="right" if inside else "left",
                fontsize=7.5,
                color="white" if inside else "black",
            )
        mean = float(np.mean(scores)) if scores else 0.0
        ax.axvline(mean, color="black", linestyle="--", linewidth=1)
        ax.set_yticks(y, [names.get(k, k) for k in keys], fontsize=8, family="monospace")
        ax.invert_yaxis()
        ax.set_xlim(0, 1)
        ax.set_xlabel("F1", fontsize=8)
        note = "" if kind == "Actions" else "; colour: the action it speaks for (lighter: against)"
        ax.set_title(f"{kind}: mF1 {mean:.3f} (dashed){note}", fontsize=9.5, loc="left")
        ax.grid(axis="x", alpha=0.3)
    if title:
        fig.suptitle(title, fontsize=10)
    return save(fig, path)


def reliability_diagram(
    curves: Mapping[str, tuple[tuple, float]], path: str | os.PathLike[str] | None = None
) -> Figure:
    """Reliability diagram: per probability bin, the share of labels that hold against the mean
    probability (the diagonal: perfectly calibrated), one line per entry of ``curves``
    (``{name: ((count, mean probability, share), ECE)}``, :func:`oia_lightning.evaluation.calibration.reliability`),
    and below it how many probabilities fall in each bin."""
    fig = Figure(figsize=(5.5, 6.0), facecolor="white", layout="constrained")
    ax, ax_n = fig.subplots(2, 1, height_ratios=[3, 1], sharex=True)
    ax.plot([0, 1], [0, 1], color="#9e9e9e", linestyle="--", linewidth=1, label="calibrated")
    for n, ((name, ((count, conf, share), ece)), colour) in enumerate(
        zip(curves.items(), ("#1565c0", "#ef6c00", "#2e7d32"), strict=False)
    ):
        count, conf, share = (np.asarray(v, dtype=float) for v in (count, conf, share))
        used = count > 0
        ax.plot(conf[used], share[used], marker="o", markersize=4, color=colour, label=f"{name} (ECE {ece:.3f})")
        bins, width = len(count), 0.9 / len(count) / max(len(curves), 1)
        ax_n.bar(
            (np.arange(bins) + 0.5) / bins + (n - (len(curves) - 1) / 2) * width,
            count,
            width=width,
            color=colour,
            alpha=0.8,
        )
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.set_ylabel("share of labels that hold", fontsize=8.5)
    ax.set_title("Reliability on the test split (all labels)", fontsize=9.5, loc="left")
    ax.legend(fontsize=8, loc="upper left")
    ax.grid(alpha=0.3)
    ax_n.set_yscale("log")
    ax_n.set_xlabel("predicted probability", fontsize=8.5)
    ax_n.set_ylabel("labels", fontsize=8.5)
    return save(fig, path)


def grounding_chart(
    rows: Sequence[tuple[str, Mapping[str, float | None]]],
    path: str | os.PathLike[str] | None = None,
    split: str = "test",
) -> Figure:
    """Per row (label, {"hit@1", "hit@3", "random hit@1", "detector-score hit@1", ...}): the model's
    grounding hit rates beside the two references, as grouped horizontal bars (on ``split``)."""
    series = (
        ("hit@1", "#1565c0"),
        ("hit@3", "#90caf9"),
        ("detector-score hit@1", "#ef6c00"),
        ("random hit@1", "#9e9e9e"),
    )
    fig = Figure(figsize=(8.0, 1.2 + 0.55 * len(rows)), facecolor="white", layout="constrained")
    ax = fig.subplots()
    height = 0.8 / len(series)
    for n, (name, colour) in enumerate(series):
        y = np.arange(len(rows)) + (n - (len(series) - 1) / 2) * height
        values = [v[name] if v.get(name) is not None else 0.0 for _, v in rows]
        ax.barh(y, values, height=height * 0.95, color=colour, label=name)
        for yi, v in zip(y, values):
            ax.text(v + 0.01, yi, f"{v:.2f}", va="center", fontsize=6.5)
    ax.set_yticks(np.arange(len(rows)), [textwrap.shorten(label, 40) for label, _ in rows], fontsize=8)
    ax.invert_yaxis()
    ax.set_xlim(0, 1.05)
    ax.set_xlabel("share of explanations whose evidence box overlaps a cause (IoU >= 0.5)", fontsize=8)
    ax.set_title(
        f"Grounding on the {split} split: the model's evidence against two references", fontsize=9.5, loc="left"
    )
    ax.legend(fontsize=7.5, loc="upper left", bbox_to_anchor=(1.01, 1.0))  # beside the bars, never over them
    ax.grid(axis="x", alpha=0.3)
    return save(fig, path)


def _group_colour(key: str) -> str:
    """The colour of the action an explanation speaks for (or against: lighter)."""
    group = _EXPLANATION[key].group.value
    action = group.split()[-1]
    colour = ACTION_COLOURS["FSLR".index(action)]
    return colour + ("88" if group.startswith("not") else "")


def precision_recall(scores: np.ndarray, targets: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Precision and recall at every distinct score as threshold (highest first), and the
    average precision (sum over thresholds of the recall gained times the precision there).

    ``scores`` (N,), ``targets`` (N,) 0/1 with at least one positive.
    """
    order = np.argsort(-scores, kind="stable")
    s, t = scores[order], targets[order]
    last = np.r_[np.flatnonzero(np.diff(s)), len(s) - 1]  # the last sample of each distinct score
    tp = np.cumsum(t)[last].astype(np.float64)
    fp = (last + 1) - tp
    precision = tp / (tp + fp)
    recall = tp / t.sum()
    ap = float(np.sum(np.diff(np.r_[0.0, recall]) * precision))
    return precision, recall, ap


def pr_curves(
    probabilities: np.ndarray,
    targets: np.ndarray,
    thresholds: Sequence[float] | None = None,
    title: str = "",
    path: str | os.PathLike[str] | None = None,
) -> Figure:
    """Precision-recall curve of each action, its average precision, and the operating point.

    Args:
        probabilities: (N, 4) predicted probabilities; targets: (N, 4) 0/1.
        thresholds: the per-action threshold whose (recall, precision) is marked (0.5 if None).
    """
    probs = np.asarray(probabilities, dtype=np.float64)
    true = (np.asarray(targets) > 0.5).astype(np.int64)
    thresholds = list(thresholds) if thresholds is not None else [0.5] * len(ACTION_KEYS)
    fig = Figure(figsize=(8.0, 7.0), facecolor="white", layout="constrained")
    axes = fig.subplots(2, 2, sharex=True, sharey=True).flatten()
    for j, (ax, action) in enumerate(zip(axes, ACTIONS)):
        p, t = probs[:, j], true[:, j]
        positives = int(t.sum())
        ax.set_title(f"{action.short}  {action.sentence}", fontsize=9, loc="left")
        ax.grid(alpha=0.3)
        if positives == 0:
            ax.text(0.5, 0.5, "no positive sample", ha="center", va="center", color=MISSED, transform=ax.transAxes)
            continue
        precision, recall, ap = precision_recall(p, t)
        ax.step(np.r_[0.0, recall], np.r_[1.0, precision], where="pre", color=ACTION_COLOURS[j], linewidth=1.8)
        ax.axhline(positives / len(t), color=MISSED, linestyle=":", linewidth=1)  # a random guess
        pred = p > thresholds[j]
        tp = int((pred & (t == 1)).sum())
        if pred.any():  # precision is undefined when nothing is predicted
            op_p, op_r = tp / int(pred.sum()), tp / positives
            ax.plot([op_r], [op_p], "o", color="black", markersize=6)
            ax.annotate(
                f"p > {thresholds[j]:g}",
                (op_r, op_p),
                textcoords="offset points",
                xytext=(-40 if op_r > 0.8 else 6, 6),
                fontsize=7.5,
            )
            operating = f"at p > {thresholds[j]:g}: precision {op_p:.2f}, recall {op_r:.2f}"
        else:
            operating = f"nothing predicted at p > {thresholds[j]:g}"
        ax.text(
            0.03,
            0.04,
            f"AP {ap:.3f}, positives {positives}/{len(t)}\n{operating}",
            transform=ax.transAxes,
            fontsize=7.5,
            bbox={"facecolor": "white", "edgecolor": "none", "alpha": 0.8},
        )
    for ax in axes:
        ax.set_xlim(0, 1.02)
        ax.set_ylim(0, 1.05)
    for ax in axes[2:]:
        ax.set_xlabel("recall", fontsize=8)
    for ax in axes[::2]:
        ax.set_ylabel("precision", fontsize=8)
    fig.suptitle(
        title or "Precision-recall per action (dotted: share of positives; dot: operating point)", fontsize=9.5
    )
    return save(fig, path)


def _separate_groups(ax) -> None:
    """Faint lines between the explanation groups (F, S, L, R, not L, not R) of a 21-row chart."""
    for i in range(1, len(EXPLANATIONS)):
        if EXPLANATIONS[i].group != EXPLANATIONS[i - 1].group:
            ax.axhline(i - 0.5, color="#9e9e9e", linewidth=0.6, linestyle="-")


def label_frequency_chart(
    splits: Mapping[str, tuple[int, Sequence[int], Sequence[int]]],
    title: str = "",
    path: str | os.PathLike[str] | None = None,
) -> Figure:
    """How often each action and explanation is set, per split, as a share of the split's samples.

    Args:
        splits: ``{split: (samples, action counts (4,), explanation counts (21,))}``, counts by
            label index; each bar is annotated with its count.
    """
    names = list(splits)
    fig = Figure(figsize=(9.0, 9.5), facecolor="white", layout="constrained")
    ax_a, ax_e = fig.subplots(2, 1, height_ratios=[len(ACTIONS) + 1.5, len(EXPLANATIONS) + 1])
    bar = 0.8 / max(len(names), 1)
    shades = ("#1f77b4", "#ff7f0e", "#2ca02c", "#7f7f7f")
    for ax, index, labels in (
        (ax_a, 1, [f"{a.short}  {a.sentence}" for a in ACTIONS]),
        (ax_e, 2, [f"{i:>2} {e.key}" for i, e in enumerate(EXPLANATIONS)]),
    ):
        y = np.arange(len(labels))
        top = 0.0
        for s, name in enumerate(names):
            samples, counts = splits[name][0], np.asarray(splits[name][index], dtype=float)
            share = counts / max(samples, 1)
            top = max(top, float(share.max()) if len(share) else 0.0)
            offset = (s - (len(names) - 1) / 2) * bar
            ax.barh(y + offset, share, height=bar, color=shades[s % len(shades)], label=f"{name} ({samples} samples)")
            for yi, v, c in zip(y + offset, share, counts):
                ax.text(v + 0.005, yi, f"{int(c)}", va="center", fontsize=6 if len(names) > 2 else 7)
        ax.set_yticks(y, labels, fontsize=8, family="monospace")
        ax.invert_yaxis()
        ax.set_xlim(0, top * 1.15 + 0.03)
        ax.xaxis.set_major_formatter(lambda v, _: f"{v:.0%}")
        ax.grid(axis="x", alpha=0.3)
        ax.set_xlabel("share of samples (bar labels: counts)", fontsize=8)
    _separate_groups(ax_e)
    ax_a.set_title("Actions", fontsize=9.5, loc="left")
    ax_e.set_title("Explanations (index as stored in the label files)", fontsize=9.5, loc="left")
    ax_a.legend(fontsize=8, loc="lower right")
    fig.suptitle(title or "Label frequency", fontsize=10)
    return save(fig, path)


def table_chart(
    title: str,
    columns: Sequence[str],
    rows: Sequence[tuple[str, Mapping[str, tuple[float, float | None] | None], Mapping[str, float | None], int]],
    path: str | os.PathLike[str] | None = None,
) -> Figure:
    """One table of the report: per column (F, S, L, R, mF1, ...) a group of bars, one per row,
    each row's own score (solid, mean with a +- std whisker) with the paper's beside it (hatched,
    same colour). A cell without a number (no finished run, or none published) has no bar and a
    "–" on the axis line, so that it differs from a score of 0.

    Args:
        columns: the column headings, in order.
        rows: per row ``(label, ours {column: (mean, std or None) or None},
            paper {column: value or None}, finished seeds)``.
    """
    n_rows, n_cols = max(len(rows), 1), len(columns)
    group = 0.84  # width of a column's group of bars
    pair = group / n_rows
    bar = pair / 2
    fig = Figure(figsize=(max(8.0, 0.7 * n_cols * (1 + n_rows / 2)), 5.2), facecolor="white", layout="constrained")
    ax = fig.subplots()
    x = np.arange(n_cols)
    for r, (label, ours, published, seeds) in enumerate(rows):
        colour = ROW_COLOURS[r % len(ROW_COLOURS)]
        left = x - group / 2 + r * pair
        means = [ours[c][0] if ours.get(c) else np.nan for c in columns]
        stds = [ours[c][1] if ours.get(c) and ours[c][1] is not None else np.nan for c in columns]  # one seed: none
        paper_values = [published.get(c) if published.get(c) is not None else np.nan for c in columns]
        ax.bar(
            left + bar / 2,
            means,
            bar,
            yerr=stds,
            color=colour,
            ecolor="black",
            capsize=1.5,
            error_kw={"linewidth": 0.7},
            label=f"{label} (n = {seeds})",
        )
        ax.bar(
            left + 1.5 * bar, paper_values, bar, color=colour, alpha=0.35, hatch="////", edgecolor=colour, linewidth=0
        )
        for xi, v in zip(np.r_[left + bar / 2, left + 1.5 * bar], means + paper_values):
            if np.isnan(v):  # no number, unlike a bar of height 0
                ax.text(xi, 0.005, "–", ha="center", va="bottom", fontsize=7, color=MISSED)
    ax.set_xticks(x, columns, fontsize=8.5)
    for sep in x[1:] - 0.5:
        ax.axvline(sep, color="#e0e0e0", linewidth=0.8)
    ax.set_xlim(-0.5, n_cols - 0.5)
    ax.set_ylim(0, 1)
    ax.set_ylabel("test F1", fontsize=8.5)
    ax.grid(axis="y", alpha=0.3)
    handles, labels = ax.get_legend_handles_labels()
    handles.append(Patch(facecolor="#bdbdbd", hatch="////", edgecolor="#9e9e9e", alpha=0.6))
    labels.append("the paper's (hatched); –: no number (no finished run, or none published)")
    fig.legend(handles, labels, fontsize=7.5, loc="outside lower center", ncol=min(len(labels), 4), frameon=False)
    ax.set_title(title, fontsize=9.5, loc="left")
    return save(fig, path)
