"""Ground-truth BEV: channel codes, orientation, visibility and sizes."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mapdream.sim.bev import (
    OBSERVED_BLOCKED,
    OBSERVED_FREE,
    UNOBSERVED,
    VIEW_CATEGORIES,
    VIEW_ROOM_TYPES,
    BEVBuilder,
    BEVSpec,
    ViewTargets,
    view_targets,
)
from mapdream.sim.motion import Pose


@pytest.fixture()
def builder(house6):
    scene, grid = house6
    goal = grid.nearest_navigable(*scene.rooms[3].rect.center)
    field = grid.geodesic_field(*goal)
    return scene, grid, field, BEVBuilder(scene, grid, field, [0, 1])


@pytest.mark.parametrize("size", [96, 192, 384])
def test_sizes_and_codes(house6, size):
    scene, grid = house6
    field = grid.geodesic_field(*grid.nearest_navigable(*scene.rooms[1].rect.center))
    b = BEVBuilder(scene, grid, field, [], BEVSpec(size_px=size))
    pose = Pose(*grid.nearest_navigable(*scene.rooms[0].rect.center), 0.0)
    b.observe(pose)
    bev = b.render(pose)
    assert bev.shape == (size, size, 3) and bev.dtype == np.uint8
    assert set(np.unique(bev[..., 0])) <= {OBSERVED_BLOCKED, UNOBSERVED, OBSERVED_FREE}
    assert bev[..., 2].max() == 0  # no landmarks asked for
    assert abs(int(bev[size // 2, size // 2, 1]) - 128) <= 3  # the agent's own distance: midpoint


def test_only_what_was_seen_is_observed(builder):
    scene, grid, _, b = builder
    pose = Pose(*grid.nearest_navigable(*scene.rooms[0].rect.center), 0.0)
    before = b.render(pose)
    assert (before[..., 0] == UNOBSERVED).all()
    b.observe(pose)
    after = b.render(pose)[..., 0]
    s = after.shape[0]
    ahead, behind = after[: s // 2 - 4, s // 2], after[s // 2 + 6 :, s // 2]
    assert (ahead != UNOBSERVED).any()  # in front of the agent (image up) is seen
    assert (behind == UNOBSERVED).all()  # behind it is not


def test_distance_channel_is_brighter_toward_the_goal(builder):
    scene, grid, field, b = builder
    x, z = grid.nearest_navigable(*scene.rooms[0].rect.center)
    # face the goal's descent direction: the pixel ahead must be brighter than behind
    path = field.descend(x, z, 1.0)
    tx, tz = path[-1]
    heading = math.atan2(-(tx - x), -(tz - z))
    bev = b.render(Pose(x, z, heading))[..., 1]
    s = bev.shape[0]
    assert int(bev[s // 2 - 3, s // 2]) > 128 > int(bev[s // 2 + 3, s // 2]) > 0


def test_landmarks_mark_their_footprints(builder):
    scene, _, _, b = builder
    obj = scene.objects[0]
    cx, cz = obj.center
    pose = Pose(cx, cz + 2.0, 0.0)  # 2 m south of the object, facing north (-z)
    bev = b.render(pose)[..., 2]
    s, mpp = bev.shape[0], b.spec.m_per_px
    assert bev[int(s / 2 - 2.0 / mpp), s // 2] == 255
    assert set(np.unique(bev)) <= {0, 255}


def test_size_must_be_a_multiple_of_16():
    with pytest.raises(ValueError, match="multiple of 16"):
        BEVSpec(size_px=100)


def _poses(grid, n, seed=0):
    """n random navigable poses."""
    rng = np.random.default_rng(seed)
    rows, cols = np.nonzero(grid.navigable)
    pick = rng.integers(len(rows), size=n)
    xs = grid.origin_x + (cols[pick] + 0.5) * grid.res_m
    zs = grid.origin_z + (rows[pick] + 0.5) * grid.res_m
    headings = rng.uniform(-3, 3, n)
    return [Pose(float(x), float(z), float(h)) for x, z, h in zip(xs, zs, headings, strict=True)]


@pytest.mark.parametrize("size", [96, 192])
def test_view_occupancy_is_a_one_pose_builders(builder, size):
    scene, grid, field, _ = builder
    spec = BEVSpec(size_px=size)
    views = ViewTargets(scene, grid, spec)
    for pose in _poses(grid, 12):
        one = BEVBuilder(scene, grid, field, [], spec)
        one.observe(pose)
        view = views.render(pose)
        assert view.shape == (size, size, 3) and view.dtype == np.uint8
        np.testing.assert_array_equal(view[..., 0], one.render(pose)[..., 0])
        # ids only on the cells this view sees, and in their tables' ranges
        unseen = view[..., 0] == UNOBSERVED
        assert not view[..., 1:][unseen].any()
        assert view[..., 1].max() <= len(VIEW_CATEGORIES)
        assert view[..., 2].max() <= len(VIEW_ROOM_TYPES)
    np.testing.assert_array_equal(view_targets(scene, grid, pose, spec), view)


def test_view_ids_name_the_object_and_room_in_sight(builder):
    scene, grid, _, _ = builder
    views = ViewTargets(scene, grid)
    obj = next(o for o in scene.objects if o.height_m < 1.0)  # low: its whole top is seen
    cx, cz = obj.center
    room = next(r for r in scene.rooms if r.room_id == obj.room_id)
    # from the far side of its room, facing it: the object ahead, the floor ahead of it
    dz = 1.0 if cz < room.rect.center[1] else -1.0
    x, z = grid.nearest_navigable(cx, cz + dz * 1.5)
    heading = math.atan2(-(cx - x), -(cz - z))
    view = views.render(Pose(x, z, heading))
    s, mpp = view.shape[0], views.spec.m_per_px
    d_m = math.hypot(cx - x, cz - z)
    assert view[round(s / 2 - d_m / mpp), s // 2, 1] == 1 + VIEW_CATEGORIES.index(obj.category)
    assert view[s // 2 - 3, s // 2, 2] == 1 + VIEW_ROOM_TYPES.index(room.room_type)
    assert not view[s // 2 + 6 :, s // 2, 1:].any()  # behind the agent: unseen, no ids
