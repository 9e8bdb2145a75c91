"""How an action moves the agent: R2R-CE's step sizes, with collisions and sliding.

MOVE_FORWARD tries the full 0.25 m step. If the straight step would leave the navigable area
(a wall or furniture within the agent's 0.18 m radius), the agent slides, as habitat's
R2R-CE configuration allows: it takes the component of the step along the blocking
surface, which in our square-walled houses is the step's x or z component, whichever is
longer and free. If neither is free it stays put and the step counts as a collision.
Turns never collide. `allow_sliding=False` gives RxR-CE's rule (a blocked step stays put).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from mapdream.sim.episode import Action
from mapdream.sim.navgrid import NavGrid
from mapdream.sim.scene import heading_vector, wrap_angle

FORWARD_STEP_M = 0.25
TURN_ANGLE_DEG = 15.0
_CHECK_SPACING_M = 0.02


@dataclass(frozen=True)
class Pose:
    """The agent on the floor: position (x, z) in metres and heading in radians."""

    x: float
    z: float
    heading_rad: float

    def position3(self) -> list[float]:
        """[x, y, z] with the floor at y = 0, as episode files store positions."""
        return [self.x, 0.0, self.z]

    def odometry(self) -> tuple[float, float, float]:
        """(x, z, heading_rad): what a robot's odometry reports (`mapdream.model.poses`)."""
        return (self.x, self.z, self.heading_rad)


@dataclass(frozen=True)
class MotionConfig:
    """Step sizes and the collision rule."""

    forward_step_m: float = FORWARD_STEP_M
    turn_angle_deg: float = TURN_ANGLE_DEG
    allow_sliding: bool = True


def _segment_free(grid: NavGrid, x0: float, z0: float, x1: float, z1: float) -> bool:
    n = max(int(math.hypot(x1 - x0, z1 - z0) / _CHECK_SPACING_M), 1)
    return all(
        grid.is_navigable(x0 + (x1 - x0) * i / n, z0 + (z1 - z0) * i / n) for i in range(1, n + 1)
    )


def apply_action(
    grid: NavGrid, pose: Pose, action: Action, config: MotionConfig = MotionConfig()
) -> tuple[Pose, bool]:
    """The pose after `action`, and whether a forward step was blocked (in full or part)."""
    if action == Action.TURN_LEFT:
        return Pose(
            pose.x, pose.z, wrap_angle(pose.heading_rad + math.radians(config.turn_angle_deg))
        ), False
    if action == Action.TURN_RIGHT:
        return Pose(
            pose.x, pose.z, wrap_angle(pose.heading_rad - math.radians(config.turn_angle_deg))
        ), False
    if action == Action.STOP:
        return pose, False
    if action != Action.MOVE_FORWARD:
        raise ValueError(f"unknown action {action!r}; expected one of {[a.name for a in Action]}")
    dx, dz = heading_vector(pose.heading_rad)
    dx, dz = dx * config.forward_step_m, dz * config.forward_step_m
    if _segment_free(grid, pose.x, pose.z, pose.x + dx, pose.z + dz):
        return Pose(pose.x + dx, pose.z + dz, pose.heading_rad), False
    if config.allow_sliding:
        # slide along the wall: the longer axis component first
        for sx, sz in sorted(((dx, 0.0), (0.0, dz)), key=lambda v: -abs(v[0] + v[1])):
            if abs(sx + sz) > 1e-3 and _segment_free(
                grid, pose.x, pose.z, pose.x + sx, pose.z + sz
            ):
                return Pose(pose.x + sx, pose.z + sz, pose.heading_rad), True
    return pose, True
