"""Figures: the render of one prediction on a synthetic image, and that every plot writes a PNG."""

import cv2
import numpy as np
import pytest
from matplotlib.colors import to_hex

from oia_lightning.data.transforms import decode_image
from oia_lightning.labels import ACTION_KEYS, EXPLANATION_KEYS
from oia_lightning.outputs import charts, render, viz


@pytest.fixture(scope="module")
def scene(tiny_root):
    path = sorted((tiny_root / "data").glob("*.jpg"))[0]
    return decode_image(path)


def _record(height, width, labelled=True):
    objects = [
        {
            "box": [5.0 + 8 * i, 10.0, 20.0 + 8 * i, 30.0],
            "score": 0.9 - 0.1 * i,
            "class": "car",
            "selected": i < 3,
            "rank": i + 1 if i < 3 else None,
            "selection_score": 1.0 - i,
        }
        for i in range(7)
    ]
    objects.append(
        {
            "box": [0.0, 0.0, width, height],
            "score": 0.2,
            "class": "3",
            "selected": False,
            "rank": None,
            "selection_score": None,
        }
    )
    rec = {
        "file_name": "x.jpg",
        "image_size": [height, width],
        "actions": dict(zip(ACTION_KEYS, [0.9, 0.1, 0.7, 0.2])),
        "explanations": {k: 0.8 if k in ("f_road_clear", "no_r_lane") else 0.1 for k in EXPLANATION_KEYS},
        "predicted_actions": ["forward", "left"],
        "predicted_explanations": ["f_road_clear", "no_r_lane"],
        "objects": objects,
        "text": "Move forward: the road is clear. Turn or change lane left.",
    }
    if labelled:
        rec["true_actions"] = ["forward"]
        rec["true_explanations"] = ["f_road_clear", "s_obstacle_car"]
    return rec


def test_render_boxes_colours_and_file(scene, tmp_path):
    h, w = scene.shape[:2]
    path = tmp_path / "r.png"
    fig = render.render_prediction(scene, _record(h, w), path)
    image_ax, panel = fig.axes[0], fig.axes[1]
    edges = [to_hex(p.get_edgecolor()) for p in image_ax.patches]
    assert len(edges) == 8  # every detected object gets a box
    assert edges.count(viz.SELECTED) == 3 and edges.count(viz.DETECTED) == 5
    tags = sorted(t.get_text() for t in image_ax.texts)
    assert tags == ["1", "2", "3"]  # the ranks of the selected objects, on the image
    colour_of = {t.get_text().strip(): to_hex(t.get_color()) for t in panel.texts}
    assert colour_of["the road is clear (0.800)"] == viz.TRUE_POSITIVE
    assert colour_of["no lane on the right (0.800)"] == viz.FALSE_POSITIVE
    assert colour_of["a car is in the way (0.100)"] == viz.MISSED
    assert not any(t.get_text() for t in image_ax.texts if len(t.get_text()) > 2)  # no words over the image
    png = cv2.imread(str(path))
    assert png is not None and png.shape[0] == 560 and png.shape[1] > png.shape[0]
    assert path.stat().st_size < 500_000


def test_render_unlabelled(scene, tmp_path):
    h, w = scene.shape[:2]
    fig = render.render_prediction(scene, _record(h, w, labelled=False), tmp_path / "u.png")
    colours = {to_hex(t.get_color()) for t in fig.axes[1].texts}
    assert viz.PREDICTED in colours and viz.FALSE_POSITIVE not in colours and viz.MISSED not in colours


def test_plots_write_pngs(scene, tmp_path):
    rng = np.random.default_rng(0)
    render.feature_map_figure([("a", scene, rng.random((4, 7)), rng.random((7, 7)))] * 2, tmp_path / "fm.png")
    charts.f1_bar_chart(
        dict(zip(ACTION_KEYS, rng.random(4))), dict(zip(EXPLANATION_KEYS, rng.random(21))), "t", tmp_path / "f1.png"
    )
    targets = rng.random((30, 4)) > 0.5
    targets[:, 3] = False  # an action without positives still draws
    charts.pr_curves(np.clip(targets + rng.normal(0, 0.4, (30, 4)), 0, 1), targets, path=tmp_path / "pr.png")
    charts.label_frequency_chart(
        {"train": (30, [5, 4, 3, 2], list(range(21))), "test": (4, [1, 1, 0, 0], [1] * 21)}, path=tmp_path / "freq.png"
    )
    for name in ("fm", "f1", "pr", "freq"):
        assert cv2.imread(str(tmp_path / f"{name}.png")) is not None, name


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_precision_recall_matches_scikit_learn(seed):
    from sklearn.metrics import average_precision_score, precision_recall_curve

    rng = np.random.default_rng(seed)
    targets = (rng.random(50) > 0.6).astype(int)
    scores = np.round(rng.random(50), 1)  # many ties
    precision, recall, ap = charts.precision_recall(scores, targets)
    assert ap == pytest.approx(average_precision_score(targets, scores))
    p_ref, r_ref, _ = precision_recall_curve(targets, scores)
    # scikit-learn lists thresholds lowest first and appends (recall 0, precision 1)
    np.testing.assert_allclose(precision, p_ref[:-1][::-1])
    np.testing.assert_allclose(recall, r_ref[:-1][::-1])
