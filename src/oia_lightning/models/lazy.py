"""The build contract of the components whose sizes follow their inputs.

A selector, global module, geometry or head left without its channel counts is built by the OIA
module from the backbone's sizes (its ``build(...)``; or at construction, when they are given).
Every one goes through :func:`build_once`: the first build makes the layers and records the sizes
(``built_sizes``); a build with the same sizes again is a no-op (a model built at construction and
then wired); one with other sizes raises, naming the component and both sizes, rather than keep
layers that do not fit its inputs.
"""

from __future__ import annotations

from collections.abc import Callable

from torch import nn


def build_once(component: nn.Module, what: str, sizes: dict[str, int], build: Callable[[], object]) -> None:
    """Run ``build`` the first time ``component`` is built, and record ``sizes`` ({what: how many},
    e.g. ``{"channels": 256}``) once it has succeeded.

    Raises:
        ValueError: ``component`` was built for other sizes, e.g. ``OIAHead: head built for 256
            channels, 10 objects, inputs give 512 channels, 10 objects``.
    """
    built = component.__dict__.get("built_sizes")
    if built is None:
        build()
        component.built_sizes = dict(sizes)
    elif built != sizes:
        raise ValueError(f"{type(component).__name__}: {what} built for {_sizes(built)}, inputs give {_sizes(sizes)}")


def _sizes(sizes: dict[str, int]) -> str:
    return ", ".join(f"{n} {name}" for name, n in sizes.items())
