"""``oia``: the Lightning CLI (fit, validate, test, predict) plus the project's own commands.

    oia fit --config configs/paper/top10.yaml [--trainer.max_epochs 5 ...]
    oia fit --config configs/paper/top10.yaml --ckpt_path last     # resume into the same MLflow run
    oia test --config configs/paper/top10.yaml --ckpt_path best    # test the best checkpoint, same run
                                                             # (figures logged: see evaluation.figures)
    # `last`/`best`: of the one training run of the same config files, data root and seed;
    # `--ckpt_path run:<id>[/last|/best]` picks a run, a file path a checkpoint.
    oia predict --config configs/paper/top10.yaml --ckpt_path best --output preds.jsonl [--render DIR]
        [--data.images DIR] [--thresholds FILE.json] [--feature_maps FILE.png]   # see callbacks.py
    oia data check|stats|synth ...
    oia detector fit|validate|test|export ...   oia cache ...   oia ablations ...   oia report ...

Config files may start with ``base: other.yaml`` (a path relative to the file): the base is
loaded first and the file's keys are merged over it (omegaconf), so an ablation lists only what
it changes. ``${...}`` interpolation works within the merged file.

The package by concern: :mod:`~oia_lightning.cli.config` (config files), :mod:`~oia_lightning.cli.checkpoints`
(``--ckpt_path`` and the model check), :mod:`~oia_lightning.cli.lightning` (the Lightning CLI and
:func:`~oia_lightning.cli.lightning.build_cli`), :mod:`~oia_lightning.cli.data` and
:mod:`~oia_lightning.cli.detector` (their command groups); here the dispatch of ``oia COMMAND``.
"""

from __future__ import annotations

import importlib
import sys

from oia_lightning.cli.config import expand_configs, load_config
from oia_lightning.cli.lightning import OIACLI, build_cli, cli_main
from oia_lightning.errors import KNOWN_ERRORS

# What the tests, benchmarks and the experiments import from `oia_lightning.cli`.
__all__ = ["COMMANDS", "OIACLI", "build_cli", "cli_main", "expand_configs", "load_config", "main", "usage"]

# `oia <group> ...` commands beside the Lightning subcommands; each module has `main(argv) -> int`.
_COMMAND_GROUPS = {
    "data": "oia_lightning.cli.data",
    "detector": "oia_lightning.cli.detector",
    "cache": "oia_lightning.experiments.cache",
    "report": "oia_lightning.experiments.report",
    "ablations": "oia_lightning.experiments.ablations",
    "paper": "oia_lightning.experiments.pipeline",
    "export": "oia_lightning.experiments.export",
}


# Every `oia` command with one line, for `oia --help` (the Lightning subcommands' own help:
# `oia fit --help`).
COMMANDS = (
    ("fit", "train a model from a config (MLflow run; resume with --ckpt_path last)"),
    ("validate", "score a checkpoint on the val split"),
    ("test", "score a checkpoint on the test split, into its training run, with figures"),
    ("predict", "actions and explanations for a split or a folder of images (JSONL, renders)"),
    ("data", "check | stats | synth: read the released files, describe them, make synthetic scenes"),
    ("detector", "fit | validate | test | export: the detector the OIA model freezes"),
    ("cache", "run the frozen detector once over the data and store its outputs"),
    ("ablations", "the paper's tables as MLflow runs, resumable (make ablations)"),
    ("report", "the tables from the runs of a suite, beside the paper's numbers, with figures"),
    ("paper", "from the downloaded data to the paper's tables: detector, check, tables, report (make paper)"),
    ("export", "a trained model as an MLflow model (pyfunc): detector, network, config and label order"),
)


def usage() -> str:
    width = max(len(name) for name, _ in COMMANDS)
    lines = ["usage: oia COMMAND [ARGS ...]   (oia COMMAND --help for its arguments)", "", "commands:"]
    lines += [f"  {name:<{width}}  {what}" for name, what in COMMANDS]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(usage())
        sys.exit(0 if argv else 2)
    group = _COMMAND_GROUPS.get(argv[0]) if argv else None
    if group is not None:
        module = importlib.import_module(group)
        sys.exit(module.main(argv[1:]))
    try:
        cli_main(argv)
    except KNOWN_ERRORS as err:
        print(f"error: {err}", file=sys.stderr)
        sys.exit(1)
