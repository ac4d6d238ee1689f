"""``oia``: the Lightning CLI (fit, validate, test, predict) plus the project's own commands.

    oia fit --config configs/top10.yaml [--trainer.max_epochs 5 ...]
    oia fit --config configs/top10.yaml --ckpt_path last     # resume into the same MLflow run
    oia test --config configs/top10.yaml --ckpt_path best    # test the best checkpoint, same run
                                                             # (figures logged: see callbacks.TestFigures)
    # `last`/`best`: of the one training run of the same config files, data root and seed;
    # `--ckpt_path run:<id>[/last|/best]` picks a run, a file path a checkpoint.
    oia predict --config configs/top10.yaml --ckpt_path best --output preds.jsonl [--render DIR]
        [--data.images DIR] [--thresholds FILE.json] [--feature_maps FILE.png]   # see callbacks.py
    oia data check|stats|synth ...
    oia detector fit|validate|test|export ...   oia cache ...   oia ablations ...   oia report ...

Config files may start with ``base: other.yaml`` (a path relative to the file): the base is
loaded first and the file's keys are merged over it (omegaconf), so an ablation lists only what
it changes. ``${...}`` interpolation works within the merged file.
"""

from __future__ import annotations

import importlib
import os
import sys
import warnings
from pathlib import Path
from typing import Any

import yaml
from lightning.pytorch import Trainer
from lightning.pytorch.callbacks import ModelCheckpoint
from lightning.pytorch.cli import LightningCLI

from oia_lightning.data.datamodule import OIADataModule, test_split_of
from oia_lightning.errors import KNOWN_ERRORS, DetectorMismatchError, UsageError
from oia_lightning.evaluation.measurements import add_measurement_arguments, measurements
from oia_lightning.models.detector_record import DETECTOR_KEY, find_recorded_detector
from oia_lightning.models.oia_module import OIAModule
from oia_lightning.models.weights import file_sha256
from oia_lightning.outputs.callbacks import LearningRates, PredictionWriter, add_predict_arguments
from oia_lightning.runtime import precision, threads, tracking
from oia_lightning.runtime.compat import check_cli_hooks
from oia_lightning.runtime.runs import CHECKPOINT_RUN_TAG, TEST_SPLIT_TAG

BASE_KEY = "base"
WEIGHTS_ARG = "--model.backbone.init_args.weights"
CHECKPOINT_ALIASES = ("last", "best")
RUN_PREFIX = "run:"  # --ckpt_path run:<id>[/last|/best]
# Model arguments that may change between a checkpoint and the config resuming or testing it.
# (The frozen detector's weights and seed are checked by the model: see OIAModule.check_detector.)
_NON_ARCHITECTURE_KEYS = {"weights", "precision", "seed"}
# Switches that change what a trained model computes at evaluation, not its weights (an ablation of
# a checkpoint, LayoutOIAHead's read-out alone): not architecture, and a test with one set gets a
# run of its own, so that the checkpoint's run keeps the test metrics of the model as trained.
_ABLATION_SWITCHES = {"scene_logits_alone"}
# Arguments the components no longer take, which older checkpoints still record (the heads'
# label counts, which were always the labels' own).
_RETIRED_KEYS = {"num_actions", "num_explanations"}
_ABSENT = object()  # an argument a record leaves out


# --------------------------------------------------------------------------- configs
def load_config(path: str | Path, _seen: tuple[Path, ...] = ()) -> dict:
    """A config file with its ``base:`` chain merged (interpolations left for the CLI to resolve).

    ``base:`` names one file or a list of files (relative to this one), merged in order, this
    file's own keys last."""
    from omegaconf import OmegaConf

    path = Path(path)
    if not path.is_file():
        raise UsageError(f"Config file {path} does not exist.")
    if path.resolve() in _seen:
        raise UsageError(f"Config {path} includes itself through `{BASE_KEY}:`.")
    try:
        conf = OmegaConf.load(path)
    except Exception as err:  # yaml and omegaconf errors alike
        raise UsageError(f"Cannot read config {path}: {err}") from err
    data = OmegaConf.to_container(conf, resolve=False) or {}
    base = data.pop(BASE_KEY, None)
    if base is None:
        return data
    merged: dict = {}
    for name in base if isinstance(base, list) else [base]:
        merged = merge_configs(merged, load_config(path.parent / str(name), _seen + (path.resolve(),)))
    return merge_configs(merged, data)


def merge_configs(base: dict, override: dict) -> dict:
    """Deep-merge ``override`` into ``base``. A component whose ``class_path`` changes is
    replaced whole, so the new class never receives the old one's ``init_args``."""
    out = dict(base)
    for key, value in override.items():
        old = out.get(key)
        same_class = not (isinstance(value, dict) and "class_path" in value) or (
            isinstance(old, dict) and old.get("class_path") == value["class_path"]
        )
        if isinstance(value, dict) and isinstance(old, dict) and same_class:
            out[key] = merge_configs(old, value)
        else:
            out[key] = value
    return out


def expand_configs(args: list[str]) -> tuple[list[str], list[str]]:
    """Replace each ``--config FILE`` (or ``-c FILE``, the Lightning CLI's short form) by its merged
    content, with ``trainer.precision: auto`` resolved (:mod:`oia_lightning.runtime.precision`); returns
    (args, config file names)."""
    out: list[str | dict] = []
    names = []
    i = 0
    while i < len(args):
        arg = args[i]
        if arg in ("--config", "-c") or arg.startswith(("--config=", "-c=")):
            if "=" in arg:
                value = arg.split("=", 1)[1]
            elif i + 1 < len(args):
                i += 1
                value = args[i]
            else:
                raise UsageError("--config needs a file name")
            names.append(value)
            out += ["--config", load_config(value)]
        else:
            out.append(arg)
        i += 1
    _resolve_auto_precision(out)
    return [a if isinstance(a, str) else yaml.safe_dump(a, sort_keys=False) for a in out], names


def _trainer_settings(args: list[str | dict], key: str) -> list[tuple[int, str | None]]:
    """Where ``trainer.<key>`` is set, in order: (index in ``args``, value); a config's value is
    at the config's index, a command line's ``--trainer.<key> V`` at the value's."""
    found = []
    flag = f"--trainer.{key}"
    for i, arg in enumerate(args):
        if isinstance(arg, dict):
            trainer = arg.get("trainer")
            if isinstance(trainer, dict) and key in trainer:
                found.append((i, None if trainer[key] is None else str(trainer[key])))
        elif arg == flag and i + 1 < len(args) and isinstance(args[i + 1], str):
            found.append((i + 1, args[i + 1]))
        elif arg.startswith(flag + "="):
            found.append((i, arg.split("=", 1)[1]))
    return found


def _resolve_auto_precision(args: list[str | dict]) -> None:
    """Replace every ``trainer.precision: auto`` in ``args`` (config dicts and flags) in place by
    the precision this machine runs fastest; said in one line when ``auto`` is the one in force."""
    settings = _trainer_settings(args, "precision")
    autos = [i for i, v in settings if v == precision.AUTO]
    if not autos:
        return
    accelerators = _trainer_settings(args, "accelerator")
    accelerator = accelerators[-1][1] if accelerators else None
    chosen = precision.resolve(precision.AUTO, accelerator, quiet=settings[-1][1] != precision.AUTO)
    for i in autos:
        if isinstance(args[i], dict):
            args[i]["trainer"]["precision"] = chosen
        elif args[i].startswith("--trainer.precision="):
            args[i] = f"--trainer.precision={chosen}"
        else:
            args[i] = chosen


# Model keys that decide the shape of the weights (components) or how outputs become decisions.
ARCHITECTURE_PARTS = ("backbone", "global_module", "scene_branch", "selector", "geometry", "head")
DECISION_KEYS = ("action_loss",)  # softmax: one action by argmax; bce: each action by threshold


def _defaults(class_path: str | None) -> dict[str, Any]:
    """The keyword defaults of the class ``class_path`` names ({} where it cannot be imported)."""
    import inspect

    module, _, name = str(class_path).rpartition(".")
    try:
        cls = getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError, ValueError):
        return {}
    params = inspect.signature(cls).parameters.values()
    return {p.name: p.default for p in params if p.default is not inspect.Parameter.empty}


def _is_default(value: Any, defaults: dict[str, Any], key: str) -> bool:
    if key not in defaults:
        return False
    default = defaults[key]
    return value == (list(default) if isinstance(default, tuple) else default)


def _architecture(model_config: dict) -> dict:
    """The parts of a model config that decide the shape of its weights and its decision rule.

    A component's arguments at their class's defaults are left out, so that a checkpoint saved
    before an argument was added (its record lacks it; it trained with what the default does) is
    the same model as a config that leaves it at the default."""
    arch = {}
    for part in ARCHITECTURE_PARTS:
        value = model_config.get(part)
        if isinstance(value, dict):
            skip = _NON_ARCHITECTURE_KEYS | _RETIRED_KEYS | _ABLATION_SWITCHES
            defaults = _defaults(value.get("class_path"))
            init = {
                k: v
                for k, v in (value.get("init_args") or {}).items()
                if k not in skip and not _is_default(v, defaults, k)
            }
            value = {"class_path": value.get("class_path"), "init_args": init}
        arch[part] = value
    for key in DECISION_KEYS:
        arch[key] = model_config.get(key, "bce")
    return arch


def _describe_difference(saved: dict, current: dict) -> str:
    diffs = []
    for part in saved:
        a, b = saved[part], current.get(part)
        if a == b:
            continue
        if not isinstance(a, dict) or not isinstance(b, dict) or a.get("class_path") != b.get("class_path"):
            name = lambda v: v.get("class_path") if isinstance(v, dict) else v  # noqa: E731
            diffs.append(f"{part}: checkpoint {name(a)}, config {name(b)}")
            continue
        shown = lambda args, key: repr(args[key]) if key in args else "the default"  # noqa: E731
        for key in sorted(set(a["init_args"]) | set(b["init_args"])):
            if a["init_args"].get(key, _ABSENT) != b["init_args"].get(key, _ABSENT):
                diffs.append(
                    f"{part}.{key}: checkpoint {shown(a['init_args'], key)}, config {shown(b['init_args'], key)}"
                )
    return "; ".join(diffs)


# ------------------------------------------------------------------------------ CLI
check_cli_hooks(LightningCLI)  # the two private methods OIACLI overrides (oia_lightning.runtime.compat)


class OIACLI(LightningCLI):
    """The Lightning CLI with MLflow tracking, resume into the same run, and safe checkpoint loading."""

    config_names: list[str] = []
    raw_args: list[str] = []  # the command line as given (before the config files are expanded)
    runs_subcommand = True  # False: parse, check and build, then stop (oia export)
    checkpoint_monitor: str = "val/action_mf1"  # the default of --checkpoint_monitor (set by cli_main)

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        # The arguments are always this process's own command line (or a wrapper's, such as the
        # demo's or the suite's), expanded: what Lightning warns about here is what is meant.
        warnings.filterwarnings("ignore", message="LightningCLI's args parameter is intended", category=UserWarning)
        super().__init__(*args, **kwargs)

    def add_arguments_to_parser(self, parser) -> None:
        parser.add_argument(
            "--experiment", type=str, default=tracking.DEFAULT_EXPERIMENT, help="MLflow experiment name"
        )
        parser.add_argument(
            "--run_name", type=str | None, default=None, help="MLflow run name (default: <config stem>-s<seed>)"
        )
        parser.add_argument("--tags", type=dict[str, str], default={}, help="extra MLflow run tags")
        parser.add_argument(
            "--checkpoint_monitor",
            type=str,
            default=self.checkpoint_monitor,
            help="metric that picks the best checkpoint",
        )
        parser.add_argument(
            "--checkpoint_every_n_steps",
            type=int | None,
            default=None,
            help="also save last.ckpt every N training steps (default: at each epoch's end only), "
            "so that a killed run (a lost node, an out-of-memory kill) resumes from at most N steps back",
        )
        parser.add_argument(
            "--allow_other_detector",
            type=bool,
            default=False,
            help="load a checkpoint with another frozen detector than the one it was trained on (refused otherwise)",
        )

    def _run_subcommand(self, subcommand: str) -> None:
        if self.runs_subcommand:
            super()._run_subcommand(subcommand)

    def _prepare_subcommand_parser(self, klass: type, subcommand: str, **kwargs: Any):
        parser = super()._prepare_subcommand_parser(klass, subcommand, **kwargs)
        extra = {"predict": add_predict_arguments, "test": add_measurement_arguments}.get(subcommand)
        if extra is not None:
            extra(parser)
        return parser

    # --- checkpoints --------------------------------------------------------------
    def _parse_ckpt_path(self) -> None:
        """Resolve ``last``/``best`` to a file and refuse a checkpoint of another architecture.

        Unlike Lightning's default, the checkpoint's saved hyper-parameters do not override the
        config: the config (and command line) is what runs."""
        self.resume_run_id = None
        self.ablated = False
        self.other_split = False
        self.checkpoint_detector = None
        sub = self.config.get("subcommand")
        if not sub:
            return
        cfg = self.config[sub]
        ckpt = cfg.get("ckpt_path")
        if not ckpt:
            return
        if ckpt in CHECKPOINT_ALIASES or ckpt.startswith(RUN_PREFIX):
            cfg.ckpt_path = str(self._resolve_checkpoint(ckpt, sub, cfg))
        path = Path(cfg.ckpt_path)
        if not path.is_file():
            raise UsageError(f"Checkpoint {path} does not exist.")
        import torch

        checkpoint = torch.load(path, map_location="cpu", weights_only=True)
        saved = checkpoint.get("hyper_parameters") or {}
        current = yaml.safe_load(self._parser(sub).dump(cfg, skip_none=False))["model"]
        if "backbone" in saved:
            a, b = _architecture(saved), _architecture(current)
            if a != b:
                raise UsageError(f"Checkpoint {path} was trained with another model ({_describe_difference(a, b)}).")
        elif "architecture" in saved and saved["architecture"] != current.get("architecture"):  # a detector's
            raise UsageError(
                f"Checkpoint {path} was trained with another model (architecture: checkpoint "
                f"{saved['architecture']!r}, config {current.get('architecture')!r})."
            )
        run_id = checkpoint.get(tracking.RUN_ID_KEY)
        if run_id and tracking.run_exists(run_id):
            self.resume_run_id = run_id
        self.ablated = any(
            (current[part].get("init_args") or {}).get(switch)
            for part in ARCHITECTURE_PARTS
            if isinstance(current.get(part), dict)
            for switch in _ABLATION_SWITCHES
        )
        # Another test split (the sealed one) is scored in a run of its own: the training run keeps
        # its dev test figures, and a table names the split it is from.
        self.other_split = (cfg.get("data") or {}).get("test_split", "test") != "test"
        if DETECTOR_KEY in checkpoint:
            self.checkpoint_detector = {k: checkpoint.get(k) for k in (DETECTOR_KEY, "oia_backbone_omitted")}
            self._use_recorded_detector(checkpoint[DETECTOR_KEY], cfg, path)

    def _use_recorded_detector(self, record: dict | None, cfg, checkpoint: Path) -> None:
        """Without a detector on the command line, the checkpoint's own: the weights file it was
        trained on (found by its recorded path, or by name in ``data/detector/`` or beside the
        checkpoint, and checked by its sha256) replaces a config's other or missing one."""
        init = cfg.get("model.backbone.init_args") if cfg.get("model.backbone") is not None else None
        if init is None or cfg.get("allow_other_detector") or any(a.startswith(WEIGHTS_ARG) for a in self.raw_args):
            return
        sha = ((record or {}).get("weights") or {}).get("sha256")
        current = init.get("weights")
        if sha is None or (current and Path(current).is_file() and file_sha256(current) == sha):
            return
        found = find_recorded_detector(record, [Path("data/detector"), checkpoint.parent])
        if found is not None:
            init.weights = str(found)
            print(
                f"Detector {found}: the one checkpoint {checkpoint.name} was trained on (sha256 {sha[:12]}).",
                file=sys.stderr,
            )

    def _resolve_checkpoint(self, ckpt: str, sub: str, cfg) -> Path:
        """``last``/``best`` of the one training run of this experiment (same config files,
        data root and seed), or of the run ``run:<id>`` names (``/last`` or ``/best``; by default
        ``last`` to resume, ``best`` to evaluate)."""
        how = (
            f"Pick one with --ckpt_path {RUN_PREFIX}<run id> (its {'last' if sub == 'fit' else 'best'}.ckpt; "
            f"or {RUN_PREFIX}<run id>/best, /last), or pass a checkpoint file."
        )
        if ckpt.startswith(RUN_PREFIX):
            run_id, _, alias = ckpt[len(RUN_PREFIX) :].partition("/")
            alias = alias or ("last" if sub == "fit" else "best")
            if alias not in CHECKPOINT_ALIASES:
                raise UsageError(
                    f"--ckpt_path {ckpt}: expected {RUN_PREFIX}<run id>, {RUN_PREFIX}<run id>/last or /best."
                )
            if not tracking.run_exists(run_id):
                raise UsageError(f"--ckpt_path {ckpt}: there is no run {run_id} in {tracking.tracking_uri()}.")
        else:
            alias = ckpt
            identity = self._run_identity(cfg)
            runs = tracking.matching_runs(cfg.experiment, identity)
            what = (
                f"training run of config {identity[tracking.CONFIG_TAG] or '(none)'} on data "
                f"{identity[tracking.DATA_ROOT_TAG] or '(none)'} with seed {identity[tracking.SEED_TAG]} "
                f"in experiment {cfg.experiment!r} of {tracking.tracking_uri()}"
            )
            if not runs:
                raise UsageError(f"--ckpt_path {ckpt}: no {what}. {how}")
            if len(runs) > 1:
                found = "; ".join(tracking.describe_run(r) for r in runs[:5]) + ("; ..." if len(runs) > 5 else "")
                raise UsageError(f"--ckpt_path {ckpt}: {len(runs)} runs are the {what}: {found}. {how}")
            run_id = runs[0].info.run_id
        path = tracking.checkpoint_dir(run_id) / f"{alias}.ckpt"
        if not path.is_file():
            raise UsageError(f"--ckpt_path {ckpt}: run {run_id} has no {path.name} (looked in {path.parent}).")
        return path

    def _run_identity(self, cfg) -> dict[str, str]:
        data = cfg.get("data")
        root = data.get("root") if data is not None and hasattr(data, "get") else None
        return tracking.run_identity(self.config_names, root, cfg.get("seed_everything"))

    def parse_arguments(self, parser, args) -> None:
        super().parse_arguments(parser, args)
        sub = self.config.get("subcommand")
        cfg = self.config[sub] if sub else self.config
        init = cfg.get("model.backbone.init_args") if cfg.get("model.backbone") is not None else None
        # Oracle objects without `object_labels`: the boxes of the run's own data root.
        if init is not None and init.get("objects") == "labels" and not init.get("object_labels"):
            root = cfg.get("data.root")
            if not root:
                raise UsageError(
                    "objects: labels needs model.backbone.init_args.object_labels or a data.root with box labels."
                )
            init.object_labels = str(root)

    def after_instantiate_classes(self) -> None:
        super().after_instantiate_classes()
        threads.configure()
        if self.subcommand is None or not isinstance(self.model, OIAModule):
            return
        self.model.allow_other_detector = bool(self.config[self.subcommand].get("allow_other_detector"))
        # Refused now, before a run is made: a checkpoint trained on another detector.
        if getattr(self, "checkpoint_detector", None) is not None:
            try:
                self.model.check_detector(self.checkpoint_detector)
            except DetectorMismatchError as err:
                raise UsageError(f"Checkpoint {self.config[self.subcommand].ckpt_path}: {err}") from err

    def _config_name(self) -> str | None:
        return self.config_names[-1] if self.config_names else None

    def _run_name(self) -> str:
        """A new run's name when ``--run_name`` is not given: ``top10-s0``, ``detector-demo-s0``,
        with the subcommand for a run that does not train (``top10-test-s0``)."""
        sub = self.subcommand
        kind = "" if isinstance(self.model, OIAModule) else "detector"
        config = self._config_name()
        if sub != "fit":
            config = f"{Path(config).stem if config else 'oia'}-{sub}"
        return tracking.default_run_name(config, self.config[sub].get("seed_everything"), kind)

    def _command(self) -> str:
        return "oia " + ("" if isinstance(self.model, OIAModule) else "detector ") + self.subcommand

    # LightningCLI's public before_<subcommand> hooks run just before it reads the subcommand's
    # arguments (those of Trainer.fit and the like) from ``config_init``.
    def _safe_subcommand_arguments(self) -> None:
        cfg = self.config_init[self.subcommand]
        cfg["weights_only"] = True  # a downloaded checkpoint must not be able to run code
        if self.subcommand == "predict" and cfg.get("return_predictions") is None:
            cfg["return_predictions"] = False  # the writer has them; the CLI would only hold them in memory

    before_fit = before_validate = before_test = before_predict = _safe_subcommand_arguments

    # --- tracking ---------------------------------------------------------------------
    def instantiate_trainer(self, **kwargs: Any) -> Trainer:
        sub = self.subcommand
        cfg = self.config[sub]
        trainer_cfg = cfg.trainer
        existing = (self.config_init[sub].get("trainer") or {}).get("callbacks") or []
        if sub == "predict":
            if not (cfg.output or cfg.render or cfg.feature_maps or cfg.html):
                raise UsageError(
                    "oia predict writes nothing without --output FILE.jsonl, --render DIR, --html DIR "
                    "or --feature_maps FILE.png."
                )
            try:
                writer = PredictionWriter(cfg.output, cfg.render, cfg.thresholds, cfg.feature_maps, cfg.html)
            except ValueError as err:  # a bad thresholds file
                raise UsageError(str(err)) from err
            kwargs["callbacks"] = list(existing) + [writer]
        if sub == "predict" or trainer_cfg.get("fast_dev_run"):
            kwargs.setdefault("logger", False)
            return super().instantiate_trainer(**kwargs)

        # Read the labels now: a bad data root is reported before any MLflow run is made.
        self.datamodule.setup({"fit": "fit", "validate": "validate", "test": "test"}[sub])
        # Processes that DDP starts beside rank 0 inherit its environment: they join its run. Only
        # rank 0 makes a run; a rank started apart from it (another node, SLURM, torchrun) has no
        # run id and needs none, since only rank 0 writes to MLflow and ModelCheckpoint takes
        # rank 0's folder.
        rank = _launch_rank()
        # fit resumes into the checkpoint's run; test logs its test/ metrics there too, leaving the
        # run's status alone; validate gets a run of its own, so that a training run's val history
        # is the training's only.
        joined = (
            self.resume_run_id if sub == "fit" or (sub == "test" and not (self.ablated or self.other_split)) else None
        )
        run_id = (os.environ.get(tracking.RUN_ID_ENV) if rank > 0 else None) or joined
        if run_id is None and rank == 0:
            tags = {**self._run_identity(cfg), tracking.SUBCOMMAND_TAG: sub, **cfg.tags}
            if self.resume_run_id is not None:
                tags[CHECKPOINT_RUN_TAG] = self.resume_run_id
            if sub in ("fit", "test"):
                tags[TEST_SPLIT_TAG] = test_split_of(self.datamodule)
            run_id = tracking.create_run(cfg.experiment, cfg.run_name or self._run_name(), tags, source=self._command())
        if run_id is not None:
            os.environ[tracking.RUN_ID_ENV] = run_id
        tracking.client()  # the store ready before any logger opens it (torchrun's ranks start together)
        logger = tracking.OIAMLFlowLogger(
            experiment_name=cfg.experiment,
            tracking_uri=tracking.tracking_uri(),
            run_id=run_id,
            log_model=False,
            keep_status=sub != "fit" and run_id == self.resume_run_id,
        )
        ckpt_dir = tracking.checkpoint_dir(run_id) if run_id is not None else None
        config_yaml = self._parser(sub).dump(cfg, skip_none=False)
        resolved = yaml.safe_load(config_yaml)
        params = tracking.flatten_config(
            {k: v for k, v in resolved.items() if k in ("model", "data", "trainer", "seed_everything")}
        )
        params = {k: v for k, v in params.items() if v != "None" or not k.startswith("trainer.")}
        params.update(tracking.row_params(resolved.get("model") or {}, resolved.get("data")))
        callbacks = [tracking.TrackingCallback(logger, config_yaml, params, ckpt_dir)]
        if sub == "fit":
            callbacks.append(LearningRates())
            callbacks.append(
                ModelCheckpoint(
                    dirpath=ckpt_dir,
                    filename="best",
                    monitor=cfg.checkpoint_monitor,
                    mode="min" if cfg.checkpoint_monitor.endswith("loss") else "max",
                    save_last=True,
                    save_top_k=1,
                    auto_insert_metric_name=False,
                    enable_version_counter=False,
                )
            )
            every = cfg.get("checkpoint_every_n_steps")
            if every:  # last.ckpt again every N steps, overwritten in place (--ckpt_path last resumes it)
                callbacks.append(
                    ModelCheckpoint(
                        dirpath=ckpt_dir,
                        filename="last",
                        every_n_train_steps=every,
                        save_top_k=1,
                        enable_version_counter=False,
                    )
                )
        if sub == "test" and isinstance(self.model, OIAModule):
            callbacks += measurements(logger, cfg.num_renders, cfg.grounding_cells, cfg.get("conditions"), cfg)
        kwargs["callbacks"] = list(existing) + callbacks
        kwargs["logger"] = logger
        return super().instantiate_trainer(**kwargs)


def _launch_rank() -> int:
    """Non-zero in every process but the one DDP's rank 0 runs in (read before DDP starts)."""
    names = ("RANK", "LOCAL_RANK", "NODE_RANK", "SLURM_PROCID")  # torchrun, Lightning, Lightning, SLURM
    return max(int(os.environ.get(name) or 0) for name in names)


# ------------------------------------------------------------------------- entry point
def cli_main(
    args: list[str],
    model_class: type = OIAModule,
    datamodule_class: type = OIADataModule,
    checkpoint_monitor: str = "val/action_mf1",
    cli_class: type[OIACLI] | None = None,
) -> OIACLI:
    """Run a Lightning subcommand in-process (the tests call this). ``oia detector`` passes its
    own module, data module and default ``--checkpoint_monitor``; ``oia export`` a ``cli_class``
    that parses and builds without running."""
    expanded, names = expand_configs(args)
    OIACLI.config_names, OIACLI.raw_args = names, [a for a in args if isinstance(a, str)]
    OIACLI.checkpoint_monitor = checkpoint_monitor
    return (cli_class or OIACLI)(
        model_class,
        datamodule_class,
        args=expanded,
        parser_kwargs={"parser_mode": "omegaconf"},
        save_config_callback=None,  # replaced by the tracking callback: Lightning's breaks with MLflow
        seed_everything_default=0,
        auto_configure_optimizers=False,
    )


# `oia <group> ...` commands beside the Lightning subcommands; each module has `main(argv) -> int`.
_COMMAND_GROUPS = {
    "data": "oia_lightning.cli.data",
    "detector": "oia_lightning.cli.detector",
    "cache": "oia_lightning.experiments.cache",
    "report": "oia_lightning.experiments.report",
    "ablations": "oia_lightning.experiments.ablations",
    "paper": "oia_lightning.experiments.pipeline",
    "export": "oia_lightning.experiments.export",
}


# Every `oia` command with one line, for `oia --help` (the Lightning subcommands' own help:
# `oia fit --help`).
COMMANDS = (
    ("fit", "train a model from a config (MLflow run; resume with --ckpt_path last)"),
    ("validate", "score a checkpoint on the val split"),
    ("test", "score a checkpoint on the test split, into its training run, with figures"),
    ("predict", "actions and explanations for a split or a folder of images (JSONL, renders)"),
    ("data", "check | stats | synth: read the released files, describe them, make synthetic scenes"),
    ("detector", "fit | validate | test | export: the detector the OIA model freezes"),
    ("cache", "run the frozen detector once over the data and store its outputs"),
    ("ablations", "the paper's tables as MLflow runs, resumable (make ablations)"),
    ("report", "the tables from the runs of a suite, beside the paper's numbers, with figures"),
    ("paper", "from the downloaded data to the paper's tables: detector, check, tables, report (make paper)"),
    ("export", "a trained model as an MLflow model (pyfunc): detector, network, config and label order"),
)


def usage() -> str:
    width = max(len(name) for name, _ in COMMANDS)
    lines = ["usage: oia COMMAND [ARGS ...]   (oia COMMAND --help for its arguments)", "", "commands:"]
    lines += [f"  {name:<{width}}  {what}" for name, what in COMMANDS]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(usage())
        sys.exit(0 if argv else 2)
    group = _COMMAND_GROUPS.get(argv[0]) if argv else None
    if group is not None:
        module = importlib.import_module(group)
        sys.exit(module.main(argv[1:]))
    try:
        cli_main(argv)
    except KNOWN_ERRORS as err:
        print(f"error: {err}", file=sys.stderr)
        sys.exit(1)
