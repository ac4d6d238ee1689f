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
    LabelFiles,
    Problem,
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
        ("1000", reasons(), r"category is str, expected a list of 4 or 5 zeros and ones"),
        ([True, False, False, False], reasons(), r"category\[0\] is true, expected 0 or 1"),  # JSON booleans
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
    gt = root / "gt_4a_21r_train.json"
    assert [str(p) for p in data.problems] == [f'{gt}: ["a"]: duplicate image name a (the first is kept)']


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


# --- Malformed records, one report each ----------------------------------------------------


def _write_actions(folder, images, annotations):
    path = folder / "train_25k_images_actions.json"
    path.write_text(json.dumps({"images": images, "annotations": annotations}))
    return path


def _write_reasons(folder, records):
    path = folder / "train_25k_images_reasons.json"
    path.write_text(json.dumps(records))
    return path


def _images(folder, *names):
    for name in names:
        write_jpeg(folder / "data" / name)


def _reports(data):
    return [(str(p), p.severity) for p in data.problems]


def test_malformed_records_of_the_actions_file_are_reported_one_by_one(tmp_path):
    _images(tmp_path, "a.jpg", "b.jpg", "c.jpg", "d.jpg", "e.jpg")
    images = [
        {"file_name": "a.jpg", "id": 1},
        "not a record",
        {"id": 3},  # no file name
        {"file_name": "x.jpg"},  # no id
        {"file_name": "b.jpg", "id": 2},  # its annotation has no category
        {"file_name": "c.jpg", "id": 4},  # no annotation at all
        {"file_name": "e.jpg", "id": 6},  # a category of 3 bits
        {"file_name": "d.jpg", "id": 5},  # fine, after all of them
    ]
    annotations = [
        {"id": 1, "category": actions("forward")},
        "not a record",
        {"id": 2},
        {"id": 1, "category": actions("stop")},  # a second annotation for image 1: the first counts
        {"id": 5, "category": actions("left")},
        {"id": 6, "category": [1, 0, 0]},
        {"id": 9, "category": actions("forward")},  # no image has id 9
    ]
    a = _write_actions(tmp_path, images, annotations)
    _write_reasons(tmp_path, [{"file_name": f"{n}.jpg", "reason": reasons()} for n in "abcde"])
    data = read_split(tmp_path, "train")
    assert _reports(data) == [
        (f"{a}: annotations[1]: expected an object with 'id' and 'category'", "error"),
        (f"{a}: annotations[2]: expected an object with 'id' and 'category'", "error"),
        (f"{a}: annotations[3] (id 1): duplicate id (first at annotations[0])", "error"),
        (f"{a}: images[1]: expected an object with 'file_name' and 'id'", "error"),
        (f"{a}: images[2]: expected an object with 'file_name' and 'id'", "error"),
        (f"{a}: images[3]: expected an object with 'file_name' and 'id'", "error"),
        (f"{a}: images[4] (id 2, b.jpg): no annotation with this id", "error"),
        (f"{a}: images[5] (id 4, c.jpg): no annotation with this id", "error"),
        (f"{a}: images[6] (id 6, e.jpg) / annotations[5]: category has 3 values, expected 4 or 5", "error"),
        (f"{a}: annotations[6] (id 9): no image with this id", "warning"),
    ]
    assert [(s.file_name, s.actions) for s in data.samples] == [("a.jpg", (1, 0, 0, 0)), ("d.jpg", (0, 0, 1, 0))]
    assert data.dropped == {DROP_BAD_LABEL: ["b.jpg", "c.jpg", "e.jpg"]}
    assert (data.split, data.image_dir, data.num_records) == ("train", tmp_path / "data", 5)


def test_annotation_image_id_is_the_join_key_when_present(tmp_path):
    # COCO-style: the annotation's own id is not the image's; image_id is.
    _images(tmp_path, "x.jpg", "y.jpg")
    _write_actions(
        tmp_path,
        [{"file_name": "x.jpg", "id": 3}, {"file_name": "y.jpg", "id": 7}],
        [{"id": 0, "image_id": 7, "category": actions("stop")}, {"id": 1, "image_id": 3, "category": actions("left")}],
    )
    _write_reasons(tmp_path, [{"file_name": n, "reason": reasons()} for n in ("x.jpg", "y.jpg")])
    got = _by_name(read_split(tmp_path, "train"))
    assert got["x.jpg"].actions == tuple(actions("left"))
    assert got["y.jpg"].actions == tuple(actions("stop"))


def test_malformed_records_of_the_reasons_file_are_reported_one_by_one(tmp_path):
    _images(tmp_path, "a.jpg", "b.jpg", "c.jpg")
    _write_actions(
        tmp_path,
        [{"file_name": n, "id": i} for i, n in enumerate(("a.jpg", "b.jpg", "c.jpg"))],
        [{"id": i, "category": actions("forward")} for i in range(3)],
    )
    r = _write_reasons(
        tmp_path,
        [
            {"file_name": "a.jpg", "reason": reasons()},
            "not a record",
            {"file_name": "b.jpg"},  # no reason
            {"reason": reasons()},  # no file name
            {"file_name": "r.jpg", "reason": reasons()},  # no such image in the actions file
            {"file_name": "c.jpg", "reason": reasons("f_road_clear")},  # fine, after all of them
        ],
    )
    data = read_split(tmp_path, "train")
    a = tmp_path / "train_25k_images_actions.json"
    assert _reports(data) == [
        (f"{r}: [1]: expected an object with 'file_name' and 'reason'", "error"),
        (f"{r}: [2]: expected an object with 'file_name' and 'reason'", "error"),
        (f"{r}: [3]: expected an object with 'file_name' and 'reason'", "error"),
        (f"{a}: images[1] (id 1, b.jpg) / annotations[1]: no record for b.jpg in {r.name}", "error"),
        (f"{r}: [4] (r.jpg): no record for r.jpg in {a.name}", "error"),
    ]
    assert [s.file_name for s in data.samples] == ["a.jpg", "c.jpg"]
    assert data.dropped == {DROP_NO_EXPLANATION: ["b.jpg"], DROP_NO_ACTIONS: ["r.jpg"]}
    with pytest.raises(DatasetError) as err:
        read_split(tmp_path, "train", strict=True)
    assert str(err.value) == f"{data.problems[0]} (and 4 more problems)."


def test_duplicates_name_the_first_record(tmp_path):
    _images(tmp_path, "a.jpg", "b.jpg")
    _write_actions(
        tmp_path,
        [{"file_name": "a.jpg", "id": 0}, {"file_name": "b.jpg", "id": 1}],
        [{"id": 0, "category": actions("forward")}, {"id": 1, "category": actions("stop")}],
    )
    r = _write_reasons(
        tmp_path,
        [
            {"file_name": "a.jpg", "reason": [0] * 20},  # unusable
            {"file_name": "a.jpg", "reason": reasons()},
            {"file_name": "b.jpg", "reason": reasons("s_obstacle_car")},
            {"file_name": "b.jpg", "reason": reasons()},
        ],
    )
    data = read_split(tmp_path, "train")
    assert [str(p) for p in data.problems] == [
        f"{r}: [0] (a.jpg): reason has 20 values, expected 21",
        f"{r}: [1] (a.jpg): duplicate file name a.jpg (first at an earlier record)",
        f"{r}: [3] (b.jpg): duplicate file name b.jpg (first at [2] (b.jpg))",
    ]
    assert [(s.file_name, s.explanations) for s in data.samples] == [("b.jpg", tuple(reasons("s_obstacle_car")))]
    assert data.dropped == {DROP_BAD_LABEL: ["a.jpg"], DROP_DUPLICATE: ["a.jpg", "b.jpg"]}


def test_gt_variant_keys_records_and_malformed_entries(tmp_path):
    ok = {"actions": actions("forward"), "reason": reasons()}
    gt = {
        "a": ok,  # a stem: the image is a.jpg
        "b.jpg": {"actions": actions("stop"), "reason": reasons()},  # already a file name
        "C.JPEG": ok,
        "d": {"actions": actions("left"), "reasons": reasons("l_on_turn_lane")},  # spelt "reasons"
        "e": "not a record",
        "f": {"reason": reasons()},  # no actions
        "g": {"actions": actions("forward")},  # no reason
        "h": {"actions": [1, 0, 0], "reason": reasons()},
        "i": {"actions": actions("forward"), "reason": reasons()[:20]},
        "a.jpg": {"actions": actions("stop"), "reason": reasons()},  # a.jpg again, by its file name
        "z": {"actions": actions("right"), "reason": reasons()},  # fine, after all of them
    }
    path = tmp_path / "gt_4a_21r_train.json"
    path.write_text(json.dumps(gt))
    _images(tmp_path, "a.jpg", "b.jpg", "C.JPEG", "d.jpg", "z.jpg")
    data = read_split(tmp_path, "train")
    assert [str(p) for p in data.problems] == [
        f"{path}: [\"e\"]: expected an object with 'actions' and 'reason'",
        f"{path}: [\"f\"]: expected an object with 'actions' and 'reason'",
        f"{path}: [\"g\"]: expected an object with 'actions' and 'reason'",
        f'{path}: ["h"]: actions has 3 values, expected 4 or 5',
        f'{path}: ["i"]: reason has 20 values, expected 21',
        f'{path}: ["a.jpg"]: duplicate file name a.jpg (first at ["a"])',
    ]
    got = _by_name(data)
    assert sorted(got) == ["C.JPEG", "a.jpg", "b.jpg", "d.jpg", "z.jpg"]
    assert got["a.jpg"].actions == tuple(actions("forward"))  # the first record of a.jpg
    assert got["d.jpg"].explanations == tuple(reasons("l_on_turn_lane"))
    assert data.dropped == {DROP_BAD_LABEL: ["e.jpg", "f.jpg", "g.jpg", "h.jpg", "i.jpg"], DROP_DUPLICATE: ["a.jpg"]}
    assert data.label_files == [path]


def test_image_sizes_are_kept_only_when_positive_integers(tmp_path):
    widths = [1280, 0, "1280", True, -5, 1]
    names = [f"w{i}.jpg" for i in range(len(widths))]
    _images(tmp_path, *names)
    _write_actions(
        tmp_path,
        [{"file_name": n, "id": i, "width": w, "height": 720} for i, (n, w) in enumerate(zip(names, widths))],
        [{"id": i, "category": actions("forward")} for i in range(len(names))],
    )
    _write_reasons(tmp_path, [{"file_name": n, "reason": reasons()} for n in names])
    got = _by_name(read_split(tmp_path, "train"))
    assert [got[n].width for n in names] == [1280, None, None, None, None, 1]
    assert all(got[n].height == 720 for n in names)


@pytest.mark.parametrize("missing", [1, 2, 3])
def test_strict_error_counts_the_other_problems(tmp_path, missing):
    recs = [Rec(f"{i}.jpg") for i in range(4)]
    root = make_root(tmp_path, {"train": recs})
    for r in recs[:missing]:
        (root / "data" / r.name).unlink()
    data = read_split(root, "train")
    a = root / "train_25k_images_actions.json"
    assert data.problems == [
        Problem(root / "data" / r.name, "", f"image listed in {a.name} is missing", "warning") for r in recs[:missing]
    ]
    with pytest.raises(DatasetError) as err:
        read_split(root, "train", strict=True)
    more = {1: "", 2: " (and 1 more problems)", 3: " (and 2 more problems)"}[missing]
    assert str(err.value) == f"{root / 'data' / '0.jpg'}: image listed in {a.name} is missing{more}."


# --- Files that cannot be used, one sentence each ------------------------------------------


def _hint(root):
    return f"Run `oia data check --root {root}` for details, or `oia data synth --out {root}` to make synthetic scenes."


def test_root_that_is_a_file_or_missing(tmp_path):
    a_file = tmp_path / "labels.json"
    a_file.write_text("{}")
    for root, what in ((a_file, "is not a folder"), (tmp_path / "nowhere", "does not exist")):
        with pytest.raises(DatasetError) as err:
            read_split(root, "train")
        expected = f"Dataset root {root} {what}: expected a folder holding BDD-OIA label files. {_hint(root)}"
        assert str(err.value) == expected


def test_no_label_files_messages_name_the_expected_files(tmp_path):
    with pytest.raises(DatasetError) as err:
        read_split(tmp_path, "train")
    assert str(err.value) == (
        f"No BDD-OIA label files in {tmp_path}: expected train_25k_images_actions.json and "
        "train_25k_images_reasons.json (or gt_4a_21r_train.json), and the same for val and test, "
        f"at the root or in data/. {_hint(tmp_path)}"
    )
    root = make_root(tmp_path / "one", {"train": [Rec("a.jpg")]})
    with pytest.raises(DatasetError) as err:
        read_split(root, "val")
    assert str(err.value) == (
        f"No BDD-OIA label files for the val split in {root}: expected val_25k_images_actions.json and "
        f"val_25k_images_reasons.json (or gt_4a_21r_val.json) at the root or in data/. {_hint(root)}"
    )


@pytest.mark.parametrize(("kept", "partner"), [("actions", "reasons"), ("reasons", "actions")])
def test_lone_half_names_its_partner(tmp_path, kept, partner):
    root = make_root(tmp_path, {"test": [Rec("a.jpg")]})
    (root / f"test_25k_images_{partner}.json").unlink()
    with pytest.raises(DatasetError) as err:
        read_split(root, "test")
    found = root / f"test_25k_images_{kept}.json"
    assert str(err.value) == f"{found}: found, but its partner test_25k_images_{partner}.json is not next to it."


def test_unknown_split(tmp_path):
    with pytest.raises(DatasetError) as err:
        read_split(make_root(tmp_path), "dev")
    assert str(err.value) == "Unknown split 'dev': expected one of train, val, test, sealed, test_edits, sealed_edits."


def test_label_files_of_each_format(tmp_path):
    root = make_root(tmp_path / "pair")
    assert find_label_files(root, "val") == LabelFiles(
        "val", actions=root / "val_25k_images_actions.json", reasons=root / "val_25k_images_reasons.json"
    )
    root = make_root(tmp_path / "gt", gt=True)
    assert find_label_files(root, "test") == LabelFiles("test", gt=root / "gt_4a_21r_test.json")


def test_unreadable_files_name_the_file(tmp_path):
    root = make_root(tmp_path, {"train": [Rec("a.jpg")]})
    a = root / "train_25k_images_actions.json"
    a.write_bytes(b'{"images": ["\xe9"]}')  # latin-1, not UTF-8
    with pytest.raises(DatasetError) as err:
        read_split(root, "train")
    assert str(err.value) == f"{a}: not valid JSON: not UTF-8 text."
    with pytest.raises(DatasetError) as err:
        bdd_oia.load_json(tmp_path)  # a folder
    assert str(err.value) == f"{tmp_path}: cannot be read: Is a directory."


def test_wrong_structure_of_the_reasons_and_gt_files(tmp_path):
    root = make_root(tmp_path / "pair", {"train": [Rec("a.jpg")]})
    r = root / "train_25k_images_reasons.json"
    r.write_text("{}")
    with pytest.raises(DatasetError) as err:
        read_split(root, "train")
    assert str(err.value) == f"{r}: expected a list of {{'file_name', 'reason'}} records."
    root = make_root(tmp_path / "gt", {"train": [Rec("a.jpg")]}, gt=True)
    (root / "gt_4a_21r_train.json").write_text("[]")
    with pytest.raises(DatasetError) as err:
        read_split(root, "train")
    assert str(err.value) == f"{root / 'gt_4a_21r_train.json'}: expected an object keyed by image name."
