"""Actions, collisions and the shortest-path expert."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mapdream.sim.episode import Action
from mapdream.sim.expert import ShortestPathExpert
from mapdream.sim.motion import MotionConfig, Pose, apply_action


def _facing_wall(scene, grid):
    """A pose in the first room, facing its west wall (heading pi/2 faces -x)."""
    r = scene.rooms[1].rect
    x, z = grid.nearest_navigable(r.min_x + 0.5, r.center[1])
    return Pose(x, z, math.pi / 2)


def test_turns_and_forward(house6):
    scene, grid = house6
    x, z = grid.nearest_navigable(*scene.rooms[0].rect.center)
    pose = Pose(x, z, 0.0)
    left, hit = apply_action(grid, pose, Action.TURN_LEFT)
    assert math.isclose(left.heading_rad, math.radians(15)) and not hit
    right, _ = apply_action(grid, pose, Action.TURN_RIGHT)
    assert math.isclose(right.heading_rad, -math.radians(15))
    assert apply_action(grid, pose, Action.STOP) == (pose, False)
    fwd, hit = apply_action(grid, Pose(x, z, math.pi / 2), Action.MOVE_FORWARD)  # along -x
    if not hit:
        assert math.isclose(fwd.x, x - 0.25) and math.isclose(fwd.z, z)


def test_walking_into_a_wall_collides_and_never_passes_it(house6):
    scene, grid = house6
    pose = _facing_wall(scene, grid)
    hits = 0
    for _ in range(10):
        pose, hit = apply_action(grid, pose, Action.MOVE_FORWARD)
        hits += hit
        assert grid.is_navigable(pose.x, pose.z)
    assert hits >= 8
    assert pose.x >= scene.rooms[1].rect.min_x + grid.agent_radius_m - grid.res_m


def test_sliding_along_a_wall_only_when_allowed(house6):
    scene, grid = house6
    start = _facing_wall(scene, grid)
    pose = start
    for _ in range(10):  # walk up to the wall
        pose, _ = apply_action(grid, pose, Action.MOVE_FORWARD)
    diagonal = Pose(pose.x, pose.z, math.pi / 2 - math.radians(30))  # mostly -x, a bit -z
    slid, hit = apply_action(grid, diagonal, Action.MOVE_FORWARD)
    assert hit and slid != diagonal and math.isclose(slid.x, diagonal.x)
    stuck, hit = apply_action(
        grid, diagonal, Action.MOVE_FORWARD, MotionConfig(allow_sliding=False)
    )
    assert hit and stuck == diagonal


def test_invalid_action_is_rejected(house6):
    _, grid = house6
    with pytest.raises(ValueError, match="unknown action"):
        apply_action(grid, Pose(0.0, 0.0, 0.0), 7)


def test_expert_reaches_the_goal_from_any_pose(house6):
    scene, grid = house6
    rng = np.random.default_rng(3)
    rows, cols = np.nonzero(grid.navigable)
    gx, gz = grid.nearest_navigable(*scene.rooms[-1].rect.center)
    field = grid.geodesic_field(gx, gz)
    expert = ShortestPathExpert.toward(grid, gx, gz)
    for _ in range(15):
        k = int(rng.integers(len(rows)))
        x, z = grid.to_world(rows[k], cols[k])
        if not math.isfinite(field.at(x, z)):
            continue  # an island behind furniture: no path exists
        gt, poses = expert.trajectory(Pose(x, z, float(rng.uniform(-math.pi, math.pi))))
        assert gt.actions[-1] == Action.STOP
        assert field.at(poses[-1].x, poses[-1].z) <= 0.5
        assert gt.forward_steps == len(gt.locations) - 1 == gt.actions.count(Action.MOVE_FORWARD)
        assert gt.forward_steps * 0.25 <= field.at(x, z) * 1.3 + 1.0  # close to shortest


def test_expert_action_is_a_pure_function_of_pose(house6):
    scene, grid = house6
    expert = ShortestPathExpert.toward(grid, *grid.nearest_navigable(*scene.rooms[2].rect.center))
    pose = Pose(*grid.nearest_navigable(*scene.rooms[4].rect.center), 1.0)
    assert len({expert.action(pose) for _ in range(5)}) == 1
