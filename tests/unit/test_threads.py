"""Threads chosen from the cores a process may use, and single-threaded DataLoader workers."""

from __future__ import annotations

import cv2
import torch
from torch.utils.data import DataLoader, Dataset

from oia_lightning.runtime import threads


def test_intra_op_threads_follow_the_environment_then_the_cores(monkeypatch):
    monkeypatch.setattr(threads, "available_cores", lambda: 6)
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    assert threads.intra_op_threads() == 6
    monkeypatch.setenv("OMP_NUM_THREADS", "3")
    assert threads.intra_op_threads() == 3  # the user's choice wins


def test_available_cores_is_the_affinity_not_the_machine(monkeypatch):
    monkeypatch.setattr(threads.os, "sched_getaffinity", lambda pid: {0})
    assert threads.available_cores() == 1


def test_configure_sets_torch_once(monkeypatch):
    monkeypatch.setattr(threads, "_configured", None)
    counts = iter([3, 1])
    monkeypatch.setattr(threads, "intra_op_threads", lambda: next(counts))
    before = torch.get_num_threads()
    try:
        assert threads.configure() == 3 and torch.get_num_threads() == 3
        assert threads.configure() == 3 and torch.get_num_threads() == 3  # set once
    finally:
        torch.set_num_threads(before)


def test_importing_the_package_makes_waiting_threads_sleep():
    import os

    assert os.environ.get("OMP_WAIT_POLICY") == "PASSIVE"


class _Threads(Dataset):
    def __len__(self) -> int:
        return 2

    def __getitem__(self, i: int) -> tuple[int, int]:
        return torch.get_num_threads(), cv2.getNumThreads()


def test_workers_run_on_one_thread_and_the_main_process_keeps_its_own(tiny_root):
    from oia_lightning.data.datamodule import OIADataModule

    before = cv2.getNumThreads()
    try:
        cv2.setNumThreads(2)
        dm = OIADataModule(root=str(tiny_root), num_workers=0)
        dm.setup("fit")
        dm.train_dataloader()
        assert cv2.getNumThreads() == 2  # no workers: the main process decodes, with its threads
        dm = OIADataModule(root=str(tiny_root), num_workers=1)
        dm.setup("fit")
        dm.train_dataloader()
        assert cv2.getNumThreads() == 1  # set before the workers fork, so each inherits it
        seen = list(DataLoader(_Threads(), batch_size=None, num_workers=1))
        assert [tuple(map(int, s)) for s in seen] == [(1, 1), (1, 1)]
    finally:
        cv2.setNumThreads(before)
