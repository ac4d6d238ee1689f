"""Figures of robustness: the corruptions themselves, F1 against severity, F1 per driving condition.

* :func:`corruption_grid`: one frame under every corruption kind (rows) at each severity (columns),
  the clean frame first (``oia data corruptions``; ``docs/figures/corruptions.png``);
* :func:`severity_chart`: per corruption kind, each row's mF1 from the clean test (severity 0) to
  severity 5 (``oia report``);
* :func:`condition_chart`: each row's action and explanation mF1 per driving condition (``oia report``).

Every function returns a matplotlib :class:`~matplotlib.figure.Figure` built without pyplot and
writes it as PNG when given a ``path`` (:func:`oia_lightning.outputs.viz.save`).
"""

from __future__ import annotations

import os
import textwrap
from collections.abc import Mapping, Sequence

import numpy as np
from matplotlib.figure import Figure

from oia_lightning.data.corruptions import KINDS, SEVERITIES, corrupt
from oia_lightning.outputs.viz import ROW_COLOURS, save


def corruption_grid(image: np.ndarray, file_name: str, path: str | os.PathLike[str] | None = None) -> Figure:
    """``image`` ((H, W, 3) uint8 RGB, the frame ``file_name``) clean and under every kind at every severity."""
    h, w = image.shape[:2]
    cols = 1 + len(SEVERITIES)
    fig = Figure(figsize=(1.9 * cols * w / h * 0.6 + 1.0, 1.9 * 0.6 * len(KINDS) + 0.5), facecolor="white")
    axes = fig.subplots(len(KINDS), cols, squeeze=False, gridspec_kw={"wspace": 0.03, "hspace": 0.06})
    for r, kind in enumerate(KINDS):
        for c in range(cols):
            ax = axes[r, c]
            ax.imshow(image if c == 0 else corrupt(image, file_name, kind, SEVERITIES[c - 1]))
            ax.set_xticks([])
            ax.set_yticks([])
            if r == 0:
                ax.set_title("clean" if c == 0 else f"severity {SEVERITIES[c - 1]}", fontsize=9)
            if c == 0:
                ax.set_ylabel(kind.replace("_", " "), fontsize=9)
    fig.suptitle(f"oia test --corruptions: every kind at every severity ({w}x{h} frame)", fontsize=10)
    fig.subplots_adjust(left=0.06, right=0.995, top=0.95, bottom=0.005)
    return save(fig, path, dpi=72)  # a docs figure: 60 photographs, kept under a megabyte


def severity_chart(
    kinds: Sequence[str],
    rows: Sequence[tuple[str, Mapping[str, Sequence[float | None]]]],
    title: str,
    path: str | os.PathLike[str] | None = None,
) -> Figure:
    """One panel per corruption kind: per row ``(label, {kind: [clean, s1, ..., s5] mF1s})`` a line
    from severity 0 (the clean frames) to 5; a missing value (None) leaves a gap."""
    n = max(len(kinds), 1)
    cols = min(n, 5)
    grid = (n + cols - 1) // cols
    fig = Figure(figsize=(2.4 * cols, 2.1 * grid + 0.9), facecolor="white", layout="constrained")
    axes = fig.subplots(grid, cols, squeeze=False, sharex=True, sharey=True)
    x = np.arange(len(SEVERITIES) + 1)
    for i, ax in enumerate(axes.flat):
        if i >= len(kinds):
            ax.set_visible(False)
            continue
        kind = kinds[i]
        for r, (label, series) in enumerate(rows):
            values = series.get(kind)
            if values is None:
                continue
            y = np.array([np.nan if v is None else v for v in values], dtype=float)
            ax.plot(x, y, marker="o", markersize=3, linewidth=1.3, color=ROW_COLOURS[r % len(ROW_COLOURS)], label=label)
        ax.set_title(kind.replace("_", " "), fontsize=8.5)
        ax.set_xticks(x, ["clean", *map(str, SEVERITIES)], fontsize=7)
        ax.tick_params(axis="y", labelsize=7)
        ax.set_ylim(0, 1)
        ax.grid(alpha=0.3)
    for ax in axes[:, 0]:
        ax.set_ylabel("test mF1", fontsize=8)
    handles, labels = axes.flat[0].get_legend_handles_labels()
    labels = [textwrap.shorten(label, 60) for label in labels]
    fig.legend(handles, labels, fontsize=7.5, loc="outside lower center", ncol=min(len(labels), 3), frameon=False)
    fig.suptitle(title, fontsize=9.5, x=0.01, ha="left")
    return save(fig, path)


def condition_chart(
    groups: Sequence[str],
    rows: Sequence[tuple[str, Mapping[str, tuple[float | None, float | None]]]],
    title: str,
    path: str | os.PathLike[str] | None = None,
) -> Figure:
    """Per driving condition (``timeofday_night``, ...) a group of bars, one per row ``(label,
    {group: (action mF1, explanation mF1)})``: actions above, explanations below. A missing value
    has no bar."""
    n_rows = max(len(rows), 1)
    width_in = max(7.0, 0.55 * len(groups) * (1 + n_rows / 3))
    fig = Figure(figsize=(width_in, 6.0), facecolor="white", layout="constrained")
    axes = fig.subplots(2, 1, sharex=True)
    x = np.arange(len(groups))
    width = 0.84 / n_rows
    for part, ax in enumerate(axes):
        for r, (label, values) in enumerate(rows):
            y = [values.get(g, (None, None))[part] for g in groups]
            ax.bar(
                x - 0.42 + (r + 0.5) * width,
                [np.nan if v is None else v for v in y],
                width * 0.95,
                color=ROW_COLOURS[r % len(ROW_COLOURS)],
                label=textwrap.shorten(label, 60),
            )
        ax.set_ylim(0, 1)
        ax.set_ylabel(("action", "explanation")[part] + " mF1", fontsize=8.5)
        ax.grid(axis="y", alpha=0.3)
    axes[1].set_xticks(x, [g.replace("_", ": ", 1) for g in groups], rotation=30, ha="right", fontsize=7.5)
    handles, labels = axes[0].get_legend_handles_labels()
    columns = max(1, min(len(labels), int(width_in // 3.5)))  # legend entries that fit the width side by side
    fig.legend(handles, labels, fontsize=7.5, loc="outside lower center", ncol=columns, frameon=False)
    axes[0].set_title(title, fontsize=9.5, loc="left")
    return save(fig, path)
