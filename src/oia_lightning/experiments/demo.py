"""``make demo``: pre-train the demo's detector on the synthetic scenes' boxes, light colours and
lane markings (once, kept in ``data/detector/demo.pt``), train the paper's full model and the
candidate models beyond the paper, keep the candidate with the best val action mF1 (its best
checkpoint's; the test split plays no part in the choice), test the paper's model and that one, and
show them side by side with two constant predictions: each label's training-set majority, and every
label always (the better constant for F1 when a label is rare). Says how long each stage took on
which CPU, and writes it all to ``outputs/demo.json``; the test predictions of the shown model with
the better val score, with their evidence, go to a page to browse (``outputs/demo-page/index.html``,
``oia predict --html``), named at the end.

The detector is frozen, so it runs once over the three splits (``oia cache``, keyed on its
weights) and every model trains from its stored outputs."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

from oia_lightning.cli import cli_main
from oia_lightning.data.bdd_oia import read_split
from oia_lightning.evaluation.calibration import CALIBRATED_PREFIX
from oia_lightning.experiments.cache import ensure_cache
from oia_lightning.labels import ACTION_KEYS
from oia_lightning.metrics import all_positive_baseline, majority_baseline
from oia_lightning.runtime import paths, precision, threads, tracking

#: The demo's candidates beyond the paper (suite rows at demo scale); the one with the best val
#: action mF1 is shown. The default is the object-token model (configs/demo/demo_object_tokens.yaml:
#: every explanation that objects cause scored per object and pooled, so that it goes with its
#: objects; its settings chosen on val, docs/explanations.md). Others to pass with --beyond: the
#: scene-layout model with the ResNet-18 scene branch and drop-path on its read-out, its
#: explanations decided by their training odds (configs/demo/demo_resnet_adjusted.yaml; it decides
#: through the ResNet beside its objects: objects removed, it keeps its object-caused explanations),
#: the same without the adjustment (demo_resnet_drop.yaml) or with explanations weighted by their
#: rarity (demo_resnet_balanced.yaml), the scene-layout model alone (demo_beyond.yaml) and the light
#: scene branch (demo_branch.yaml). The configs are the project's (oia_lightning.runtime.paths), from
#: any working folder; the data, the detector and the results are where their options say.
DEMO_CONFIG = str(paths.config("demo/demo.yaml"))
DEMO_BEYOND = (str(paths.config("demo/demo_object_tokens.yaml")),)
DETECTOR = "data/detector/demo.pt"
DETECTOR_CONFIG = str(paths.config("detector/demo.yaml"))
RESULTS = "outputs/demo.json"


def _targets(root: str, split: str) -> tuple[torch.Tensor, torch.Tensor]:
    samples = read_split(root, split).samples
    return (torch.tensor([s.actions for s in samples]), torch.tensor([s.explanations for s in samples]))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m oia_lightning.experiments.demo", description=__doc__)
    parser.add_argument("--data", default="data/synthetic", help="dataset folder (default: %(default)s)")
    parser.add_argument("--config", default=DEMO_CONFIG, help="the paper's model (default: %(default)s)")
    parser.add_argument(
        "--beyond",
        nargs="*",
        default=list(DEMO_BEYOND),
        help="candidate models beyond the paper, the best on val shown (default: %(default)s; none: no flag value)",
    )
    parser.add_argument(
        "--detector",
        default=DETECTOR,
        help="the frozen detector's weights, pre-trained with --detector-config when the file is absent "
        "(default: %(default)s; 'none': a random detector)",
    )
    parser.add_argument(
        "--detector-config", default=DETECTOR_CONFIG, help="its pre-training config (default: %(default)s)"
    )
    parser.add_argument("--results", default=RESULTS, help="where the numbers go (default: %(default)s)")
    parser.add_argument(
        "--no-cache", action="store_true", help="run the detector inline in every epoch (no feature cache)"
    )
    parser.add_argument("overrides", nargs="*", help="extra `oia fit` arguments for every model, after `--`")
    args = parser.parse_args(argv)
    configs = [args.config, *(c for c in args.beyond if c)]
    cpu = f"{precision.cpu_name()} ({threads.available_cores()} cores)"
    fast, why = precision.choose("cpu")
    print(f"Demo on {cpu}; precision where a config says auto: {fast} ({why})", flush=True)
    minutes: dict[str, float] = {}
    detector: dict = {"file": None, "val_map_50": None}
    start = time.time()
    data = ["--data.root", args.data]
    if args.detector != "none":
        detector = pretrain_detector(args.detector, args.detector_config, args.data)
        minutes["detector"] = (time.time() - start) / 60
        data += ["--model.backbone.init_args.weights", args.detector]
    data += args.overrides

    stage = time.time()
    if not args.no_cache:
        features = ensure_cache(["--config", configs[0], *data])  # one cache: both models freeze the same detector
        data += ["--data.features", str(features)]
        minutes["cache"] = (time.time() - stage) / 60
        print(f"Detector outputs cached in {features} ({minutes['cache']:.1f} min)", flush=True)
    stage = time.time()
    runs, val = {}, {}
    for config in configs:
        fit = cli_main(["fit", "--config", config, *data])
        runs[config] = fit.trainer.logger.run_id
        score = fit.trainer.checkpoint_callback.best_model_score
        val[config] = None if score is None else float(score)
    candidates = configs[1:]
    chosen = max(candidates, key=lambda c: val[c] if val[c] is not None else float("-inf")) if candidates else None
    shown = [args.config] + ([chosen] if chosen else [])
    for config in shown:  # only the models shown see the test split
        cli_main(["test", "--config", config, *data, "--ckpt_path", f"run:{runs[config]}/best"])  # this run's
    minutes["models"] = (time.time() - stage) / 60
    stage = time.time()
    # A page of the test predictions of the shown model with the better val score, with their evidence.
    better = max(shown, key=lambda c: val[c] if val[c] is not None else float("-inf"))
    page = Path(args.results).parent / "demo-page"
    cli_main(
        ["predict", "--config", better, *data, "--ckpt_path", f"run:{runs[better]}/best",
         "--output", str(page.with_suffix(".jsonl")), "--html", str(page)]
    )  # fmt: skip
    minutes["page"] = (time.time() - stage) / 60
    minutes["total"] = (time.time() - start) / 60

    metrics = {c: tracking.client().get_run(runs[c]).data.metrics for c in shown}
    train_a, train_e = _targets(args.data, "train")
    test_a, test_e = _targets(args.data, "test")
    base_a, base_e = majority_baseline(train_a, test_a), majority_baseline(train_e, test_e)
    pos_a, pos_e = all_positive_baseline(test_a), all_positive_baseline(test_e)

    constants = {
        "action mF1": (base_a["mf1"], pos_a["mf1"]),
        "action F1_all": (base_a["f1_all"], pos_a["f1_all"]),
        "explanation mF1": (base_e["mf1"], pos_e["mf1"]),
        "explanation F1_all": (base_e["f1_all"], pos_e["f1_all"]),
        **{f"action F1 {k}": (base_a["per_class"][i], pos_a["per_class"][i]) for i, k in enumerate(ACTION_KEYS)},
    }
    results = {
        "cpu": cpu,
        "precision": {"auto": fast, "why": why},
        "minutes": minutes,
        "detector": detector,
        "data": args.data,
        "test_images": len(test_a),
        "models": {
            Path(c).stem: {
                **{k.removeprefix("test/"): v for k, v in metrics[c].items() if k.startswith("test/")},
                **{
                    f"calibrated_{k.split('/', 1)[1]}": v
                    for k, v in metrics[c].items()
                    if k.startswith(f"{CALIBRATED_PREFIX}/")
                },
            }
            for c in shown
        },
        "runs": {Path(c).stem: r for c, r in runs.items()},
        "val_action_mf1": {Path(c).stem: v for c, v in val.items()},
        "chosen": None if chosen is None else Path(chosen).stem,
        "page": {"model": Path(better).stem, "index": str(page / "index.html")},
        "constants": {name: {"majority": float(b), "all_on": float(p)} for name, (b, p) in constants.items()},
    }
    print("\n" + summary(results))
    for config, run_id in runs.items():
        print(f"MLflow run of {paths.shown(config)}: {run_id}")
    print(f"in {tracking.tracking_uri()}. Browse them with:  make ui   (then open http://127.0.0.1:5000)")
    out = Path(args.results)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=1) + "\n")
    print(f"Numbers in {out}")
    print(f"The test predictions of {Path(better).stem} with their evidence, to browse: {page / 'index.html'}")
    return 0


#: The demo's table: (row, metric of the test run) in the order printed.
TABLE_ROWS = (
    ("action mF1", "action_mf1"),
    ("action F1_all", "action_f1_all"),
    ("explanation mF1", "explanation_mf1"),
    ("explanation F1_all", "explanation_f1_all"),
    *((f"action F1 {k}", f"action_f1_{k}") for k in ACTION_KEYS),
)


#: Rows the demo prints when every model shown has them (a model with object slots, on scenes with
#: causes): how its explanations ground (oia_lightning.evaluation.grounding), what is left of the 14
#: explanations objects cause when its objects are removed (oia_lightning.evaluation.faithfulness), how
#: calibrated it is, and whether it follows the counterfactual scenes (oia_lightning.evaluation.counterfactual).
QUALITY_ROWS = (
    ("grounding hit@1", "grounding_hit1"),
    ("  random object", "grounding_hit1_random"),
    ("  detector's best", "grounding_hit1_score"),
    ("grounding hit@3", "grounding_hit3"),
    ("deletion: top", "grounding_deletion_top"),
    ("  random object", "grounding_deletion_random"),
    ("object-caused mF1", "object_explanation_mf1"),
    ("  objects removed", "objects_removed/object_explanation_mf1"),
    ("ECE (25 labels)", "ece_all"),
    ("  val temperature", "calibrated_ece_all"),
    ("cell hit@1", "grounding_cell_hit1"),
    ("  random cell", "grounding_cell_hit1_random"),
    ("every true one: hit@1", "grounding_all_hit1"),
    ("  per label", "grounding_all_hit1_label_mean"),
    ("  random object", "grounding_all_hit1_random"),
    ("deletion AUC", "grounding_deletion_auc_evidence"),
    ("  detector's order", "grounding_deletion_auc_score"),
    ("  random order", "grounding_deletion_auc_random"),
    ("counterfactual flips", "counterfactual/flip_accuracy"),
    ("  stability", "counterfactual/stability"),
)


def summary(results: dict) -> str:
    """What the demo prints at the end, from its results (``outputs/demo.json``)."""
    minutes = results["minutes"]
    stages = ", ".join(f"{k} {v:.1f}" for k, v in minutes.items() if k != "total")
    lines = [f"Demo finished in {minutes['total']:.1f} min ({stages}) on {results['cpu']}."]
    detector = results["detector"]
    if detector["file"]:
        scores = [(name, detector.get(key)) for name, key in DETECTOR_SCORES]
        shown = ", ".join(f"{name} {value:.3f}" for name, value in scores if value is not None) or "mAP not recorded"
        lines.append(f"Detector {detector['file']} ({detector['how']}; val {shown}).")
    names = list(results["models"])
    width = max(9, *(len(n) for n in names))
    chosen, val = results.get("chosen"), results.get("val_action_mf1") or {}
    if chosen:
        others = ", ".join(f"{n} {v:.3f}" for n, v in val.items() if n not in names)
        if others:
            lines.append(
                f"Beyond the paper: {chosen}, the best val action mF1 of the candidates ({val[chosen]:.3f}; {others})."
            )
        else:
            lines.append(
                f"Beyond the paper: {chosen} (val action mF1 {val[chosen]:.3f}; the paper's model {val[names[0]]:.3f})."
            )
    lines.append(f"Test split of {results['data']} ({results['test_images']} images), best checkpoint on val,")
    lines.append("beside two constant predictions: each label's training-set majority, and every label always:")
    lines.append(f"  {'metric':<20} " + " ".join(f"{n:>{width}}" for n in names) + f" {'majority':>9} {'all on':>7}")
    for row, key in TABLE_ROWS:
        const = results["constants"][row]
        lines.append(
            f"  {row:<20} "
            + " ".join(f"{results['models'][n][key]:{width}.3f}" for n in names)
            + f" {const['majority']:9.3f} {const['all_on']:7.3f}"
        )
    quality = [(row, key) for row, key in QUALITY_ROWS if all(key in results["models"][n] for n in names)]
    if quality:
        scored = " / ".join(f"{results['models'][n].get('grounding_count', 0):.0f}" for n in names)
        lines.append(
            f"Grounding: the object each true, predicted explanation leans on most (IoU >= 0.5 with a cause;"
            f" {scored} explanations scored), the 14 object-caused explanations with the objects removed, calibration,"
            " and the counterfactual scenes (flips: a label an edit changes is followed; stability: one it keeps stays):"
        )
        for row, key in quality:
            lines.append(f"  {row:<20} " + " ".join(f"{results['models'][n][key]:{width}.3f}" for n in names))
    return "\n".join(lines)


def pretrain_detector(path: str, config: str, data: str) -> dict:
    """The demo's detector: kept when ``path`` exists, else pre-trained on ``data``'s labels with
    ``config`` and exported there. Returns its file, how it came, its best val mAP@0.5 and its
    heads' val colour accuracy and lane mIoU (None for a head it has not)."""
    from oia_lightning.cli import detector as detector_cli

    if Path(path).is_file():
        print(
            f"Detector {path} kept from an earlier run (delete it, or `make clean-demo`, to pre-train it again).",
            flush=True,
        )
        return {"file": path, "how": "kept", **_recorded(path)}
    print(
        f"Pre-training the detector ({config}) on the boxes, light colours and lane markings of {data} ...", flush=True
    )
    cli, _ = detector_cli.fit(["--config", config, "--data.root", data], out=path)
    score = cli.trainer.checkpoint_callback.best_model_score
    record = {"config": config, "data": data, "val_map_50": None if score is None else float(score)}
    # Its other last val scores (the demo's detector is validated once, at its last epoch).
    for _, key in DETECTOR_SCORES[1:]:
        value = cli.trainer.callback_metrics.get(key.replace("_", "/", 1))
        record[key] = None if value is None else float(value)
    Path(path + ".json").write_text(json.dumps(record) + "\n")
    return {
        "file": path,
        "how": f"pre-trained with {paths.shown(config)}",
        **{k: v for k, v in record.items() if k not in ("config", "data")},
    }


#: The detector's val scores the demo reports, (what it prints, key; ``val_x`` is the metric
#: ``val/x``): its boxes (``oia_lightning.detector.metrics``; the recall at the most objects the demo's
#: OIA models keep) and its heads (``oia_lightning.detector.heads``), on the labelled lights and on
#: the detected ones.
DETECTOR_SCORES = (
    ("mAP@0.5", "val_map_50"),
    ("class-agnostic AP@0.5", "val_ap50_agnostic"),
    ("small-object AP@0.5", "val_ap50_small"),
    ("recall of the labelled objects among the 12 best boxes", "val_recall50_top12"),
    ("light colour accuracy", "val_colour_acc"),
    ("on the detected lights", "val_colour_acc_detected"),
    ("lane mIoU", "val_lane_miou"),
)


def _recorded(path: str) -> dict:
    """What the sidecar of a kept detector recorded: its val mAP@0.5 and its heads' scores."""
    try:
        record = json.loads(Path(path + ".json").read_text())
    except (OSError, ValueError):
        record = {}
    return {k: record.get(k) for _, k in DETECTOR_SCORES}


if __name__ == "__main__":
    sys.exit(main())
