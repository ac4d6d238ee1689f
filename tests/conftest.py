"""Session-wide fixtures: one tiny synthetic dataset and one MLflow store for all CLI tests."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from tiny import synthetic_root

os.environ.setdefault("NO_ALBUMENTATIONS_UPDATE", "1")


@pytest.fixture(scope="session")
def tiny_root(tmp_path_factory) -> Path:
    """A 12/6/6-image synthetic dataset at 64x112, made once per test session."""
    return synthetic_root(tmp_path_factory.mktemp("synthetic"), 12, 6, 6)


@pytest.fixture(scope="session")
def mlflow_store(tmp_path_factory) -> str:
    """One sqlite tracking store shared by the session (each new store costs seconds)."""
    folder = tmp_path_factory.mktemp("mlflow")
    uri = f"sqlite:///{folder}/mlflow.db"
    old = os.environ.get("MLFLOW_TRACKING_URI")
    os.environ["MLFLOW_TRACKING_URI"] = uri
    from oia_lightning.runtime import tracking

    # The store fixes its default artifact root (./mlruns) when first opened: open it from its
    # own folder, so that no test run writes artifacts into the working tree.
    cwd = os.getcwd()
    os.chdir(folder)
    try:
        tracking.get_or_create_experiment("warm-up")  # creates the schema once
    finally:
        os.chdir(cwd)
    yield uri
    if old is None:
        os.environ.pop("MLFLOW_TRACKING_URI", None)
    else:
        os.environ["MLFLOW_TRACKING_URI"] = old


@pytest.fixture
def in_tmp_cwd(tmp_path, monkeypatch) -> Path:
    """Run in an empty folder so artifacts of a local store never land in the repository."""
    monkeypatch.chdir(tmp_path)
    return tmp_path
