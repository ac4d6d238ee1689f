"""The private Lightning, torch and torchvision internals the package relies on, all here.

Each has no public equivalent in the versions ``pyproject.toml`` admits (the newest tested);
``tests/unit/test_compat.py`` checks every one against the installed versions, so a release that moves
one fails there, by name, instead of deep inside a run. Nothing else in the package may reach for
a private name of these libraries (``tests/unit/test_layout.py`` refuses it).

* :func:`cli_hyperparameters`: the config LightningCLI is building a module from (its
  ``_given_hyperparameters`` context), so that ``save_hyperparameters`` records the config under
  the CLI and leaves out modules built from Python.
* :data:`LIGHTNING_CLI_HOOKS`: the ``LightningCLI`` methods :class:`oia_lightning.cli.OIACLI`
  overrides: ``_prepare_subcommand_parser`` (arguments of one subcommand: ``add_arguments_to_parser``
  does not say which it is building) and ``_parse_ckpt_path`` (Lightning's own loads a checkpoint's
  hyper-parameters over the config; here the config is what runs), and ``_run_subcommand``, which
  ``oia export`` skips (the config parsed, the checkpoint resolved, nothing run). :func:`check_cli_hooks` names
  a missing one or one whose signature changed.
* :func:`shared_empty`: an uninitialised tensor in shared memory, allocated there as
  ``default_collate`` does (the public ``share_memory_()`` would allocate, then copy); falls back to
  the public way where the private one is gone.
* :func:`roi_align_inputs`: the steps ``torchvision.ops.MultiScaleRoIAlign`` runs before its RoI
  Align (the feature maps it reads, their scales and level mapper, the boxes as RoIs), for
  :class:`oia_lightning.detector.cpu_training.SparseBackwardRoIAlign`, which then runs its own.
"""

from __future__ import annotations

import inspect
from collections.abc import Sequence

import torch
from torch import Tensor

__all__ = ["LIGHTNING_CLI_HOOKS", "check_cli_hooks", "cli_hyperparameters", "roi_align_inputs", "shared_empty"]

#: LightningCLI methods overridden by OIACLI: name -> their parameters (after ``self``).
LIGHTNING_CLI_HOOKS: dict[str, tuple[str, ...]] = {
    "_prepare_subcommand_parser": ("klass", "subcommand", "kwargs"),
    "_parse_ckpt_path": (),
    "_run_subcommand": ("subcommand",),
}


def cli_hyperparameters() -> dict | None:
    """The hyper-parameters LightningCLI is instantiating a module with, None when the module is
    built from Python."""
    from lightning.pytorch.core.mixins.hparams_mixin import _given_hyperparameters

    return _given_hyperparameters.get()


def check_cli_hooks(cli_class: type) -> None:
    """Raise ImportError naming each of :data:`LIGHTNING_CLI_HOOKS` that ``cli_class`` (LightningCLI
    or a subclass) lacks or whose parameters differ from those the overrides were written for."""
    wrong = []
    for name, params in LIGHTNING_CLI_HOOKS.items():
        method = getattr(cli_class, name, None)
        found = None if method is None else tuple(inspect.signature(method).parameters)[1:]
        if found != params:
            wrong.append(
                f"{name}({', '.join(params)})" + (" is gone" if method is None else f" is now ({', '.join(found)})")
            )
    if wrong:
        import lightning

        raise ImportError(
            f"lightning {lightning.__version__}: LightningCLI.{'; '.join(wrong)}; "
            "oia_lightning.cli overrides it: install a lightning version pyproject.toml admits."
        )


def shared_empty(like: Tensor, shape: Sequence[int]) -> Tensor:
    """An uninitialised CPU tensor of ``shape`` with ``like``'s dtype, in shared memory (a DataLoader
    worker hands it to the training process without a copy)."""
    typed_storage = getattr(like, "_typed_storage", None)
    if typed_storage is not None and hasattr(typed_storage(), "_new_shared"):
        storage = typed_storage()._new_shared(int(torch.Size(shape).numel()), device=like.device)
        return like.new(storage).resize_(*shape)
    return torch.empty(tuple(shape), dtype=like.dtype).share_memory_()


def roi_align_inputs(
    pooler, x: dict[str, Tensor], boxes: list[Tensor], image_shapes: list[tuple[int, int]]
) -> tuple[list[Tensor], Tensor]:
    """What ``pooler`` (a ``MultiScaleRoIAlign``) computes before its RoI Align: the feature maps it
    pools from (``featmap_names`` of ``x``, in order) and the boxes as (K, 5) RoIs (batch index,
    x1, y1, x2, y2); sets its ``scales`` and ``map_levels`` on the first call, as it does."""
    from torchvision.ops.poolers import _convert_to_roi_format, _filter_input, _setup_scales

    features = _filter_input(x, pooler.featmap_names)
    if pooler.scales is None or pooler.map_levels is None:
        pooler.scales, pooler.map_levels = _setup_scales(
            features, image_shapes, pooler.canonical_scale, pooler.canonical_level
        )
    return features, _convert_to_roi_format(boxes)
