"""VLN episodes in R2R-CE's shape (Krantz et al., ECCV 2020), plus their ground truth.

An `Episode` holds exactly the fields of an R2R-CE episode record, so that writing one to a
habitat-style `json.gz` file is a field-by-field dump. The ground truth (`EpisodeGT`) is the
shortest-path follower's trajectory, stored in the `_gt.json.gz` companion file.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import IntEnum


class Action(IntEnum):
    """R2R-CE's discrete action space (habitat ids)."""

    STOP = 0
    MOVE_FORWARD = 1
    TURN_LEFT = 2
    TURN_RIGHT = 3


ACTION_NAMES: tuple[str, ...] = tuple(a.name for a in Action)

SYNTHETIC_SCENE_PREFIX = "mapdream/"


@dataclass
class Episode:
    """One navigation episode (R2R-CE record).

    `info` always has `geodesic_distance` (metres). Synthetic episodes add
    `landmark_object_ids` (the objects the instruction mentions, for the BEV landmark
    channel) and `dataset` ("r2r" or "rxr"). `instruction_tokens` are indices into the
    file's `instruction_vocab`, zero-padded as in R2R-CE.
    """

    episode_id: int
    trajectory_id: int
    scene_id: str
    start_position: list[float]
    start_rotation: list[float]
    goals: list[dict]
    reference_path: list[list[float]]
    instruction_text: str
    instruction_tokens: list[int] = field(default_factory=list)
    info: dict = field(default_factory=dict)

    @property
    def goal_position(self) -> list[float]:
        return self.goals[0]["position"]

    @property
    def goal_radius_m(self) -> float:
        return float(self.goals[0].get("radius", 3.0))

    @property
    def geodesic_distance_m(self) -> float:
        return float(self.info["geodesic_distance"])

    @property
    def is_synthetic(self) -> bool:
        return self.scene_id.startswith(SYNTHETIC_SCENE_PREFIX)

    @property
    def landmark_object_ids(self) -> list[int]:
        return list(self.info.get("landmark_object_ids", []))


@dataclass
class EpisodeGT:
    """The expert's trajectory: `locations` at the start and after every MOVE_FORWARD
    (R2R-CE's convention), the full action list ending in STOP, and the forward count."""

    locations: list[list[float]]
    actions: list[int]
    forward_steps: int
