"""Every ablation config changes exactly what its row names (``paper.CHANGES``), as the authors'
predictors define the rows; every shipped model config has such an entry."""

from __future__ import annotations

import importlib
import inspect
from pathlib import Path

import pytest

from oia_lightning.cli import load_config
from oia_lightning.experiments import paper

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
# The model configs, by role (the demo's scale-downs, configs/demo/, are not ablations).
MODEL_ROLES = ("paper", "beyond", "oracle")


def _with_defaults(value):
    """A component ``{class_path, init_args}`` with every constructor argument it leaves out at the
    class's default (what the CLI builds); other values unchanged, recursively."""
    if isinstance(value, dict) and "class_path" in value:
        module, _, name = value["class_path"].rpartition(".")
        cls = getattr(importlib.import_module(module), name)
        args = dict(value.get("init_args") or {})
        for arg, param in inspect.signature(cls.__init__).parameters.items():
            if (
                arg != "self"
                and param.default is not inspect.Parameter.empty
                and param.kind is param.POSITIONAL_OR_KEYWORD
            ):
                args.setdefault(arg, param.default)
        return {"class_path": value["class_path"], "init_args": {k: _with_defaults(v) for k, v in args.items()}}
    if isinstance(value, dict):
        return {k: _with_defaults(v) for k, v in value.items()}
    if isinstance(value, tuple):
        return list(value)
    return value


def resolved(name: str) -> dict:
    """The config of the ablation ``name`` with its ``base:`` chain merged and defaults filled in."""
    return _with_defaults(load_config(paper.config_path(name, CONFIGS)))


def _leaves(value, prefix: str = "") -> dict[str, object]:
    if isinstance(value, dict) and value:
        out: dict[str, object] = {}
        for k, v in value.items():
            out.update(_leaves(v, f"{prefix}{k}."))
        return out
    return {prefix.rstrip("."): value}


def differing_keys(a: dict, b: dict) -> list[str]:
    la, lb = _leaves(a), _leaves(b)
    return sorted(k for k in set(la) | set(lb) if la.get(k, "<absent>") != lb.get(k, "<absent>"))


def _allowed(key: str, prefixes: tuple[str, ...]) -> bool:
    return any(key == p or key.startswith(p + ".") for p in prefixes)


def shipped_model_configs() -> list[str]:
    """The ablations of the shipped model configs (every file must be some row's)."""
    rows = {f: a for a, f in paper.CONFIG_FILES.items()}
    files = sorted(p.relative_to(CONFIGS).as_posix() for role in MODEL_ROLES for p in (CONFIGS / role).glob("*.yaml"))
    assert set(files) <= set(rows), "model configs no ablation names (paper.CONFIG_FILES)"
    return sorted(rows[f] for f in files)


def test_every_shipped_config_and_table_row_has_its_allowed_changes():
    assert set(shipped_model_configs()) <= set(paper.CHANGES), "configs without a paper.CHANGES entry"
    for ablation in paper.ablations():
        assert ablation in paper.CHANGES, f"{ablation}: a table row without a paper.CHANGES entry"
        assert paper.config_path(ablation, CONFIGS).is_file()


@pytest.mark.parametrize("ablation", sorted(paper.CHANGES))
def test_ablation_differs_from_its_reference_only_where_its_row_says(ablation):
    reference, allowed = paper.CHANGES[ablation]
    extra = differing_keys(resolved(ablation), resolved(reference))
    unexpected = [k for k in extra if not _allowed(k, allowed)]
    assert not unexpected, f"{ablation} differs from {reference} in {unexpected}; its row may change only {allowed}"
    if allowed:  # and it does change what its row names
        assert extra, f"{ablation} is identical to {reference}"


def test_the_check_catches_an_unequal_row():
    full = resolved("top10")
    other = resolved("top10")
    other["model"]["head"]["init_args"]["dropout"] = 0.5
    keys = differing_keys(other, full)
    assert keys == ["model.head.init_args.dropout"]
    assert not _allowed(keys[0], paper.CHANGES["top5"][1])


def test_paper_rows_as_the_authors_predictors_define_them():
    # only global branch (predictor2_8_3_glob): the scene averaged to 1x1, 256 -> 128 -> 64 -> 4, 128 -> 21
    head = resolved("global_only")["model"]["head"]
    assert head["class_path"].endswith("GlobalHead")
    assert (head["init_args"]["pool"], head["init_args"]["hidden"], head["init_args"]["action_hidden"]) == (
        "avg",
        128,
        64,
    )
    # local selector (predictor2_8_3_local_selector): scores objects alone, head still gets the global features
    local_selector = resolved("local_selector")["model"]
    assert local_selector["selector"]["class_path"].endswith("LocalSelector")
    assert local_selector["global_module"] == resolved("top10")["model"]["global_module"]
    # only local branch (predictor2_8_3_obj): no global module, 10 random objects, the full model's head
    local_only = resolved("local_only")["model"]
    assert local_only["global_module"] is None
    assert (
        local_only["selector"]["class_path"].endswith("RandomSelector")
        and local_only["selector"]["init_args"]["k"] == 10
    )
    assert local_only["head"] == resolved("top10")["model"]["head"]
