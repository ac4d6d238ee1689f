"""`oia predict` end to end: the JSONL schema, renders, unlabelled JPEGs of mixed sizes, explicit
thresholds, an interrupted run; the figures `oia test` logs to MLflow; `oia data stats --plot`."""

from __future__ import annotations

import json
import os

import cv2
import pytest
from conftest import CONFIGS, TINY_DATA, TINY_DETECTOR

from oia_lightning import tracking
from oia_lightning.callbacks import TEST_FIGURES_DIR, PredictionWriter
from oia_lightning.cli import cli_main, main
from oia_lightning.data.bdd_oia import read_split
from oia_lightning.labels import ACTION_KEYS, EXPLANATION_KEYS

RECORD_KEYS = {"file_name", "image_size", "actions", "explanations", "predicted_actions", "predicted_explanations",
               "objects", "text", "thresholds"}
OBJECT_KEYS = {"box", "score", "class", "selected", "rank", "selection_score"}


@pytest.fixture(scope="module")
def trained(tiny_root, mlflow_store, tmp_path_factory):
    """A config and the run of one tiny training step (so `--ckpt_path last` finds it)."""
    folder = tmp_path_factory.mktemp("predict")
    config = folder / "predict.yaml"
    config.write_text(f"base: {CONFIGS / 'demo.yaml'}\nexperiment: predict-test\n")
    base = ["--config", str(config), "--data.root", str(tiny_root), *TINY_DATA, *TINY_DETECTOR]
    cwd = os.getcwd()
    os.chdir(folder)
    try:
        # (`--trainer.limit_train_batches 1` would parse as 1.0, all batches: max_steps is one step)
        cli = cli_main(["fit", *base, "--trainer.max_epochs", "1", "--trainer.max_steps", "1"])
    finally:
        os.chdir(cwd)
    return base, cli.trainer.logger.run_id


def _read(path):
    return [json.loads(line) for line in path.read_text().splitlines()]


def _check_record(rec, labelled: bool):
    assert RECORD_KEYS <= set(rec) and ({"true_actions", "true_explanations"} <= set(rec)) == labelled
    assert list(rec["actions"]) == list(ACTION_KEYS) and list(rec["explanations"]) == list(EXPLANATION_KEYS)
    probs = {**rec["actions"], **rec["explanations"]}
    assert all(0.0 <= p <= 1.0 for p in probs.values())
    assert rec["predicted_actions"] == [k for k in ACTION_KEYS if rec["actions"][k] > 0.5]
    assert rec["predicted_explanations"] == [k for k in EXPLANATION_KEYS if rec["explanations"][k] > 0.5]
    assert isinstance(rec["text"], str) and rec["text"].endswith(".")
    h, w = rec["image_size"]
    assert rec["objects"], "the tiny detector always keeps some objects"
    ranks = sorted(o["rank"] for o in rec["objects"] if o["selected"])
    assert ranks == list(range(1, len(ranks) + 1)) and 0 < len(ranks) <= 5  # demo: k = 5
    for obj in rec["objects"]:
        assert set(obj) == OBJECT_KEYS
        x1, y1, x2, y2 = obj["box"]
        assert 0 <= x1 <= x2 <= w + 0.5 and 0 <= y1 <= y2 <= h + 0.5  # original-image pixels
        assert obj["selected"] == (obj["rank"] is not None)


def test_predict_split_jsonl_and_renders(trained, tiny_root, in_tmp_cwd):
    base, _ = trained
    out, renders = in_tmp_cwd / "pred.jsonl", in_tmp_cwd / "renders"
    cli_main(["predict", *base, "--ckpt_path", "last", "--output", str(out), "--render", str(renders),
              "--feature_maps", str(in_tmp_cwd / "maps.png")])
    records = _read(out)
    assert len(records) == 6  # the test split
    truth = {s.file_name: s for s in read_split(tiny_root, "test").samples}
    assert {r["file_name"] for r in records} == set(truth)
    for rec in records:
        _check_record(rec, labelled=True)
        sample = truth[rec["file_name"]]
        assert rec["true_actions"] == [k for k, v in zip(ACTION_KEYS, sample.actions) if v]
        assert rec["true_explanations"] == [k for k, v in zip(EXPLANATION_KEYS, sample.explanations) if v]
        assert rec["image_size"] == [64, 112]
        assert rec["thresholds"]["source"] == "default"
    pngs = sorted(p.name for p in renders.glob("*.png"))
    assert pngs == sorted(r["file_name"].replace(".jpg", ".png") for r in records)
    assert cv2.imread(str(in_tmp_cwd / "maps.png")) is not None


def test_predict_unlabelled_jpegs_of_mixed_sizes(trained, tiny_root, in_tmp_cwd):
    base, _ = trained
    folder = in_tmp_cwd / "dashcam"
    folder.mkdir()
    sources = sorted((tiny_root / "data").glob("*.jpg"))[:3]
    sizes = {"a.jpg": (64, 112), "b.jpg": (90, 150), "c.jpg": (40, 72)}
    for (name, (h, w)), src in zip(sizes.items(), sources):
        cv2.imwrite(str(folder / name), cv2.resize(cv2.imread(str(src)), (w, h)))
    out = in_tmp_cwd / "dashcam.jsonl"
    cli_main(["predict", *base, "--data.images", str(folder), "--data.batch_size", "3", "--output", str(out)])
    records = _read(out)
    assert [r["file_name"] for r in records] == list(sizes)
    for rec in records:
        _check_record(rec, labelled=False)
        assert tuple(rec["image_size"]) == sizes[rec["file_name"]]


def test_resized_input_and_explicit_thresholds(trained, in_tmp_cwd):
    base, _ = trained
    thresholds = in_tmp_cwd / "val_thresholds.json"
    thresholds.write_text(json.dumps({"actions": dict.fromkeys(ACTION_KEYS, 0.001), "no_r_lane": 0.999}))
    out = in_tmp_cwd / "resized.jsonl"
    cli_main(["predict", *base, "--data.image_size", "[128, 224]", "--output", str(out), "--thresholds", str(thresholds)])
    records = _read(out)
    assert len(records) == 6
    for rec in records:
        # boxes inside the 64x112 original, not the model's 128x224 input
        assert rec["image_size"] == [64, 112]
        for obj in rec["objects"]:
            x1, y1, x2, y2 = obj["box"]
            assert 0 <= x1 <= x2 <= 112.5 and 0 <= y1 <= y2 <= 64.5
        assert rec["predicted_actions"] == list(ACTION_KEYS)
        assert "no_r_lane" not in rec["predicted_explanations"]
        assert rec["thresholds"]["source"] == str(thresholds)
        assert rec["thresholds"]["explanations"]["no_r_lane"] == 0.999
    assert max(o["box"][2] for r in records for o in r["objects"]) > 56  # scaled, not squeezed to half


def test_interrupted_predict_leaves_valid_jsonl(trained, in_tmp_cwd):
    base, _ = trained
    out = in_tmp_cwd / "cut.jsonl"
    with pytest.raises(SystemExit):
        cli_main(["predict", *base, "--output", str(out), "--trainer.callbacks+=cli_helpers.InterruptPredictAt",
                  "--trainer.callbacks.batch", "2"])
    lines = out.read_text().splitlines(keepends=True)
    assert len(lines) == 4  # batches 0 and 1 of 2 images, then Ctrl-C
    assert all(line.endswith("\n") and json.loads(line)["file_name"] for line in lines)


def test_a_write_cut_short_is_trimmed_to_whole_lines(tmp_path):
    writer = PredictionWriter(str(tmp_path / "p.jsonl"))
    writer._fd = os.open(writer.output, os.O_WRONLY | os.O_CREAT | os.O_TRUNC)
    writer._write(b'{"file_name": "a.jpg"}\n')
    os.write(writer._fd, b'{"file_name": "b.j')  # as if interrupted inside the next write
    writer.on_exception(None, None, KeyboardInterrupt())
    assert _read(writer.output) == [{"file_name": "a.jpg"}]


def test_predict_needs_an_output_and_a_readable_thresholds_file(trained, in_tmp_cwd, capsys):
    base, _ = trained
    with pytest.raises(SystemExit) as exit_info:
        main(["predict", *base])
    assert exit_info.value.code == 1 and "--output" in capsys.readouterr().err
    bad = in_tmp_cwd / "bad.json"
    bad.write_text('{"flying": 0.3}')
    with pytest.raises(SystemExit):
        main(["predict", *base, "--output", str(in_tmp_cwd / "x.jsonl"), "--thresholds", str(bad)])
    err = capsys.readouterr().err
    assert "flying" in err and "Traceback" not in err


def test_test_logs_figures_to_the_run(trained, in_tmp_cwd):
    base, run_id = trained
    cli_main(["test", *base, "--ckpt_path", "last", "--num_renders", "2"])
    c = tracking.client()
    names = {a.path for a in c.list_artifacts(run_id, TEST_FIGURES_DIR)}
    expected = {f"{TEST_FIGURES_DIR}/{n}.png" for n in ("f1_per_class", "pr_curves", "label_frequency")}
    assert expected <= names and f"{TEST_FIGURES_DIR}/renders" in names
    assert len(c.list_artifacts(run_id, f"{TEST_FIGURES_DIR}/renders")) == 2


def test_data_stats_plot(tiny_root, tmp_path, capsys):
    from oia_lightning.data.commands import main as data_main

    path = tmp_path / "labels.png"
    assert data_main(["stats", "--root", str(tiny_root), "--plot", str(path)]) == 0
    assert cv2.imread(str(path)) is not None and str(path) in capsys.readouterr().out
