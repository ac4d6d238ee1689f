"""``oia ablations`` (``make ablations``): the paper's Tables 3-6 as MLflow runs, resumable.

    oia ablations [--data DIR] [--seeds 0 1 2] [--suite NAME] [--experiment NAME]
                  [--tables 3 4 ...] [--only ABLATION ...] [--epochs N] [--detector FILE]
                  [--scale auto|demo|paper] [--dry-run] [--no-report] [-- EXTRA CLI ARGS ...]

The tables are the paper's 3-6 and this project's 7 (oracle objects) and 8 (beyond the paper);
all of them by default, ``--tables`` picks some. The oracle rows (table 7) take their boxes
from the data root's ``labels/det_20/det_{split}.json``; on a root without box labels (BDD-OIA
as released) they are skipped with one line saying so, and the suite still succeeds.

Every ablation (a config of :mod:`~oia_lightning.experiments.paper`) x seed is one MLflow run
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
``configs/scale/demo/`` (``run.yaml``, then the file named after each of its components' classes): the small
detector (``fasterrcnn_small_fpn``) with at most 12 objects, as in ``configs/demo.yaml``, so that the suite shares
the demo's feature cache (``--detector FILE``: the demo's detector pre-trained on the scenes' labels; without one a
random detector, whose features carry almost nothing), a narrower global module and selector, more dropout in the
OIA heads and more weight decay (800 scenes), a ResNet-18 from scratch at 64x112 for the ResNet-101 baseline, batch
16, 10 epochs (``--epochs``).
On real data the shipped configs run as they are (plus ``--detector`` and ``EXTRA``).
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

from oia_lightning.data.object_labels import box_label_coverage
from oia_lightning.experiments import paper
from oia_lightning.runtime import launchers, tracking
from oia_lightning.runtime.checkpoints import BEST, DEFAULT_MONITOR, LAST, run_checkpoint
from oia_lightning.runtime.params import class_name
from oia_lightning.runtime.processes import inherited_by_children, run_cli, spread_over_gpus, tail, terminate_children
from oia_lightning.runtime.runs import DONE_METRIC, find_runs, is_done, plan_run, run_tags
from oia_lightning.runtime.tags import DATA_TAG, DETECTOR_TAG, EPOCHS_TAG, FIT_DONE_TAG, MONITOR_TAG, SUITE_EXPERIMENT

CONFIGS = Path("configs")
LOG_DIR = Path("mlruns") / "ablation-logs"

# Demo scale: the synthetic scenes that `make demo` uses (the generator's defaults), small models, few epochs.
DEMO_DATA = Path("data/synthetic")
DEMO_THREADS = 1  # 2 cores shared by the data workers (and often other work): 1 thread per run is faster
# The demo's detector, pre-trained on the scenes' boxes (`make demo` makes it); used when present.
DEMO_DETECTOR_FILE = Path("data/detector/demo.pt")
# The demo scale, as configs: `run.yaml` for every run, `<component class>.yaml` for every config
# that uses that class, composed after the row's config (configs/demo*.yaml list the same files).
DEMO_SCALE = Path("scale") / "demo"  # under the configs folder
DEMO_SCALE_RUN = "run.yaml"
DEMO_SCALE_PARTS = ("backbone", "global_module", "selector", "head", "scene_branch", "geometry")
# Every run of the suite: quiet logs (one file per run) instead of progress bars.
QUIET = ["--trainer.enable_progress_bar", "false"]
TUNED = ["--trainer.callbacks+=oia_lightning.evaluation.thresholds.ValTunedThresholds"]


class SuiteError(Exception):
    """The suite cannot start (bad arguments, another runner holds the suite); the message says why."""


# ------------------------------------------------------------------------- commands
@dataclass
class Suite:
    """Everything that makes the runs' command lines."""

    suite: str
    experiment: str
    data: Path
    demo: bool
    epochs: int | None = None
    detector: str | None = None
    extra: list[str] = field(default_factory=list)
    configs: Path = CONFIGS
    log_dir: Path = LOG_DIR
    use_cache: bool = True
    offline: bool = False  # no backbone downloads weights: random initial weights instead
    test_split: str = "test"  # "sealed": each finished run's checkpoint scored on the sealed split too
    _caches: dict[str, list[str]] = field(default_factory=dict, repr=False)
    _verified: set[str] = field(default_factory=set, repr=False)
    _detector_id: str | None = field(default=None, repr=False)

    def config_path(self, ablation: str) -> Path:
        return self.configs / f"{ablation}.yaml"

    def model_config(self, ablation: str) -> dict:
        from oia_lightning.cli import load_config

        return load_config(self.config_path(ablation)).get("model") or {}

    def _component(self, ablation: str, part: str) -> str:
        """The class name of a model component of the ablation's config ("" for none)."""
        value = self.model_config(ablation).get(part) or {}
        return class_name(value.get("class_path", "")) if isinstance(value, dict) else ""

    def uses_detector(self, ablation: str) -> bool:
        return self._component(ablation, "backbone") == "FasterRCNNBackbone"

    def oracle_objects(self, ablation: str) -> bool:
        """Whether the ablation takes its objects from the box labels (``objects: labels``)."""
        backbone = self.model_config(ablation).get("backbone") or {}
        return (backbone.get("init_args") or {}).get("objects") == "labels"

    def oracle_label_root(self) -> Path:
        """Where the oracle rows read their boxes: ``object_labels`` in EXTRA, else the data root
        (the CLI's default for ``objects: labels``)."""
        flag = "--model.backbone.init_args.object_labels"
        given = [self.extra[i + 1] for i, a in enumerate(self.extra[:-1]) if a == flag]
        return Path(given[-1]) if given else self.data

    def monitor(self, ablation: str) -> str:
        """The val metric that picks the checkpoint: the config's ``checkpoint_monitor`` (as
        ``oia fit`` alone reads it; explanation F1_all for explanations only), else action mF1."""
        from oia_lightning.cli import load_config

        return str(load_config(self.config_path(ablation)).get("checkpoint_monitor") or DEFAULT_MONITOR.metric)

    def scale_files(self, ablation: str) -> list[Path]:
        """The demo-scale config files of an ablation (:data:`DEMO_SCALE`): ``run.yaml``, then the
        file of each of its components' classes that has one; none at paper scale."""
        if not self.demo:
            return []
        folder = self.configs / DEMO_SCALE
        files = [folder / DEMO_SCALE_RUN]
        for part in DEMO_SCALE_PARTS:
            name = self._component(ablation, part)
            if name and (folder / f"{name}.yaml").is_file():
                files.append(folder / f"{name}.yaml")
        return files

    def schedule(self, ablation: str) -> str:
        """``trainer.max_epochs`` as the run gets it (its config, the demo scale, ``--epochs``, then
        ``EXTRA``): part of a run's identity, so that runs of another schedule are never reused."""
        from oia_lightning.cli import load_config

        epochs = None
        for f in [self.config_path(ablation), *self.scale_files(ablation)]:
            epochs = (load_config(f).get("trainer") or {}).get("max_epochs", epochs)
        epochs = self.epochs if self.epochs is not None else epochs
        for i, arg in enumerate(self.extra):
            if arg == "--trainer.max_epochs" and i + 1 < len(self.extra):
                epochs = self.extra[i + 1]
            elif arg.startswith("--trainer.max_epochs="):
                epochs = arg.split("=", 1)[1]
        return str(epochs)

    def check_schedules(self, ablations: list[str]) -> None:
        """Refuse a suite whose existing runs of an ablation trained on another schedule."""
        for ablation in dict.fromkeys(ablations):
            wanted = self.schedule(ablation)
            found = find_runs(self.experiment, self.suite, ablation)
            other = sorted({r.data.tags[EPOCHS_TAG] for r in found if r.data.tags.get(EPOCHS_TAG, wanted) != wanted})
            if other:
                raise SuiteError(
                    f"suite {self.suite!r}: {ablation} has runs of {', '.join(other)} epochs and this command asks "
                    f"{wanted}; a suite's runs share one schedule: name another --suite"
                )

    def scale_args(self, ablation: str) -> list[str]:
        args = [a for f in self.scale_files(ablation) for a in ("--config", str(f))]
        args += ["--data.root", str(self.data)]
        if self.detector and self.uses_detector(ablation):
            args += ["--model.backbone.init_args.weights", self.detector]
        elif self.offline and self._component(ablation, "backbone") in ("FasterRCNNBackbone", "ResNetBackbone"):
            args += ["--model.backbone.init_args.weights", "null"]
        if self.epochs is not None:
            args += ["--trainer.max_epochs", str(self.epochs)]
        return args

    def feature_args(self, ablation: str) -> list[str]:
        """``--data.features DIR``: the frozen detector's outputs, computed once (``oia cache``) and
        read by every run that shares the detector, its weights and the image size. Empty for a
        trainable backbone, with ``use_cache`` off, or when the cache cannot be built (the run
        then runs its detector inline; the reason is printed)."""
        if not self.use_cache or not self.uses_detector(ablation):
            return []
        if ablation not in self._caches:
            args = ["--config", str(self.config_path(ablation)), *self.scale_args(ablation), *self.extra]
            args += ["--data.test_split", self.test_split]  # the sealed splits are cached only when scored
            try:
                from oia_lightning.experiments import cache

                # The first build of the session checks every shard's checksum; later ones their sizes.
                folder = str(cache.ensure_cache(args, verify=not self._verified, progress=False))
            except Exception as err:
                if not (self.demo or is_synthetic(self.data)):  # on real data inline is 12x slower: stop
                    raise SuiteError(
                        f"the feature cache of {ablation} failed ({type(err).__name__}: {err}); "
                        "fix that, or --no-cache to run every detector inline"
                    ) from err
                print(f"      feature cache not used for {ablation}: {type(err).__name__}: {err}", flush=True)
                folder = None
            if folder is not None:
                self._verified.add(folder)
            self._caches[ablation] = ["--data.features", folder] if folder else []
        return self._caches[ablation]

    def detector_id(self) -> str:
        """What the detector configs' weights are: a file's name and sha256 prefix, or "random"."""
        if self._detector_id is None:
            if self.detector and Path(self.detector).is_file():
                from oia_lightning.models.weights import file_sha256

                self._detector_id = f"{Path(self.detector).name}:{file_sha256(self.detector)[:12]}"
            else:
                self._detector_id = self.detector or ("random" if self.demo else "as configured")
        return self._detector_id

    def tags(self, ablation: str, seed: int) -> dict[str, str]:
        tags = {
            **run_tags(self.suite, ablation, seed),
            MONITOR_TAG: self.monitor(ablation),
            EPOCHS_TAG: self.schedule(ablation),
        }
        if self.uses_detector(ablation):
            tags[DETECTOR_TAG] = self.detector_id()
        if self.demo or is_synthetic(self.data):
            tags[DATA_TAG] = "synthetic"
        return tags

    def common_args(self, ablation: str, seed: int, features: bool = True) -> list[str]:
        return [
            "--config",
            str(self.config_path(ablation)),
            "--experiment",
            self.experiment,
            "--run_name",
            tracking.run_name(ablation, seed),
            "--tags",
            json.dumps(self.tags(ablation, seed)),
            "--seed_everything",
            str(seed),
            "--checkpoint_monitor",
            self.monitor(ablation),
            *self.scale_args(ablation),
            *(self.feature_args(ablation) if features else []),
            *QUIET,
            *self.extra,
        ]

    def fit_command(self, ablation: str, seed: int, checkpoint: Path | None = None, features: bool = True) -> list[str]:
        cmd = ["fit", *self.common_args(ablation, seed, features)]
        return cmd + (["--ckpt_path", str(checkpoint)] if checkpoint else [])

    def test_command(self, ablation: str, seed: int, checkpoint: Path, split: str = "test") -> list[str]:
        cmd = ["test", *self.common_args(ablation, seed), *TUNED, "--ckpt_path", str(checkpoint)]
        return cmd + (["--data.test_split", split] if split != "test" else [])

    def log_file(self, ablation: str, seed: int) -> Path:
        return self.log_dir / self.experiment / self.suite / f"{tracking.run_name(ablation, seed)}.log"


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


def is_synthetic(root: Path) -> bool:
    """Whether ``root`` was written by ``oia data synth`` (its README says so)."""
    try:
        return (root / "README.md").read_text(errors="replace").startswith("# Synthetic")
    except OSError:
        return False


def ensure_demo_data(root: Path) -> None:
    from oia_lightning.data.bdd_oia import available_splits

    if available_splits(root):
        return
    from oia_lightning.data.synthetic import generate

    print(f"Making the synthetic scenes in {root} ...", flush=True)
    generate(root)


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
    parser.add_argument("--only", nargs="+", default=None, help="only these ablations (config names)")
    parser.add_argument(
        "--epochs",
        type=int,
        default=None,
        help=f"trainer.max_epochs (demo scale: {CONFIGS / DEMO_SCALE / DEMO_SCALE_RUN}'s)",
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
    )
    missing = [a for a in ablations if not suite.config_path(a).is_file()]
    if missing:
        raise SuiteError(f"no config for {', '.join(missing)} in {suite.configs}/ (run from the repository root)")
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

            epochs = suite.epochs or load_config(suite.configs / DEMO_SCALE / DEMO_SCALE_RUN)["trainer"]["max_epochs"]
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
