"""What each stage logs to its MLflow run, and how the run ends.

:class:`TrackingCallback` logs the resolved config, the flat parameters
(:mod:`oia_lightning.runtime.params`), the dataset as the run's dataset input
(:func:`log_dataset`, shown in the UI's Dataset column) and what ran the stage
(:func:`runtime_tags`); :class:`OIAMLFlowLogger` marks an interrupted run KILLED. The run itself is
made and found by :mod:`oia_lightning.runtime.tracking`.
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from lightning.pytorch import Callback, LightningModule, Trainer
from lightning.pytorch.loggers import MLFlowLogger
from lightning.pytorch.utilities.exceptions import SIGTERMException

from oia_lightning.runtime.checkpoints import LAST, file_name
from oia_lightning.runtime.tags import RESUMED_WITH_TAG
from oia_lightning.runtime.tracking import RUN_ID_KEY, client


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
        last = Path(self.checkpoint_dir or trainer.checkpoint_callback.dirpath) / file_name(LAST)
        if not last.exists():
            trainer.save_checkpoint(last)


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
