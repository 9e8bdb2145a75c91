"""The MiniWorld implementation of the `Simulator` contract.

Scenes are regenerated from their seed and cached (floor plan, navigation grid, renderer);
each episode adds the goal's geodesic field and, when asked, the ground-truth BEV builder.
Collisions and sliding are `motion.apply_action`'s: the agent slides along walls.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mapdream.sim.bev import BEVBuilder, BEVSpec
from mapdream.sim.episode import Action, Episode
from mapdream.sim.house import load_scene
from mapdream.sim.motion import MotionConfig, Pose, apply_action
from mapdream.sim.navgrid import DistanceField, NavGrid
from mapdream.sim.scene import Scene, quaternion_to_heading
from mapdream.sim.simulator import Observations, SimConfig


@dataclass(frozen=True)
class SimSnapshot:
    """What `MiniWorldSimulator.restore` needs to continue an episode from a state."""

    episode_id: int
    pose: Pose
    steps: int
    stopped: bool
    seen: np.ndarray | None  # the BEV builder's seen cells, when it runs


class MiniWorldSimulator:
    """Continuous VLN in procedural MiniWorld houses (see `Simulator`)."""

    def __init__(self, config: SimConfig = SimConfig(), bev_spec: BEVSpec | None = None) -> None:
        self.config = config
        self.bev_spec = bev_spec
        self.motion = MotionConfig(allow_sliding=config.allow_sliding)
        self._scene_id: str | None = None
        self._renderer = None
        self.scene: Scene | None = None
        self.grid: NavGrid | None = None
        self.goal_field: DistanceField | None = None
        self.bev: BEVBuilder | None = None
        self.episode: Episode | None = None
        self._pose = Pose(0.0, 0.0, 0.0)
        self._steps = 0
        self._stopped = False

    def _load(self, scene_id: str) -> None:
        if scene_id == self._scene_id:
            return
        scene = load_scene(scene_id)
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        self.scene = scene
        self.grid = NavGrid.from_scene(scene)
        self._scene_id = scene_id
        if not self.config.rgb:
            return
        from mapdream.sim.render import MiniWorldRenderer  # GL only when frames are wanted

        size = self.config.rgb_size_px
        self._renderer = MiniWorldRenderer(
            scene,
            width=size,
            height=size,
            hfov_deg=self.config.hfov_deg,
            camera_height_m=self.config.camera_height_m,
            depth=self.config.depth,
        )

    def reset(self, episode: Episode) -> Observations:
        """Load the episode's scene (cached) and put the agent at its start."""
        self._load(episode.scene_id)
        assert self.grid is not None and self.scene is not None
        gx, _, gz = episode.goal_position
        self.goal_field = self.grid.geodesic_field(gx, gz)
        x, _, z = episode.start_position
        self._pose = Pose(float(x), float(z), quaternion_to_heading(episode.start_rotation))
        self.episode = episode
        self._steps = 0
        self._stopped = False
        self.bev = None
        if self.bev_spec is not None:
            self.bev = BEVBuilder(
                self.scene, self.grid, self.goal_field, episode.landmark_object_ids, self.bev_spec
            )
            self.bev.observe(self._pose)
        return self._observe(collided=False)

    def step(self, action: Action | int) -> Observations:
        """Apply one action (STOP ends the episode)."""
        if self.episode is None:
            raise RuntimeError("call reset(episode) before step()")
        if self.episode_over:
            raise ValueError(
                "the episode is over (STOP was called or max_steps reached); reset first"
            )
        try:
            action = Action(int(action))
        except ValueError:
            raise ValueError(
                f"invalid action {action!r}; expected one of "
                + ", ".join(f"{a.value} ({a.name})" for a in Action)
            ) from None
        assert self.grid is not None
        self._pose, collided = apply_action(self.grid, self._pose, action, self.motion)
        self._steps += 1
        self._stopped = action == Action.STOP
        if self.bev is not None and action != Action.STOP:
            self.bev.observe(self._pose)
        return self._observe(collided)

    def _observe(self, collided: bool) -> Observations:
        if self._renderer is None:
            return Observations(None, None, self._pose, self._steps, collided, self.episode_over)
        view = self._renderer.render(self._pose.x, self._pose.z, self._pose.heading_rad)
        return Observations(
            view.rgb, view.depth_m, self._pose, self._steps, collided, self.episode_over
        )

    def snapshot(self) -> SimSnapshot:
        """The episode's state (pose, step count, what the BEV builder has seen)."""
        if self.episode is None:
            raise RuntimeError("call reset(episode) before snapshot()")
        seen = None if self.bev is None else self.bev.seen.copy()
        return SimSnapshot(self.episode.episode_id, self._pose, self._steps, self._stopped, seen)

    def restore(self, snap: SimSnapshot) -> None:
        """Go back to a snapshot of the current episode (GRPO: G rollouts from one state).

        Nothing is rendered: the next `step` observes.
        """
        if self.episode is None or snap.episode_id != self.episode.episode_id:
            raise ValueError("restore() takes a snapshot of the episode the simulator is in")
        self._pose, self._steps, self._stopped = snap.pose, snap.steps, snap.stopped
        if self.bev is not None and snap.seen is not None:
            self.bev.seen = snap.seen.copy()

    @property
    def pose(self) -> Pose:
        return self._pose

    @property
    def episode_over(self) -> bool:
        return self._stopped or self._steps >= self.config.max_steps

    def distance_to_goal(self) -> float:
        """Geodesic distance (m) from the agent to the goal."""
        assert self.goal_field is not None, "reset first"
        return self.goal_field.at(self._pose.x, self._pose.z)

    def ground_truth_bev(self):
        """The GT BEV image at the current pose (needs `bev_spec`)."""
        if self.bev is None:
            raise RuntimeError("construct the simulator with bev_spec to get ground-truth BEV maps")
        return self.bev.render(self._pose)

    def current_view_bev(self) -> np.ndarray:
        """The GT BEV at the current pose as if only this pose had been seen (needs
        `bev_spec`): its observed pixels (occupancy != 128) are the current view's."""
        if self.bev is None or self.scene is None or self.episode is None:
            raise RuntimeError("construct the simulator with bev_spec and reset it first")
        view = BEVBuilder(
            self.scene, self.grid, self.goal_field, self.episode.landmark_object_ids, self.bev.spec
        )
        view.observe(self._pose)
        return view.render(self._pose)

    def close(self) -> None:
        """Release the GL context."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
            self._scene_id = None
