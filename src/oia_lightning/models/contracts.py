"""What the OIA module reads of each component: one Protocol per component kind, and the wiring.

A component is any ``nn.Module`` that has its kind's members (no base class to inherit): the
shipped ones state each, and :func:`check_components` refuses a component that lacks one when the
model is built, naming the component and what it lacks, instead of an ``AttributeError`` (or a
silent default) halfway through training. What each forward takes and returns is in the
component modules' docstrings (:mod:`~oia_lightning.models.backbones`,
:mod:`~oia_lightning.models.selectors`, :mod:`~oia_lightning.models.heads`, ...).

:func:`wire_components` checks them, then lets the channel counts follow the inputs: each
component left without its sizes is built (``build(...)``, :mod:`~oia_lightning.models.lazy`)
from those the backbone and the components before it give.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol, runtime_checkable

from oia_lightning.models.heads import GlobalHead
from oia_lightning.models.selectors import Selection


@runtime_checkable
class Backbone(Protocol):
    """``forward(images, file_names=None)`` -> :class:`~oia_lightning.data.outputs.BackboneOutput`."""

    global_channels: int  # C of its global feature map
    object_channels: int  # C of each object's features; 0: it detects no objects
    global_size: tuple[int, int] | None  # (h, w) of its global feature map when fixed (else None)
    scene_image: list[int] | None  # [h, w] of the reduced frames it also outputs, or None
    persistent: bool  # whether checkpoints keep its weights (False: rebuilt from its weights)
    objects: str | None  # where its objects come from: "detected", "labels" (oracle boxes), None


@runtime_checkable
class GlobalModule(Protocol):
    """``forward`` (B, C, h, w) -> (B, out_channels, pool_size, pool_size), the scene context."""

    out_channels: int
    pool_size: int

    def build(self, in_channels: int) -> None: ...


@runtime_checkable
class SceneBranch(Protocol):
    """``forward`` the backbone's reduced frames (B, 3, h, w) -> (B, out_channels, pool_size, pool_size)."""

    out_channels: int
    pool_size: int


@runtime_checkable
class Selector(Protocol):
    """``forward(objects, scene[, file_names=])`` -> :class:`~oia_lightning.models.selectors.Selection` of k slots."""

    k: int
    takes_file_names: bool  # whether forward takes the batch's file names (e.g. to seed its draws)

    def build(self, object_channels: int, global_channels: int) -> int: ...


@runtime_checkable
class Head(Protocol):
    """``forward(selection)`` (or the scene features, for a ``GlobalHead``) -> (actions (B, 4),
    explanations (B, 21)) logits; ``build(...)`` from the channels it receives."""

    # A head that attends over its objects: (selection) -> (weights (B, 25, slots + scene tokens),
    # (actions, explanations)); None for one that does not.
    attention: Callable[[Selection], tuple] | None

    def build(self, *sizes: int) -> None: ...


@runtime_checkable
class Geometry(Protocol):
    """``forward(selection, features)`` -> the selection with each kept object's box, class and score added."""

    def build(self, channels: int, num_classes: int) -> None: ...


@runtime_checkable
class ObjectClasses(Protocol):
    """A backbone whose objects carry class indices (what :class:`Geometry` embeds)."""

    num_classes: int  # class indices its objects can carry (background included)


def members(contract: type) -> list[str]:
    """The attributes and methods ``contract`` states, in the order it states them."""
    methods = [name for name, value in vars(contract).items() if callable(value) and not name.startswith("_")]
    return list(dict.fromkeys([*vars(contract).get("__annotations__", {}), *methods]))


def check_component(role: str, component: object, contract: type, when: str = "") -> None:
    """Raise ``TypeError`` naming ``role``, the component's class and each member of ``contract``
    it lacks (``when``: what makes the contract apply, for the message)."""
    missing = [name for name in members(contract) if not hasattr(component, name)]
    if missing:
        raise TypeError(
            f"model.{role}: {type(component).__name__} lacks {', '.join(missing)}, which a {role} states{when} "
            f"(oia_lightning.models.contracts.{contract.__name__})"
        )


#: The contract of each component, by its role (the OIA module's argument).
CONTRACTS = {
    "backbone": Backbone,
    "head": Head,
    "global_module": GlobalModule,
    "selector": Selector,
    "geometry": Geometry,
    "scene_branch": SceneBranch,
}


def check_components(**components: object) -> None:
    """:func:`check_component` for each component given (``None``: left out) by its role, e.g.
    ``check_components(backbone=bb, head=head, selector=None)``; with a geometry, the backbone must
    also give its objects' classes (:class:`ObjectClasses`)."""
    for role, component in components.items():
        if component is not None:
            check_component(role, component, CONTRACTS[role])
    if components.get("geometry") is not None:
        check_component("backbone", components["backbone"], ObjectClasses, " with a geometry")


def wire_components(backbone, head, global_module=None, selector=None, geometry=None, scene_branch=None) -> None:
    """Check the OIA module's components (:func:`check_components`) and build what was left
    without its sizes; raise ``ValueError`` for components that do not go together."""
    check_components(
        backbone=backbone,
        head=head,
        global_module=global_module,
        selector=selector,
        geometry=geometry,
        scene_branch=scene_branch,
    )
    bb = backbone
    if scene_branch is not None:
        if global_module is None:
            raise ValueError("a scene branch adds to the global module's map: it needs a global module")
        if scene_branch.pool_size != global_module.pool_size:
            raise ValueError(
                f"scene branch pools to {scene_branch.pool_size}, the global module to {global_module.pool_size}"
            )
        if bb.scene_image is None:
            raise ValueError(
                "a scene branch reads the backbone's reduced frames: set model.backbone.init_args.scene_image [h, w]"
            )
    if global_module is not None:
        global_module.build(bb.global_channels)
        scene_channels = global_module.out_channels + (scene_branch.out_channels if scene_branch is not None else 0)
        scene_size = global_module.pool_size**2
    else:
        scene_channels = bb.global_channels
        scene_size = None if bb.global_size is None else bb.global_size[0] * bb.global_size[1]
    if selector is None:
        if not isinstance(head, GlobalHead):
            raise ValueError("without a selector the head must be a GlobalHead")
        if head.pool == "flatten" and scene_size is None:
            raise ValueError("GlobalHead(pool='flatten') needs a global module (or a backbone of fixed output size)")
        head.build(scene_channels, scene_size or 1)
        return
    if bb.object_channels == 0:
        raise ValueError(f"{type(bb).__name__} detects no objects: use `selector: null` with a GlobalHead")
    if isinstance(head, GlobalHead):
        raise ValueError("a GlobalHead reads the scene alone: use `selector: null` with it")
    scene = (scene_channels, scene_size) if global_module is not None else (0, 0)
    channels = selector.build(bb.object_channels, scene[0])
    if geometry is not None:
        geometry.build(channels, bb.num_classes)
    head.build(channels, selector.k, *scene)
