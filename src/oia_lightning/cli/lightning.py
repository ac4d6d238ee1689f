"""The Lightning CLI of ``oia fit|validate|test|predict``: :class:`OIACLI` and the one factory that builds it.

:class:`OIACLI` adds MLflow tracking (a run per training, resumed into the same run), the
``--ckpt_path last|best|run:<id>`` lookup and the refusal of a checkpoint of another model
(:mod:`oia_lightning.cli.checkpoints`), and loads checkpoints without running their code. It
overrides three private LightningCLI methods, checked against the installed Lightning by
:func:`oia_lightning.runtime.compat.check_cli_hooks`. :func:`build_cli` builds it for the CLI, the
feature cache and the tests alike.
"""

from __future__ import annotations

import os
import sys
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import yaml
from lightning.pytorch import Trainer
from lightning.pytorch.callbacks import ModelCheckpoint
from lightning.pytorch.cli import LightningCLI

from oia_lightning.cli.checkpoints import ablation_switched, check_same_model, names_a_run, resolve_checkpoint
from oia_lightning.cli.config import expand_configs
from oia_lightning.data.datamodule import OIADataModule, test_split_of
from oia_lightning.errors import DetectorMismatchError, UsageError
from oia_lightning.evaluation.measurements import add_measurement_arguments, measurements
from oia_lightning.models.detector_record import DETECTOR_KEY, find_recorded_detector
from oia_lightning.models.oia_module import OIAModule
from oia_lightning.models.weights import file_sha256
from oia_lightning.outputs.callbacks import LearningRates, PredictionWriter, add_predict_arguments
from oia_lightning.runtime import threads, tracking
from oia_lightning.runtime.checkpoints import BEST, DEFAULT_MONITOR, LAST, Monitor
from oia_lightning.runtime.compat import check_cli_hooks
from oia_lightning.runtime.mlflow_logging import OIAMLFlowLogger, TrackingCallback
from oia_lightning.runtime.params import flatten_config, row_params
from oia_lightning.runtime.tags import CHECKPOINT_RUN_TAG, DEFAULT_EXPERIMENT, SUBCOMMAND_TAG, TEST_SPLIT_TAG

WEIGHTS_ARG = "--model.backbone.init_args.weights"

check_cli_hooks(LightningCLI)  # the private methods OIACLI overrides (oia_lightning.runtime.compat)


class OIACLI(LightningCLI):
    """The Lightning CLI with MLflow tracking, resume into the same run, and safe checkpoint loading."""

    runs_subcommand = True  # False: parse, check and build, then stop (oia export)

    def __init__(
        self,
        *args: Any,
        config_names: Sequence[str] = (),
        raw_args: Sequence[str] = (),
        checkpoint_monitor: str = DEFAULT_MONITOR.metric,
        **kwargs: Any,
    ) -> None:
        """``config_names``: the ``--config`` files (before their expansion; the run's identity),
        ``raw_args`` the command line as given, ``checkpoint_monitor`` the default of
        ``--checkpoint_monitor``; the rest is LightningCLI's (see :func:`build_cli`)."""
        self.config_names = list(config_names)
        self.raw_args = list(raw_args)
        self.checkpoint_monitor = checkpoint_monitor
        # The arguments are always this process's own command line (or a wrapper's, such as the
        # demo's or the suite's), expanded: what Lightning warns about here is what is meant.
        warnings.filterwarnings("ignore", message="LightningCLI's args parameter is intended", category=UserWarning)
        super().__init__(*args, **kwargs)

    def add_arguments_to_parser(self, parser) -> None:
        parser.add_argument("--experiment", type=str, default=DEFAULT_EXPERIMENT, help="MLflow experiment name")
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
        if names_a_run(ckpt):
            cfg.ckpt_path = str(resolve_checkpoint(ckpt, sub, cfg.experiment, self._run_identity(cfg)))
        path = Path(cfg.ckpt_path)
        if not path.is_file():
            raise UsageError(f"Checkpoint {path} does not exist.")
        import torch

        checkpoint = torch.load(path, map_location="cpu", weights_only=True)
        saved = checkpoint.get("hyper_parameters") or {}
        current = yaml.safe_load(self._parser(sub).dump(cfg, skip_none=False))["model"]
        check_same_model(path, saved, current)
        run_id = checkpoint.get(tracking.RUN_ID_KEY)
        if run_id and tracking.run_exists(run_id):
            self.resume_run_id = run_id
        self.ablated = ablation_switched(current)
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
        stem = Path(config).stem if config else None
        return tracking.run_name(stem, self.config[sub].get("seed_everything"), kind, sub)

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
            tags = {**self._run_identity(cfg), SUBCOMMAND_TAG: sub, **cfg.tags}
            if self.resume_run_id is not None:
                tags[CHECKPOINT_RUN_TAG] = self.resume_run_id
            if sub in ("fit", "test"):
                tags[TEST_SPLIT_TAG] = test_split_of(self.datamodule)
            run_id = tracking.create_run(cfg.experiment, cfg.run_name or self._run_name(), tags, source=self._command())
        if run_id is not None:
            os.environ[tracking.RUN_ID_ENV] = run_id
        tracking.client()  # the store ready before any logger opens it (torchrun's ranks start together)
        logger = OIAMLFlowLogger(
            experiment_name=cfg.experiment,
            tracking_uri=tracking.tracking_uri(),
            run_id=run_id,
            log_model=False,
            keep_status=sub != "fit" and run_id == self.resume_run_id,
        )
        ckpt_dir = tracking.checkpoint_dir(run_id) if run_id is not None else None
        config_yaml = self._parser(sub).dump(cfg, skip_none=False)
        resolved = yaml.safe_load(config_yaml)
        params = flatten_config(
            {k: v for k, v in resolved.items() if k in ("model", "data", "trainer", "seed_everything")}
        )
        params = {k: v for k, v in params.items() if v != "None" or not k.startswith("trainer.")}
        params.update(row_params(resolved.get("model") or {}, resolved.get("data")))
        callbacks = [TrackingCallback(logger, config_yaml, params, ckpt_dir)]
        if sub == "fit":
            callbacks.append(LearningRates())
            callbacks.append(
                ModelCheckpoint(
                    dirpath=ckpt_dir,
                    filename=BEST,
                    monitor=cfg.checkpoint_monitor,
                    mode=Monitor(cfg.checkpoint_monitor).mode,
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
                        filename=LAST,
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
def build_cli(
    args: Sequence[str],
    model_class: type = OIAModule,
    datamodule_class: type = OIADataModule,
    *,
    cli_class: type[OIACLI] = OIACLI,
    run: bool = True,
    checkpoint_monitor: str = DEFAULT_MONITOR.metric,
) -> OIACLI:
    """The one way the project builds its Lightning CLI: ``cli_class`` of the command line ``args``
    (``--config`` files not yet expanded: see :func:`oia_lightning.cli.config.expand_configs`),
    running its subcommand when ``run`` (else parsing it without one and building the model and
    data module). Seed 0 unless given; the config is logged by the tracking callback, not
    Lightning's (which breaks with MLflow); the optimizers are the module's own."""
    expanded, names = expand_configs(list(args))
    return cli_class(
        model_class,
        datamodule_class,
        args=expanded,
        run=run,
        parser_kwargs={"parser_mode": "omegaconf"},
        save_config_callback=None,
        seed_everything_default=0,
        auto_configure_optimizers=False,
        config_names=names,
        raw_args=[a for a in args if isinstance(a, str)],
        checkpoint_monitor=checkpoint_monitor,
    )


def cli_main(
    args: list[str],
    model_class: type = OIAModule,
    datamodule_class: type = OIADataModule,
    checkpoint_monitor: str = DEFAULT_MONITOR.metric,
    cli_class: type[OIACLI] | None = None,
) -> OIACLI:
    """Run a Lightning subcommand in-process (the tests call this). ``oia detector`` passes its
    own module, data module and default ``--checkpoint_monitor``; ``oia export`` a ``cli_class``
    that parses and builds without running."""
    return build_cli(
        args, model_class, datamodule_class, cli_class=cli_class or OIACLI, checkpoint_monitor=checkpoint_monitor
    )
