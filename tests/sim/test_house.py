"""Procedural houses: determinism, sizes, types, furniture and connectivity."""

from __future__ import annotations

import pytest

from mapdream.sim.house import ROOM_LOOKS, generate_house, load_scene
from mapdream.sim.navgrid import NavGrid
from mapdream.sim.scene import CATEGORIES, COLORS, ROOM_TYPES
from mapdream.sim.simulator import SceneUnavailableError


def test_same_seed_same_house_and_different_seeds_differ():
    assert generate_house(42) == generate_house(42)
    assert generate_house(42) != generate_house(43)


@pytest.mark.parametrize("seed", range(12))
def test_house_is_well_formed(seed):
    scene = generate_house(seed)
    assert 3 <= len(scene.rooms) <= 8
    for room in scene.rooms:
        assert room.room_type in ROOM_TYPES
        assert (room.floor_texture, room.wall_texture) == ROOM_LOOKS[room.room_type]
        if room.room_type != "hallway":  # the corridor may run the length of the house
            assert 2.3 <= room.rect.width_m <= 6.0 and 2.3 <= room.rect.depth_m <= 6.0
    for obj in scene.objects:
        assert obj.category in CATEGORIES and obj.color in COLORS
        fp, room = obj.footprint, scene.rooms[obj.room_id].rect
        assert room.contains(fp.min_x, fp.min_z, 1e-6) and room.contains(fp.max_x, fp.max_z, 1e-6)
    assert [o.object_id for o in scene.objects] == list(range(len(scene.objects)))
    assert NavGrid.from_scene(scene).all_rooms_connected()


def test_houses_cover_the_room_types_and_categories():
    scenes = [generate_house(s) for s in range(40)]
    assert {r.room_type for s in scenes for r in s.rooms} == set(ROOM_TYPES)
    assert {o.category for s in scenes for o in s.objects} == set(CATEGORIES)
    assert {len(s.rooms) for s in scenes} == set(range(3, 9))


def test_room_count_is_validated():
    with pytest.raises(ValueError, match="between 3 and 8"):
        generate_house(1, n_rooms=9)


def test_load_scene_round_trip_and_errors():
    assert load_scene("mapdream/house_000042") == generate_house(42)
    with pytest.raises(SceneUnavailableError, match="Matterport3D"):
        load_scene("mp3d/zsNo4HB9uLZ/zsNo4HB9uLZ.glb")
    with pytest.raises(SceneUnavailableError, match="expected 'mapdream/house_"):
        load_scene("mapdream/castle_1")
