"""Where runs are tracked: MLflow store, run lookup, checkpoints, and the run id carried for resume.

The store is ``$MLFLOW_TRACKING_URI`` when set (a team server works unchanged), else
``sqlite:///mlruns/mlflow.db``; artifacts of a local store live under ``mlruns/``. Each training
run's checkpoints are written into the run's own artifact folder (``.../artifacts/checkpoints``)
when that folder is local, so the MLflow UI lists them and a new process finds them again;
for a remote artifact store they are kept in ``mlruns/checkpoints/<run id>`` and uploaded.
Every checkpoint records its MLflow run id, so resuming continues the same run.

What a person reads in the MLflow UI is set here too: each run's name (:func:`run_name`, never
MLflow's random one), experiments created as model-training experiments (the UI opens them on the
training runs) and the source (command and git commit). What each stage logs to its run (the
config, parameters, the dataset) is :mod:`oia_lightning.runtime.mlflow_logging`'s; the tags are
named in :mod:`oia_lightning.runtime.tags`.
"""

from __future__ import annotations

import os
import subprocess
from pathlib import Path
from urllib.parse import unquote, urlparse

from oia_lightning.runtime import paths
from oia_lightning.runtime.tags import (
    CONFIG_TAG,
    DATA_ROOT_TAG,
    EXPERIMENT_KIND_TAG,
    GIT_DIRTY_TAG,
    MODEL_TRAINING,
    SEED_TAG,
    SUBCOMMAND_TAG,
)

DEFAULT_TRACKING_URI = "sqlite:///mlruns/mlflow.db"
RUN_ID_KEY = "mlflow_run_id"
# Set by the process that created the run, so DDP worker processes join it instead of making their own.
RUN_ID_ENV = "OIA_MLFLOW_RUN_ID"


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


def run_name(stem: str | None, seed: object, kind: str = "", subcommand: str = "fit") -> str:
    """A new run's name: ``<stem>-s<seed>`` (``top10-s0``; ``stem`` a config file's stem or a
    suite's row), with ``kind`` in front for another model (``detector-demo-s0``) and the subcommand
    after the stem for a run that does not train (``top10-test-s0``); set on every new run so that
    no random generator names it."""
    name = stem or "oia"
    name = f"{kind}-{name}" if kind else name
    name = name if subcommand == "fit" else f"{name}-{subcommand}"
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
    accepted = {**{k: {v} for k, v in identity.items()}, CONFIG_TAG: former_identities(identity.get(CONFIG_TAG, ""))}
    return [r for r in runs if all(r.data.tags.get(k) in values for k, values in accepted.items())]


def former_identities(config_tag: str) -> set[str]:
    """The config tag ``config_tag`` and every one a run recorded before its configs moved
    (``configs/moved.yaml``: a run of ``configs/top10.yaml`` is one of ``configs/paper/top10.yaml``)."""
    import itertools

    files = [f for f in config_tag.split("; ") if f]
    choices = [[f, *map(str, paths.former_paths(f))] for f in files]
    return {"; ".join(c) for c in itertools.product(*choices)} | {config_tag}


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
