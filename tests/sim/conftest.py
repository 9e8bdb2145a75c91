"""Shared fixtures: small deterministic houses and their grids."""

from __future__ import annotations

import pytest

from mapdream.sim.house import generate_house
from mapdream.sim.navgrid import NavGrid


@pytest.fixture(scope="session")
def house6():
    """A 6-room house (hallway plan) and its navigation grid."""
    scene = generate_house(11, n_rooms=6)
    return scene, NavGrid.from_scene(scene)


@pytest.fixture(scope="session")
def house3():
    """A 3-room house and a coarse (0.1 m) grid, small enough for brute-force checks."""
    scene = generate_house(5, n_rooms=3)
    return scene, NavGrid.from_scene(scene, res_m=0.1)
