"""``oia`` commands in child processes, as the ablation suite runs them: each command's output
appended to its log, Ctrl-C and SIGTERM passed on so that a run saves its ``last.ckpt`` and marks
itself KILLED, and a file descriptor (the suite's lock) inherited by every child, so that a run
that outlives its runner still holds it. With several GPUs visible and several runs at a time,
each worker thread's children see one GPU of their own (:func:`spread_over_gpus`)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
from contextlib import contextmanager
from pathlib import Path

from oia_lightning.runtime import tracking

__all__ = ["child_env", "inherited_by_children", "run_cli", "spread_over_gpus", "tail", "terminate_children"]

# The descriptor every child inherits (the suite lock's: a run that outlives its runner, killed
# with -9, still holds the suite, so no second runner can resume it meanwhile).
_inherited_fd: int | None = None


_slot = threading.local()  # .gpu: the GPU this thread's children see (None: every GPU the parent sees)


def visible_gpus() -> list[str]:
    """The GPUs this process may use, as CUDA_VISIBLE_DEVICES names them (or by index)."""
    visible = os.environ.get("CUDA_VISIBLE_DEVICES")
    if visible is not None:
        return [g.strip() for g in visible.split(",") if g.strip() and g.strip() != "-1"]
    import torch

    return [str(i) for i in range(torch.cuda.device_count())]


def spread_over_gpus(parallel: int):
    """A thread-pool initializer giving each of ``parallel`` worker threads one visible GPU in
    turn (their runs' processes see only it), or None with fewer than two GPUs or one worker."""
    gpus = visible_gpus() if parallel > 1 else []
    if len(gpus) < 2:
        return None
    print(f"Runs spread over GPUs {', '.join(gpus)}: each of the {parallel} at a time sees one", flush=True)
    taken = iter(range(1 << 30))
    lock = threading.Lock()

    def take_one() -> None:
        with lock:
            _slot.gpu = gpus[next(taken) % len(gpus)]

    return take_one


def child_env() -> dict[str, str]:
    """The environment of a child ``oia`` process: this one's, never its MLflow run, and the GPU
    of this thread when :func:`spread_over_gpus` gave it one."""
    env = {**os.environ, "NO_ALBUMENTATIONS_UPDATE": "1"}
    env.pop(tracking.RUN_ID_ENV, None)  # never join the run of a parent process
    gpu = getattr(_slot, "gpu", None)
    if gpu is not None:
        env["CUDA_VISIBLE_DEVICES"] = gpu
    return env


def run_cli(args: list[str], log: Path) -> int:
    """``oia <args>`` in its own process, its output appended to ``log``; the exit code.

    On Ctrl-C (which the child receives too) or SIGTERM, the child is given time to save its
    ``last.ckpt`` and mark its run KILLED before the runner stops."""
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "a") as out:
        out.write(f"\n$ oia {' '.join(args)}\n")
        out.flush()
        env = child_env()
        proc = subprocess.Popen(
            [sys.executable, "-m", "oia_lightning.cli", *args],
            stdout=out,
            stderr=subprocess.STDOUT,
            env=env,
            pass_fds=() if _inherited_fd is None else (_inherited_fd,),
        )
        if threading.current_thread() is not threading.main_thread():  # run_suite's SIGTERM handler stops it
            _live.add(proc)
            try:
                return proc.wait()
            finally:
                _live.discard(proc)
        previous = signal.signal(signal.SIGTERM, lambda *_: (proc.terminate(), _raise_interrupt()))
        try:
            return proc.wait()
        except KeyboardInterrupt:
            try:
                proc.wait(timeout=120)
            except subprocess.TimeoutExpired:
                proc.kill()
            raise
        finally:
            signal.signal(signal.SIGTERM, previous)


# The runs' processes started by run_suite's worker threads (parallel > 1).
_live: set[subprocess.Popen] = set()


def terminate_children(*_) -> None:
    for proc in list(_live):
        proc.terminate()  # each saves its last.ckpt and marks its run KILLED
    _raise_interrupt()


def _raise_interrupt() -> None:
    raise KeyboardInterrupt


def tail(path: Path, lines: int = 15) -> str:
    try:
        return "\n".join(path.read_text(errors="replace").splitlines()[-lines:])
    except OSError:
        return ""


@contextmanager
def inherited_by_children(fd: int):
    """While inside, every :func:`run_cli` child inherits the open descriptor ``fd``."""
    global _inherited_fd
    _inherited_fd = fd
    try:
        yield
    finally:
        _inherited_fd = None
