"""Stop training at a NaN or infinite loss, on every DDP rank, without a host sync per step.

:class:`NonFiniteWatch` keeps the first training step whose loss was not finite on the device
(each step's check queues there undisturbed); every ``NON_FINITE_CHECK_EVERY`` steps (and at an
epoch's last batch, and before validation) the OIA module gathers it from every rank and raises
:class:`~oia_lightning.errors.NonFiniteLossError` on all of them.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

from oia_lightning.errors import NonFiniteLossError

# Training steps between the checks for a non-finite loss. Each check is one collective over the
# DDP ranks (and one host sync); between checks the steps queue on the device undisturbed.
NON_FINITE_CHECK_EVERY = 8
_NO_STEP = float("inf")


class NonFiniteWatch:
    """The first training step whose loss was not finite, as (step, epoch, batch, loss), kept on
    the loss's device (``first_bad`` (4,) float64; its step is infinite while every loss was finite)."""

    def __init__(self) -> None:
        self.first_bad: Tensor | None = None

    def note(self, loss: Tensor, step: int, epoch: int, batch_idx: int) -> None:
        """Remember ``loss`` (a scalar) when it is the first NaN or infinite one, without a host sync."""
        if self.first_bad is None or self.first_bad.device != loss.device:
            self.first_bad = torch.tensor([_NO_STEP, 0, 0, 0], dtype=torch.float64, device=loss.device)
        here = loss.double().expand(4).clone()  # (step, epoch, batch, loss)
        here[0], here[1], here[2] = step, epoch, batch_idx  # scalar fills: no host copy
        first_here = ~torch.isfinite(loss) & (self.first_bad[0] == _NO_STEP)
        self.first_bad = torch.where(first_here, here, self.first_bad)

    def check(self, all_gather: Callable[[Tensor], Tensor]) -> None:
        """Raise :class:`NonFiniteLossError` on every rank when the loss of any rank went non-finite
        (``all_gather``: the module's, stacking each rank's tensor).

        A collective: every rank calls it at the same point (every ``NON_FINITE_CHECK_EVERY``
        batches, at an epoch's last batch, before validation), so no rank is left waiting. Not in
        an epoch-end hook: there rank 0's progress bar syncs the logged metrics first, and a
        collective of ours would meet the others' in another order."""
        if self.first_bad is None:
            return
        gathered = all_gather(self.first_bad).view(-1, 4).cpu()  # (world size, 4)
        rank = int(gathered[:, 0].argmin())
        step, epoch, batch_idx, loss = gathered[rank].tolist()
        if step == _NO_STEP:
            return
        where = f" on rank {rank}" if len(gathered) > 1 else ""
        raise NonFiniteLossError(
            f"The training loss became {loss} at step {int(step)}{where} (epoch {int(epoch)}, batch {int(batch_idx)}); "
            f"the run stops, earlier checkpoints are kept."
        )
