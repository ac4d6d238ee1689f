"""The report's robustness sections: each row under image corruptions and per driving condition.

For the rows whose runs logged them (``oia test --corruptions``: :mod:`oia_lightning.evaluation.robustness`;
the conditions: :mod:`oia_lightning.evaluation.conditions`), ``oia report`` shows

* **Image corruptions**: the clean and corrupted mF1 (the mean over every kind and severity) and the
  relative drop, actions and explanations, with the mCE when the runs logged it against a reference;
* **by kind**: each kind's mF1, the mean over its five severities, actions and explanations;
* **mCE against the paper's model**: Hendrycks and Dietterich's corruption error of each row's
  seed means, normalised by the ``top10`` row's (the paper's model) of the same report;
* figures: F1 against severity per kind (``<prefix>corruptions-action.png``,
  ``<prefix>corruptions-explanation.png``) and F1 per driving condition (``<prefix>conditions.png``).

The tables of logged metrics are rendered by the report like its other extra tables
(:func:`robustness_tables`); :class:`Robustness` holds what is derived across rows and the figures.
"""

from __future__ import annotations

import statistics
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from oia_lightning.data.corruptions import KINDS, SEVERITIES
from oia_lightning.evaluation.robustness import PARTS
from oia_lightning.evaluation.robustness import PREFIX as CORRUPTION
from oia_lightning.experiments import paper

CONDITION = "test/condition/"
REFERENCE = "top10"  # the paper's model: the reference of the report's mCE
SHORT = {"action": "action", "explanation": "expl"}

CORRUPTIONS_NOTE = (
    "The test frames under image corruptions (`oia test --corruptions`, docs/robustness.md): every kind at five "
    "severities, each frame decoded, corrupted and run through the whole model. clean: the same frames uncorrupted; "
    "corrupted: the mean mF1 over every kind and severity; drop: (clean - corrupted) / clean. mCE: the runs' own, "
    "against the reference they were given (`--corruption_reference`)."
)
BY_KIND_NOTE = (
    "Each kind's {part} mF1: the mean over its five severities (each severity: `test/corruption/<kind>/s<k>/...`)."
)
MCE_NOTE = (
    "Hendrycks and Dietterich's (ICLR 2019) errors, E = 1 - mF1, from each row's seed means: CE of a kind = sum of "
    "its five severities' E / the same sum of the paper's model (`top10`); relative CE = sum of (E - clean E) / the "
    "same of `top10`; mCE and relative mCE: their means over the kinds. Below 1: the row degrades less than the "
    "paper's model. `top10` is 1 by definition."
)

#: A row's aggregate over its finished seeds, as the report's ``grounding_results`` gives it: (row,
#: finished seeds, {column: cell with ``mean``, ``std``, ``values``}).
Aggregate = Callable[[list, list, tuple[tuple[str, str], ...]], list]


def _logged(runs: list, prefix: str) -> set[str]:
    return {k for r in runs for k in r.data.metrics if k.startswith(prefix)}


def condition_groups(runs: list) -> list[str]:
    """The driving-condition groups (``timeofday_night``, ...) the runs logged mF1s of."""
    return sorted({k.split("/")[2] for k in _logged(runs, CONDITION) if k.endswith("_mf1")})


def corruption_kinds(runs: list) -> list[str]:
    """The corruption kinds the runs logged, in :data:`~oia_lightning.data.corruptions.KINDS` order."""
    logged = _logged(runs, CORRUPTION)
    return [k for k in KINDS if f"{CORRUPTION}{k}/action_mf1" in logged]


def robustness_tables(runs: list) -> tuple[tuple[str, tuple[tuple[str, str], ...], str], ...]:
    """The report's tables of logged corruption metrics, ``(heading, (column, metric) ..., note)``; none
    when no run logged any."""
    kinds = corruption_kinds(runs)
    if not kinds:
        return ()
    logged = _logged(runs, CORRUPTION)
    summary = tuple(
        (f"{SHORT[part]} {what}", f"{CORRUPTION}{metric}")
        for part in PARTS
        for what, metric in (
            ("clean", f"clean/{part}_mf1"),
            ("corrupted", f"{part}_mf1"),
            ("drop", f"{part}_drop"),
            ("mCE", f"{part}_mce"),
        )
        if what != "mCE" or f"{CORRUPTION}{metric}" in logged
    )
    tables = [("Image corruptions", summary, CORRUPTIONS_NOTE)]
    for part in PARTS:
        columns = tuple((kind.replace("_", " "), f"{CORRUPTION}{kind}/{part}_mf1") for kind in kinds)
        tables.append((f"Image corruptions by kind, {part} mF1", columns, BY_KIND_NOTE.format(part=part)))
    return tuple(tables)


def _fmt(x: float | None) -> str:
    return "–" if x is None else f"{round(x, 3) + 0.0:.3f}"


@dataclass
class Robustness:
    """What the report derives across rows (mCE against ``top10``) and draws, from the rows' seed means."""

    kinds: list[str] = field(default_factory=list)
    # ablation -> part -> kind -> [clean, s1 .. s5] mF1 (None where not logged)
    curves: dict[str, dict[str, dict[str, list[float | None]]]] = field(default_factory=dict)
    groups: list[str] = field(default_factory=list)
    # ablation -> condition group -> (action, explanation) mF1
    conditions: dict[str, dict[str, tuple[float | None, float | None]]] = field(default_factory=dict)
    labels: dict[str, str] = field(default_factory=dict)  # ablation -> its row's label

    def mce(self, ablation: str, part: str) -> dict[str, float | None]:
        """{``<kind>``, ``<kind> relative``, ``mCE``, ``relative mCE``} of a row against the ``top10`` row."""
        out: dict[str, float | None] = {}
        if REFERENCE not in self.curves:
            return out
        ces, relatives = [], []
        for kind in self.kinds:
            mine, ref = self.curves[ablation][part].get(kind), self.curves[REFERENCE][part].get(kind)
            ce = rel = None
            if mine and ref and None not in mine[1:] and None not in ref[1:]:
                errors, ref_errors = [1 - f for f in mine[1:]], [1 - f for f in ref[1:]]
                ce = sum(errors) / sum(ref_errors) if sum(ref_errors) > 0 else None
                if mine[0] is not None and ref[0] is not None:
                    gap = sum(e - (1 - ref[0]) for e in ref_errors)
                    rel = sum(e - (1 - mine[0]) for e in errors) / gap if gap else None
            out[kind], out[f"{kind} relative"] = ce, rel
            ces.append(ce)
            relatives.append(rel)
        out["mCE"] = statistics.fmean(ces) if ces and None not in ces else None
        out["relative mCE"] = statistics.fmean(relatives) if relatives and None not in relatives else None
        return out

    def markdown(self) -> list[str]:
        """The mCE table against ``top10`` (lines), when ``top10`` and another row have corruption scores."""
        if REFERENCE not in self.curves or len(self.curves) < 2:
            return []
        lines = []
        for part in PARTS:
            header = ["config", "mCE", "relative mCE", *(k.replace("_", " ") for k in self.kinds)]
            lines += [f"## Image corruptions: {part} mCE against the paper's model (not in the paper)", ""]
            lines += ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
            for ablation in self.curves:
                ce = self.mce(ablation, part)
                cells = [_fmt(ce.get("mCE")), _fmt(ce.get("relative mCE")), *(_fmt(ce.get(k)) for k in self.kinds)]
                lines.append(f"| {self.labels[ablation]} (`{ablation}`) | " + " | ".join(cells) + " |")
            lines += ["", MCE_NOTE, ""]
        return lines

    def figures(self, folder: Path, prefix: str = "", split: str = "test") -> list[Path]:
        """F1 against severity (one figure per part) and F1 per condition, into ``folder``."""
        from oia_lightning.outputs.robustness_charts import condition_chart, severity_chart

        paths = []
        for part in PARTS if self.curves else ():
            path = folder / f"{prefix}corruptions-{part}.png"
            rows = [(f"{self.labels[a]} ({a})", c[part]) for a, c in self.curves.items()]
            severity_chart(self.kinds, rows, f"{part.capitalize()} mF1 under image corruptions ({split} split)", path)
            paths.append(path)
        if self.conditions:
            path = folder / f"{prefix}conditions.png"
            rows = [(f"{self.labels[a]} ({a})", v) for a, v in self.conditions.items()]
            condition_chart(self.groups, rows, f"mF1 per driving condition ({split} split)", path)
            paths.append(path)
        return paths


def robustness(runs: list, rows: Sequence[paper.Row], aggregate: Aggregate) -> Robustness:
    """The seed means of the rows' corruption and condition metrics (``aggregate``: the report's
    ``grounding_results``, which picks each row's finished run of each seed)."""
    out = Robustness(kinds=corruption_kinds(runs), groups=condition_groups(runs))
    if out.kinds:
        columns = tuple(
            (f"{part} {kind} {s}", f"{CORRUPTION}{kind}/s{s}/{part}_mf1" if s else f"{CORRUPTION}clean/{part}_mf1")
            for part in PARTS
            for kind in out.kinds
            for s in (0, *SEVERITIES)
        )
        for row, _, cells in aggregate(runs, list(rows), columns):
            out.labels[row.ablation] = row.label
            out.curves[row.ablation] = {
                part: {kind: [cells[f"{part} {kind} {s}"].mean for s in (0, *SEVERITIES)] for kind in out.kinds}
                for part in PARTS
            }
    if out.groups:
        columns = tuple((f"{g} {part}", f"{CONDITION}{g}/{part}_mf1") for g in out.groups for part in PARTS)
        for row, _, cells in aggregate(runs, list(rows), columns):
            out.labels[row.ablation] = row.label
            out.conditions[row.ablation] = {g: tuple(cells[f"{g} {part}"].mean for part in PARTS) for g in out.groups}
    return out
