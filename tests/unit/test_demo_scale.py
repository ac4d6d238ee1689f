"""The demo scale is defined once (``configs/scale/demo/``): the demo's configs are the synthetic
suite's rows at that scale, parsed as ``oia fit`` parses them, so the two cannot disagree."""

from __future__ import annotations

from pathlib import Path

import pytest

from oia_lightning.cli import OIACLI, expand_configs, load_config
from oia_lightning.data.datamodule import OIADataModule
from oia_lightning.experiments.ablations import DEMO_DATA, DEMO_SCALE, Suite
from oia_lightning.models.oia_module import OIAModule

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
# Every demo config (configs/demo*.yaml): each is a suite row at demo scale.
DEMO_CONFIGS = tuple(sorted(p.stem for p in CONFIGS.glob("demo*.yaml")))


class _ParseOnly(OIACLI):
    def instantiate_classes(self) -> None:  # the parsed config is all these tests need
        pass


def parsed(args: list[str]) -> dict:
    """The config ``oia fit ARGS`` runs with (no config file names, no experiment name)."""
    expanded, _ = expand_configs(args)
    cli = _ParseOnly(
        OIAModule,
        OIADataModule,
        args=expanded,
        run=False,
        parser_kwargs={"parser_mode": "omegaconf"},
        save_config_callback=None,
        seed_everything_default=0,
        auto_configure_optimizers=False,
    )
    config = cli.config.as_dict()
    for key in ("config", "experiment"):
        config.pop(key, None)
    return config


def _leaves(value, prefix: str = "") -> dict[str, object]:
    if isinstance(value, dict) and value:
        return {k: v for key, item in value.items() for k, v in _leaves(item, f"{prefix}{key}.").items()}
    return {prefix.rstrip("."): value}


def _row(demo_config: str) -> str:
    """The suite row a demo config scales down: the first file of its ``base:``."""
    from omegaconf import OmegaConf

    base = OmegaConf.to_container(OmegaConf.load(CONFIGS / f"{demo_config}.yaml"))["base"]
    return Path(base[0]).stem


@pytest.mark.parametrize("demo_config", DEMO_CONFIGS)
def test_the_demo_config_is_its_suite_row_at_demo_scale(demo_config):
    suite = Suite(suite="s", experiment="e", data=DEMO_DATA, demo=True, configs=CONFIGS)
    row = _row(demo_config)
    assert row in {
        "top10",
        "top10_layout",
        "top10_layout_branch",
        "top10_layout_resnet",
        "top10_layout_resnet_drop",
        "top10_layout_resnet_adjusted",
        "top10_layout_resnet_balanced",
        "object_tokens",
        "object_tokens_augmented",
    }
    from_suite = parsed(["--config", str(suite.config_path(row)), *suite.scale_args(row)])
    from_demo = parsed(["--config", str(CONFIGS / f"{demo_config}.yaml"), "--data.root", str(DEMO_DATA)])
    differ = sorted(
        k
        for k in set(_leaves(from_demo)) | set(_leaves(from_suite))
        if _leaves(from_demo).get(k, "<absent>") != _leaves(from_suite).get(k, "<absent>")
    )
    assert not differ, f"configs/{demo_config}.yaml and the suite's {row} at demo scale differ in {differ}"


def test_the_scale_files_follow_the_components():
    suite = Suite(suite="s", experiment="e", data=DEMO_DATA, demo=True, configs=CONFIGS)
    names = lambda row: [f.name for f in suite.scale_files(row)]  # noqa: E731
    assert names("top10") == [
        "run.yaml",
        "FasterRCNNBackbone.yaml",
        "GlobalModule.yaml",
        "TopKSelector.yaml",
        "OIAHead.yaml",
    ]
    assert names("baseline_resnet101") == ["run.yaml", "ResNetBackbone.yaml"]
    assert "AllObjectsSelector.yaml" in names("query_head") and "TopKSelector.yaml" not in names("query_head")
    assert Suite(suite="s", experiment="e", data=DEMO_DATA, demo=False, configs=CONFIGS).scale_files("top10") == []
    # every file under the scale folder is one the suite can pick: run.yaml or a component's class
    for path in (CONFIGS / DEMO_SCALE).glob("*.yaml"):
        assert path.stem == "run" or "." not in path.stem and path.stem[0].isupper(), path
        load_config(path)  # and reads (its base: chain included)


def test_a_list_of_bases_merges_in_order(tmp_path):
    (tmp_path / "a.yaml").write_text("x: 1\ny: {p: 1, q: 1}\n")
    (tmp_path / "b.yaml").write_text("y: {q: 2}\nz: 2\n")
    (tmp_path / "c.yaml").write_text("base: [a.yaml, b.yaml]\nz: 3\n")
    assert load_config(tmp_path / "c.yaml") == {"x": 1, "y": {"p": 1, "q": 2}, "z": 3}
