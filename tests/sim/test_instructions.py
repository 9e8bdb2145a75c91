"""Instructions for real expert paths: length, grounding, landmarks, variety, determinism.

Most paths come from the real pipeline (a generated house, its navigation grid, the
shortest-path expert from a start to a goal in another room); the turn, door-ordinal and
disambiguation cases use small hand-built scenes whose answer is known.
"""

from __future__ import annotations

import itertools
import math
import re

import numpy as np
import pytest

from mapdream.sim.expert import ShortestPathExpert
from mapdream.sim.house import generate_house
from mapdream.sim.instructions import WORD_RANGE, describe_path, extract_semantics
from mapdream.sim.motion import Pose
from mapdream.sim.navgrid import NavGrid
from mapdream.sim.scene import Door, Rect, Room, Scene, SceneObject

R2R_MEAN_WORDS = 26.6
HOUSES = range(17)
GOALS_PER_HOUSE, STARTS_PER_GOAL = 2, 3  # about 100 paths; a goal's field serves 3 starts


def _point_in_room(grid: NavGrid, scene: Scene, rng: np.random.Generator, margin_m: float):
    """A navigable point at least `margin_m` inside some room's walls, and its room."""
    rows, cols = np.nonzero(grid.navigable)
    while True:
        k = int(rng.integers(len(rows)))
        x, z = grid.to_world(rows[k], cols[k])
        room = scene.room_at(x, z)
        if room is not None and room.rect.contains(x, z, -margin_m):
            return (x, z), room


@pytest.fixture(scope="module")
def paths() -> list[tuple[Scene, list[Pose], Room, Room]]:
    """(scene, expert poses, start room, goal room) for 102 start/goal pairs in 17 houses."""
    out = []
    for seed in HOUSES:
        scene = generate_house(seed)
        grid = NavGrid.from_scene(scene)
        rng = np.random.default_rng(seed)
        for _ in range(GOALS_PER_HOUSE):
            goal, goal_room = _point_in_room(grid, scene, rng, 0.8)
            expert = ShortestPathExpert.toward(grid, *goal)
            starts = 0
            while starts < STARTS_PER_GOAL:
                (sx, sz), start_room = _point_in_room(grid, scene, rng, 0.6)
                if start_room.room_id != goal_room.room_id:
                    start = Pose(sx, sz, float(rng.uniform(-math.pi, math.pi)))
                    out.append((scene, expert.trajectory(start)[1], start_room, goal_room))
                    starts += 1
    return out


def _words(text: str) -> int:
    return len(text.split())


@pytest.mark.parametrize("style", ["r2r", "rxr"])
def test_word_counts_stay_in_range(paths, style: str) -> None:
    lo, hi = WORD_RANGE[style]
    for k, (scene, poses, _, _) in enumerate(paths):
        for seed in range(3):
            text = describe_path(scene, poses, np.random.default_rng([k, seed]), style).text
            assert lo <= _words(text) <= hi, text


def test_r2r_lengths_follow_the_dataset(paths) -> None:
    counts = [
        _words(describe_path(s, p, np.random.default_rng(k)).text)
        for k, (s, p, _, _) in enumerate(paths)
    ]
    assert abs(np.mean(counts) - R2R_MEAN_WORDS) <= 0.15 * R2R_MEAN_WORDS
    assert np.percentile(counts, 10) < 20 and np.percentile(counts, 90) > 33  # a spread


def test_rxr_is_longer_than_r2r(paths) -> None:
    r2r = [_words(describe_path(s, p, np.random.default_rng(0)).text) for s, p, _, _ in paths]
    rxr = [
        _words(describe_path(s, p, np.random.default_rng(0), "rxr").text) for s, p, _, _ in paths
    ]
    assert np.mean(rxr) > 2.5 * np.mean(r2r)


@pytest.mark.parametrize("style", ["r2r", "rxr"])
def test_landmarks_are_exactly_the_objects_named(paths, style: str) -> None:
    named_any = 0
    for k, (scene, poses, _, _) in enumerate(paths):
        ins = describe_path(scene, poses, np.random.default_rng(k), style)
        ids = set(ins.landmark_object_ids)
        assert len(ids) == len(ins.landmark_object_ids)
        by_id = {o.object_id: o for o in scene.objects}
        assert ids <= set(by_id)
        text = ins.text.lower()
        for i in ids:
            assert by_id[i].name in text, (by_id[i].name, ins.text)
        # every object name in the text belongs to a listed object of that name
        for o in scene.objects:
            if re.search(rf"\b{o.name}\b", text):
                assert any(by_id[i].name == o.name for i in ids), (o.name, ins.text)
        named_any += bool(ids)
    assert named_any >= 0.8 * len(paths)


@pytest.mark.parametrize("style", ["r2r", "rxr"])
def test_mentions_start_and_goal_rooms(paths, style: str) -> None:
    for k, (scene, poses, start_room, goal_room) in enumerate(paths):
        text = describe_path(scene, poses, np.random.default_rng(k), style).text.lower()
        assert goal_room.room_type in text, (goal_room.room_type, text)
        assert start_room.room_type in text, (start_room.room_type, text)


def test_deterministic_given_the_rng(paths) -> None:
    for scene, poses, _, _ in paths[:20]:
        for style in ("r2r", "rxr"):
            a = describe_path(scene, poses, np.random.default_rng(7), style)
            b = describe_path(scene, poses, np.random.default_rng(7), style)
            assert a == b
    scene, poses, _, _ = paths[0]
    texts = {describe_path(scene, poses, np.random.default_rng(s)).text for s in range(10)}
    assert len(texts) >= 8  # the rng picks the phrasing


@pytest.mark.parametrize("style", ["r2r", "rxr"])
def test_varied_and_well_formed(paths, style: str) -> None:
    texts = [
        describe_path(s, p, np.random.default_rng(k), style).text
        for k, (s, p, _, _) in enumerate(paths)
    ]
    assert len(set(texts)) >= 0.95 * len(texts)
    openings = {s.split()[0] for t in texts for s in t.split(". ")}
    assert len(openings) >= 10
    for text in texts:
        sentences = text.split(". ")
        assert text.endswith(".") and all(s[0].isupper() for s in sentences), text
        assert "  " not in text and ",," not in text and " ." not in text
    verbs = {"walk", "go", "head", "exit", "leave", "enter", "stop", "wait", "halt", "turn"}
    used = {w.strip(",.").lower() for t in texts for w in t.split()} & verbs
    assert len(used) >= 8


def test_real_left_turns_are_said(paths) -> None:
    seen = 0
    for k, (scene, poses, _, _) in enumerate(paths):
        sem = extract_semantics(scene, poses)
        if any(60 < t.degrees < 120 for t in sem.turns):
            seen += 1
            assert "left" in describe_path(scene, poses, np.random.default_rng(k), "rxr").text
    assert seen >= 10


# ---- hand-built scenes ---------------------------------------------------------------------


def _walk(points: list[tuple[float, float]], step_m: float = 0.25) -> list[Pose]:
    """Poses along a polyline: turns in place by 15 degrees, then 0.25 m steps."""
    poses: list[Pose] = []
    for (x0, z0), (x1, z1) in itertools.pairwise(points):
        want = math.atan2(-(x1 - x0), -(z1 - z0))
        h = poses[-1].heading_rad if poses else want
        err = math.remainder(want - h, 2 * math.pi)
        while abs(err) > 1e-9:
            h += math.copysign(min(math.radians(15), abs(err)), err)
            poses.append(Pose(x0, z0, h))
            err = math.remainder(want - h, 2 * math.pi)
        n = round(math.dist((x0, z0), (x1, z1)) / step_m)
        poses += [Pose(x0 + (x1 - x0) * i / n, z0 + (z1 - z0) * i / n, want) for i in range(n + 1)]
    return poses


def _one_room(objects: tuple[SceneObject, ...] = ()) -> Scene:
    room = Room(0, "living room", Rect(0.0, 6.0, 0.0, 6.0), "wood", "brick_wall")
    return Scene("test/one_room", 0, (room,), (), objects)


@pytest.mark.parametrize(
    ("corners", "side", "other"),
    [
        ([(5.0, 5.0), (5.0, 2.0), (2.0, 2.0)], "left", "right"),  # facing -z, then -x
        ([(1.0, 5.0), (1.0, 2.0), (4.0, 2.0)], "right", "left"),  # facing -z, then +x
    ],
)
def test_a_turn_is_said_on_its_side(corners, side: str, other: str) -> None:
    poses = _walk(corners)
    scene = _one_room()
    sem = extract_semantics(scene, poses)
    assert len(sem.turns) == 1 and (sem.turns[0].degrees > 0) == (side == "left")
    assert abs(abs(sem.turns[0].degrees) - 90) < 10
    for style in ("r2r", "rxr"):
        for seed in range(5):
            text = describe_path(scene, poses, np.random.default_rng(seed), style).text
            assert side in text and other not in text, text
            assert "living room" in text


def test_start_turn_around_is_said() -> None:
    poses = [Pose(3.0, 3.0, math.pi), *_walk([(3.0, 3.0), (3.0, 1.0)])]  # faces +z, walks -z
    sem = extract_semantics(_one_room(), poses)
    assert abs(abs(sem.start_turn_deg) - 180) < 1
    text = describe_path(_one_room(), poses, np.random.default_rng(0), "rxr").text
    assert "turn around" in text.lower() or "turn back" in text.lower()


def _hallway_house() -> Scene:
    """A hallway along x (z 4..6) with three rooms on its -z side, doors at x = 2, 6, 10."""
    hall = Room(0, "hallway", Rect(0.0, 12.0, 4.0, 6.0), "concrete_tiles", "drywall")
    rooms = [hall]
    doors = []
    for k, (x0, kind) in enumerate([(0.0, "bathroom"), (4.15, "office"), (8.15, "bedroom")]):
        rooms.append(Room(k + 1, kind, Rect(x0, x0 + 3.85, 0.0, 3.85), "wood", "stucco"))
        cx = 2.0 + 4.0 * k
        doors.append(Door(k, 0, k + 1, Rect(cx - 0.45, cx + 0.45, 3.85, 4.0), "z"))
    plant = SceneObject(0, "plant", "green", 3, (11.0, 0.5), (0.4, 0.4, 1.2), 0)
    return Scene("test/hallway", 0, tuple(rooms), tuple(doors), (plant,))


@pytest.mark.parametrize(
    ("start_x", "door_x", "side", "ordinal"),
    [
        (0.5, 10.0, "left", 3),
        (11.5, 10.0, "right", 1),
        (11.5, 2.0, "right", 3),
        (0.5, 6.0, "left", 2),
    ],
)
def test_doors_are_counted_along_the_hallway(start_x, door_x, side, ordinal) -> None:
    scene = _hallway_house()
    poses = _walk([(start_x, 5.0), (door_x, 5.0), (door_x, 2.0)])
    sem = extract_semantics(scene, poses)
    hall = sem.visits[0]
    assert hall.room.room_type == "hallway" and hall.choice is not None
    assert (hall.choice.kind, hall.choice.side, hall.choice.ordinal) == ("ordinal", side, ordinal)
    assert len(hall.choice.passed) == ordinal - 1
    ordinal_word = ("first", "second", "third")[ordinal - 1]
    said = {
        describe_path(scene, poses, np.random.default_rng(seed), "rxr").text for seed in range(20)
    }
    pattern = rf"({ordinal_word}|last) door on the {side}|door on your {side}"
    assert any(re.search(pattern, t) for t in said), said


def test_stop_in_a_doorway_names_the_room_ahead() -> None:
    scene = _hallway_house()
    poses = _walk([(0.5, 5.0), (6.0, 5.0), (6.0, 3.92)])
    sem = extract_semantics(scene, poses)
    assert sem.stop.kind == "doorway" and sem.stop.room.room_type == "office"
    text = describe_path(scene, poses, np.random.default_rng(1)).text
    assert re.search(r"(doorway of|entrance to) the office", text), text


def test_stop_names_the_nearest_object() -> None:
    scene = _hallway_house()
    poses = _walk([(0.5, 5.0), (10.0, 5.0), (10.0, 1.5), (10.6, 1.2)])
    ins = describe_path(scene, poses, np.random.default_rng(3))
    assert "green plant" in ins.text and ins.landmark_object_ids == (0,)
    assert "bedroom" in ins.text and "hallway" in ins.text


def test_ambiguous_objects_are_disambiguated_or_avoided() -> None:
    kitchen = Room(0, "kitchen", Rect(0.0, 6.0, 0.0, 6.0), "floor_tiles_bw", "white")
    bath = Room(1, "bathroom", Rect(6.15, 9.0, 0.0, 6.0), "floor_tiles_white", "marble")
    door = Door(0, 0, 1, Rect(6.0, 6.15, 2.5, 3.5), "x")
    objects = (
        SceneObject(0, "chair", "blue", 0, (1.0, 1.0), (0.45, 0.45, 0.9), 0),
        SceneObject(1, "table", "brown", 0, (1.0, 1.7), (1.2, 0.9, 0.75), 0),
        SceneObject(2, "chair", "blue", 0, (5.0, 5.0), (0.45, 0.45, 0.9), 0),
        SceneObject(3, "sink", "white", 0, (3.0, 5.7), (0.6, 0.5, 0.9), 0),
        SceneObject(4, "sink", "white", 1, (8.0, 5.7), (0.6, 0.5, 0.9), 0),
    )
    scene = Scene("test/ambiguous", 0, (kitchen, bath), (door,), objects)
    refs = extract_semantics(scene, _walk([(1.0, 3.0), (2.0, 3.0)])).references
    assert refs[0] == ("the blue chair next to the brown table", (0, 1))
    assert 2 not in refs  # a second blue chair, with nothing to tell it by
    assert refs[1] == ("the brown table", (1,))
    assert refs[3] == ("the white sink in the kitchen", (3,))
    # a path past both chairs never names the one that cannot be told apart
    poses = _walk([(2.0, 0.6), (2.0, 4.5), (4.0, 4.5), (5.5, 3.0), (7.5, 3.0)])
    for seed in range(10):
        ins = describe_path(scene, poses, np.random.default_rng(seed), "rxr")
        assert 2 not in ins.landmark_object_ids
        if 0 in ins.landmark_object_ids:
            assert "blue chair next to the brown table" in ins.text


@pytest.mark.parametrize("poses", [[], [Pose(1.0, 1.0, 0.0)]])
def test_too_short_a_path_is_refused(poses: list[Pose]) -> None:
    with pytest.raises(ValueError, match="at least 2 poses"):
        describe_path(_one_room(), poses, np.random.default_rng(0))


def test_unknown_style_is_refused() -> None:
    poses = _walk([(1.0, 1.0), (1.0, 3.0)])
    with pytest.raises(ValueError, match="style must be one of"):
        describe_path(_one_room(), poses, np.random.default_rng(0), style="reverie")


def test_a_path_that_only_turns_still_gets_an_instruction() -> None:
    poses = [Pose(3.0, 3.0, 0.0), Pose(3.0, 3.0, math.radians(15))]
    for style in ("r2r", "rxr"):
        text = describe_path(_one_room(), poses, np.random.default_rng(0), style).text
        lo, hi = WORD_RANGE[style]
        assert lo <= _words(text) <= hi and "living room" in text
