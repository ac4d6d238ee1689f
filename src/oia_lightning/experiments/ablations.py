"""``oia ablations`` (``make ablations``): the paper's Tables 3-6 as MLflow runs, resumable.

    oia ablations [--data DIR] [--seeds 0 1 2] [--suite NAME] [--experiment NAME]
                  [--tables 3 4 ...] [--only ABLATION ...] [--epochs N] [--detector FILE]
                  [--scale auto|demo|paper] [--configs DIR] [--dry-run] [--no-report] [-- EXTRA CLI ARGS ...]

The tables are the paper's 3-6 and this project's 7 (oracle objects) and 8 (beyond the paper);
all of them by default, ``--tables`` picks some. The oracle rows (table 7) take their boxes
from the data root's ``labels/det_20/det_{split}.json``; on a root without box labels (BDD-OIA
as released) they are skipped with one line saying so, and the suite still succeeds.

Every ablation (a row of :mod:`~oia_lightning.experiments.paper`, its config there named) x seed is one MLflow run
in one experiment, tagged ``suite``, ``ablation`` and ``oia.seed``. Each run is ``oia fit`` (the checkpoint picked on val)
then ``oia test`` of that run's best checkpoint, logged into the same run, with per-class
thresholds tuned on val logged beside as ``test_tuned/...``. Every CLI call runs in its own
process: a failing run is recorded and the others go on; the summary lists what failed.

Resumable: re-running a suite skips the runs that are finished (FINISHED with test metrics), tests
a run whose fit finished, continues an interrupted run from its ``last.ckpt`` (same run id), and
replaces a run that died before its first checkpoint (it is deleted, so no duplicate remains).
Only one runner per suite at a time (a lock file): a run left RUNNING is therefore a dead one. A
finished run is never retrained, even if the arguments change: name a new ``--suite`` for that.
A run's schedule (``trainer.max_epochs``, tag ``oia.epochs``) is part of its identity: a suite whose
runs trained on other epochs is refused before anything runs. On real data a failed cache stops it.

Without ``--data`` the suite runs at demo scale on the synthetic scenes (``data/synthetic``, made if absent), and so
does it on any other folder of synthetic scenes (``--scale auto``; ``--scale paper`` runs the shipped configs there
as they are), so that it finishes on a 2-core CPU: each shipped config composed with the demo-scale configs under
``configs/scale/demo/`` (``run.yaml``, then the file named after each of its components' classes,
:mod:`oia_lightning.cli.scale`), as the demo's configs compose them (``configs/demo/``): the small
detector (``fasterrcnn_small_fpn``) with at most 12 objects, as in ``configs/demo/demo.yaml``, so that the suite shares
the demo's feature cache (``--detector FILE``: the demo's detector pre-trained on the scenes' labels; without one a
random detector, whose features carry almost nothing), a narrower global module and selector, more dropout in the
OIA heads and more weight decay (800 scenes), a ResNet-18 from scratch at 64x112 for the ResNet-101 baseline, batch
16, 10 epochs (``--epochs``).
On real data the shipped configs run as they are (plus ``--detector`` and ``EXTRA``).

The configs come from the project (:mod:`oia_lightning.runtime.paths`: ``--configs DIR``, else
``$OIA_CONFIGS``, else this checkout's ``configs/``), so the command runs from any folder; the data,
the feature cache, the logs and the report go where their options say (relative to the working folder).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

from oia_lightning.cli.scale import RUN_FILE
from oia_lightning.data.object_labels import box_label_coverage
from oia_lightning.experiments import paper
from oia_lightning.experiments.runner import run_suite, summary
from oia_lightning.experiments.suite import DEMO_DATA, DEMO_DETECTOR_FILE, DEMO_SCALE, Suite, SuiteError, is_synthetic
from oia_lightning.runtime import launchers, paths, tracking
from oia_lightning.runtime.tags import SUITE_EXPERIMENT

DEMO_THREADS = 1  # 2 cores shared by the data workers (and often other work): 1 thread per run is faster


def ensure_demo_data(root: Path) -> None:
    from oia_lightning.data.bdd_oia import available_splits

    if available_splits(root):
        return
    from oia_lightning.data.synthetic import generate

    print(f"Making the synthetic scenes in {root} ...", flush=True)
    generate(root)


def parse_args(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="oia ablations", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--data", default=None, help="BDD-OIA root; without it: demo scale on the synthetic scenes")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument(
        "--suite", default=None, help="the suite tag (default: 'demo' on the synthetic scenes, else 'main')"
    )
    parser.add_argument("--experiment", default=SUITE_EXPERIMENT, help="MLflow experiment (default: %(default)s)")
    parser.add_argument(
        "--tables",
        type=int,
        nargs="+",
        default=None,
        help=f"only these tables (default: all, {' '.join(str(t.number) for t in paper.TABLES)})",
    )
    parser.add_argument(
        "--scale",
        choices=("auto", "demo", "paper"),
        default="auto",
        help="demo: small models for a 2-core CPU; paper: the shipped configs as they are; "
        "auto (default): demo on synthetic scenes (and without --data), paper on real data",
    )
    parser.add_argument("--only", nargs="+", default=None, help="only these ablations (the rows' names)")
    parser.add_argument(
        "--configs",
        default=None,
        help=f"the configs folder (default: ${paths.CONFIGS_ENV}, else the project's, {paths.configs_dir(None)})",
    )
    parser.add_argument(
        "--epochs",
        type=int,
        default=None,
        help=f"trainer.max_epochs (demo scale: {DEMO_SCALE / RUN_FILE}'s under the configs folder)",
    )
    parser.add_argument("--detector", default=None, help="detector weights file for every detector backbone")
    parser.add_argument(
        "--no-cache", action="store_true", help="run the detector inline in every run (no feature cache)"
    )
    parser.add_argument(
        "--offline",
        action="store_true",
        help="random initial weights for every backbone that would download them (the ResNet baseline; "
        "detector rows without --detector)",
    )
    parser.add_argument(
        "--threads",
        type=int,
        default=None,
        help=f"CPU threads per run (OMP_NUM_THREADS; demo scale default: {DEMO_THREADS}, else torch's)",
    )
    parser.add_argument(
        "--jobs",
        type=int,
        default=1,
        help="runs at a time (each its own process; with --threads 1 on a 2-core CPU, 2 jobs finish a suite sooner)",
    )
    sealed = "sealed: also score each finished run's checkpoint on the sealed test split (a run of its own) and report"
    sealed += " from those runs: only for the final tables of a finished piece of work (default: %(default)s)"
    parser.add_argument("--test-split", choices=("test", "sealed"), default="test", help=sealed)
    launchers.add_arguments(parser)
    parser.add_argument("--dry-run", action="store_true", help="print what would run, run nothing")
    parser.add_argument("--no-report", action="store_true", help="do not write the report at the end")
    parser.add_argument("--report-out", default=None, help="report file (default: outputs/ablations-<suite>.md)")
    parser.add_argument("extra", nargs=argparse.REMAINDER, help="after `--`: appended to every run's command line")
    args = parser.parse_args(argv)
    if args.extra and args.extra[0] == "--":
        args.extra = args.extra[1:]
    return args


def build_suite(args: argparse.Namespace) -> tuple[Suite, list[tuple[str, int]]]:
    data = DEMO_DATA if args.data is None else Path(args.data).expanduser()
    demo = args.scale == "demo" or (args.scale == "auto" and (args.data is None or is_synthetic(data)))
    ablations = paper.ablations(tuple(args.tables) if args.tables else None)
    if args.only:
        unknown = sorted(set(args.only) - set(paper.ablations()))
        if unknown:
            raise SuiteError(
                f"unknown ablation(s) {', '.join(unknown)}; the suite's are {', '.join(paper.ablations())}"
            )
        ablations = [a for a in ablations if a in args.only]
    name = args.suite or ("demo" if args.data is None else "main")
    if not name or any(ch in name for ch in "'\"`\\") or name != name.strip():
        raise SuiteError(f"--suite {name!r}: use a name without quotes, backslashes or surrounding spaces")
    suite = Suite(
        suite=name,
        experiment=args.experiment,
        data=data,
        demo=demo,
        epochs=args.epochs,
        detector=args.detector or (str(DEMO_DETECTOR_FILE) if demo and DEMO_DETECTOR_FILE.is_file() else None),
        extra=list(args.extra),
        use_cache=not args.no_cache,
        offline=args.offline,
        test_split=args.test_split,
        configs=paths.configs_dir(args.configs),
    )
    missing = [str(paper.CONFIG_FILES[a]) for a in ablations if not suite.config_path(a).is_file()]
    if missing:
        raise SuiteError(
            f"no {', '.join(missing)} in {suite.configs}/: name the configs folder with --configs DIR "
            f"(or ${paths.CONFIGS_ENV})"
        )
    oracle = [a for a in ablations if suite.oracle_objects(a)]
    if oracle:
        root = suite.oracle_label_root()
        labelled, frames = box_label_coverage(root, data)
        if labelled == 0:
            print(
                f"Oracle rows skipped ({', '.join(oracle)}): no frame of {data} has box labels in {root} "
                f"(labels/det_20/det_{{split}}.json; 0 of {frames} frames).",
                flush=True,
            )
            ablations = [a for a in ablations if a not in oracle]
        else:
            print(
                f"Oracle rows ({', '.join(oracle)}): {labelled} of {frames} frames have box labels in {root}.",
                flush=True,
            )
    # Seed by seed: a suite stopped early has whole tables for its first seeds.
    return suite, [(a, s) for s in args.seeds for a in ablations]


def main(argv: list[str] | None = None) -> int:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    threads = args.threads or (DEMO_THREADS if args.data is None else None)
    if threads:
        import torch

        os.environ["OMP_NUM_THREADS"] = os.environ["MKL_NUM_THREADS"] = str(threads)  # the runs' processes
        torch.set_num_threads(threads)  # this one (the feature cache is built here)
    try:
        suite, jobs = build_suite(args)
        if suite.demo and not args.dry_run:
            ensure_demo_data(suite.data)
        print(
            f"Suite {suite.suite!r}: {len(jobs)} runs into experiment {suite.experiment!r} of {tracking.tracking_uri()}",
            flush=True,
        )
        if suite.demo:
            from oia_lightning.cli import load_config

            epochs = suite.epochs or load_config(suite.configs / DEMO_SCALE / RUN_FILE)["trainer"]["max_epochs"]
            print(
                f"Demo scale ({suite.configs / DEMO_SCALE}) on {suite.data}, {epochs} epochs, detector "
                f"{suite.detector or 'random (no --detector and no ' + str(DEMO_DETECTOR_FILE) + '): its features carry almost nothing'}",
                flush=True,
            )
        start = time.time()
        launcher = launchers.make_launcher(
            args, suite.log_dir / suite.experiment / suite.suite, tracking.tracking_uri()
        )
        parallel = len(jobs) if args.launcher == "slurm" and args.jobs == 1 else args.jobs  # slurm: all queued
        outcomes = run_suite(suite, jobs, args.dry_run, parallel=parallel, launcher=launcher)
    except SuiteError as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(
            "\nInterrupted: the run in progress kept its last checkpoint. Run the same command again to "
            "continue; finished runs are skipped.",
            file=sys.stderr,
        )
        return 130
    print(summary(outcomes, (time.time() - start) / 60), flush=True)
    if not args.no_report and not args.dry_run:
        from oia_lightning.experiments import report

        name = suite.suite if suite.test_split == "test" else f"{suite.suite}-{suite.test_split}"
        out = args.report_out or f"outputs/ablations-{name}.md"
        report.main(
            ["--experiment", suite.experiment, "--suite", suite.suite, "--out", out, "--test-split", suite.test_split]
        )
    return 0 if all(o.ok for o in outcomes) else 1


if __name__ == "__main__":
    sys.exit(main())
