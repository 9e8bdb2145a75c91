"""Odometry on the wire: what the robot sends reaches the step, or the step dead-reckons."""

from __future__ import annotations

import math

import pytest

from mapdream import pipeline
from mapdream_client import mapdream_pb2 as pb
from mapdream_server import codec
from tests.server.conftest import INSTRUCTION, frames, png_b64


class RecordingStep:
    """`pipeline.step` that records the odometry each call passed on."""

    def __init__(self) -> None:
        self.poses: list = []

    def __call__(self, model, sessions, new_frames, **options):
        self.poses.append(options.get("new_poses"))
        return pipeline.step(model, sessions, new_frames, **options)


def _body(images, first: int, odometry=None, reset: bool = False) -> dict:
    out = []
    for i, f in enumerate(images):
        frame = {"image": png_b64(f), "sequence": first + i}
        if odometry is not None and odometry[i] is not None:
            frame["odometry"] = dict(zip(("x_m", "z_m", "heading_rad"), odometry[i], strict=True))
        out.append(frame)
    return {
        "session_id": "odo",
        "instruction": INSTRUCTION if reset else "",
        "reset": reset,
        "frames": out,
    }


def test_json_odometry_reaches_the_step_and_the_session(serve):
    recorder = RecordingStep()
    client, service = serve(step_fn=recorder)
    poses = [(0.0, 0.0, 0.0), (0.0, -0.25, 0.0)]
    r = client.post("/step", json=_body(frames(2, 0), 0, poses, reset=True))
    assert r.status_code == 200, r.text
    assert recorder.poses[-1] == [poses]
    assert service.sessions.get("odo").state.poses == poses
    r = client.post("/step", json=_body(frames(1, 1), 2))  # none: dead reckoning
    assert r.status_code == 200, r.text
    assert recorder.poses[-1] == [None]
    assert len(service.sessions.get("odo").state.poses) == 3


def test_protobuf_odometry_reaches_the_step(serve):
    recorder = RecordingStep()
    client, _ = serve(step_fn=recorder)
    request = pb.StepRequest(session_id="odo", instruction=INSTRUCTION, reset=True)
    frame = request.frames.add(image=codec.encode_png(frames(1, 2)[0]), sequence=0)
    frame.odometry.CopyFrom(pb.Odometry(x_m=1.5, z_m=-2.0, heading_rad=0.5))
    r = client.post(
        "/step",
        content=request.SerializeToString(),
        headers={"content-type": "application/x-protobuf"},
    )
    assert r.status_code == 200, r.text
    assert recorder.poses[-1] == [[(1.5, -2.0, 0.5)]]


@pytest.mark.parametrize(
    "odometry, what",
    [([(0.0, 0.0, 0.0), None], "on all"), ([(0.0, 1e400, 0.0), (0.0, 0.0, 0.0)], "finite")],
)
def test_partial_or_non_finite_odometry_is_refused_and_changes_nothing(serve, odometry, what):
    recorder = RecordingStep()
    client, service = serve(step_fn=recorder)
    if what == "finite":  # JSON has no Inf: send it as protobuf
        request = pb.StepRequest(session_id="odo", instruction=INSTRUCTION, reset=True)
        for i, (f, p) in enumerate(zip(frames(2, 3), odometry, strict=True)):
            frame = request.frames.add(image=codec.encode_png(f), sequence=i)
            frame.odometry.CopyFrom(pb.Odometry(x_m=p[0], z_m=p[1], heading_rad=p[2]))
        assert math.isinf(request.frames[0].odometry.z_m)
        r = client.post(
            "/step",
            content=request.SerializeToString(),
            headers={"content-type": "application/x-protobuf"},
        )
    else:
        r = client.post("/step", json=_body(frames(2, 3), 0, odometry, reset=True))
    assert r.status_code == 422, r.text
    if r.headers["content-type"].startswith("application/x-protobuf"):
        message = pb.Error.FromString(r.content).message
    else:
        message = r.json()["message"]
    assert what in message
    assert recorder.poses == [] and service.sessions.get("odo") is None


def test_json_odometry_is_strict(serve):
    client, _ = serve()
    body = _body(frames(1, 4), 0, [(0.0, 0.0, 0.0)], reset=True)
    body["frames"][0]["odometry"]["x_m"] = "1.0"
    assert client.post("/step", json=body).status_code == 422
