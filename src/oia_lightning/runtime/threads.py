"""CPU threads that fit the cores a process may use, set once per process.

Left alone, torch starts one intra-op thread per core of the machine, OpenCV as many again in
every DataLoader worker, and OpenMP's threads spin while they wait for work. Two trainings on
one machine (a demo beside a suite, two suite jobs) then fight over the cores, each spinning in
the other's time. Here:

* intra-op threads: ``OMP_NUM_THREADS`` when it is set, else the cores this process may run on
  (its CPU affinity, not the machine's count);
* waiting threads sleep rather than spin (``OMP_WAIT_POLICY=PASSIVE``, which importing
  ``oia_lightning`` sets before torch loads OpenMP, unless the environment says otherwise);
* every DataLoader worker runs on one thread (torch's and OpenCV's).
"""

from __future__ import annotations

import os

_configured: int | None = None


def available_cores() -> int:
    """Cores this process may run on (its affinity mask; ``os.cpu_count()`` where there is none)."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def intra_op_threads() -> int:
    """The intra-op thread count: ``OMP_NUM_THREADS`` when set, else the cores available."""
    env = os.environ.get("OMP_NUM_THREADS", "")
    if env.isdigit() and int(env) > 0:
        return int(env)
    return available_cores()


def configure() -> int:
    """Set torch's intra-op threads for this process, once (later calls keep the first choice);
    returns the count."""
    global _configured
    if _configured is None:
        import torch

        _configured = intra_op_threads()
        torch.set_num_threads(_configured)
    return _configured


def single_threaded_workers(num_workers: int) -> None:
    """Before a DataLoader forks ``num_workers`` workers: OpenCV on one thread (in this process,
    so that each worker inherits it; set in a forked worker, OpenCV can wait forever on the
    parent's pool threads, which the fork did not copy). torch's workers take one thread each
    already."""
    if num_workers > 0:
        import cv2

        cv2.setNumThreads(1)
