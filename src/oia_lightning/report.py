"""``oia report``: the paper's Tables 3-6 from the MLflow runs of an ablation suite.

    oia report [--experiment NAME] [--suite NAME] [--tables 3 4 5 6 7 8] [--out FILE.md] [--no-log]

Tables 7 (oracle objects) and 8 (beyond the paper) are this project's own, with no published
numbers (see :mod:`oia_lightning.paper`).

After them, a table of grounding and calibration (``test/grounding_...``, ``test/ece_all``; see
:mod:`oia_lightning.grounding` and :mod:`oia_lightning.calibration`) for the rows that logged them,
with a figure, and one of the test split with the objects removed (``test/objects_removed/...``,
:mod:`oia_lightning.faithfulness`).

One row per config: F, S, L, R (per-action F1), action mF1 and F1_all, explanation mF1 and
F1_all, as mean +- sample standard deviation over the finished seeds, with the number of seeds;
under it the paper's published number and the difference (ours - paper). Runs that are not
finished (no test metrics) and seeds missing from a config are flagged. A second set of tables
shows the same runs with per-class thresholds tuned on val (``test_tuned/...``).

The Markdown goes to stdout and to ``--out`` (with a ``.csv`` of the same numbers beside it, and
each row's val score that picked its checkpoints, ``val mean`` / ``val std`` of ``val monitor``; each
row's F1 of every action and explanation in ``<out>-per-class.csv``, and one figure per table,
``<out>-table<N>.png``: every row's scores as bars beside the paper's); it is also logged as
``report.md`` / ``report.csv`` / ``report-per-class.csv`` / ``figures/table<N>.png`` of one summary run per
suite (tagged ``oia.kind = summary``), which is reused each time the report is made again.
"""

from __future__ import annotations

import argparse
import csv
import io
import statistics
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

from oia_lightning import paper, tracking
from oia_lightning.labels import ACTION_KEYS, EXPLANATION_KEYS, SINGLE_ACTION_RULE
from oia_lightning.runs import (
    ABLATION_TAG,
    DATA_TAG,
    DEFAULT_EXPERIMENT,
    DETECTOR_TAG,
    KIND_TAG,
    MONITOR_TAG,
    SEED_TAG,
    SUITE_TAG,
    find_runs,
    is_done,
    search,
)

METRIC_SETS = {
    "test": "threshold 0.5 for every label (the paper's protocol)",
    "test_tuned": "per-class thresholds tuned on val (each maximising that class's F1 on val), applied to test",
}


class ReportError(Exception):
    """Nothing to report (no such experiment or suite); the message says what exists."""


@dataclass
class Cell:
    values: list[float]
    paper: float | None

    @property
    def mean(self) -> float | None:
        return statistics.fmean(self.values) if self.values else None

    @property
    def std(self) -> float | None:
        return statistics.stdev(self.values) if len(self.values) > 1 else None

    @property
    def delta(self) -> float | None:
        return None if self.mean is None or self.paper is None else self.mean - self.paper


@dataclass
class RowResult:
    row: paper.Row
    seeds: list[str]  # finished seeds
    cells: dict[str, Cell]
    flags: list[str] = field(default_factory=list)
    per_class: dict[str, Cell] = field(default_factory=dict)  # "<action or explanation key>" -> its F1 over seeds
    val: Cell | None = None  # the val score that picked each seed's checkpoint (its monitor's best)
    monitor: str = ""


def _fmt(x: float | None, signed: bool = False) -> str:
    if x is None:
        return "–"
    x = round(x, 3) + 0.0  # no "-0.000"
    return f"{x:+.3f}" if signed else f"{x:.3f}"


def _mean_std(cell: Cell) -> str:
    if cell.mean is None:
        return "–"
    return _fmt(cell.mean) if cell.std is None else f"{cell.mean:.3f} ± {cell.std:.3f}"


def _seed_key(seed: str) -> tuple[int, str]:
    return (int(seed), seed) if seed.lstrip("-").isdigit() else (sys.maxsize, seed)


def row_result(
    row: paper.Row, runs: list, expected_seeds: list[str], prefix: str = "test", scores: dict | None = None
) -> RowResult:
    """Aggregate the runs of ``row.ablation`` (finished ones only) into one table row. ``scores``
    keeps the runs' checkpoint scores between calls (a row is in several tables)."""
    mine = [r for r in runs if r.data.tags.get(ABLATION_TAG) == row.ablation]
    finished: dict[str, object] = {}
    flags = []
    for r in sorted(mine, key=lambda r: r.info.start_time or 0, reverse=True):
        seed = r.data.tags.get(SEED_TAG, "?")
        if is_done(r):
            if seed in finished:
                flags.append(f"seed {seed}: duplicate finished run {r.info.run_id} ignored")
            else:
                finished[seed] = r
    for r in mine:
        seed = r.data.tags.get(SEED_TAG, "?")
        if not is_done(r) and seed not in finished:
            flags.append(f"seed {seed}: unfinished ({r.info.status}, no test metrics), run {r.info.run_id}")
    present = {r.data.tags.get(SEED_TAG, "?") for r in mine}
    missing = [s for s in expected_seeds if s not in present]
    if missing:
        flags.append(f"seed{'s' if len(missing) > 1 else ''} {', '.join(missing)}: missing (no run)")
    cells = {}
    for column, metric in paper.COLUMNS:
        values = [
            r.data.metrics[f"{prefix}/{metric}"] for r in finished.values() if f"{prefix}/{metric}" in r.data.metrics
        ]
        cells[column] = Cell(values, row.paper.get(column))
    per_class = {}
    for group, keys in (("action", ACTION_KEYS), ("explanation", EXPLANATION_KEYS)):
        for key in keys:
            metric = f"{prefix}/{group}_f1_{key}"
            per_class[key] = Cell([r.data.metrics[metric] for r in finished.values() if metric in r.data.metrics], None)
    monitors = {r.data.tags.get(MONITOR_TAG, "val/action_mf1") for r in finished.values()}
    monitor = monitors.pop() if len(monitors) == 1 else ""
    scores = {} if scores is None else scores
    for r in finished.values():
        if monitor and (r.info.run_id, monitor) not in scores:
            scores[r.info.run_id, monitor] = checkpoint_score(r, monitor)
    val = (
        Cell([v for r in finished.values() if (v := scores[r.info.run_id, monitor]) is not None], None)
        if monitor
        else None
    )
    return RowResult(row, sorted(finished, key=_seed_key), cells, flags, per_class, val, monitor)


def checkpoint_score(run, monitor: str) -> float | None:
    """The best value ``run`` logged of ``monitor`` (lowest for a loss): its checkpoint's score on val."""
    history = [m.value for m in tracking.client().get_metric_history(run.info.run_id, monitor)]
    if not history:
        return None
    return min(history) if monitor.endswith("loss") else max(history)


#: The grounding and calibration table (not in the paper): (column, test metric).
GROUNDING_COLUMNS = (
    ("hit@1", "test/grounding_hit1"),
    ("hit@3", "test/grounding_hit3"),
    ("random hit@1", "test/grounding_hit1_random"),
    ("detector-score hit@1", "test/grounding_hit1_score"),
    ("deletion top", "test/grounding_deletion_top"),
    ("deletion random", "test/grounding_deletion_random"),
    ("scored", "test/grounding_count"),
    ("ECE", "test/ece_all"),
    ("ECE val T", "test_calibrated/ece_all"),
    ("cell hit@1", "test/grounding_cell_hit1"),
    ("cell random", "test/grounding_cell_hit1_random"),
    ("every true: hit@1", "test/grounding_all_hit1"),
    ("per label", "test/grounding_all_hit1_label_mean"),
    ("random", "test/grounding_all_hit1_random"),
    ("pointing", "test/grounding_all_point1"),
    ("pointing per label", "test/grounding_all_point1_label_mean"),
    ("pointing random", "test/grounding_all_point1_random"),
    ("scored all", "test/grounding_all_count"),
)


#: The objects-removed table (oia_lightning.faithfulness): (column, test metric).
OBJECTS_REMOVED_COLUMNS = (
    ("objects kept", "test/objects_kept"),
    ("object-caused mF1", "test/object_explanation_mf1"),
    ("without objects", "test/objects_removed/object_explanation_mf1"),
    ("object-caused predicted", "test/object_explanation_rate"),
    ("predicted without objects", "test/objects_removed/object_explanation_rate"),
    ("explanation mF1 without objects", "test/objects_removed/explanation_mf1"),
    ("action mF1 without objects", "test/objects_removed/action_mf1"),
)

OBJECTS_REMOVED_NOTE = (
    "The test split again with every object the backbone gave the model removed (none to select; the "
    "scene map as it was). *object-caused mF1*: the mean F1 of the 14 explanations that objects cause (a car "
    "or a person in the way, the lights, a sign, obstacles on a side lane, the car ahead), as the model sees "
    "the frame and *without objects*; *object-caused predicted*: the share of (frame, such explanation) pairs "
    "predicted on. A model induced by its objects loses them without its objects; a row without objects "
    "(*objects kept* 0) loses nothing."
)


def grounding_results(
    runs: list, rows: list[paper.Row], columns: tuple[tuple[str, str], ...] = GROUNDING_COLUMNS
) -> list[tuple[paper.Row, int, dict[str, Cell]]]:
    """Per row (each ablation once, where and as it first appears in ``rows``) with any finished run
    that logged one of ``columns``' metrics (grounding or ECE by default): (row, finished seeds,
    {column: Cell})."""
    first: dict[str, paper.Row] = {}
    for r in rows:
        first.setdefault(r.ablation, r)
    out = []
    for row in first.values():
        finished = {}
        for r in sorted(
            (r for r in runs if r.data.tags.get(ABLATION_TAG) == row.ablation and is_done(r)),
            key=lambda r: r.info.start_time or 0,
            reverse=True,
        ):
            finished.setdefault(r.data.tags.get(SEED_TAG, "?"), r)
        cells = {
            c: Cell([r.data.metrics[m] for r in finished.values() if m in r.data.metrics], None) for c, m in columns
        }
        if any(cell.values for cell in cells.values()):
            out.append((row, len(finished), cells))
    return out


def grounding_markdown(
    results: list[tuple[paper.Row, int, dict[str, Cell]]], columns: tuple[tuple[str, str], ...] = GROUNDING_COLUMNS
) -> str:
    header = ["config", "n", *(c for c, _ in columns)]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for row, n, cells in results:
        values = [
            (f"{cells[c].mean:.0f}" if c.startswith("scored") and cells[c].mean is not None else _mean_std(cells[c]))
            for c, _ in columns
        ]
        lines.append(f"| {row.label} (`{row.ablation}`) | {n} | " + " | ".join(values) + " |")
    return "\n".join(lines)


GROUNDING_NOTE = (
    "Over the test explanations that are on, predicted, and have a cause box (the synthetic scenes' "
    "`labels/causes/`; *scored*: how many, mean over seeds). *hit@1* / *hit@3*: the kept object whose removal "
    "lowers the explanation's logit most (any of the three most) overlaps a cause box (IoU >= 0.5), the "
    "pointing game (Zhang et al., ECCV 2016) on objects; *random hit@1*: a kept object drawn at random; "
    "*detector-score hit@1*: the kept object the detector scores highest. *deletion top* / *random*: the "
    "explanation's probability drop when its top evidence object (a random kept object) is removed, the "
    "deletion metric of RISE (Petsiuk et al., BMVC 2018). *ECE*: expected calibration error of all 25 labels' "
    "probabilities (15 bins); *ECE val T*: after a temperature per kind fitted on val. *cell hit@1*: over the "
    "explanations with any cause in the frame (a box, or a lane marking's curve), the 7x7 scene cell whose "
    "occlusion lowers the logit most holds part of a cause; *cell random*: the share of cells that do. "
    "*every true*: the same set for every model, each explanation that is on and has a cause box, predicted or "
    "not (*scored all*; no kept object is a miss): *hit@1* as above, *per label* its mean over the explanations "
    "(each label weighs the same), *random* for a random kept object; *pointing*: the top evidence box's centre "
    "within 15 px of a cause box (the pointing game as TorchRay implements it). Rows "
    "without object slots have no object grounding, rows without a global module no cell grounding (–)."
)


def per_class_csv(tables: list[tuple[paper.Table, list[RowResult]]]) -> str:
    """Each row's test F1 of every action and explanation, mean and std over its finished seeds."""
    records = []
    for table, results in tables:
        for res in results:
            rec = {"table": table.number, "row": res.row.label, "ablation": res.row.ablation, "n_seeds": len(res.seeds)}
            for key, cell in res.per_class.items():
                rec.update({f"{key} mean": cell.mean, f"{key} std": cell.std})
            records.append(rec)
    buf = io.StringIO()
    if records:
        writer = csv.DictWriter(buf, fieldnames=list(records[0]))
        writer.writeheader()
        writer.writerows(records)
    return buf.getvalue()


def markdown_table(results: list[RowResult], with_paper: bool = True) -> str:
    header = ["config", "n", *paper.COLUMN_NAMES]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for res in results:
        n = f"{len(res.seeds)}" + (" ⚠" if res.flags else "")
        lines.append(
            f"| {res.row.label} (`{res.row.ablation}`) | {n} | "
            + " | ".join(_mean_std(res.cells[c]) for c in paper.COLUMN_NAMES)
            + " |"
        )
        if with_paper and any(v is not None for v in res.row.paper.values()):
            lines.append("| *paper* | | " + " | ".join(_fmt(res.cells[c].paper) for c in paper.COLUMN_NAMES) + " |")
            lines.append(
                "| *ours − paper* | | "
                + " | ".join(_fmt(res.cells[c].delta, signed=True) for c in paper.COLUMN_NAMES)
                + " |"
            )
    return "\n".join(lines)


def csv_rows(table: paper.Table, results: list[RowResult], prefix: str) -> list[dict]:
    out = []
    for res in results:
        rec = {
            "metrics": prefix,
            "table": table.number,
            "row": res.row.label,
            "ablation": res.row.ablation,
            "n_seeds": len(res.seeds),
            "seeds": " ".join(res.seeds),
            "flags": "; ".join(res.flags),
            "val monitor": res.monitor,
            "val mean": res.val.mean if res.val else None,
            "val std": res.val.std if res.val else None,
        }
        for c in paper.COLUMN_NAMES:
            cell = res.cells[c]
            rec.update(
                {f"{c} mean": cell.mean, f"{c} std": cell.std, f"{c} paper": cell.paper, f"{c} delta": cell.delta}
            )
        out.append(rec)
    return out


def _suites(experiment: str) -> list[str]:
    runs = find_all(experiment)
    newest = sorted(runs, key=lambda r: r.info.start_time or 0, reverse=True)
    names: list[str] = []
    for r in newest:
        s = r.data.tags.get(SUITE_TAG)
        if s and s not in names:
            names.append(s)
    return names


def find_all(experiment: str) -> list:
    """Every suite run of ``experiment`` (the summary runs left out)."""
    if tracking.client().get_experiment_by_name(experiment) is None:
        raise ReportError(f"no experiment {experiment!r} in {tracking.tracking_uri()}; run `make ablations` first")
    return [r for r in search(experiment) if SUITE_TAG in r.data.tags and r.data.tags.get(KIND_TAG) != "summary"]


@dataclass
class Report:
    markdown: str
    csv: str
    tables: list[tuple[paper.Table, list[RowResult]]] = field(default_factory=list)  # at threshold 0.5
    grounding: list[tuple[paper.Row, int, dict[str, Cell]]] = field(default_factory=list)


def write_figures(report: Report, folder: Path, prefix: str = "") -> list[Path]:
    """One :func:`oia_lightning.viz.table_chart` per table into ``folder`` (``<prefix>table<N>.png``),
    of the rows with a finished seed or a published number (a row with neither has no bar)."""
    from oia_lightning.viz import table_chart

    paths = []
    for table, results in report.tables:
        rows = [
            (
                res.row.label,
                {c: (cell.mean, cell.std) if cell.mean is not None else None for c, cell in res.cells.items()},
                res.row.paper,
                len(res.seeds),
            )
            for res in results
            if res.seeds or any(v is not None for v in res.row.paper.values())  # a row with a bar to draw
        ]
        path = folder / f"{prefix}table{table.number}.png"
        table_chart(f"{table.heading.split(' (not in')[0]} (test split, threshold 0.5)", paper.COLUMN_NAMES, rows, path)
        paths.append(path)
    rows = [
        (f"{row.ablation}", {c: cells[c].mean for c, _ in GROUNDING_COLUMNS})
        for row, _, cells in report.grounding
        if cells["hit@1"].values
    ]
    if rows:
        from oia_lightning.viz import grounding_chart

        path = folder / f"{prefix}grounding.png"
        grounding_chart(rows, path)
        paths.append(path)
    return paths


def build_report(experiment: str, suite: str, tables: tuple[int, ...] | None = None) -> Report:
    runs = find_runs(experiment, suite)
    if not runs:
        known = _suites(experiment)
        raise ReportError(
            f"no runs of suite {suite!r} in experiment {experiment!r}; suites there: {', '.join(known) or 'none'}"
        )
    seeds = sorted({r.data.tags.get(SEED_TAG, "?") for r in runs}, key=_seed_key)
    synthetic = any(r.data.tags.get(DATA_TAG) == "synthetic" for r in runs)
    roots = sorted({r.data.params.get("data.root", "?") for r in runs})
    monitors = sorted({r.data.tags.get(MONITOR_TAG, "val/action_mf1") for r in runs})
    labels_files = sorted(
        {
            r.data.params.get("data.single_action_labels", "None")
            for r in runs
            if r.data.tags.get(ABLATION_TAG) == "single_action"
        }
    )
    commits = sorted({r.data.tags.get("mlflow.source.git.commit", "?")[:10] for r in runs})
    dirty = sum(r.data.tags.get(tracking.GIT_DIRTY_TAG) == "true" for r in runs)
    if dirty:  # the commit alone does not say what those runs ran
        commits.append(f"{dirty} run(s) with uncommitted changes to src/ or configs/")
    detectors = sorted({r.data.tags[DETECTOR_TAG] for r in runs if DETECTOR_TAG in r.data.tags})
    done = [r for r in runs if is_done(r)]
    minutes = sum(((r.info.end_time or r.info.start_time) - r.info.start_time) for r in runs if r.info.start_time) / 6e4
    run_time = f"{minutes:.0f} min" if minutes < 120 else f"{minutes / 60:.1f} h"

    md = [f"# The paper's tables: suite `{suite}`", ""]
    md.append(
        f"Experiment `{experiment}` in `{tracking.tracking_uri()}`; {len(done)} of {len(runs)} runs finished, "
        f"seeds {', '.join(seeds)}; {run_time} of run time in all; commit(s) {', '.join(commits)}; data {', '.join(roots)}."
    )
    if detectors:
        md[-1] += f" Detector: {', '.join(f'`{d}`' for d in detectors)}."
    md.append("")
    if len(detectors) > 1:
        md.append(
            "> **Mixed detectors.** The runs of this suite used different detector weights; their numbers do not "
            "compare. Re-run the suite under a new name."
        )
        md.append("")
    if synthetic:
        md.append(
            "> **Synthetic data.** These runs are on the project's procedurally drawn scenes, not on BDD-OIA: "
            "the scenes, their label rules, the image size, the models' scale and the training budget all differ "
            "from the paper's. The paper's numbers are shown for reference only; a difference from them says "
            "nothing about the reproduction of the paper."
        )
        md.append("")
    md.append(
        f"**Protocol.** Every number is on the **test** split, evaluated once per run with the checkpoint of the "
        f"epoch with the best {' / '.join(f'`{m}`' for m in monitors)} on **val** (the explanations-only model is "
        f"picked by `val/explanation_f1_all`). Each cell: mean ± sample standard deviation over the finished "
        f"seeds (n); one seed shows no ±. Under each row, *paper*: the paper's published test result "
        f"(real BDD-OIA, CVPR 2020), and *ours − paper*. ⚠: some seeds unfinished or missing (listed under the table)."
    )
    md.append("")
    csv_records: list[dict] = []
    charted: list[tuple[paper.Table, list[RowResult]]] = []
    wanted = [t for t in paper.TABLES if tables is None or t.number in tables]
    scores: dict = {}  # (run id, monitor) -> its checkpoint's val score, read once
    for prefix, what in METRIC_SETS.items():
        if prefix != "test":
            md += [f"## With thresholds tuned on val (`{prefix}/...`)", "", f"Same runs and checkpoints; {what}.", ""]
        for table in wanted:
            results = [row_result(row, runs, seeds, prefix, scores) for row in table.rows]
            csv_records += csv_rows(table, results, prefix)
            if prefix == "test":
                charted.append((table, results))
            md.append(f"{'##' if prefix == 'test' else '###'} {table.heading}")
            md.append("")
            md.append(markdown_table(results, with_paper=prefix == "test"))
            md.append("")
            if prefix == "test":
                notes = [table.note] if table.note else []
                if table.number == 6:
                    source = ", ".join(f for f in labels_files if f != "None")
                    notes.append(
                        f"Single-action labels: from {source}."
                        if source
                        else f"Single-action labels: no label file; derived from the multi-label vectors by the rule: {SINGLE_ACTION_RULE}."
                    )
                md += [f"*{n}*" for n in notes] + ([""] if notes else [])
            flags = [f"- `{r.row.ablation}` {f}" for r in results for f in r.flags]
            if flags and prefix == "test":
                md += ["Unfinished or missing:", *dict.fromkeys(flags), ""]
    grounding = grounding_results(runs, [row for table in wanted for row in table.rows])
    if grounding:
        md += [
            "## Grounding and calibration (not in the paper)",
            "",
            grounding_markdown(grounding),
            "",
            GROUNDING_NOTE,
            "",
        ]
    removed = grounding_results(runs, [row for table in wanted for row in table.rows], OBJECTS_REMOVED_COLUMNS)
    if removed:
        md += [
            "## Objects removed (not in the paper)",
            "",
            grounding_markdown(removed, OBJECTS_REMOVED_COLUMNS),
            "",
            OBJECTS_REMOVED_NOTE,
            "",
        ]
    buf = io.StringIO()
    if csv_records:
        writer = csv.DictWriter(buf, fieldnames=list(csv_records[0]))
        writer.writeheader()
        writer.writerows(csv_records)
    return Report("\n".join(md).rstrip() + "\n", buf.getvalue(), charted, grounding)


def summary_run(experiment: str, suite: str) -> str:
    """The id of the suite's one summary run (made the first time)."""
    c = tracking.client()
    exp_id = tracking.get_or_create_experiment(experiment)
    found = c.search_runs(
        [exp_id],
        f"tags.{SUITE_TAG} = '{suite}' and tags.`{KIND_TAG}` = 'summary'",
        max_results=1,
        order_by=["attributes.start_time ASC"],
    )
    if found:
        return found[0].info.run_id
    return tracking.create_run(
        experiment, f"report-{suite}", {SUITE_TAG: suite, KIND_TAG: "summary"}, source="oia report"
    )


def log_report(experiment: str, suite: str, report: Report) -> str:
    c = tracking.client()
    run_id = summary_run(experiment, suite)
    c.log_text(run_id, report.markdown, "report.md")
    c.log_text(run_id, report.csv, "report.csv")
    c.log_text(run_id, per_class_csv(report.tables), "report-per-class.csv")
    with tempfile.TemporaryDirectory(prefix="oia-report-") as folder:
        write_figures(report, Path(folder))
        c.log_artifacts(run_id, folder, "figures")
    c.set_tag(run_id, "report.updated", time.strftime("%Y-%m-%d %H:%M:%S"))
    c.set_terminated(run_id, "FINISHED")
    return run_id


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="oia report", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--experiment", default=DEFAULT_EXPERIMENT, help="MLflow experiment (default: %(default)s)")
    parser.add_argument("--suite", default=None, help="suite tag (default: the suite of the newest run)")
    parser.add_argument("--tables", type=int, nargs="+", default=None, help="only these tables (default: all)")
    parser.add_argument("--out", default=None, help="also write the Markdown here (and a .csv beside it)")
    parser.add_argument("--no-log", action="store_true", help="do not log the report to the suite's summary run")
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    try:
        suite = args.suite
        if suite is None:
            suites = _suites(args.experiment)
            if not suites:
                raise ReportError(f"experiment {args.experiment!r} has no suite runs; run `make ablations` first")
            suite = suites[0]
            if len(suites) > 1:
                print(
                    f"(suite {suite!r}, the newest; others: {', '.join(suites[1:])}; pick one with --suite)",
                    file=sys.stderr,
                )
        report = build_report(args.experiment, suite, tuple(args.tables) if args.tables else None)
    except ReportError as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    print(report.markdown)
    if args.out:
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(report.markdown)
        out.with_suffix(".csv").write_text(report.csv)
        per_class = out.with_name(f"{out.stem}-per-class.csv")
        per_class.write_text(per_class_csv(report.tables))
        figures = write_figures(report, out.parent, f"{out.stem}-")
        names = ", ".join(f.name for f in figures)
        print(
            f"Written {out}, {out.with_suffix('.csv')}, {per_class.name} (each label's F1) and one figure per table "
            f"beside them ({names})",
            file=sys.stderr,
        )
    if not args.no_log:
        run_id = log_report(args.experiment, suite, report)
        print(f"Logged as report.md of run {run_id} (suite {suite!r}, experiment {args.experiment!r})", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
