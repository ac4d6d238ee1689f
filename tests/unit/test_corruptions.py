"""The image corruptions: the same image for a frame, kind and severity on every run, stronger with the
severity; the training policy; the corruption metrics (means, drops, the mCE of Hendrycks and Dietterich)."""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys

import numpy as np
import pytest

from oia_lightning.data.corruptions import (
    KINDS,
    SEVERITIES,
    FrameCorruption,
    RandomCorruptions,
    corrupt,
    corruption_seed,
    parse_kinds,
)
from oia_lightning.data.synthetic.rendering import render
from oia_lightning.data.synthetic.writing import sample_image
from oia_lightning.data.transforms import OIATransform
from oia_lightning.evaluation.robustness import corruption_metrics, evenly_spread

# The kinds whose strength alone grows with the severity (the others also move where they fall:
# a shadow's corners, a flare's place, a blur's direction).
STRENGTH_ONLY = ("fog", "rain", "snow", "brightness", "gaussian_blur", "gaussian_noise", "jpeg")


def _frame(index: int = 0) -> tuple[np.ndarray, str]:
    image = sample_image(0, "test", index)
    return render(image.scene, 96, 160)[0], image.file_name


def _digest(image: np.ndarray) -> str:
    return hashlib.sha256(image.tobytes()).hexdigest()


def test_a_frame_corrupted_again_is_the_same_image_and_differs_by_kind_and_severity():
    frame, name = _frame()
    seen = {}
    for kind in KINDS:
        for s in SEVERITIES:
            out = corrupt(frame, name, kind, s)
            assert out.shape == frame.shape and out.dtype == np.uint8
            assert np.array_equal(out, corrupt(frame.copy(), name, kind, s))  # the same on every call
            assert np.array_equal(out, FrameCorruption(kind, s)(frame, name))
            seen[kind, s] = _digest(out)
    assert len(set(seen.values())) == len(seen)  # every kind and severity its own image
    assert _digest(frame) not in seen.values()
    other = _frame(1)[1]
    assert corruption_seed(name, "rain", 3) != corruption_seed(other, "rain", 3) != corruption_seed(other, "rain", 4)
    assert not np.array_equal(corrupt(frame, name, "rain", 3), corrupt(frame, other, "rain", 3))  # drops elsewhere


def test_the_corruption_is_the_same_in_another_process_with_another_hash_seed():
    frame, name = _frame()
    code = (
        "import hashlib; from oia_lightning.data.corruptions import corrupt; "
        "from oia_lightning.data.synthetic.rendering import render; "
        "from oia_lightning.data.synthetic.writing import sample_image; "
        "i = sample_image(0, 'test', 0); f = render(i.scene, 96, 160)[0]; "
        "print(*(hashlib.sha256(corrupt(f, i.file_name, k, 4).tobytes()).hexdigest() for k in ('rain', 'shadow', 'gaussian_noise')))"
    )
    env = {**os.environ, "PYTHONHASHSEED": "12345", "NO_ALBUMENTATIONS_UPDATE": "1"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True).stdout
    assert out.split() == [_digest(corrupt(frame, name, k, 4)) for k in ("rain", "shadow", "gaussian_noise")]


def test_a_higher_severity_changes_the_frame_more():
    frames = [_frame(i) for i in range(4)]
    for kind in KINDS:
        change = [
            np.mean([np.abs(corrupt(f, n, kind, s).astype(int) - f).mean() for f, n in frames]) for s in SEVERITIES
        ]
        assert change[-1] > change[0] > 0 or kind == "gaussian_blur", (kind, change)
        if kind in STRENGTH_ONLY:
            assert all(a < b for a, b in zip(change, change[1:])), (kind, change)


def test_the_kinds_are_parsed_in_their_order_and_unknown_ones_refused():
    assert parse_kinds("all") == tuple(KINDS) and len(KINDS) >= 6
    assert parse_kinds("jpeg, fog") == ("fog", "jpeg")
    with pytest.raises(ValueError, match="unknown corruption hail"):
        parse_kinds("fog,hail")
    with pytest.raises(ValueError, match="severity"):
        corrupt(_frame()[0], "a.jpg", "fog", 6)


def test_the_training_policy_corrupts_at_its_rate_reproducibly():
    frame, _ = _frame()
    assert RandomCorruptions(0.0)(frame) is frame
    always = RandomCorruptions(1.0, seed=3)
    outs = [always(frame) for _ in range(4)]
    assert all(not np.array_equal(o, frame) for o in outs)
    again = RandomCorruptions(1.0, seed=3)
    assert all(np.array_equal(o, again(frame)) for o in outs)  # the same stream for the same seed
    half = RandomCorruptions(0.5, seed=0)
    changed = sum(not np.array_equal(half(frame), frame) for _ in range(40))
    assert 10 <= changed <= 30
    with pytest.raises(ValueError, match="probability"):
        RandomCorruptions(1.5)
    # As the training transform's switch (off by default), before the resize.
    assert OIATransform((32, 56)).corruptions is None
    transform = OIATransform((32, 56), corruption_augment=1.0, seed=0)
    out = transform(frame).image
    assert out.shape == (32, 56, 3) and not np.array_equal(out, OIATransform((32, 56))(frame).image)


def test_evenly_spread_frames():
    assert evenly_spread(6, None) == evenly_spread(6, 9) == list(range(6))
    assert evenly_spread(10, 3) == [0, 3, 6]
    assert evenly_spread(300, 60) == list(range(0, 300, 5))


def test_corruption_metrics_means_drops_and_the_mce_against_a_reference():
    scores = {("fog", s): {"action": 0.9 - 0.1 * s, "explanation": 0.4} for s in SEVERITIES}  # 0.8 .. 0.4
    scores |= {("jpeg", s): {"action": 0.5, "explanation": 0.4} for s in SEVERITIES}
    clean = {"action": 0.9, "explanation": 0.5}
    values = corruption_metrics(scores, clean, frames=6)
    p = "test/corruption/"
    assert values[f"{p}frames"] == 6 and values[f"{p}clean/action_mf1"] == 0.9
    assert values[f"{p}fog/s2/action_mf1"] == pytest.approx(0.7)
    assert values[f"{p}fog/action_mf1"] == pytest.approx(0.6)
    assert values[f"{p}fog/action_drop"] == pytest.approx(1 / 3)  # (0.9 - 0.6) / 0.9
    assert values[f"{p}fog/action_error"] == pytest.approx(0.4)
    assert values[f"{p}explanation_drop"] == pytest.approx(0.2)
    assert values[f"{p}action_mf1"] == pytest.approx(0.55) and values[f"{p}action_error"] == pytest.approx(0.45)
    assert f"{p}action_mce" not in values
    # The reference: errors 0.4 .. 0.8 under fog (sum 3.0, the model's 2.0), 0.5 under JPEG, clean 0.3.
    reference = {f"{p}fog/s{s}/action_mf1": 0.7 - 0.1 * s for s in SEVERITIES}
    reference |= {f"{p}jpeg/s{s}/action_mf1": 0.5 for s in SEVERITIES}
    reference[f"{p}clean/action_mf1"] = 0.7
    values = corruption_metrics(scores, clean, 6, reference)
    assert values[f"{p}fog/action_ce"] == pytest.approx(2 / 3) and values[f"{p}jpeg/action_ce"] == pytest.approx(1.0)
    assert values[f"{p}action_mce"] == pytest.approx(5 / 6)
    # relative: sum (E - 0.1) / sum (E_ref - 0.3): fog (2.0 - 0.5) / (3.0 - 1.5), JPEG (2.5 - 0.5) / (2.5 - 1.5)
    assert values[f"{p}fog/action_relative_ce"] == pytest.approx(1.0)
    assert values[f"{p}jpeg/action_relative_ce"] == pytest.approx(2.0)
    assert values[f"{p}action_relative_mce"] == pytest.approx(1.5)
    assert f"{p}explanation_mce" not in values  # the reference has no explanation scores


def test_oia_data_corruptions_draws_every_kind_at_every_severity(tmp_path):
    import cv2

    from oia_lightning.cli import data

    frame, _ = _frame()
    cv2.imwrite(str(tmp_path / "frame.png"), cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
    out = tmp_path / "grid.png"
    assert data.main(["corruptions", "--out", str(out), "--image", str(tmp_path / "frame.png")]) == 0
    grid = cv2.imread(str(out))
    assert grid is not None and grid.shape[0] > grid.shape[1] / 2  # ten rows of six frames
