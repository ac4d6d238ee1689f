"""The demo scale is defined once (``configs/scale/demo/``): the demo's configs (``configs/demo/``,
``scale: ../scale/demo``) are the synthetic suite's rows at that scale, parsed as ``oia fit`` parses
them, so the two cannot disagree; and each resolves to the config it was when it listed the scale's
files itself."""

from __future__ import annotations

from pathlib import Path

import pytest
from tiny import demo_row

from oia_lightning.cli import OIACLI, build_cli, expand_configs, load_config
from oia_lightning.experiments import paper
from oia_lightning.experiments.suite import DEMO_DATA, DEMO_SCALE, Suite

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
# Every demo config (configs/demo/): each is a suite row at demo scale.
DEMO_CONFIGS = tuple(sorted(p.stem for p in (CONFIGS / "demo").glob("*.yaml")))
# What each demo config was before the scale became one option: its row's config (as it was named
# then) and the scale's files it listed in `base:`, in that order.
LISTED = {
    "demo": ("top10", "FasterRCNNBackbone", "GlobalModule", "TopKSelector", "OIAHead"),
    "demo_beyond": ("top10_layout", "FasterRCNNBackbone", "GlobalModule", "TopKSelector", "LayoutOIAHead"),
    "demo_branch": ("top10_layout_branch", "FasterRCNNBackbone", "GlobalModule", "TopKSelector", "LayoutOIAHead"),
    "demo_object_tokens": ("object_tokens", "FasterRCNNBackbone", "GlobalModule", "AllObjectsSelector"),
    "demo_object_tokens_augmented": (
        "object_tokens_augmented",
        "FasterRCNNBackbone",
        "GlobalModule",
        "AllObjectsSelector",
    ),
    **{
        f"demo_resnet{suffix}": (
            f"top10_layout_resnet{suffix}",
            "FasterRCNNBackbone",
            "GlobalModule",
            "TopKSelector",
            "ResNetSceneBranch",
            "LayoutOIAHead",
        )
        for suffix in ("", "_adjusted", "_balanced", "_drop")
    },
}


class _ParseOnly(OIACLI):
    def instantiate_classes(self) -> None:  # the parsed config is all these tests need
        pass


def parsed(args: list[str]) -> dict:
    """The config ``oia fit ARGS`` runs with (no config file names, no experiment name)."""
    cli = build_cli(args, cli_class=_ParseOnly, run=False)
    config = cli.config.as_dict()
    for key in ("config", "experiment"):
        config.pop(key, None)
    return config


def _leaves(value, prefix: str = "") -> dict[str, object]:
    if isinstance(value, dict) and value:
        return {k: v for key, item in value.items() for k, v in _leaves(item, f"{prefix}{key}.").items()}
    return {prefix.rstrip("."): value}


@pytest.mark.parametrize("demo_config", DEMO_CONFIGS)
def test_the_demo_config_is_its_suite_row_at_demo_scale(demo_config):
    suite = Suite(suite="s", experiment="e", data=DEMO_DATA, demo=True, configs=CONFIGS)
    row = demo_row(CONFIGS / "demo" / f"{demo_config}.yaml")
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
    from_demo = parsed(["--config", str(CONFIGS / "demo" / f"{demo_config}.yaml"), "--data.root", str(DEMO_DATA)])
    differ = sorted(
        k
        for k in set(_leaves(from_demo)) | set(_leaves(from_suite))
        if _leaves(from_demo).get(k, "<absent>") != _leaves(from_suite).get(k, "<absent>")
    )
    assert not differ, f"configs/demo/{demo_config}.yaml and the suite's {row} at demo scale differ in {differ}"


@pytest.mark.parametrize("demo_config", DEMO_CONFIGS)
def test_the_demo_config_resolves_as_when_it_listed_the_scale_files(demo_config, tmp_path):
    """A fixed-seed run of a demo config is the run it was: the same merged config, the same text
    the CLI parses, as the old file (its row's config, then the scale's files, in `base:`)."""
    row, *classes = LISTED[demo_config]
    old = tmp_path / f"{demo_config}.yaml"
    files = [paper.config_path(row, CONFIGS), *(CONFIGS / DEMO_SCALE / f"{c}.yaml" for c in ["run", *classes])]
    old.write_text(f"base: [{', '.join(str(f) for f in files)}]\nexperiment: oia-demo\n")
    new = CONFIGS / "demo" / f"{demo_config}.yaml"
    assert load_config(new) == load_config(old)
    assert expand_configs(["--config", str(new)])[0] == expand_configs(["--config", str(old)])[0]


def test_a_scale_composes_after_the_bases_and_before_the_file_s_own_keys(tmp_path):
    scale = tmp_path / "scale" / "small"
    scale.mkdir(parents=True)
    (scale / "run.yaml").write_text("trainer: {max_epochs: 2}\nexperiment: from-scale\n")
    (scale / "TopK.yaml").write_text("model: {selector: {init_args: {k: 3}}}\n")
    (scale / "Other.yaml").write_text("model: {head: {init_args: {dropout: 0.9}}}\n")
    (tmp_path / "row.yaml").write_text(
        "trainer: {max_epochs: 50}\nmodel:\n  selector: {class_path: x.TopK, init_args: {k: 10, hidden: 8}}\n"
        "  head: {class_path: x.Head}\n"
    )
    (tmp_path / "small.yaml").write_text("base: row.yaml\nscale: scale/small\nexperiment: mine\n")
    assert load_config(tmp_path / "small.yaml") == {
        "trainer": {"max_epochs": 2},
        "model": {
            "selector": {"class_path": "x.TopK", "init_args": {"k": 3, "hidden": 8}},
            "head": {"class_path": "x.Head"},
        },
        "experiment": "mine",
    }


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
