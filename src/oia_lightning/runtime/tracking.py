"""Where runs are tracked: MLflow store, run lookup, checkpoints, and the run id carried for resume.

The store is ``$MLFLOW_TRACKING_URI`` when set (a team server works unchanged), else
``sqlite:///mlruns/mlflow.db``; artifacts of a local store live under ``mlruns/``. Each training
run's checkpoints are written into the run's own artifact folder (``.../artifacts/checkpoints``)
when that folder is local, so the MLflow UI lists them and a new process finds them again;
for a remote artifact store they are kept in ``mlruns/checkpoints/<run id>`` and uploaded.
Every checkpoint records its MLflow run id, so resuming continues the same run.

What a person reads in the MLflow UI is set here too: each run's name (:func:`default_run_name`,
never MLflow's random one), experiments created as model-training experiments (the UI opens them
on the training runs), the data set as the run's dataset input (:func:`log_dataset`), the source
(command and git commit) and, for every OIA run, the few parameters a row of the paper's tables
varies under short names (:func:`row_params`), so runs compare side by side.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import unquote, urlparse

from lightning.pytorch import Callback, LightningModule, Trainer
from lightning.pytorch.loggers import MLFlowLogger
from lightning.pytorch.utilities.exceptions import SIGTERMException

DEFAULT_TRACKING_URI = "sqlite:///mlruns/mlflow.db"
DEFAULT_EXPERIMENT = "oia"
CONFIG_TAG = "oia.config"  # the config file(s), as resolved paths
DATA_ROOT_TAG = "oia.data_root"  # the dataset folder, as a resolved path
SEED_TAG = "oia.seed"
SUBCOMMAND_TAG = "oia.subcommand"
# "true" when the run's code or configs (files under src/ and configs/ git does not ignore) differed from its commit.
GIT_DIRTY_TAG = "oia.git_dirty"
# What makes two runs the same experiment, for `--ckpt_path last|best` (see matching_runs).
IDENTITY_TAGS = (CONFIG_TAG, DATA_ROOT_TAG, SEED_TAG)
# A parameter a resumed run was given with another value than the run logged (MLflow parameters
# cannot change): ``oia.resumed_with.<param>`` = the new value.
RESUMED_WITH_TAG = "oia.resumed_with."
RUN_ID_KEY = "mlflow_run_id"
# Set by the process that created the run, so DDP worker processes join it instead of making their own.
RUN_ID_ENV = "OIA_MLFLOW_RUN_ID"
# The experiment tag by which MLflow 3's UI tells model training ("custom_model_development")
# from GenAI work; an experiment without it may open on the GenAI view.
EXPERIMENT_KIND_TAG = "mlflow.experimentKind"
MODEL_TRAINING = "custom_model_development"


def tracking_uri() -> str:
    uri = os.environ.get("MLFLOW_TRACKING_URI") or DEFAULT_TRACKING_URI
    if uri.startswith("sqlite:///"):
        Path(uri[len("sqlite:///") :]).parent.mkdir(parents=True, exist_ok=True)
    return uri


_ready_stores: set[str] = set()


def client():
    """An MlflowClient of :func:`tracking_uri`. A sqlite store is opened once per process under a
    file lock first: processes started together (torchrun's ranks, a suite's jobs) would otherwise
    race to create a new store's tables."""
    from mlflow.tracking import MlflowClient

    uri = tracking_uri()
    if uri.startswith("sqlite:///") and uri not in _ready_stores:
        from filelock import FileLock

        db = Path(uri.removeprefix("sqlite:///"))
        db.parent.mkdir(parents=True, exist_ok=True)
        with FileLock(f"{db}.lock"):
            MlflowClient(uri).search_experiments(max_results=1)  # creates or migrates the tables, once
        _ready_stores.add(uri)
    return MlflowClient(uri)


def local_path(uri: str) -> Path | None:
    """The local folder behind an artifact URI, or ``None`` when it is remote."""
    parsed = urlparse(uri)
    if parsed.scheme in ("", "file"):
        return Path(unquote(parsed.path))
    return None


def checkpoint_dir(run_id: str) -> Path:
    run = client().get_run(run_id)
    root = local_path(run.info.artifact_uri)
    return root / "checkpoints" if root is not None else Path("mlruns") / "checkpoints" / run_id


def _git(*args: str, checkout: Path = Path(__file__).parent) -> str | None:
    """``git <args>``'s output in the checkout holding ``checkout``, or None outside one."""
    try:
        out = subprocess.run(["git", *args], capture_output=True, text=True, timeout=5, check=True, cwd=checkout)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip()


def git_commit() -> str | None:
    """The commit of the code that runs (its checkout, whatever the working folder), or None."""
    return _git("rev-parse", "HEAD") or None


def git_dirty(checkout: Path = Path(__file__).parent) -> bool | None:
    """Whether the files under src/ and configs/ of the code's checkout (the one holding
    ``checkout``) differ from its commit, new files git does not ignore included: what a run's
    numbers depend on, docs not counted; None outside a checkout."""
    status = _git("status", "--porcelain", "--", ":/src", ":/configs", checkout=checkout)
    return None if status is None else bool(status)


def get_or_create_experiment(name: str) -> str:
    c = client()
    exp = c.get_experiment_by_name(name)
    if exp is not None:
        if exp.lifecycle_stage == "deleted":
            c.restore_experiment(exp.experiment_id)
        if EXPERIMENT_KIND_TAG not in exp.tags:  # made before the tag existed, or by another tool
            c.set_experiment_tag(exp.experiment_id, EXPERIMENT_KIND_TAG, MODEL_TRAINING)
        return exp.experiment_id
    from mlflow.exceptions import MlflowException

    try:
        return c.create_experiment(name, tags={EXPERIMENT_KIND_TAG: MODEL_TRAINING})
    except MlflowException:  # another process made it meanwhile (two runs of a suite starting at once)
        exp = c.get_experiment_by_name(name)
        if exp is None:
            raise
        return exp.experiment_id


def create_run(experiment: str, run_name: str | None, tags: dict[str, str], source: str | None = None) -> str:
    """A new run of ``experiment`` named ``run_name``; ``source`` is the command that made it
    (``"oia fit"``), shown in the UI's Source column with the git commit."""
    from mlflow.utils.mlflow_tags import MLFLOW_RUN_NAME

    tags = {**source_tags(source), **tags}
    if run_name:
        tags[MLFLOW_RUN_NAME] = run_name
    run = client().create_run(get_or_create_experiment(experiment), tags=tags, run_name=run_name)
    return run.info.run_id


def source_tags(source: str | None = None) -> dict[str, str]:
    """MLflow's source tags: the command as entry point and source name, the git commit, and
    whether the code or configs had uncommitted changes (``GIT_DIRTY_TAG``)."""
    from mlflow.utils.mlflow_tags import (
        MLFLOW_GIT_COMMIT,
        MLFLOW_PROJECT_ENTRY_POINT,
        MLFLOW_SOURCE_NAME,
        MLFLOW_SOURCE_TYPE,
    )

    tags = {MLFLOW_SOURCE_TYPE: "LOCAL"}
    if source:
        tags.update({MLFLOW_SOURCE_NAME: source, MLFLOW_PROJECT_ENTRY_POINT: source})
    commit = git_commit()
    if commit:
        tags[MLFLOW_GIT_COMMIT] = commit
        dirty = git_dirty()
        if dirty is not None:
            tags[GIT_DIRTY_TAG] = str(dirty).lower()
    return tags


def default_run_name(config: str | None, seed: object, kind: str = "") -> str:
    """``<config stem>-s<seed>`` (``top10-s0``), with ``kind`` in front for another model
    (``detector-demo-s0``); set on every new run so that no random generator names it."""
    stem = Path(config).stem if config else "oia"
    name = f"{kind}-{stem}" if kind else stem
    return f"{name}-s{seed}" if seed is not None and not isinstance(seed, bool) else name


def run_identity(config_files: list[str], data_root: str | None, seed: object) -> dict[str, str]:
    """The tags that make runs the same experiment: the config files and the data root as resolved
    paths (``./configs/x.yaml`` and ``configs/x.yaml`` are one file), and the seed."""
    return {
        CONFIG_TAG: "; ".join(str(Path(f).expanduser().resolve()) for f in config_files),
        DATA_ROOT_TAG: str(Path(data_root).expanduser().resolve()) if data_root is not None else "",
        SEED_TAG: str(seed),
    }


def search_runs(experiment: str, filter_string: str = "") -> list:
    """All active runs of ``experiment`` matching ``filter_string``, newest first ([] if no experiment)."""
    c = client()
    exp = c.get_experiment_by_name(experiment)
    if exp is None:
        return []
    runs, token = [], None
    while True:
        page = c.search_runs(
            [exp.experiment_id],
            filter_string,
            order_by=["attributes.start_time DESC"],
            max_results=1000,
            page_token=token,
        )
        runs += list(page)
        token = page.token
        if not token:
            return runs


def matching_runs(experiment: str, identity: dict[str, str], subcommand: str = "fit") -> list:
    """The runs of ``subcommand`` in ``experiment`` whose tags equal ``identity`` (see
    :func:`run_identity`), newest first. (Compared here, not in a filter string, so that a path
    may hold any character.)"""
    runs = search_runs(experiment, f"tags.`{SUBCOMMAND_TAG}` = '{subcommand}'")
    return [r for r in runs if all(r.data.tags.get(k) == v for k, v in identity.items())]


def describe_run(run) -> str:
    """``<id> (<name>, started <time>, <status>)`` for a message that asks to pick a run."""
    import datetime

    started = datetime.datetime.fromtimestamp(run.info.start_time / 1000).strftime("%Y-%m-%d %H:%M")
    return f"{run.info.run_id} ({run.info.run_name}, started {started}, {run.info.status})"


def run_exists(run_id: str) -> bool:
    from mlflow.exceptions import MlflowException

    try:
        client().get_run(run_id)
    except MlflowException:
        return False
    return True


class OIAMLFlowLogger(MLFlowLogger):
    """MLflow logger that marks interrupted runs KILLED (not FAILED, never left RUNNING).

    ``keep_status``: the run is another command's (``oia test`` of a training run's checkpoint):
    whatever happens, its status stays what that command left."""

    killed = False

    def __init__(self, *args, keep_status: bool = False, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.keep_status = keep_status

    def finalize(self, status: str = "success") -> None:
        if status == "failed" and self.killed:
            status = "KILLED"
        if self.keep_status:
            return
        super().finalize(status)


def runtime_tags(stage: str) -> dict[str, str]:
    """What ran a stage, as tags ``oia.<stage>.<what>``: the torch, torchvision and Lightning
    versions, CUDA and cuDNN (``none`` without), and the device (the GPU's name, else the CPU's
    with its family and model). Fit and test may run on different machines: each says its own."""
    import lightning
    import torch
    import torchvision

    from oia_lightning.runtime.precision import cpu_name

    cuda = torch.cuda.is_available()
    cudnn = torch.backends.cudnn.version() if cuda else None
    values = {
        "torch": torch.__version__,
        "torchvision": torchvision.__version__,
        "lightning": lightning.__version__,
        "cuda": torch.version.cuda or "none",
        "cudnn": str(cudnn) if cudnn else "none",
        "device": torch.cuda.get_device_name() if cuda else cpu_name(),
    }
    return {f"oia.{stage}.{k}": v for k, v in values.items()}


def system_metrics_wanted() -> bool:
    """MLflow's switch for system metrics (CPU, memory, GPU every few seconds), off by default."""
    return os.environ.get("MLFLOW_ENABLE_SYSTEM_METRICS_LOGGING", "").lower() in ("1", "true")


class TrackingCallback(Callback):
    """Logs the resolved config, flat parameters, tags (what ran it: :func:`runtime_tags`) and the
    dataset; stamps checkpoints with the run id; on Ctrl-C or SIGTERM leaves a resumable
    ``last.ckpt`` and marks the run KILLED. With ``MLFLOW_ENABLE_SYSTEM_METRICS_LOGGING=true``,
    MLflow's system metrics are logged to the run while the stage runs."""

    def __init__(
        self, logger: OIAMLFlowLogger, config_yaml: str, params: dict[str, str], checkpoint_dir: Path | None
    ) -> None:
        self.logger = logger
        self.config_yaml = config_yaml
        self.params = params
        self.checkpoint_dir = checkpoint_dir

    def setup(self, trainer: Trainer, pl_module: LightningModule, stage: str) -> None:
        if not trainer.is_global_zero:
            return
        c, run_id = self.logger.experiment, self.logger.run_id
        run = c.get_run(run_id)
        existing = run.data.params
        from mlflow.entities import Param

        new = [Param(k, v[:6000]) for k, v in self.params.items() if k not in existing]
        for i in range(0, len(new), 100):
            c.log_batch(run_id, params=new[i : i + 100])
        if stage == "fit":
            # A resumed run with changed values: MLflow keeps a parameter's first value, so the
            # new one is a tag beside it rather than silently dropped.
            for k, v in self.params.items():
                if k in existing and existing[k] != v[:6000]:
                    c.set_tag(run_id, f"{RESUMED_WITH_TAG}{k}", v[:5000])
        names = {a.path for a in c.list_artifacts(run_id)}
        name = "config.yaml"
        n = 1
        while name in names:
            name = f"config_{getattr(stage, 'value', stage)}_{n}.yaml"  # stage: a TrainerFn (str enum)
            n += 1
        c.log_text(run_id, self.config_yaml, name)
        log_dataset(run_id, describe_dataset(trainer.datamodule), stage)
        for key, value in runtime_tags(getattr(stage, "value", stage)).items():
            c.set_tag(run_id, key, value)
        self.monitor = None
        if system_metrics_wanted():
            from mlflow.system_metrics.system_metrics_monitor import SystemMetricsMonitor

            every = float(os.environ.get("MLFLOW_SYSTEM_METRICS_SAMPLING_INTERVAL") or 10)
            self.monitor = SystemMetricsMonitor(run_id, sampling_interval=every, resume_logging=True)
            self.monitor.start()

    def teardown(self, trainer: Trainer, pl_module: LightningModule, stage: str) -> None:
        monitor = getattr(self, "monitor", None)
        if monitor is not None:
            monitor.finish()
            self.monitor = None

    def on_save_checkpoint(self, trainer: Trainer, pl_module: LightningModule, checkpoint: dict) -> None:
        checkpoint[RUN_ID_KEY] = self.logger.run_id

    def on_exception(self, trainer: Trainer, pl_module: LightningModule, exception: BaseException) -> None:
        if not isinstance(exception, (KeyboardInterrupt, SIGTERMException)):
            return
        self.logger.killed = True
        if trainer.state.fn != "fit":
            return
        # A DDP rank started apart from rank 0 has no run (checkpoint_dir None): rank 0's folder.
        last = Path(self.checkpoint_dir or trainer.checkpoint_callback.dirpath) / "last.ckpt"
        if not last.exists():
            trainer.save_checkpoint(last)


def flatten_config(config: dict, prefix: str = "") -> dict[str, str]:
    """Readable flat parameters: ``model.selector.k = 10``, ``model.selector = TopKSelector``."""
    flat: dict[str, str] = {}
    for key, value in config.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict) and "class_path" in value:
            flat[name] = str(value["class_path"]).rsplit(".", 1)[-1]
            flat.update(flatten_config(value.get("init_args") or {}, f"{name}."))
        elif isinstance(value, dict):
            flat.update(flatten_config(value, f"{name}."))
        else:
            flat[name] = str(value)
    return flat


# ------------------------------------------------------------------ what the UI shows
_SUFFIXES = ("Selector", "Backbone", "Head")


def _component(model: dict, part: str) -> tuple[str, dict]:
    """(short class name, init_args) of a resolved config's component; ("none", {}) when null."""
    value = model.get(part)
    if not isinstance(value, dict):
        return "none", {}
    name = str(value.get("class_path", "")).rsplit(".", 1)[-1]
    for suffix in _SUFFIXES:
        if name.endswith(suffix) and name != suffix:
            name = name[: -len(suffix)]
    return name, value.get("init_args") or {}


def row_params(model: dict, data: dict | None = None) -> dict[str, str]:
    """The few parameters that tell the rows of the paper's tables apart, under short names that
    stay the same for every config, from a resolved model config (``model:`` of ``--print_config``).

    ``row.backbone`` (its architecture), ``row.objects`` (where the objects the head sees come
    from: ``detector``, ``labels`` for oracle objects, ``none`` without a selector, else the
    backbone's class), ``row.global`` (the global module, yes/no), ``row.selector`` and
    ``row.k``, ``row.head`` (its class without ``Head``; ``+readout`` with ``LayoutOIAHead``'s
    direct read-out of the scene, ``(alone p)`` with its drop-path), ``row.geometry`` (object geometry, yes/no), ``row.scene_branch``
    (its class without ``SceneBranch``: ``plain`` for ``SceneBranch``, ``ResNet``, or ``no``), ``row.actions``
    (``multi-label`` sigmoids or one ``softmax`` action), ``row.lambda`` (the explanation
    loss weight over the action loss weight; ``inf`` when actions are not trained) and
    ``row.balance`` (the explanation loss's ``explanation_balance``; 0 for the paper's) and
    ``row.adjustment`` (the explanation decisions' ``explanation_adjustment``; 0 for the paper's); from
    ``data``, ``row.corruption_augment`` (the share of training frames corrupted at random; 0 for the
    paper's). A config of another kind of model (the detector's, with no ``backbone``) has none: ``{}``.
    """
    if "backbone" not in model:
        return {}
    backbone, backbone_args = _component(model, "backbone")
    selector, selector_args = _component(model, "selector")
    head, head_args = _component(model, "head")
    if head_args.get("scene_logits"):  # LayoutOIAHead's direct read-out of the scene (and its drop-path)
        alone = float(head_args.get("scene_logits_only") or 0.0)
        head += f"+readout (alone {alone:g})" if alone else "+readout"
        if head_args.get("scene_logits_residual"):
            head += " residual"
    action_weight = float(model.get("action_weight", 1.0))
    explanation_weight = float(model.get("explanation_weight", 1.0))
    lam = math.inf if action_weight == 0 else explanation_weight / action_weight
    if selector == "none":
        objects = "none"
    elif backbone_args.get("objects") == "labels":
        objects = "labels"  # oracle objects
    else:
        objects = "detector" if backbone == "FasterRCNN" else backbone
    return {
        "row.backbone": str(backbone_args.get("architecture", backbone)),
        "row.objects": objects,
        "row.global": "yes" if isinstance(model.get("global_module"), dict) else "no",
        "row.selector": selector,
        "row.k": str(selector_args["k"]) if "k" in selector_args else "-",
        "row.head": head,
        "row.geometry": "yes" if isinstance(model.get("geometry"), dict) else "no",
        "row.scene_branch": _component(model, "scene_branch")[0].removesuffix("SceneBranch") or "plain"
        if isinstance(model.get("scene_branch"), dict)
        else "no",
        "row.actions": "softmax" if model.get("action_loss") == "softmax" else "multi-label",
        "row.lambda": "inf" if math.isinf(lam) else f"{lam:g}",
        "row.balance": f"{float(model.get('explanation_balance') or 0.0):g}",
        "row.adjustment": f"{float(model.get('explanation_adjustment') or 0.0):g}",
        "row.corruption_augment": f"{float((data or {}).get('corruption_augment') or 0.0):g}",
    }


@dataclass(frozen=True)
class DatasetRecord:
    """What a run was trained or tested on, as the UI's Dataset column shows it.

    ``name`` is the data folder's name, ``sizes`` the usable samples (or frames) per split and
    ``label_files`` every split's label files, whose content makes the :attr:`digest`: the same
    labels give the same digest wherever the folder is.
    """

    name: str
    root: Path
    sizes: dict[str, int]
    label_files: tuple[Path, ...]

    @property
    def digest(self) -> str:
        h = hashlib.sha256()
        for path in sorted(self.label_files, key=lambda p: p.name):
            h.update(path.name.encode() + b"\0")
            with open(path, "rb") as f:
                for block in iter(lambda: f.read(1 << 20), b""):
                    h.update(block)
        return h.hexdigest()[:10]


def describe_dataset(datamodule, splits: tuple[str, ...] = ("train", "val", "test")) -> DatasetRecord | None:
    """The :class:`DatasetRecord` of a data module with a ``root`` and a ``split_data(split)``
    whose result holds ``samples`` (or ``frames``) and ``label_files`` (or one ``label_file``),
    as the OIA and the detector data modules do; None for any other. A split that cannot be
    read is left out (the run itself reports it when it needs the split)."""
    root, read = getattr(datamodule, "root", None), getattr(datamodule, "split_data", None)
    if root is None or read is None:
        return None
    sizes, files = {}, []
    for split in splits:
        try:
            data = read(split)
        except Exception:  # noqa: BLE001 - no label file for this split, or a broken one
            continue
        items = getattr(data, "samples", None)
        sizes[split] = len(items if items is not None else getattr(data, "frames", ()))
        files += list(getattr(data, "label_files", None) or [data.label_file])
    if not sizes:
        return None
    return DatasetRecord(Path(root).name, Path(root).resolve(), sizes, tuple(files))


# The dataset context of each Lightning stage (MLflow's convention: "training", "evaluation", ...).
_CONTEXTS = {"fit": "training", "validate": "validation", "test": "test"}


DATASET_RETRIES = 4


def log_dataset(run_id: str, record: DatasetRecord | None, stage: str) -> None:
    """Log ``record`` as the run's dataset input (once: a resumed or tested run keeps its first)."""
    from mlflow.entities import Dataset, DatasetInput, InputTag
    from mlflow.utils.mlflow_tags import MLFLOW_DATASET_CONTEXT

    if record is None:
        return
    c = client()
    try:
        digest = record.digest
    except OSError:  # a label file gone since it was read: the run goes on without its dataset
        return
    if any(
        d.dataset.name == record.name and d.dataset.digest == digest for d in c.get_run(run_id).inputs.dataset_inputs
    ):
        return
    dataset = Dataset(
        name=record.name,
        digest=digest,
        source_type="local",
        source=json.dumps({"uri": str(record.root)}),
        profile=json.dumps({f"{split} samples": n for split, n in record.sizes.items()}),
    )
    context = _CONTEXTS.get(str(getattr(stage, "value", stage)), str(stage))
    inputs = [DatasetInput(dataset, tags=[InputTag(MLFLOW_DATASET_CONTEXT, context)])]
    # Two runs starting at once (the suite's --jobs 2) can both find the experiment without this
    # dataset and both insert it: the store refuses the second (a unique constraint), and on a
    # retry finds it. The dataset is the run's description, not its result: after the retries the
    # run goes on without it, said in one line.
    for attempt in range(DATASET_RETRIES):
        try:
            c.log_inputs(run_id, datasets=inputs)
            return
        except Exception as err:  # noqa: BLE001 - the store's errors come as several types
            if attempt == DATASET_RETRIES - 1:
                print(
                    f"MLflow: the dataset input of run {run_id} was not logged ({type(err).__name__}: "
                    f"{str(err).splitlines()[0][:200]})",
                    file=sys.stderr,
                )
                return
            time.sleep(0.2 * (attempt + 1))
