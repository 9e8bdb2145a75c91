"""VLN-CE evaluation metrics and the per-episode evaluation record (`episodes.jsonl`).

The measures follow habitat-lab's nav measures and VLN-CE's `habitat_extensions/measures.py`
(Krantz et al., "Beyond the Nav-Graph: Vision-and-Language Navigation in Continuous
Environments", ECCV 2020), without the habitat dependency. With d_t the geodesic distance to
the goal at position t (t = 0 is the start) and r the success distance (3.0 m):

- NE   `ne`: d_T, the geodesic distance from the final position to the goal (m).
- OSR  `osr`: 1 if d_t < r for any t, the start included.
- SR   `sr`: 1 if the agent called STOP and d_T < r (running out of steps is a failure).
- SPL  `spl`: SR * d_0 / max(path_length, d_0) (Anderson et al., "On Evaluation of Embodied
  Navigation Agents", arXiv:1807.06757, 2018).
- nDTW `ndtw`: exp(-DTW(agent path, gt_locations) / (len(gt_locations) * r)), and SDTW `sdtw`
  = SR * nDTW (Ilharco et al., "General Evaluation for Instruction Conditioned Navigation
  using Dynamic Time Warping", arXiv:1907.05446, 2019).
- `path_length_m`: sum of Euclidean distances between successive positions (m).
- `steps`: number of actions taken, STOP included.

Conventions copied from the benchmark code: the radius test is strict (d < r, as in
habitat-lab's Success and VLN-CE's OracleSuccess), and nDTW skips a position equal to the
previous one (turns do not move the agent). One deliberate difference: DTW here is exact,
where VLN-CE calls fastdtw, whose windowed approximation can only overestimate the cost, so
our nDTW is >= VLN-CE's on the same path. Positions are habitat-frame [x, y, z] metres.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from mapdream.sim.episode import Action, Episode, EpisodeGT

SUCCESS_DISTANCE_M = 3.0
METRIC_UUIDS: tuple[str, ...] = ("ne", "osr", "sr", "spl", "ndtw", "sdtw", "path_length_m", "steps")
_HEAD_KEYS = ("episode_id", "stop_called", "geodesic_start_m", "distance_final_m")
_PATH_KEYS = ("positions", "distances_m", "actions", "gt_locations")
RECORD_KEYS: tuple[str, ...] = (*_HEAD_KEYS, "success_distance_m", *METRIC_UUIDS, *_PATH_KEYS)
_METRE_DECIMALS = 4  # 0.1 mm: far below the simulator's precision
_RATIO_DECIMALS = 6

Vec3 = tuple[float, float, float]


def _vec3(p: Sequence[float], what: str) -> Vec3:
    if len(p) != 3:
        raise ValueError(f"{what} must be [x, y, z], got {list(p)!r}")
    return (float(p[0]), float(p[1]), float(p[2]))


def _action_name(action: str | int) -> str:
    """Normalise an action name or habitat id (or `Action`) to its name, e.g. 'MOVE_FORWARD'."""
    try:
        return Action[action].name if isinstance(action, str) else Action(action).name
    except (KeyError, ValueError):
        names = list(Action.__members__)
        raise ValueError(f"unknown action {action!r}; expected one of {names}") from None


@dataclass(frozen=True)
class NavState:
    """The agent at the start or after a step: position, geodesic distance to goal, action."""

    position: Vec3
    distance_to_goal_m: float
    action: str | None = None  # the action that led here; None at the start

    def __post_init__(self) -> None:
        object.__setattr__(self, "position", _vec3(self.position, "position"))
        d = float(self.distance_to_goal_m)
        if not (math.isfinite(d) and d >= 0):  # inf = unreachable; the record must stay JSON
            raise ValueError(f"distance_to_goal_m must be finite and >= 0, got {d}")
        object.__setattr__(self, "distance_to_goal_m", d)
        if self.action is not None:
            object.__setattr__(self, "action", _action_name(self.action))

    @property
    def stop_called(self) -> bool:
        """Whether this step was STOP."""
        return self.action == "STOP"


@dataclass(frozen=True)
class EpisodeInfo:
    """What the measures need from an episode; `goal_position` is informational only."""

    geodesic_start_m: float
    gt_locations: tuple[Vec3, ...]
    success_distance_m: float = SUCCESS_DISTANCE_M
    goal_position: Vec3 | None = None

    def __post_init__(self) -> None:
        gt = tuple(_vec3(p, "gt_locations entry") for p in self.gt_locations)
        if not gt:
            raise ValueError("gt_locations must hold at least the start position")
        if not (math.isfinite(self.geodesic_start_m) and self.geodesic_start_m >= 0):
            raise ValueError(f"geodesic_start_m must be finite and >= 0: {self.geodesic_start_m}")
        if not self.success_distance_m > 0:
            raise ValueError(f"success_distance_m must be > 0, got {self.success_distance_m}")
        object.__setattr__(self, "gt_locations", gt)
        object.__setattr__(self, "geodesic_start_m", float(self.geodesic_start_m))
        if self.goal_position is not None:
            object.__setattr__(self, "goal_position", _vec3(self.goal_position, "goal_position"))

    @classmethod
    def from_episode(
        cls, episode: Episode, gt: EpisodeGT, success_distance_m: float = SUCCESS_DISTANCE_M
    ) -> EpisodeInfo:
        """The info of an R2R-CE episode and its ground truth."""
        return cls(
            episode.geodesic_distance_m,
            tuple(map(tuple, gt.locations)),
            success_distance_m,
            tuple(episode.goal_position),
        )


def _dtw_row(prev: np.ndarray | None, cost: np.ndarray) -> np.ndarray:
    """Next row of the DTW table D[i, j] = cost[j] + min(D[i-1, j], D[i-1, j-1], D[i, j-1])."""
    if prev is None:  # the row before the first: only D[-1, -1] = 0 is reachable
        a = np.full_like(cost, np.inf)
        a[0] = 0.0
    else:
        a = prev.copy()
        a[1:] = np.minimum(prev[1:], prev[:-1])
    # x_j = c_j + min(a_j, x_{j-1}) unrolls to S_j + min_{k<=j}(a_k - S_{k-1}), S = cumsum(c),
    # which vectorises the in-row dependency.
    s = np.cumsum(cost)
    s_before = np.concatenate(([0.0], s[:-1]))
    return s + np.minimum.accumulate(a - s_before)


def dtw_distance(a: Sequence[Sequence[float]], b: Sequence[Sequence[float]]) -> float:
    """Exact DTW cost between two point sequences with Euclidean point distances."""
    pa, pb = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    if len(pa) == 0 or len(pb) == 0:
        raise ValueError("DTW needs two non-empty sequences")
    row = None
    for p in pa:
        row = _dtw_row(row, np.linalg.norm(pb - p, axis=1))
    return float(row[-1])


class Measure:
    """A habitat-style measure: `reset_metric` at the start, `update_metric` after each step."""

    uuid: ClassVar[str]

    def __init__(self) -> None:
        self._metric = 0.0

    def reset_metric(self, info: EpisodeInfo, state: NavState) -> None:
        """Start an episode at `state`: zero, then count the start (habitat's reset does too)."""
        self._info, self._metric = info, 0.0
        self.update_metric(state)

    def update_metric(self, state: NavState) -> None:
        """Consume one step; `state` is the agent after `state.action`."""
        raise NotImplementedError

    def get_metric(self) -> float:
        """The current value."""
        return float(self._metric)


class NavigationError(Measure):
    """NE: geodesic distance from the current (finally: last) position to the goal, metres."""

    uuid = "ne"

    def update_metric(self, state: NavState) -> None:
        """Track the latest distance."""
        self._metric = state.distance_to_goal_m


class OracleSuccess(Measure):
    """OSR: 1 once any visited position (start included) is within the success distance."""

    uuid = "osr"

    def update_metric(self, state: NavState) -> None:
        """Latch to 1 when within the radius."""
        self._metric = float(
            self._metric or state.distance_to_goal_m < self._info.success_distance_m
        )


class Success(Measure):
    """SR: 1 if this step is STOP and the agent is within the success distance."""

    uuid = "sr"

    def update_metric(self, state: NavState) -> None:
        """Judge the step; only a STOP can succeed."""
        self._metric = float(
            state.stop_called and state.distance_to_goal_m < self._info.success_distance_m
        )


class PathLength(Measure):
    """Path length: sum of Euclidean distances between successive positions, metres."""

    uuid = "path_length_m"

    def reset_metric(self, info: EpisodeInfo, state: NavState) -> None:
        """Start at 0 from the start position."""
        self._previous, self._metric = np.asarray(state.position), 0.0

    def update_metric(self, state: NavState) -> None:
        """Add the segment just walked."""
        current = np.asarray(state.position)
        self._metric += float(np.linalg.norm(current - self._previous))
        self._previous = current


class Steps(Measure):
    """Steps: the number of actions taken; STOP counts as an action."""

    uuid = "steps"

    def reset_metric(self, info: EpisodeInfo, state: NavState) -> None:
        """No action yet."""
        self._metric = 0.0

    def update_metric(self, state: NavState) -> None:
        """One more action."""
        self._metric += 1.0


class SPL(Measure):
    """SPL = SR * d_0 / max(path_length, d_0); reads `Success` and `PathLength` (update first)."""

    uuid = "spl"

    def __init__(self, success: Success, path_length: PathLength) -> None:
        super().__init__()
        self._success, self._path_length = success, path_length

    def update_metric(self, state: NavState) -> None:
        """Recompute from the dependencies."""
        d0 = self._info.geodesic_start_m
        denom = max(self._path_length.get_metric(), d0)
        # d_0 = path = 0 (start on the goal, never moved) is a perfect path; habitat gives NaN
        self._metric = self._success.get_metric() * (d0 / denom if denom > 0 else 1.0)


class NDTW(Measure):
    """nDTW = exp(-DTW(path, gt_locations) / (len(gt_locations) * success distance)), exact DTW."""

    uuid = "ndtw"

    def reset_metric(self, info: EpisodeInfo, state: NavState) -> None:
        """Start the agent path at the start position."""
        self._gt = np.asarray(info.gt_locations, dtype=float)
        self._scale = len(self._gt) * info.success_distance_m
        self._last: Vec3 | None = None
        self._row: np.ndarray | None = None
        self.update_metric(state)

    def update_metric(self, state: NavState) -> None:
        """Extend the DTW table by one row unless the agent did not move (VLN-CE's rule)."""
        if state.position == self._last:
            return
        self._last = state.position
        # one row per agent point keeps a whole episode O(n*m) instead of O(n^2*m)
        self._row = _dtw_row(self._row, np.linalg.norm(self._gt - state.position, axis=1))
        self._metric = math.exp(-float(self._row[-1]) / self._scale)


class SDTW(Measure):
    """SDTW = SR * nDTW; reads `Success` and `NDTW` (update them first)."""

    uuid = "sdtw"

    def __init__(self, success: Success, ndtw: NDTW) -> None:
        super().__init__()
        self._success, self._ndtw = success, ndtw

    def update_metric(self, state: NavState) -> None:
        """Recompute from the dependencies."""
        self._metric = self._success.get_metric() * self._ndtw.get_metric()


class EpisodeMetrics:
    """All the measures of one episode, reset and updated together in dependency order."""

    def __init__(self) -> None:
        sr, pl, ndtw = Success(), PathLength(), NDTW()
        self.measures: tuple[Measure, ...] = (
            *(NavigationError(), OracleSuccess(), sr, pl, Steps()),
            *(SPL(sr, pl), ndtw, SDTW(sr, ndtw)),
        )
        self._started = self._stopped = False

    def reset(self, info: EpisodeInfo, state: NavState) -> None:
        """Start an episode with the agent at its start `state`."""
        for m in self.measures:
            m.reset_metric(info, state)
        self._started, self._stopped = True, False

    def update(self, state: NavState) -> None:
        """Consume one step (the agent after `state.action`)."""
        if not self._started:
            raise ValueError("reset() must start the episode before update()")
        if self._stopped:
            raise ValueError("the episode already ended with STOP; no action may follow it")
        if state.action is None:
            raise ValueError("a step needs the action that was taken")
        for m in self.measures:
            m.update_metric(state)
        self._stopped = state.stop_called

    def get_metrics(self) -> dict[str, float]:
        """Every metric by its uuid, in `METRIC_UUIDS` order."""
        values = {m.uuid: m.get_metric() for m in self.measures}
        return {u: values[u] for u in METRIC_UUIDS}


def _check_lengths(positions: Sequence, distances_m: Sequence, actions: Sequence) -> None:
    if len(positions) != len(distances_m) or len(positions) != len(actions) + 1:
        raise ValueError(
            f"positions ({len(positions)}), distances_m ({len(distances_m)}) and actions "
            f"({len(actions)}) disagree: positions and distances_m hold the start and one "
            "entry per action, so both need len(actions) + 1 entries"
        )


def evaluate_trajectory(
    positions: Sequence[Sequence[float]],
    distances_m: Sequence[float],
    actions: Sequence[str | int],
    gt_locations: Sequence[Sequence[float]],
    geodesic_start_m: float,
    success_distance_m: float = SUCCESS_DISTANCE_M,
) -> dict[str, float]:
    """All metrics of a whole trajectory, by driving `EpisodeMetrics` step by step."""
    _check_lengths(positions, distances_m, actions)
    metrics = EpisodeMetrics()
    info = EpisodeInfo(geodesic_start_m, tuple(gt_locations), success_distance_m)
    metrics.reset(info, NavState(positions[0], distances_m[0]))
    for p, d, a in zip(positions[1:], distances_m[1:], actions, strict=True):
        metrics.update(NavState(p, d, a))
    return metrics.get_metrics()


def _rnd(x: float) -> float:
    return round(float(x), _METRE_DECIMALS)


def build_record(
    episode_id: int | str,
    positions: Sequence[Sequence[float]],
    distances_m: Sequence[float],
    actions: Sequence[str | int],
    gt_locations: Sequence[Sequence[float]],
    geodesic_start_m: float,
    success_distance_m: float = SUCCESS_DISTANCE_M,
) -> dict[str, Any]:
    """The JSON-able per-episode record of docs/evaluation-format.md (metrics included)."""
    metrics = evaluate_trajectory(
        positions, distances_m, actions, gt_locations, geodesic_start_m, success_distance_m
    )
    names = [_action_name(a) for a in actions]
    metric_fields: dict[str, Any] = {
        u: round(v, _METRE_DECIMALS if u in ("ne", "path_length_m") else _RATIO_DECIMALS)
        for u, v in metrics.items()
    }
    metric_fields["steps"] = int(metrics["steps"])
    return {
        "episode_id": episode_id,
        "stop_called": bool(names) and names[-1] == "STOP",
        "geodesic_start_m": _rnd(geodesic_start_m),
        "distance_final_m": _rnd(distances_m[-1]),
        "success_distance_m": float(success_distance_m),
        **metric_fields,
        "positions": [[_rnd(v) for v in p] for p in positions],
        "distances_m": [_rnd(d) for d in distances_m],
        "actions": names,
        "gt_locations": [[_rnd(v) for v in p] for p in gt_locations],
    }


def validate_record(record: Any) -> None:
    """Raise ValueError if `record` lacks a required key or its trajectory lengths disagree."""
    if not isinstance(record, dict):
        raise ValueError(f"a record must be a JSON object, got {type(record).__name__}")
    for key in RECORD_KEYS:
        if key not in record:
            raise ValueError(f"missing key {key!r}")
    for key in _PATH_KEYS:
        if not isinstance(record[key], list):
            raise ValueError(f"{key!r} must be a list, got {type(record[key]).__name__}")
    _check_lengths(record["positions"], record["distances_m"], record["actions"])


def write_records(path: str | Path, records: Iterable[dict[str, Any]]) -> None:
    """Write records as JSON lines (`episodes.jsonl`), one episode per line."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", encoding="utf-8") as f:
        for record in records:
            f.write(json.dumps(record, allow_nan=False) + "\n")


def read_records(path: str | Path) -> list[dict[str, Any]]:
    """Read and validate an `episodes.jsonl`; ValueError names the bad line and why."""
    records = []
    with Path(path).open(encoding="utf-8") as f:
        for lineno, line in enumerate(f, start=1):
            if not line.strip():
                continue
            try:
                record = json.loads(line)
                validate_record(record)
            except ValueError as e:  # JSONDecodeError is a ValueError too
                raise ValueError(f"{path}: line {lineno}: {e}") from e
            records.append(record)
    return records


def summarize(records: Iterable[dict[str, Any]]) -> dict[str, Any]:
    """The `summary.json` body: the mean of every metric and the episode count."""
    records = list(records)
    if not records:
        raise ValueError("cannot summarize zero episodes")
    summary: dict[str, Any] = {
        u: round(sum(float(r[u]) for r in records) / len(records), _RATIO_DECIMALS)
        for u in METRIC_UUIDS
    }
    summary["episodes"] = len(records)
    return summary
