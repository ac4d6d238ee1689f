"""The numbers the README and the docs quote are the recorded runs' (docs/results/demo.json, which
`make demo` writes to outputs/demo.json; the suites' reports in docs/results/; the benchmarks' in
benchmarks/results/), so they cannot drift from what the project measured."""

from __future__ import annotations

import json
from pathlib import Path

from oia_lightning.experiments import demo

REPO = Path(__file__).resolve().parents[2]
RECORDED = REPO / "docs" / "results" / "demo.json"
#: The most lines the README may hold: what it is, how to run it, its results, where to read more.
README_LINES = 150


def _demo_page() -> str:
    """docs/demo.md's "What it prints": the recorded demo's output and what it says."""
    return (REPO / "docs" / "demo.md").read_text().split("## What it prints")[1].split("\n## ")[0]


def test_the_readme_is_short():
    lines = (REPO / "README.md").read_text().splitlines()
    assert lines[0] == "# oia-lightning" and len(lines) <= README_LINES, len(lines)


def test_the_demo_page_shows_the_recorded_demo_run():
    results = json.loads(RECORDED.read_text())
    page = _demo_page()
    assert demo.summary(results) in page
    assert results["cpu"] in page  # the demo's timing names its CPU
    assert f"{results['minutes']['total']:.1f} min" in page


def test_the_demo_page_reads_the_recorded_demo_run_right():
    """The demo page's shortfalls and scores are the recorded run's, to the digit."""
    results = json.loads(RECORDED.read_text())
    readme = " ".join(_demo_page().split())  # reflow-proof
    chosen = results["models"][results["chosen"]]
    action = chosen["action_mf1"]
    if action < 0.80:
        assert f"action mF1 {action:.3f} is {0.80 - action:.3f} below 0.80" in readme
    else:
        assert f"action mF1 {action:.3f} meets the 0.80" in readme
    for side in ("left", "right"):  # above "every label always", as the demo is meant to show
        assert f"{side} {chosen[f'action_f1_{side}']:.3f}" in readme
    explanation = chosen["explanation_mf1"]
    if explanation < 0.45:
        assert f"explanation mF1 {explanation:.3f} is {0.45 - explanation:.3f} below 0.45" in readme
    else:
        assert f"explanation mF1 {explanation:.3f} meets the 0.45" in readme
    detector = results["detector"]
    assert (
        f"val mAP@0.5 {detector['val_map_50']:.3f}" in readme
        and f"light colour accuracy {detector['val_colour_acc']:.3f}" in readme
    )
    assert f'"the light is red" test F1 {chosen["explanation_f1_s_traffic_light"]:.3f}' in readme
    minutes = results["minutes"]
    assert f"({minutes['detector']:.1f} of the {minutes['total']:.1f} minutes)" in readme
    paper, beyond = results["models"][next(iter(results["models"]))], chosen
    for key, words in (
        ("grounding_hit1", "overlaps a cause in"),
        ("grounding_hit1_random", "random kept object"),
        ("grounding_hit1_score", "surest box"),
    ):
        assert f"{100 * paper[key]:.1f}%" in readme and f"{100 * beyond[key]:.1f}%" in readme and words in readme, key
    assert f"(ECE {paper['ece_all']:.3f} and {beyond['ece_all']:.3f}" in readme
    areas = [
        f"{m[f'grounding_deletion_auc_{o}']:.3f}" for m in (beyond, paper) for o in ("evidence", "score", "random")
    ]
    assert (
        f"(deletion area {areas[0]} against {areas[1]} and {areas[2]}; the paper's model {', '.join(areas[3:])})"
        in readme
    )
    flips = [f"{100 * m[f'counterfactual/{k}']:.1f}%" for m in (beyond, paper) for k in ("flip_accuracy", "stability")]
    assert f"follows {flips[0]} of the labels an edit changes, and keeps {flips[1]}" in readme
    assert f"(the paper's model {flips[2]} and {flips[3]})" in readme
    assert f"({beyond['counterfactual/pairs']:.0f} edited copies of the test scenes)" in readme


def test_summary_is_what_the_demo_prints():
    results = json.loads(RECORDED.read_text())
    text = demo.summary(results)
    first = text.splitlines()[0]
    assert first.startswith(f"Demo finished in {results['minutes']['total']:.1f} min (") and first.endswith(
        f"on {results['cpu']}."
    )
    for name, model in results["models"].items():
        assert f"{model['action_mf1']:.3f}" in text and name in text


BENCH_SCENE = REPO / "benchmarks" / "results" / "scene_branch.json"


def test_readme_shows_the_measured_cost_of_the_scene_branch():
    r = json.loads(BENCH_SCENE.read_text())
    docs = (REPO / "docs" / "training.md").read_text()
    section = docs.split("**A scene branch that learns.**")[1].split("**Oracle objects.**")[0]
    assert r["command"] in section and r["machine"]["cpu"] in section
    for value in (
        f"{r['scene_frozen_epoch_s']:.1f} s",
        f"{r['scene_branch_epoch_s']:.1f} s",
        f"{r['scene_branch_epoch_vs_frozen']:.1f}x",
        f"{r['scene_frozen_peak_rss_mb']:.0f} MB",
        f"{r['scene_branch_peak_rss_mb']:.0f} MB",
        f"{r['scene_resnet_epoch_s']:.1f} s",
        f"{r['scene_resnet_epoch_vs_frozen']:.1f}x",
        f"{r['scene_resnet_peak_rss_mb']:.0f} MB",
    ):
        assert value in section, value


SUITE = REPO / "docs" / "results" / "suite.csv"
SUITE_PER_CLASS = REPO / "docs" / "results" / "suite-per-class.csv"


def _cell(mean: str, std: str = "") -> str:
    if mean == "":
        return "–"
    return f"{float(mean):.3f}" + (f" ± {float(std):.3f}" if std else "")


def test_the_suite_findings_are_the_recorded_report():
    """docs/tables.md's findings table is the recorded suite's report (docs/results/suite*.csv,
    which `oia report --out docs/results/suite.md` writes), row by row, to the digit."""
    import csv

    rows = {r["ablation"]: r for r in csv.DictReader(SUITE.open()) if r["metrics"] == "test"}
    per_class = {r["ablation"]: r for r in csv.DictReader(SUITE_PER_CLASS.open())}
    docs = (REPO / "docs" / "tables.md").read_text().split("**What it found on the synthetic scenes.**")[1]
    _check_findings_table(docs.split(LONGER)[0], rows, per_class)


LONGER = "**A detector trained longer.**"
#: The suites of docs/tables.md's last section: the demo's detector, then the suite's (15 epochs).
LATER_SUITES = ("resnet-branch", "long-detector", "lr-cut", "lr-cut-long", "adjusted")


def test_the_longer_detector_findings_are_their_recorded_reports():
    """docs/tables.md's last section: a findings table per suite, each its recorded report
    (docs/results/<suite>*.csv), row by row, to the digit."""
    import csv

    section = (REPO / "docs" / "tables.md").read_text().split(LONGER)[1]
    parts = section.split("<!-- suite: ")[1:]
    assert [p.split(" -->")[0] for p in parts] == list(LATER_SUITES)
    for suite, part in zip(LATER_SUITES, parts, strict=True):
        results = REPO / "docs" / "results"
        rows = {
            r["ablation"]: r
            for r in csv.DictReader((results / f"{suite}.csv").open())
            if r["metrics"] == "test" and r["n_seeds"] != "0"
        }
        per_class = {r["ablation"]: r for r in csv.DictReader((results / f"{suite}-per-class.csv").open())}
        _check_findings_table(part, rows, per_class)


def test_the_tables_on_the_demo_s_detector_are_their_recorded_report():
    """docs/tables.md's first suite: its findings table is the recorded report's CSVs
    (docs/results/small-fpn*), and its objects-removed rows are lines of that report."""
    import csv

    section = (REPO / "docs" / "tables.md").read_text().split("<!-- suite: small-fpn -->")[1]
    findings, removed = section.split("**Objects removed**")
    results = REPO / "docs" / "results"
    rows = {r["ablation"]: r for r in csv.DictReader((results / "small-fpn.csv").open()) if r["metrics"] == "test"}
    per_class = {r["ablation"]: r for r in csv.DictReader((results / "small-fpn-per-class.csv").open())}
    _check_findings_table(findings, rows, per_class)
    report = (results / "small-fpn.md").read_text().split("## Objects removed")[1].splitlines()
    table = [
        line
        for line in removed.split("**The paper's model on the new detector**")[0].splitlines()
        if line.startswith("|")
    ]
    assert len(table) >= 6 and all(line in report for line in table)
    # The one-set grounding quoted for three rows: "every true: hit@1 / per label" and its random reference.
    grounding = (results / "small-fpn.md").read_text().split("## Grounding and calibration")[1].split("## ")[0]
    first = next(x for x in grounding.splitlines() if x.startswith("| config"))
    header = [c.strip() for c in first.strip("|").split("|")]
    text = " ".join(removed.split())
    for ablation in ("object_tokens", "top10", "top10_layout_resnet_drop"):
        line = next(x for x in grounding.splitlines() if f"(`{ablation}`)" in x)
        cells = dict(zip(header, (c.strip() for c in line.strip("|").split("|")), strict=True))
        assert f"{cells['every true: hit@1']} / {cells['per label']} (" in text, ablation
        assert f"random {cells['random']}" in text or f"random kept object {cells['random']}" in text, ablation


def _check_findings_table(docs: str, rows: dict, per_class: dict) -> None:
    import re

    shown = {}
    for line in docs.splitlines():
        m = re.match(r"\| .* \(`([^`]+)`\) \| (.+) \|$", line)
        if m and m.group(1) not in shown:
            shown[m.group(1)] = [c.strip() for c in m.group(2).split("|")]
    assert set(shown) == set(rows), "every row of the report, and only those"
    for ablation, cells in shown.items():
        r, p = rows[ablation], per_class[ablation]
        expected = [
            r["n_seeds"],
            _cell(r["val mean"], r["val std"]),
            _cell(r["act mF1 mean"], r["act mF1 std"]),
            _cell(r["L mean"]),
            _cell(r["R mean"]),
            _cell(r["expl mF1 mean"], r["expl mF1 std"]),
            f"{_cell(p['no_l_solid_line mean'])} / {_cell(p['no_r_solid_line mean'])}",
            _cell(p["s_traffic_light mean"]),
        ]
        assert [c.replace("**", "") for c in cells] == expected, ablation


BENCH_FUSED = REPO / "benchmarks" / "results" / "fused_optimizer.json"


def test_speed_page_quotes_the_fused_optimizer_benchmark():
    r = json.loads(BENCH_FUSED.read_text())
    d = r["details"]["fused_optimizer"]
    section = (REPO / "docs" / "speed.md").read_text().split("**The fused optimizer.**")[1].split("## On a GPU")[0]
    section = " ".join(section.split())
    assert r["machine"]["cpu"] in section
    for value in (
        f"{1000 * d['detector_optimizer_step_seconds']['fused']:.0f} ms fused",
        f"{1000 * d['detector_optimizer_step_seconds']['default']:.0f} ms",
        f"({d['detector_optimizer_speedup']:.1f}x)",
        f"{d['step_seconds']['fused']:.3f} s against {d['step_seconds']['default']:.3f} s ({d['speedup']:.2f}x)",
    ):
        assert value in section, value
    # What the page says the configs do, they do.
    for config in ("paper/top10.yaml", "detector/demo.yaml"):
        assert "fused: true" in (REPO / "configs" / config).read_text(), config


BENCH_POOLED = REPO / "benchmarks" / "results" / "pooled_memory.json"


def test_speed_page_quotes_the_pooled_memory_benchmark():
    r = json.loads(BENCH_POOLED.read_text())
    section = (REPO / "docs" / "speed.md").read_text().split("**Slots pooled before gathering.**")[1]
    section = " ".join(section.split("**The fused optimizer.**")[0].split())
    assert r["command"] in section and r["machine"]["cpu"] in section
    for row in r["rows"]:
        assert f"{row['peak_rss_growth_mb']:.0f}" in section and f"{row['slot_maps_mb']:.0f} MB" in section, row
        assert row["variant"] == "maps" or row["largest_tensor_mb"] < row["slot_maps_mb"] / 10, row


def test_the_computed_gpu_times_follow_from_the_configs():
    """docs/speed.md's GPU times are computed (no GPU has run them): the formula
    on the shipped detector config's epochs and the data sets' sizes gives the figures quoted."""
    import yaml

    epochs = yaml.safe_load((REPO / "configs" / "detector" / "bdd100k.yaml").read_text())["trainer"]["max_epochs"]
    train_s_per_image, infer_s_per_image = 0.210 / 2, 0.038  # Detectron2's R50-FPN 1x, per V100
    pretrain_h = 70_000 * epochs * train_s_per_image / 3600
    val_h = 10_000 * epochs * infer_s_per_image / 3600
    cache_min = (16_082 + 2_270 + 4_572) * infer_s_per_image / 60  # BDD-OIA's splits (BDD-OIA-FACTS)
    speed = " ".join((REPO / "docs" / "speed.md").read_text().split())
    assert f"| {pretrain_h:.1f} h |" in speed and f"| {val_h:.1f} h |" in speed and f"| {cache_min:.1f} min |" in speed
    assert f"x {epochs} epochs" in speed


def test_readme_names_every_experiment_the_commands_log_to():
    import yaml

    from oia_lightning.experiments import pipeline
    from oia_lightning.runtime.tags import SUITE_EXPERIMENT

    readme = " ".join((REPO / "README.md").read_text().split())
    names = {
        yaml.safe_load((REPO / "configs" / c).read_text())["experiment"]
        for c in (
            "paper/top10.yaml",
            "demo/demo.yaml",
            "demo/demo_beyond.yaml",
            "detector/demo.yaml",
            "detector/bdd100k.yaml",
        )
    }
    names.add(SUITE_EXPERIMENT)
    for quick in (False, True):
        plan = pipeline.make_plan(
            pipeline.build_parser().parse_args(["--data", "d", "--bdd100k", "b"] + (["--quick"] if quick else []))
        )
        names |= {plan.detector_experiment.removesuffix("-quick"), plan.experiment.removesuffix("-quick")}
        if quick:
            assert plan.experiment.endswith("-quick") and "`-quick` with `QUICK=1`" in readme
    for name in sorted(names):
        assert f"`{name}`" in readme, name


def test_the_explanations_page_defines_the_grounding_and_calibration_numbers_with_their_sources():
    page = " ".join((REPO / "docs" / "explanations.md").read_text().split())
    section = page.split("## Is an explanation grounded, and is a probability a frequency?")[1].split("In detail:")[0]
    for term in (
        "grounding hit@1",
        "random object",
        "detector's best",
        "deletion",
        "cell hit@1",
        "ECE",
        "IoU >= 0.5",
        "fitted on val",
    ):
        assert term in section, term
    assert "Zhang et al. (ECCV 2016)" in section and "Petsiuk et al. (RISE, BMVC 2018)" in section


def test_summary_shows_grounding_and_calibration_once_every_model_has_them():
    results = json.loads(RECORDED.read_text())
    for model in results["models"].values():
        for key in [k for _, k in demo.QUALITY_ROWS] + ["grounding_count"]:
            model.pop(key, None)
    assert "Grounding:" not in demo.summary(results)
    for n, model in enumerate(results["models"].values()):
        model.update(
            {key: 0.1 * (i + 1) + n / 100 for i, (_, key) in enumerate(demo.QUALITY_ROWS)}, grounding_count=40 + n
        )
    text = demo.summary(results)
    assert "40 / 41 explanations scored" in text
    first, second = results["models"]
    assert "  grounding hit@1" in text and f"{results['models'][second]['grounding_hit1']:.3f}" in text
    calibrated = next(line for line in text.splitlines() if line.startswith("    val temperature"))
    assert calibrated.split()[-2:] == ["1.000", "1.010"]  # ECE after the val temperature, both models
    removed = next(line for line in text.splitlines() if line.startswith("    objects removed"))
    assert removed.split()[-2:] == ["0.800", "0.810"]  # the object-caused explanations without objects


def _objects_removed(report: Path) -> dict[str, tuple[float, float]]:
    """{ablation: (object-caused mF1, the same without objects)} from a report's objects-removed table."""
    import re

    table = report.read_text().split("## Objects removed")[1].split("\n\n")[1]
    out = {}
    for line in table.splitlines()[2:]:
        cells = [c.strip() for c in line.strip("|").split("|")]
        ablation = re.search(r"\(`([^`]+)`\)", cells[0]).group(1)
        out[ablation] = (float(cells[3].split()[0]), float(cells[4].split()[0]))
    return out


def test_the_demo_candidate_is_the_best_object_induced_row_by_val():
    """DEMO_BEYOND is, of the rows of the suite on the demo's detector (docs/results/small-fpn.*)
    that are induced by their objects (without them, their object-caused explanation mF1 falls to
    less than half), the one with the best val action mF1: never a choice made on test."""
    import csv

    from tiny import demo_row

    from oia_lightning.experiments.demo import DEMO_BEYOND

    removed = _objects_removed(REPO / "docs" / "results" / "small-fpn.md")
    induced = {a for a, (seen, without) in removed.items() if without < seen / 2}
    rows = {
        r["ablation"]: float(r["val mean"])
        for r in csv.DictReader((REPO / "docs" / "results" / "small-fpn.csv").open())
        if r["metrics"] == "test"
        and r["n_seeds"] == "3"
        and r["ablation"] in induced
        and not r["ablation"].endswith("_oracle")  # oracle objects need the box labels at test time
    }
    (candidate,) = DEMO_BEYOND
    row = demo_row(candidate)
    assert rows[row] == max(rows.values()), (row, rows)
    assert "top10_layout_resnet_drop" in removed and "top10_layout_resnet_drop" not in induced  # the ResNet decides


BENCH_DETECTORS = REPO / "benchmarks" / "results" / "detector_candidates.json"


def test_the_detector_page_quotes_the_candidates_benchmark():
    """docs/detector.md's table of detector candidates is the recorded benchmark's, to the digit."""
    r = json.loads(BENCH_DETECTORS.read_text())
    page = (REPO / "docs" / "detector.md").read_text()
    section = page.split("Why this one.")[1].split("**Against the targets**")[0]
    assert "python benchmarks/detector_candidates.py" in section and r["machine"]["cpu"] in section
    rows = [line for line in section.splitlines() if line.startswith("| ") and "parameters" not in line]
    assert len(rows) == len(r["candidates"])
    for name, c in r["candidates"].items():  # a row each, found by its figures
        last = c["curve"][-1]
        cells = [
            f"{c['parameters_m']} M",
            f"{c['seconds_per_step']:.3f}",
            *(f"{p['map_50']:.3f}" for p in c["curve"]),
            f"{last['ap50_agnostic']:.3f}",
            f"{last['ap50_small']:.3f}",
            f"{last['recall50_top12']:.3f}",
        ]
        assert any(all(f" {cell} " in row.replace("**", " ") for cell in cells) for row in rows), (name, cells)


def test_the_detector_page_quotes_its_check_on_new_scenes():
    """docs/detector.md's "Against the targets" is the recorded check's (docs/results/detector-check.json)."""
    r = json.loads((REPO / "docs" / "results" / "detector-check.json").read_text())
    page = " ".join((REPO / "docs" / "detector.md").read_text().split())
    section = page.split("**Against the targets**")[1].split("**The suite's detector.**")[0]
    v = r["val"]
    minutes, seconds = divmod(round(r["wall_seconds"]), 60)
    assert f"{minutes} min {seconds} s" in section and r["machine"]["cpu"] in section
    for key in ("map_50", "ap50_agnostic", "ap50_small", "recall50_top12", "recall50_top5", "recall50_top10"):
        assert f"{v['val/' + key]:.3f}" in section, key
    assert f"missed by {0.90 - v['val/recall50_top12']:.2f}" in section
    assert f"{v['val/colour_acc']:.3f}" in section and f"{v['val/colour_acc_detected']:.3f}" in section


def test_the_new_detector_suite_is_its_recorded_report():
    """docs/tables.md's "The paper's model on the new detector": the small-detector suite's
    report (docs/results/small-detector.csv and .md), to the digit."""
    import csv
    import re

    results = REPO / "docs" / "results"
    rows = {
        r["ablation"]: r
        for r in csv.DictReader((results / "small-detector.csv").open())
        if r["metrics"] == "test" and r["n_seeds"] == "3"
    }
    grounding = {}
    for line in (results / "small-detector.md").read_text().split("## Grounding and calibration")[1].splitlines():
        m = re.match(r"\| .*\(`([^`]+)`\) \| (.+) \|$", line)
        if m:
            grounding[m.group(1)] = [c.strip() for c in m.group(2).split("|")]
    page = (REPO / "docs" / "tables.md").read_text().split("**The paper's model on the new detector**")[1]
    page = page.split("**What it found on the synthetic scenes.**")[0]
    for objects, name in (("detected", "top10"), ("labelled boxes", "top10_oracle")):
        r, g = rows[name], grounding[name]
        cells = [
            _cell(r["val mean"], r["val std"]),
            _cell(r["act mF1 mean"], r["act mF1 std"]),
            _cell(r["expl mF1 mean"], r["expl mF1 std"]),
            *g[1:2],
            *g[3:6],
        ]
        assert f"| {objects} | " + " | ".join(cells) + " |" in page, name
    assert abs(float(rows["top10"]["act mF1 mean"]) - float(rows["top10_oracle"]["act mF1 mean"])) <= 0.02
    hit1 = f"{100 * float(grounding['top10'][1].split(' ')[0]):.1f}%"
    assert hit1 in page


def test_the_tables_page_s_summary_of_the_tables_is_the_recorded_report():
    """docs/tables.md's "What the paper's tables say": the small-fpn suite's CSV, to the digit."""
    import csv

    rows = {
        r["ablation"]: r
        for r in csv.DictReader((REPO / "docs" / "results" / "small-fpn.csv").open())
        if r["metrics"] == "test" and r["n_seeds"] == "3"
    }
    page = (REPO / "docs" / "tables.md").read_text()
    readme = " ".join(page.split("**What the paper's tables say")[1].split("\n\n")[0].split())
    cell = lambda name, column: _cell(rows[name][f"{column} mean"], rows[name][f"{column} std"])  # noqa: E731
    assert f"test action mF1 {cell('top10', 'act mF1')} and explanation mF1 {cell('top10', 'expl mF1')}" in readme
    assert (
        f"best val action mF1 of the object rows ({_cell(rows['object_tokens']['val mean'], rows['object_tokens']['val std'])})"
        in readme
    )
    tokens, resnet = "object_tokens", "baseline_resnet101"
    assert f"({cell(tokens, 'act mF1')} against {cell(resnet, 'act mF1')})" in readme
    assert f"({cell(tokens, 'expl mF1')} against {cell(resnet, 'expl mF1')})" in readme
    best_object_val = max(float(r["val mean"]) for a, r in rows.items() if a != resnet and not a.endswith("_oracle"))
    assert float(rows[tokens]["val mean"]) == best_object_val


def test_the_detector_page_quotes_the_suite_detectors_curve():
    r = json.loads((REPO / "docs" / "results" / "suite-detector.json").read_text())
    page = " ".join((REPO / "docs" / "detector.md").read_text().split())
    section = page.split("**The suite's detector.**")[1].split("**Training on a CPU.**")[0]
    minutes, seconds = divmod(round(r["wall_seconds"]), 60)
    assert f"{minutes} min {seconds} s" in section and r["machine"]["cpu"] in section
    for key in ("map_50", "ap50_agnostic", "ap50_small", "recall50_top12", "lane_miou"):
        assert " / ".join(f"{p['val/' + key]:.3f}" for p in r["curve"]) in section, key


def test_the_detector_page_shows_the_kept_objects_choice_as_recorded():
    """docs/detector.md's min_objects table is benchmarks/results/kept_objects.json, and the
    shipped demo scale keeps the setting with the best val action mF1."""
    import yaml

    r = json.loads((REPO / "benchmarks" / "results" / "kept_objects.json").read_text())
    page = (REPO / "docs" / "detector.md").read_text().split("**How many objects the OIA models keep.**")[1]
    page = page.split("**The suite's detector.**")[0]
    assert r["machine"]["cpu"] in " ".join(page.split())
    for m, v in r["settings"].items():
        seeds = " / ".join(f"{x['action_mf1']:.3f}" for x in v["seeds"].values())
        assert f"| {m} | {v['kept']:.1f} | {v['recall']:.3f} | {seeds} | {v['val_action_mf1']:.3f} |" in page, m
    best = max(r["settings"].values(), key=lambda v: v["val_action_mf1"])["min_objects"]
    shipped = yaml.safe_load((REPO / "configs" / "paper" / "top10.yaml").read_text())["model"]["backbone"]["init_args"]
    scale = yaml.safe_load((REPO / "configs" / "scale" / "demo" / "FasterRCNNBackbone.yaml").read_text())
    assert scale["model"]["backbone"]["init_args"].get("min_objects", shipped["min_objects"]) == best


def _report_cells(md: str, section: str, ablation: str) -> dict[str, str]:
    """One row of a table of an `oia report` Markdown, by column."""
    part = md.split(section)[1].split("\n## ")[0]
    lines = [line for line in part.splitlines() if line.startswith("|")]
    header = [c.strip() for c in lines[0].strip("|").split("|")]
    line = next(x for x in lines if f"(`{ablation}`)" in x)
    return dict(zip(header, (c.strip() for c in line.strip("|").split("|")), strict=True))


def _sealed_report() -> tuple[str, dict[str, dict[str, str]]]:
    """The sealed suite's report Markdown and its CSV's test rows by ablation."""
    import csv

    results = REPO / "docs" / "results"
    rows: dict[str, dict[str, str]] = {}
    for r in csv.DictReader((results / "sealed-tokens-sealed.csv").open()):
        if r["metrics"] == "test":
            rows.setdefault(r["ablation"], r)
    return (results / "sealed-tokens-sealed.md").read_text(), rows


def _sealed_cells(md: str, ablation: str) -> tuple[dict[str, str], dict[str, str], dict[str, str]]:
    """One row's grounding, objects-removed and counterfactual cells of the sealed report."""
    sections = ("## Grounding and calibration", "## Objects removed", "## Counterfactual scenes")
    g, o, c = (_report_cells(md, s, ablation) for s in sections)
    return g, o, c


def test_the_sealed_rows_are_their_recorded_report():
    """docs/tables.md's sealed-split table: every cell from docs/results/sealed-tokens-sealed.*."""
    md, rows = _sealed_report()
    assert "sealed split" in md.splitlines()[0] and "the **sealed** test split" in md
    section = (REPO / "docs" / "tables.md").read_text().split("<!-- suite: sealed-tokens -->")[1].split("\n## ")[0]
    shown = [line for line in section.splitlines() if line.startswith("| ") and "(`" in line]
    assert len(shown) == 4
    mean = lambda c: c.split(" ±")[0]  # noqa: E731
    for line in shown:
        ablation = line.split("(`")[1].split("`)")[0]
        r = rows[ablation]
        g, o, c = _sealed_cells(md, ablation)
        ground = (
            "–"
            if g["per label"] == "–"
            else f"{mean(g['every true: hit@1'])} / {mean(g['per label'])} ({mean(g['random'])})"
        )
        deletion = (
            "–"
            if g["per label"] == "–"
            else " / ".join(mean(g[k]) for k in ("deletion AUC: evidence", "detector order", "random order"))
        )
        expected = [
            r["n_seeds"],
            _cell(r["val mean"], r["val std"]),
            _cell(r["act mF1 mean"], r["act mF1 std"]),
            _cell(r["expl mF1 mean"], r["expl mF1 std"]),
            ground,
            deletion,
            f"{mean(o['object-caused mF1'])} -> {mean(o['without objects'])}",
            f"{mean(c['flip accuracy'])} / {mean(c['stability'])}",
        ]
        assert [x.strip() for x in line.strip("|").split("|")][1:] == expected, ablation
    tokens, resnet = rows["object_tokens"], rows["baseline_resnet101"]
    text = " ".join(section.split())
    assert f"{float(tokens['expl mF1 mean']):.3f} against {float(resnet['expl mF1 mean']):.3f}" in text
    assert f"missed by {float(resnet['act mF1 mean']) - float(tokens['act mF1 mean']):.3f}" in text


def test_the_readme_s_results_are_the_recorded_sealed_report():
    """The README's results table: each cell from docs/results/sealed-tokens-sealed.* (the CSV's
    test rows, the report's grounding, objects-removed and counterfactual tables), to the digit."""
    md, rows = _sealed_report()
    section = (REPO / "README.md").read_text().split("## Results")[1].split("\n## ")[0]
    assert "sealed split" in section and "docs/results/sealed-tokens-sealed.md" in section
    shown = [line for line in section.splitlines() if line.startswith("| ") and "(`" in line]
    assert [line.split("(`")[1].split("`)")[0] for line in shown] == ["top10", "baseline_resnet101", "object_tokens"]
    mean = lambda c: c.split(" ±")[0]  # noqa: E731
    for line in shown:
        ablation = line.split("(`")[1].split("`)")[0]
        r = rows[ablation]
        g, o, c = _sealed_cells(md, ablation)
        expected = [
            _cell(r["act mF1 mean"], r["act mF1 std"]),
            _cell(r["expl mF1 mean"], r["expl mF1 std"]),
            "–" if g["per label"] == "–" else f"{mean(g['per label'])} ({mean(g['random'])})",
            f"{mean(o['object-caused mF1'])} -> {mean(o['without objects'])}",
            f"{mean(c['flip accuracy'])} / {mean(c['stability'])}",
        ]
        assert [x.strip() for x in line.strip("|").split("|")][1:] == expected, ablation
