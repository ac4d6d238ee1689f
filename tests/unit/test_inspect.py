"""`oia data check`, `oia data stats` and `oia data synth`, called in-process."""

from __future__ import annotations

import json
import sys
import types

import cv2
import numpy as np
import pytest
from fixtures_oia import H, Rec, W, actions, make_root, reasons, write_jpeg

from oia_lightning.cli import data as commands
from oia_lightning.data.inspect import check, jpeg_size, probe_image
from oia_lightning.labels import ACTION_KEYS, EXPLANATION_KEYS


def run(capsys, *argv: str) -> tuple[int, str, str]:
    code = commands.main(list(argv))
    out, err = capsys.readouterr()
    assert "Traceback" not in out + err
    return code, out, err


def test_check_passes_on_good_folder(tmp_path, capsys):
    root = make_root(tmp_path)
    code, out, err = run(capsys, "check", "--root", str(root))
    assert code == 0, out + err
    assert "train: 4 samples of 4 records" in out
    assert f"images: 4 read, 0 unreadable; sizes {W}x{H} (4)" in out
    assert "OK: 0 errors, 0 warnings" in out


def test_check_truncated_jpeg(tmp_path, capsys):
    root = make_root(tmp_path)
    victim = root / "data" / "val001-00000001.jpg"
    victim.write_bytes(victim.read_bytes()[:-40])
    for quick in ([], ["--quick"]):
        code, out, err = run(capsys, "check", "--root", str(root), *quick)
        assert code == 1
        assert f"{victim}: truncated JPEG" in out
        assert "oia data check: 1 errors" in err and str(victim) in err


def test_check_cut_jpeg_with_end_marker_is_caught_by_decoding(tmp_path, capsys):
    root = make_root(tmp_path, {"train": [Rec("a.jpg")]})
    victim = root / "data" / "a.jpg"
    victim.write_bytes(victim.read_bytes()[:-100] + b"\xff\xd9")  # cut, then "closed"
    if cv2.imread(str(victim)) is not None:
        pytest.skip("this OpenCV build decodes cut JPEGs without an error")
    assert run(capsys, "check", "--root", str(root), "--quick")[0] == 0  # headers and end look fine
    code, out, _ = run(capsys, "check", "--root", str(root))
    assert code == 1 and f"{victim}: cannot be decoded" in out


def test_check_undecodable_image(tmp_path, capsys):
    root = make_root(tmp_path)
    victim = root / "data" / "test000-00000000.jpg"
    victim.write_bytes(b"not an image at all")
    code, out, _ = run(capsys, "check", "--root", str(root))
    assert code == 1
    assert f"{victim}: cannot be decoded" in out


def test_check_bad_json(tmp_path, capsys):
    root = make_root(tmp_path)
    path = root / "val_25k_images_reasons.json"
    path.write_text('[{"file_name": "a.jpg", "reason": [0, 1,]}]')
    code, out, err = run(capsys, "check", "--root", str(root))
    assert code == 1
    assert f"{path}: not valid JSON" in err and "line 1, column" in err
    assert "train: 4 samples" in out  # the other splits are still checked


@pytest.mark.parametrize(
    ("bad", "expect"),
    [
        (Rec("bad.jpg", [1, 0, 0, 0, 0, 0]), r"category has 6 values"),
        (Rec("bad.jpg", actions("stop"), [0] * 22), r"reason has 22 values"),
        (Rec("bad.jpg", [1, 0, -1, 0]), r"category\[2\] is -1, expected 0 or 1"),
        (Rec("bad.jpg", actions("stop"), reasons()[:-1] + [0.5]), r"reason\[20\] is 0.5, expected 0 or 1"),
    ],
)
def test_check_bad_vectors_name_file_and_record(tmp_path, capsys, bad, expect):
    root = make_root(tmp_path, {"train": [Rec("ok.jpg"), bad]})
    code, out, err = run(capsys, "check", "--root", str(root))
    assert code == 1
    pattern = r"train_25k_images_(actions|reasons)\.json: (images\[\d\] \(id \d+, bad\.jpg\)|\[\d\] \(bad\.jpg\))"
    assert __import__("re").search(pattern + r".*: " + expect, err), err
    assert "dropped 1: bad label 1" in out


def test_check_mismatched_label_files(tmp_path, capsys):
    root = make_root(tmp_path, {"train": [Rec("a.jpg"), Rec("b.jpg")]})
    path = root / "train_25k_images_reasons.json"
    path.write_text(json.dumps([{"file_name": "a.jpg", "reason": reasons()}]))
    code, out, err = run(capsys, "check", "--root", str(root))
    assert code == 1
    assert "no record for b.jpg in train_25k_images_reasons.json" in out
    assert "train_25k_images_actions.json: images[" in err and "b.jpg" in err


def test_check_duplicate_names(tmp_path, capsys):
    root = make_root(tmp_path, {"train": [Rec("a.jpg"), Rec("b.jpg")]})
    path = root / "train_25k_images_actions.json"
    data = json.loads(path.read_text())
    data["images"].append({"file_name": "a.jpg", "id": 999})
    data["annotations"].append({"id": 999, "category": actions("stop")})
    path.write_text(json.dumps(data))
    code, out, err = run(capsys, "check", "--root", str(root))
    assert code == 1
    assert "images[2] (id 999, a.jpg) / annotations[2]: duplicate file name a.jpg" in err


def test_check_missing_image_warns_and_strict_fails(tmp_path, capsys):
    root = make_root(tmp_path, {"train": [Rec("a.jpg"), Rec("b.jpg")]})
    (root / "data" / "b.jpg").unlink()
    code, out, _ = run(capsys, "check", "--root", str(root))
    assert code == 0
    assert "dropped 1: missing image 1" in out and "warning: " in out and "b.jpg" in out
    code, out, err = run(capsys, "check", "--root", str(root), "--strict")
    assert code == 1
    assert str(root / "data" / "b.jpg") in err


def test_check_size_warnings(tmp_path, capsys):
    recs = [Rec(f"{i}.jpg") for i in range(3)]
    root = make_root(tmp_path, {"train": recs})
    write_jpeg(root / "data" / "2.jpg", height=H + 8, width=W)
    code, out, _ = run(capsys, "check", "--root", str(root))
    assert code == 0
    assert f"is {W}x{H + 8} but train_25k_images_actions.json records {W}x{H}" in out
    assert f"is {W}x{H + 8}, most images of the train split are {W}x{H}" in out
    assert "OK: 0 errors, 2 warnings" in out


def test_check_empty_split_and_cross_split_leak(tmp_path, capsys):
    root = make_root(tmp_path, {"train": [Rec("a.jpg"), Rec("b.jpg")], "val": [Rec("a.jpg", actions(confuse=1))]})
    report = check(root, progress=False, keep_confused=True)
    assert report.ok and "a.jpg is in both the train and the val split" in report.to_text()
    report = check(root, progress=False)
    assert not report.ok
    assert "the val split has no usable samples" in report.first_error()


@pytest.mark.parametrize("kind", ["missing", "empty", "file"])
def test_check_broken_root_one_line(tmp_path, capsys, kind):
    root = tmp_path / "root"
    if kind == "empty":
        root.mkdir()
    elif kind == "file":
        root.write_text("x")
    code, out, err = run(capsys, "check", "--root", str(root))
    assert code == 1 and out == ""
    assert err.count("\n") == 1 and str(root) in err
    assert "oia data check" in err and "oia data synth" in err


def test_usage_error_returns_2(capsys):
    code, _, err = run(capsys, "check")
    assert code == 2 and "--root" in err
    assert run(capsys, "frobnicate")[0] == 2


def test_jpeg_header_size_matches_decode(tmp_path):
    path = write_jpeg(tmp_path / "x.jpg", height=37, width=53)
    assert jpeg_size(path.read_bytes()) == (37, 53)
    assert probe_image(path) == probe_image(path, decode=False) == ((37, 53), None)
    png = tmp_path / "y.jpg"  # a PNG under a JPEG name still gets its size by decoding
    png.write_bytes(cv2.imencode(".png", np.zeros((5, 7, 3), np.uint8))[1].tobytes())
    assert probe_image(png) == ((5, 7), None)


def _stats_root(tmp_path):
    recs = {
        "train": [
            Rec("t0.jpg", actions("forward"), reasons("f_road_clear", "no_l_lane")),
            Rec("t1.jpg", actions("stop", "left", confuse=0), reasons("s_traffic_light", "l_on_turn_lane")),
            Rec("t2.jpg", actions(), reasons()),
            Rec("t3.jpg", actions("forward", confuse=1), reasons("f_road_clear")),  # dropped: confuse
        ],
        "test": [Rec("s0.jpg", actions("forward", "right"), reasons("f_road_clear", "r_on_turn_lane", "no_l_lane"))],
    }
    return make_root(tmp_path, recs)


def test_stats_json_exact_counts(tmp_path, capsys):
    code, out, _ = run(capsys, "stats", "--root", str(_stats_root(tmp_path)), "--json")
    assert code == 0
    got = json.loads(out)
    zero_a, zero_e = dict.fromkeys(ACTION_KEYS, 0), dict.fromkeys(EXPLANATION_KEYS, 0)
    train = {
        "samples": 3,
        "actions": {**zero_a, "forward": 1, "stop": 1, "left": 1},
        "explanations": {**zero_e, "f_road_clear": 1, "no_l_lane": 1, "s_traffic_light": 1, "l_on_turn_lane": 1},
        "no_action": 1,
        "action_cardinality": 1.0,
        "explanation_cardinality": 4 / 3,
    }
    test = {
        "samples": 1,
        "actions": {**zero_a, "forward": 1, "right": 1},
        "explanations": {**zero_e, "f_road_clear": 1, "r_on_turn_lane": 1, "no_l_lane": 1},
        "no_action": 0,
        "action_cardinality": 2.0,
        "explanation_cardinality": 3.0,
    }
    overall = {
        "samples": 4,
        "actions": {**zero_a, "forward": 2, "stop": 1, "left": 1, "right": 1},
        "explanations": {
            **zero_e,
            "f_road_clear": 2,
            "no_l_lane": 2,
            "s_traffic_light": 1,
            "l_on_turn_lane": 1,
            "r_on_turn_lane": 1,
        },
        "no_action": 1,
        "action_cardinality": 5 / 4,
        "explanation_cardinality": 7 / 4,
    }
    assert got == {"splits": {"train": train, "test": test}, "overall": overall}
    assert list(got["overall"]["explanations"]) == list(EXPLANATION_KEYS)  # index order


def test_stats_text_table(tmp_path, capsys):
    code, out, _ = run(capsys, "stats", "--root", str(_stats_root(tmp_path)))
    assert code == 0
    lines = out.splitlines()
    row = next(line for line in lines if " no_l_lane " in line)
    index = EXPLANATION_KEYS.index("no_l_lane")
    assert row.split() == [str(index), "no_l_lane", "1", "1", "2"]
    assert "(train: dropped confuse 1)" in out
    samples = next(line for line in lines if line.startswith("samples"))
    assert samples.split() == ["samples", "3", "1", "4"]


def test_stats_bad_json_one_line(tmp_path, capsys):
    root = _stats_root(tmp_path)
    (root / "test_25k_images_actions.json").write_text("{")
    code, out, err = run(capsys, "stats", "--root", str(root), "--json")
    assert code == 1 and out == ""
    assert err.count("\n") == 1 and "test_25k_images_actions.json: not valid JSON" in err


def test_synth_passes_only_given_options(tmp_path, capsys, monkeypatch):
    calls = []
    fake = types.ModuleType("oia_lightning.data.synthetic")
    fake.generate = lambda out, **kwargs: calls.append((out, kwargs))
    monkeypatch.setitem(sys.modules, "oia_lightning.data.synthetic", fake)
    code, out, _ = run(capsys, "synth", "--out", str(tmp_path), "--train", "3", "--height", "32", "--seed", "7")
    assert code == 0
    assert calls == [(str(tmp_path), {"train": 3, "height": 32, "seed": 7})]
    assert f"oia data check --root {tmp_path}" in out


def test_synth_failure_is_one_line(tmp_path, capsys, monkeypatch):
    fake = types.ModuleType("oia_lightning.data.synthetic")

    def generate(out, **kwargs):
        raise ValueError("height must be positive")

    fake.generate = generate
    monkeypatch.setitem(sys.modules, "oia_lightning.data.synthetic", fake)
    code, _, err = run(capsys, "synth", "--out", str(tmp_path), "--height", "-1")
    assert code == 1 and err == "oia data synth: height must be positive\n"


def test_check_release_requires_every_split_names_size_differences_and_missing_images(tmp_path, capsys):
    from fixtures_oia import default_recs

    root = make_root(tmp_path / "a", {s: default_recs(s) for s in ("train", "val")})  # no test split
    code, out, err = run(capsys, "check", "--root", str(root), "--release")
    assert code == 1 and "test_25k_images_actions.json" in out + err
    assert "the train split has 4 records, the release 16082" in out  # named, a warning
    code, out, _ = run(capsys, "check", "--root", str(root))
    assert code == 0  # without --release a folder of some splits is fine

    full = make_root(tmp_path / "b")
    (full / "data" / default_recs("val")[0].name).unlink()  # 1 of 4: far above the release's share
    code, out, err = run(capsys, "check", "--root", str(full), "--release", "--quick")
    assert code == 1 and "1 of the val split's 4 images are missing (25.0%" in out
    assert default_recs("val")[0].name in out  # which, named
    assert run(capsys, "check", "--root", str(full), "--quick")[0] == 0  # a warning only, as before
