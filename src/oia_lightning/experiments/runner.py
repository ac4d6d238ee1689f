"""The ablation suite's runner: brings each (ablation, seed) of a :class:`~oia_lightning.experiments.suite.Suite`
to "finished with test metrics", doing only what is missing (``oia ablations``' docstring says how
it resumes), one runner per suite at a time, a run at a time or several, and sums up what happened.
"""

from __future__ import annotations

import os
import signal
import time
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from oia_lightning.experiments.suite import Suite, SuiteError
from oia_lightning.runtime import tracking
from oia_lightning.runtime.checkpoints import BEST, LAST, run_checkpoint
from oia_lightning.runtime.processes import inherited_by_children, run_cli, spread_over_gpus, tail, terminate_children
from oia_lightning.runtime.runs import DONE_METRIC, find_runs, is_done, plan_run
from oia_lightning.runtime.tags import FIT_DONE_TAG


@dataclass
class Outcome:
    ablation: str
    seed: int
    action: str  # skip | test | resume | new | dry-run
    ok: bool
    run_id: str | None = None
    seconds: float = 0.0
    detail: str = ""


def execute(suite: Suite, ablation: str, seed: int, dry_run: bool = False, runner=run_cli) -> Outcome:
    """Bring one (ablation, seed) to "finished with test metrics", doing only what is missing; with
    ``suite.test_split`` sealed, then its checkpoint scored on the sealed split (once)."""
    out = _execute_dev(suite, ablation, seed, dry_run, runner)
    if suite.test_split == "test" or not out.ok or dry_run:
        return out
    return _execute_split(suite, ablation, seed, out, runner)


def _execute_split(suite: Suite, ablation: str, seed: int, dev: Outcome, runner) -> Outcome:
    """Score the finished run ``dev``'s checkpoint on ``suite.test_split`` in a run of its own."""
    start = time.time()
    split, code, log = suite.test_split, 0, suite.log_file(ablation, seed).with_suffix(f".{suite.test_split}.log")
    if not any(is_done(r) for r in find_runs(suite.experiment, suite.suite, ablation, seed, split)):
        checkpoint = run_checkpoint(dev.run_id, BEST, fallback=LAST)
        suite.feature_args(ablation)
        code = runner(suite.test_command(ablation, seed, checkpoint, split), log)
        dev.action, dev.seconds = f"{dev.action} + {split}", dev.seconds + time.time() - start
    if code != 0 or not any(is_done(r) for r in find_runs(suite.experiment, suite.suite, ablation, seed, split)):
        dev.ok = False
        dev.detail = "; ".join(filter(None, [dev.detail, f"{split} test failed (exit {code}); log {log}"]))
    return dev


def _execute_dev(suite: Suite, ablation: str, seed: int, dry_run: bool, runner) -> Outcome:
    start = time.time()
    plan = plan_run(find_runs(suite.experiment, suite.suite, ablation, seed))
    out = Outcome(ablation, seed, plan.action, True, plan.run_id)
    notes = [f"ignored duplicate runs {', '.join(plan.duplicates)}"] if plan.duplicates else []
    if dry_run or plan.action == "skip":
        out.action = plan.action if not dry_run else f"{plan.action} (dry run)"
        if dry_run and plan.action != "skip":
            cache = " [+ --data.features <cache>]" if suite.use_cache and suite.uses_detector(ablation) else ""
            command = (
                suite.fit_command(ablation, seed, plan.checkpoint, features=False)
                if plan.action != "test"
                else ["test", "..."]
            )
            notes.append(f"\n        oia {' '.join(command)}{cache}")
        out.detail = "; ".join(notes)
        return out
    c = tracking.client()
    for run_id in plan.stale:  # died before its first checkpoint: nothing to continue
        c.delete_run(run_id)
        notes.append(f"deleted run {run_id} (no checkpoint)")
    log = suite.log_file(ablation, seed)
    run_id, checkpoint = plan.run_id, plan.checkpoint
    suite.feature_args(ablation)  # build (or check) the shared feature cache before the run's processes
    if plan.action in ("new", "resume"):
        code = runner(suite.fit_command(ablation, seed, checkpoint if plan.action == "resume" else None), log)
        if run_id is None:
            runs = find_runs(suite.experiment, suite.suite, ablation, seed)
            run_id = runs[0].info.run_id if runs else None
        out.run_id = run_id
        if code != 0 or run_id is None:
            out.ok = False
            out.detail = "; ".join(notes + [f"fit failed (exit {code}); log {log}"])
            out.seconds = time.time() - start
            return out
        c.set_tag(run_id, FIT_DONE_TAG, "true")
        checkpoint = run_checkpoint(run_id, BEST, fallback=LAST)
    code = runner(suite.test_command(ablation, seed, checkpoint), log)
    out.seconds = time.time() - start
    if code != 0:
        out.ok = False
        notes.append(f"test failed (exit {code}); log {log}")
    elif not is_done(c.get_run(run_id)):
        out.ok = False
        notes.append(f"test ran but run {run_id} has no {DONE_METRIC}; log {log}")
    if log.is_file() and run_id:
        try:
            c.log_artifact(run_id, str(log))
        except Exception:  # noqa: BLE001 - a missing log artifact must not fail the run
            pass
    out.detail = "; ".join(notes)
    return out


# ---------------------------------------------------------------------------- suite
@contextmanager
def suite_lock(experiment: str, suite: str):
    """Hold ``mlruns/.ablations-<experiment>-<suite>.lock`` for the suite's lifetime."""
    import fcntl

    path = Path("mlruns") / f".ablations-{experiment}-{suite}.lock"
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a+") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            f.seek(0)
            raise SuiteError(
                f"another runner of suite {suite!r} (experiment {experiment!r}) is running: {f.read().strip()}"
            ) from None
        f.seek(0)
        f.truncate()
        f.write(f"pid {os.getpid()}\n")
        f.flush()
        # No explicit unlock: closing the file releases the lock once no run's process holds it.
        with inherited_by_children(f.fileno()):
            yield


def run_suite(
    suite: Suite, jobs: list[tuple[str, int]], dry_run: bool = False, runner=run_cli, parallel: int = 1, launcher=None
) -> list[Outcome]:
    """Bring every (ablation, seed) of ``jobs`` to finished; ``parallel`` runs at a time (in order of
    ``jobs``; the feature caches are built first, one at a time), each here or as a job of
    ``launcher`` (:mod:`oia_lightning.runtime.launchers`)."""

    worked: list[float] = []  # minutes of each run that trained or tested, for the time left

    def one(i: int, ablation: str, seed: int) -> Outcome:
        print(f"[{i}/{len(jobs)}] {ablation} seed {seed} ... (log {suite.log_file(ablation, seed)})", flush=True)
        try:
            call = (execute, suite, ablation, seed, dry_run, runner)
            out = launcher(*call) if launcher is not None and not dry_run else execute(*call[1:])
        except Exception as err:  # noqa: BLE001 - one broken run must not stop the suite
            out = Outcome(ablation, seed, "error", False, detail=f"{type(err).__name__}: {err}")
        state = "ok" if out.ok else "FAILED"
        if out.action != "skip":
            worked.append(out.seconds / 60)
        left = (len(jobs) - i) * sum(worked) / len(worked) / max(parallel, 1) if worked else 0.0
        print(
            f"[{i}/{len(jobs)}] {ablation} seed {seed} {out.action}: {state} ({out.seconds / 60:.1f} min) "
            f"run {out.run_id or '-'} {out.detail}" + (f" [about {left:.0f} min left]" if left else ""),
            flush=True,
        )
        if not out.ok and out.detail and "log " in out.detail:
            print(tail(suite.log_file(ablation, seed)), flush=True)
        return out

    suite.check_schedules([a for a, _ in jobs])
    with suite_lock(suite.experiment, suite.suite):
        for ablation in dict.fromkeys(a for a, _ in jobs if not dry_run):
            suite.feature_args(ablation)  # every cache first, one at a time (on real data a failure stops here)
        if parallel <= 1 or dry_run:
            return [one(i, a, s) for i, (a, s) in enumerate(jobs, 1)]
        previous = signal.signal(signal.SIGTERM, terminate_children)
        try:
            with ThreadPoolExecutor(parallel, initializer=None if launcher else spread_over_gpus(parallel)) as pool:
                futures = [pool.submit(one, i, a, s) for i, (a, s) in enumerate(jobs, 1)]
                try:
                    return [f.result() for f in futures]
                except KeyboardInterrupt:
                    for f in futures:  # the running ones finish saving (their processes got the signal too)
                        f.cancel()
                    raise
        finally:
            signal.signal(signal.SIGTERM, previous)


def summary(outcomes: list[Outcome], minutes: float) -> str:
    lines = [f"\nSuite finished in {minutes:.1f} min: {sum(o.ok for o in outcomes)}/{len(outcomes)} runs ok."]
    lines.append(f"  {'ablation':<20} {'seed':>4}  {'action':<18} {'result':<7} {'min':>5}  run")
    for o in outcomes:
        lines.append(
            f"  {o.ablation:<20} {o.seed:>4}  {o.action:<18} {'ok' if o.ok else 'FAILED':<7} {o.seconds / 60:5.1f}  {o.run_id or '-'}"
        )
    failed = [o for o in outcomes if not o.ok]
    if failed:
        lines.append("Failed:")
        lines += [f"  {o.ablation} seed {o.seed}: {o.detail}" for o in failed]
    return "\n".join(lines)
