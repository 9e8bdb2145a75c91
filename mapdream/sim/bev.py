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
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from mapdream.sim.motion import Pose
from mapdream.sim.navgrid import DistanceField, NavGrid
from mapdream.sim.scene import Scene

UNOBSERVED = 128
OBSERVED_FREE = 255
OBSERVED_BLOCKED = 0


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
        tall = np.zeros(len(scene.objects) + 1, bool)
        for obj in scene.objects:
            tall[obj.object_id] = obj.height_m > spec.camera_height_m
        walls = ~grid.free & (grid.object_ids < 0)
        self._blocks_sight = walls | tall[grid.object_ids]  # index -1 hits the spare False
        self.seen = np.zeros(grid.shape, bool)
        lm = np.zeros(len(scene.objects) + 1, bool)
        lm[list(landmark_ids)] = True
        self._landmark = np.where(lm[grid.object_ids] & (grid.object_ids >= 0), 255, 0).astype(
            np.uint8
        )
        self._finite = np.isfinite(field.values)
        self._dist = np.where(self._finite, field.values, 0).astype(np.float32)
        n_rays = max(int(math.radians(spec.hfov_deg) * spec.max_range_m / grid.res_m), 8)
        self._ray_angles = np.radians(np.linspace(-spec.hfov_deg / 2, spec.hfov_deg / 2, n_rays))
        self._ray_r = np.arange(0.0, spec.max_range_m, grid.res_m * 0.7)

    def observe(self, pose: Pose) -> None:
        """Mark the cells in the camera's view from `pose` as seen."""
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
        self.seen[rows[visible], cols[visible]] = True

    def _affine(self, pose: Pose) -> np.ndarray:
        """The 2x3 map from BEV pixel (u, v) to fractional grid cell (col, row)."""
        g, s = self.grid, self.spec
        c = s.size_px / 2
        k = s.m_per_px / g.res_m
        fx, fz = -math.sin(pose.heading_rad), -math.cos(pose.heading_rad)
        rx, rz = math.cos(pose.heading_rad), -math.sin(pose.heading_rad)
        # world = pose + (u + .5 - c) * mpp * right + (c - v - .5) * mpp * forward
        col0 = (pose.x - g.origin_x) / g.res_m - 0.5 + k * (rx * (0.5 - c) + fx * (c - 0.5))
        row0 = (pose.z - g.origin_z) / g.res_m - 0.5 + k * (rz * (0.5 - c) + fz * (c - 0.5))
        return np.array([[k * rx, -k * fx, col0], [k * rz, -k * fz, row0]], np.float64)

    def render(self, pose: Pose) -> np.ndarray:
        """The BEV image at `pose`: uint8 (size_px, size_px, 3)."""
        s = self.spec.size_px
        m = self._affine(pose)
        flags = cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP
        # a blocked cell next to seen floor counts as seen: rays graze walls at shallow angles
        # and would otherwise leave them dotted
        seen_floor = (self.seen & self.grid.free).astype(np.uint8)
        near_floor = cv2.dilate(seen_floor, np.ones((5, 5), np.uint8)).astype(bool)
        seen = self.seen | (near_floor & ~self.grid.free)
        occ_src = np.where(
            seen, np.where(self.grid.free, OBSERVED_FREE, OBSERVED_BLOCKED), UNOBSERVED
        )
        occ = cv2.warpAffine(
            occ_src.astype(np.uint8), m, (s, s), flags=flags, borderValue=UNOBSERVED
        )
        d = cv2.warpAffine(self._dist, m, (s, s), flags=flags, borderValue=0)
        ok = cv2.warpAffine(self._finite.astype(np.uint8), m, (s, s), flags=flags, borderValue=0)
        d_agent = self.field.at(pose.x, pose.z)
        rel = 128.0 + 127.0 * (d_agent - d) / self.spec.distance_range_m
        dist = np.where(ok > 0, np.clip(rel, 1, 255), 0).astype(np.uint8)
        lm = cv2.warpAffine(self._landmark, m, (s, s), flags=flags, borderValue=0)
        return np.stack([occ, dist, lm], axis=-1)
