"""The synthetic scenes' cause side file: which objects and markings make each explanation true."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from oia_lightning.data import synthetic as syn
from oia_lightning.data.bdd_oia import DatasetError
from oia_lightning.data.causes import Cause, cause_entries, causes_path, read_causes
from oia_lightning.data.lanes import lane_labels_path
from oia_lightning.data.synthetic import Agent, Light, Road, Scene, SideLane, Sign, reasons_for
from oia_lightning.labels import EXPLANATION_KEYS, EXPLANATIONS, OBJECT_CAUSED, CausedBy

H, W = 224, 384


def frame_causes(scene: Scene) -> dict[str, Cause | None]:
    """``scene``'s cause entries as the writer makes them, read back as :func:`read_causes` does."""
    boxes = syn.render(scene, H, W, noise=False)[1]
    drawn = [
        (b.source, None if b.category is None else f"b{i}", b.category, (b.x1, b.y1, b.x2, b.y2))
        for i, b in enumerate(boxes)
    ]
    sources: list[str] = []
    lanes = syn.lane_markings(scene, H, W, sources=sources)
    marked = [
        (s, lane["id"], lane["category"], lane["poly2d"][0]["vertices"]) for s, lane in zip(sources, lanes, strict=True)
    ]
    return {
        key: None
        if e is None
        else Cause(
            tuple(tuple(o["box2d"].values()) for o in e["objects"]),
            tuple(o["id"] for o in e["objects"]),
            tuple(x["id"] for x in e["lanes"]),
            tuple(tuple(map(tuple, x["vertices"])) for x in e["lanes"]),
        )
        for key, e in cause_entries(reasons_for(scene), drawn, marked).items()
    }


def box_of(scene: Scene, source: str) -> list[tuple[float, ...]]:
    return [(b.x1, b.y1, b.x2, b.y2) for b in syn.render(scene, H, W, noise=False)[1] if b.source == source]


# --- Hand-built scenes -----------------------------------------------------------------------


def test_a_red_light_and_a_close_car_are_the_causes_of_stopping_not_the_far_red_car() -> None:
    scene = Scene(
        road=Road(left=SideLane(line="solid")),
        agents=(Agent("car", z=30.0, colour=(190, 28, 30)), Agent("car", z=10.0)),  # far red car, close grey one
        lights=(Light("red", x=-1.5, z=22.0), Light("red", x=1.5, z=22.0)),
    )
    causes = frame_causes(scene)
    assert set(causes) == {"s_obstacle_car", "s_traffic_light", "no_l_solid_line", "no_r_lane"}
    assert causes["s_obstacle_car"].boxes == tuple(box_of(scene, "agent:1"))  # the close one only
    assert causes["s_traffic_light"].boxes == tuple(box_of(scene, "light:0") + box_of(scene, "light:1"))
    assert len(causes["s_traffic_light"].boxes) == 2  # both red lights
    assert causes["s_traffic_light"].object_ids and all(i is not None for i in causes["s_traffic_light"].object_ids)
    line = causes["no_l_solid_line"]
    assert line.boxes == () and len(line.lane_ids) == 1  # the solid line, as a lane label, with its curve
    (u0, _), (u1, _) = line.lanes[0]
    assert min(u0, u1) < W / 2  # on the left of the frame
    assert causes["no_r_lane"] is None  # an absence: no single cause


def test_road_clear_and_turn_arrow_have_no_single_cause_and_a_turning_car_is_its_own() -> None:
    clear = frame_causes(Scene(road=Road(left=SideLane(), arrow="left")))
    assert clear["f_road_clear"] is None and clear["l_on_turn_lane"] is None
    turning = Scene(road=Road(right=SideLane(line="double")), agents=(Agent("car", z=25.0, turning="right"),))
    causes = frame_causes(turning)
    assert causes["r_front_car_turning"].boxes == tuple(box_of(turning, "agent:0"))
    assert causes["f_follow_traffic"].boxes == tuple(box_of(turning, "agent:0"))
    assert "no_r_solid_line" not in causes  # the turn ahead makes right possible


def test_a_rider_gives_both_boxes_an_obstacle_has_no_label_id_and_a_blocked_lane_its_blocker() -> None:
    scene = Scene(
        road=Road(left=SideLane(), right=SideLane()),
        agents=(Agent("bicycle", z=9.0), Agent("cones", region="left", z=8.0), Agent("car", region="right", z=40.0)),
        signs=(Sign("stop", z=12.0), Sign("speed", z=10.0)),
    )
    causes = frame_causes(scene)
    assert len(causes["s_obstacle_rider"].boxes) == 2  # the person and the bicycle
    assert causes["s_traffic_sign"].boxes == tuple(box_of(scene, "sign:0"))  # not the speed sign
    blocked = causes["no_l_obstacle"]
    assert blocked.boxes == tuple(box_of(scene, "agent:1")) and blocked.object_ids == (None,)  # cones: no class
    assert "no_r_obstacle" not in causes  # the car on the right is far


def test_every_scene_s_causes_are_exactly_its_explanations() -> None:
    for i in range(300):
        scene = syn.sample_image(0, "train", i).scene
        assert [k for k in EXPLANATION_KEYS if k in reasons_for(scene)] == [
            k for k, v in zip(EXPLANATION_KEYS, syn.labels_for(scene)[1], strict=True) if v
        ]


# --- The written file --------------------------------------------------------------------------


@pytest.fixture(scope="module")
def generated(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("synthetic_causes")
    syn.generate(out, train=12, val=2, test=2, height=H, width=W, seed=3, progress=False)
    return out


def test_the_file_lists_every_frame_and_matches_the_reasons_boxes_and_lanes(generated: Path) -> None:
    for split in ("train", "test"):
        causes = read_causes(causes_path(generated, split))
        reasons = {
            r["file_name"]: r["reason"]
            for r in json.loads((generated / f"{split}_25k_images_reasons.json").read_text())
        }
        assert set(causes) == set(reasons)
        boxes = {
            f["name"]: {lab["id"]: lab for lab in f["labels"]}
            for f in json.loads(syn.detection_labels_path(generated, split).read_text())
        }
        lane_file = json.loads(lane_labels_path(generated, split).read_text())
        lanes = {f["name"]: {lab["id"] for lab in f["labels"]} for f in lane_file}
        curves = {f["name"]: {lab["id"]: lab["poly2d"][0]["vertices"] for lab in f["labels"]} for f in lane_file}
        objects = 0
        for name, frame in causes.items():
            on = {k for k, v in zip(EXPLANATION_KEYS, reasons[name], strict=True) if v}
            assert set(frame) == on
            for cause in filter(None, frame.values()):
                for label_id, box in zip(cause.object_ids, cause.boxes, strict=True):
                    if label_id is not None:
                        b = boxes[name][label_id]["box2d"]
                        assert box == (b["x1"], b["y1"], b["x2"], b["y2"])
                        objects += 1
                assert set(cause.lane_ids) <= lanes[name]
                for lane_id, curve in zip(cause.lane_ids, cause.lanes, strict=True):
                    assert [list(v) for v in curve] == curves[name][lane_id]
        assert split == "test" or objects > 0


@pytest.mark.parametrize(
    ("content", "message"),
    [
        ("{}", "expected a list of frames"),
        ('[{"explanations": {}}]', "frame 0: expected an object with a 'name'"),
        ('[{"name": "a.jpg", "explanations": {"stop_now": null}}]', "a.jpg: stop_now: not an explanation key"),
        ('[{"name": "a.jpg", "explanations": {"s_traffic_light": {"objects": []}}}]', "'objects' and 'lanes' lists"),
        (
            '[{"name": "a.jpg", "explanations": {"s_traffic_light": {"objects": [{"id": "1", "box2d": {"x1": 3}}], "lanes": []}}}]',
            "a.jpg: s_traffic_light: objects[0]: expected 'box2d'",
        ),
        ('[{"name": "a.jpg", "explanations": {"no_l_solid_line": {"objects": [], "lanes": [{"id": 7}]}}}]', "lanes[0]"),
        (
            '[{"name": "a.jpg", "explanations": {"no_l_solid_line": {"objects": [], "lanes": [{"id": "7", "vertices": [[1, "x"]]}]}}}]',
            "lanes[0]: 'vertices' must be",
        ),
    ],
)
def test_a_malformed_file_is_named_with_its_frame_and_explanation(tmp_path: Path, content: str, message: str) -> None:
    path = tmp_path / "causes_test.json"
    path.write_text(content)
    with pytest.raises(DatasetError, match=message.replace("[", r"\[").replace("(", r"\(")) as err:
        read_causes(path)
    assert str(path) in str(err.value)


def test_the_label_schema_says_which_explanations_objects_cause_as_the_scenes_rules_do() -> None:
    """labels.EXPLANATIONS' ``caused_by`` (OBJECT_CAUSED: what an object-induced model must lose
    without its objects) is what the rules give as sources over many scenes."""
    seen: dict[str, set[CausedBy]] = {k: set() for k in EXPLANATION_KEYS}
    for i in range(600):
        for key, sources in reasons_for(syn.sample_image(0, "train", i).scene).items():
            kinds = {CausedBy.LANES if s.startswith("line:") else CausedBy.OBJECTS for s in sources}
            seen[key] |= kinds or {CausedBy.NOTHING}
    assert {k: {e.caused_by} for k, e in zip(EXPLANATION_KEYS, EXPLANATIONS, strict=True)} == seen
    assert [EXPLANATION_KEYS[i] for i in OBJECT_CAUSED] == [k for k, v in seen.items() if v == {CausedBy.OBJECTS}]
