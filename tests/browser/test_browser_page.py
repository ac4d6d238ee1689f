"""`oia predict --html`'s page in a real browser (slow): opened from disk in headless Chromium, it
shows every frame, a filter in its address hides the frames that do not match, and a frame opens
large with its evidence boxes.

    .venv/bin/python -m pytest -m slow tests/test_browser_page.py     # needs Debian's `chromium`
"""

from __future__ import annotations

import re
import subprocess

import numpy as np
import pytest
from browser import CHROMIUM

from oia_lightning.outputs.html import Page

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(
        CHROMIUM is None, reason="no Chromium on PATH (Debian: apt-get install -y chromium; .ci/run installs it)"
    ),
]


def _record(name: str, predicted: list[str], true: list[str], explanations: list[str]) -> dict:
    objects = [
        {
            "box": [10.0, 10.0, 30.0, 40.0],
            "score": 0.9,
            "class": "traffic light",
            "selected": True,
            "rank": 1,
            "selection_score": 1.0,
        },
        {
            "box": [50.0, 20.0, 90.0, 60.0],
            "score": 0.8,
            "class": "car",
            "selected": True,
            "rank": 2,
            "selection_score": 0.5,
        },
    ]
    return {
        "file_name": name,
        "image_size": [64, 112],
        "actions": {k: 0.9 if k in predicted else 0.1 for k in ("forward", "stop", "left", "right")},
        "explanations": {k: 0.8 for k in explanations},
        "predicted_actions": predicted,
        "predicted_explanations": explanations,
        "objects": objects,
        "evidence": {k: [{"object": 0, "weight": 1.5}, {"object": 1, "weight": -0.2}] for k in explanations},
        "cells": {k: [{"cell": [3, 4], "weight": 0.7}] for k in explanations},
        "cell_grid": [7, 7],
        "text": "Stop or slow down.",
        "true_actions": true,
        "true_explanations": explanations,
    }


def _dom(url: str, tmp_path) -> str:
    browser = subprocess.run(
        [
            CHROMIUM,
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--disable-background-networking",
            "--disable-component-update",
            "--no-first-run",
            f"--user-data-dir={tmp_path / 'profile'}",
            "--allow-file-access-from-files",
            "--virtual-time-budget=5000",
            "--dump-dom",
            url,
        ],
        capture_output=True,
        text=True,
        timeout=180,
    )
    assert '<div id="grid">' in browser.stdout, (
        f"Chromium returned no page (exit {browser.returncode}): {browser.stderr[-2000:]}"
    )
    return browser.stdout


def test_the_page_shows_every_frame_filters_them_and_opens_one_with_its_evidence(tmp_path):
    page = Page(tmp_path / "page")
    image = np.full((64, 112, 3), 120, np.uint8)
    page.add(_record("a.jpg", ["stop"], ["stop"], ["s_traffic_light"]), image)  # right
    page.add(_record("b.jpg", ["forward"], ["stop"], ["f_road_clear"]), image)  # wrong
    rare = _record("c.jpg", ["stop"], ["stop"], ["s_obstacle_car"])  # right, decided above 0.2
    rare["thresholds"] = {"source": "default", "explanations": {"s_obstacle_car": 0.2, "f_road_clear": 0.5}}
    page.add(rare, image)
    url = page.write().as_uri()

    everything = _dom(url, tmp_path)
    cards = re.findall(r'<div class="card"[^>]*>', everything)
    assert len(cards) == 3 and not any("hidden" in c for c in cards)
    assert "3 of 3 frames shown" in everything and everything.count('src="images/') == 3

    wrong = _dom(url + "#outcome=wrong", tmp_path)
    shown = [c for c in re.findall(r'<div class="card"[^>]*>', wrong) if "hidden" not in c]
    assert len(shown) == 1 and 'data-index="1"' in shown[0] and "1 of 3 frames shown" in wrong
    light = _dom(url + "#label=s_traffic_light", tmp_path)
    assert "1 of 3 frames shown" in light

    opened = _dom(url + "#open=0", tmp_path)
    assert 'class="evidence" data-explanation="s_traffic_light"' in opened  # its box drawn
    assert 'class="cell" data-explanation="s_traffic_light" x="64"' in opened  # and its cell: column 4 of 7 at 112 wide
    assert "the traffic light is red" in opened.split('id="details"')[1] and "traffic light (logit" in opened
    # An explanation decided above another probability than 0.5 says so; one at 0.5 does not.
    details = _dom(url + "#open=2", tmp_path).split('id="details"')[1].split("<script")[0]
    assert "(0.800, decided above 0.200)" in details
    assert "decided above" not in opened.split('id="details"')[1].split("<script")[0]
