"""Issue 5's end-to-end test: simulator episodes through the client, over HTTP and Zenoh.

The server runs on loopback with the tiny checkpoint; the client renders the episodes at
the server's frame size, sends lossless PNG frames, executes each chunk in the simulator
and asks again (the evaluator's execution policy). With greedy decoding every action, and
so every per-episode record (path, metrics), equals in-process `mapdream-trainer eval` of
the same episodes with the same checkpoint.

An untrained tiny policy answers the same chunk whatever it sees, so equal actions alone
would not prove that the robot's frames reach the model intact and in order. The second
pair of runs therefore wraps `pipeline.step`, on the server and in the evaluator alike,
with a probe that keeps the real step (session history, timings) but replaces its actions
by a hash of the exact pixels, the number of new frames and the frames seen before: one
changed pixel, a lost, repeated or reordered frame, or a mis-executed chunk sends the
agent elsewhere, and the records differ.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json

import pytest

import mapdream.pipeline
from mapdream.sim.metrics import read_records
from mapdream.sim.r2r_format import InstructionVocab, write_split
from mapdream.sim.splits import get_split, iter_split
from mapdream_client import ClientConfig, MapDreamClient
from mapdream_client.cli import main
from mapdream_client.loop import run_loop
from mapdream_client.sim import SimulatorSource
from mapdream_trainer.evaluate import EvalConfig, evaluate
from tests.client.conftest import serving

EPISODES, MAX_STEPS = 2, 45


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    """The first two val_unseen episodes (one house) written as the split's files."""
    pairs = list(iter_split(get_split("val_unseen", n_scenes=1, episodes_per_scene=EPISODES)))
    d = tmp_path_factory.mktemp("data")
    episodes = [e for e, _ in pairs]
    vocab = InstructionVocab.from_texts(e.instruction_text for e in episodes)
    write_split(d, "val_unseen", episodes, {e.episode_id: g for e, g in pairs}, vocab)
    return d


_REAL_STEP = mapdream.pipeline.step


def probe_step(
    model,
    sessions,
    new_frames,
    sampling=mapdream.pipeline.GREEDY,
    generator=None,
    return_bev=True,
    map_tokens_override=None,
    **kwargs,
):
    """`pipeline.step` whose actions are a hash of the frames and the session's position."""
    seen = [s.frames_seen for s in sessions]
    results = _REAL_STEP(
        model, sessions, new_frames, sampling, generator, return_bev, map_tokens_override,
        **kwargs,
    )  # fmt: skip
    out = []
    for result, frames, before in zip(results, new_frames, seen, strict=True):
        digest = hashlib.sha256(f"{len(frames)}:{before}:".encode())
        for frame in frames:
            digest.update(frame.tobytes())
        h = int.from_bytes(digest.digest()[:8], "little")
        chunk = (0,) if h % 29 == 0 else tuple(1 + (h >> (2 * k + 8)) % 3 for k in range(3))
        out.append(dataclasses.replace(result, actions=chunk))
    return out


def _evaluate(data_dir, checkpoint, out) -> list[dict]:
    cfg = EvalConfig(
        episodes=EPISODES, data_dir=data_dir, out=out, max_steps=MAX_STEPS, checkpoint=checkpoint
    )
    evaluate(cfg, progress=False)
    return read_records(out / "episodes.jsonl")


@pytest.fixture(scope="module")
def evaluated(data_dir, checkpoint, tmp_path_factory) -> list[dict]:
    """The in-process evaluator's records of the same episodes (greedy, same checkpoint)."""
    return _evaluate(data_dir, checkpoint, tmp_path_factory.mktemp("eval"))


@pytest.fixture(scope="module")
def probed(data_dir, checkpoint, tmp_path_factory):
    """(the evaluator's records, a server) both stepping through `probe_step`."""
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(mapdream.pipeline, "step", probe_step)  # the evaluator's step
        records = _evaluate(data_dir, checkpoint, tmp_path_factory.mktemp("probe"))
    with serving(checkpoint, step_fn=probe_step) as served:
        yield records, served


def _run_episodes(server, data_dir, transport: str):
    """The episodes through the client; (the run's summary, the records, the client)."""
    config = ClientConfig(robot_id=f"sim-{transport}", image_format="png", return_bev=False)
    if transport == "http":
        client = MapDreamClient.over_http(server.url, config)
    else:
        client = MapDreamClient.over_zenoh([server.zenoh_endpoint], config)
    with client:
        size = client.info().frame_size_px
        source = SimulatorSource("val_unseen", EPISODES, size, MAX_STEPS, data_dir)
        try:
            summary = run_loop(client, source, source.actuator())
        finally:
            source.close()
    return summary, source.records, client


@pytest.mark.parametrize("transport", ["http", "zenoh"])
def test_client_episodes_equal_in_process_evaluation(live_server, data_dir, evaluated, transport):
    summary, records, client = _run_episodes(live_server, data_dir, transport)
    assert summary.episodes == EPISODES and len(records) == EPISODES
    assert sum(len(r["actions"]) for r in evaluated) > EPISODES  # real actions, not all STOP
    for got, want in zip(records, evaluated, strict=True):
        assert got["actions"] == want["actions"], f"episode {want['episode_id']}"
        assert got == want
    assert summary.actions == sum(r["steps"] for r in evaluated)
    assert client.stats.round_trip().count == summary.steps


@pytest.mark.parametrize("transport", ["http", "zenoh"])
def test_frame_sensitive_actions_equal_in_process_evaluation(probed, data_dir, transport):
    evaluated, server = probed
    actions = [a for r in evaluated for a in r["actions"]]
    assert len(set(actions)) >= 3  # the probe really varies with what the agent sees
    summary, records, _ = _run_episodes(server, data_dir, transport)
    assert records == evaluated
    assert summary.actions == len(actions)


def test_the_cli_drives_the_simulator(live_server, data_dir, evaluated, capsys):
    argv = [
        "--sim",
        "--server",
        live_server.url,
        "--episodes",
        "1",
        "--data-dir",
        str(data_dir),
        "--episode-steps",
        str(MAX_STEPS),
        "--no-bev",
    ]
    assert main(argv) == 0
    captured = capsys.readouterr()
    lines = captured.out.strip().splitlines()
    record = json.loads(lines[-1])
    want = evaluated[0]
    assert record == {k: want[k] for k in ("episode_id", "sr", "spl", "ne", "steps")}
    # the progress line of the episode, on stderr (issue 40): id, steps, success, distance
    outcome = "success" if want["sr"] >= 1.0 else "failure"
    expected = (
        f"episode 1/1 (id {want['episode_id']}): {want['steps']} steps, {outcome}, "
        f"{want['ne']:.2f} m to goal, "
    )
    (line,) = [e for e in captured.err.splitlines() if e.startswith("episode ")]
    assert line.startswith(expected) and line.endswith(" s")
