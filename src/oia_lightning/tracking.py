"""Where runs are tracked: MLflow store, run lookup, checkpoints, and the run id carried for resume.

The store is ``$MLFLOW_TRACKING_URI`` when set (a team server works unchanged), else
``sqlite:///mlruns/mlflow.db``; artifacts of a local store live under ``mlruns/``. Each training
run's checkpoints are written into the run's own artifact folder (``.../artifacts/checkpoints``)
when that folder is local, so the MLflow UI lists them and a new process finds them again;
for a remote artifact store they are kept in ``mlruns/checkpoints/<run id>`` and uploaded.
Every checkpoint records its MLflow run id, so resuming continues the same run.
"""

from __future__ import annotations

import os
import subprocess
from pathlib import Path
from urllib.parse import unquote, urlparse

import torch
from lightning.pytorch import Callback, LightningModule, Trainer
from lightning.pytorch.loggers import MLFlowLogger
from lightning.pytorch.utilities.exceptions import SIGTERMException

DEFAULT_TRACKING_URI = "sqlite:///mlruns/mlflow.db"
DEFAULT_EXPERIMENT = "oia"
CONFIG_TAG = "oia.config"  # the config file(s), as resolved paths
DATA_ROOT_TAG = "oia.data_root"  # the dataset folder, as a resolved path
SEED_TAG = "oia.seed"
SUBCOMMAND_TAG = "oia.subcommand"
# What makes two runs the same experiment, for `--ckpt_path last|best` (see matching_runs).
IDENTITY_TAGS = (CONFIG_TAG, DATA_ROOT_TAG, SEED_TAG)
# A parameter a resumed run was given with another value than the run logged (MLflow parameters
# cannot change): ``oia.resumed_with.<param>`` = the new value.
RESUMED_WITH_TAG = "oia.resumed_with."
RUN_ID_KEY = "mlflow_run_id"
# Set by the process that created the run, so DDP worker processes join it instead of making their own.
RUN_ID_ENV = "OIA_MLFLOW_RUN_ID"


def tracking_uri() -> str:
    uri = os.environ.get("MLFLOW_TRACKING_URI") or DEFAULT_TRACKING_URI
    if uri.startswith("sqlite:///"):
        Path(uri[len("sqlite:///") :]).parent.mkdir(parents=True, exist_ok=True)
    return uri


def client():
    from mlflow.tracking import MlflowClient

    return MlflowClient(tracking_uri())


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


def git_commit() -> str | None:
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5, check=True)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() or None


def get_or_create_experiment(name: str) -> str:
    c = client()
    exp = c.get_experiment_by_name(name)
    if exp is not None:
        if exp.lifecycle_stage == "deleted":
            c.restore_experiment(exp.experiment_id)
        return exp.experiment_id
    return c.create_experiment(name)


def create_run(experiment: str, run_name: str | None, tags: dict[str, str]) -> str:
    from mlflow.utils.mlflow_tags import MLFLOW_RUN_NAME

    tags = dict(tags)
    if run_name:
        tags[MLFLOW_RUN_NAME] = run_name
    commit = git_commit()
    if commit:
        tags.setdefault("mlflow.source.git.commit", commit)
    run = client().create_run(get_or_create_experiment(experiment), tags=tags)
    return run.info.run_id


def run_identity(config_files: list[str], data_root: str | None, seed: object) -> dict[str, str]:
    """The tags that make runs the same experiment: the config files and the data root as resolved
    paths (``./configs/x.yaml`` and ``configs/x.yaml`` are one file), and the seed."""
    return {
        CONFIG_TAG: "; ".join(str(Path(f).expanduser().resolve()) for f in config_files),
        DATA_ROOT_TAG: str(Path(data_root).expanduser().resolve()) if data_root is not None else "",
        SEED_TAG: str(seed),
    }


def matching_runs(experiment: str, identity: dict[str, str], subcommand: str = "fit") -> list:
    """The runs of ``subcommand`` in ``experiment`` whose tags equal ``identity`` (see
    :func:`run_identity`), newest first. (Compared here, not in a filter string, so that a path
    may hold any character.)"""
    c = client()
    exp = c.get_experiment_by_name(experiment)
    if exp is None:
        return []
    runs, token = [], None
    while True:
        page = c.search_runs(
            [exp.experiment_id], filter_string=f"tags.`{SUBCOMMAND_TAG}` = '{subcommand}'",
            order_by=["attributes.start_time DESC"], max_results=1000, page_token=token,
        )
        runs += [r for r in page if all(r.data.tags.get(k) == v for k, v in identity.items())]
        token = page.token
        if not token:
            return runs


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


def checkpoint_run_id(path: str | Path) -> str | None:
    ckpt = torch.load(path, map_location="cpu", weights_only=True)
    return ckpt.get(RUN_ID_KEY)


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


class TrackingCallback(Callback):
    """Logs the resolved config, flat parameters and tags; stamps checkpoints with the run id;
    on Ctrl-C or SIGTERM leaves a resumable ``last.ckpt`` and marks the run KILLED."""

    def __init__(self, logger: OIAMLFlowLogger, config_yaml: str, params: dict[str, str], checkpoint_dir: Path | None) -> None:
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
