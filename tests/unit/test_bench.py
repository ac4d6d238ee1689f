"""The benchmark records the command that makes its record again."""

from __future__ import annotations

import argparse
import importlib.util
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def _bench():
    spec = importlib.util.spec_from_file_location("bench", REPO / "benchmarks" / "bench.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_recorded_command_names_every_flag_that_shaped_or_placed_the_record():
    bench = _bench()
    plain = argparse.Namespace(quick=False, threads=None, only=None, out=str(bench.DEFAULT_OUT))
    assert bench.recorded_command(plain) == "make bench"
    args = argparse.Namespace(
        quick=True, threads=1, only=["scene_frozen", "scene_branch"], out="benchmarks/results/scene_branch.json"
    )
    assert bench.recorded_command(args) == (
        "make bench BENCH_ARGS='--quick --threads 1 --only scene_frozen scene_branch"
        " --out benchmarks/results/scene_branch.json'"
    )
