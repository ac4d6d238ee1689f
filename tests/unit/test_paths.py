"""The configs are the project's whatever the working directory, grouped by role; every moved config
names where it was (``configs/moved.yaml``), so that the runs made before the move are still found."""

from __future__ import annotations

from tiny import CONFIGS

from oia_lightning.experiments import paper
from oia_lightning.runtime import paths

ROLES = ("paper", "beyond", "oracle", "demo", "scale", "detector")


def test_the_configs_are_the_project_s_from_any_folder(in_tmp_cwd, monkeypatch):
    monkeypatch.delenv(paths.CONFIGS_ENV, raising=False)
    assert paths.configs_dir() == CONFIGS and paths.config("paper/top10.yaml").is_file()
    monkeypatch.setenv(paths.CONFIGS_ENV, str(in_tmp_cwd))
    assert paths.configs_dir() == in_tmp_cwd and paths.configs_dir(CONFIGS) == CONFIGS  # told: that folder


def test_the_configs_are_grouped_by_role():
    assert {p.name for p in CONFIGS.iterdir() if p.is_dir()} == set(ROLES)
    assert sorted(p.name for p in CONFIGS.glob("*.yaml")) == [paths.MOVED_FILE]  # no config left at the top
    rows = set(paper.CONFIG_FILES.values())
    assert rows == {
        str(p.relative_to(CONFIGS)) for role in ("paper", "beyond", "oracle") for p in (CONFIGS / role).glob("*.yaml")
    }
    in_paper = {r.ablation for t in paper.TABLES if t.in_paper for r in t.rows}
    assert {a for a, f in paper.CONFIG_FILES.items() if f.startswith("paper/")} == in_paper
    assert all(not f.startswith("beyond/top10") for f in rows)  # the paper's model's prefix is its own


def test_every_moved_config_says_where_it_was():
    moved = paths.moved()
    assert all((CONFIGS / new).is_file() and not (CONFIGS / old).exists() for old, new in moved.items())
    assert len(set(moved.values())) == len(moved)
    # every row keeps its runs' name: its config was configs/<row>.yaml
    for ablation, file in paper.CONFIG_FILES.items():
        assert paths.former_paths(CONFIGS / file) == [CONFIGS.resolve() / f"{ablation}.yaml"], ablation
    assert paths.former_paths(CONFIGS / "demo" / "demo.yaml") == [CONFIGS.resolve() / "demo.yaml"]


def test_former_paths_resolve_the_path_given_and_know_only_moved_files(in_tmp_cwd, monkeypatch):
    monkeypatch.chdir(CONFIGS)
    assert paths.former_paths("./beyond/../beyond/layout.yaml") == [CONFIGS.resolve() / "top10_layout.yaml"]
    assert paths.former_paths(CONFIGS / "scale" / "demo" / "run.yaml") == []  # never moved
    assert paths.former_paths(in_tmp_cwd / "paper" / "top10.yaml") == []  # not the configs folder's
    assert paths.former_paths(in_tmp_cwd / "paper" / "top10.yaml", in_tmp_cwd) == []  # a folder without moves


def test_a_path_in_the_checkout_is_shown_from_its_root(tmp_path):
    assert paths.shown(paths.config("detector/demo.yaml")) == "configs/detector/demo.yaml"
    assert paths.shown(tmp_path / "x.yaml") == str(tmp_path / "x.yaml")
