"""The traversable area of a scene as a metric grid, and geodesic distances on it.

The grid is what the agent can stand on: floors of rooms and door openings, less furniture
footprints, eroded by the agent's radius (R2R-CE: 0.18 m). Geodesic distance is the
fast-marching solution of the eikonal equation on that grid (scikit-fmm, second order), the
continuous-space analogue of habitat's navmesh geodesic; it is exact to about a grid cell.
Rows index z and columns index x.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
import skfmm

from mapdream.sim.scene import Rect, Scene

GRID_RES_M = 0.05
AGENT_RADIUS_M = 0.18
_MARGIN_M = 0.5


@dataclass
class NavGrid:
    """Occupancy and navigability rasters of one scene.

    free: floor not covered by walls or furniture (what the BEV calls traversable).
    navigable: cells where the agent's centre may be (free eroded by the agent radius).
    room_ids / object_ids: which room / object covers a cell (-1 for none).
    """

    origin_x: float
    origin_z: float
    res_m: float
    free: np.ndarray  # (H, W) bool
    navigable: np.ndarray  # (H, W) bool
    room_ids: np.ndarray  # (H, W) int16
    object_ids: np.ndarray  # (H, W) int16
    agent_radius_m: float
    clearance_m: np.ndarray | None = None  # (H, W) float32: distance to the nearest blocked cell

    @classmethod
    def from_scene(
        cls, scene: Scene, res_m: float = GRID_RES_M, agent_radius_m: float = AGENT_RADIUS_M
    ) -> NavGrid:
        """Rasterize rooms, doors and furniture of `scene`."""
        b = scene.bounds
        ox, oz = b.min_x - _MARGIN_M, b.min_z - _MARGIN_M
        w = int(math.ceil((b.width_m + 2 * _MARGIN_M) / res_m))
        h = int(math.ceil((b.depth_m + 2 * _MARGIN_M) / res_m))
        free = np.zeros((h, w), bool)
        room_ids = np.full((h, w), -1, np.int16)
        object_ids = np.full((h, w), -1, np.int16)
        grid = cls(ox, oz, res_m, free, free, room_ids, object_ids, agent_radius_m)
        for room in scene.rooms:
            sl = grid._cells_of(room.rect)
            free[sl] = True
            room_ids[sl] = room.room_id
        for door in scene.doors:
            free[grid._cells_of(door.rect)] = True
        for obj in scene.objects:
            sl = grid._cells_of(obj.footprint)
            free[sl] = False
            object_ids[sl] = obj.object_id
        # distance (in cells) from each free cell to the nearest blocked one
        clearance = cv2.distanceTransform(free.astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
        grid.clearance_m = clearance * res_m
        grid.navigable = grid.clearance_m > agent_radius_m
        return grid

    def roomy(self, margin_m: float) -> np.ndarray:
        """Navigable cells with `margin_m` to spare beyond the agent radius."""
        assert self.clearance_m is not None
        return self.clearance_m > self.agent_radius_m + margin_m

    @property
    def shape(self) -> tuple[int, int]:
        return self.free.shape

    def _cells_of(self, rect: Rect) -> tuple[slice, slice]:
        """Cells whose centres lie inside `rect`."""
        c0 = int(math.ceil((rect.min_x - self.origin_x) / self.res_m - 0.5))
        c1 = int(math.floor((rect.max_x - self.origin_x) / self.res_m - 0.5)) + 1
        r0 = int(math.ceil((rect.min_z - self.origin_z) / self.res_m - 0.5))
        r1 = int(math.floor((rect.max_z - self.origin_z) / self.res_m - 0.5)) + 1
        return slice(max(r0, 0), max(r1, 0)), slice(max(c0, 0), max(c1, 0))

    def to_cell(self, x: float, z: float) -> tuple[int, int]:
        """(row, col) of the cell holding (x, z), clipped to the grid."""
        h, w = self.shape
        col = int((x - self.origin_x) / self.res_m)
        row = int((z - self.origin_z) / self.res_m)
        return min(max(row, 0), h - 1), min(max(col, 0), w - 1)

    def to_world(self, row: float, col: float) -> tuple[float, float]:
        """(x, z) of a cell centre (fractional cells allowed)."""
        return (
            float(self.origin_x + (col + 0.5) * self.res_m),
            float(self.origin_z + (row + 0.5) * self.res_m),
        )

    def is_navigable(self, x: float, z: float) -> bool:
        """Whether the agent's centre may stand at (x, z)."""
        h, w = self.shape
        col = (x - self.origin_x) / self.res_m
        row = (z - self.origin_z) / self.res_m
        if not (0 <= row < h and 0 <= col < w):
            return False
        return bool(self.navigable[int(row), int(col)])

    def nearest_navigable(
        self, x: float, z: float, mask: np.ndarray | None = None
    ) -> tuple[float, float]:
        """The navigable cell centre (of `mask`, default `navigable`) closest to (x, z)."""
        mask = self.navigable if mask is None else mask
        h, w = self.shape
        col = (x - self.origin_x) / self.res_m
        row = (z - self.origin_z) / self.res_m
        if 0 <= row < h and 0 <= col < w and mask[int(row), int(col)]:
            return float(x), float(z)
        rows, cols = np.nonzero(mask)
        px = self.origin_x + (cols + 0.5) * self.res_m
        pz = self.origin_z + (rows + 0.5) * self.res_m
        i = int(np.argmin((px - x) ** 2 + (pz - z) ** 2))
        return float(px[i]), float(pz[i])

    def geodesic_field(self, x: float, z: float, margin_m: float = 0.0) -> DistanceField:
        """Geodesic distance (m) from every navigable cell to the point (x, z).

        With `margin_m` > 0 the field covers only cells with that much clearance to spare:
        the expert plans on it so that its path never threads a gap the agent's discrete
        steps cannot hit.
        """
        mask = self.navigable if margin_m <= 0 else self.roomy(margin_m)
        gx, gz = self.nearest_navigable(x, z, mask)
        h, w = self.shape
        cx = self.origin_x + (np.arange(w) + 0.5) * self.res_m
        cz = self.origin_z + (np.arange(h) + 0.5) * self.res_m
        euclid = np.hypot(cx[None, :] - gx, cz[:, None] - gz)
        # zero level set: a small circle around the source; add its radius back afterwards
        r0 = 1.5 * self.res_m
        phi = np.ma.MaskedArray(euclid - r0, mask=~mask)
        dist = skfmm.distance(phi, dx=self.res_m, order=2)
        field = np.asarray(dist.filled(np.inf), np.float64) + r0
        inner = mask & (euclid <= r0)
        field[inner] = euclid[inner]
        # cells cut off from the source keep FMM's untouched value: mark them unreachable
        reachable = _reachable(mask, self.to_cell(gx, gz))
        field[~reachable] = np.inf
        return DistanceField(self, field.astype(np.float32), (gx, gz), mask)

    def all_rooms_connected(self) -> bool:
        """Whether one navigable component touches every room."""
        n, labels = cv2.connectedComponents(self.navigable.astype(np.uint8), connectivity=8)
        rooms = set(int(r) for r in np.unique(self.room_ids) if r >= 0)
        for label in range(1, n):
            touched = set(np.unique(self.room_ids[labels == label]).tolist()) - {-1}
            if rooms <= touched:
                return True
        return False


def _reachable(mask: np.ndarray, seed: tuple[int, int]) -> np.ndarray:
    """Cells of `mask` 8-connected to `seed`."""
    _, labels = cv2.connectedComponents(mask.astype(np.uint8), connectivity=8)
    return labels == labels[seed]


@dataclass
class DistanceField:
    """Geodesic distances to one target point over a `NavGrid`."""

    grid: NavGrid
    values: np.ndarray  # (H, W) float32 metres; inf where unreachable or blocked
    target: tuple[float, float]
    mask: np.ndarray  # (H, W) bool: the cells the field was computed over

    def at(self, x: float, z: float) -> float:
        """Geodesic distance (m) from (x, z) to the target.

        Off the navigable area (a position given by a caller, not reached by the agent)
        it is the distance of the nearest navigable cell plus the straight gap to it.
        """
        row, col = self.grid.to_cell(x, z)
        v = float(self.values[row, col])
        if math.isfinite(v):
            return v
        nx, nz = self.grid.nearest_navigable(x, z, np.isfinite(self.values))
        row, col = self.grid.to_cell(nx, nz)
        return float(self.values[row, col]) + math.hypot(nx - x, nz - z)

    def descend(self, x: float, z: float, length_m: float) -> list[tuple[float, float]]:
        """Cell centres along the steepest-descent path from (x, z), up to `length_m` long."""
        h, w = self.values.shape
        row, col = self.grid.to_cell(x, z)
        if not math.isfinite(self.values[row, col]):
            row, col = self.grid.to_cell(
                *self.grid.nearest_navigable(x, z, np.isfinite(self.values))
            )
        path = [self.grid.to_world(row, col)]
        steps = int(length_m / self.grid.res_m) + 1
        for _ in range(steps):
            r0, r1 = max(row - 1, 0), min(row + 2, h)
            c0, c1 = max(col - 1, 0), min(col + 2, w)
            window = self.values[r0:r1, c0:c1]
            k = int(np.argmin(window))
            nr, nc = r0 + k // window.shape[1], c0 + k % window.shape[1]
            if window.flat[k] >= self.values[row, col]:
                break  # at the target
            row, col = nr, nc
            path.append(self.grid.to_world(row, col))
        return path
