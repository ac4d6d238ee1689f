"""`oia export`: an MLflow pyfunc model of a trained checkpoint gives `oia predict`'s probabilities."""

from __future__ import annotations

import json

import pandas as pd
import pytest
import torch
from tiny import CONFIGS, TINY_DATA, TINY_DETECTOR

from oia_lightning.cli import cli_main
from oia_lightning.experiments.export import main as export_main
from oia_lightning.labels import ACTION_KEYS, EXPLANATION_KEYS
from oia_lightning.models.backbones import FasterRCNNBackbone


def test_an_exported_model_predicts_what_oia_predict_does(tiny_root, mlflow_store, in_tmp_cwd, capsys):
    import mlflow.pyfunc

    arch = "fasterrcnn_mobilenet_v3_large_320_fpn"
    detector = in_tmp_cwd / "det.pt"
    torch.save(
        {"architecture": arch, "state_dict": FasterRCNNBackbone(arch, weights=None, seed=2).detector.state_dict()},
        detector,
    )
    small = [a for a in TINY_DETECTOR if a not in ("--model.backbone.init_args.weights", "null")]
    base = [
        "--config",
        str(CONFIGS / "demo/demo_object_tokens.yaml"),
        "--data.root",
        str(tiny_root),
        *TINY_DATA,
        *small,
    ]
    base += ["--experiment", "export-test"]
    cli_main(["fit", *base, "--model.backbone.init_args.weights", str(detector), "--trainer.max_steps", "2"])
    records = in_tmp_cwd / "pred.jsonl"
    cli_main(["predict", *base, "--ckpt_path", "last", "--output", str(records)])
    expected = [json.loads(line) for line in records.read_text().splitlines()]

    out = in_tmp_cwd / "exported"
    assert export_main([*base, "--ckpt_path", "last", "--out", str(out)]) == 0
    assert "mlflow models serve" in capsys.readouterr().out
    assert (out / "MLmodel").is_file() and (out / "artifacts" / "detector.pt").is_file()
    labels = json.loads((out / "artifacts" / "labels.json").read_text())
    assert labels == {"actions": list(ACTION_KEYS), "explanations": list(EXPLANATION_KEYS)}
    detector.unlink()  # the model holds its own copy

    model = mlflow.pyfunc.load_model(str(out))
    images = tiny_root / "data"
    frame = model.predict(pd.DataFrame({"path": [str(images / r["file_name"]) for r in expected]}))
    assert list(frame.columns) == ["path", *ACTION_KEYS, *EXPLANATION_KEYS] and len(frame) == len(expected)
    for (_, row), record in zip(frame.iterrows(), expected, strict=True):
        for key in ACTION_KEYS:
            assert row[key] == pytest.approx(record["actions"][key], abs=1e-4)
        for key in EXPLANATION_KEYS:
            assert row[key] == pytest.approx(record["explanations"][key], abs=1e-4)
    assert export_main([*base, "--ckpt_path", "last", "--out", str(out)]) == 1  # never over a folder
    assert "exists" in capsys.readouterr().err
