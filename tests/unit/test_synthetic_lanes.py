"""The synthetic scenes' lane-marking labels: BDD100K's lane format and path, and where they lie."""

from __future__ import annotations

import importlib
import json
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from oia_lightning.data import synthetic as syn
from oia_lightning.data.lanes import LANE_CATEGORIES, LANE_CLASSES, LaneMarking, lane_labels_path, read_lane_labels
from oia_lightning.data.synthetic import Agent, Road, Scene, SideLane, lane_markings, rendering, writing
from oia_lightning.data.synthetic.painter import Painter

SIZES = {"train": 3, "val": 3, "test": 3}
H, W = 224, 384


@pytest.fixture(scope="module")
def generated(tmp_path_factory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("synthetic_lanes")
    return out, syn.generate(out, **SIZES, height=H, width=W, seed=4, progress=False)


def markings(labels: list[dict]) -> list[LaneMarking]:
    """The labels as the lane reader sees them, one marking per curve."""
    return [
        LaneMarking(
            lab["category"],
            lab["attributes"]["laneStyle"],
            lab["attributes"]["laneDirection"],
            tuple(map(tuple, curve["vertices"])),
        )
        for lab in labels
        for curve in lab["poly2d"]
    ]


def lane_class(m: LaneMarking) -> str:
    return LANE_CLASSES[m.lane_class(W)]


def midpoint(m: LaneMarking) -> tuple[float, float]:
    (u0, v0), (u1, v1) = m.vertices
    return (u0 + u1) / 2, (v0 + v1) / 2


def unmarked(scene: Scene, monkeypatch) -> np.ndarray:
    """``scene`` rendered (noise=False) without its road markings (and without its arrow; the scene
    must have no bonnet, which draws from the rng after the markings)."""
    with monkeypatch.context() as m:
        m.setattr(rendering, "draw_markings", lambda p, rng: None)
        return syn.render(scene, H, W, noise=False)[0]


def painted(scene: Scene, monkeypatch) -> np.ndarray:
    """How much brighter (max over channels) each pixel is for the road markings of ``scene``."""
    img = syn.render(scene, H, W, noise=False)[0].astype(int)
    return (img - unmarked(scene, monkeypatch).astype(int)).max(axis=2)


# --- The files --------------------------------------------------------------------------


def test_lane_files_for_every_split(generated):
    root, summary = generated
    assert "labels/lane/polygons/lane_" in (root / "README.md").read_text()
    for split in SIZES:
        path = lane_labels_path(root, split)
        assert path == root / "labels" / "lane" / "polygons" / f"lane_{split}.json" and path.is_file()
        assert Path(summary["splits"][split]["lanes"]) == path
        frames = json.loads(path.read_text(encoding="utf-8"))
        images = json.loads((root / f"{split}_25k_images_actions.json").read_text(encoding="utf-8"))["images"]
        assert [f["name"] for f in frames] == [img["file_name"] for img in images]  # every frame, in order
        read = read_lane_labels(path)
        assert list(read) == [f["name"] for f in frames]
        ids = []
        for i, frame in enumerate(frames):
            assert set(frame) == {"name", "labels"}
            # The labels are those of the scene drawn for (seed, split, index).
            expected = lane_markings(syn.sample_image(4, split, i).scene, H, W)
            assert [{k: v for k, v in lab.items() if k != "id"} for lab in frame["labels"]] == [
                {k: v for k, v in lab.items() if k != "id"} for lab in expected
            ]
            assert len(read[frame["name"]]) == len(frame["labels"])
            for lab in frame["labels"]:
                ids.append(lab["id"])
                assert lab["category"] in LANE_CATEGORIES and lab["attributes"]["laneTypes"] == lab["category"]
                assert lab["attributes"]["laneDirection"] in ("parallel", "vertical")
                assert lab["attributes"]["laneStyle"] in ("solid", "dashed")
                (curve,) = lab["poly2d"]
                assert curve["types"] == "L" * len(curve["vertices"]) and curve["closed"] is False
                for x, y in curve["vertices"]:
                    assert 0 <= x <= W - 1 and 0 <= y <= H - 1 and round(x, 3) == x and round(y, 3) == y
        assert len(ids) == len(set(ids)) and all(isinstance(i, str) for i in ids)
    assert sum(len(v) for s in SIZES for v in read_lane_labels(lane_labels_path(root, s)).values()) > 0


def test_frames_without_markings_are_listed(tmp_path, monkeypatch):
    sample_scene = syn.sample_scene
    bare = lambda rng: replace(sample_scene(rng), road=Road(edge_lines=False), agents=())  # noqa: E731
    monkeypatch.setattr(writing, "sample_scene", bare)  # where sample_image looks it up
    syn.generate(tmp_path, train=2, val=1, test=0, height=32, width=48, seed=0, progress=False)
    for split, n in (("train", 2), ("val", 1), ("test", 0)):
        frames = json.loads(lane_labels_path(tmp_path, split).read_text(encoding="utf-8"))
        assert len(frames) == n and all(f["labels"] == [] for f in frames)
        assert read_lane_labels(lane_labels_path(tmp_path, split)) == {f["name"]: () for f in frames}


# --- Hand-built scenes ------------------------------------------------------------------


def test_solid_left_line_and_dashed_right_line():
    sc = Scene(road=Road(left=SideLane("solid"), right=SideLane("dashed"), edge_lines=False))
    labels = lane_markings(sc, H, W)
    assert [lab["category"] for lab in labels] == ["single white", "single white"]
    solid, dashed = markings(labels)
    assert (solid.style, solid.direction, dashed.style, dashed.direction) == ("solid", "parallel", "dashed", "parallel")
    bottom = lambda m: max(m.vertices, key=lambda v: v[1])  # noqa: E731
    assert bottom(solid)[0] < W / 2 < bottom(dashed)[0]
    assert bottom(solid)[1] == bottom(dashed)[1] == H - 1  # both run out of the bottom of the frame
    # ... where the line x = -1.75 m on the road is: z = f * 1.4 / (v - cy), u = cx + f * x / z.
    f, cx, cy = syn.FOCAL * W, W / 2, H * sc.horizon
    for m, x in ((solid, -1.75), (dashed, 1.75)):
        assert bottom(m)[0] == pytest.approx(cx + x * (H - 1 - cy) / syn.CAMERA_HEIGHT, abs=1e-3)
        assert min(m.vertices, key=lambda v: v[1])[0] == pytest.approx(cx + f * x / 160, abs=1e-3)
    assert (lane_class(solid), lane_class(dashed)) == ("solid_left", "dashed_right")
    # They run towards the vanishing point: their far ends (160 m) are 3.5 m = 7.56 px apart, either
    # side of it, just below the horizon.
    top = lambda m: min(m.vertices, key=lambda v: v[1])  # noqa: E731
    assert top(dashed)[0] - top(solid)[0] == pytest.approx(syn.FOCAL * W * 3.5 / 160, abs=1e-2)
    assert (top(solid)[0] + top(dashed)[0]) / 2 == pytest.approx(W / 2, abs=1e-2)
    assert 0 < top(solid)[1] - H * sc.horizon < 4
    # The edge lines are solid white lines further out.
    with_edges = markings(lane_markings(replace(sc, road=replace(sc.road, edge_lines=True)), H, W))
    assert [lane_class(m) for m in with_edges] == ["solid_left", "solid_right", "solid_left", "dashed_right"]
    assert bottom(with_edges[0])[0] < bottom(solid)[0] and bottom(with_edges[1])[0] > bottom(dashed)[0]


def test_double_yellow_line_is_one_curve_between_the_pair(monkeypatch):
    sc = Scene(road=Road(left=SideLane("double", "yellow", oncoming=True), edge_lines=False, asphalt=100))
    (label,) = lane_markings(sc, H, W)
    assert label["category"] == "double yellow" and label["attributes"]["laneTypes"] == "double yellow"
    assert label["attributes"]["laneStyle"] == "solid" and len(label["poly2d"]) == 1
    (m,) = markings([label])
    assert lane_class(m) == "solid_left"
    # Low in the frame the pair is wide apart: the curve runs between the two painted lines.
    diff = painted(sc, monkeypatch)
    (u0, v0), (u1, v1) = m.vertices
    v = round(v0 - 0.2 * (v0 - v1))
    u = u0 + (u1 - u0) * (v - v0) / (v1 - v0)
    row = diff[v, max(0, round(u) - 15) : round(u) + 16]
    cols = np.flatnonzero(row > 40) + max(0, round(u) - 15)
    assert cols.size and cols.min() < u < cols.max()
    assert abs(cols.mean() - u) < 1.0
    assert diff[v, round(u)] < diff[v, cols].max()  # the gap between the two lines
    assert (
        lane_markings(replace(sc, road=replace(sc.road, left=SideLane("double", "white"))), H, W)[0]["category"]
        == "double white"
    )


def test_stop_line_and_crosswalk_are_vertical(monkeypatch):
    road = Road(right=SideLane("solid"), edge_lines=False, stop_line=8.0, crosswalk=10.0, asphalt=100)
    labels = lane_markings(Scene(road=road), H, W)
    line, stop, near, far = labels
    assert line["attributes"]["laneDirection"] == "parallel"
    assert stop["category"] == "single white" and stop["attributes"] == {
        "laneDirection": "vertical",
        "laneStyle": "solid",
        "laneTypes": "single white",
    }
    for edge in (near, far):
        assert edge["category"] == "crosswalk" and edge["attributes"]["laneStyle"] == "dashed"
        assert edge["attributes"]["laneDirection"] == "vertical"
    ms = markings(labels)
    assert [lane_class(m) for m in ms] == ["solid_right", "crossing", "crossing", "crossing"]
    _, m_stop, m_near, m_far = ms
    for m in ms[1:]:
        (u0, v0), (u1, v1) = m.vertices
        assert v0 == v1 and u0 < u1  # across the road, left to right
    assert m_stop.vertices[0][1] > m_near.vertices[0][1] > m_far.vertices[0][1]  # stop line nearest
    # The stop line spans the ego lane (no left lane) and the right lane, out of the frame on the
    # right (clipped), on painted pixels.
    p = Painter(Scene(road=road), H, W)
    assert m_stop.vertices[0][0] == pytest.approx(p.uv((-road.lane_width / 2, 0.0, 8.225))[0], abs=1e-3)
    assert m_stop.vertices[1][0] == W - 1 < p.uv((1.5 * road.lane_width, 0.0, 8.225))[0]
    assert m_stop.vertices[0][1] == pytest.approx(p.uv((0.0, 0.0, 8.225))[1], abs=1e-3)
    diff = painted(Scene(road=road), monkeypatch)
    u, v = midpoint(m_stop)
    assert diff[round(v), round(u)] > 60
    # The crosswalk's edges: 10 and 13 m deep, from its first stripe's left side (0.3 m inside the
    # road edge) to its last stripe's right side (seven 0.5 m stripes every metre: 5.05 m).
    for m, z in ((m_near, 10.0), (m_far, 13.0)):
        assert m.vertices[0] == pytest.approx(p.uv((-1.45, 0.0, z)), abs=1e-3)
        assert m.vertices[1] == pytest.approx(p.uv((5.05, 0.0, z)), abs=1e-3)
    at = lambda x: diff[round(p.uv((x, 0.0, 10.5))[1]), round(p.uv((x, 0.0, 10.5))[0])]  # noqa: E731
    assert at(-1.45 + 0.1) > 60 and at(5.05 - 0.1) > 60 and at(-1.45 - 0.25) < 10 and at(5.05 + 0.25) < 10
    # A left lane going our way: the stop line spans it too.
    wide = lane_markings(Scene(road=replace(road, left=SideLane())), H, W)
    assert markings(wide)[2].vertices[0][0] < m_stop.vertices[0][0]


def test_vertices_lie_on_painted_pixels(monkeypatch):
    sc = Scene(
        road=Road(left=SideLane("solid"), right=SideLane("dashed", "yellow"), asphalt=100),
        camera_offset=0.3,
        vanishing_shift=0.02,
        horizon=0.47,
    )
    diff = painted(sc, monkeypatch)
    ms = markings(lane_markings(sc, H, W))
    assert [m.style for m in ms] == ["solid", "solid", "solid", "dashed"]
    for m in ms[:3]:
        u, v = midpoint(m)
        assert diff[round(v), round(u)] > 60, (m, diff[round(v), round(u)])
    # ... and only on them: a few pixels beside the line the road is bare.
    u, v = midpoint(ms[2])
    assert diff[round(v), round(u) + 6] < 10 and diff[round(v), round(u) - 6] < 10
    # The dashed line's curve runs over its dashes (and the gaps between them).
    (u0, v0), (u1, v1) = ms[3].vertices
    on = [diff[round(v0 + t * (v1 - v0)), round(u0 + t * (u1 - u0))] > 100 for t in np.linspace(0.0, 0.95, 96)]
    assert 0.1 < np.mean(on) < 0.9


def test_labels_of_sampled_scenes_lie_on_painted_pixels(monkeypatch):
    """Along every solid line low in the frame, where it is at least 2 pixels wide, the pixel under
    the curve is painted (the scenes' agents and bonnet removed: labels go under them)."""
    checked = 0
    for i in range(12):
        sc = syn.sample_scene(np.random.default_rng([6, 99, i]))
        sc = replace(sc, agents=(), hood=False)
        diff = painted(sc, monkeypatch)
        cy = H * sc.horizon
        for m in markings(lane_markings(sc, H, W)):
            if m.style != "solid" or m.direction != "parallel" or m.category.startswith("double"):
                continue  # (a double line's curve is between its two lines)
            (u0, v0), (u1, v1) = m.vertices
            for t in np.linspace(0.0, 1.0, 40):
                u, v = u0 + t * (u1 - u0), v0 + t * (v1 - v0)
                if 0.15 * (v - cy) / syn.CAMERA_HEIGHT >= 2.0:  # the line's width in pixels here
                    assert diff[round(v), round(u)] > 15, (i, m, t)
                    checked += 1
    assert checked > 200


def test_markings_out_of_frame_get_no_label():
    assert lane_markings(Scene(road=Road(edge_lines=False)), H, W) == []
    assert lane_markings(Scene(road=Road(edge_lines=False, arrow="left")), H, W) == []  # arrows: no label
    assert lane_markings(Scene(road=Road(left=SideLane()), horizon=1.0), H, W) == []  # road below the frame
    # Below the frame, nearer than the painted lines, at or behind the camera (a crosswalk's far edge
    # is 3 m further than its near one).
    for z in (2.0, 0.5, 0.0, -5.0):
        assert lane_markings(Scene(road=Road(edge_lines=False, stop_line=z)), H, W) == []
        assert lane_markings(Scene(road=Road(edge_lines=False, crosswalk=z - 3.0)), H, W) == []
    (far,) = lane_markings(Scene(road=Road(edge_lines=False, crosswalk=2.0)), H, W)  # only the far edge, 5 m
    assert far["category"] == "crosswalk"
    # In a tall frame the road shows from nearer: a stop line at 1.5 m is in it, but nothing is labelled
    # nearer than the painted lines start (1 m), even where it would project into the frame.
    (stop,) = lane_markings(Scene(road=Road(edge_lines=False, stop_line=1.5)), 2000, 100)
    assert stop["poly2d"][0]["vertices"][0][1] < 1999
    assert lane_markings(Scene(road=Road(edge_lines=False, stop_line=0.5)), 2000, 100) == []
    # A marking of which less than a thousandth of a pixel is in the frame gets no label.
    z, right_edge = 10.225, 1.75
    cam = right_edge + (W / 2 - 2e-4) * z / (syn.FOCAL * W)  # the stop line's right end at u = 0.0002
    assert lane_markings(Scene(road=Road(edge_lines=False, stop_line=10.0), camera_offset=cam), H, W) == []
    cam = right_edge + (W / 2 - 0.01) * z / (syn.FOCAL * W)
    assert len(lane_markings(Scene(road=Road(edge_lines=False, stop_line=10.0), camera_offset=cam), H, W)) == 1
    # A lane line far out to the side is in frame only near the horizon, and is clipped to the frame.
    (m,) = markings(lane_markings(Scene(road=Road(lane_width=40.0, left=SideLane(), edge_lines=False)), H, W))
    (u0, v0), (u1, v1) = m.vertices
    assert u0 == 0.0 and v0 < H - 1 and v1 > v0 - 30
    z = syn.FOCAL * W * 20.0 / (W / 2)  # where the line x = -20 m leaves the frame (u = 0)
    assert v0 == pytest.approx(H * 0.45 + syn.FOCAL * W * syn.CAMERA_HEIGHT / z, abs=1e-3)


def test_labels_ignore_what_stands_on_the_road_and_scale_with_the_image():
    sc = syn.sample_scene(np.random.default_rng([0, 99, 3]))
    sc = replace(
        sc,
        road=replace(
            sc.road, left=SideLane("double"), right=SideLane(), edge_lines=True, stop_line=15.0, crosswalk=None
        ),
    )
    bare = replace(sc, agents=(Agent("bus", z=9.0),), hood=not sc.hood, detail_seed=sc.detail_seed + 1)
    small = lane_markings(sc, H, W, first_id=7)
    assert small == lane_markings(bare, H, W, first_id=7)
    assert [lab["id"] for lab in small] == [str(7 + k) for k in range(len(small))]
    large = lane_markings(sc, 2 * H, 2 * W)
    assert len(small) == len(large) == 5
    for a, b in zip(markings(small), markings(large), strict=True):
        assert np.allclose(np.asarray(a.vertices) * 2, np.asarray(b.vertices), atol=1.5)


# --- BDD100K's own label library --------------------------------------------------------


def _scalabel_io():
    """``scalabel.label.io``. scalabel 0.3.1 is written for pydantic 1 (its ``Optional`` fields have
    no defaults, which pydantic 2 takes as required): with pydantic 2 installed it is imported
    against ``pydantic.v1``, and ``sys.modules`` is left as it was found."""
    pytest.importorskip("scalabel")
    from scalabel.label import io, typing

    try:
        typing.Frame(name="x.jpg")
        return io
    except Exception:  # noqa: BLE001 - pydantic 2's ValidationError: 'url' required
        pass
    v1 = pytest.importorskip("pydantic.v1")
    saved = dict(sys.modules)
    try:
        for name in [k for k in sys.modules if k.split(".")[0] == "scalabel"]:
            del sys.modules[name]
        sys.modules["pydantic"] = v1
        return importlib.import_module("scalabel.label.io")
    finally:
        for name in set(sys.modules) - set(saved):
            del sys.modules[name]
        sys.modules.update(saved)


def test_scalabel_loads_the_lane_files(generated):
    io = _scalabel_io()
    root, _ = generated
    for split in SIZES:
        path = lane_labels_path(root, split)
        raw = json.loads(path.read_text(encoding="utf-8"))
        dataset = io.load(str(path))
        assert [f.name for f in dataset.frames] == [f["name"] for f in raw]
        for frame, expected in zip(dataset.frames, raw, strict=True):
            assert len(frame.labels or []) == len(expected["labels"])
            for label, lab in zip(frame.labels or [], expected["labels"], strict=True):
                assert (label.id, label.category) == (lab["id"], lab["category"])
                assert label.attributes == lab["attributes"]
                assert label.box2d is None and len(label.poly2d) == 1
                poly = label.poly2d[0]
                assert [list(v) for v in poly.vertices] == lab["poly2d"][0]["vertices"]
                assert poly.types == "LL" and poly.closed is False
