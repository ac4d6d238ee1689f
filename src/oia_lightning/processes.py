"""``oia`` commands in child processes, as the ablation suite runs them: each command's output
appended to its log, Ctrl-C and SIGTERM passed on so that a run saves its ``last.ckpt`` and marks
itself KILLED, and a file descriptor (the suite's lock) inherited by every child, so that a run
that outlives its runner still holds it."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
from contextlib import contextmanager
from pathlib import Path

from oia_lightning import tracking

__all__ = ["inherited_by_children", "run_cli", "tail", "terminate_children"]

# The descriptor every child inherits (the suite lock's: a run that outlives its runner, killed
# with -9, still holds the suite, so no second runner can resume it meanwhile).
_inherited_fd: int | None = None


def run_cli(args: list[str], log: Path) -> int:
    """``oia <args>`` in its own process, its output appended to ``log``; the exit code.

    On Ctrl-C (which the child receives too) or SIGTERM, the child is given time to save its
    ``last.ckpt`` and mark its run KILLED before the runner stops."""
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "a") as out:
        out.write(f"\n$ oia {' '.join(args)}\n")
        out.flush()
        env = {**os.environ, "NO_ALBUMENTATIONS_UPDATE": "1"}
        env.pop(tracking.RUN_ID_ENV, None)  # never join the run of a parent process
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
