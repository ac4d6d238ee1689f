"""``oia paper`` (``make paper``): from the downloaded data to the paper's tables, resumable.

    oia paper --data BDD-OIA --bdd100k BDD100K [--detector FILE] [--seeds 0 1 2] [--epochs N]
              [--jobs N] [--tables 3 4 5 6] [--quick] [--out DIR]

Four steps, each skipped when it is done, so that a re-run goes on where the last one stopped:

1. **data check**: ``oia data check --quick --release`` of the BDD-OIA root, before anything long:
   every split required (a missing test split stops here, not after each run's 50 epochs), each
   split's size set against the release's (16,082 / 2,270 / 4,572, a difference named), images
   missing from more than 1% of a split an error naming some; the pipeline stops here if the
   data cannot be trained on. Then every torchvision weights file the plan will load (the
   detector's ImageNet backbone, the ResNet-101 baseline's) is fetched or found in torch's cache,
   so that an offline machine fails now, once, naming each file and where it belongs.
2. **detector**: Faster R-CNN pre-trained on BDD100K's train boxes (``images/100k/train``,
   ``labels/det_20/det_train.json``; val for mAP, no test split needed) at the paper's settings
   (``configs/detector/bdd100k.yaml``, a checkpoint every 2000 steps), exported to
   ``data/detector/bdd100k.pt``. Kept when that file exists; an interrupted pre-training resumes
   from its last checkpoint; ``--detector FILE`` skips the step.
3. **tables**: ``oia ablations`` at the paper's settings (``--scale paper``) with that detector:
   the frozen detector runs once into the feature cache, each config x seed is an MLflow run
   (finished ones are skipped, interrupted ones resumed), oracle rows only where box labels exist.
4. **report**: the tables beside the paper's numbers, ``OUT/report.md`` (with a CSV and figures).

``--quick`` runs every step offline for a first look and for tests: random initial weights (no
download), one epoch, one seed, Table 4 alone (``QUICK_TABLES``, unless ``--tables``),
``QUICK_STEPS`` detector steps of ``QUICK_DETECTOR_BATCH`` frames and as many val batches, the first
``QUICK_SAMPLES`` frames of each BDD-OIA split (``--data.max_samples``; the feature cache of those
only), every frame at ``QUICK_IMAGE_SIZE`` (half of BDD's 720x1280: a 2-core CPU takes about 3 s a
frame for the detector at full size), its own experiment names, detector file and output folder, so
it never mixes with a real run.
``MLFLOW_TRACKING_URI`` is honoured throughout.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from oia_lightning.runtime import paths, tracking
from oia_lightning.runtime.checkpoints import BEST, LAST, run_checkpoint
from oia_lightning.runtime.params import class_name

DETECTOR_CONFIG = str(paths.config("detector/bdd100k.yaml"))
STEPS = ("data check", "detector", "tables", "report")
# --quick: the detector's steps (of so many frames) and val batches, the frames of each BDD-OIA
# split every run and the cache read, and the size every frame is served at, so that a first look
# takes minutes on any data (under 10 on a 2-core CPU: docs/speed.md).
QUICK_STEPS = 8
QUICK_DETECTOR_BATCH = 2
QUICK_SAMPLES = 32
QUICK_IMAGE_SIZE = (360, 640)
QUICK_TABLES = (4,)  # the branches and the selector: the paper's model and four of its ablations
QUICK_NOTE = (
    f", quick: offline, 1 epoch, Table {' '.join(map(str, QUICK_TABLES))} unless --tables, "
    f"the first {QUICK_SAMPLES} frames of each split at "
    f"{QUICK_IMAGE_SIZE[0]}x{QUICK_IMAGE_SIZE[1]}, {QUICK_STEPS} detector steps "
    "(a first look at the pipeline, never the tables)"
)


@dataclass(frozen=True)
class Plan:
    """What one ``oia paper`` run does: every path and name it uses."""

    data: Path
    bdd100k: Path | None
    detector: Path
    train_detector: bool
    detector_config: str
    detector_experiment: str
    suite: str
    experiment: str
    out: Path
    seeds: tuple[int, ...]
    tables: tuple[int, ...]
    epochs: int | None
    jobs: int
    quick: bool
    trainer: tuple[str, ...] = ()  # --trainer.devices / strategy / precision flags, for every fit and test
    extra: tuple[str, ...] = ()  # after `--`: appended to every OIA run's command line
    launch: tuple[str, ...] = ()  # the suite's launcher options (oia ablations --launcher ...)

    def detector_args(self) -> list[str]:
        args = [
            "--config",
            self.detector_config,
            "--data.root",
            str(self.bdd100k),
            "--experiment",
            self.detector_experiment,
        ]
        if self.quick:  # offline, one short epoch (--epochs is the OIA runs'; otherwise the paper's schedule)
            args += ["--model.weights_backbone", "null", "--trainer.max_epochs", "1"]
            args += ["--trainer.limit_train_batches", str(QUICK_STEPS), "--trainer.limit_val_batches", str(QUICK_STEPS)]
            height, width = QUICK_IMAGE_SIZE  # torchvision's resize: the shorter side, the longer at most
            args += ["--data.batch_size", str(QUICK_DETECTOR_BATCH), "--model.min_size", str(height)]
            args += ["--model.max_size", str(width)]
        return args + list(self.trainer)

    def suite_args(self) -> list[str]:
        args = [
            "--data",
            str(self.data),
            "--scale",
            "paper",
            "--suite",
            self.suite,
            "--experiment",
            self.experiment,
            "--detector",
            str(self.detector),
            "--seeds",
            *map(str, self.seeds),
            "--tables",
            *map(str, self.tables),
            "--jobs",
            str(self.jobs),
            "--no-report",
        ]
        if self.epochs is not None:
            args += ["--epochs", str(self.epochs)]
        if self.quick:
            args += ["--offline"]
        size = f"[{QUICK_IMAGE_SIZE[0]}, {QUICK_IMAGE_SIZE[1]}]"
        quick = ["--data.max_samples", str(QUICK_SAMPLES), "--data.image_size", size] if self.quick else []
        return [*args, *self.launch, "--", *quick, *self.trainer, *self.extra]


def make_plan(args: argparse.Namespace) -> Plan:
    quick = bool(args.quick)
    if args.detector is None and args.bdd100k is None:
        raise SystemExit("error: oia paper needs --bdd100k DIR (BDD100K, to pre-train the detector) or --detector FILE")
    detector = (
        Path(args.detector)
        if args.detector
        else Path("data/detector") / ("bdd100k-quick.pt" if quick else "bdd100k.pt")
    )
    return Plan(
        data=Path(args.data).expanduser(),
        bdd100k=Path(args.bdd100k).expanduser() if args.bdd100k else None,
        detector=detector,
        train_detector=args.detector is None,
        detector_config=args.detector_config,
        detector_experiment="oia-detector-quick" if quick else "oia-detector",
        suite=args.suite or ("paper-quick" if quick else "paper"),
        experiment="oia-paper-quick" if quick else "oia-paper",
        out=Path(args.out or ("outputs/paper-quick" if quick else "outputs/paper")),
        seeds=tuple(args.seeds if args.seeds is not None else ([0] if quick else [0, 1, 2])),
        tables=tuple(args.tables if args.tables is not None else (QUICK_TABLES if quick else (3, 4, 5, 6))),
        epochs=args.epochs if args.epochs is not None else (1 if quick else None),
        jobs=args.jobs,
        quick=quick,
        trainer=tuple(
            a
            for name in ("devices", "strategy", "precision")
            if getattr(args, name) is not None
            for a in (f"--trainer.{name}", str(getattr(args, name)))
        ),
        extra=tuple(args.extra[1:] if args.extra[:1] == ["--"] else args.extra),
        launch=tuple(
            a
            for name in ("launcher", "partition", "gpus_per_job", "timeout_min")
            if getattr(args, name, None) is not None
            for a in (f"--{name.replace('_', '-')}", str(getattr(args, name)))
        ),
    )


def needed_weights(plan: Plan) -> list[tuple[str, str, str]]:
    """The torchvision weights the plan will load, as (architecture, weights name, part): the
    detector's ImageNet backbone when it is pre-trained, and every table row's backbone that names
    torchvision weights (the ResNet baseline); none with ``--quick`` (random weights throughout)."""
    from oia_lightning.cli.config import load_config
    from oia_lightning.experiments import paper

    if plan.quick:
        return []
    needed = []
    if plan.train_detector:
        model = load_config(plan.detector_config).get("model") or {}
        if model.get("weights_backbone"):
            needed.append((model["architecture"], model["weights_backbone"], "weights_backbone"))
    for ablation in paper.ablations(plan.tables):
        backbone = (load_config(paper.config_path(ablation)).get("model") or {}).get("backbone") or {}
        init = backbone.get("init_args") or {}
        weights = init.get("weights")
        if class_name(backbone.get("class_path", "")) == "ResNetBackbone" and weights and not Path(str(weights)).suffix:
            needed.append((init.get("architecture", "resnet101"), str(weights), "weights"))
    return list(dict.fromkeys(needed))


def ensure_weights(plan: Plan) -> str:
    """Fetch (or find cached) every weights file the plan needs, before any long step; one error
    naming each that cannot be had (offline: put the files where it says, or use --quick)."""
    from oia_lightning.errors import WeightsError
    from oia_lightning.models.weights import fetch_named_weights

    found, missing = [], []
    for architecture, weights, part in needed_weights(plan):
        try:
            found.append(str(fetch_named_weights(architecture, weights, part)))
        except WeightsError as err:
            missing.append(str(err))
    if missing:
        raise SystemExit(
            "error: weights the plan needs cannot be downloaded (offline?): "
            + "; ".join(missing)
            + ". Put each file there, or run offline with QUICK=1 (random weights)."
        )
    return f"{len(found)} weights files at hand" + (f" ({', '.join(found)})" if found else "")


def _step(number: int, what: str) -> float:
    print(f"\n[{number}/{len(STEPS)}] {what}", flush=True)
    return time.time()


def _done(start: float, where: str) -> None:
    print(f"      done in {(time.time() - start) / 60:.1f} min: {where}", flush=True)


def ensure_detector(plan: Plan) -> str:
    """Step 1: the detector file, kept, resumed, exported from a finished run or pre-trained."""
    from oia_lightning.cli import detector as detector_cli
    from oia_lightning.cli.checkpoints import run_reference
    from oia_lightning.detector.module import export_checkpoint

    if not plan.train_detector:
        if not plan.detector.is_file():
            raise SystemExit(f"error: --detector {plan.detector} does not exist")
        return f"given, {plan.detector}"
    if plan.detector.is_file():
        return f"kept {plan.detector} (delete it to pre-train again)"
    identity = tracking.run_identity([plan.detector_config], str(plan.bdd100k), 0)
    runs = tracking.matching_runs(plan.detector_experiment, identity)
    args = plan.detector_args()
    if runs:
        run = runs[0]
        best = run_checkpoint(run.info.run_id, BEST)
        if run.info.status == "FINISHED" and best.is_file():
            export_checkpoint(best, plan.detector)
            return f"exported {plan.detector} from the finished run {run.info.run_id}"
        if run_checkpoint(run.info.run_id, LAST).is_file():
            print(f"      resuming the detector run {run.info.run_id} from its last checkpoint", flush=True)
            args += ["--ckpt_path", run_reference(run.info.run_id, LAST)]
    plan.detector.parent.mkdir(parents=True, exist_ok=True)
    detector_cli.fit(args, out=str(plan.detector))
    return f"pre-trained {plan.detector} ({plan.detector_config} on {plan.bdd100k})"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="oia paper", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--data", required=True, help="the BDD-OIA root (lastframe layout)")
    parser.add_argument("--bdd100k", default=None, help="the BDD100K root (images/100k/{train,val}, labels/det_20)")
    parser.add_argument("--detector", default=None, help="a detector file: skip pre-training")
    parser.add_argument(
        "--detector-config", default=DETECTOR_CONFIG, help="the pre-training config (default: %(default)s)"
    )
    parser.add_argument("--seeds", type=int, nargs="+", default=None, help="default: 0 1 2 (--quick: 0)")
    parser.add_argument("--tables", type=int, nargs="+", default=None, help="default: 3 4 5 6 (--quick: 4)")
    parser.add_argument(
        "--epochs", type=int, default=None, help="OIA epochs per run (default: the configs'; --quick: 1)"
    )
    parser.add_argument("--jobs", type=int, default=1, help="runs at a time (default: %(default)s)")
    parser.add_argument("--suite", default=None, help="suite tag (default: paper, or paper-quick)")
    parser.add_argument("--out", default=None, help="report folder (default: outputs/paper, or outputs/paper-quick)")
    parser.add_argument("--quick", action="store_true", help="offline first look: random weights, 1 epoch, 1 seed")
    for name, what in (
        ("devices", "GPUs (or CPUs) per run"),
        ("strategy", "e.g. ddp"),
        ("precision", "e.g. bf16-mixed"),
    ):
        parser.add_argument(f"--{name}", default=None, help=f"trainer.{name} of the detector and every run ({what})")
    parser.add_argument(
        "--launcher", choices=("local", "submitit-local", "slurm"), default=None, help="see oia ablations"
    )
    parser.add_argument("--partition", default=None, help="slurm partition (--launcher slurm)")
    parser.add_argument("--gpus-per-job", type=int, default=None, help="slurm GPUs per job (--launcher slurm)")
    parser.add_argument("--timeout-min", type=int, default=None, help="time limit per job (--launcher slurm)")
    parser.add_argument("extra", nargs=argparse.REMAINDER, help="after `--`: appended to every OIA run's command line")
    return parser


def main(argv: list[str] | None = None) -> int:
    plan = make_plan(build_parser().parse_args(argv))
    from oia_lightning.cli import data as data_commands
    from oia_lightning.experiments import ablations

    print(
        f"oia paper: BDD-OIA {plan.data}, detector {plan.detector}, tables {' '.join(map(str, plan.tables))}, "
        f"seeds {' '.join(map(str, plan.seeds))}{QUICK_NOTE if plan.quick else ''}; "
        f"runs in {tracking.tracking_uri()}",
        flush=True,
    )
    # The data first: a wrong root or a split missing must show in minutes, not after the detector's day.
    start = _step(1, f"data check: oia data check --root {plan.data} --quick --release")
    if data_commands.main(["check", "--root", str(plan.data), "--quick", "--release"]) != 0:
        print(f"oia paper: {plan.data} cannot be trained on (above); fix it and run again.", file=sys.stderr)
        return 1
    _done(start, f"{plan.data} can be trained on")
    start = time.time()
    _done(start, ensure_weights(plan))  # the downloads now too, not when a row's turn comes

    start = _step(2, "detector: pre-train on BDD100K's train boxes (val for mAP), export")
    _done(start, ensure_detector(plan))

    start = _step(3, f"tables: oia ablations {' '.join(plan.suite_args())}")
    rc = ablations.main(plan.suite_args())
    if rc != 0:
        print("oia paper: some runs failed (above); run again to retry them, finished runs are kept.", file=sys.stderr)
        return rc
    _done(start, f"suite {plan.suite!r} in experiment {plan.experiment!r}")

    from oia_lightning.experiments import report

    start = _step(4, f"report: {plan.out / 'report.md'}, with a CSV and a figure per table beside it")
    plan.out.mkdir(parents=True, exist_ok=True)
    rc = report.main(
        [
            "--experiment",
            plan.experiment,
            "--suite",
            plan.suite,
            "--tables",
            *map(str, plan.tables),
            "--out",
            str(plan.out / "report.md"),
        ]
    )
    _done(start, f"{plan.out / 'report.md'}; browse the runs with `make ui`")
    return rc


if __name__ == "__main__":
    sys.exit(main())
