"""Callbacks the CLI tests load by class path (``--trainer.callbacks+=cli_helpers.InterruptAt``)."""

from lightning.pytorch import Callback


class InterruptAt(Callback):
    """Raises KeyboardInterrupt (as Ctrl-C would) at ``batch`` of ``epoch``."""

    def __init__(self, epoch: int = 1, batch: int = 1) -> None:
        self.epoch = epoch
        self.batch = batch

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:
        if trainer.current_epoch == self.epoch and batch_idx == self.batch:
            raise KeyboardInterrupt


class PoisonLossAt(Callback):
    """Makes the loss NaN from ``step`` on (on rank ``rank`` only, when given), to exercise the
    non-finite loss stop."""

    def __init__(self, step: int = 2, rank: int | None = None) -> None:
        self.step = step
        self.rank = rank

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:
        if trainer.global_step >= self.step and self.rank in (None, trainer.global_rank):
            batch["actions"][:] = float("nan")


class InterruptPredictAt(Callback):
    """Raises KeyboardInterrupt (as Ctrl-C would) when predict batch ``batch`` starts."""

    def __init__(self, batch: int = 1) -> None:
        self.batch = batch

    def on_predict_batch_start(self, trainer, pl_module, batch, batch_idx, dataloader_idx=0) -> None:
        if batch_idx == self.batch:
            raise KeyboardInterrupt


class InterruptTestAt(InterruptPredictAt):
    """Raises KeyboardInterrupt (as Ctrl-C would) when test batch ``batch`` starts."""

    def on_test_batch_start(self, trainer, pl_module, batch, batch_idx, dataloader_idx=0) -> None:
        self.on_predict_batch_start(trainer, pl_module, batch, batch_idx, dataloader_idx)


class HardExitAt(Callback):
    """Ends the process at once, as a kill -9 or a lost node would (no hook, no checkpoint), when
    training step ``step`` starts."""

    def __init__(self, step: int = 3) -> None:
        self.step = step

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:
        if trainer.global_step == self.step:
            import os

            os._exit(9)
