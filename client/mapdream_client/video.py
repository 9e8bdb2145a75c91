"""The run video: the camera view and the generated BEV side by side, the actions on top.

One video frame per step: the newest camera frame (left) and the BEV the server answered
(right; grey when the step had none), both scaled to `height_px`, with the step number,
the chunk's actions and the round trip written in a band above them. Written with
`cv2.VideoWriter` (`mp4v` for .mp4, `MJPG` for .avi).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from mapdream_client.results import StepResult

_BAND_PX = 28
_FOURCC = {".mp4": "mp4v", ".avi": "MJPG", ".mkv": "mp4v", ".mov": "mp4v"}


def _fit_height(rgb: np.ndarray, height_px: int) -> np.ndarray:
    h, w = rgb.shape[:2]
    width = max(1, round(w * height_px / h))
    return cv2.resize(rgb, (width, height_px), interpolation=cv2.INTER_AREA)


def compose(
    frame: np.ndarray, result: StepResult | None, step: int, height_px: int = 256
) -> np.ndarray:
    """One uint8 RGB video frame: [camera | BEV] under a band with the step and actions."""
    camera = _fit_height(frame, height_px)
    if result is not None and result.bev is not None:
        bev = cv2.resize(result.bev, (height_px, height_px), interpolation=cv2.INTER_NEAREST)
    else:
        bev = np.full((height_px, height_px, 3), 96, np.uint8)
    body = np.concatenate([camera, bev], axis=1)
    band = np.zeros((_BAND_PX, body.shape[1], 3), np.uint8)
    if result is None:
        text = f"step {step}"
    else:
        text = f"step {step}: {' '.join(result.actions) or '(none)'}  {result.round_trip_ms:.0f} ms"
    cv2.putText(band, text, (6, 19), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    return np.concatenate([band, body], axis=0)


class RunVideo:
    """Writes composed frames to `path` at `fps`; the size is fixed by the first frame."""

    def __init__(self, path: str | Path, fps: float = 5.0, height_px: int = 256) -> None:
        self.path, self.fps, self.height_px = Path(path), fps, height_px
        self._writer: cv2.VideoWriter | None = None
        self._size: tuple[int, int] | None = None  # (W, H) of the video
        self.frames = 0

    def write(self, frame: np.ndarray, result: StepResult | None, step: int) -> None:
        """Add one step's picture."""
        picture = compose(frame, result, step, self.height_px)
        if self._writer is None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            fourcc = cv2.VideoWriter_fourcc(*_FOURCC.get(self.path.suffix.lower(), "mp4v"))
            self._size = (picture.shape[1], picture.shape[0])
            self._writer = cv2.VideoWriter(str(self.path), fourcc, self.fps, self._size)
            if not self._writer.isOpened():
                raise OSError(f"cannot write the video {self.path} (codec not available?)")
        if (picture.shape[1], picture.shape[0]) != self._size:  # the camera changed size
            picture = cv2.resize(picture, self._size, interpolation=cv2.INTER_AREA)
        self._writer.write(cv2.cvtColor(picture, cv2.COLOR_RGB2BGR))
        self.frames += 1

    def close(self) -> None:
        """Finish the file."""
        if self._writer is not None:
            self._writer.release()
            self._writer = None
