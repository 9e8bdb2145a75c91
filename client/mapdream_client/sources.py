"""Frame sources: where the robot's frames come from (camera, video file, folder of images).

A source's `read()` returns a `Capture`: the frames since the last read, oldest first, as
uint8 RGB (H, W, 3), or None when it has no more. Live sources give one frame, the newest
(a camera's driver buffer is kept at one frame so a slow step never sends a stale view).
Episodic sources (the simulator, `mapdream_client.sim`) also say when an episode starts and
its instruction.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import cv2
import numpy as np

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".webp")


@dataclass
class Capture:
    """What a source read.

    Attributes:
        frames: uint8 RGB (H, W, 3) frames since the last read, oldest first.
        instruction: set when this capture starts a new episode (episodic sources only).
        odometry: per frame, (x m, z m, heading rad) where the camera stood, when the
            source knows it (the simulator does); None: the server dead-reckons.
    """

    frames: list[np.ndarray]
    instruction: str | None = None
    odometry: list[tuple[float, float, float]] | None = None


class FrameSource(Protocol):
    """Frames for the control loop."""

    episodic: bool  # True: STOP ends an episode and the source goes on; False: ends the run

    def read(self) -> Capture | None:
        """The frames since the last read; None when the source is exhausted."""
        ...

    def close(self) -> None:
        """Release the device or file."""
        ...


class _CaptureSource:
    """A `cv2.VideoCapture` (camera index, stream URL or video file), frames as RGB."""

    episodic = False

    def __init__(self, capture: cv2.VideoCapture, what: str) -> None:
        if not capture.isOpened():
            raise OSError(f"cannot open {what}")
        self._capture, self.what = capture, what

    def read(self) -> Capture | None:
        """The next (newest) frame; None at the end of the stream."""
        ok, bgr = self._capture.read()
        if not ok or bgr is None:
            return None
        return Capture([cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)])

    def close(self) -> None:
        """Release the capture."""
        self._capture.release()


class CameraSource(_CaptureSource):
    """A camera: an OpenCV device index (`0`) or a stream URL (`rtsp://...`, `http://...`)."""

    def __init__(self, device: int | str) -> None:
        capture = cv2.VideoCapture(device)
        capture.set(cv2.CAP_PROP_BUFFERSIZE, 1)  # newest frame, not a queue of old ones
        super().__init__(capture, f"camera {device!r}")


class VideoSource(_CaptureSource):
    """A video file, frame by frame (each frame is one step)."""

    def __init__(self, path: str | Path) -> None:
        if not Path(path).is_file():
            raise FileNotFoundError(f"video file {path} does not exist")
        # FFmpeg's own log ("moov atom not found") would precede our one-line error
        os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")
        super().__init__(cv2.VideoCapture(str(path)), f"video file {path}")


class FolderSource:
    """The images of a folder in name order (jpg, jpeg, png, bmp, webp), one per step."""

    episodic = False

    def __init__(self, folder: str | Path) -> None:
        folder = Path(folder)
        if not folder.exists():
            raise FileNotFoundError(f"image folder {folder} does not exist")
        if not folder.is_dir():
            raise NotADirectoryError(f"{folder} is not a folder (--folder takes a folder)")
        self.paths = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if not self.paths:
            raise FileNotFoundError(f"no images ({', '.join(IMAGE_SUFFIXES)}) in {folder}")
        self._next = 0

    def read(self) -> Capture | None:
        """The next image as RGB; None after the last."""
        if self._next >= len(self.paths):
            return None
        path = self.paths[self._next]
        self._next += 1
        bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if bgr is None:
            raise OSError(f"cannot read image {path}")
        return Capture([cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)])

    def close(self) -> None:
        """Nothing to release."""


def open_source(kind: str, where: str) -> FrameSource:
    """`camera` (index or URL), `video` (file) or `folder` (of images) at `where`."""
    if kind == "camera":
        return CameraSource(int(where) if where.isdigit() else where)
    if kind == "video":
        return VideoSource(where)
    if kind == "folder":
        return FolderSource(where)
    raise ValueError(f"unknown source {kind!r}; expected camera, video, folder or sim")
