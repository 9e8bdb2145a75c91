"""Navigation grid and geodesic distances (checked against a brute-force grid search)."""

from __future__ import annotations

import heapq
import math

import numpy as np

from mapdream.sim.navgrid import NavGrid


def _brute_force(grid: NavGrid, source: tuple[int, int], reach: int = 4) -> np.ndarray:
    """Dijkstra over straight moves to every cell within `reach` whose segment stays navigable."""
    nav = grid.navigable
    h, w = nav.shape
    moves = [
        (dr, dc)
        for dr in range(-reach, reach + 1)
        for dc in range(-reach, reach + 1)
        if (dr or dc) and math.gcd(abs(dr), abs(dc)) == 1
    ]

    # clear[m][r, c]: the straight segment from (r, c) along move m stays navigable
    pad = reach
    padded = np.pad(nav, pad)
    clear = []
    for dr, dc in moves:
        n = 4 * max(abs(dr), abs(dc))
        ok = np.ones_like(nav)
        for i in range(1, n + 1):
            sr, sc = pad + round(dr * i / n), pad + round(dc * i / n)
            ok &= padded[sr : sr + h, sc : sc + w]
        clear.append(ok)

    dist = np.full((h, w), np.inf)
    dist[source] = 0.0
    heap = [(0.0, source)]
    while heap:
        d, (r, c) = heapq.heappop(heap)
        if d > dist[r, c]:
            continue
        for (dr, dc), ok in zip(moves, clear, strict=True):
            nr, nc = r + dr, c + dc
            if ok[r, c]:
                nd = d + math.hypot(dr, dc) * grid.res_m
                if nd < dist[nr, nc]:
                    dist[nr, nc] = nd
                    heapq.heappush(heap, (nd, (nr, nc)))
    return dist


def test_geodesic_matches_brute_force(house3):
    _, grid = house3
    rows, cols = np.nonzero(grid.navigable)
    rng = np.random.default_rng(0)
    src = int(rng.integers(len(rows)))
    field = grid.geodesic_field(*grid.to_world(rows[src], cols[src]))
    truth = _brute_force(grid, (rows[src], cols[src]))
    picks = rng.integers(len(rows), size=60)
    for k in picks:
        t = truth[rows[k], cols[k]]
        if not math.isfinite(t):
            assert not math.isfinite(field.values[rows[k], cols[k]])
            continue
        got = field.at(*grid.to_world(rows[k], cols[k]))
        assert abs(got - t) <= 0.03 * t + 0.1, (got, t)


def test_geodesic_is_euclidean_in_open_space_and_longer_through_walls(house6):
    scene, grid = house6
    room = next(r for r in scene.rooms if r.room_type == "hallway")
    cx, cz = room.rect.center
    field = grid.geodesic_field(cx, cz)
    for dx in (0.5, 1.0, 2.0):
        x, z = grid.nearest_navigable(cx + dx, cz)
        assert abs(field.at(x, z) - math.hypot(x - cx, z - cz)) < 0.05
    other = next(r for r in scene.rooms if r.room_type != "hallway")
    ox, oz = grid.nearest_navigable(*other.rect.center)
    assert field.at(ox, oz) > math.hypot(ox - cx, oz - cz) + 0.1


def test_furniture_and_walls_are_not_navigable(house6):
    scene, grid = house6
    for obj in scene.objects:
        assert not grid.is_navigable(*obj.center)
    r = scene.rooms[0].rect
    assert not grid.is_navigable(r.min_x + 0.05, r.center[1])  # within the agent radius of a wall
    assert not grid.is_navigable(r.min_x - 1.0, r.min_z - 1.0)  # outside the house
