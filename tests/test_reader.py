"""The BDD-OIA reader against hand-made files in the released formats, one quirk per test."""

from __future__ import annotations

import json

import pytest
from fixtures_oia import Rec, actions, make_root, reasons, write_jpeg, write_release

from oia_lightning.data import bdd_oia
from oia_lightning.data.bdd_oia import (
    DROP_BAD_LABEL,
    DROP_CONFUSE,
    DROP_DUPLICATE,
    DROP_MISSING_IMAGE,
    DROP_NO_ACTIONS,
    DROP_NO_EXPLANATION,
    DatasetError,
    available_splits,
    find_label_files,
    image_dir,
    read_split,
)
from oia_lightning.labels import NUM_ACTIONS, NUM_EXPLANATIONS


def _by_name(data):
    return {s.file_name: s for s in data.samples}


def test_joins_by_id_and_file_name_with_4_and_5_bit_categories(tmp_path):
    recs = [
        Rec("a.jpg", actions("forward"), reasons("f_road_clear")),
        Rec("b.jpg", actions("stop", "left", confuse=0), reasons("s_obstacle_car", "l_on_turn_lane")),
        Rec("c.jpg", actions("right", confuse=0), reasons("r_traffic_light_allows")),
        Rec("d.jpg", actions("forward", "right"), reasons("no_l_lane", "f_follow_traffic")),
    ]
    root = make_root(tmp_path, {"train": recs})
    # The fixture writes images, annotations and reasons each in its own order.
    files = json.loads((root / "train_25k_images_actions.json").read_text())
    assert [i["id"] for i in files["images"]] != [a["id"] for a in files["annotations"]]

    data = read_split(root, "train")
    got = _by_name(data)
    assert sorted(got) == ["a.jpg", "b.jpg", "c.jpg", "d.jpg"]
    for r in recs:
        s = got[r.name]
        assert s.actions == tuple(r.category[:NUM_ACTIONS])
        assert s.explanations == tuple(r.reason)
        assert len(s.explanations) == NUM_EXPLANATIONS
        assert s.image_path == root / "data" / r.name
        assert (s.height, s.width) == (r.height, r.width)
        assert not s.confuse
    assert data.dropped == {}
    assert data.problems == []
    assert data.label_files == [root / "train_25k_images_actions.json", root / "train_25k_images_reasons.json"]


def test_annotation_is_joined_by_id_not_by_position(tmp_path):
    (tmp_path / "data").mkdir()
    for name in ("x.jpg", "y.jpg"):
        write_jpeg(tmp_path / "data" / name)
    actions_json = {
        "images": [{"file_name": "x.jpg", "id": 5}, {"file_name": "y.jpg", "id": 2}],
        "annotations": [{"id": 2, "category": actions("stop")}, {"id": 5, "category": actions("left")}],
    }
    (tmp_path / "train_25k_images_actions.json").write_text(json.dumps(actions_json))
    (tmp_path / "train_25k_images_reasons.json").write_text(
        json.dumps([{"file_name": n, "reason": reasons()} for n in ("y.jpg", "x.jpg")])
    )
    got = _by_name(read_split(tmp_path, "train"))
    assert got["x.jpg"].actions == tuple(actions("left"))
    assert got["y.jpg"].actions == tuple(actions("stop"))
    assert got["x.jpg"].width is None  # not recorded in this file


def test_label_files_inside_data_folder(tmp_path):
    root = make_root(tmp_path, labels_in_data=True)
    assert available_splits(root) == ["train", "val", "test"]
    files = find_label_files(root, "val")
    assert files.actions == root / "data" / "val_25k_images_actions.json"
    assert image_dir(root) == root / "data"
    assert len(read_split(root, "val").samples) == 4


def test_images_next_to_labels_without_data_folder(tmp_path):
    recs = [Rec("a.jpg")]
    write_release(tmp_path, "test", recs)
    write_jpeg(tmp_path / "a.jpg")
    assert image_dir(tmp_path) == tmp_path
    assert [s.image_path for s in read_split(tmp_path, "test").samples] == [tmp_path / "a.jpg"]


def test_gt_4a_21r_variant_keyed_by_stem(tmp_path):
    recs = [
        Rec("00067cfb-e535423e.jpg", actions("stop"), reasons("s_traffic_light")),
        Rec("0a0a0a0a-11111111.jpg", actions("left", confuse=1), reasons("l_front_car_turning")),
    ]
    root = make_root(tmp_path, {"train": recs}, gt=True)
    data = read_split(root, "train")
    assert find_label_files(root, "train").gt == root / "gt_4a_21r_train.json"
    assert [s.file_name for s in data.samples] == ["00067cfb-e535423e.jpg"]
    assert data.samples[0].actions == tuple(actions("stop"))
    assert data.samples[0].explanations == tuple(reasons("s_traffic_light"))
    assert data.dropped == {DROP_CONFUSE: ["0a0a0a0a-11111111.jpg"]}


def test_confuse_dropped_by_default_and_kept_on_request(tmp_path):
    recs = [Rec("a.jpg", actions("forward", confuse=1)), Rec("b.jpg", actions("forward", confuse=0))]
    root = make_root(tmp_path, {"train": recs})
    data = read_split(root, "train")
    assert [s.file_name for s in data.samples] == ["b.jpg"]
    assert data.dropped == {DROP_CONFUSE: ["a.jpg"]}
    kept = _by_name(read_split(root, "train", keep_confused=True))
    assert kept["a.jpg"].confuse and kept["a.jpg"].actions == tuple(actions("forward"))
    assert not kept["b.jpg"].confuse


def test_all_zero_actions_are_kept(tmp_path):
    root = make_root(tmp_path, {"train": [Rec("a.jpg", actions(), reasons()), Rec("b.jpg", actions(confuse=0))]})
    got = _by_name(read_split(root, "train"))
    assert got["a.jpg"].actions == (0, 0, 0, 0)
    assert got["b.jpg"].actions == (0, 0, 0, 0)


def test_missing_image_skipped_and_counted_or_strict_error(tmp_path):
    root = make_root(tmp_path, {"train": [Rec("a.jpg"), Rec("gone.jpg")]})
    (root / "data" / "gone.jpg").unlink()
    data = read_split(root, "train")
    assert [s.file_name for s in data.samples] == ["a.jpg"]
    assert data.dropped == {DROP_MISSING_IMAGE: ["gone.jpg"]}
    assert [p.severity for p in data.problems] == ["warning"]
    with pytest.raises(DatasetError, match=r"gone\.jpg.*missing"):
        read_split(root, "train", strict=True)


def test_record_in_one_label_file_only(tmp_path):
    root = make_root(tmp_path, {"train": [Rec("a.jpg"), Rec("b.jpg"), Rec("c.jpg")]})
    reasons_path = root / "train_25k_images_reasons.json"
    rows = json.loads(reasons_path.read_text())
    rows = [r for r in rows if r["file_name"] != "b.jpg"] + [{"file_name": "z.jpg", "reason": reasons()}]
    reasons_path.write_text(json.dumps(rows))
    data = read_split(root, "train")
    assert [s.file_name for s in data.samples] == ["a.jpg", "c.jpg"]
    assert data.dropped == {DROP_NO_EXPLANATION: ["b.jpg"], DROP_NO_ACTIONS: ["z.jpg"]}
    messages = [str(p) for p in data.problems]
    assert any("train_25k_images_actions.json" in m and "b.jpg" in m for m in messages)
    assert any("train_25k_images_reasons.json" in m and "z.jpg" in m for m in messages)
    with pytest.raises(DatasetError, match=r"train_25k_images_actions\.json: images\[\d\] \(id \d+, b\.jpg\)"):
        read_split(root, "train", strict=True)


@pytest.mark.parametrize(
    ("category", "reason", "expect"),
    [
        ([1, 0, 0], reasons(), r"category has 3 values, expected 4 or 5"),
        ([1, 2, 0, 0], reasons(), r"category\[1\] is 2, expected 0 or 1"),
        (actions("stop"), [0] * 20, r"reason has 20 values, expected 21"),
        (actions("stop"), [0] * 20 + ["1"], r'reason\[20\] is "1", expected 0 or 1'),
    ],
)
def test_bad_vectors_dropped_or_strict_error(tmp_path, category, reason, expect):
    root = make_root(tmp_path, {"train": [Rec("ok.jpg"), Rec("bad.jpg", category, reason)]})
    data = read_split(root, "train")
    assert [s.file_name for s in data.samples] == ["ok.jpg"]
    assert data.dropped == {DROP_BAD_LABEL: ["bad.jpg"]}
    with pytest.raises(DatasetError, match=r"train_25k_images_\w+\.json: .*bad\.jpg.*: " + expect):
        read_split(root, "train", strict=True)


def test_duplicate_file_names(tmp_path):
    root = make_root(tmp_path, {"train": [Rec("a.jpg"), Rec("b.jpg")]})
    reasons_path = root / "train_25k_images_reasons.json"
    rows = json.loads(reasons_path.read_text())
    reasons_path.write_text(json.dumps(rows + [rows[0]]))
    data = read_split(root, "train")
    assert len(data.samples) == 2
    assert data.dropped == {DROP_DUPLICATE: [rows[0]["file_name"]]}
    assert "duplicate file name" in str(data.problems[0])
    with pytest.raises(DatasetError, match=r"reasons\.json: \[2\] \(\w\.jpg\): duplicate"):
        read_split(root, "train", strict=True)


def test_duplicate_stem_in_gt_file(tmp_path):
    root = make_root(tmp_path, {"train": [Rec("a.jpg")]}, gt=True)
    text = '{"a": {"actions": [1,0,0,0], "reason": %s}, "a": {"actions": [0,1,0,0], "reason": %s}}'
    (root / "gt_4a_21r_train.json").write_text(text % (reasons(), reasons()))
    data = read_split(root, "train")
    assert data.samples[0].actions == (1, 0, 0, 0)  # the first is kept
    assert data.dropped == {DROP_DUPLICATE: ["a.jpg"]}


@pytest.mark.parametrize("kind", ["missing", "empty"])
def test_missing_or_empty_root_is_one_sentence(tmp_path, kind):
    root = tmp_path / "nowhere"
    if kind == "empty":
        root.mkdir()
    with pytest.raises(DatasetError) as err:
        read_split(root, "train")
    message = str(err.value)
    assert "\n" not in message
    assert str(root) in message
    assert f"oia data check --root {root}" in message and f"oia data synth --out {root}" in message


def test_split_without_files_names_the_split(tmp_path):
    root = make_root(tmp_path, {"train": [Rec("a.jpg")]})
    with pytest.raises(DatasetError, match=r"for the val split in .*val_25k_images_actions\.json"):
        read_split(root, "val")


def test_lone_half_of_a_pair(tmp_path):
    root = make_root(tmp_path, {"train": [Rec("a.jpg")]})
    (root / "train_25k_images_reasons.json").unlink()
    assert available_splits(root) == ["train"]
    with pytest.raises(DatasetError, match=r"train_25k_images_actions\.json: found, but .*reasons\.json"):
        read_split(root, "train")


def test_malformed_json_names_file_and_position(tmp_path):
    root = make_root(tmp_path, {"train": [Rec("a.jpg")]})
    (root / "train_25k_images_actions.json").write_text('{"images": [\n  {"file_name": "a.jpg",, }]}')
    with pytest.raises(DatasetError, match=r"train_25k_images_actions\.json: not valid JSON: .*line 2, column"):
        read_split(root, "train")


def test_wrong_structure(tmp_path):
    root = make_root(tmp_path, {"train": [Rec("a.jpg")]})
    (root / "train_25k_images_actions.json").write_text("[]")
    with pytest.raises(DatasetError, match=r"actions\.json: expected a COCO-like object"):
        read_split(root, "train")


def test_reading_does_not_decode_images(tmp_path, monkeypatch):
    import cv2

    def refuse(*args, **kwargs):
        raise AssertionError("the reader decoded an image")

    monkeypatch.setattr(cv2, "imread", refuse)
    monkeypatch.setattr(cv2, "imdecode", refuse)
    root = make_root(tmp_path)
    assert len(read_split(root, "train").samples) == 4
    assert bdd_oia.list_image_names(root / "data") >= {s.file_name for s in read_split(root, "test").samples}
