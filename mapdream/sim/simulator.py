"""The simulator contract every caller (evaluator, data collection, RFT, client) uses.

It is R2R-CE's: `reset(episode)` then `step(action)` with STOP, MOVE_FORWARD (0.25 m),
TURN_LEFT and TURN_RIGHT (15 deg), until STOP or `max_steps` (500). A Habitat backend would
implement the same Protocol; callers never see MiniWorld.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from mapdream.sim.episode import Action, Episode
from mapdream.sim.motion import Pose


class SceneUnavailableError(LookupError):
    """The episode's scene cannot be loaded here (a real Matterport3D scene, or a bad id)."""


@dataclass(frozen=True)
class SimConfig:
    """Sensor and episode settings (defaults: R2R-CE's contract at the embedded model's size)."""

    rgb_size_px: int = 128
    hfov_deg: float = 90.0
    camera_height_m: float = 1.25
    depth: bool = False
    rgb: bool = True  # False: no renderer (poses, BEV and metrics only)
    max_steps: int = 500
    allow_sliding: bool = True

    def __post_init__(self) -> None:
        if not 16 <= self.rgb_size_px <= 1024:
            raise ValueError(f"rgb_size_px must be in [16, 1024], got {self.rgb_size_px}")
        if self.max_steps < 1:
            raise ValueError(f"max_steps must be >= 1, got {self.max_steps}")


@dataclass
class Observations:
    """What the agent senses after reset or a step, plus its pose."""

    rgb: np.ndarray | None  # (H, W, 3) uint8; None when SimConfig.rgb is False
    depth_m: np.ndarray | None  # (H, W) float32 metres, when SimConfig.depth
    pose: Pose
    step_index: int
    collided: bool
    episode_over: bool


class Simulator(Protocol):
    """A continuous VLN environment."""

    config: SimConfig

    def reset(self, episode: Episode) -> Observations:
        """Load the episode's scene (cached) and put the agent at its start."""
        ...

    def step(self, action: Action | int) -> Observations:
        """Apply one action; raises ValueError for an unknown action or after the episode ended."""
        ...

    @property
    def pose(self) -> Pose:
        """The agent's current pose."""
        ...

    @property
    def episode_over(self) -> bool:
        """Whether STOP was called or the step budget is spent."""
        ...

    def distance_to_goal(self) -> float:
        """Geodesic distance (m) from the agent to the episode's goal."""
        ...
