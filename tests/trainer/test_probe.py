"""`mapdream-trainer probe`: each figure on hand-built inputs, the served states, the CLI."""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import save_file

from mapdream.model.context import StepContext
from mapdream.model.mapdream_model import MapDreamModel, build_model
from mapdream.sim.bev import BEVSpec
from mapdream.sim.env import MiniWorldSimulator
from mapdream.sim.episode import Action
from mapdream.sim.simulator import SimConfig
from mapdream_trainer import evaluate as ev
from mapdream_trainer import probe_metrics as pm
from mapdream_trainer.cli import main
from mapdream_trainer.goal_head import GoalHead
from mapdream_trainer.probe import (
    ProbeConfig,
    collect,
    drive,
    format_markdown,
    replay,
    serve,
)
from tests.server.conftest import decisive
from tests.tiny_models import random_context, tiny_config

PROBE_TABLE = Path(__file__).resolve().parents[2] / "scripts" / "probe_table.py"
M_PER_PX = 0.1  # the default BEV: 96 px over 9.6 m


def _save(tmp_path_factory, tokenizer, name: str, **overrides) -> Path:
    model = build_model(tiny_config(tokenizer.vocab_size, **overrides), tokenizer, seed=0)
    return model.eval().save(tmp_path_factory.mktemp(name) / "checkpoint", version=name)


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory, tokenizer) -> Path:
    """A saved tiny model (frames at 32 px, 96 px BEV)."""
    return _save(tmp_path_factory, tokenizer, "tiny-probe")


# --- swaps -----------------------------------------------------------------------------


@pytest.mark.parametrize("sizes", [(3, 3, 3), (5, 2, 2, 1), (4, 4), (1, 1)])
def test_donors_are_a_derangement_across_episodes(sizes):
    ids = np.repeat(np.arange(len(sizes)) + 10, sizes)
    donor = pm.donor_rows(ids, seed=0)
    assert (ids[donor] != ids).all()
    assert sorted(donor) == list(range(len(ids)))  # a permutation: each row donates once
    assert (pm.donor_rows(ids, seed=0) == donor).all()


def test_donors_are_seeded_and_work_when_one_episode_dominates():
    ids = np.repeat(np.arange(6), 4)
    assert not (pm.donor_rows(ids, 0) == pm.donor_rows(ids, 1)).all()
    ids = np.array([1] * 7 + [2] * 2)  # no derangement exists: still never the same episode
    donor = pm.donor_rows(ids, 0)
    assert (ids[donor] != ids).all()
    with pytest.raises(ValueError, match="2 or more episodes"):
        pm.donor_rows([3, 3, 3], 0)


def _posed(cfg, batch: int, seed: int) -> StepContext:
    """A random context with history poses: a history field beside `history`."""
    base = random_context(cfg, batch, seed)
    pose = torch.randn(
        batch, base.history.shape[1], 5, generator=torch.Generator().manual_seed(seed)
    )
    return dataclasses.replace(base, history_pose=pose)


def test_swaps_go_by_field_prefix_and_carry_new_history_fields(tokenizer):
    cfg = tiny_config(tokenizer.vocab_size)
    ctx, donor = _posed(cfg, 2, 0), _posed(cfg, 2, 1)
    v = pm.input_variants(ctx, donor)
    assert set(v) == {"as_served", "instruction", "current", "history", "no_history"}
    assert isinstance(v["history"], StepContext)
    for name in ("history", "history_mask", "history_pose"):
        assert torch.equal(getattr(v["history"], name), getattr(donor, name))
    for name in ("instr_ids", "instr_mask", "current"):
        assert torch.equal(getattr(v["history"], name), getattr(ctx, name))
    assert torch.equal(v["instruction"].instr_ids, donor.instr_ids)
    assert torch.equal(v["instruction"].history_pose, ctx.history_pose)
    assert torch.equal(v["current"].current, donor.current)
    assert not v["no_history"].history_mask.any() and ctx.history_mask.any()
    assert torch.equal(v["no_history"].history, ctx.history)
    with pytest.raises(ValueError, match="no field starting with 'goal'"):
        pm.swap_input(ctx, donor, "goal")


def test_contexts_cat_and_select_keep_every_field(tokenizer):
    cfg = tiny_config(tokenizer.vocab_size)
    a, b = _posed(cfg, 2, 0), _posed(cfg, 1, 1)
    both = StepContext.cat([a, b])
    assert both.batch_size == 3 and torch.equal(both.history_pose[2], b.history_pose[0])
    row = both.select(torch.tensor([1]))
    assert isinstance(row, StepContext) and torch.equal(row.history_pose, a.history_pose[1:2])


def test_teacher_forced_distribution_matches_the_logprobs(tiny_model):
    ctx = random_context(tiny_model.config, 2)
    tokens = torch.randint(
        0, tiny_model.config.bev.codebook_size, (2, tiny_model.config.bev.n_tokens)
    )
    logp = tiny_model.map_module.log_softmax(ctx, tokens)
    assert logp.shape == (2, tokens.shape[1], tiny_model.config.bev.codebook_size)
    picked = logp.gather(-1, tokens[..., None]).squeeze(-1)
    assert torch.allclose(picked, tiny_model.map_module.logprobs(ctx, tokens), atol=1e-6)


# --- pixel figures ---------------------------------------------------------------------


def _bev(occ, dist, lm) -> np.ndarray:
    return np.stack([np.asarray(c, np.uint8) for c in (occ, dist, lm)], -1)[None]


def test_pixel_sets_split_current_view_history_and_unobserved():
    gt = _bev([[0, 255], [255, 128]], [[0, 100], [50, 0]], [[0, 0], [0, 0]])
    view = _bev([[0, 128], [128, 128]], [[0] * 2] * 2, [[0] * 2] * 2)
    sets = pm.pixel_sets(gt, view)
    assert sets["current"][0].tolist() == [[True, False], [False, False]]
    assert sets["history_only"][0].tolist() == [[False, True], [True, False]]
    assert sets["observed"][0].tolist() == [[True, True], [True, False]]
    assert sets["unobserved"][0].tolist() == [[False, False], [False, True]]


def test_observed_patches_are_those_mostly_observed_in_token_order():
    gt = np.full((1, 4, 4, 3), 128, np.uint8)  # 2 x 2 patches of 2 x 2 px
    gt[0, 0:2, 2:4, 0] = 255  # the top-right patch wholly observed
    gt[0, 2, 0, 0] = 0  # a quarter of the bottom-left one: not mostly
    gt[0, 2:4, 2:4, 0] = 0
    gt[0, 3, 3, 0] = 128  # three quarters of the bottom-right one
    assert pm.observed_patches(gt, 2).tolist() == [[False, True, False, True]]
    with pytest.raises(ValueError, match="does not split"):
        pm.observed_patches(gt, 3)


def test_pixel_metrics_on_known_maps():
    gt = _bev([[0, 255, 255, 128]], [[0, 200, 100, 0]], [[255, 255, 0, 0]])
    # occupancy grey levels off the GT levels: 60 is blocked, 64..191 unobserved, 200 free
    pred = _bev([[60, 200, 100, 128]], [[9, 150, 100, 0]], [[200, 0, 130, 0]])
    everywhere = np.ones((1, 1, 4), bool)
    m = pm.pixel_metrics(pred, gt, everywhere)
    assert m["pixels"] == 4
    assert m["occupancy_accuracy"] == pytest.approx(3 / 4)  # the 100 is "unobserved", GT free
    assert m["distance_mae"] == pytest.approx((50 + 0) / 2 / 255)  # only GT distance > 0
    assert m["landmark_iou"] == pytest.approx(1 / 3)  # both at 0; 1 and 2 in one map only
    first = np.array([[[True, False, False, False]]])
    assert pm.pixel_metrics(pred, gt, first) == {
        "pixels": 1, "occupancy_accuracy": 1.0, "distance_mae": None, "landmark_iou": 1.0,
    }  # fmt: skip
    none = np.zeros_like(everywhere)
    assert set(pm.pixel_metrics(pred, gt, none).values()) == {0, None}
    # one map against every state (the constant baselines)
    two = np.concatenate([gt, gt])
    assert pm.pixel_metrics(gt, two, np.ones((2, 1, 4), bool))["occupancy_accuracy"] == 1.0


def test_median_map_and_most_frequent_codes():
    maps = np.stack([np.full((2, 2, 3), v, np.uint8) for v in (0, 128, 255)])
    assert (pm.median_map(maps) == 128).all() and pm.median_map(maps).shape == (1, 2, 2, 3)
    tokens = torch.tensor([[1, 5, 2], [1, 4, 2], [3, 4, 7], [3, 5, 7]])
    assert pm.most_frequent_codes(tokens).tolist() == [[1, 4, 2]]  # ties: the lowest code
    free = pm.free_everywhere(pm.median_map(maps))
    assert (free[..., 0] == 255).all() and (free[..., 1:] == 128).all()


def test_nearest_code_cosine():
    codebook = torch.tensor([[1.0, 0.0], [0.8, 0.6], [0.0, 2.0]])
    assert pm.nearest_code_cosine(codebook).tolist() == pytest.approx([0.8, 0.8, 0.6])


# --- goal direction --------------------------------------------------------------------


def _field(fn, size: int = 96) -> np.ndarray:
    """A distance channel from fn(right_m, ahead_m) (agent at the centre, facing up)."""
    v, u = np.mgrid[0:size, 0:size] + 0.5
    right, ahead = (u - size / 2) * M_PER_PX, (size / 2 - v) * M_PER_PX
    return np.clip(np.round(fn(right, ahead)), 1, 255).astype(np.uint8)


@pytest.mark.parametrize(
    ("text", "side"),
    [
        ("Turn to your left, go out of the bathroom.", "left"),
        ("Make a right. Go along the hallway.", "right"),
        ("turn left and enter the kitchen", "left"),
        ("Go out of the office, then turn right.", None),  # the turn is not the opening
        ("Walk out of the kitchen.", None),
        ("Turn around and pass the bathroom on your right.", None),
        ("Go along the hallway and go through the first door on the left.", None),
        ("Turn around to face the other way, then turn left.", None),
    ],
)
def test_opening_side_reads_only_a_first_clause_turn(text, side):
    assert pm.opening_side(text) == side


def test_goal_direction_points_at_the_brightest_nearby_pixels():
    ahead = _field(lambda r, a: 128 + 20 * a)
    assert pm.goal_direction_deg(ahead, M_PER_PX) == pytest.approx(0.0, abs=1.0)
    right = _field(lambda r, a: 128 + 20 * r)
    assert pm.goal_direction_deg(right, M_PER_PX) == pytest.approx(90.0, abs=1.0)
    behind_left = _field(lambda r, a: 128 - 20 * (r + a))
    assert pm.goal_direction_deg(behind_left, M_PER_PX) == pytest.approx(-135.0, abs=1.0)
    # a brighter spot beyond 2.5 m is not looked at; a blocked (0) region is not either
    far = ahead.copy()
    far[48, 90:] = 255  # 4.2 m to the right
    assert pm.goal_direction_deg(far, M_PER_PX) == pytest.approx(0.0, abs=1.0)
    blocked = ahead.copy()
    blocked[:48] = 0  # everything ahead untraversable: the brightest left are at the sides
    assert abs(pm.goal_direction_deg(blocked, M_PER_PX)) > 45
    assert pm.goal_direction_deg(np.zeros((96, 96), np.uint8), M_PER_PX) is None


def test_goal_direction_hits_skip_states_without_a_gt_direction():
    ahead, right = _field(lambda r, a: 128 + 20 * a), _field(lambda r, a: 128 + 20 * r)
    ahead_right = _field(lambda r, a: 128 + 20 * (r + a))
    gt = np.stack([ahead, right, np.zeros_like(ahead)])
    pred = np.stack([ahead_right, ahead, ahead])
    hits, skipped = pm.goal_direction_hits(pred, gt, M_PER_PX)
    assert (hits, skipped) == ([True, False], 1)  # 45 deg counts, 90 does not
    no_dir = np.zeros_like(gt[:1])
    assert pm.goal_direction_hits(no_dir, gt, M_PER_PX) == ([False, False], 1)
    assert pm.straight_ahead_hits(gt, M_PER_PX) == [True, False]
    assert pm.angle_deg(170.0, -170.0) == pytest.approx(20.0)
    assert pm.angle_deg(-90.0, 90.0) == pytest.approx(180.0)


# --- the simulator hook and the served states -------------------------------------------


def test_current_view_is_part_of_the_gt_map(pairs):
    sim = MiniWorldSimulator(SimConfig(rgb=False), bev_spec=BEVSpec())
    episode, _ = pairs[0]
    sim.reset(episode)
    for _ in range(12):  # turn around: what was seen first is now behind, history only
        sim.step(Action.TURN_LEFT)
    gt, view = sim.ground_truth_bev(), sim.current_view_bev()
    observed, current = gt[..., 0] != 128, view[..., 0] != 128
    assert current.any() and not (current & ~observed).any()
    assert (observed & ~current).sum() > current.sum() / 2
    # where both saw a pixel they agree, and the distance and landmark channels are the GT's
    assert (gt[current] == view[current]).all()
    assert (gt[..., 1:] == view[..., 1:]).all()


def test_serve_gives_the_contexts_the_step_conditioned_on(pairs, tiny_model):
    from mapdream.model.decoding import GREEDY

    cfg = tiny_model.config
    sim = MiniWorldSimulator(SimConfig(rgb_size_px=32), bev_spec=BEVSpec())
    every = 5
    states = [s for e, g in pairs for s in replay(sim, e, g, every, cfg.chunk_actions)]
    sim.close()
    lengths = [len(g.actions) for _, g in pairs]  # the last action is STOP
    assert len(states) == sum(math.ceil(n / every) for n in lengths)
    assert [len(s.frames) for s in states[:3]] == [1, every, every]
    served = serve(tiny_model, states)
    first = states[0].episode_id
    for r, (s, sv) in enumerate(zip(states[:3], served[:3], strict=True)):
        assert s.episode_id == first
        frames_before = r * every  # every earlier frame is in the history
        slots = min(frames_before, cfg.history_frames) * cfg.frame.history_grid**2
        assert int(sv.ctx.history_mask.sum()) == slots
        regenerated = tiny_model.map_module.generate(sv.ctx, GREEDY).tokens[0]
        assert regenerated.tolist() == sv.tokens.tolist()
        assert sv.bev.shape == (96, 96, 3)


def test_drive_probes_the_models_own_run_and_serves_what_it_did(pairs, tiny_model, monkeypatch):
    model, cfg = decisive(tiny_model), tiny_model.config
    chunks, act = [], ev.ModelAgent.act

    def recording(self, observations):
        chunks.append(act(self, observations))
        return chunks[-1]

    monkeypatch.setattr(ev.ModelAgent, "act", recording)
    sim = MiniWorldSimulator(SimConfig(rgb_size_px=32, max_steps=30), bev_spec=BEVSpec())
    e, g = pairs[0]
    states = drive(sim, model, e, g, 2, cfg.chunk_actions)
    _, decisions = ev.run_episode(sim, ev.ModelAgent(model, sim, False, 0), e, g)
    sim.close()
    driven, evaluated = chunks[:decisions], chunks[decisions:]
    assert driven == evaluated and decisions > 2  # the evaluator's run, decision by decision
    assert [s.t for s in states] == list(range(0, decisions, 2))
    assert sum(len(s.frames) for s in states) <= 1 + sum(len(c) or 1 for c in driven)
    served = serve(model, states)  # re-served, each state chooses what the run chose there
    assert [sv.first_action for sv in served] == [(driven[s.t] or [0])[0] for s in states]
    with pytest.raises(ValueError, match="--driver needs --drive"):
        ProbeConfig(driver=Path("x"))


def test_a_driver_drives_and_the_probed_checkpoint_is_served_its_states(
    data_dir, checkpoint, tmp_path
):
    other = tmp_path / "other"
    decisive(MapDreamModel.load(checkpoint)).save(other, "driver", "test")
    cfg = dict(checkpoint=checkpoint, episodes=1, every=2, data_dir=data_dir, drive=True)
    by_driver = collect(ProbeConfig(**cfg, driver=other), MapDreamModel.load(checkpoint), False)
    own = collect(ProbeConfig(**cfg, driver=other), MapDreamModel.load(other), False)
    # the same states whichever model is served them: the driver's run
    assert [s.t for s in by_driver[0]] == [s.t for s in own[0]] and len(own[0]) > 1
    assert all((a.gt_bev == b.gt_bev).all() for a, b in zip(by_driver[0], own[0], strict=True))


# --- the command -----------------------------------------------------------------------


def _run(capsys, *argv: str) -> dict:
    assert main(["probe", *argv, "--json"]) == 0
    printed = capsys.readouterr()
    assert "probe val_unseen" not in printed.err  # no progress bar where stderr is no terminal
    return json.loads(printed.out)


def test_cli_reports_every_figure_in_range(checkpoint, data_dir, pairs, tmp_path, capsys):
    argv = ["--checkpoint", str(checkpoint), "--data-dir", str(data_dir), "--episodes", "2"]
    report = _run(capsys, *argv, "--every", "6", "--out", str(tmp_path / "p"))
    assert json.loads((tmp_path / "p" / "probe.json").read_text()) == report
    md = (tmp_path / "p" / "probe.md").read_text()
    assert "| map module, GT map tokens |" in md and "| generated | history_only |" in md
    assert report["states"] == sum(math.ceil(len(g.actions) / 6) for _, g in pairs)
    assert (report["episodes"], report["every"], report["model_version"]) == (2, 6, "tiny-probe")
    for module in ("map", "policy"):
        s = report["sensitivity"][module]
        assert s["nll"] > 0
        assert set(s["delta"]) == {"instruction", "current", "history", "no_history"}
    kinds = {"generated", "gt_tokens", "constant", "most_frequent_code", "free_everywhere"}
    kinds.add("instruction_swapped")
    assert set(report["pixels"]) == kinds
    for sets in report["pixels"].values():
        assert set(sets) == {"current", "history_only", "observed", "unobserved"}
        assert (
            sets["current"]["pixels"] + sets["history_only"]["pixels"]
            == (sets["observed"]["pixels"])
        )
        for m in sets.values():
            for key in ("occupancy_accuracy", "distance_mae", "landmark_iou"):
                assert m[key] is None or 0.0 <= m[key] <= 1.0
    g = report["goal_direction"]
    assert g["states"] + g["skipped"] == report["states"]
    assert set(g["accuracy"]) == kinds | {"straight_ahead"}
    t = report["tokens"]
    assert 0 < t["codes_in_use"] <= t["codebook_size"] == 64
    assert -1.0 <= t["median_nearest_code_cosine"] <= 1.0
    for key in ("teacher_forced_accuracy", "free_running_accuracy", "most_frequent_code_accuracy"):
        assert 0.0 <= t[key] <= 1.0
    effect, kinds_swap = report["instruction_effect"], ("generated", "instruction_swapped")
    for name in ("observed", "unobserved"):
        served, swapped = (report["pixels"][k][name]["distance_mae"] for k in kinds_swap)
        assert effect["distance_mae_ratio"][name] == pytest.approx(swapped / served)
    goal = [g["accuracy"][k] for k in kinds_swap]
    assert effect["goal_direction_points"] == pytest.approx(100 * (goal[1] - goal[0]))
    assert "another episode's instruction" in md
    o = report["opening_turn"]
    assert set(o) == {"episodes", "policy_turns_that_way", "map_goal_on_that_side",
                      "expert_turns_that_way"}  # fmt: skip
    assert o["episodes"] == sum(pm.opening_side(e.instruction_text) is not None for e, _ in pairs)
    assert "open with a left or right turn" in md
    agreement = report["first_action_agreement"]
    assert set(agreement) == {"generated", "gt", "shuffled", "constant", "gt_observed",
                              "gt_unobserved"}  # fmt: skip
    assert all(0.0 <= v <= 1.0 for v in report["first_action_agreement"].values())
    assert report["skipped"] == []
    again = _run(capsys, *argv, "--every", "6")  # deterministic
    assert {**again, "wall_s": 0} == {**report, "wall_s": 0}


def _straight_ahead_head(path: Path, d_model: int) -> Path:
    """A goal head that always says "straight ahead": (right, ahead) = (0, 1)."""
    head = GoalHead(d_model)
    with torch.no_grad():
        head.net[2].weight.zero_()
        head.net[2].bias.copy_(torch.tensor([0.0, 1.0]))
    save_file(head.state_dict(), path)
    return path


def test_goal_head_figures_on_a_head_that_always_says_ahead(
    checkpoint, data_dir, pairs, tmp_path, capsys
):
    d_model = MapDreamModel.load(checkpoint).config.map_module.d_model
    head = _straight_ahead_head(tmp_path / "goal_head.safetensors", d_model)
    argv = ["--checkpoint", str(checkpoint), "--data-dir", str(data_dir), "--episodes", "2"]
    report = _run(capsys, *argv, "--every", "6", "--goal-head", str(head), "--out", str(tmp_path))
    h, goal = report["goal_head"], report["goal_direction"]
    assert h["states"] == goal["states"]
    ahead = goal["accuracy"]["straight_ahead"]
    assert h["accuracy"] == {"as_served": ahead, "instruction_swapped": ahead}
    assert h["instruction_swapped_points"] == 0
    sides = [pm.opening_side(e.instruction_text) for e, _ in pairs]
    assert h["opening_turn_episodes"] == report["opening_turn"]["episodes"] > 0
    right = [s for s in sides if s is not None]  # 0 deg is not left of ahead: right only
    assert h["opening_turn_on_that_side"] == right.count("right") / len(right)
    assert "goal head on the map module's BOS state" in (tmp_path / "probe.md").read_text()
    plain = _run(capsys, *argv, "--every", "6")
    assert plain["goal_head"] is None


def test_goal_head_that_does_not_fit_fails_cleanly(
    checkpoint, tmp_path, tmp_path_factory, tokenizer
):
    argv = ["probe", "--checkpoint", str(checkpoint), "--episodes", "1", "--goal-head"]
    with pytest.raises(SystemExit, match="no file .*goal-loss-weight"):
        main([*argv, str(tmp_path / "missing.safetensors")])
    wrong = _straight_ahead_head(tmp_path / "wide.safetensors", 7)
    with pytest.raises(SystemExit, match="not a goal head of this map module"):
        main([*argv, str(wrong)])
    no_map = _save(tmp_path_factory, tokenizer, "tiny-no-map-head", use_map=False)
    with pytest.raises(SystemExit, match="no map module"):
        main(["probe", "--checkpoint", str(no_map), "--episodes", "1", "--goal-head", str(wrong)])


def test_probe_table_puts_reports_side_by_side(checkpoint, data_dir, tmp_path, capsys):
    argv = ["--checkpoint", str(checkpoint), "--data-dir", str(data_dir), "--episodes", "2"]
    report = _run(capsys, *argv, "--every", "6", "--out", str(tmp_path / "a"))
    (tmp_path / "old").mkdir()  # a report from before the instruction-effect figures
    old = {k: v for k, v in report.items() if k not in ("instruction_effect", "opening_turn")}
    (tmp_path / "old" / "probe.json").write_text(json.dumps(old))
    spec = importlib.util.spec_from_file_location("probe_table", PROBE_TABLE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    assert module.main([str(tmp_path / "a"), str(tmp_path / "old")]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0] == "| figure | a | old |" and len(lines) == 2 + len(module.ROWS)
    nll = next(line for line in lines if line.startswith("| map NLL"))
    cell = f"{report['sensitivity']['map']['nll']:.3f}"
    assert nll == f"| map NLL of the GT tokens | {cell} | {cell} |"
    swapped = report["pixels"]["instruction_swapped"]["observed"]["landmark_iou"]
    landmark = next(line for line in lines if "landmark IoU, observed, instruction" in line)
    assert landmark.split(" | ")[1] == f"{swapped:.3f}"
    points = next(line for line in lines if "goal direction, points" in line)
    assert points.endswith(" | - |")  # the old report has no such figure
    with pytest.raises(SystemExit, match="not found"):
        module.main([str(tmp_path / "missing")])


def test_cli_on_a_no_map_checkpoint_says_what_it_skipped(
    tmp_path_factory, tokenizer, data_dir, capsys
):
    ckpt = _save(tmp_path_factory, tokenizer, "tiny-no-map", use_map=False)
    report = _run(capsys, "--checkpoint", str(ckpt), "--data-dir", str(data_dir),
                  "--episodes", "2", "--every", "20")  # fmt: skip
    assert report["use_map"] is False and report["sensitivity"]["map"] is None
    assert report["pixels"] is None and report["tokens"] is None
    assert report["instruction_effect"] is None
    assert list(report["first_action_agreement"]) == ["no_map"]
    assert report["sensitivity"]["policy"]["nll"] > 0
    assert "use_map False" in report["skipped"][0]


def test_cli_fails_cleanly(tmp_path, monkeypatch, capsys):
    with pytest.raises(SystemExit, match="not there"):
        main(["probe", "--checkpoint", str(tmp_path / "nope"), "--episodes", "1"])
    monkeypatch.setattr(ev, "DEFAULT_CHECKPOINT", tmp_path / "missing")
    with pytest.raises(SystemExit, match="default checkpoint .* not there"):
        main(["probe", "--episodes", "1"])
    with pytest.raises(SystemExit, match="unknown split 'val_nowhere'; expected one of"):
        main(["probe", "--split", "val_nowhere"])
    with pytest.raises(SystemExit, match="--every and --batch must be >= 1"):
        main(["probe", "--every", "0"])
    with pytest.raises(SystemExit) as err:
        main(["probe", "--help"])
    help_text = capsys.readouterr().out
    assert err.value.code == 0
    for figure in ("sensitivity", "pixels", "goal", "tokens", "first action"):
        assert f"  {figure}  " in help_text


def test_a_gated_checkpoint_reports_its_gate_where_the_policy_would_stop(
    tmp_path_factory, tokenizer, data_dir, capsys
):
    model = build_model(tiny_config(tokenizer.vocab_size, stop_gate=True), tokenizer, seed=0)
    gated = model.eval().save(tmp_path_factory.mktemp("gated") / "checkpoint", version="gated")
    argv = ["--checkpoint", str(gated), "--data-dir", str(data_dir), "--episodes", "2"]
    report = _run(capsys, *argv, "--every", "3")
    g = report["stop_gate"]
    assert g["threshold"] == 0.5 and g["states"] == report["states"]
    assert 0 <= g["near"] <= g["states"] and 0 <= g["policy_stops_near"] <= g["policy_stops"]
    for key in ("all", "at_policy_stops"):  # None where the states are all near or all far
        if g[key] is not None:
            assert 0.0 <= g[key]["auc"] <= 1.0 and 0.0 <= g[key]["far_vetoed"] <= 1.0
    assert g["all"] is not None  # a replay ends at the goal and starts far from it
    assert 0.0 <= report["first_action_agreement"]["ungated"] <= 1.0
    assert "| where the policy would STOP |" in format_markdown(report)
