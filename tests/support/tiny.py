"""What the tests share: the shipped configs, the overrides that make any config tiny, tiny scenes.
``tests/support`` is on the tests' path (pyproject's ``pythonpath``), so every test imports these by name."""

from __future__ import annotations

from pathlib import Path

#: The repository's root.
REPO = Path(__file__).resolve().parents[2]
CONFIGS = REPO / "configs"


def demo_row(demo_config: str | Path) -> str:
    """The suite row (``experiments/paper.py``) a demo config (``configs/demo/``) scales down: the
    row whose config is the demo config's ``base:``."""
    import yaml

    from oia_lightning.experiments import paper

    demo_config = Path(demo_config)
    base = (demo_config.parent / yaml.safe_load(demo_config.read_text())["base"]).resolve()
    (row,) = [a for a, f in paper.CONFIG_FILES.items() if (CONFIGS / f).resolve() == base]
    return row


# Overrides that make any shipped config tiny: a small random detector, few objects, small batches.
TINY_DETECTOR = [
    "--model.backbone.init_args.architecture",
    "fasterrcnn_mobilenet_v3_large_320_fpn",
    "--model.backbone.init_args.weights",
    "null",
    "--model.backbone.init_args.max_objects",
    "12",
]
TINY_DATA = ["--data.batch_size", "2", "--data.num_workers", "0", "--trainer.accelerator", "cpu"]


def synthetic_root(root: Path, train: int, val: int, test: int) -> Path:
    """Synthetic scenes of these split sizes at 64x112 (seed 0) in ``root``."""
    from oia_lightning.data.synthetic import generate

    generate(root, train=train, val=val, test=test, height=64, width=112, seed=0, progress=False)
    return root
