"""Annotated video out: each predicted frame drawn with its actions, top explanations and their
evidence boxes (OpenCV drawing: fast enough for every frame), written as an MP4 as frames come."""

from __future__ import annotations

import os
from fractions import Fraction
from pathlib import Path

import cv2
import numpy as np

from oia_lightning.labels import ACTIONS, EXPLANATIONS
from oia_lightning.outputs.explain import EVIDENCE_COLOURS

_ACTION = {a.key: a.sentence for a in ACTIONS}
_SENTENCE = {e.key: e.sentence for e in EXPLANATIONS}
#: BGR colours of the evidence boxes, one per explanation shown (the renders' and the page's).
_COLOURS = tuple((int(c[5:7], 16), int(c[3:5], 16), int(c[1:3], 16)) for c in EVIDENCE_COLOURS)
TOP_EXPLANATIONS = 3


def annotate_frame(image: np.ndarray, record: dict) -> np.ndarray:
    """``image`` (H, W, 3) RGB uint8 with ``record`` (:func:`~oia_lightning.outputs.explain.prediction_record`,
    boxes in its pixels) drawn on it: the selected objects thin red, the evidence box of each of the
    ``TOP_EXPLANATIONS`` most probable predicted explanations in its colour, and a panel with the
    predicted actions and those explanations. Returns a new BGR image (for OpenCV's writer)."""
    frame = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    h, w = frame.shape[:2]
    scale = max(h, w) / 640
    thick = max(1, round(2 * scale))
    for obj in record.get("objects", []):
        if obj.get("selected"):
            x1, y1, x2, y2 = (round(v) for v in obj["box"])
            cv2.rectangle(frame, (x1, y1), (x2, y2), (57, 57, 229), max(1, thick // 2))
    shown = sorted(record["predicted_explanations"], key=lambda k: -record["explanations"][k])[:TOP_EXPLANATIONS]
    lines = [("  ".join(_ACTION[k] for k in record["predicted_actions"]) or "no action", (255, 255, 255))]
    for n, key in enumerate(shown):
        colour = _COLOURS[n % len(_COLOURS)]
        ranked = record.get("evidence", {}).get(key) or []
        if ranked and ranked[0]["weight"] > 0:
            x1, y1, x2, y2 = (round(v) for v in record["objects"][ranked[0]["object"]]["box"])
            cv2.rectangle(frame, (x1, y1), (x2, y2), colour, thick)
            cv2.putText(
                frame,
                chr(97 + n),
                (x1, min(y2 + round(14 * scale), h - 2)),
                cv2.FONT_HERSHEY_SIMPLEX,
                0.45 * scale,
                colour,
                thick,
                cv2.LINE_AA,
            )
        lines.append((f"{chr(97 + n)} {_SENTENCE[key]} ({record['explanations'][key]:.2f})", colour))
    if "time_s" in record:
        lines.append((f"t = {record['time_s']:.2f} s", (200, 200, 200)))
    size, step = 0.45 * scale, round(18 * scale)
    panel_w = max(cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, size, 1)[0][0] for text, _ in lines) + round(
        12 * scale
    )
    overlay = frame.copy()
    cv2.rectangle(overlay, (0, 0), (min(panel_w, w), step * len(lines) + round(8 * scale)), (20, 20, 20), -1)
    frame = cv2.addWeighted(overlay, 0.6, frame, 0.4, 0)
    for n, (text, colour) in enumerate(lines):
        cv2.putText(
            frame, text, (round(6 * scale), step * (n + 1)), cv2.FONT_HERSHEY_SIMPLEX, size, colour, 1, cv2.LINE_AA
        )
    return frame


class VideoOut:
    """An MP4 of H.264 video (what browsers play), written frame by frame through PyAV, whose wheels
    ship FFmpeg with the libx264 encoder; opened at the first frame with its size (an odd width or
    height is padded by one black pixel: H.264 in 4:2:0 needs even ones)."""

    def __init__(self, path: str | os.PathLike[str], fps: float) -> None:
        self.path = Path(path)
        self.fps = fps
        self.frames = 0
        self._container = None
        self._stream = None

    def write(self, frame_bgr: np.ndarray) -> None:
        import av

        h, w = frame_bgr.shape[:2]
        if self._container is None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            try:
                self._container = av.open(str(self.path), "w")
            except (OSError, av.error.FFmpegError) as err:
                raise OSError(f"cannot write an MP4 at {self.path}: {err}") from err
            self._stream = self._container.add_stream("libx264", rate=Fraction(self.fps).limit_denominator(1000))
            self._stream.width, self._stream.height = w + w % 2, h + h % 2
            self._stream.pix_fmt = "yuv420p"
        if (w + w % 2, h + h % 2) != (self._stream.width, self._stream.height):
            raise ValueError(f"frame {self.frames} is {w}x{h}, the video {self._stream.width}x{self._stream.height}")
        if w % 2 or h % 2:
            frame_bgr = cv2.copyMakeBorder(frame_bgr, 0, h % 2, 0, w % 2, cv2.BORDER_CONSTANT, value=0)
        frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(frame_bgr), format="bgr24")
        for packet in self._stream.encode(frame):
            self._container.mux(packet)
        self.frames += 1

    def close(self) -> None:
        if self._container is not None:
            for packet in self._stream.encode():  # the frames the encoder still holds
                self._container.mux(packet)
            self._container.close()
            self._container = self._stream = None
