"""The synthetic scenes: the released file formats, determinism, label rules, boxes."""

from __future__ import annotations

import json
import re
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from oia_lightning.data import synthetic as syn
from oia_lightning.data.counterfactuals import edits_path
from oia_lightning.data.synthetic import Agent, Light, Road, Scene, SideLane, Sign, labels_for
from oia_lightning.labels import (
    ACTION_KEYS,
    DETECTION_CLASSES,
    EXPLANATION_KEYS,
    NUM_ACTIONS,
    NUM_EXPLANATIONS,
    Group,
    explanation_indices,
)

SIZES = {"train": 10, "val": 4, "test": 5, "sealed": 3}  # train > ALL_ZERO_INDEX
H, W = 72, 128
NAME = re.compile(r"^[0-9a-f]{8}-[0-9a-f]{8}\.jpg$")
EDITED_NAME = re.compile(r"^[0-9a-f]{8}-[0-9a-f]{8}-(remove_cause|switch_light|move_front_car|remove_bystander)\.jpg$")


@pytest.fixture(scope="module")
def root(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("synthetic")
    syn.generate(out, **SIZES, height=H, width=W, seed=3, progress=False)
    return out


def _load(path: Path):
    return json.loads(path.read_text(encoding="utf-8"))


def keys(scene: Scene) -> tuple[set[str], set[str]]:
    """(actions, explanations) of a scene as sets of keys."""
    actions, explanations = labels_for(scene)
    return (
        {k for k, v in zip(ACTION_KEYS, actions, strict=True) if v},
        {k for k, v in zip(EXPLANATION_KEYS, explanations, strict=True) if v},
    )


# --- Files ------------------------------------------------------------------------------


def test_layout_and_json_formats(root):
    names = sorted(p.name for p in (root / "data").iterdir())
    originals = [n for n in names if NAME.match(n)]
    listed = [e["name"] for split in ("test_edits", "sealed_edits") for e in _load(edits_path(root, split))]
    assert len(originals) == sum(SIZES.values()) and sorted(set(names) - set(originals)) == sorted(listed)
    assert listed and all(EDITED_NAME.match(n) for n in listed)
    assert (root / "README.md").is_file() and "labels/det_20/det_" in (root / "README.md").read_text()
    seen = set()
    for split_no, (split, n) in enumerate(SIZES.items()):  # noqa: B007 (split_no: read after the loop)
        actions = _load(root / f"{split}_25k_images_actions.json")
        reasons = _load(root / f"{split}_25k_images_reasons.json")
        images, annotations = actions["images"], actions["annotations"]
        assert len(images) == len(annotations) == len(reasons) == n
        assert all(img.keys() == {"file_name", "id", "width", "height"} for img in images)
        assert all((img["width"], img["height"]) == (W, H) for img in images)
        by_id = {a["id"]: a["category"] for a in annotations}
        assert set(by_id) == {img["id"] for img in images}
        assert [a["id"] for a in annotations] != [img["id"] for img in images]  # shuffled: join by id
        assert [r["file_name"] for r in reasons] != [img["file_name"] for img in images]
        by_name = {r["file_name"]: r["reason"] for r in reasons}
        assert set(by_name) == {img["file_name"] for img in images}
        names_here = {img["file_name"] for img in images}
        assert not names_here & seen  # one flat folder: names unique across splits
        seen |= names_here
        for i, img in enumerate(images):
            category, reason = by_id[img["id"]], by_name[img["file_name"]]
            assert len(category) == NUM_ACTIONS + 1 and set(category) <= {0, 1}
            assert len(reason) == NUM_EXPLANATIONS and set(reason) <= {0, 1}
            # The labels are those of the scene drawn for (seed, split, index).
            image = syn.sample_image(3, split, i)
            assert image.file_name == img["file_name"]
            expected_actions, expected_reasons = labels_for(image.scene)
            if split == "train" and i == syn.ALL_ZERO_INDEX:
                assert category == [0] * (NUM_ACTIONS + 1)
            else:
                assert category == [*expected_actions, int(image.confuse)]
            assert reason == list(expected_reasons)
    assert split_no == 3


def test_reader_round_trip(root):
    bdd_oia = pytest.importorskip("oia_lightning.data.bdd_oia")
    for split, n in SIZES.items():
        data = bdd_oia.read_split(root, split)
        assert not data.errors
        actions = _load(root / f"{split}_25k_images_actions.json")
        category = {
            img["file_name"]: ann["category"]
            for img in actions["images"]
            for ann in actions["annotations"]
            if ann["id"] == img["id"]
        }
        confused = {name for name, c in category.items() if c[NUM_ACTIONS]}
        assert len(data.samples) + len(confused) == n
        assert set(data.dropped.get("confuse", [])) == confused
        reasons = {r["file_name"]: r["reason"] for r in _load(root / f"{split}_25k_images_reasons.json")}
        for sample in data.samples:
            assert sample.image_path.is_file()
            assert list(sample.actions) == category[sample.file_name][:NUM_ACTIONS]
            assert list(sample.explanations) == reasons[sample.file_name]
            assert (sample.width, sample.height) == (W, H)


def test_detection_labels(root):
    allowed_attributes = {"occluded", "truncated", "trafficLightColor"}
    for split in SIZES:
        path = syn.detection_labels_path(root, split)
        assert path == root / "labels" / "det_20" / f"det_{split}.json"
        frames = _load(path)
        names = [img["file_name"] for img in _load(root / f"{split}_25k_images_actions.json")["images"]]
        assert [f["name"] for f in frames] == names
        for i, frame in enumerate(frames):
            image = syn.sample_image(3, split, i)
            _, boxes = syn.render(image.scene, H, W)
            assert len(frame["labels"]) == sum(b.category is not None for b in boxes)
            for label in frame["labels"]:
                assert label["category"] in DETECTION_CLASSES
                assert set(label["attributes"]) == allowed_attributes
                colour = label["attributes"]["trafficLightColor"]
                assert colour in ({"red", "green", "none"} if label["category"] == "traffic light" else {"none"})
                b = label["box2d"]
                assert 0 <= b["x1"] < b["x2"] <= W and 0 <= b["y1"] < b["y2"] <= H
        ids = [label["id"] for f in frames for label in f["labels"]]
        assert len(ids) == len(set(ids))


def test_summary_and_progress(tmp_path, capsys):
    summary = syn.generate(tmp_path, train=2, val=1, test=0, height=48, width=80, seed=0, progress=True)
    assert "synthetic scenes" in capsys.readouterr().err  # the tqdm bar
    assert summary["splits"]["train"]["images"] == 2 and summary["splits"]["test"]["images"] == 0
    assert Path(summary["splits"]["val"]["detections"]) == syn.detection_labels_path(tmp_path, "val")
    assert _load(tmp_path / "test_25k_images_reasons.json") == []


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_deterministic(tmp_path):
    args = dict(train=3, val=2, test=2, height=56, width=96, progress=False)
    syn.generate(tmp_path / "a", seed=5, **args)
    syn.generate(tmp_path / "b", seed=5, **args)
    syn.generate(tmp_path / "c", seed=6, **args)
    a, b, c = (_files(tmp_path / x) for x in "abc")
    assert a == b
    jpgs = lambda files: {k: v for k, v in files.items() if k.endswith(".jpg")}  # noqa: E731
    assert not set(jpgs(a)) & set(jpgs(c))  # other names ...
    assert sorted(jpgs(a).values()) != sorted(jpgs(c).values())  # ... and other pictures
    # An image depends on (seed, split, index) only, not on the sizes of the other splits.
    syn.generate(tmp_path / "d", seed=5, **{**args, "val": 0, "test": 5})
    d = _files(tmp_path / "d")
    assert d["train_25k_images_actions.json"] == a["train_25k_images_actions.json"]
    assert d["labels/det_20/det_train.json"] == a["labels/det_20/det_train.json"]


# --- Label rules on hand-built scenes ---------------------------------------------------

DASHED = SideLane("dashed")
SOLID = SideLane("solid")
BOTH_DASHED = Road(left=DASHED, right=DASHED)


def scene(road: Road = BOTH_DASHED, **kw) -> Scene:
    return Scene(road=road, **kw)


def test_red_light_means_stop():
    actions, reasons = keys(scene(lights=(Light("red"),)))
    assert "stop" in actions and "forward" not in actions
    assert "s_traffic_light" in reasons and not reasons & {"f_road_clear", "f_traffic_light_green"}


def test_green_light_on_a_clear_road_means_forward():
    actions, reasons = keys(scene(lights=(Light("green"),)))
    assert actions == {"forward", "left", "right"}
    assert reasons == {"f_road_clear", "f_traffic_light_green"}


def test_a_light_seen_edge_on_does_not_count():
    actions, reasons = keys(scene(lights=(Light("red", facing=False),)))
    assert "forward" in actions and "s_traffic_light" not in reasons


@pytest.mark.parametrize(
    ("agent", "key"),
    [
        (Agent("pedestrian", z=9.0), "s_obstacle_person"),
        (Agent("car", z=10.0), "s_obstacle_car"),
        (Agent("bus", z=14.0), "s_obstacle_car"),
        (Agent("bicycle", z=8.0), "s_obstacle_rider"),
        (Agent("motorcycle", z=12.0), "s_obstacle_rider"),
        (Agent("cones", z=9.0), "s_obstacle_other"),
        (Agent("barrier", z=11.0), "s_obstacle_other"),
    ],
)
def test_close_ahead_means_stop(agent, key):
    actions, reasons = keys(scene(agents=(agent,)))
    assert "stop" in actions and "forward" not in actions
    assert key in reasons and not reasons & {"f_road_clear", "f_follow_traffic"}


def test_far_car_ahead_means_follow_traffic():
    actions, reasons = keys(scene(agents=(Agent("car", z=30.0, colour=(200, 20, 20)),)))
    assert "forward" in actions and "stop" not in actions
    assert "f_follow_traffic" in reasons and "f_road_clear" not in reasons


@pytest.mark.parametrize(
    "agent",
    [
        Agent("pedestrian", "right_sidewalk", z=8.0),  # on the sidewalk, next to the ego lane
        Agent("pedestrian", "left_sidewalk", z=12.0),
        Agent("cones", "right_sidewalk", z=9.0),
        Agent("car", "right", z=30.0, colour=(200, 20, 20)),  # a red car in another lane, far
    ],
)
def test_distractors_leave_the_road_clear(agent):
    actions, reasons = keys(scene(agents=(agent,), signs=(Sign("speed", z=12.0), Sign("stop_back", z=12.0))))
    assert {"forward", "left", "right"} <= actions and "stop" not in actions
    assert reasons == {"f_road_clear"}


def test_stop_sign():
    assert "s_traffic_sign" in keys(scene(signs=(Sign("stop", z=15.0),)))[1]
    assert "forward" in keys(scene(signs=(Sign("stop", z=40.0),)))[0]  # too far to matter yet


def test_solid_left_line_forbids_left():
    actions, reasons = keys(scene(Road(left=SOLID, right=DASHED)))
    assert "left" not in actions and "right" in actions
    assert "no_l_solid_line" in reasons and not reasons & {"no_l_lane", "no_l_obstacle"}
    actions, reasons = keys(scene(Road(left=SideLane("double", "yellow", oncoming=True))))
    assert "left" not in actions and "no_l_solid_line" in reasons


def test_no_right_lane_forbids_right():
    actions, reasons = keys(scene(Road(left=DASHED, right=None)))
    assert "right" not in actions and "left" in actions
    assert "no_r_lane" in reasons and not reasons & {"no_r_solid_line", "no_r_obstacle"}


def test_close_car_in_the_left_lane_blocks_it():
    actions, reasons = keys(scene(agents=(Agent("car", "left", z=12.0),)))
    assert "left" not in actions and "no_l_obstacle" in reasons and "forward" in actions
    actions, reasons = keys(scene(Road(left=SOLID, right=DASHED), agents=(Agent("truck", "left", z=10.0),)))
    assert {"no_l_obstacle", "no_l_solid_line"} <= reasons  # several reasons may hold
    actions, _ = keys(scene(agents=(Agent("car", "left", z=30.0),)))
    assert "left" in actions  # far away: the lane is free near the ego car


def test_turn_lane_arrow_allows_the_turn():
    actions, reasons = keys(scene(Road(arrow="right")))
    assert "right" in actions and "left" not in actions
    assert "r_on_turn_lane" in reasons and "no_r_lane" not in reasons and "no_l_lane" in reasons
    assert "r_on_turn_lane" not in keys(scene(Road(arrow="straight")))[1]


def test_green_arrow_allows_the_turn():
    actions, reasons = keys(scene(Road(left=SOLID), lights=(Light("green", arrow="left"),)))
    assert {"forward", "left"} <= actions and "right" not in actions
    assert {"f_traffic_light_green", "l_traffic_light_allows"} <= reasons and "no_l_solid_line" not in reasons
    actions, reasons = keys(scene(Road(left=SOLID), lights=(Light("red", arrow="left"),)))
    assert "left" not in actions and "l_traffic_light_allows" not in reasons  # the arrow is not lit


def test_front_car_turning():
    actions, reasons = keys(scene(Road(), agents=(Agent("car", z=28.0, turning="left"),)))
    assert {"forward", "left"} <= actions and "right" not in actions
    assert {"f_follow_traffic", "l_front_car_turning"} <= reasons
    actions, reasons = keys(scene(Road(), agents=(Agent("car", z=10.0, turning="right"),)))
    assert {"stop", "right"} <= actions and {"s_obstacle_car", "r_front_car_turning"} <= reasons


def test_bad_scenes_are_refused():
    with pytest.raises(ValueError, match="left lane"):
        labels_for(scene(Road(), agents=(Agent("car", "left"),)))
    with pytest.raises(ValueError, match="unknown kind"):
        syn.render(scene(agents=(Agent("tram"),)), 48, 80)


# --- Labels of sampled scenes -----------------------------------------------------------


def _sampled(n: int, seed: int = 0) -> list[Scene]:
    return [syn.sample_scene(np.random.default_rng([seed, 99, i])) for i in range(n)]


def _group(group: Group) -> list[str]:
    return [EXPLANATION_KEYS[i] for i in explanation_indices(group)]


def test_invariants_of_sampled_scenes():
    for sc in _sampled(500):
        actions, reasons = keys(sc)
        assert ("forward" in actions) != ("stop" in actions)
        assert ("stop" in actions) == bool(reasons & set(_group(Group.STOP)))
        if "forward" in actions:
            assert reasons & {"f_road_clear", "f_follow_traffic"}
        else:
            assert not reasons & set(_group(Group.FORWARD))
        for action, can, cannot in (("left", Group.LEFT, Group.NOT_LEFT), ("right", Group.RIGHT, Group.NOT_RIGHT)):
            assert (action in actions) == (not reasons & set(_group(cannot)))
            if reasons & set(_group(can)):
                assert action in actions


def test_label_frequencies():
    actions = np.array([labels_for(sc)[0] for sc in _sampled(300)])
    rates = dict(zip(ACTION_KEYS, actions.mean(axis=0), strict=True))
    assert all(0.15 <= r <= 0.85 for r in rates.values()), rates
    assert 0.2 <= rates["left"] <= 0.5 and 0.2 <= rates["right"] <= 0.5, rates
    counts = Counter()
    for sc in _sampled(3000, seed=1):
        counts.update(k for k, v in zip(EXPLANATION_KEYS, labels_for(sc)[1], strict=True) if v)
    assert set(counts) == set(EXPLANATION_KEYS), set(EXPLANATION_KEYS) - set(counts)
    for key in ("s_obstacle_rider", "s_obstacle_other"):  # rare, but not too rare to learn
        assert 0.01 <= counts[key] / 3000 <= 0.08


# --- Drawing ----------------------------------------------------------------------------


def test_every_drawn_object_has_a_box_inside_the_image():
    for sc in _sampled(25, seed=2):
        img, boxes = syn.render(sc, 224, 384)
        assert img.shape == (224, 384, 3) and img.dtype == np.uint8
        by_source = {}
        for b in boxes:
            by_source.setdefault(b.source, []).append(b)
            assert 0 <= b.x1 < b.x2 <= 384 and 0 <= b.y1 < b.y2 <= 224
        expected = (
            {f"agent:{i}" for i in range(len(sc.agents))}
            | {f"sign:{i}" for i in range(len(sc.signs))}
            | {f"light:{i}" for i in range(len(sc.lights))}
        )
        assert set(by_source) == expected
        for i, agent in enumerate(sc.agents):
            categories = sorted(b.category or "" for b in by_source[f"agent:{i}"])
            if agent.kind in syn.RIDERS:
                assert categories == sorted(["rider", agent.kind])
            elif agent.kind in syn.OBSTACLES:
                assert categories == [""]  # BDD100K has no class for them
            else:
                assert categories == [agent.kind]
                assert agent.kind in DETECTION_CLASSES
        for i, light in enumerate(sc.lights):
            (b,) = by_source[f"light:{i}"]
            assert b.category == "traffic light"
            assert b.light_colour == (light.state if light.facing else "none")


def test_objects_that_matter_are_big_enough():
    """At 224x384 whatever decides a label is at least ~14 px on its shorter side."""
    smallest = {}
    for sc in _sampled(150, seed=4):
        _, boxes = syn.render(sc, 224, 384, noise=False)
        size = Counter()
        for b in boxes:
            size[b.source] = max(size[b.source], min(b.width, b.height))
        for i, agent in enumerate(sc.agents):
            if agent.region == syn.EGO or (agent.region in (syn.LEFT, syn.RIGHT) and agent.z <= syn.NEAR):
                smallest[agent.kind] = min(smallest.get(agent.kind, 1e9), size[f"agent:{i}"])
        for i, light in enumerate(sc.lights):
            if light.facing:
                smallest["light"] = min(smallest.get("light", 1e9), size[f"light:{i}"])
        for i, sign in enumerate(sc.signs):
            if sign.kind == "stop":
                smallest["stop"] = min(smallest.get("stop", 1e9), size[f"sign:{i}"])
    assert min(smallest.values()) >= 13, smallest


@pytest.mark.parametrize(
    "extra",
    [
        dict(agents=(Agent("car", z=10.0, colour=(120, 120, 120)),)),
        dict(agents=(Agent("pedestrian", z=9.0, offset=0.5),)),
        dict(agents=(Agent("bicycle", z=9.0, pose=0.8),)),
        dict(agents=(Agent("cones", z=9.0),)),
        dict(agents=(Agent("truck", "left", z=12.0),)),
        dict(lights=(Light("red", z=22.0),)),
        dict(signs=(Sign("stop", z=14.0),)),
    ],
)
def test_boxes_cover_what_was_drawn(extra):
    road = Road(left=DASHED, right=DASHED, asphalt=100)
    empty, _ = syn.render(scene(road, detail_seed=11), 224, 384)
    img, boxes = syn.render(scene(road, detail_seed=11, **extra), 224, 384)
    assert boxes
    for b in boxes:
        x1, y1, x2, y2 = (round(v) for v in (b.x1, b.y1, b.x2, b.y2))
        diff = np.abs(img[y1:y2, x1:x2].astype(int) - empty[y1:y2, x1:x2].astype(int)).max(axis=2)
        assert (diff > 20).mean() > 0.3, (b, (diff > 20).mean())


def test_geometry_is_resolution_independent():
    sc = _sampled(1, seed=5)[0]
    _, small = syn.render(sc, 224, 384, noise=False)
    _, large = syn.render(sc, 448, 768, noise=False)
    assert [b.source for b in small] == [b.source for b in large]
    for s, big in zip(small, large, strict=True):
        assert np.allclose([s.x1, s.y1, s.x2, s.y2], np.array([big.x1, big.y1, big.x2, big.y2]) / 2, atol=1.0)
    img, boxes = syn.render(sc, 720, 1280)
    assert img.shape == (720, 1280, 3) and len(boxes) == len(small)
