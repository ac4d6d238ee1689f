"""``oia export``: a trained model as an MLflow model that others can run without this repository.

    oia export --config configs/demo/demo_object_tokens.yaml --ckpt_path CKPT --out DIR [overrides ...]
    oia export --config configs/demo/demo_object_tokens.yaml --ckpt_path best --out DIR

It writes an MLflow model (the ``python_function`` flavour) into ``DIR``, holding everything a
prediction needs: the frozen detector's weights file (``artifacts/detector.pt``, when the backbone has
one), the OIA checkpoint (``artifacts/model.ckpt``), the whole resolved config (``artifacts/config.yaml``),
the label order (``artifacts/labels.json``: the 4 action and 21 explanation keys, in the order of
the model's outputs) and this package's code. Used elsewhere::

    import mlflow, pandas as pd
    model = mlflow.pyfunc.load_model("DIR")
    model.predict(pd.DataFrame({"path": ["frame1.jpg", "frame2.jpg"]}))

returns one row per image: ``path``, then one column per action and explanation key (``forward``,
``stop``, ..., ``s_traffic_light``, ...), each the probability ``oia predict`` gives that image (the
same frame decoding, resizing and float32 network, batched by the config's batch size as ``oia
predict`` batches; equal within 1e-4, tested: another batching moves a probability by about that
much). ``mlflow models serve -m DIR --env-manager local`` serves it over HTTP in this environment
(its ``bin`` on ``PATH``: the server is the environment's ``uvicorn``); ``POST /invocations`` with
``{"dataframe_split": {"columns": ["path"], "data": [["frame1.jpg"]]}}`` answers ``{"predictions":
[{"path", "forward", ...}]}``. ``--ckpt_path best|last|run:<id>`` is resolved as by ``oia
predict``, and the detector is the one the checkpoint was trained on (found by its record) unless
the command line names one. An oracle row (objects from box labels) cannot be exported: it needs
the labels.

No TorchScript or ONNX file is written beside it: the frozen detector is torchvision's Faster R-CNN,
whose variable-length detections and RoI pooling per image do not trace to one static graph, and
the heads take and return dataclasses, which TorchScript does not script.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
from pathlib import Path

import mlflow.pyfunc

from oia_lightning.labels import ACTION_KEYS, EXPLANATION_KEYS

EXIT_OK, EXIT_FAILED = 0, 1
WEIGHTS_ARG = "--model.backbone.init_args.weights"


class OIAPyfuncModel(mlflow.pyfunc.PythonModel):
    """The exported model: :meth:`predict` takes a DataFrame with a ``path`` column of image files."""

    def load_context(self, context) -> None:
        import torch

        from oia_lightning.data.transforms import OIATransform
        from oia_lightning.experiments.cache import load_components

        artifacts = context.artifacts
        args = ["--config", artifacts["config"], "--trainer.accelerator", "cpu"]
        if "detector" in artifacts:
            args += [WEIGHTS_ARG, artifacts["detector"]]
        model, datamodule = load_components(args)
        checkpoint = torch.load(artifacts["checkpoint"], map_location="cpu", weights_only=True)
        model.on_load_checkpoint(checkpoint)
        model.load_state_dict(checkpoint["state_dict"])
        self.model = model.eval()
        self.transform = OIATransform(datamodule.hparams.image_size)
        self.batch_size = datamodule.hparams.batch_size

    def predict(self, context, model_input, params=None):
        import pandas as pd
        import torch

        from oia_lightning.data.datasets import frame_batch

        if "path" not in model_input.columns:
            raise ValueError(
                f"expected a DataFrame with a column 'path' (image files), got columns {list(model_input.columns)}"
            )
        rows = []
        paths = [str(p) for p in model_input["path"]]
        with torch.no_grad():
            for start in range(0, len(paths), self.batch_size):  # batched as `oia predict` batches them
                chunk = paths[start : start + self.batch_size]
                batch = frame_batch(chunk, self.transform)
                if "unreadable" in batch:
                    raise ValueError(", ".join(f"{name}: {why}" for name, why in batch["unreadable"]))
                out = self.model(batch)
                actions = self.model.action_probabilities(out).tolist()
                explanations = self.model.explanation_probabilities(out).tolist()
                for path, a, e in zip(chunk, actions, explanations, strict=True):
                    rows.append({"path": path, **dict(zip(ACTION_KEYS, a)), **dict(zip(EXPLANATION_KEYS, e))})
        return pd.DataFrame(rows, columns=["path", *ACTION_KEYS, *EXPLANATION_KEYS])


def export(config_args: list[str], out: Path) -> Path:
    """Write the MLflow model of ``config_args`` (``--config FILE --ckpt_path CKPT`` plus overrides)
    into ``out`` (refused when it exists); returns ``out``."""
    import yaml

    if out.exists():
        raise FileExistsError(f"{out} exists: mlflow writes a model into a new folder (remove it, or choose another)")
    resolved = _resolve(config_args)
    ckpt = Path(resolved["ckpt_path"])
    model_cfg = resolved["config"]
    if (model_cfg["model"]["backbone"].get("init_args") or {}).get("objects") == "labels":
        raise ValueError("an oracle row (objects: labels) reads box labels at prediction time: it cannot be exported")
    with tempfile.TemporaryDirectory(prefix="oia-export-") as tmp:
        folder = Path(tmp)
        artifacts = {
            "checkpoint": str(folder / "model.ckpt"),
            "config": str(folder / "config.yaml"),
            "labels": str(folder / "labels.json"),
        }
        shutil.copyfile(ckpt, artifacts["checkpoint"])
        weights = (model_cfg["model"]["backbone"].get("init_args") or {}).get("weights")
        if weights:
            artifacts["detector"] = str(folder / "detector.pt")
            shutil.copyfile(weights, artifacts["detector"])
            model_cfg["model"]["backbone"]["init_args"]["weights"] = None  # the artifact's path is given at load
        Path(artifacts["config"]).write_text(yaml.safe_dump(model_cfg, sort_keys=False))
        Path(artifacts["labels"]).write_text(
            json.dumps({"actions": list(ACTION_KEYS), "explanations": list(EXPLANATION_KEYS)})
        )
        mlflow.pyfunc.save_model(
            path=str(out),
            python_model=OIAPyfuncModel(),
            artifacts=artifacts,
            code_paths=[str(Path(__file__).resolve().parent)],
            pip_requirements=_requirements(),
        )
    return out


def _resolve(config_args: list[str]) -> dict:
    """The resolved config (model, data) and checkpoint path that ``oia predict`` with these
    arguments would run (its checkpoint alias and detector resolved as there; nothing predicted)."""
    import yaml

    from oia_lightning.cli.lightning import OIACLI, cli_main

    class Resolved(OIACLI):
        runs_subcommand = False  # parsed, checked and built: not run

    with tempfile.TemporaryDirectory(prefix="oia-export-") as tmp:  # a predict run needs an output: never written
        cli = cli_main(["predict", *config_args, "--output", str(Path(tmp) / "unused.jsonl")], cli_class=Resolved)
    cfg = cli.config["predict"]
    dumped = yaml.safe_load(cli._parser("predict").dump(cfg, skip_none=False))
    if not cfg.get("ckpt_path"):
        raise ValueError("--ckpt_path is needed: the checkpoint to export (a file, best, last or run:<id>)")
    return {
        "ckpt_path": cfg.ckpt_path,
        "config": {k: dumped[k] for k in ("model", "data", "seed_everything") if k in dumped},
    }


def _requirements() -> list[str]:
    """What the exported model runs on: this package's own dependencies, at the versions installed."""
    from importlib import metadata

    names = (
        "torch",
        "torchvision",
        "lightning",
        "torchmetrics",
        "mlflow",
        "opencv-python-headless",
        "albumentations",
        "omegaconf",
        "jsonargparse",
        "pandas",
    )
    out = []
    for name in names:
        try:
            out.append(f"{name}=={metadata.version(name)}")
        except metadata.PackageNotFoundError:
            out.append(name)
    return out


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(
        prog="oia export", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--out", required=True, help="the folder to write the MLflow model into (must not exist)")
    args, rest = parser.parse_known_args(argv)
    try:
        out = export(rest, Path(args.out))
    except (OSError, ValueError) as err:
        print(f"oia export: {err}", file=sys.stderr)
        return EXIT_FAILED
    print(
        f"Exported to {out}: mlflow.pyfunc.load_model({str(out)!r}).predict(pd.DataFrame({{'path': [...]}})), "
        f"or `mlflow models serve -m {out}`."
    )
    return EXIT_OK
