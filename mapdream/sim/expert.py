"""The shortest-path expert: the oracle action from any pose, as habitat's follower gives.

It reads the goal's geodesic distance field. From the agent's cell it follows steepest
descent (the shortest path) and aims at the farthest point of that path, up to
`lookahead_m`, that it can see in a straight line through navigable space. It turns toward
that point until the heading is within half a turn step, then moves forward, and calls
STOP once the geodesic distance is under `stop_radius_m` (0.5 m: R2R-CE's ground-truth
trajectories end a median 0.37 m from the goal). It plans on cells with `plan_margin_m`
of clearance to spare beyond the agent radius, so its path never threads a gap that 0.25 m
steps and 15 deg turns cannot hit; should a forward step still be blocked outright, it
turns toward its aim instead. The same expert labels DAgger and RFT states, so it is a
pure function of the pose.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from mapdream.sim.episode import Action, EpisodeGT
from mapdream.sim.motion import MotionConfig, Pose, apply_action
from mapdream.sim.navgrid import DistanceField, NavGrid
from mapdream.sim.scene import wrap_angle


@dataclass(frozen=True)
class ExpertConfig:
    """How the expert aims and when it stops."""

    stop_radius_m: float = 0.5
    lookahead_m: float = 1.5
    turn_threshold: float = 0.6  # turn when off by more than this many turn steps
    plan_margin_m: float = 0.1
    max_steps: int = 500


class ShortestPathExpert:
    """Oracle actions toward one goal (build it with `toward`)."""

    @classmethod
    def toward(
        cls,
        grid: NavGrid,
        x: float,
        z: float,
        config: ExpertConfig = ExpertConfig(),
        motion: MotionConfig = MotionConfig(),
    ) -> ShortestPathExpert:
        """The expert for the goal (x, z), planning with the configured margin."""
        return cls(grid.geodesic_field(x, z, margin_m=config.plan_margin_m), config, motion)

    def __init__(
        self,
        field: DistanceField,
        config: ExpertConfig = ExpertConfig(),
        motion: MotionConfig = MotionConfig(),
    ) -> None:
        self.field = field
        self.config = config
        self.motion = motion

    def action(self, pose: Pose) -> Action:
        """The oracle action at `pose`."""
        if self.field.at(pose.x, pose.z) <= self.config.stop_radius_m:
            return Action.STOP
        tx, tz = self._aim(pose)
        # heading theta faces (-sin, -cos): the heading that faces (dx, dz) is atan2(-dx, -dz)
        want = math.atan2(-(tx - pose.x), -(tz - pose.z))
        err = wrap_angle(want - pose.heading_rad)
        half_turn = math.radians(self.motion.turn_angle_deg) * self.config.turn_threshold
        turn = Action.TURN_LEFT if err >= 0 else Action.TURN_RIGHT
        if abs(err) > half_turn:
            return turn
        moved, _ = apply_action(self.field.grid, pose, Action.MOVE_FORWARD, self.motion)
        return Action.MOVE_FORWARD if moved != pose else turn

    def _aim(self, pose: Pose) -> tuple[float, float]:
        """The farthest point of the shortest path ahead that is in straight line of sight."""
        path = self.field.descend(pose.x, pose.z, self.config.lookahead_m)
        best = path[min(1, len(path) - 1)]
        for px, pz in path[2:]:
            if self._line_free(pose.x, pose.z, px, pz):
                best = (px, pz)
            else:
                break
        if len(path) == 1 or math.hypot(best[0] - pose.x, best[1] - pose.z) < 1e-6:
            return self.field.target
        return best

    def _line_free(self, x0: float, z0: float, x1: float, z1: float) -> bool:
        """Whether the segment stays in the planning area (its first 0.15 m excepted, since the
        agent itself may stand in the margin): steps within a turn of it then never collide."""
        grid, mask = self.field.grid, self.field.mask
        h, w = mask.shape
        length = math.hypot(x1 - x0, z1 - z0)
        n = max(int(length / (grid.res_m / 2)), 1)
        for i in range(n + 1):
            if i * length / n < 0.15:
                continue
            x, z = x0 + (x1 - x0) * i / n, z0 + (z1 - z0) * i / n
            col, row = int((x - grid.origin_x) / grid.res_m), int((z - grid.origin_z) / grid.res_m)
            if not (0 <= row < h and 0 <= col < w and mask[row, col]):
                return False
        return True

    def trajectory(self, start: Pose) -> tuple[EpisodeGT, list[Pose]]:
        """Roll the expert out from `start`: R2R-CE ground truth and every pose visited."""
        pose = start
        poses = [pose]
        locations = [pose.position3()]
        actions: list[int] = []
        for _ in range(self.config.max_steps):
            a = self.action(pose)
            actions.append(int(a))
            if a == Action.STOP:
                break
            pose, _ = apply_action(self.field.grid, pose, a, self.motion)
            poses.append(pose)
            if a == Action.MOVE_FORWARD:
                locations.append(pose.position3())
        forward = sum(1 for a in actions if a == Action.MOVE_FORWARD)
        return EpisodeGT(locations, actions, forward), poses
