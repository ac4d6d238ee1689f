"""``--ckpt_path``: which checkpoint file it names, and whether that checkpoint is the config's model.

``last`` / ``best``: of the one training run of the same config files, data root and seed in the
experiment (:func:`resolve_checkpoint`); ``run:<id>`` that run's (its ``last`` to resume, its
``best`` to evaluate; ``run:<id>/last`` or ``/best`` picks one); anything else is a file. The files
are the run's (:func:`oia_lightning.runtime.checkpoints.run_checkpoint`). A checkpoint of another
architecture than the config's is refused with the differences named (:func:`check_same_model`).
"""

from __future__ import annotations

import importlib
from pathlib import Path
from typing import Any

from oia_lightning.errors import UsageError
from oia_lightning.runtime import tracking
from oia_lightning.runtime.checkpoints import ALIASES, BEST, LAST, run_checkpoint
from oia_lightning.runtime.tags import CONFIG_TAG, DATA_ROOT_TAG, SEED_TAG

RUN_PREFIX = "run:"  # --ckpt_path run:<id>[/last|/best]
# Model arguments that may change between a checkpoint and the config resuming or testing it.
# (The frozen detector's weights and seed are checked by the model: see OIAModule.check_detector.)
NON_ARCHITECTURE_KEYS = {"weights", "precision", "seed"}
# Switches that change what a trained model computes at evaluation, not its weights (an ablation of
# a checkpoint, LayoutOIAHead's read-out alone): not architecture, and a test with one set gets a
# run of its own, so that the checkpoint's run keeps the test metrics of the model as trained.
ABLATION_SWITCHES = {"scene_logits_alone"}
# Arguments the components no longer take, which older checkpoints still record (the heads'
# label counts, which were always the labels' own).
RETIRED_KEYS = {"num_actions", "num_explanations"}
_ABSENT = object()  # an argument a record leaves out


# ------------------------------------------------------------------------ which file
def names_a_run(ckpt: str) -> bool:
    """Whether ``--ckpt_path ckpt`` names a run's checkpoint (``last``, ``best``, ``run:...``), not a file."""
    return ckpt in ALIASES or ckpt.startswith(RUN_PREFIX)


def run_reference(run_id: str, alias: str) -> str:
    """``run:<id>/<alias>``: the ``--ckpt_path`` of run ``run_id``'s checkpoint ``alias``."""
    return f"{RUN_PREFIX}{run_id}/{alias}"


def default_alias(subcommand: str) -> str:
    """The checkpoint of a run that ``run:<id>`` names: ``last`` to resume (fit), else ``best``."""
    return LAST if subcommand == "fit" else BEST


def resolve_checkpoint(ckpt: str, subcommand: str, experiment: str, identity: dict[str, str]) -> Path:
    """The file of ``--ckpt_path ckpt`` (one that :func:`names_a_run`): ``last``/``best`` of the one
    training run of ``experiment`` whose tags are ``identity`` (:func:`oia_lightning.runtime.tracking.run_identity`),
    or of the run ``run:<id>`` names (``/last`` or ``/best``; by default :func:`default_alias`)."""
    how = (
        f"Pick one with --ckpt_path {RUN_PREFIX}<run id> (its {default_alias(subcommand)}.ckpt; "
        f"or {RUN_PREFIX}<run id>/best, /last), or pass a checkpoint file."
    )
    if ckpt.startswith(RUN_PREFIX):
        run_id, _, alias = ckpt[len(RUN_PREFIX) :].partition("/")
        alias = alias or default_alias(subcommand)
        if alias not in ALIASES:
            raise UsageError(f"--ckpt_path {ckpt}: expected {RUN_PREFIX}<run id>, {RUN_PREFIX}<run id>/last or /best.")
        if not tracking.run_exists(run_id):
            raise UsageError(f"--ckpt_path {ckpt}: there is no run {run_id} in {tracking.tracking_uri()}.")
    else:
        alias = ckpt
        runs = tracking.matching_runs(experiment, identity)
        what = (
            f"training run of config {identity[CONFIG_TAG] or '(none)'} on data "
            f"{identity[DATA_ROOT_TAG] or '(none)'} with seed {identity[SEED_TAG]} "
            f"in experiment {experiment!r} of {tracking.tracking_uri()}"
        )
        if not runs:
            raise UsageError(f"--ckpt_path {ckpt}: no {what}. {how}")
        if len(runs) > 1:
            found = "; ".join(tracking.describe_run(r) for r in runs[:5]) + ("; ..." if len(runs) > 5 else "")
            raise UsageError(f"--ckpt_path {ckpt}: {len(runs)} runs are the {what}: {found}. {how}")
        run_id = runs[0].info.run_id
    path = run_checkpoint(run_id, alias)
    if not path.is_file():
        raise UsageError(f"--ckpt_path {ckpt}: run {run_id} has no {path.name} (looked in {path.parent}).")
    return path


# ------------------------------------------------------------------- the same model
# Model keys that decide the shape of the weights (components) or how outputs become decisions.
ARCHITECTURE_PARTS = ("backbone", "global_module", "scene_branch", "selector", "geometry", "head")
DECISION_KEYS = ("action_loss",)  # softmax: one action by argmax; bce: each action by threshold


def _defaults(class_path: str | None) -> dict[str, Any]:
    """The keyword defaults of the class ``class_path`` names ({} where it cannot be imported)."""
    import inspect

    module, _, name = str(class_path).rpartition(".")
    try:
        cls = getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError, ValueError):
        return {}
    params = inspect.signature(cls).parameters.values()
    return {p.name: p.default for p in params if p.default is not inspect.Parameter.empty}


def _is_default(value: Any, defaults: dict[str, Any], key: str) -> bool:
    if key not in defaults:
        return False
    default = defaults[key]
    return value == (list(default) if isinstance(default, tuple) else default)


def architecture(model_config: dict) -> dict:
    """The parts of a model config that decide the shape of its weights and its decision rule.

    A component's arguments at their class's defaults are left out, so that a checkpoint saved
    before an argument was added (its record lacks it; it trained with what the default does) is
    the same model as a config that leaves it at the default."""
    arch = {}
    for part in ARCHITECTURE_PARTS:
        value = model_config.get(part)
        if isinstance(value, dict):
            skip = NON_ARCHITECTURE_KEYS | RETIRED_KEYS | ABLATION_SWITCHES
            defaults = _defaults(value.get("class_path"))
            init = {
                k: v
                for k, v in (value.get("init_args") or {}).items()
                if k not in skip and not _is_default(v, defaults, k)
            }
            value = {"class_path": value.get("class_path"), "init_args": init}
        arch[part] = value
    for key in DECISION_KEYS:
        arch[key] = model_config.get(key, "bce")
    return arch


def describe_difference(saved: dict, current: dict) -> str:
    """The differences of two :func:`architecture` records, as one line: ``part.key: checkpoint A, config B; ...``."""
    diffs = []
    for part in saved:
        a, b = saved[part], current.get(part)
        if a == b:
            continue
        if not isinstance(a, dict) or not isinstance(b, dict) or a.get("class_path") != b.get("class_path"):
            name = lambda v: v.get("class_path") if isinstance(v, dict) else v  # noqa: E731
            diffs.append(f"{part}: checkpoint {name(a)}, config {name(b)}")
            continue
        shown = lambda args, key: repr(args[key]) if key in args else "the default"  # noqa: E731
        for key in sorted(set(a["init_args"]) | set(b["init_args"])):
            if a["init_args"].get(key, _ABSENT) != b["init_args"].get(key, _ABSENT):
                diffs.append(
                    f"{part}.{key}: checkpoint {shown(a['init_args'], key)}, config {shown(b['init_args'], key)}"
                )
    return "; ".join(diffs)


def check_same_model(path: Path, saved: dict, current: dict) -> None:
    """Refuse the checkpoint at ``path`` whose recorded model config ``saved`` (its
    ``hyper_parameters``) has another architecture than the config's ``current`` model, naming the
    differences (an OIA model's :func:`architecture`, a detector's ``architecture`` key)."""
    if "backbone" in saved:
        a, b = architecture(saved), architecture(current)
        if a != b:
            raise UsageError(f"Checkpoint {path} was trained with another model ({describe_difference(a, b)}).")
    elif "architecture" in saved and saved["architecture"] != current.get("architecture"):  # a detector's
        raise UsageError(
            f"Checkpoint {path} was trained with another model (architecture: checkpoint "
            f"{saved['architecture']!r}, config {current.get('architecture')!r})."
        )


def ablation_switched(model_config: dict) -> bool:
    """Whether a model config sets one of :data:`ABLATION_SWITCHES` on any of its components."""
    return any(
        (model_config[part].get("init_args") or {}).get(switch)
        for part in ARCHITECTURE_PARTS
        if isinstance(model_config.get(part), dict)
        for switch in ABLATION_SWITCHES
    )
