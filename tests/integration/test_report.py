"""`oia report` from a hand-built MLflow store of known metric values: mean, std and delta exact."""

from __future__ import annotations

import csv
import io
import statistics
import uuid

import cv2
import numpy as np
import pytest

from oia_lightning.experiments import paper, report
from oia_lightning.experiments.paper import COLUMNS
from oia_lightning.runtime import runs, tracking
from oia_lightning.runtime.tags import ABLATION_TAG, CHECKPOINT_RUN_TAG, EPOCHS_TAG, KIND_TAG, SEED_TAG, TEST_SPLIT_TAG


def _run(exp, ablation, seed, values=None, status="FINISHED", suite="known", tags=None):
    c = tracking.client()
    run_id = tracking.create_run(exp, f"{ablation}-s{seed}", {**runs.run_tags(suite, ablation, seed), **(tags or {})})
    for key, value in (values or {}).items():
        c.log_metric(run_id, key, value)
    c.log_param(run_id, "data.root", "data/synthetic")
    if status != "RUNNING":
        c.set_terminated(run_id, status)
    return run_id


def _metrics(base: float, prefix: str = "test") -> dict[str, float]:
    """Every report column, column i at base + i / 100."""
    return {f"{prefix}/{metric}": base + i / 100 for i, (_, metric) in enumerate(COLUMNS)}


@pytest.fixture(scope="module")
def store(mlflow_store, tmp_path_factory):
    exp = f"report-{uuid.uuid4().hex[:8]}"
    synthetic = {"data": "synthetic", "detector": "a.pt:1"}
    for seed, base in enumerate((0.50, 0.60, 0.70)):  # top10: 3 seeds
        _run(exp, "top10", seed, {**_metrics(base), **_metrics(base + 0.05, "test_tuned")}, tags=synthetic)
    _run(exp, "top5", 0, _metrics(0.40), tags=synthetic)
    _run(exp, "top5", 1, _metrics(0.42), tags=synthetic)
    _run(exp, "top5", 2, {"val/action_mf1": 0.3}, status="KILLED", tags=synthetic)  # unfinished
    _run(exp, "local_only", 0, _metrics(0.30), tags=synthetic)  # seeds 1 and 2 missing
    _run(exp, "top10", 0, _metrics(0.99), suite="other", tags={"detector": "b.pt:2"})  # another suite: never mixed in
    per_class = {
        "test/explanation_f1_s_traffic_light": 0.9,
        "test/explanation_f1_no_l_solid_line": 0.4,
        "test/action_f1_left": 0.5,
    }
    grounding = {
        "test/grounding_hit1": 0.6,
        "test/grounding_hit3": 0.9,
        "test/grounding_hit1_random": 0.2,
        "test/grounding_hit1_score": 0.3,
        "test/grounding_deletion_top": 0.25,
        "test/grounding_deletion_random": 0.05,
        "test/grounding_count": 100,
        "test/ece_all": 0.08,
        "test_calibrated/ece_all": 0.03,
        "test/objects_kept": 10.0,
        "test/object_explanation_mf1": 0.5,
        "test/objects_removed/object_explanation_mf1": 0.1,
        "test/object_explanation_rate": 0.3,
        "test/objects_removed/object_explanation_rate": 0.05,
        "test/objects_removed/explanation_mf1": 0.2,
        "test/objects_removed/action_mf1": 0.4,
    }
    _run(exp, "top10_layout", 0, {**_metrics(0.45), **per_class, **grounding}, tags=synthetic)
    _run(
        exp,
        "top10_layout",
        1,
        {**_metrics(0.46), **{k: v + 0.1 for k, v in per_class.items()}, **{k: v + 0.1 for k, v in grounding.items()}},
        tags=synthetic,
    )
    return exp


def test_report_values_are_exact(store):
    rep = report.build_report(store, "known")
    rows = list(csv.DictReader(io.StringIO(rep.csv)))
    full = next(r for r in rows if r["metrics"] == "test" and r["table"] == "4" and r["ablation"] == "top10")
    assert full["n_seeds"] == "3" and full["seeds"] == "0 1 2" and full["flags"] == ""
    for i, (column, _) in enumerate(COLUMNS):
        values = [0.50 + i / 100, 0.60 + i / 100, 0.70 + i / 100]
        mean, std = statistics.fmean(values), statistics.stdev(values)
        assert float(full[f"{column} mean"]) == pytest.approx(mean, abs=1e-12)
        assert float(full[f"{column} std"]) == pytest.approx(std, abs=1e-12)
        published = paper.table(4).rows[-1].paper[column]
        assert float(full[f"{column} paper"]) == published
        assert float(full[f"{column} delta"]) == pytest.approx(mean - published, abs=1e-12)

    md = rep.markdown
    # act mF1 is column 4: seeds 0.54, 0.64, 0.74 -> 0.640 +- 0.100; paper 0.718 -> -0.078
    assert (
        "| top-10 (full model) (`top10`) | 3 | 0.600 ± 0.100 | 0.610 ± 0.100 | 0.620 ± 0.100 | 0.630 ± 0.100 | 0.640 ± 0.100 |"
        in md
    )
    assert "| *paper* | | 0.829 | 0.781 | 0.630 | 0.634 | 0.718 | 0.734 | 0.208 | 0.422 |" in md
    assert "| *ours − paper* | | -0.229 | -0.171 | -0.010 | -0.004 | -0.078 | -0.084 | +0.452 | +0.248 |" in md
    # a row without a published number shows a dash, not a difference
    assert "| *paper* | | – | – | – | – | – | – | – | 0.418 |" in md


def test_unfinished_and_missing_are_flagged(store):
    rep = report.build_report(store, "known")
    md = rep.markdown
    assert "| top-5 (`top5`) | 2 ⚠ | 0.410 ± 0.014 |" in md  # the KILLED seed is not averaged in
    assert "`top5` seed 2: unfinished (KILLED, no test metrics)" in md
    assert "`local_only` seeds 1, 2: missing (no run)" in md
    assert "| only local branch (`local_only`) | 1 ⚠ | 0.300 |" in md  # one seed: no std
    assert "`lambda_0` seeds 0, 1, 2: missing (no run)" in md  # a config of the tables with no run at all
    assert "| lambda = 0 (`lambda_0`) | 0 ⚠ | – |" in md


def test_report_states_protocol_data_and_tuned_thresholds(store):
    md = report.build_report(store, "known").markdown
    assert "Synthetic data." in md and "for reference only" in md
    assert "**test** split" in md and "best `val/action_mf1` on **val**" in md
    assert "derived from the multi-label vectors by the rule" in md  # Table 6's single action
    for number in (3, 4, 5, 6):
        assert f"## Table {number}:" in md and f"### Table {number}:" in md
    tuned = md.split("With thresholds tuned on val")[1]
    assert "| top-10 (full model) (`top10`) | 3 | 0.650 ± 0.100 |" in tuned and "*paper*" not in tuned
    assert "0.990" not in md  # the other suite's run
    assert "Detector: `a.pt:1`." in md and "Mixed detectors" not in md


def test_per_class_f1_are_means_over_the_finished_seeds(store):
    rows = list(csv.DictReader(io.StringIO(report.per_class_csv(report.build_report(store, "known").tables))))
    layout = next(r for r in rows if r["ablation"] == "top10_layout")
    assert layout["n_seeds"] == "2"
    assert float(layout["s_traffic_light mean"]) == pytest.approx(0.95) and float(
        layout["no_l_solid_line mean"]
    ) == pytest.approx(0.45)
    assert float(layout["left mean"]) == pytest.approx(0.55) and float(layout["left std"]) == pytest.approx(
        statistics.stdev([0.5, 0.6])
    )
    assert layout["s_obstacle_person mean"] == "" and float(layout["stop mean"]) == pytest.approx(
        0.465
    )  # unlogged: no number, not 0
    killed = next(r for r in rows if r["ablation"] == "top5")
    assert killed["n_seeds"] == "2"  # the unfinished seed adds nothing


@pytest.mark.slow  # seconds: the CLI end to end
def test_report_command_writes_files_and_reuses_one_summary_run(store, in_tmp_cwd, capsys):
    out = in_tmp_cwd / "rep" / "tables.md"
    assert report.main(["--experiment", store, "--suite", "known", "--out", str(out)]) == 0
    assert report.main(["--experiment", store, "--suite", "known", "--out", str(out)]) == 0
    assert out.read_text().startswith("# The paper's tables: suite `known`")
    assert out.with_suffix(".csv").read_text().startswith("metrics,table,row,ablation")
    assert "## Table 3:" in capsys.readouterr().out
    summaries = [r for r in runs.search(store) if r.data.tags.get(KIND_TAG) == "summary"]
    assert len(summaries) == 1 and summaries[0].data.tags["suite"] == "known"
    names = {a.path for a in tracking.client().list_artifacts(summaries[0].info.run_id)}
    assert {"report.md", "report.csv", "report-per-class.csv"} <= names
    assert out.with_name("tables-per-class.csv").read_text().startswith("table,row,ablation,n_seeds,forward mean")
    figures = {f"figures/table{t.number}.png" for t in paper.TABLES} | {"figures/grounding.png"}
    assert {a.path for a in tracking.client().list_artifacts(summaries[0].info.run_id, "figures")} == figures
    for n in (t.number for t in paper.TABLES):  # beside the Markdown too
        assert cv2.imread(str(out.parent / f"tables-table{n}.png")) is not None
    # the summary run is not a suite run: it never shows up as one
    assert all(r.data.tags.get(KIND_TAG) != "summary" for r in runs.find_runs(store, "known"))


def test_report_errors_say_what_exists(store, capsys):
    assert report.main(["--experiment", store, "--suite", "nope", "--no-log"]) == 1
    assert "suites there: " in capsys.readouterr().err
    assert report.main(["--experiment", "no-such-experiment", "--no-log"]) == 1


def test_table_figure_shows_every_row_beside_the_paper(store, tmp_path):
    from oia_lightning.outputs.charts import table_chart

    rep = report.build_report(store, "known")
    assert [p.name for p in report.write_figures(rep, tmp_path)] == [f"table{t.number}.png" for t in paper.TABLES] + [
        "grounding.png"
    ]
    table, results = next((t, r) for t, r in rep.tables if t.number == 3)  # rows with no published numbers
    assert [r.row.ablation for r in results] == [r.ablation for r in table.rows]
    # The bars are the numbers: each row's mean, then the paper's (NaN: no bar) per column.
    columns = ("F", "act mF1", "expl mF1")
    rows = [
        (
            "ours and paper",
            {"F": (0.6, 0.1), "act mF1": (0.64, None), "expl mF1": None},
            {"F": 0.829, "act mF1": None},
            3,
        )
    ]
    ax = table_chart("t", columns, rows).axes[0]
    heights = [b.get_height() for b in ax.patches]
    assert heights == pytest.approx([0.6, 0.64, np.nan, 0.829, np.nan, np.nan], nan_ok=True)
    assert ax.get_xticklabels()[1].get_text() == "act mF1"


def test_table_figures_leave_out_rows_with_nothing_to_draw_and_give_each_row_its_colour(store, tmp_path, monkeypatch):
    from oia_lightning.outputs import charts, viz

    drawn = {}
    monkeypatch.setattr(charts, "table_chart", lambda title, columns, rows, path: drawn.setdefault(path.name, rows))
    rep = report.build_report(store, "known")
    report.write_figures(rep, tmp_path)
    for table, results in rep.tables:
        expected = [r.row.label for r in results if r.seeds or any(v is not None for v in r.row.paper.values())]
        assert [row[0] for row in drawn[f"table{table.number}.png"]] == expected
        assert any(not r.seeds for r in results) or table.number != 8  # the fixture leaves rows of table 8 unrun
    assert max(len(t.rows) for t in paper.TABLES) <= len(viz.ROW_COLOURS)


def test_grounding_and_calibration_table_has_the_rows_that_logged_them(store, tmp_path):
    rep = report.build_report(store, "known")
    md = rep.markdown
    assert "## Grounding and calibration (not in the paper)" in md
    # seeds 0.6 / 0.7 -> 0.650 +- 0.071; scored 100 / 100.1 -> 100
    assert (
        "| + scene layout (`top10_layout`) | 2 | 0.650 ± 0.071 | 0.950 ± 0.071 | 0.250 ± 0.071 | 0.350 ± 0.071 | "
        "0.300 ± 0.071 | 0.100 ± 0.071 | 100 | 0.130 ± 0.071 | 0.080 ± 0.071 | – | – | – | – | – | – | – | – | – |"
    ) in md
    assert "(`top10`) | 3 | 0.6" not in md.split("## Grounding")[1]  # rows without grounding are left out
    assert "pointing game" in md and "RISE" in md
    path = next(p for p in report.write_figures(rep, tmp_path) if p.name == "grounding.png")
    assert cv2.imread(str(path)) is not None


def test_the_objects_removed_table_has_the_rows_that_logged_it(store):
    md = report.build_report(store, "known").markdown
    table = md.split("## Objects removed (not in the paper)")[1]
    header = "| config | n | objects kept | object-caused mF1 | without objects | object-caused predicted |"
    assert table.lstrip().startswith(header)
    # seeds 10 / 10.1, 0.5 / 0.6, 0.1 / 0.2, ...
    assert (
        "| + scene layout (`top10_layout`) | 2 | 10.050 ± 0.071 | 0.550 ± 0.071 | 0.150 ± 0.071 | 0.350 ± 0.071 | "
        "0.100 ± 0.071 | 0.250 ± 0.071 | 0.450 ± 0.071 |"
    ) in table
    assert "(`top10`)" not in table and "loses nothing" in table


def test_a_row_in_two_tables_is_named_in_the_grounding_table_as_where_it_comes_first():
    from types import SimpleNamespace

    from oia_lightning.runtime.runs import DONE_METRIC

    run = SimpleNamespace(
        info=SimpleNamespace(status="FINISHED", start_time=1),
        data=SimpleNamespace(
            tags={ABLATION_TAG: "a", SEED_TAG: "0"}, metrics={DONE_METRIC: 1.0, "test/grounding_hit1": 0.5}
        ),
    )
    rows = [
        paper.Row("a, detected", "a", paper.NONE),
        paper.Row("b", "b", paper.NONE),
        paper.Row("the same", "a", paper.NONE),
    ]
    ((row, seeds, cells),) = report.grounding_results([run], rows)
    assert row.label == "a, detected" and seeds == 1 and cells["hit@1"].values == [0.5]


def test_the_csv_has_the_val_score_that_picked_each_row_s_checkpoints(store):
    c = tracking.client()
    exp = f"report-val-{uuid.uuid4().hex[:8]}"
    for seed, curve in enumerate(([0.5, 0.7, 0.6], [0.4, 0.45, 0.5])):  # best epochs 0.7 and 0.5, not the last
        run_id = _run(exp, "top10", seed, _metrics(0.5), tags={"checkpoint_monitor": "val/action_mf1"})
        for step, value in enumerate(curve):
            c.log_metric(run_id, "val/action_mf1", value, step=step)
    rows = list(csv.DictReader(io.StringIO(report.build_report(exp, "known").csv)))
    full = next(r for r in rows if r["metrics"] == "test" and r["ablation"] == "top10")
    assert full["val monitor"] == "val/action_mf1"
    assert float(full["val mean"]) == pytest.approx(0.6) and float(full["val std"]) == pytest.approx(
        statistics.stdev([0.7, 0.5])
    )


def test_a_loss_monitor_s_checkpoint_score_is_its_lowest(mlflow_store):
    c = tracking.client()
    exp = f"report-loss-{uuid.uuid4().hex[:8]}"
    run_id = _run(exp, "top10", 0, _metrics(0.5), tags={"checkpoint_monitor": "val/loss"})
    for step, value in enumerate([0.5, 0.3, 0.4]):
        c.log_metric(run_id, "val/loss", value, step=step)
    rows = list(csv.DictReader(io.StringIO(report.build_report(exp, "known").csv)))
    full = next(r for r in rows if r["metrics"] == "test" and r["ablation"] == "top10")
    assert full["val monitor"] == "val/loss" and float(full["val mean"]) == pytest.approx(0.3)


def test_runs_of_an_older_suite_tagged_seed_are_read_as_before(mlflow_store):
    """Older suites tagged their runs' seed ``seed``; the suite now writes the CLI's ``oia.seed``
    only, and both are read."""
    exp = f"report-{uuid.uuid4().hex[:8]}"
    old = tracking.create_run(exp, "top10-s1", {"suite": "mixed", "ablation": "top10", "seed": "1"})
    c = tracking.client()
    for key, value in _metrics(0.5).items():
        c.log_metric(old, key, value)
    c.set_terminated(old, "FINISHED")
    new = _run(exp, "top10", 0, _metrics(0.7), suite="mixed")
    assert runs.run_tags("mixed", "top10", 0) == {"suite": "mixed", "ablation": "top10", SEED_TAG: "0"}
    assert [r.info.run_id for r in runs.find_runs(exp, "mixed", "top10", 1)] == [old]
    assert [r.info.run_id for r in runs.find_runs(exp, "mixed", "top10", 0)] == [new]
    md = report.build_report(exp, "mixed").markdown
    assert "2 of 2 runs finished, seeds 0, 1;" in md and "0.600 ± 0.141" in md


def test_report_says_how_many_runs_ran_uncommitted_code(mlflow_store):
    exp = f"report-{uuid.uuid4().hex[:8]}"
    for seed, dirty in enumerate(("false", "true", "true")):
        _run(exp, "top10", seed, _metrics(0.5), tags={tracking.GIT_DIRTY_TAG: dirty, "mlflow.source.git.commit": "abc"})
    md = report.build_report(exp, "known").markdown
    assert "commit(s) abc, 2 run(s) with uncommitted changes to src/ or configs/;" in md
    _run(exp, "top5", 0, _metrics(0.5), suite="clean", tags={tracking.GIT_DIRTY_TAG: "false"})
    assert "uncommitted" not in report.build_report(exp, "clean").markdown


def test_the_sealed_split_is_tabled_from_its_own_runs_and_named(store):
    """A checkpoint scored on the sealed split is a run of its own: the dev tables never mix it in,
    `--test-split sealed` tables only those runs (their val score read from the training run), and the
    protocol line says which split; the counterfactual table comes with the metrics."""
    trained = _run(store, "object_tokens", 0, {**_metrics(0.60), "val/action_mf1": 0.8}, suite="sealing")
    sealed = {TEST_SPLIT_TAG: "sealed", CHECKPOINT_RUN_TAG: trained}
    flips = {
        "test/counterfactual/flip_accuracy": 0.9,
        "test/counterfactual/stability": 0.95,
        "test/counterfactual/pairs": 800,
    }
    _run(store, "object_tokens", 0, {**_metrics(0.20), **flips}, suite="sealing", tags=sealed)
    dev = report.build_report(store, "sealing").markdown
    assert "**test** split" in dev and "0.640 |" in dev and "0.240 |" not in dev
    assert "Counterfactual scenes" not in dev
    md = report.build_report(store, "sealing", test_split="sealed").markdown
    assert "suite `sealing`, sealed split" in md and "the **sealed** test split" in md
    assert "0.240 |" in md and "0.640 |" not in md  # act mF1 of the sealed run only
    rows = list(csv.DictReader(io.StringIO(report.build_report(store, "sealing", test_split="sealed").csv)))
    tokens = next(r for r in rows if r["ablation"] == "object_tokens" and r["metrics"] == "test")
    assert float(tokens["val mean"]) == 0.8  # the val score that picked the checkpoint: the training run's
    assert "## Counterfactual scenes" in md and "| 0.900 | 0.950 |" in md and "| 800 |" in md
    with pytest.raises(report.ReportError, match="--test-split sealed"):
        report.build_report(store, "known", test_split="sealed")


def test_runs_of_different_schedules_in_one_row_are_flagged(store):
    _run(store, "top5", 0, _metrics(0.4), suite="schedules", tags={EPOCHS_TAG: "5"})
    _run(store, "top5", 1, _metrics(0.4), suite="schedules", tags={EPOCHS_TAG: "50"})
    md = report.build_report(store, "schedules").markdown
    assert "`top5` runs of different schedules pooled (epochs 5, 50): not one row" in md


def test_the_report_tables_each_driving_condition(store):
    values = {
        "test/condition/timeofday_night/action_mf1": 0.61,
        "test/condition/timeofday_night/explanation_mf1": 0.31,
        "test/condition/weather_clear/action_mf1": 0.72,
        "test/condition/weather_clear/explanation_mf1": 0.42,
    }
    _run(store, "top10", 0, {**_metrics(0.5), **values}, suite="conditions")
    md = report.build_report(store, "conditions").markdown
    table = md.split("## Driving conditions (not in the paper)")[1]
    assert (
        "| config | n | timeofday_night action | timeofday_night expl | weather_clear action | weather_clear expl |"
        in table
    )
    assert "| 1 | 0.610 | 0.310 | 0.720 | 0.420 |" in table and "never guessed" in table


def test_the_report_tables_and_draws_the_corruptions_against_the_paper_model(store, tmp_path):
    from oia_lightning.evaluation.robustness import corruption_metrics

    def logged(step: float, clean: float = 0.8) -> dict[str, float]:
        """The metrics `oia test --corruptions fog,jpeg` logs for mF1s falling by ``step`` a severity."""
        scores = {
            (k, s): {"action": clean - step * s, "explanation": 0.4} for k in ("fog", "jpeg") for s in range(1, 6)
        }
        return corruption_metrics(scores, {"action": clean, "explanation": 0.5}, frames=6)

    night = {"test/condition/timeofday_night/action_mf1": 0.6, "test/condition/timeofday_night/explanation_mf1": 0.3}
    _run(store, "top10", 0, {**_metrics(0.5), **logged(0.1), **night}, suite="corruptions")
    _run(store, "top10", 1, {**_metrics(0.5), **logged(0.1), **night}, suite="corruptions")
    _run(store, "object_tokens_augmented", 0, {**_metrics(0.6), **logged(0.05)}, suite="corruptions")
    rep = report.build_report(store, "corruptions", tables=(9,))
    md = rep.markdown
    table = md.split("## Image corruptions (not in the paper)")[1]
    assert (
        "| config | n | action clean | action corrupted | action drop | expl clean | expl corrupted | expl drop |"
        in table
    )
    # top10: 0.8 clean, 0.7 .. 0.3 corrupted (mean 0.5, a drop of 0.375), twice
    assert "| full model (top-10) (`top10`) | 2 | 0.800 ± 0.000 | 0.500 ± 0.000 | 0.375 ± 0.000 |" in table
    assert "| fog | jpeg |" in md.split("## Image corruptions by kind, action mF1")[1]
    # Against the paper's model: errors 0.25 .. 0.45 against 0.3 .. 0.7 (sums 1.75 and 2.5), clean 0.2 both.
    mce = md.split("## Image corruptions: action mCE against the paper's model (not in the paper)")[1]
    assert "| full model (top-10) (`top10`) | 1.000 | 1.000 | 1.000 | 1.000 |" in mce
    assert "(`object_tokens_augmented`) | 0.700 | 0.500 | 0.700 | 0.700 |" in mce
    names = [p.name for p in report.write_figures(rep, tmp_path)]
    assert names[-3:] == ["corruptions-action.png", "corruptions-explanation.png", "conditions.png"]
    for name in names[-3:]:
        assert cv2.imread(str(tmp_path / name)) is not None
