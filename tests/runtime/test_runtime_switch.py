"""The runtime switch: `select_runtime(model, "ort")` and every caller's `pipeline.step`.

Through `pipeline.step` with the shipped checkpoint, ONNX Runtime gives eager torch's greedy
tokens, actions and BEV; sampled map tokens' log-probs match teacher-forced ones; the server
answers /step with `--runtime ort` and a hot swap decodes on the new weights' graphs; the
evaluator's record of an episode is the same on either runtime.
"""

from __future__ import annotations

import copy
import json
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from fastapi.testclient import TestClient

from mapdream.model.decoding import SamplingConfig
from mapdream.model.mapdream_model import MapDreamModel, build_model
from mapdream.pipeline import new_session, step, step_context
from mapdream.runtime import (
    RuntimeUnavailableError,
    check_runtime,
    runtime_name,
    runtime_of,
    select_runtime,
)
from mapdream_server import cli as server_cli
from mapdream_server.http_app import create_app
from mapdream_server.registry import ModelRegistry
from mapdream_server.service import StepService
from tests.runtime.conftest import INSTRUCTIONS
from tests.server.conftest import TOKEN, decisive, json_step, make_settings
from tests.tiny_models import tiny_config

CHECKPOINT = Path(__file__).resolve().parents[2] / "mapdream" / "checkpoints" / "default"
AUTH = {"authorization": f"Bearer {TOKEN}"}


@pytest.fixture(scope="module")
def shipped() -> MapDreamModel:
    return MapDreamModel.load(CHECKPOINT).eval()


def _frames(seed: int, steps: int, batch: int, px: int = 96) -> list[list[list[np.ndarray]]]:
    rng = np.random.default_rng(seed)
    return [
        [[rng.integers(0, 256, (px, px, 3), dtype=np.uint8)] for _ in range(batch)]
        for _ in range(steps)
    ]


def _episode(model, runtime: str, frames, **options) -> list:
    """Every step's results of a batch of sessions run through `pipeline.step` on `runtime`."""
    select_runtime(model, runtime)
    sessions = [new_session(model, text) for text in INSTRUCTIONS[: len(frames[0])]]
    try:
        return [step(model, sessions, f, **options) for f in frames]
    finally:
        select_runtime(model, "torch")


def _same(a, b) -> None:
    assert a.actions == b.actions and a.action_tokens == b.action_tokens
    assert np.array_equal(a.bev_tokens, b.bev_tokens) and np.array_equal(a.bev, b.bev)
    assert a.valid == b.valid and a.goal_reach == pytest.approx(b.goal_reach, abs=1e-5)
    np.testing.assert_allclose(a.map_logprobs, b.map_logprobs, atol=1e-4)
    np.testing.assert_allclose(a.action_logprobs, b.action_logprobs, atol=1e-4)


def test_shipped_step_on_ort_gives_torch_tokens_actions_and_bev(shipped):
    frames = _frames(seed=0, steps=5, batch=3)
    eager, ours = _episode(shipped, "torch", frames), _episode(shipped, "ort", frames)
    for eager_step, our_step in zip(eager, ours, strict=True):
        for a, b in zip(eager_step, our_step, strict=True):
            _same(a, b)
    assert any(r.actions for s in ours for r in s)  # the shipped model acts


def test_shipped_sampled_map_logprobs_match_teacher_forced(shipped):
    sampled = SamplingConfig(greedy=False, temperature=shipped.config.map_temperature)
    frames = _frames(seed=1, steps=3, batch=2)
    select_runtime(shipped, "ort")
    sessions = [new_session(shipped, text) for text in INSTRUCTIONS[:2]]
    try:
        for k, f in enumerate(frames):
            generator = torch.Generator().manual_seed(k)
            results = step(shipped, sessions, f, map_sampling=sampled, generator=generator)
            ctx = step_context(shipped, sessions)
            tokens = torch.from_numpy(np.stack([r.bev_tokens for r in results]))
            with torch.no_grad():
                forced = shipped.map_module.logprobs(ctx, tokens, sampled.temperature)
            ours = torch.from_numpy(np.stack([r.map_logprobs for r in results]))
            assert (ours - forced).abs().max().item() < 1e-4
    finally:
        select_runtime(shipped, "torch")


def test_uncovered_calls_fall_back_to_the_eager_loop(tiny_model):
    """Map guidance and dreamed maps (a group) are not covered: the step runs them eagerly
    and gives what eager torch gives."""
    frames = _frames(seed=2, steps=2, batch=2, px=32)
    tiny_model.set_map_guidance(1.0)
    try:
        eager, ours = (_episode(tiny_model, r, frames)[-1] for r in ("torch", "ort"))
        for a, b in zip(eager, ours, strict=True):
            _same(a, b)
    finally:
        tiny_model.set_map_guidance(0.0)
    tiny_model.set_map_dreams(2, 1.0)
    eager, ours = (_episode(tiny_model, r, frames)[-1] for r in ("torch", "ort"))
    for a, b in zip(eager, ours, strict=True):
        assert a.actions == b.actions and np.array_equal(a.bev_tokens, b.bev_tokens)


def test_the_switch_lives_on_the_model_and_survives_a_deepcopy(tiny_model):
    assert runtime_name(tiny_model) == "torch" and runtime_of(tiny_model) is None
    select_runtime(tiny_model, "ort")
    runtime = runtime_of(tiny_model)
    twin = copy.deepcopy(tiny_model)  # RFT's reference model is such a copy
    assert runtime_name(twin) == "ort" and runtime_of(twin) is not runtime
    frames = _frames(seed=3, steps=1, batch=1, px=32)[0]
    a = step(twin, [new_session(twin, "go")], frames)[0]
    b = step(tiny_model, [new_session(tiny_model, "go")], frames)[0]
    assert np.array_equal(a.bev_tokens, b.bev_tokens)
    select_runtime(tiny_model, "torch")
    assert runtime_of(tiny_model) is None


def test_bad_runtimes_are_clear_errors(tiny_model, monkeypatch):
    with pytest.raises(ValueError, match="unknown runtime 'onnx'; expected one of auto, torch"):
        select_runtime(tiny_model, "onnx")
    janus = SimpleNamespace(config=SimpleNamespace(backbone="janus"))
    with pytest.raises(ValueError, match="compact model only.*'janus'.*use runtime 'torch'"):
        select_runtime(janus, "ort")
    for name in ("torch", "auto"):  # eager torch serves every backbone; auto falls back to it
        select_runtime(janus, name)
        assert runtime_of(janus) is None
    threads = torch.get_num_threads()
    try:
        for n in (1, 2):  # the compact model on the CPU, at any torch thread count: ort
            torch.set_num_threads(n)
            select_runtime(tiny_model, "auto")
            assert runtime_name(tiny_model) == "ort"
    finally:
        torch.set_num_threads(threads)
    # without the runtime extra: one error naming it, and auto is torch
    monkeypatch.setitem(sys.modules, "onnxruntime", None)
    for name in ("mapdream.runtime.modules", "mapdream.runtime.ort_step"):
        monkeypatch.delitem(sys.modules, name, raising=False)
    with pytest.raises(RuntimeUnavailableError, match=r"mapdream\[runtime\]"):
        check_runtime("ort")
    select_runtime(tiny_model, "auto")
    assert runtime_name(tiny_model) == "torch"


# --- the server ---------------------------------------------------------------------------


def test_server_settings_take_the_runtime_flag_and_env(monkeypatch, capsys):
    assert server_cli.parse_settings([]).runtime == "auto"  # ort wherever it applies
    assert server_cli.parse_settings(["--runtime", "torch"]).runtime == "torch"
    assert server_cli.parse_settings(["--runtime", "ort"]).runtime == "ort"
    assert server_cli.parse_settings(["--runtime", "auto", "--device", "cuda"]).runtime == "auto"
    monkeypatch.setenv("MAPDREAM_RUNTIME", "ort")
    assert server_cli.parse_settings([]).runtime == "ort"
    for bad in (["--runtime", "onnx"], ["--runtime", "ort", "--device", "cuda"]):
        with pytest.raises(SystemExit) as exit_:
            server_cli.parse_settings(bad)
        assert exit_.value.code == 2
    assert "runtime" in capsys.readouterr().err


def test_server_without_the_extra_says_so_in_one_line(monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "onnxruntime", None)
    for name in ("mapdream.runtime.modules", "mapdream.runtime.ort_step"):
        monkeypatch.delitem(sys.modules, name, raising=False)
    code = server_cli.main(["--runtime", "ort", "--port", "0", "--zenoh-enabled", "false"])
    last = capsys.readouterr().err.strip().splitlines()[-1]  # after the settings' log line
    assert code == server_cli.CANNOT_LISTEN
    assert last.startswith("mapdream-server: runtime 'ort' needs") and "mapdream[runtime]" in last


@pytest.fixture()
def two_checkpoints(tmp_path, tokenizer) -> dict[str, Path]:
    out = {}
    for seed, version in enumerate(("v1", "v2")):
        model = build_model(tiny_config(tokenizer.vocab_size), tokenizer, seed=seed).eval()
        out[version] = decisive(model).save(tmp_path / version, version, "test")
    return out


def _eager_answer(checkpoint: Path, frame: np.ndarray) -> list[int]:
    model = MapDreamModel.load(checkpoint).eval()
    return list(step(model, [new_session(model, INSTRUCTIONS[0])], [[frame]])[0].actions)


def test_server_answers_on_ort_and_a_hot_swap_gets_new_graphs(two_checkpoints):
    settings = make_settings(two_checkpoints["v1"], runtime="ort")
    registry = ModelRegistry(settings.device, runtime=settings.runtime)
    registry.load(two_checkpoints["v1"])
    ort = registry._ort  # the one OrtRuntime every loaded model shares
    assert runtime_of(registry.live.model) is ort and ort.exports == 2  # map module, policy
    frame = np.random.default_rng(4).integers(0, 256, (48, 48, 3), dtype=np.uint8)
    with TestClient(create_app(service=StepService(settings, registry))) as client:
        for version, session in (("v1", "a"), ("v2", "b")):
            if version == "v2":
                swap = client.post(
                    "/v1/admin/checkpoint",
                    json={"path": str(two_checkpoints["v2"]), "version": "v2"},
                    headers=AUTH,
                )
                assert swap.status_code == 200, swap.text
                assert runtime_of(registry.live.model) is ort and ort.exports == 4
            r = json_step(client, session, [frame], 0, instruction=INSTRUCTIONS[0])
            assert r.status_code == 200, r.text
            body = r.json()
            assert body["model_version"] == version
            names = ["STOP", "MOVE_FORWARD", "TURN_LEFT", "TURN_RIGHT"]
            expected = [names[a] for a in _eager_answer(two_checkpoints[version], frame)]
            assert body["actions"] == expected
        back = client.post("/v1/admin/rollback", headers=AUTH)
        assert back.status_code == 200 and ort.exports == 4  # v1's graphs, found by hash


def test_the_server_runtime_auto_decodes_the_compact_model_on_ort(two_checkpoints):
    settings = make_settings(two_checkpoints["v1"], runtime="auto")
    registry = ModelRegistry(settings.device, runtime=settings.runtime)
    registry.load(two_checkpoints["v1"])
    assert runtime_name(registry.live.model) == "ort"
    eager = ModelRegistry(settings.device)  # the library default: eager torch
    eager.load(two_checkpoints["v1"])
    assert runtime_name(eager.live.model) == "torch"


# --- the evaluator ----------------------------------------------------------------------


def test_eval_cli_record_is_the_same_on_ort(tmp_path, capsys):
    from mapdream.sim.r2r_format import InstructionVocab, write_split
    from mapdream.sim.splits import get_split, iter_split
    from mapdream_trainer.cli import main

    pairs = list(iter_split(get_split("val_unseen", n_scenes=1, episodes_per_scene=1)))
    episodes = [e for e, _ in pairs]
    vocab = InstructionVocab.from_texts(e.instruction_text for e in episodes)
    write_split(
        tmp_path / "data", "val_unseen", episodes, {e.episode_id: g for e, g in pairs}, vocab
    )
    records = {}
    for runtime in ("torch", "ort"):
        out = tmp_path / runtime
        args = ["eval", "--episodes", "1", "--data-dir", str(tmp_path / "data"), "--out", str(out)]
        assert main([*args, "--runtime", runtime]) == 0
        records[runtime] = (out / "episodes.jsonl").read_text()
        assert json.loads((out / "summary.json").read_text())["runtime"] == runtime
    assert records["ort"] == records["torch"] and json.loads(records["ort"])["steps"] > 0
    with pytest.raises(SystemExit, match="--runtime .* needs the model agent"):
        main(["eval", "--agent", "random", "--runtime", "ort", "--out", str(tmp_path / "r")])
