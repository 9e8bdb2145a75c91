"""Every malformed checkpoint is refused with 422 `bad_checkpoint`; the old model serves on.

The variants (tests/server/corrupt.py) keep the manifest consistent with the broken files,
so the loader's own checks must catch them: safetensors headers that lie, links, paths in
the manifest, non-finite weights, a warm-up whose outputs overflow. One test runs a real
uvicorn server on loopback (`live_http`): a refusal leaves the keep-alive connection usable.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import httpx
import pytest

from mapdream_client import mapdream_pb2 as pb
from mapdream_server.errors import StepError
from tests.server.conftest import (
    INSTRUCTION,
    TOKEN,
    frames,
    json_step,
    png_b64,
)
from tests.server.corrupt import VARIANTS, corrupt_copy

AUTH = {"authorization": f"Bearer {TOKEN}"}


def _load(client, path, version=""):
    return client.post(
        "/v1/admin/checkpoint", json={"path": str(path), "version": version}, headers=AUTH
    )


@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_a_malformed_checkpoint_is_refused_and_v1_answers_the_next_step(
    serve, checkpoints, tmp_path, variant
):
    client, service = serve()
    bad = corrupt_copy(checkpoints["v2"], tmp_path / variant, variant)
    r = _load(client, bad)
    assert r.status_code == 422, r.text
    assert r.json()["code"] == "bad_checkpoint"
    step = json_step(client, "after", frames(1, 0), 0, INSTRUCTION)
    assert step.status_code == 200 and step.json()["model_version"] == "v1"
    assert service.registry.live.version == "v1" and service.registry.previous is None


def test_the_same_refusal_over_the_announcement_door(serve, checkpoints, tmp_path):
    """What the Zenoh bridge calls: the CheckpointResult carries 422, not 500 internal."""
    _, service = serve()
    bad = corrupt_copy(checkpoints["v2"], tmp_path / "t", "truncated")
    with pytest.raises(StepError) as info:
        service.announce(pb.CheckpointAnnouncement(path=str(bad), token=TOKEN))
    assert (info.value.status, info.value.code) == (422, "bad_checkpoint")


def test_checkpoint_root_confines_admin_loads(serve, checkpoints, tmp_path):
    root = checkpoints["v2"].parent  # tmp_path: holds v1 and v2
    client, _ = serve(checkpoint_root=root / "inside")
    (root / "inside").mkdir()
    (root / "inside" / "link-out").symlink_to(checkpoints["v2"], target_is_directory=True)
    for path in ("../v2", str(checkpoints["v2"]), "link-out", "/etc"):
        r = _load(client, path)
        assert r.status_code == 422 and "outside checkpoint_root" in r.json()["message"], path
    (root / "inside" / "v2").symlink_to(Path("..") / "v2")  # resolves outside: refused too
    assert _load(client, "v2").status_code == 422
    (root / "inside" / "v2").unlink()
    shutil.copytree(checkpoints["v2"], root / "inside" / "v2")
    ok = _load(client, "v2")  # relative to the root
    assert ok.status_code == 200 and ok.json()["model_version"] == "v2"
    assert _load(client, "x\x00y").status_code == 422


def test_a_refusal_keeps_the_keep_alive_connection_usable(live_http, checkpoints, tmp_path):
    url, _ = live_http
    transport = httpx.HTTPTransport()
    with httpx.Client(base_url=url, transport=transport, timeout=30) as client:
        for variant in sorted(VARIANTS):
            bad = corrupt_copy(checkpoints["v2"], tmp_path / variant, variant)
            assert _load(client, bad).status_code == 422
            body = {
                "session_id": f"s-{variant}",
                "instruction": INSTRUCTION,
                "frames": [{"image": png_b64(frames(1, 0)[0]), "sequence": 0}],
            }
            step = client.post("/step", json=body)  # the same connection: no reset
            assert step.status_code == 200 and step.json()["model_version"] == "v1"
        pool = transport._pool
        assert len(pool.connections) == 1  # one keep-alive connection served all of them
