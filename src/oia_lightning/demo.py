"""``make demo``: train the paper's full model and the best model beyond the paper on the
synthetic scenes, test each one's best checkpoint, and show them side by side with two constant
predictions: each label's training-set majority, and every label always (the better constant for
F1 when a label is rare).

The detector is frozen, so it runs once over the three splits (``oia cache``, keyed on its
weights) and both models train from its stored outputs."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

from oia_lightning import tracking
from oia_lightning.cache import ensure_cache
from oia_lightning.cli import cli_main
from oia_lightning.data.bdd_oia import read_split
from oia_lightning.labels import ACTION_KEYS
from oia_lightning.metrics import all_positive_baseline, majority_baseline

#: The demo's model beyond the paper: the full model's demo config with the best new components.
DEMO_BEYOND = "configs/demo_beyond.yaml"


def _targets(root: str, split: str) -> tuple[torch.Tensor, torch.Tensor]:
    samples = read_split(root, split).samples
    return (torch.tensor([s.actions for s in samples]), torch.tensor([s.explanations for s in samples]))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m oia_lightning.demo", description=__doc__)
    parser.add_argument("--data", default="data/synthetic", help="dataset folder (default: %(default)s)")
    parser.add_argument("--config", default="configs/demo.yaml", help="the paper's model (default: %(default)s)")
    parser.add_argument("--beyond", default=DEMO_BEYOND, help="the model beyond the paper (default: %(default)s; '' for none)")
    parser.add_argument("--no-cache", action="store_true", help="run the detector inline in every epoch (no feature cache)")
    parser.add_argument("overrides", nargs="*", help="extra `oia fit` arguments for both models, after `--`")
    args = parser.parse_args(argv)
    configs = [c for c in (args.config, args.beyond) if c]
    data = ["--data.root", args.data, *args.overrides]

    start = time.time()
    if not args.no_cache:
        features = ensure_cache(["--config", configs[0], *data])  # one cache: both models freeze the same detector
        data += ["--data.features", str(features)]
        print(f"Detector outputs cached in {features} ({(time.time() - start) / 60:.1f} min)", flush=True)
    runs = {}
    for config in configs:
        common = ["--config", config, *data]
        fit = cli_main(["fit", *common])
        runs[config] = fit.trainer.logger.run_id
        cli_main(["test", *common, "--ckpt_path", f"run:{runs[config]}/best"])  # this run's, whatever ran before
    minutes = (time.time() - start) / 60

    metrics = {c: tracking.client().get_run(r).data.metrics for c, r in runs.items()}
    train_a, train_e = _targets(args.data, "train")
    test_a, test_e = _targets(args.data, "test")
    base_a, base_e = majority_baseline(train_a, test_a), majority_baseline(train_e, test_e)
    pos_a, pos_e = all_positive_baseline(test_a), all_positive_baseline(test_e)

    rows = [
        ("action mF1", "test/action_mf1", base_a["mf1"], pos_a["mf1"]),
        ("action F1_all", "test/action_f1_all", base_a["f1_all"], pos_a["f1_all"]),
        ("explanation mF1", "test/explanation_mf1", base_e["mf1"], pos_e["mf1"]),
        ("explanation F1_all", "test/explanation_f1_all", base_e["f1_all"], pos_e["f1_all"]),
    ]
    rows += [
        (f"action F1 {k}", f"test/action_f1_{k}", base_a["per_class"][i], pos_a["per_class"][i])
        for i, k in enumerate(ACTION_KEYS)
    ]
    names = [Path(c).stem for c in configs]
    width = max(9, *(len(n) for n in names))
    print(f"\nDemo finished in {minutes:.1f} min. Test split of {args.data} ({len(test_a)} images), best checkpoint on val,")
    print("beside two constant predictions: each label's training-set majority, and every label always:")
    print(f"  {'metric':<20} " + " ".join(f"{n:>{width}}" for n in names) + f" {'majority':>9} {'all on':>7}")
    for name, key, base, pos in rows:
        print(f"  {name:<20} " + " ".join(f"{metrics[c][key]:{width}.3f}" for c in configs) + f" {float(base):9.3f} {float(pos):7.3f}")
    for config, run_id in runs.items():
        print(f"MLflow run of {config}: {run_id}")
    print(f"in {tracking.tracking_uri()}. Browse them with:  make ui   (then open http://127.0.0.1:5000)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
