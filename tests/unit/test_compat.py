"""Every private library internal the package uses (oia_lightning.runtime.compat) still does what the
package expects of it in the installed versions, and nothing outside compat reaches for one."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest
import torch
from lightning.pytorch.cli import LightningCLI
from lightning.pytorch.core.mixins.hparams_mixin import _given_hyperparameters_context
from torchvision.ops import MultiScaleRoIAlign

import oia_lightning
from oia_lightning.cli import OIACLI
from oia_lightning.runtime import compat

PACKAGE = Path(oia_lightning.__file__).parent
LIBRARIES = ("lightning", "torch", "torchvision", "torchmetrics", "jsonargparse")


def test_the_cli_s_hyperparameters_are_seen_while_it_builds_a_module_and_none_from_python() -> None:
    assert compat.cli_hyperparameters() is None
    with _given_hyperparameters_context({"lr": 0.1}, "jsonargparse"):
        assert compat.cli_hyperparameters()["lr"] == 0.1
    assert compat.cli_hyperparameters() is None


def test_the_overridden_cli_methods_exist_with_the_parameters_the_overrides_take() -> None:
    compat.check_cli_hooks(LightningCLI)
    for name in compat.LIGHTNING_CLI_HOOKS:
        assert name in vars(OIACLI), name  # each one listed is overridden, so each one is checked

    class Gone(LightningCLI):
        _parse_ckpt_path = None

    class Renamed(LightningCLI):
        def _prepare_subcommand_parser(self, klass, name, **kwargs):
            pass

    with pytest.raises(ImportError, match=r"_parse_ckpt_path\(\) is gone"):
        compat.check_cli_hooks(Gone)
    with pytest.raises(
        ImportError, match=r"_prepare_subcommand_parser\(klass, subcommand, kwargs\) is now \(klass, name, kwargs\)"
    ):
        compat.check_cli_hooks(Renamed)


def test_oiacli_overrides_no_other_private_lightningcli_method() -> None:
    private = {n for n in vars(OIACLI) if n.startswith("_") and not n.startswith("__") and hasattr(LightningCLI, n)}
    assert private == set(compat.LIGHTNING_CLI_HOOKS)


def test_a_shared_empty_tensor_is_in_shared_memory_also_without_the_private_storage_call(monkeypatch) -> None:
    like = torch.zeros(3, 4, 5, dtype=torch.uint8)
    out = compat.shared_empty(like, (2, 3, 4, 5))
    assert out.shape == (2, 3, 4, 5) and out.dtype == torch.uint8 and out.is_shared() and out.is_contiguous()
    monkeypatch.delattr(torch.TypedStorage, "_new_shared")
    fallback = compat.shared_empty(like, (2, 3, 4, 5))
    assert fallback.shape == (2, 3, 4, 5) and fallback.dtype == torch.uint8 and fallback.is_shared()


def test_roi_align_inputs_are_the_maps_the_pooler_reads_and_the_boxes_as_rois() -> None:
    g = torch.Generator().manual_seed(0)
    x = {
        "0": torch.randn(2, 4, 32, 48, generator=g),
        "pool": torch.randn(2, 4, 4, 6, generator=g),
        "1": torch.randn(2, 4, 16, 24, generator=g),
    }
    boxes = [torch.tensor([[4.0, 4.0, 60.0, 40.0]]), torch.tensor([[0.0, 0.0, 20.0, 20.0], [10.0, 8.0, 90.0, 120.0]])]
    pooler = MultiScaleRoIAlign(["1", "0"], 7, 2)
    features, rois = compat.roi_align_inputs(pooler, x, boxes, [(128, 192)] * 2)
    assert [f.shape[-1] for f in features] == [48, 24]  # featmap_names kept, in the maps' own order
    assert rois.tolist() == [[0, 4, 4, 60, 40], [1, 0, 0, 20, 20], [1, 10, 8, 90, 120]]
    assert pooler.scales == [0.25, 0.125] and pooler.map_levels is not None
    assert torch.equal(
        pooler(x, boxes, [(128, 192)] * 2), MultiScaleRoIAlign(["1", "0"], 7, 2)(x, boxes, [(128, 192)] * 2)
    )


def _private_library_uses(tree: ast.AST) -> list[str]:
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] in LIBRARIES:
            private = [a.name for a in node.names if a.name.startswith("_")]
            if private or any(part.startswith("_") for part in node.module.split(".")):
                found.append(f"from {node.module} import {', '.join(a.name for a in node.names)}")
        elif isinstance(node, ast.Attribute) and node.attr in (
            "_typed_storage",
            "_new_shared",
            "_given_hyperparameters",
        ):
            found.append(node.attr)
    return found


def test_only_compat_reaches_for_a_library_s_private_names() -> None:
    uses = {str(f.relative_to(PACKAGE)): _private_library_uses(ast.parse(f.read_text())) for f in PACKAGE.rglob("*.py")}
    assert uses["runtime/compat.py"]  # the scan sees them
    assert {f: u for f, u in uses.items() if u and f != "runtime/compat.py"} == {}
    planted = ast.parse("from torchvision.ops.poolers import _setup_scales\nx = t._typed_storage()\n")
    assert len(_private_library_uses(planted)) == 2
