"""`oia predict` end to end: the JSONL schema, renders, unlabelled JPEGs of mixed sizes, explicit
thresholds, an interrupted run; the figures `oia test` logs to MLflow; `oia data stats --plot`;
a folder of every kind of file people have (and what `fit` does with an unreadable frame)."""

from __future__ import annotations

import json
import os

import cv2
import numpy as np
import pytest
from tiny import CONFIGS, TINY_DATA, TINY_DETECTOR

from oia_lightning.cli import cli_main, main
from oia_lightning.data.bdd_oia import read_split
from oia_lightning.data.transforms import decode_image
from oia_lightning.labels import ACTION_KEYS, EXPLANATION_KEYS
from oia_lightning.outputs.callbacks import TEST_FIGURES_DIR, PredictionWriter
from oia_lightning.runtime import tracking

RECORD_KEYS = {
    "file_name",
    "image_size",
    "actions",
    "explanations",
    "predicted_actions",
    "predicted_explanations",
    "objects",
    "evidence",
    "cells",
    "cell_grid",
    "text",
    "thresholds",
}
OBJECT_KEYS = {"box", "score", "class", "selected", "rank", "selection_score"}


@pytest.fixture(scope="module")
def trained(tiny_root, mlflow_store, tmp_path_factory):
    """A config and the run of one tiny training step (so `--ckpt_path last` finds it)."""
    folder = tmp_path_factory.mktemp("predict")
    config = folder / "predict.yaml"
    config.write_text(f"base: {CONFIGS / 'demo/demo.yaml'}\nexperiment: predict-test\n")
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
    assert ranks == list(range(1, len(ranks) + 1)) and 0 < len(ranks) <= 10  # demo: k = 10 (top10 at demo scale)
    for obj in rec["objects"]:
        assert set(obj) == OBJECT_KEYS
        x1, y1, x2, y2 = obj["box"]
        assert 0 <= x1 <= x2 <= w + 0.5 and 0 <= y1 <= y2 <= h + 0.5  # original-image pixels
        assert obj["selected"] == (obj["rank"] is not None)
    # The scene's cells (a model with a global module): the 3 whose occlusion costs each explanation most.
    assert list(rec["cells"]) == rec["predicted_explanations"] and rec["cell_grid"] == [7, 7]
    for top in rec["cells"].values():
        assert len(top) == 3 and all(0 <= r < 7 and 0 <= c < 7 for r, c in (t["cell"] for t in top))
        assert [t["weight"] for t in top] == sorted((t["weight"] for t in top), reverse=True)
    # Evidence: every predicted explanation ranks the selected objects by their weight, highest first.
    assert list(rec["evidence"]) == rec["predicted_explanations"]
    selected = {i for i, o in enumerate(rec["objects"]) if o["selected"]}
    for ranked in rec["evidence"].values():
        assert {e["object"] for e in ranked} == selected
        weights = [e["weight"] for e in ranked]
        assert weights == sorted(weights, reverse=True)


def test_predict_split_jsonl_and_renders(trained, tiny_root, in_tmp_cwd):
    base, _ = trained
    out, renders = in_tmp_cwd / "pred.jsonl", in_tmp_cwd / "renders"
    cli_main(
        [
            "predict",
            *base,
            "--ckpt_path",
            "last",
            "--output",
            str(out),
            "--render",
            str(renders),
            "--feature_maps",
            str(in_tmp_cwd / "maps.png"),
        ]
    )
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
    cli_main(
        ["predict", *base, "--data.image_size", "[128, 224]", "--output", str(out), "--thresholds", str(thresholds)]
    )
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
        cli_main(
            [
                "predict",
                *base,
                "--output",
                str(out),
                "--trainer.callbacks+=cli_helpers.InterruptPredictAt",
                "--trainer.callbacks.batch",
                "2",
            ]
        )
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


@pytest.mark.slow  # seconds: the CLI end to end
def test_test_logs_figures_to_the_run(trained, in_tmp_cwd):
    base, run_id = trained
    cli_main(["test", *base, "--ckpt_path", "last", "--num_renders", "2", "--grounding_cells", "true"])
    c = tracking.client()
    names = {a.path for a in c.list_artifacts(run_id, TEST_FIGURES_DIR)}
    expected = {f"{TEST_FIGURES_DIR}/{n}.png" for n in ("f1_per_class", "pr_curves", "label_frequency")}
    assert expected <= names and f"{TEST_FIGURES_DIR}/renders" in names
    assert len(c.list_artifacts(run_id, f"{TEST_FIGURES_DIR}/renders")) == 2
    # Calibration and grounding: logged on every `oia test` of a model with object slots, on scenes with causes.
    assert f"{TEST_FIGURES_DIR}/reliability.png" in names
    metrics = c.get_run(run_id).data.metrics
    assert {
        "test/ece_all",
        "test/ece_actions",
        "test/ece_explanations",
        "test/ece_not_L",
        "test_calibrated/ece_all",
        "val_temperature/action",
        "val_temperature/explanation",
        "test/grounding_count",
        "test/grounding_cell_count",
    } <= set(metrics)
    assert 0 <= metrics["test/ece_all"] <= 1 and metrics["val_temperature/explanation"] > 0


def test_data_stats_plot(tiny_root, tmp_path, capsys):
    from oia_lightning.cli.data import main as data_main

    path = tmp_path / "labels.png"
    assert data_main(["stats", "--root", str(tiny_root), "--plot", str(path)]) == 0
    assert cv2.imread(str(path)) is not None and str(path) in capsys.readouterr().out


# ------------------------------------------------------------- the images people have
def _landscape(h: int = 64, w: int = 112) -> np.ndarray:
    """An RGB frame with a red band along its top edge (to tell which way up it is)."""
    image = np.full((h, w, 3), 90, np.uint8)
    image[: h // 5, :, 0] = 255
    return image


def _write_exif_rotated(path, image: np.ndarray, orientation: int = 6) -> None:
    """A JPEG stored as ``image`` with an EXIF orientation tag, as phones write them (6: the
    viewer turns it 90 degrees clockwise)."""
    from PIL import Image

    exif = Image.Exif()
    exif[0x0112] = orientation
    Image.fromarray(image).save(path, quality=95, exif=exif.tobytes())


def test_decode_image_takes_every_kind_of_image(tmp_path):
    _write_exif_rotated(tmp_path / "phone.jpg", _landscape())
    upright = decode_image(tmp_path / "phone.jpg")
    assert upright.shape == (112, 64, 3)  # turned upright: portrait
    assert upright[:, -8:, 0].mean() > 200 and upright[:, :8, 0].mean() < 150  # the top edge is now on the right
    deep = np.full((20, 30, 3), 32768, np.uint16)
    cv2.imwrite(str(tmp_path / "deep.png"), deep)
    cv2.imwrite(str(tmp_path / "gray.png"), np.full((20, 30), 200, np.uint8))
    cv2.imwrite(str(tmp_path / "rgba.png"), np.dstack([_landscape(20, 30)[..., ::-1], np.full((20, 30), 7, np.uint8)]))
    for name in ("deep.png", "gray.png", "rgba.png"):
        image = decode_image(tmp_path / name)
        assert image.shape == (20, 30, 3) and image.dtype == np.uint8, name
    assert decode_image(tmp_path / "deep.png").max() == 128  # 16 bits scaled to 8, not clipped
    assert tuple(decode_image(tmp_path / "rgba.png")[0, 0]) == (255, 90, 90)  # RGB, alpha dropped


def _dashcam_folder(folder, tiny_root):
    """Every kind of file a person's folder holds; returns the names that are images, in order."""
    folder.mkdir()
    frame = cv2.imread(str(sorted((tiny_root / "data").glob("*.jpg"))[0]))  # BGR 64x112
    cv2.imwrite(str(folder / "a_frame.jpg"), frame)
    cv2.imwrite(str(folder / "b_UPPER.JPG"), frame)
    (folder / "c_empty.jpg").write_bytes(b"")
    whole = (folder / "a_frame.jpg").read_bytes()
    (folder / "d_truncated.jpg").write_bytes(whole[: len(whole) // 2])
    (folder / "e_notes.jpg").write_text("not an image at all\n")
    _write_exif_rotated(folder / "f_phone.jpg", np.ascontiguousarray(frame[..., ::-1]))
    cv2.imwrite(str(folder / "g_gray.png"), cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY))
    cv2.imwrite(str(folder / "h_rgba.png"), np.dstack([frame, np.full(frame.shape[:2], 128, np.uint8)]))
    cv2.imwrite(str(folder / "i_deep.png"), frame.astype(np.uint16) * 257)
    cv2.imwrite(str(folder / "j_tiny.png"), cv2.resize(frame, (8, 8)))
    cv2.imwrite(str(folder / "k_portrait.jpg"), cv2.resize(frame, (50, 100)))
    png = (folder / "g_gray.png").read_bytes()
    (folder / "l_scrambled.png").write_bytes(png[:8] + bytes(200) + png[-12:])  # whole ends, garbage inside
    (folder / "m_readme.txt").write_text("frames from the dashcam\n")
    (folder / ".DS_Store").write_bytes(b"\0")
    (folder / "sub").mkdir()
    return [
        "a_frame.jpg",
        "b_UPPER.JPG",
        "f_phone.jpg",
        "g_gray.png",
        "h_rgba.png",
        "i_deep.png",
        "j_tiny.png",
        "k_portrait.jpg",
    ]


@pytest.mark.slow  # seconds: the CLI end to end
def test_predict_a_folder_of_every_kind_of_file(trained, tiny_root, in_tmp_cwd, capsys, caplog):
    base, _ = trained
    good = _dashcam_folder(in_tmp_cwd / "dashcam", tiny_root)
    out, renders = in_tmp_cwd / "dashcam.jsonl", in_tmp_cwd / "renders"
    # Batches of 2: c_empty and d_truncated make a batch with no image at all.
    main(
        [
            "predict",
            *base,
            "--data.images",
            str(in_tmp_cwd / "dashcam"),
            "--data.batch_size",
            "2",
            "--output",
            str(out),
            "--render",
            str(renders),
        ]
    )  # returns: no SystemExit
    err = capsys.readouterr().err
    records = _read(out)
    assert [r["file_name"] for r in records] == good
    sizes = {r["file_name"]: tuple(r["image_size"]) for r in records}
    assert sizes["f_phone.jpg"] == (112, 64)  # upright, as a viewer shows it
    assert sizes["j_tiny.png"] == (8, 8) and sizes["k_portrait.jpg"] == (100, 50)
    assert all(sizes[n] == (64, 112) for n in ("a_frame.jpg", "b_UPPER.JPG", "g_gray.png", "h_rgba.png", "i_deep.png"))
    for rec in records:
        h, w = rec["image_size"]
        assert all(
            0 <= o["box"][0] <= o["box"][2] <= w + 0.5 and 0 <= o["box"][1] <= o["box"][3] <= h + 0.5
            for o in rec["objects"]
        )
    assert sorted(p.name for p in renders.glob("*.png")) == sorted(f"{n.rsplit('.', 1)[0]}.png" for n in good)
    assert cv2.imread(str(renders / "f_phone.png")) is not None

    skipped = {
        "c_empty.jpg": "empty file",
        "d_truncated.jpg": "truncated JPEG",
        "e_notes.jpg": "cannot be decoded as an image",
        "l_scrambled.png": "cannot be decoded as an image",
        "m_readme.txt": "not a .jpg, .jpeg, .png file",
    }
    lines = [line for line in err.splitlines() if "skipped " in line and ": " in line and "oia predict: 8" not in line]
    assert len(lines) == len(skipped), lines
    for name, reason in skipped.items():
        assert sum(f"skipped {name}: {reason}" in line for line in lines) == 1, (name, lines)
    assert ".DS_Store" not in err and "sub" not in "".join(lines) and "IHDR" not in err  # nor OpenCV's own line
    assert (
        "8 images, 5 skipped (2 cannot be decoded as an image, 1 not a .jpg, .jpeg, .png file, 1 empty file, "
        "1 truncated JPEG)"
    ) in caplog.text  # the summary, logged as Lightning logs
    assert "Traceback" not in err


def test_predict_fails_only_when_nothing_could_be_read(trained, in_tmp_cwd, capsys):
    base, _ = trained
    folder = in_tmp_cwd / "broken"
    folder.mkdir()
    (folder / "a.jpg").write_bytes(b"")
    (folder / "b.png").write_text("no")
    with pytest.raises(SystemExit) as exit_info:
        main(["predict", *base, "--data.images", str(folder), "--output", str(in_tmp_cwd / "none.jpl")])
    err = capsys.readouterr().err
    assert exit_info.value.code == 1 and "Traceback" not in err
    assert "skipped a.jpg: empty file" in err and "skipped b.png: cannot be decoded" in err
    assert "none of the 2 files could be read" in err
    (folder / "a.jpg").unlink()
    (folder / "b.png").rename(folder / "b.txt")
    with pytest.raises(SystemExit) as exit_info:
        main(["predict", *base, "--data.images", str(folder), "--output", str(in_tmp_cwd / "none.jpl")])
    err = capsys.readouterr().err
    assert exit_info.value.code == 1 and "holds no .jpg, .jpeg, .png files (1 other files)" in err


@pytest.mark.parametrize("workers", [0, pytest.param(1, marks=pytest.mark.slow)])  # 1: a worker process
def test_fit_stops_at_an_unreadable_frame_naming_it(workers, tiny_root, mlflow_store, in_tmp_cwd, capsys):
    import shutil

    root = in_tmp_cwd / "data"
    shutil.copytree(tiny_root, root)
    victim = read_split(root, "train").samples[5]
    whole = victim.image_path.read_bytes()
    victim.image_path.write_bytes(whole[: len(whole) // 3])  # cut short on disk after `oia data check` passed
    config = in_tmp_cwd / "bad.yaml"
    config.write_text(f"base: {CONFIGS / 'demo/demo.yaml'}\nexperiment: bad-frame\n")
    with pytest.raises(SystemExit) as exit_info:
        main(
            [
                "fit",
                "--config",
                str(config),
                "--data.root",
                str(root),
                *TINY_DATA,
                *TINY_DETECTOR,
                "--data.num_workers",
                str(workers),
                "--trainer.max_epochs",
                "1",
            ]
        )
    err = capsys.readouterr().err
    assert exit_info.value.code == 1 and "Traceback" not in err
    assert f"error: {victim.file_name}: truncated JPEG" in err and f"oia data check --root {root}" in err


def test_predict_writes_a_page_with_every_frame_and_its_evidence(trained, in_tmp_cwd):
    base, _ = trained
    folder = in_tmp_cwd / "page"
    cli_main(["predict", *base, "--ckpt_path", "last", "--html", str(folder)])
    text = (folder / "index.html").read_text()
    data = json.loads(
        text.split('<script id="data" type="application/json">')[1].split("</script>")[0].replace("<\\/", "</")
    )
    assert len(data["records"]) == 6 and all(r["evidence"] is not None for r in data["records"])
    for r in data["records"]:
        assert (folder / r["image"]).is_file() and cv2.imread(str(folder / r["image"])) is not None


def _clip(path, frames: int, fourcc: str = "mp4v") -> list[np.ndarray]:
    """A clip of ``frames`` synthetic scenes (64x112, 10 fps) at ``path``; returns the frames (RGB)."""
    from oia_lightning.data.synthetic import render, sample_image

    images = [render(sample_image(0, "test", i).scene, 64, 112)[0] for i in range(frames)]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), 10.0, (112, 64))
    for image in images:
        writer.write(cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
    writer.release()
    return images


def test_predict_a_video_every_nth_frame_to_jsonl_and_an_annotated_mp4(trained, in_tmp_cwd, capsys):
    base, _ = trained
    _clip(in_tmp_cwd / "drive.mp4", 7)
    out = in_tmp_cwd / "drive.jsonl"
    cli_main(
        [
            "predict",
            *base,
            "--ckpt_path",
            "last",
            "--data.images",
            str(in_tmp_cwd / "drive.mp4"),
            "--data.frame_step",
            "3",
            "--output",
            str(out),
        ]
    )
    records = _read(out)
    assert [r["frame_index"] for r in records] == [0, 3, 6]
    assert [r["time_s"] for r in records] == [0.0, 0.3, 0.6]
    assert [r["file_name"] for r in records] == ["drive_000000.jpg", "drive_000003.jpg", "drive_000006.jpg"]
    for rec in records:
        _check_record(rec, labelled=False)
    video = cv2.VideoCapture(str(out.with_suffix(".mp4")))
    assert video.isOpened() and int(video.get(cv2.CAP_PROP_FRAME_COUNT)) == 3
    assert (int(video.get(cv2.CAP_PROP_FRAME_WIDTH)), int(video.get(cv2.CAP_PROP_FRAME_HEIGHT))) == (112, 64)
    import av

    with av.open(str(out.with_suffix(".mp4"))) as container:  # H.264, which browsers play, decoded back
        stream = container.streams.video[0]
        assert stream.codec_context.name == "h264" and len(list(container.decode(stream))) == 3


@pytest.mark.slow  # seconds: the CLI end to end
def test_a_video_opencv_cannot_open_or_that_ends_early_is_named(trained, in_tmp_cwd, capsys):
    base, _ = trained
    bad = in_tmp_cwd / "broken.mp4"
    bad.write_bytes(b"not a video at all")
    with pytest.raises(SystemExit):
        main(
            [
                "predict",
                *base,
                "--ckpt_path",
                "last",
                "--data.images",
                str(bad),
                "--output",
                str(in_tmp_cwd / "b.jsonl"),
            ]
        )
    assert f"{bad}: OpenCV cannot open it as a video" in capsys.readouterr().err

    clip = in_tmp_cwd / "short.avi"
    _clip(clip, 12, "MJPG")
    data = clip.read_bytes()
    clip.write_bytes(data[: len(data) * 2 // 3])  # the header still counts 12 frames
    out = in_tmp_cwd / "short.jsonl"
    cli_main(["predict", *base, "--ckpt_path", "last", "--data.images", str(clip), "--output", str(out)])
    records = _read(out)
    assert 0 < len(records) < 12 and [r["frame_index"] for r in records] == list(range(len(records)))
    err = capsys.readouterr().err
    assert "skipped short.avi: the video ends early" in err
    assert int(cv2.VideoCapture(str(out.with_suffix(".mp4"))).get(cv2.CAP_PROP_FRAME_COUNT)) == len(records)


def test_the_annotated_video_is_h264_and_an_odd_size_is_padded_to_an_even_one(tmp_path):
    import av

    from oia_lightning.outputs.annotate import VideoOut

    out = VideoOut(tmp_path / "v.mp4", fps=10)
    frames = [np.full((21, 33, 3), 40 * i, np.uint8) for i in range(4)]
    for frame in frames:
        out.write(frame)
    out.close()
    with av.open(str(tmp_path / "v.mp4")) as container:
        stream = container.streams.video[0]
        decoded = [f.to_ndarray(format="bgr24") for f in container.decode(stream)]
        assert stream.codec_context.name == "h264" and float(stream.average_rate) == 10
    assert len(decoded) == 4 and decoded[0].shape == (22, 34, 3)
    assert abs(int(decoded[3][:21, :33].mean()) - 120) <= 10 and decoded[0].mean() < 10  # the pictures, lossy
    with pytest.raises(ValueError, match="frame 1 is 40x30, the video 34x22"):
        again = VideoOut(tmp_path / "w.mp4", fps=10)
        again.write(frames[0])
        again.write(np.zeros((30, 40, 3), np.uint8))
