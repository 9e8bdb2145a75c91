"""Frame sources (folder, video), actuators (print, user code) and the run video."""

from __future__ import annotations

import io
import sys
import types

import cv2
import numpy as np
import pytest

from mapdream_client.actuators import PrintActuator, cut_chunk, load_actuator
from mapdream_client.loop import run_loop
from mapdream_client.sources import FolderSource, VideoSource, open_source
from mapdream_client.video import RunVideo, compose
from tests.client.conftest import INSTRUCTION, FakeTransport, frames, response


def _write_images(folder, images) -> None:
    folder.mkdir(exist_ok=True)
    for i, rgb in enumerate(images):
        cv2.imwrite(str(folder / f"frame_{i:03d}.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))


def test_folder_source_reads_images_in_name_order_as_rgb(tmp_path):
    images = frames(3, 0, size=40)
    _write_images(tmp_path / "f", images)
    (tmp_path / "f" / "notes.txt").write_text("not an image")
    source = open_source("folder", str(tmp_path / "f"))
    assert isinstance(source, FolderSource) and not source.episodic
    got = [source.read() for _ in range(4)]
    assert got[3] is None
    for capture, rgb in zip(got[:3], images, strict=True):
        assert len(capture.frames) == 1 and np.array_equal(capture.frames[0], rgb)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        FolderSource(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="no images"):
        FolderSource(tmp_path / "empty")


def test_video_source_reads_every_frame(tmp_path):
    path = tmp_path / "walk.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 5, (64, 48))
    flat = [np.full((48, 64, 3), (40 * i, 100, 200 - 40 * i), np.uint8) for i in range(4)]
    for rgb in flat:
        writer.write(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    writer.release()
    source = VideoSource(path)
    read = []
    while (capture := source.read()) is not None:
        read.append(capture.frames[0])
    source.close()
    assert len(read) == 4 and read[0].shape == (48, 64, 3)
    for got, want in zip(read, flat, strict=True):
        assert np.abs(got.astype(int) - want).mean() < 8  # MJPG is lossy; RGB order kept
    camera = open_source("camera", str(path))  # a URL-like path opens as a stream
    assert camera.read().frames[0].shape == (48, 64, 3)
    camera.close()
    with pytest.raises(FileNotFoundError):
        VideoSource(tmp_path / "none.mp4")
    with pytest.raises(OSError, match="cannot open camera"):
        open_source("camera", str(tmp_path / "no-such-stream.mjpg"))
    with pytest.raises(ValueError, match="unknown source"):
        open_source("radar", "x")


def test_user_code_actuators_are_loaded_from_module_colon_name(monkeypatch):
    calls: list[list[str]] = []
    module = types.ModuleType("robot_user_code")
    module.drive = calls.append

    class Arm:
        def __init__(self) -> None:
            self.done: list[list[str]] = []

        def execute(self, actions) -> None:
            self.done.append(list(actions))

    module.Arm = Arm
    module.speed = 3
    monkeypatch.setitem(sys.modules, "robot_user_code", module)
    load_actuator("robot_user_code:drive").execute(("MOVE_FORWARD", "STOP"))
    assert calls == [["MOVE_FORWARD", "STOP"]]
    arm = load_actuator("robot_user_code:Arm")
    arm.execute(["TURN_LEFT"])
    assert arm.done == [["TURN_LEFT"]]
    for spec, message in [
        ("robot_user_code", "MODULE:FUNCTION"),
        ("no_such_module_xyz:f", "cannot import"),
        ("robot_user_code:missing", "has no"),
        ("robot_user_code:speed", "not callable"),
    ]:
        with pytest.raises(ValueError, match=message):
            load_actuator(spec)


def test_execution_policy_and_the_print_actuator():
    assert cut_chunk([1, 0, 2]) == ["MOVE_FORWARD", "STOP"]
    assert cut_chunk([]) == ["STOP"] and cut_chunk([2, 3, 1]) == [
        "TURN_LEFT",
        "TURN_RIGHT",
        "MOVE_FORWARD",
    ]
    out = io.StringIO()
    actuator = PrintActuator(out)
    actuator.execute(["MOVE_FORWARD", "TURN_LEFT"])
    assert out.getvalue() == "step 0: MOVE_FORWARD TURN_LEFT\n"


def test_the_loop_executes_chunks_in_order_and_stops_on_stop(tmp_path):
    from mapdream_client import MapDreamClient

    _write_images(tmp_path / "f", frames(5, 1))
    transport = FakeTransport([response(1, 1, 2), response(3), response(1, 0, 2), response(1)])
    executed: list[list[str]] = []
    with MapDreamClient(transport) as client:
        summary = run_loop(
            client, FolderSource(tmp_path / "f"), load_callable(executed), INSTRUCTION
        )
    assert executed == [
        ["MOVE_FORWARD", "MOVE_FORWARD", "TURN_LEFT"],
        ["TURN_RIGHT"],
        ["MOVE_FORWARD", "STOP"],
    ]
    assert summary.steps == 3 and summary.stopped and summary.actions == 6
    transport = FakeTransport([response(1)] * 5)
    with MapDreamClient(transport) as client:
        summary = run_loop(client, FolderSource(tmp_path / "f"), load_callable([]), INSTRUCTION, 2)
    assert summary.steps == 2 and not summary.stopped


def load_callable(sink: list[list[str]]):
    """An actuator that records its chunks."""
    from mapdream_client.actuators import CallableActuator

    return CallableActuator(sink.append)


def test_run_video_puts_the_bev_beside_the_camera(tmp_path):
    from mapdream_client.encoding import to_result

    rgb = frames(1, 2, size=64)[0]
    result = to_result(response(1, 2), 12.0, False)
    picture = compose(rgb, result, 0, height_px=128)
    assert picture.shape == (128 + 28, 128 + 128, 3)  # band + (camera | grey BEV)
    assert picture[:28].any()  # the actions were written in the band
    video = RunVideo(tmp_path / "out" / "run.mp4", fps=5, height_px=64)
    for step in range(3):
        video.write(rgb, result, step)
    video.close()
    capture = cv2.VideoCapture(str(tmp_path / "out" / "run.mp4"))
    count = int(capture.get(cv2.CAP_PROP_FRAME_COUNT))
    ok, first = capture.read()
    capture.release()
    assert ok and count == 3 and first.shape == (64 + 28, 128, 3)


def test_a_result_carries_the_gates_reach_when_the_server_sends_one():
    from mapdream_client.encoding import to_result

    assert to_result(response(1, 2), 1.0, False).goal_reach is None
    gated = response(1, 2)
    gated.goal_reach = 0.75
    assert to_result(gated, 1.0, False).goal_reach == 0.75
