"""The wire protos: the committed generated Python matches protos/, and messages round-trip."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from mapdream_client import mapdream_pb2 as pb

ROOT = Path(__file__).resolve().parents[1]
PROTO = "mapdream/v1/mapdream.proto"


def test_generated_python_is_not_stale(tmp_path):
    cmd = [sys.executable, "-m", "grpc_tools.protoc", "-I", str(ROOT / "protos")]
    cmd += [f"--python_out={tmp_path}", f"--pyi_out={tmp_path}", str(ROOT / "protos" / PROTO)]
    subprocess.run(cmd, check=True, capture_output=True)
    for name in ("mapdream_pb2.py", "mapdream_pb2.pyi"):
        fresh = (tmp_path / "mapdream" / "v1" / name).read_text()
        committed = (ROOT / "client" / "mapdream_client" / name).read_text()
        assert fresh == committed, f"{name} is stale: run scripts/gen_protos.sh"


def test_actions_keep_habitat_ids():
    assert [pb.Action.Name(i) for i in range(4)] == [
        "STOP", "MOVE_FORWARD", "TURN_LEFT", "TURN_RIGHT",
    ]  # fmt: skip


def test_a_step_round_trips_and_a_reply_is_response_or_error():
    request = pb.StepRequest(
        session_id="s1", robot_id="r1", instruction="go to the kitchen", reset=True,
        frames=[pb.Frame(image=b"\x89PNG", sequence=0, capture_time_us=1)],
        options=pb.StepOptions(return_bev=True, sampling=pb.Sampling(sample=True, seed=3)),
    )  # fmt: skip
    assert pb.StepRequest.FromString(request.SerializeToString()) == request
    reply = pb.StepReply(error=pb.Error(status=409, code="sequence_gap", message="expected 1"))
    back = pb.StepReply.FromString(reply.SerializeToString())
    assert back.WhichOneof("result") == "error" and back.error.status == 409
    ok = pb.StepReply(response=pb.StepResponse(actions=[pb.MOVE_FORWARD, pb.TURN_LEFT]))
    assert list(pb.StepReply.FromString(ok.SerializeToString()).response.actions) == [1, 2]
