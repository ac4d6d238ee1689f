"""The ablation suite's runs as command lines: for each (ablation, seed), the ``oia fit`` and
``oia test`` arguments, its tags (what the runner finds it by), its scale and its feature cache.

An ablation is a row of :mod:`~oia_lightning.experiments.paper`; its config is the one
``paper.CONFIG_FILES`` names in the suite's configs folder (the project's by default,
:mod:`oia_lightning.runtime.paths`). At demo scale each row's config is followed by the files of
``configs/scale/demo/`` that apply to it (:mod:`oia_lightning.cli.scale`), as ``--config`` files.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

from oia_lightning.cli.scale import component, scale_files
from oia_lightning.experiments import paper
from oia_lightning.runtime import paths, tracking
from oia_lightning.runtime.checkpoints import DEFAULT_MONITOR
from oia_lightning.runtime.runs import find_runs, run_tags
from oia_lightning.runtime.tags import DATA_TAG, DETECTOR_TAG, EPOCHS_TAG, MONITOR_TAG

LOG_DIR = Path("mlruns") / "ablation-logs"
# Demo scale: the synthetic scenes that `make demo` uses (the generator's defaults), small models, few epochs.
DEMO_DATA = Path("data/synthetic")
# The demo's detector, pre-trained on the scenes' boxes (`make demo` makes it); used when present.
DEMO_DETECTOR_FILE = Path("data/detector/demo.pt")
# The demo scale, under the configs folder: composed after each row's config (oia_lightning.cli.scale),
# as the demo's configs compose it (configs/demo/, `scale: ../scale/demo`).
DEMO_SCALE = Path("scale") / "demo"
# Every run of the suite: quiet logs (one file per run) instead of progress bars.
QUIET = ["--trainer.enable_progress_bar", "false"]
TUNED = ["--trainer.callbacks+=oia_lightning.evaluation.thresholds.ValTunedThresholds"]


class SuiteError(Exception):
    """The suite cannot start (bad arguments, another runner holds the suite); the message says why."""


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
    configs: Path = field(default_factory=paths.configs_dir)  # the project's, whatever the working directory
    log_dir: Path = LOG_DIR
    use_cache: bool = True
    offline: bool = False  # no backbone downloads weights: random initial weights instead
    test_split: str = "test"  # "sealed": each finished run's checkpoint scored on the sealed split too
    _caches: dict[str, list[str]] = field(default_factory=dict, repr=False)
    _verified: set[str] = field(default_factory=set, repr=False)
    _detector_id: str | None = field(default=None, repr=False)

    def config_path(self, ablation: str) -> Path:
        return paper.config_path(ablation, self.configs)

    def config(self, ablation: str) -> dict:
        """The ablation's config, its ``base:`` chain merged."""
        from oia_lightning.cli import load_config

        return load_config(self.config_path(ablation))

    def model_config(self, ablation: str) -> dict:
        return self.config(ablation).get("model") or {}

    def _component(self, ablation: str, part: str) -> str:
        """The class name of a model component of the ablation's config ("" for none)."""
        return component(self.config(ablation), part)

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
        return str(self.config(ablation).get("checkpoint_monitor") or DEFAULT_MONITOR.metric)

    def scale_files(self, ablation: str) -> list[Path]:
        """The demo-scale config files of an ablation (:data:`DEMO_SCALE`): ``run.yaml``, then the
        file of each of its components' classes that has one; none at paper scale."""
        return scale_files(self.config(ablation), self.configs / DEMO_SCALE) if self.demo else []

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


def is_synthetic(root: Path) -> bool:
    """Whether ``root`` was written by ``oia data synth`` (its README says so)."""
    try:
        return (root / "README.md").read_text(errors="replace").startswith("# Synthetic")
    except OSError:
        return False
