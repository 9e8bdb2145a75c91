"""VLN-CE metrics on hand-made trajectories, exact DTW, and the episodes.jsonl record."""

from __future__ import annotations

import json
import math
import random

import numpy as np
import pytest

from mapdream.sim.episode import Action, Episode, EpisodeGT
from mapdream.sim.metrics import (
    METRIC_UUIDS,
    RECORD_KEYS,
    SPL,
    EpisodeInfo,
    EpisodeMetrics,
    NavState,
    PathLength,
    Success,
    build_record,
    dtw_distance,
    evaluate_trajectory,
    read_records,
    summarize,
    write_records,
)

F, L, R, S = "MOVE_FORWARD", "TURN_LEFT", "TURN_RIGHT", "STOP"
GOAL = (5.0, 0.0, 0.0)
# the reference path: start at the origin, 1 m steps along +x to the goal
GT = [(float(x), 0.0, 0.0) for x in range(6)]


def dist(p: tuple[float, float, float]) -> float:
    """Open floor: the geodesic distance to GOAL is the Euclidean one."""
    return math.dist(p, GOAL)


def walk(positions: list[tuple[float, float, float]], actions: list[str]) -> dict[str, float]:
    return evaluate_trajectory(positions, [dist(p) for p in positions], actions, GT, 5.0)


def xs(*values: float) -> list[tuple[float, float, float]]:
    return [(float(x), 0.0, 0.0) for x in values]


def naive_dtw(a: list, b: list) -> float:
    """Textbook O(nm) DTW in pure python, the reference for the vectorised one."""
    n, m = len(a), len(b)
    d = [[math.inf] * (m + 1) for _ in range(n + 1)]
    d[0][0] = 0.0
    for i in range(1, n + 1):
        for j in range(1, m + 1):
            cost = math.dist(a[i - 1], b[j - 1])
            d[i][j] = cost + min(d[i - 1][j], d[i][j - 1], d[i - 1][j - 1])
    return d[n][m]


def test_straight_line_success() -> None:
    m = walk(xs(0, 1, 2, 3, 3), [F, F, F, S])
    assert m["sr"] == 1.0 and m["osr"] == 1.0
    assert m["ne"] == pytest.approx(2.0)
    assert m["path_length_m"] == pytest.approx(3.0)
    assert m["steps"] == 4.0  # STOP counts
    assert m["spl"] == pytest.approx(1.0)  # 5 / max(3, 5)
    # agent 0..3 matches gt 0..3 at no cost; gt 4 and 5 fall back on agent 3: DTW = 1 + 2
    assert m["ndtw"] == pytest.approx(math.exp(-3.0 / (6 * 3.0)))
    assert m["sdtw"] == pytest.approx(m["ndtw"])
    assert list(m) == list(METRIC_UUIDS)


def test_stop_beyond_success_distance_fails() -> None:
    m = walk(xs(0, 1, 1), [F, S])
    assert m["ne"] == pytest.approx(4.0)
    assert m["sr"] == m["osr"] == m["spl"] == m["sdtw"] == 0.0
    assert m["ndtw"] > 0.0  # SDTW is zero through SR, not through nDTW


def test_success_distance_is_strict_like_habitat() -> None:
    assert walk(xs(0, 1, 2, 2), [F, F, S])["sr"] == 0.0  # d = 3.0 exactly
    assert walk(xs(0, 1, 2, 2), [F, F, S])["osr"] == 0.0
    assert walk(xs(0, 2.001, 2.001), [F, S])["sr"] == 1.0


def test_no_stop_is_not_success() -> None:
    m = walk(xs(0, 1, 2, 3), [F, F, F])
    assert m["sr"] == m["spl"] == m["sdtw"] == 0.0
    assert m["osr"] == 1.0 and m["ne"] == pytest.approx(2.0) and m["steps"] == 3.0


def test_oracle_success_but_final_failure() -> None:
    positions = xs(0, 1, 2, 3, 4, 4, 4, 3, 2, 1, 1)
    m = walk(positions, [F, F, F, F, L, L, F, F, F, S])
    assert m["osr"] == 1.0 and m["sr"] == 0.0
    assert m["ne"] == pytest.approx(4.0)
    assert m["path_length_m"] == pytest.approx(7.0)
    assert m["steps"] == 10.0


def test_oracle_success_counts_the_start() -> None:
    m = evaluate_trajectory(xs(0, -5, -5), [2.0, 7.0, 7.0], [F, S], GT, 2.0)
    assert m["osr"] == 1.0 and m["sr"] == 0.0


def test_spl_with_detour() -> None:
    positions = [(0.0, 0.0, 0.0), (0.0, 0.0, 1.0), (0.0, 0.0, 2.0), (0.0, 0.0, 2.0)]
    positions += [(float(x), 0.0, 2.0) for x in range(1, 5)] + [(4.0, 0.0, 2.0)]
    m = walk(positions, [F, F, L, F, F, F, F, S])
    assert m["sr"] == 1.0 and m["ne"] == pytest.approx(math.sqrt(5.0))
    assert m["path_length_m"] == pytest.approx(6.0)
    assert m["spl"] == pytest.approx(5.0 / 6.0)


def test_spl_start_on_goal_is_one() -> None:
    # 0 / max(0, 0): habitat would give NaN; a perfect zero-length episode scores 1
    m = evaluate_trajectory(xs(0, 0), [0.0, 0.0], [S], xs(0), 0.0)
    assert m["spl"] == 1.0 and m["ndtw"] == 1.0 and m["sdtw"] == 1.0


def test_ndtw_is_one_on_the_reference_path() -> None:
    positions = xs(0, 1, 1, 1, 2, 3, 4, 5, 5)
    m = walk(positions, [F, L, R, F, F, F, F, S])
    assert m["ndtw"] == pytest.approx(1.0) and m["sdtw"] == pytest.approx(1.0)


def test_ndtw_tiny_case_skips_turns_in_place() -> None:
    gt = [(0.0, 0.0, 0.0), (1.0, 0.0, 0.0)]
    a0, a1, a2 = gt[0], (0.0, 0.0, 1.0), gt[1]
    positions = [a0, a1, a1, a1, a2, a2]
    distances = [math.dist(p, a2) for p in positions]
    m = evaluate_trajectory(positions, distances, [F, L, L, F, S], gt, 1.0)
    # deduplicated path a0 a1 a2 vs g0 g1: D = [[0, 1], [1, √2], [2, 1]] -> DTW = 1
    assert m["ndtw"] == pytest.approx(math.exp(-1.0 / (2 * 3.0)))
    assert m["sdtw"] == pytest.approx(m["ndtw"])
    # keeping the turns' repeated a1 would cost 3 (VLN-CE drops them too)
    assert dtw_distance([a0, a1, a1, a1, a2], gt) == pytest.approx(3.0)
    assert dtw_distance([a0, a1, a2], gt) == pytest.approx(1.0)


@pytest.mark.parametrize("seed", range(20))
def test_dtw_matches_naive_reference(seed: int) -> None:
    rng = random.Random(seed)
    n, m = rng.randint(1, 25), rng.randint(1, 25)
    a = [tuple(rng.uniform(-5, 5) for _ in range(3)) for _ in range(n)]
    b = [tuple(rng.uniform(-5, 5) for _ in range(3)) for _ in range(m)]
    assert dtw_distance(a, b) == pytest.approx(naive_dtw(a, b), rel=1e-9, abs=1e-9)
    assert dtw_distance(b, a) == pytest.approx(naive_dtw(a, b), rel=1e-9, abs=1e-9)


def test_episode_metrics_step_by_step() -> None:
    em = EpisodeMetrics()
    with pytest.raises(ValueError, match="reset"):
        em.update(NavState((1.0, 0.0, 0.0), 4.0, F))
    em.reset(EpisodeInfo(5.0, tuple(GT)), NavState((0.0, 0.0, 0.0), 5.0))
    assert em.get_metrics()["osr"] == 0.0 and em.get_metrics()["steps"] == 0.0
    for x in (1.0, 2.0, 3.0):
        em.update(NavState((x, 0.0, 0.0), 5.0 - x, Action.MOVE_FORWARD))
    assert em.get_metrics()["osr"] == 1.0 and em.get_metrics()["sr"] == 0.0
    em.update(NavState((3.0, 0.0, 0.0), 2.0, Action.STOP))
    assert em.get_metrics() == pytest.approx(walk(xs(0, 1, 2, 3, 3), [F, F, F, S]))
    with pytest.raises(ValueError, match="STOP"):
        em.update(NavState((4.0, 0.0, 0.0), 1.0, F))


def test_single_measures_follow_habitat_protocol() -> None:
    sr, pl = Success(), PathLength()
    measures = (sr, pl, SPL(sr, pl))  # dependencies first, as EpisodeMetrics orders them
    for m in measures:
        m.reset_metric(EpisodeInfo(2.0, tuple(GT)), NavState((0.0, 0.0, 0.0), 2.0))
    for state in (NavState((0.0, 0.0, 4.0), 2.0, F), NavState((0.0, 0.0, 4.0), 2.0, S)):
        for m in measures:
            m.update_metric(state)
        if not state.stop_called:
            assert sr.get_metric() == 0.0  # close but no STOP yet
    assert [m.get_metric() for m in measures] == pytest.approx([1.0, 4.0, 0.5])
    assert [m.uuid for m in measures] == ["sr", "path_length_m", "spl"]


def test_stop_before_the_end_is_rejected() -> None:
    with pytest.raises(ValueError, match="STOP"):
        walk(xs(0, 0, 1), [S, F])


def test_bad_inputs_are_rejected() -> None:
    with pytest.raises(ValueError, match="unknown action"):
        walk(xs(0, 1), ["JUMP"])
    with pytest.raises(ValueError, match="finite"):
        evaluate_trajectory(xs(0, 1), [5.0, math.inf], [F], GT, 5.0)
    with pytest.raises(ValueError, match="gt_locations"):
        evaluate_trajectory(xs(0, 1), [5.0, 4.0], [F], [], 5.0)
    with pytest.raises(ValueError, match=r"\[x, y, z\]"):
        evaluate_trajectory([(0.0, 0.0)], [5.0], [], GT, 5.0)


def test_mismatched_lengths_raise() -> None:
    with pytest.raises(ValueError, match=r"positions \(3\), distances_m \(2\)"):
        evaluate_trajectory(xs(0, 1, 2), [5.0, 4.0], [F, F], GT, 5.0)
    with pytest.raises(ValueError, match=r"len\(actions\) \+ 1"):
        build_record(7, xs(0, 1), [5.0, 4.0], [F, F], GT, 5.0)


def make_record(episode_id: int = 3) -> dict:
    rng = np.random.default_rng(episode_id)
    # numpy inputs with noise: the record must come out as plain, rounded python floats
    positions = np.array(xs(0, 1, 1, 2, 3, 3)) + rng.normal(0, 1e-3, (6, 3))
    distances = np.array([dist(tuple(p)) for p in positions])
    actions = [Action.MOVE_FORWARD, Action.TURN_LEFT, F, 1, S]
    return build_record(episode_id, positions, distances, actions, np.array(GT), 5.0)


def test_record_fields_and_json_types() -> None:
    rec = make_record()
    assert tuple(rec) == RECORD_KEYS
    assert rec["actions"] == [F, L, F, F, S] and rec["stop_called"] is True
    assert rec["steps"] == 5 and isinstance(rec["steps"], int)
    assert rec["distance_final_m"] == rec["distances_m"][-1] == rec["ne"]
    assert len(rec["positions"]) == len(rec["distances_m"]) == len(rec["actions"]) + 1
    for p in rec["positions"]:
        assert all(type(v) is float and round(v, 4) == v for v in p)
    assert json.loads(json.dumps(rec)) == rec
    no_stop = build_record(1, xs(0, 1), [5.0, 4.0], [F], GT, 5.0)
    assert no_stop["stop_called"] is False and no_stop["sr"] == 0.0


def test_record_round_trip(tmp_path) -> None:
    records = [make_record(i) for i in range(3)]
    path = tmp_path / "eval" / "episodes.jsonl"
    write_records(path, records)
    assert len(path.read_text().splitlines()) == 3
    assert read_records(path) == records


def test_read_records_names_line_and_key(tmp_path) -> None:
    good, broken = make_record(1), make_record(2)
    del broken["sr"]
    path = tmp_path / "episodes.jsonl"
    path.write_text(json.dumps(good) + "\n" + json.dumps(broken) + "\n")
    with pytest.raises(ValueError, match=r"line 2: missing key 'sr'"):
        read_records(path)
    path.write_text(json.dumps(good) + "\n{not json\n")
    with pytest.raises(ValueError, match="line 2"):
        read_records(path)
    short = dict(good, distances_m=good["distances_m"][:-1])
    path.write_text(json.dumps(short) + "\n")
    with pytest.raises(ValueError, match="line 1: positions"):
        read_records(path)
    path.write_text(json.dumps(dict(good, actions="STOP")) + "\n")
    with pytest.raises(ValueError, match="line 1: 'actions' must be a list"):
        read_records(path)


def test_summarize_means_every_metric() -> None:
    a = build_record(1, xs(0, 1, 2, 3, 3), [5.0, 4.0, 3.0, 2.0, 2.0], [F, F, F, S], GT, 5.0)
    b = build_record(2, xs(0, 1, 1), [5.0, 4.0, 4.0], [F, S], GT, 5.0)
    summary = summarize([a, b])
    assert set(summary) == {*METRIC_UUIDS, "episodes"} and summary["episodes"] == 2
    assert summary["sr"] == 0.5 and summary["steps"] == 3.0
    assert summary["ne"] == pytest.approx(3.0)
    json.dumps(summary)
    with pytest.raises(ValueError, match="zero episodes"):
        summarize([])


def test_info_from_episode() -> None:
    ep = Episode(
        episode_id=4,
        trajectory_id=4,
        scene_id="mapdream/house_0",
        start_position=[0.0, 0.0, 0.0],
        start_rotation=[0.0, 0.0, 0.0, 1.0],
        goals=[{"position": list(GOAL), "radius": 3.0}],
        reference_path=[[0.0, 0.0, 0.0], list(GOAL)],
        instruction_text="walk ahead",
        info={"geodesic_distance": 5.0},
    )
    gt = EpisodeGT(locations=[list(p) for p in GT], actions=[1] * 5 + [0], forward_steps=5)
    info = EpisodeInfo.from_episode(ep, gt)
    assert info.geodesic_start_m == 5.0 and info.gt_locations == tuple(GT)
    assert info.goal_position == GOAL and info.success_distance_m == 3.0
