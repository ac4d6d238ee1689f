"""Where a suite's runs execute: here, or as jobs of a cluster through submitit.

``oia ablations --launcher local`` (the default) runs each row x seed as child processes of this
one. ``--launcher slurm`` submits each as a SLURM job through `submitit
<https://github.com/facebookincubator/submitit>`_ (GPUs, time limit, partition, CPUs and memory
from the options below); ``--launcher submitit-local`` runs the same job objects through
submitit's local executor, on this machine (what the tests use). Either way a job is the same call
as a local run, :func:`oia_lightning.experiments.ablations.execute`: it skips what is finished and resumes what
was interrupted, so a suite re-submitted after a job was killed goes on where it stopped.

The jobs log to the MLflow store of ``MLFLOW_TRACKING_URI``, which they must reach: on a cluster an
MLflow server (``mlflow server ...``; ``MLFLOW_TRACKING_URI=http://host:5000``) or a sqlite file on a
filesystem every node mounts. submitit keeps each job's output under ``<log dir>/submitit/``.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

LAUNCHERS = ("local", "submitit-local", "slurm")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The launcher options of ``oia ablations``."""
    parser.add_argument(
        "--launcher",
        choices=LAUNCHERS,
        default="local",
        help="local: child processes here (default); slurm: one SLURM job per run, through submitit; "
        "submitit-local: the same jobs through submitit's local executor",
    )
    parser.add_argument("--partition", default=None, help="slurm: the partition to submit to")
    parser.add_argument("--gpus-per-job", type=int, default=None, help="slurm: GPUs per job (default 1)")
    parser.add_argument("--cpus-per-job", type=int, default=None, help="CPUs per job (default: submitit's)")
    parser.add_argument("--mem-gb", type=int, default=None, help="memory per job, GB (default: submitit's)")
    parser.add_argument(
        "--timeout-min", type=int, default=24 * 60, help="time limit of each job, minutes (default: %(default)s)"
    )


class SubmititLauncher:
    """Runs ``fn(*args)`` as a submitit job and waits for its result (a job killed or failed raises)."""

    def __init__(self, folder: Path, cluster: str, parameters: dict[str, Any]) -> None:
        import submitit

        self.executor = submitit.AutoExecutor(folder=str(folder), cluster=cluster)
        self.executor.update_parameters(**parameters)
        self.cluster = cluster

    def __call__(self, fn: Callable, *args: Any):
        job = self.executor.submit(fn, *args)
        print(f"      submitted as {self.cluster} job {job.job_id} (output in {job.paths.stdout})", flush=True)
        return job.result()


def make_launcher(args: argparse.Namespace, folder: Path, tracking_uri: str) -> SubmititLauncher | None:
    """The launcher ``args`` ask for (None: local child processes), its jobs' files under ``folder``."""
    if args.launcher == "local":
        return None
    slurm = args.launcher == "slurm"
    parameters: dict[str, Any] = {"name": "oia-ablations", "timeout_min": args.timeout_min}
    if args.cpus_per_job is not None:
        parameters["cpus_per_task"] = args.cpus_per_job
    if args.mem_gb is not None:
        parameters["mem_gb"] = args.mem_gb
    if slurm:
        parameters["gpus_per_node"] = 1 if args.gpus_per_job is None else args.gpus_per_job
        if args.partition:
            parameters["slurm_partition"] = args.partition
        if tracking_uri.startswith(("sqlite:", "file:")) or "://" not in tracking_uri:
            print(
                f"note: the jobs log to {tracking_uri}: every node must reach that file (a shared filesystem), "
                "or set MLFLOW_TRACKING_URI to an MLflow server",
                file=sys.stderr,
            )
    return SubmititLauncher(folder / "submitit", "slurm" if slurm else "local", parameters)
