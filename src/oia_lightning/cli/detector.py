"""``oia detector``: train, evaluate and export the detector that the OIA network uses frozen.

    oia detector fit --config configs/detector/demo.yaml [--out FILE] [--data.root DIR ...]
    oia detector fit --config configs/detector/demo.yaml --ckpt_path last   # resume, same MLflow run
    oia detector validate|test --config configs/detector/demo.yaml --ckpt_path best|last|FILE
    oia detector export --ckpt_path CKPT --out FILE

``fit``, ``validate`` and ``test`` are the ``oia`` Lightning CLI (same configs, MLflow tracking,
resume and checkpoint checks) with the detector's module and data module; the best checkpoint is
the one with the highest ``val/map_50``. At the end of ``fit`` the best checkpoint is exported to
``detector.pt`` in the run's checkpoint folder and, with ``--out FILE``, to ``FILE``: pass it to
the OIA model with ``--model.backbone.init_args.weights FILE``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from oia_lightning.cli.lightning import OIACLI, cli_main
from oia_lightning.detector.datamodule import DetectionDataModule
from oia_lightning.detector.module import DetectorModule, export_checkpoint, save_export
from oia_lightning.errors import KNOWN_ERRORS, UsageError
from oia_lightning.runtime import tracking

LIGHTNING_SUBCOMMANDS = ("fit", "validate", "test")
CHECKPOINT_MONITOR = "val/map_50"
EXPORT_NAME = "detector.pt"


def detector_cli(args: list[str]) -> OIACLI:
    """Run ``fit``/``validate``/``test`` of the detector in-process (the tests call this)."""
    return cli_main(
        args, model_class=DetectorModule, datamodule_class=DetectionDataModule, checkpoint_monitor=CHECKPOINT_MONITOR
    )


def _pop_out(args: list[str]) -> tuple[list[str], str | None]:
    """Take ``--out FILE`` (or ``--out=FILE``) out of the Lightning arguments."""
    rest, out = [], None
    i = 0
    while i < len(args):
        if args[i] == "--out":
            if i + 1 >= len(args):
                raise UsageError("--out needs a file name")
            out = args[i + 1]
            i += 2
            continue
        if args[i].startswith("--out="):
            out = args[i].split("=", 1)[1]
        else:
            rest.append(args[i])
        i += 1
    return rest, out


def fit(args: list[str], out: str | None = None) -> tuple[OIACLI, list[Path]]:
    """``oia detector fit``, then the export of its best checkpoint; returns the CLI and the files written."""
    cli = detector_cli(["fit", *args])
    trainer = cli.trainer
    targets = []
    logger = trainer.logger
    if logger is not None and getattr(logger, "run_id", None):
        targets.append(tracking.checkpoint_dir(logger.run_id) / EXPORT_NAME)
    if out:
        targets.append(Path(out))
    callback = trainer.checkpoint_callback
    best = Path(callback.best_model_path) if callback is not None and callback.best_model_path else None
    written = []
    for target in targets:
        if best is not None and best.is_file():
            written.append(export_checkpoint(best, target))
        else:  # no checkpoint was saved (e.g. fast_dev_run): the weights in memory
            written.append(save_export(cli.model.export_state(), target))
    if written:
        source = "final weights"
        if best is not None:
            score = callback.best_model_score
            source = f"best checkpoint {best}" + (
                f" ({callback.monitor} {float(score):.4f})" if score is not None else ""
            )
        print(f"Exported the detector's {source} to {', '.join(map(str, written))}", file=sys.stderr)
    return cli, written


def _export_command(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(
        prog="oia detector export", description="Write the weights file that the OIA backbone's `weights:` loads."
    )
    parser.add_argument("--ckpt_path", required=True, help="a checkpoint of `oia detector fit`")
    parser.add_argument("--out", required=True, help="the weights file to write (e.g. data/detector/bdd100k.pt)")
    args = parser.parse_args(argv)
    path = export_checkpoint(args.ckpt_path, args.out)
    print(f"Wrote {path}: pass it with --model.backbone.init_args.weights {path}")
    return 0


def main(argv: list[str]) -> int:
    if not argv or argv[0] in ("-h", "--help"):
        print(__doc__.strip())
        return 0 if argv else 2
    sub, rest = argv[0], argv[1:]
    try:
        if sub == "export":
            return _export_command(rest)
        if sub not in LIGHTNING_SUBCOMMANDS:
            raise UsageError(
                f"unknown command `oia detector {sub}`: use one of {', '.join(LIGHTNING_SUBCOMMANDS)}, export."
            )
        if sub == "fit":
            args, out = _pop_out(rest)
            fit(args, out)
        else:
            detector_cli([sub, *rest])
    except KNOWN_ERRORS as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    return 0
