"""The benchmark's splits: which houses, how many episodes, and how an episode is drawn.

Splits have disjoint scene seeds (`val_unseen` and `rxr_val_unseen` never share a house
with `train`); `val_seen` draws new episodes in training houses. Episode lengths follow
R2R-CE: the start-goal geodesic distance is drawn from the real val_unseen deciles
(piecewise-linear quantile function), start and goal lie in different rooms, and the start
heading is uniform. RxR-like episodes are longer (geodesic scaled by `geodesic_scale`) and
carry finer-grained, longer instructions (`style="rxr"`).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from mapdream.sim.episode import Episode, EpisodeGT
from mapdream.sim.expert import ExpertConfig, ShortestPathExpert
from mapdream.sim.house import generate_house
from mapdream.sim.instructions import describe_path
from mapdream.sim.motion import Pose
from mapdream.sim.navgrid import NavGrid
from mapdream.sim.scene import Scene, heading_to_quaternion

# R2R-CE val_unseen start-goal geodesic (m): 10%..90% deciles, from the reference README.
R2R_GEODESIC_DECILES_M = (5.8, 6.6, 7.2, 7.9, 8.4, 9.1, 10.0, 11.0, 12.8)
_QUANTILES = (0.0, *np.linspace(0.1, 0.9, 9), 1.0)
_GEODESIC_TAILS_M = (4.0, 16.0)
SUCCESS_RADIUS_M = 3.0


@dataclass(frozen=True)
class SplitSpec:
    """How one split is made."""

    name: str
    scene_seed_start: int
    n_scenes: int
    episodes_per_scene: int
    style: str = "r2r"
    geodesic_scale: float = 1.0
    episode_seed: int = 0  # separates val_seen's episodes from train's in the same houses
    min_rooms: int = 3


SPLITS: dict[str, SplitSpec] = {
    s.name: s
    for s in (
        SplitSpec("train", 0, 300, 12),
        SplitSpec("val_seen", 0, 60, 5, episode_seed=1),
        SplitSpec("val_unseen", 1_000_000, 100, 10, episode_seed=2),
        SplitSpec("rxr_val_unseen", 2_000_000, 60, 8, "rxr", 1.6, episode_seed=3, min_rooms=6),
    )
}


def get_split(
    name: str, n_scenes: int | None = None, episodes_per_scene: int | None = None
) -> SplitSpec:
    """The named split, optionally resized (fewer houses or episodes, same seeds)."""
    if name not in SPLITS:
        raise ValueError(f"unknown split {name!r}; expected one of {sorted(SPLITS)}")
    spec = SPLITS[name]
    return dataclasses.replace(
        spec,
        n_scenes=spec.n_scenes if n_scenes is None else n_scenes,
        episodes_per_scene=spec.episodes_per_scene
        if episodes_per_scene is None
        else episodes_per_scene,
    )


def sample_geodesic_m(rng: np.random.Generator, scale: float = 1.0) -> float:
    """A start-goal distance drawn from R2R-CE's distribution (times `scale`)."""
    knots = (_GEODESIC_TAILS_M[0], *R2R_GEODESIC_DECILES_M, _GEODESIC_TAILS_M[1])
    return float(np.interp(rng.random(), _QUANTILES, knots)) * scale


def _reference_path(locations: list[list[float]], goal: list[float]) -> list[list[float]]:
    """A sparse path like R2R's nav-graph nodes: about every 2 m, start and goal included."""
    pts = np.asarray(locations, float)
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    along = np.concatenate([[0.0], np.cumsum(seg)])
    n = int(np.clip(round(along[-1] / 2.0), 3, 6))
    idx = np.searchsorted(along, np.linspace(0, along[-1], n + 1)[1:-1])
    return [locations[0], *(locations[i] for i in idx), goal]


def sample_episode(
    rng: np.random.Generator, scene: Scene, grid: NavGrid, spec: SplitSpec, episode_id: int
) -> tuple[Episode, EpisodeGT] | None:
    """One episode in `scene`, or None when no start-goal pair of the wanted length exists."""
    config = ExpertConfig()
    roomy = grid.roomy(config.plan_margin_m)  # starts and goals the expert plans from
    rows, cols = np.nonzero(roomy & (grid.room_ids >= 0))
    i = int(rng.integers(len(rows)))
    sx, sz = grid.to_world(rows[i], cols[i])
    start_room = int(grid.room_ids[rows[i], cols[i]])
    from_start = grid.geodesic_field(sx, sz, margin_m=config.plan_margin_m).values
    want = sample_geodesic_m(rng, spec.geodesic_scale)
    ok = np.isfinite(from_start) & (grid.room_ids >= 0) & (grid.room_ids != start_room)
    if not ok.any():
        return None
    err = np.where(ok, np.abs(from_start - want), np.inf)
    close = np.flatnonzero(err.ravel() <= max(0.25, float(err.min())))
    k = int(rng.choice(close))
    gx, gz = grid.to_world(*divmod(k, grid.shape[1]))
    field = grid.geodesic_field(gx, gz)  # the true geodesic, for the episode's info and metrics
    start = Pose(sx, sz, float(rng.uniform(-math.pi, math.pi)))
    gt, poses = ShortestPathExpert.toward(grid, gx, gz, config).trajectory(start)
    if gt.actions[-1] != 0:
        raise RuntimeError(  # a bug in the expert or the grid, never data to skip silently
            f"expert did not reach the goal in {scene.scene_id} from {start} to ({gx}, {gz})"
        )
    instruction = describe_path(scene, poses, rng, style=spec.style)
    goal = [gx, 0.0, gz]
    episode = Episode(
        episode_id=episode_id,
        trajectory_id=episode_id,
        scene_id=scene.scene_id,
        start_position=start.position3(),
        start_rotation=heading_to_quaternion(start.heading_rad),
        goals=[{"position": goal, "radius": SUCCESS_RADIUS_M}],
        reference_path=_reference_path(gt.locations, goal),
        instruction_text=instruction.text,
        info={
            "geodesic_distance": round(field.at(sx, sz), 4),
            "landmark_object_ids": list(instruction.landmark_object_ids),
            "dataset": spec.style,
            "scene_seed": scene.seed,
        },
    )
    return episode, gt


def iter_scenes(spec: SplitSpec) -> Iterator[Scene]:
    """The split's houses: consecutive seeds from `scene_seed_start`, skipping houses with
    fewer than `min_rooms` rooms (so a scene id alone regenerates its house)."""
    seed = spec.scene_seed_start
    made = 0
    while made < spec.n_scenes:
        scene = generate_house(seed)
        seed += 1
        if len(scene.rooms) >= spec.min_rooms:
            made += 1
            yield scene


def iter_split(spec: SplitSpec, skip_per_scene: int = 0) -> Iterator[tuple[Episode, EpisodeGT]]:
    """Every episode of the split, house by house, deterministically.

    `skip_per_scene` K: leave out each house's first K episodes, so that a second collection
    adds new paths beside one of K per house (the ids are those of the split with K more
    per house).
    """
    episode_id = 1
    per_scene = spec.episodes_per_scene + skip_per_scene
    for scene in iter_scenes(spec):
        seed = scene.seed
        grid = NavGrid.from_scene(scene)
        rng = np.random.default_rng([seed, spec.episode_seed, 7])
        made = tries = 0
        while made < per_scene and tries < 4 * per_scene:
            tries += 1
            pair = sample_episode(rng, scene, grid, spec, episode_id)
            if pair is not None:
                if made >= skip_per_scene:
                    yield pair
                episode_id += 1
                made += 1
