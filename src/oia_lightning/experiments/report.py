"""``oia report``: the paper's Tables 3-6 from the MLflow runs of an ablation suite.

    oia report [--experiment NAME] [--suite NAME] [--tables 3 4 5 6 7 8] [--out FILE.md] [--no-log]

Tables 7 (oracle objects) and 8 (beyond the paper) are this project's own, with no published
numbers (see :mod:`oia_lightning.experiments.paper`).

After them, a table of grounding and calibration (``test/grounding_...``, ``test/ece_all``; see
:mod:`oia_lightning.evaluation.grounding` and :mod:`oia_lightning.evaluation.calibration`) for the rows that logged them,
with a figure, and one of the test split with the objects removed (``test/objects_removed/...``,
:mod:`oia_lightning.evaluation.faithfulness`).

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
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

from oia_lightning.experiments import paper
from oia_lightning.experiments.report_columns import (
    CONDITIONS_NOTE,
    COUNTERFACTUAL_COLUMNS,
    COUNTERFACTUAL_NOTE,
    GROUNDING_COLUMNS,
    GROUNDING_NOTE,
    OBJECTS_REMOVED_COLUMNS,
    OBJECTS_REMOVED_NOTE,
)
from oia_lightning.experiments.report_robustness import Robustness, robustness, robustness_tables
from oia_lightning.experiments.report_rows import Cell, RowResult, grounding_results, row_result, seed_key
from oia_lightning.labels import SINGLE_ACTION_RULE
from oia_lightning.runtime import tracking
from oia_lightning.runtime.checkpoints import DEFAULT_MONITOR
from oia_lightning.runtime.runs import find_runs, is_done, run_seed, search
from oia_lightning.runtime.tags import (
    ABLATION_TAG,
    DATA_TAG,
    DETECTOR_TAG,
    GIT_DIRTY_TAG,
    KIND_TAG,
    MONITOR_TAG,
    REPORT_UPDATED_TAG,
    SUITE_EXPERIMENT,
    SUITE_TAG,
    SUMMARY,
)

METRIC_SETS = {
    "test": "threshold 0.5 for every label (the paper's protocol)",
    "test_tuned": "per-class thresholds tuned on val (each maximising that class's F1 on val), applied to test",
}


class ReportError(Exception):
    """Nothing to report (no such experiment or suite); the message says what exists."""


def _fmt(x: float | None, signed: bool = False) -> str:
    if x is None:
        return "–"
    x = round(x, 3) + 0.0  # no "-0.000"
    return f"{x:+.3f}" if signed else f"{x:.3f}"


def _mean_std(cell: Cell) -> str:
    if cell.mean is None:
        return "–"
    return _fmt(cell.mean) if cell.std is None else f"{cell.mean:.3f} ± {cell.std:.3f}"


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
    return [r for r in search(experiment) if SUITE_TAG in r.data.tags and r.data.tags.get(KIND_TAG) != SUMMARY]


@dataclass
class Report:
    markdown: str
    csv: str
    tables: list[tuple[paper.Table, list[RowResult]]] = field(default_factory=list)  # at threshold 0.5
    grounding: list[tuple[paper.Row, int, dict[str, Cell]]] = field(default_factory=list)
    test_split: str = "test"
    robustness: Robustness = field(default_factory=Robustness)  # corruption and condition figures


def write_figures(report: Report, folder: Path, prefix: str = "") -> list[Path]:
    """One :func:`oia_lightning.outputs.charts.table_chart` per table into ``folder`` (``<prefix>table<N>.png``),
    of the rows with a finished seed or a published number (a row with neither has no bar)."""
    from oia_lightning.outputs.charts import table_chart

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
        title = f"{table.heading.split(' (not in')[0]} ({report.test_split} split, threshold 0.5)"
        table_chart(title, paper.COLUMN_NAMES, rows, path)
        paths.append(path)
    rows = [
        (f"{row.ablation}", {c: cells[c].mean for c, _ in GROUNDING_COLUMNS})
        for row, _, cells in report.grounding
        if cells["hit@1"].values
    ]
    if rows:
        from oia_lightning.outputs.charts import grounding_chart

        path = folder / f"{prefix}grounding.png"
        grounding_chart(rows, path, report.test_split)
        paths.append(path)
    return paths + report.robustness.figures(folder, prefix, report.test_split)


SPLIT_NOTES = {
    "test": "the dev **test** split, the one the project iterates on (its figures have been read while methods were chosen)",
    "sealed": "the **sealed** test split: scenes of their own random stream that no run trained or was tuned on, "
    "scored once per finished run (in a run of its own) for the final tables",
}


def build_report(
    experiment: str, suite: str, tables: tuple[int, ...] | None = None, test_split: str = "test"
) -> Report:
    runs = find_runs(experiment, suite, split=test_split)
    if not runs:
        known = _suites(experiment)
        raise ReportError(
            f"no runs of suite {suite!r} tested on the {test_split} split in experiment {experiment!r}; "
            f"suites there: {', '.join(known) or 'none'}"
            + (
                ""
                if test_split == "test"
                else f" (score them with `oia ablations --suite {suite} --test-split {test_split}`)"
            )
        )
    seeds = sorted({run_seed(r) for r in runs}, key=seed_key)
    synthetic = any(r.data.tags.get(DATA_TAG) == "synthetic" for r in runs)
    roots = sorted({r.data.params.get("data.root", "?") for r in runs})
    monitors = sorted({r.data.tags.get(MONITOR_TAG, DEFAULT_MONITOR.metric) for r in runs})
    labels_files = sorted(
        {
            r.data.params.get("data.single_action_labels", "None")
            for r in runs
            if r.data.tags.get(ABLATION_TAG) == "single_action"
        }
    )
    commits = sorted({r.data.tags.get("mlflow.source.git.commit", "?")[:10] for r in runs})
    dirty = sum(r.data.tags.get(GIT_DIRTY_TAG) == "true" for r in runs)
    if dirty:  # the commit alone does not say what those runs ran
        commits.append(f"{dirty} run(s) with uncommitted changes to src/ or configs/")
    detectors = sorted({r.data.tags[DETECTOR_TAG] for r in runs if DETECTOR_TAG in r.data.tags})
    done = [r for r in runs if is_done(r)]
    minutes = sum(((r.info.end_time or r.info.start_time) - r.info.start_time) for r in runs if r.info.start_time) / 6e4
    run_time = f"{minutes:.0f} min" if minutes < 120 else f"{minutes / 60:.1f} h"

    md = [f"# The paper's tables: suite `{suite}`, {test_split} split", ""]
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
        f"**Protocol.** Every number is on {SPLIT_NOTES.get(test_split, test_split)}, evaluated once per run with the checkpoint of the "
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
    shown = [row for table in wanted for row in table.rows]
    grounding = grounding_results(runs, shown)
    extra_tables = (
        ("Grounding and calibration", GROUNDING_COLUMNS, GROUNDING_NOTE),
        ("Objects removed", OBJECTS_REMOVED_COLUMNS, OBJECTS_REMOVED_NOTE),
        ("Counterfactual scenes", COUNTERFACTUAL_COLUMNS, COUNTERFACTUAL_NOTE),
    )
    conditions = sorted(
        {
            k.split("/")[2]
            for r in runs
            for k in r.data.metrics
            if k.startswith("test/condition/") and k.endswith("_mf1")
        }
    )
    if conditions:  # the values the data has, each an action and an explanation column
        columns = tuple(
            (f"{g} {what}", f"test/condition/{g}/{kind}_mf1")
            for g in conditions
            for what, kind in (("action", "action"), ("expl", "explanation"))
        )
        extra_tables += (("Driving conditions", columns, CONDITIONS_NOTE),)
    extra_tables += robustness_tables(runs)
    for heading, columns, note in extra_tables:
        results = grounding if columns is GROUNDING_COLUMNS else grounding_results(runs, shown, columns)
        if results:
            md += [f"## {heading} (not in the paper)", "", grounding_markdown(results, columns), "", note, ""]
    robust = robustness(runs, shown, grounding_results)
    md += robust.markdown()
    buf = io.StringIO()
    if csv_records:
        writer = csv.DictWriter(buf, fieldnames=list(csv_records[0]))
        writer.writeheader()
        writer.writerows(csv_records)
    return Report("\n".join(md).rstrip() + "\n", buf.getvalue(), charted, grounding, test_split, robust)


def summary_run(experiment: str, suite: str) -> str:
    """The id of the suite's one summary run (made the first time)."""
    c = tracking.client()
    exp_id = tracking.get_or_create_experiment(experiment)
    found = c.search_runs(
        [exp_id],
        f"tags.{SUITE_TAG} = '{suite}' and tags.`{KIND_TAG}` = '{SUMMARY}'",
        max_results=1,
        order_by=["attributes.start_time ASC"],
    )
    if found:
        return found[0].info.run_id
    return tracking.create_run(
        experiment, f"report-{suite}", {SUITE_TAG: suite, KIND_TAG: SUMMARY}, source="oia report"
    )


def log_report(experiment: str, suite: str, report: Report) -> str:
    c = tracking.client()
    run_id = summary_run(experiment, suite)
    name = "report" if report.test_split == "test" else f"report-{report.test_split}"
    c.log_text(run_id, report.markdown, f"{name}.md")
    c.log_text(run_id, report.csv, f"{name}.csv")
    c.log_text(run_id, per_class_csv(report.tables), f"{name}-per-class.csv")
    with tempfile.TemporaryDirectory(prefix="oia-report-") as folder:
        write_figures(report, Path(folder))
        c.log_artifacts(run_id, folder, "figures" if report.test_split == "test" else f"figures-{report.test_split}")
    c.set_tag(run_id, REPORT_UPDATED_TAG, time.strftime("%Y-%m-%d %H:%M:%S"))
    c.set_terminated(run_id, "FINISHED")
    return run_id


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="oia report", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--experiment", default=SUITE_EXPERIMENT, help="MLflow experiment (default: %(default)s)")
    parser.add_argument("--suite", default=None, help="suite tag (default: the suite of the newest run)")
    parser.add_argument("--tables", type=int, nargs="+", default=None, help="only these tables (default: all)")
    parser.add_argument("--out", default=None, help="also write the Markdown here (and a .csv beside it)")
    parser.add_argument("--no-log", action="store_true", help="do not log the report to the suite's summary run")
    parser.add_argument(
        "--test-split",
        choices=("test", "sealed"),
        default="test",
        help="the split whose figures to table: test (the dev split, default) or sealed (the runs that scored "
        "the suite's checkpoints on the sealed split)",
    )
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
        report = build_report(args.experiment, suite, tuple(args.tables) if args.tables else None, args.test_split)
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
        name = "report" if args.test_split == "test" else f"report-{args.test_split}"
        print(f"Logged as {name}.md of run {run_id} (suite {suite!r}, experiment {args.experiment!r})", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
