"""A resolved config as the MLflow UI shows it: flat parameters, and the few that tell the rows of
the paper's tables apart (:func:`row_params`), from class names without their modules
(:func:`class_name`)."""

from __future__ import annotations

import math


def class_name(class_path: object) -> str:
    """``TopKSelector`` of ``oia_lightning.models.selectors.TopKSelector``: a ``class_path`` without
    its module ("" for none)."""
    return str(class_path).rsplit(".", 1)[-1]


def flatten_config(config: dict, prefix: str = "") -> dict[str, str]:
    """Readable flat parameters: ``model.selector.k = 10``, ``model.selector = TopKSelector``."""
    flat: dict[str, str] = {}
    for key, value in config.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict) and "class_path" in value:
            flat[name] = class_name(value["class_path"])
            flat.update(flatten_config(value.get("init_args") or {}, f"{name}."))
        elif isinstance(value, dict):
            flat.update(flatten_config(value, f"{name}."))
        else:
            flat[name] = str(value)
    return flat


_SUFFIXES = ("Selector", "Backbone", "Head")


def _component(model: dict, part: str) -> tuple[str, dict]:
    """(short class name, init_args) of a resolved config's component; ("none", {}) when null."""
    value = model.get(part)
    if not isinstance(value, dict):
        return "none", {}
    name = class_name(value.get("class_path", ""))
    for suffix in _SUFFIXES:
        if name.endswith(suffix) and name != suffix:
            name = name[: -len(suffix)]
    return name, value.get("init_args") or {}


def row_params(model: dict, data: dict | None = None) -> dict[str, str]:
    """The few parameters that tell the rows of the paper's tables apart, under short names that
    stay the same for every config, from a resolved model config (``model:`` of ``--print_config``).

    ``row.backbone`` (its architecture), ``row.objects`` (where the objects the head sees come
    from: ``detector``, ``labels`` for oracle objects, ``none`` without a selector, else the
    backbone's class), ``row.global`` (the global module, yes/no), ``row.selector`` and
    ``row.k``, ``row.head`` (its class without ``Head``; ``+readout`` with ``LayoutOIAHead``'s
    direct read-out of the scene, ``(alone p)`` with its drop-path), ``row.geometry`` (object geometry, yes/no), ``row.scene_branch``
    (its class without ``SceneBranch``: ``plain`` for ``SceneBranch``, ``ResNet``, or ``no``), ``row.actions``
    (``multi-label`` sigmoids or one ``softmax`` action), ``row.lambda`` (the explanation
    loss weight over the action loss weight; ``inf`` when actions are not trained) and
    ``row.balance`` (the explanation loss's ``explanation_balance``; 0 for the paper's) and
    ``row.adjustment`` (the explanation decisions' ``explanation_adjustment``; 0 for the paper's); from
    ``data``, ``row.corruption_augment`` (the share of training frames corrupted at random; 0 for the
    paper's). A config of another kind of model (the detector's, with no ``backbone``) has none: ``{}``.
    """
    if "backbone" not in model:
        return {}
    backbone, backbone_args = _component(model, "backbone")
    selector, selector_args = _component(model, "selector")
    head, head_args = _component(model, "head")
    if head_args.get("scene_logits"):  # LayoutOIAHead's direct read-out of the scene (and its drop-path)
        alone = float(head_args.get("scene_logits_only") or 0.0)
        head += f"+readout (alone {alone:g})" if alone else "+readout"
        if head_args.get("scene_logits_residual"):
            head += " residual"
    action_weight = float(model.get("action_weight", 1.0))
    explanation_weight = float(model.get("explanation_weight", 1.0))
    lam = math.inf if action_weight == 0 else explanation_weight / action_weight
    if selector == "none":
        objects = "none"
    elif backbone_args.get("objects") == "labels":
        objects = "labels"  # oracle objects
    else:
        objects = "detector" if backbone == "FasterRCNN" else backbone
    return {
        "row.backbone": str(backbone_args.get("architecture", backbone)),
        "row.objects": objects,
        "row.global": "yes" if isinstance(model.get("global_module"), dict) else "no",
        "row.selector": selector,
        "row.k": str(selector_args["k"]) if "k" in selector_args else "-",
        "row.head": head,
        "row.geometry": "yes" if isinstance(model.get("geometry"), dict) else "no",
        "row.scene_branch": _component(model, "scene_branch")[0].removesuffix("SceneBranch") or "plain"
        if isinstance(model.get("scene_branch"), dict)
        else "no",
        "row.actions": "softmax" if model.get("action_loss") == "softmax" else "multi-label",
        "row.lambda": "inf" if math.isinf(lam) else f"{lam:g}",
        "row.balance": f"{float(model.get('explanation_balance') or 0.0):g}",
        "row.adjustment": f"{float(model.get('explanation_adjustment') or 0.0):g}",
        "row.corruption_augment": f"{float((data or {}).get('corruption_augment') or 0.0):g}",
    }
