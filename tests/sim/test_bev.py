"""Ground-truth BEV: channel codes, orientation, visibility and sizes."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mapdream.sim.bev import OBSERVED_BLOCKED, OBSERVED_FREE, UNOBSERVED, BEVBuilder, BEVSpec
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
