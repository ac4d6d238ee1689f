"""What every figure shares: its palette and how it is written.

Every figure function (:mod:`~oia_lightning.outputs.render`: one prediction and its feature maps;
:mod:`~oia_lightning.outputs.charts`: F1 bars, PR curves, label counts, reliability, grounding and
the paper's tables) returns a matplotlib :class:`~matplotlib.figure.Figure` built without pyplot
(no global state, no display needed) and writes it as PNG through :func:`save` when given a ``path``.
"""

from __future__ import annotations

import os
from pathlib import Path

from matplotlib.figure import Figure

TRUE_POSITIVE = "#2e7d32"
FALSE_POSITIVE = "#c62828"
MISSED = "#9e9e9e"
PREDICTED = "#1a237e"  # a prediction on an unlabelled image: neither right nor wrong
DETECTED = "#ffd600"
SELECTED = "#e53935"
ACTION_COLOURS = ("#1565c0", "#ef6c00", "#6a1b9a", "#00838f")

ROW_COLOURS = (  # as many as the longest table has rows (table 8: 16), so that no two rows share one
    "#1565c0",
    "#ef6c00",
    "#2e7d32",
    "#6a1b9a",
    "#00838f",
    "#c62828",
    "#5d4037",
    "#455a64",
    "#ad1457",
    "#9e9d24",
    "#4e342e",
    "#00695c",
    "#f9a825",
    "#283593",
    "#7cb342",
    "#d81b60",
)


def save(fig: Figure, path: str | os.PathLike[str] | None, dpi: int = 100) -> Figure:
    """Write ``fig`` to ``path`` as PNG (folders made as needed); returns the figure."""
    if path is not None:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, dpi=dpi, format="png", facecolor=fig.get_facecolor())
    return fig
