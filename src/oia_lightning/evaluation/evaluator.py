"""What every test-time measure shares: the rows of a batch that count, sums over the DDP ranks,
and tensors gathered from every rank.

A measure (grounding, calibration, tuned thresholds, objects removed, conditions, corruptions, the
test figures) is a :class:`TestEvaluator`: at ``oia test`` it collects what each batch gives in
``on_test_batch_end`` and computes and logs at ``on_test_epoch_end``. Under DDP the sampler pads a
rank's share with repeated frames (``batch["padding"]``, :class:`~oia_lightning.data.datasets.EvalShardSampler`),
which every measure leaves out so that each frame counts once.
"""

from __future__ import annotations

from typing import Any

import torch
from lightning.pytorch import Callback, LightningModule, Trainer
from torch import Tensor


class TestEvaluator(Callback):
    """Base of the test-time measures: :meth:`scored`, :meth:`kept`, :meth:`summed`, :meth:`collect`
    and :meth:`gathered`."""

    #: The attribute of the test step's outputs (an ``OIAOutput``) a measure reads.
    NEEDS = "explanation_logits"

    def scored(self, outputs: Any) -> bool:
        """Whether the test step gave outputs this measure can score."""
        return outputs is not None and hasattr(outputs, self.NEEDS)

    @staticmethod
    def kept(batch: dict[str, Any], size: int, device: torch.device | str | None = None) -> Tensor:
        """(B,) bool: the rows of a batch of ``size`` frames that count (DDP's padding dropped)."""
        padding = batch.get("padding")
        if padding is None:
            return torch.ones(size, dtype=torch.bool, device=device)
        return (~padding).to(device) if device is not None else ~padding

    @staticmethod
    def summed(trainer: Trainer, values: Tensor) -> Tensor:
        """``values`` summed over the DDP ranks (themselves on one process)."""
        return trainer.strategy.reduce(values, reduce_op="sum") if trainer.world_size > 1 else values

    def start_collecting(self) -> None:
        """Empty the collection (at the start of a test)."""
        self._collected: dict[str, list[Tensor]] = {}

    def collect(self, batch: dict[str, Any], **tensors: Tensor) -> None:
        """Keep this batch's tensors (each (B, ...), on any device) with its rows that count, for
        :meth:`gathered`."""
        if not hasattr(self, "_collected"):
            self.start_collecting()
        size = len(next(iter(tensors.values())))
        for name, t in {**tensors, "_kept": self.kept(batch, size)}.items():
            self._collected.setdefault(name, []).append(t.detach())

    def gathered(self, trainer: Trainer, pl_module: LightningModule) -> dict[str, Tensor]:
        """What :meth:`collect` kept, from every rank (each holds as many rows: the padding makes
        them equal), the padding dropped, on the CPU; {} when nothing was collected. The
        collection is emptied."""
        collected, self._collected = getattr(self, "_collected", {}), {}
        if not collected:
            return {}
        out = {name: torch.cat([p.to(parts[0].device) for p in parts]) for name, parts in collected.items()}
        if trainer.world_size > 1:
            out = {name: pl_module.all_gather(t).flatten(0, 1) for name, t in out.items()}
        kept = out.pop("_kept").bool()
        return {name: t[kept.to(t.device)].cpu() for name, t in out.items()}
