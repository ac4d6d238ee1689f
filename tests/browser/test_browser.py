"""The MLflow UI in a real browser (slow): `mlflow ui` on loopback against a store holding two named
runs, its run list loaded in headless Chromium, both names on the page. The server is always stopped.

    .venv/bin/python -m pytest -m slow tests/test_browser.py     # needs Debian's `chromium`
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
import urllib.request

import pytest
from browser import CHROMIUM

from oia_lightning.runtime import tracking

SERVER_START_S = 180  # the UI server imports MLflow's whole web app: tens of seconds on a busy 2-core machine

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(
        CHROMIUM is None, reason="no Chromium on PATH (Debian: apt-get install -y chromium; .ci/run installs it)"
    ),
]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_until_up(url: str, server: subprocess.Popen, log) -> None:
    deadline = time.monotonic() + SERVER_START_S
    while time.monotonic() < deadline:
        if server.poll() is not None:
            pytest.fail(f"mlflow ui exited with {server.returncode}:\n{log.read_text()[-3000:]}")
        try:
            with urllib.request.urlopen(url, timeout=5) as response:
                if response.status == 200:
                    return
        except OSError:
            time.sleep(1)
    pytest.fail(f"mlflow ui did not answer {url} within {SERVER_START_S} s:\n{log.read_text()[-3000:]}")


def _stop(server: subprocess.Popen) -> None:
    """Stop the server and every process it started (its own process group)."""
    if server.poll() is None:
        os.killpg(server.pid, signal.SIGTERM)
        try:
            server.wait(timeout=15)
        except subprocess.TimeoutExpired:
            pass
    try:  # its job runners may outlive it: the whole group goes
        os.killpg(server.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    server.wait(timeout=15)


def test_the_ui_lists_both_runs_by_name(tmp_path, monkeypatch):
    store = f"sqlite:///{tmp_path}/mlflow.db"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", store)
    names = ("top10-s0", "local_only-s1")
    for name in names:
        run_id = tracking.create_run("browser-check", name, {}, source="oia fit")
        tracking.client().set_terminated(run_id, "FINISHED")
    experiment_id = tracking.client().get_experiment_by_name("browser-check").experiment_id

    port = _free_port()
    log = tmp_path / "server.log"
    with open(log, "w") as out:
        server = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "mlflow",
                "ui",
                "--backend-store-uri",
                store,
                "--default-artifact-root",
                str(tmp_path / "artifacts"),
                "--host",
                "127.0.0.1",
                "--port",
                str(port),
            ],
            stdout=out,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
    try:
        _wait_until_up(f"http://127.0.0.1:{port}/health", server, log)
        # The UI is a JavaScript app: the virtual time budget lets it fetch and draw the runs.
        page = f"http://127.0.0.1:{port}/#/experiments/{experiment_id}/runs?workflowType=machine_learning"
        browser = subprocess.run(
            [
                CHROMIUM,
                "--headless",
                "--no-sandbox",
                "--disable-gpu",
                f"--user-data-dir={tmp_path / 'profile'}",
                "--virtual-time-budget=30000",
                "--dump-dom",
                page,
            ],
            capture_output=True,
            text=True,
            timeout=240,
        )
        dom = browser.stdout
        assert "mlflow" in dom.lower(), (
            f"Chromium returned no page (exit {browser.returncode}): {browser.stderr[-2000:]}"
        )
        for name in names:
            assert name in dom, f"run {name} not in the run list of {page}"
    finally:
        _stop(server)
    assert server.poll() is not None
