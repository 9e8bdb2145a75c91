"""Ground-truth BEV maps: the paper's three channels ("Map Supervision", Sec. 3.3.1).

An egocentric, agent-centred image, agent at the centre facing up (image right is the agent's
right), `size_px` square over `extent_m`, so `m_per_px = extent_m / size_px` (0.1 m at the
default 96 px over 9.6 m; 192 and 384 px keep the extent and refine the resolution):

- channel 0, Occupancy: 0 observed impassable, 128 unobserved, 255 observed traversable.
  "Observed" is what the camera has actually seen this episode: rays over the 90 deg field
  of view up to `max_range_m`, stopped by walls and by furniture taller than the camera
  (fridges, shelves, wardrobes, tall plants); lower furniture is seen (as impassable) but
  does not hide what is behind it. Blocked cells within 0.1 m of seen floor count as
  seen too, so that walls met at grazing angles show as solid lines.
- channel 1, Distance: the geodesic distance d to the goal, relative to the agent's own d_a,
  `128 + 127 * (d_a - d) / distance_range_m`, clipped to [1, 255]: brighter is closer to the
  goal, 128 is as far as the agent, and 0 marks cells the agent's centre cannot occupy.
- channel 2, Landmark: 255 on the footprints of the objects the instruction mentions, else 0.

`view_targets` / `ViewTargets` give the frame encoder's dense pretraining targets (issue 17:
the counterpart of the paper's pretrained vision towers) in the same frame and extent: what
the current view alone shows. Channel 0 is the occupancy above for a builder that has
observed only the current pose; channel 1 the object category (1 + its index in
`VIEW_CATEGORIES`, 0 none) and channel 2 the room type (1 + its index in `VIEW_ROOM_TYPES`, 0
none) on the cells that view sees. Both use the same ray casting and warp as `BEVBuilder`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from mapdream.sim.bev_codes import (
    OBSERVED_BLOCKED,
    OBSERVED_FREE,
    UNOBSERVED,
    VIEW_CATEGORIES,
    VIEW_ROOM_TYPES,
)
from mapdream.sim.motion import Pose
from mapdream.sim.navgrid import DistanceField, NavGrid
from mapdream.sim.scene import Scene


@dataclass(frozen=True)
class BEVSpec:
    """Size, extent and visibility model of the BEV image."""

    size_px: int = 96
    extent_m: float = 9.6
    max_range_m: float = 6.0
    hfov_deg: float = 90.0
    distance_range_m: float = 5.0
    camera_height_m: float = 1.25

    @property
    def m_per_px(self) -> float:
        return self.extent_m / self.size_px

    def __post_init__(self) -> None:
        if self.size_px % 16:
            raise ValueError(
                f"BEV size_px must be a multiple of 16 (the tokenizer's stride), got {self.size_px}"
            )


class Sight:
    """The camera's visibility model in one scene: which grid cells a pose's view reaches."""

    def __init__(self, scene: Scene, grid: NavGrid, spec: BEVSpec = BEVSpec()) -> None:
        self.grid = grid
        tall = np.zeros(len(scene.objects) + 1, bool)
        for obj in scene.objects:
            tall[obj.object_id] = obj.height_m > spec.camera_height_m
        walls = ~grid.free & (grid.object_ids < 0)
        self._blocks_sight = walls | tall[grid.object_ids]  # index -1 hits the spare False
        n_rays = max(int(math.radians(spec.hfov_deg) * spec.max_range_m / grid.res_m), 8)
        self._ray_angles = np.radians(np.linspace(-spec.hfov_deg / 2, spec.hfov_deg / 2, n_rays))
        self._ray_r = np.arange(0.0, spec.max_range_m, grid.res_m * 0.7)

    def cells(self, pose: Pose) -> tuple[np.ndarray, np.ndarray]:
        """The (rows, cols) of the cells in the camera's view from `pose` (with repeats)."""
        g = self.grid
        h, w = g.shape
        ang = pose.heading_rad + self._ray_angles  # (R,)
        xs = pose.x - np.sin(ang)[:, None] * self._ray_r[None, :]  # (R, S)
        zs = pose.z - np.cos(ang)[:, None] * self._ray_r[None, :]
        cols = ((xs - g.origin_x) / g.res_m).astype(np.int32)
        rows = ((zs - g.origin_z) / g.res_m).astype(np.int32)
        inside = (cols >= 0) & (cols < w) & (rows >= 0) & (rows < h)
        cols = np.clip(cols, 0, w - 1)
        rows = np.clip(rows, 0, h - 1)
        blocked = self._blocks_sight[rows, cols] | ~inside
        # a ray sees up to and including its first blocking cell
        first = np.where(blocked.any(axis=1), blocked.argmax(axis=1), blocked.shape[1] - 1)
        visible = (np.arange(blocked.shape[1])[None, :] <= first[:, None]) & inside
        return rows[visible], cols[visible]


def _affine(grid: NavGrid, spec: BEVSpec, pose: Pose) -> np.ndarray:
    """The 2x3 map from BEV pixel (u, v) to fractional grid cell (col, row)."""
    g, s = grid, spec
    c = s.size_px / 2
    k = s.m_per_px / g.res_m
    fx, fz = -math.sin(pose.heading_rad), -math.cos(pose.heading_rad)
    rx, rz = math.cos(pose.heading_rad), -math.sin(pose.heading_rad)
    # world = pose + (u + .5 - c) * mpp * right + (c - v - .5) * mpp * forward
    col0 = (pose.x - g.origin_x) / g.res_m - 0.5 + k * (rx * (0.5 - c) + fx * (c - 0.5))
    row0 = (pose.z - g.origin_z) / g.res_m - 0.5 + k * (rz * (0.5 - c) + fz * (c - 0.5))
    return np.array([[k * rx, -k * fx, col0], [k * rz, -k * fz, row0]], np.float64)


def _warp(src: np.ndarray, m: np.ndarray, size_px: int, border: float | tuple) -> np.ndarray:
    """Grid raster(s) (H, W[, C]) sampled into the egocentric BEV frame by the affine `m`."""
    flags = cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP
    return cv2.warpAffine(src, m, (size_px, size_px), flags=flags, borderValue=border)


def _occupancy(free: np.ndarray, seen: np.ndarray) -> np.ndarray:
    """The occupancy raster of the `seen` cells of a grid's `free` mask: uint8 (H, W) codes."""
    # a blocked cell next to seen floor counts as seen: rays graze walls at shallow angles
    # and would otherwise leave them dotted
    seen_floor = (seen & free).astype(np.uint8)
    near_floor = cv2.dilate(seen_floor, np.ones((5, 5), np.uint8)).astype(bool)
    seen = seen | (near_floor & ~free)
    code = np.where(free, OBSERVED_FREE, OBSERVED_BLOCKED).astype(np.uint8)
    return np.where(seen, code, np.uint8(UNOBSERVED))


class BEVBuilder:
    """Accumulates what the agent has seen in one episode and renders the three channels."""

    def __init__(
        self,
        scene: Scene,
        grid: NavGrid,
        field: DistanceField,
        landmark_ids: list[int] | tuple[int, ...],
        spec: BEVSpec = BEVSpec(),
    ) -> None:
        self.grid = grid
        self.field = field
        self.spec = spec
        self.sight = Sight(scene, grid, spec)
        self.seen = np.zeros(grid.shape, bool)
        lm = np.zeros(len(scene.objects) + 1, bool)
        lm[list(landmark_ids)] = True
        self._landmark = np.where(lm[grid.object_ids] & (grid.object_ids >= 0), 255, 0).astype(
            np.uint8
        )
        self._finite = np.isfinite(field.values)
        self._dist = np.where(self._finite, field.values, 0).astype(np.float32)

    def observe(self, pose: Pose) -> None:
        """Mark the cells in the camera's view from `pose` as seen."""
        rows, cols = self.sight.cells(pose)
        self.seen[rows, cols] = True

    def render(self, pose: Pose) -> np.ndarray:
        """The BEV image at `pose`: uint8 (size_px, size_px, 3)."""
        s = self.spec.size_px
        m = _affine(self.grid, self.spec, pose)
        occ = _warp(_occupancy(self.grid.free, self.seen), m, s, UNOBSERVED)
        d = _warp(self._dist, m, s, 0)
        ok = _warp(self._finite.astype(np.uint8), m, s, 0)
        d_agent = self.field.at(pose.x, pose.z)
        rel = 128.0 + 127.0 * (d_agent - d) / self.spec.distance_range_m
        dist = np.where(ok > 0, np.clip(rel, 1, 255), 0).astype(np.uint8)
        lm = _warp(self._landmark, m, s, 0)
        return np.stack([occ, dist, lm], axis=-1)


class ViewTargets:
    """The current view's dense targets in one scene (see the module docstring): per pose,
    uint8 (size_px, size_px, 3) = occupancy of this view alone, object category, room type."""

    def __init__(self, scene: Scene, grid: NavGrid, spec: BEVSpec = BEVSpec()) -> None:
        self.grid, self.spec = grid, spec
        self.sight = Sight(scene, grid, spec)
        category = np.zeros(len(scene.objects) + 1, np.uint8)  # index -1: the spare 0
        for obj in scene.objects:
            category[obj.object_id] = 1 + VIEW_CATEGORIES.index(obj.category)
        room = np.zeros(max((r.room_id for r in scene.rooms), default=0) + 2, np.uint8)
        for r in scene.rooms:
            room[r.room_id] = 1 + VIEW_ROOM_TYPES.index(r.room_type)
        # (H, W, 2): the category and room-type id of every cell, 0 where none
        self._ids = np.stack([category[grid.object_ids], room[grid.room_ids]], axis=-1)

    def render(self, pose: Pose) -> np.ndarray:
        """The targets at `pose`: uint8 (size_px, size_px, 3)."""
        rows, cols = self.sight.cells(pose)
        # only the view's bounding box (plus the 2-cell reach of `_occupancy`'s dilation) can
        # be seen: work on that crop, a few times smaller than a whole house
        h, w = self.grid.shape
        r0, c0 = max(int(rows.min()) - 2, 0), max(int(cols.min()) - 2, 0)
        r1, c1 = min(int(rows.max()) + 3, h), min(int(cols.max()) + 3, w)
        seen = np.zeros((r1 - r0, c1 - c0), bool)
        seen[rows - r0, cols - c0] = True
        occ = _occupancy(self.grid.free[r0:r1, c0:c1], seen)  # (h', w')
        ids = np.where((occ != UNOBSERVED)[..., None], self._ids[r0:r1, c0:c1], 0)  # (h', w', 2)
        src = np.concatenate([occ[..., None], ids], axis=-1)
        m = _affine(self.grid, self.spec, pose)
        m[:, 2] -= (c0, r0)  # grid cell -> crop cell
        return _warp(src, m, self.spec.size_px, (UNOBSERVED, 0, 0))


def view_targets(scene: Scene, grid: NavGrid, pose: Pose, spec: BEVSpec = BEVSpec()) -> np.ndarray:
    """The current view's dense targets at `pose`: uint8 (size_px, size_px, 3) (`ViewTargets`;
    build one of those to render many poses of a scene)."""
    return ViewTargets(scene, grid, spec).render(pose)
