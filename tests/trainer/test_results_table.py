"""scripts/results_table.py: how episodes end, and the paired test, on hand-made records."""

from __future__ import annotations

import importlib.util
import itertools
import math
import subprocess
import sys
from pathlib import Path

import pytest

from mapdream.sim.metrics import build_record, write_records

F, L, R, S = "MOVE_FORWARD", "TURN_LEFT", "TURN_RIGHT", "STOP"
SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "results_table.py"
GOAL = (4.0, 0.0, 0.0)
GT = [(float(x), 0.0, 0.0) for x in range(5)]


@pytest.fixture(scope="module")
def table():
    spec = importlib.util.spec_from_file_location("results_table", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def record(episode_id: int, actions: list[str]) -> dict:
    """Drive a 1 m-per-forward agent along +x (turns do not move it) and record the episode."""
    positions, x = [(0.0, 0.0, 0.0)], 0.0
    for a in actions:
        x += 1.0 if a == F else 0.0
        positions.append((x, 0.0, 0.0))
    distances = [math.dist(p, GOAL) for p in positions]
    return build_record(episode_id, positions, distances, actions, GT, 4.0)


def test_endings_tell_each_way_an_episode_ends(table) -> None:
    loop = [F] + [L, L, L, R, R, R] * 5  # then 30 turns, no forward move
    walking = [F] * 2 + [L] * 27 + [F]  # out of steps, but a forward move among the last 30
    cases = {
        table.ENDINGS[0]: [F, F, S],  # 2 m from the goal: inside 3 m
        table.ENDINGS[1]: [S],  # 4 m from the goal, never nearer
        table.ENDINGS[2]: [F] * 8 + [S],  # past the goal and 4 m beyond it
        table.ENDINGS[3]: walking,
        table.ENDINGS[4]: loop,
    }
    for expected, actions in cases.items():
        assert table.ending(record(0, actions)) == expected


def test_endings_row_counts_episodes_in_id_order(table, tmp_path: Path) -> None:
    run = tmp_path / "run"
    run.mkdir()
    records = [record(2, [S]), record(1, [F, F, S]), record(3, [F, F, S])]
    write_records(run / "episodes.jsonl", records)
    assert table.endings(run) == "| run | 3 | 2 | 1 | 0 | 0 | 0 |"
    assert table.endings(run, episodes=1) == "| run | 1 | 1 | 0 | 0 | 0 | 0 |"  # id 1 only


def walked(episode_id: int, xs: list[float]) -> dict:
    """An episode through the positions (x, 0, 0) of `xs`, one action each, STOP last."""
    positions = [(x, 0.0, 0.0) for x in xs]
    actions = [F] * (len(xs) - 2) + [S]
    return build_record(episode_id, positions, [math.dist(p, GOAL) for p in positions],
                        actions, GT, 4.0)  # fmt: skip


def test_routes_split_the_lost_episodes_by_their_opening(table, tmp_path: Path) -> None:
    run = tmp_path / "run"
    run.mkdir()
    still = walked(1, [0.0, 0.0])  # never moves: 4 m away throughout
    opened = walked(2, [0.0] + [0.5] * 20 + [-2.0, -2.0])  # 3.5 m after 20 actions, then away
    assert table.ending(still) == table.ending(opened) == table.ENDINGS[1]
    write_records(run / "episodes.jsonl", [still, opened, record(3, [F, F, S])])  # 3: success
    # one of the two started toward the goal; closest 4.0 and 3.5 m; paths 0 and 3 m of 4
    assert table.routes(run) == "| run | 2 | 50.0% | 3.75 | 0.38 |"
    assert table.routes(run, episodes=1) == "| run | 1 | 0.0% | 4.00 | 0.00 |"
    assert table.routes(run, episodes=0) == "| run | 0 | - | - | - |"


def test_mcnemar_exact_p_by_hand(table) -> None:
    assert table.mcnemar_exact_p(0, 0) == 1.0
    assert table.mcnemar_exact_p(3, 0) == pytest.approx(2 * 1 / 8)  # 2 * P(X <= 0), n = 3
    assert table.mcnemar_exact_p(1, 4) == pytest.approx(2 * 6 / 32)  # 2 * P(X <= 1), n = 5


def test_joined_directories_make_one_row_over_all_their_episodes(table, tmp_path: Path) -> None:
    first, fresh = tmp_path / "first", tmp_path / "fresh"
    for directory, records in ((first, [record(1, [F, F, S])]), (fresh, [record(2, [S])])):
        directory.mkdir()
        write_records(directory / "episodes.jsonl", records)
        (directory / "summary.json").write_text('{"episodes": 1, "sr": 1.0, "model_version": "v"}')
    joined = Path(f"{first},{fresh}")
    assert table.endings(joined) == "| first+fresh | 2 | 1 | 1 | 0 | 0 | 0 |"
    summary = table.load_summary(joined)
    assert (summary["episodes"], summary["sr"], summary["model_version"]) == (2, 0.5, "v")
    assert table.paired(joined, joined).startswith("| first+fresh | 2 | 1 | 0 | 0 |")
    with pytest.raises(SystemExit, match="share episodes"):
        table.records_by_id(Path(f"{first},{first}"))


def test_a_missing_evaluation_is_a_clear_error(tmp_path: Path) -> None:
    out = subprocess.run(
        [sys.executable, str(SCRIPT), str(tmp_path / "nope")],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert out.returncode == 2 and "summary.json not found" in out.stderr
    assert "Traceback" not in out.stderr


def test_strays_tell_where_and_whether_at_a_bend_the_path_was_left(table, tmp_path: Path) -> None:
    line = [(0.0, 0.0, 0.0), (4.0, 0.0, 0.0), (4.0, 0.0, 4.0)]  # 4 m east, then 4 m north
    assert table.bend_arcs(table._flat(line)) == [4.0]
    assert table.nearest_on((2.0, 1.0), table._flat(line)) == (1.0, 2.0)

    def lost(episode_id: int, positions: list[tuple[float, float, float]]) -> dict:
        far = (-9.0, 0.0, 9.0)  # the goal: never near it
        dist = [math.dist(p, far) for p in positions]
        rec = build_record(episode_id, positions, dist, [F] * (len(positions) - 2) + [S],
                           line, 8.0)  # fmt: skip
        return rec | {"gt_locations": [list(p) for p in line]}

    at_bend = lost(1, [(0.0, 0.0, 0.0), (3.0, 0.0, 0.0), (6.0, 0.0, 0.0), (6.0, 0.0, 0.0)])
    on_leg = lost(2, [(0.0, 0.0, 0.0), (1.0, 0.0, 0.0), (1.0, 0.0, -2.0), (1.0, 0.0, -2.0)])
    stays = lost(3, [(0.0, 0.0, 0.0), (4.0, 0.0, 0.0), (4.0, 0.0, 4.0), (4.0, 0.0, 4.0)])
    assert (table.strayed(at_bend), table.strayed(on_leg), table.strayed(stays)) == (4.0, 1.0, None)
    run = tmp_path / "run"
    run.mkdir()
    write_records(run / "episodes.jsonl", [at_bend, on_leg, stays])
    # 2 of 3 left it, at 4 and 1 m of 8 (median 2.5 / 8); one within 2 m of the bend; of the
    # reference's 81 points 0.1 m apart, the 39 strictly between 2 and 6 m lie that near it
    near = 100 * 39 / 81
    assert table.strays(run) == f"| run | 3 | 2 | 0.31 | 50.0% | {near:.1f}% |"
    assert table.strays(run, episodes=1) == f"| run | 1 | 1 | 0.50 | 100.0% | {near:.1f}% |"


def test_stop_rooms_tell_the_goal_room_its_type_the_start_and_others(table, tmp_path) -> None:
    from mapdream.sim.house import load_scene

    def twins(seed: int):  # a house with two rooms of one type and a third room
        rooms = load_scene(f"mapdream/house_{seed}").rooms
        for a, b in itertools.permutations(rooms, 2):
            if a.room_type == b.room_type:
                return a, b, next(r for r in rooms if r.room_type != a.room_type)
        return None

    seed = next(s for s in range(100) if twins(s))
    goal_room, twin, other = twins(seed)

    def centre(room) -> tuple[float, float, float]:
        r = room.rect
        return ((r.min_x + r.max_x) / 2, 0.0, (r.min_z + r.max_z) / 2)

    def stopped_in(room, start) -> dict:
        gt = [centre(start), centre(goal_room)]
        positions = [centre(start), centre(room)]
        rec = build_record(0, positions, [9.0, 9.0], [S], gt, 9.0)
        return rec | {"scene_id": f"mapdream/house_{seed}"}

    assert table.stop_room(stopped_in(goal_room, other)) == table.ROOMS[0]
    assert table.stop_room(stopped_in(twin, other)) == table.ROOMS[1]
    assert table.stop_room(stopped_in(other, other)) == table.ROOMS[2]
    assert table.stop_room(stopped_in(other, twin)) == table.ROOMS[3]
    run = tmp_path / "run"
    run.mkdir()
    write_records(run / "episodes.jsonl", [stopped_in(twin, other)])
    assert table.stop_rooms(run)[1] == f"| run | {table.ENDINGS[1]} | 0 | 1 | 0 | 0 |"
