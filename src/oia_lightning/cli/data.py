"""``oia data``: check, count and synthesise BDD-OIA data.

    oia data check --root DIR [--strict] [--keep-confused] [--quick] [--release]
    oia data stats --root DIR [--json] [--keep-confused] [--plot FILE.png]
    oia data synth --out DIR [--train N] [--val N] [--test N] [--sealed N] [--no-edits] [--height H] [--width W] [--seed S]
    oia data corruptions --out FILE.png [--image FILE] [--scene N] [--seed S]

:func:`main` takes the arguments after ``data`` and returns the exit status; errors are one line
on stderr, never a traceback.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

EXIT_OK, EXIT_FAILED, EXIT_USAGE = 0, 1, 2


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="oia data", description="Check, count and synthesise BDD-OIA data.")
    commands = parser.add_subparsers(dest="command", required=True, metavar="{check,stats,synth,corruptions}")

    check = commands.add_parser("check", help="validate a BDD-OIA folder (labels and images)")
    check.add_argument("--root", required=True, help="the dataset folder (label files at its top or in data/)")
    check.add_argument("--strict", action="store_true", help="count images missing on disk as errors")
    check.add_argument("--keep-confused", action="store_true", help="keep samples whose confuse bit is set")
    check.add_argument(
        "--quick", action="store_true", help="read only JPEG headers and end markers instead of decoding every image"
    )
    check.add_argument(
        "--release",
        action="store_true",
        help="check it as the released BDD-OIA: every split required, sizes against the release's, "
        "missing images above 1%% of a split an error",
    )

    stats = commands.add_parser("stats", help="count actions and explanations per split, by index")
    stats.add_argument("--root", required=True, help="the dataset folder")
    stats.add_argument("--json", action="store_true", help="print one JSON object instead of tables")
    stats.add_argument("--keep-confused", action="store_true", help="keep samples whose confuse bit is set")
    stats.add_argument("--plot", metavar="FILE", help="also draw the label distribution per split into this PNG")

    synth = commands.add_parser("synth", help="write synthetic scenes in the released BDD-OIA format")
    synth.add_argument("--out", required=True, help="the folder to write")
    # Unset options are left to the generator's own defaults.
    for split in ("train", "val", "test"):
        synth.add_argument(f"--{split}", type=int, metavar="N", help=f"number of {split} scenes")
    synth.add_argument(
        "--sealed", type=int, metavar="N", help="number of scenes of the sealed test split (default: as test)"
    )
    synth.add_argument(
        "--no-edits",
        dest="edits",
        action="store_false",
        default=None,
        help="write no counterfactual copies of the test and sealed scenes",
    )
    synth.add_argument("--height", type=int, metavar="H", help="image height in pixels")
    synth.add_argument("--width", type=int, metavar="W", help="image width in pixels")
    synth.add_argument("--seed", type=int, metavar="S", help="random seed")

    corruptions = commands.add_parser(
        "corruptions", help="draw a frame under every image corruption at every severity (`oia test --corruptions`)"
    )
    corruptions.add_argument("--out", required=True, help="the PNG to write (docs/figures/corruptions.png)")
    corruptions.add_argument("--image", help="an image file to corrupt (default: a synthetic scene, 224x384)")
    corruptions.add_argument("--scene", type=int, default=2, metavar="N", help="the synthetic test scene (default: 2)")
    corruptions.add_argument("--seed", type=int, default=0, metavar="S", help="the scenes' seed (default: 0)")
    return parser


def _check(args: argparse.Namespace) -> int:
    from oia_lightning.data.inspect import check

    report = check(
        args.root, strict=args.strict, keep_confused=args.keep_confused, decode=not args.quick, release=args.release
    )
    print(report.to_text())
    if report.ok:
        return EXIT_OK
    first = report.first_error()
    print(f"oia data check: {report.num_errors} errors in {report.root}; first: {first}", file=sys.stderr)
    return EXIT_FAILED


def _stats(args: argparse.Namespace) -> int:
    from oia_lightning.data.inspect import stats
    from oia_lightning.outputs.charts import label_frequency_chart

    report = stats(args.root, keep_confused=args.keep_confused)
    print(json.dumps(report.to_dict(), indent=2) if args.json else report.to_text())
    if args.plot:
        splits = {name: (s.samples, s.actions, s.explanations) for name, s in report.splits.items()}
        label_frequency_chart(splits, f"Label frequency of {report.root}", args.plot)
        if not args.json:  # keep --json output one JSON object
            print(f"\nLabel distribution drawn in {args.plot}")
    return EXIT_OK


def _synth(args: argparse.Namespace) -> int:
    from oia_lightning.data.synthetic import generate  # imported here: it pulls in drawing code

    options = {k: getattr(args, k) for k in ("train", "val", "test", "sealed", "edits", "height", "width", "seed")}
    generate(args.out, **{k: v for k, v in options.items() if v is not None})
    print(f"Wrote synthetic BDD-OIA scenes to {args.out}; check them with `oia data check --root {args.out}`.")
    return EXIT_OK


def _corruptions(args: argparse.Namespace) -> int:
    from pathlib import Path

    from oia_lightning.outputs.robustness_charts import corruption_grid

    if args.image:
        from oia_lightning.data.transforms import decode_image

        image, name = decode_image(args.image), Path(args.image).name
    else:
        from oia_lightning.data.synthetic.rendering import render
        from oia_lightning.data.synthetic.writing import sample_image

        scene = sample_image(args.seed, "test", args.scene)
        image, name = render(scene.scene)[0], scene.file_name
    corruption_grid(image, name, args.out)
    print(f"Drew {name} under every corruption at every severity in {args.out}")
    return EXIT_OK


def main(argv: list[str]) -> int:
    """Run ``oia data ARGV...``; returns the exit status (0 success, 1 failure, 2 usage)."""
    try:
        args = _parser().parse_args(argv)
    except SystemExit as e:  # argparse has printed the usage error (or the help)
        return e.code if isinstance(e.code, int) else EXIT_USAGE
    run = {"check": _check, "stats": _stats, "synth": _synth, "corruptions": _corruptions}[args.command]
    try:
        return run(args)
    except BrokenPipeError:  # the output went to a pager or `head` that stopped reading
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # so the exit flush stays quiet
        return EXIT_FAILED
    except (OSError, ValueError) as e:  # DatasetError included: its message names file and record
        print(f"oia data {args.command}: {e}", file=sys.stderr)
    except KeyboardInterrupt:
        print(f"oia data {args.command}: interrupted", file=sys.stderr)
        return 130
    return EXIT_FAILED


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
