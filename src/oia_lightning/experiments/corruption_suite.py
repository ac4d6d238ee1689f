"""A suite's finished runs scored under image corruptions, into the same runs (``oia report`` then tables them).

    python -m oia_lightning.experiments.corruption_suite [--corruptions all] [--corruption_frames N]
        [oia ablations' arguments: --suite NAME --tables 9 --seeds 0 1 2 --detector FILE ... -- EXTRA]

Give it the arguments the suite was run with (``oia ablations``): each (row, seed) with a finished run
gets ``oia test`` of that run's best checkpoint, as the suite tests it (same configs, scale, feature
cache), plus ``--corruptions`` (:mod:`oia_lightning.evaluation.robustness`). The paper's model
(``top10``) of the same seed goes first and is the other rows' ``--corruption_reference``, so their
runs log the mCE too. A run that has corruption scores already is left alone; one without a finished
run is listed and skipped. ``--dry-run`` prints the commands.
"""

from __future__ import annotations

import argparse
import os
import sys

from oia_lightning.evaluation.robustness import PREFIX
from oia_lightning.experiments import ablations
from oia_lightning.experiments.report_robustness import REFERENCE
from oia_lightning.runtime import tracking
from oia_lightning.runtime.processes import run_cli
from oia_lightning.runtime.runs import find_runs, is_done

SCORED = f"{PREFIX}action_mf1"  # a run with it has been scored under the corruptions


def corruption_commands(suite: ablations.Suite, jobs: list[tuple[str, int]], options: list[str]) -> list:
    """Per (ablation, seed) of ``jobs`` with a finished run and no corruption scores, the reference row
    first within each seed: (ablation, seed, run id, ``oia test`` arguments); and those skipped, with why."""
    order = sorted(jobs, key=lambda j: (j[1], j[0] != REFERENCE))
    references: dict[int, str] = {}
    todo, skipped = [], []
    for ablation, seed in order:
        done = [r for r in find_runs(suite.experiment, suite.suite, ablation, seed) if is_done(r)]
        if not done:
            skipped.append((ablation, seed, "no finished run"))
            continue
        run = done[0]
        if ablation == REFERENCE:
            references[seed] = run.info.run_id
        if SCORED in run.data.metrics:
            skipped.append((ablation, seed, f"run {run.info.run_id} has corruption scores already"))
            continue
        ckpt = tracking.checkpoint_dir(run.info.run_id)
        checkpoint = ckpt / "best.ckpt" if (ckpt / "best.ckpt").is_file() else ckpt / "last.ckpt"
        command = [*suite.test_command(ablation, seed, checkpoint), *options]
        if ablation != REFERENCE and seed in references:
            command += ["--corruption_reference", f"run:{references[seed]}"]
        todo.append((ablation, seed, run.info.run_id, command))
    return todo, skipped


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m oia_lightning.experiments.corruption_suite",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--corruptions", default="all", help="the kinds (default: all)")
    parser.add_argument("--corruption_frames", type=int, default=None, help="test frames per corruption (default: all)")
    own, rest = parser.parse_known_args(sys.argv[1:] if argv is None else argv)
    args = ablations.parse_args(rest)
    threads = args.threads or (ablations.DEMO_THREADS if args.data is None else None)
    if threads:  # as the suite's own runs
        os.environ["OMP_NUM_THREADS"] = os.environ["MKL_NUM_THREADS"] = str(threads)
    options = ["--corruptions", own.corruptions]
    if own.corruption_frames is not None:
        options += ["--corruption_frames", str(own.corruption_frames)]
    try:
        suite, jobs = ablations.build_suite(args)
        suite.use_cache = suite.use_cache and not args.dry_run  # a dry run builds no cache
        todo, skipped = corruption_commands(suite, jobs, options)
    except ablations.SuiteError as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    for ablation, seed, why in skipped:
        print(f"  {ablation} seed {seed}: skipped ({why})", flush=True)
    failed = 0
    for ablation, seed, run_id, command in todo:
        if args.dry_run:
            cache = " [+ --data.features <cache>]" if suite.uses_detector(ablation) and not args.no_cache else ""
            print(f"  {ablation} seed {seed}: oia {' '.join(command)}{cache}", flush=True)
            continue
        log = suite.log_file(ablation, seed).with_suffix(".corruptions.log")
        suite.feature_args(ablation)  # the shared cache built (or checked) before the test's process
        code = run_cli(command, log)
        print(f"  {ablation} seed {seed}: run {run_id}, exit {code}; log {log}", flush=True)
        failed += code != 0
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
