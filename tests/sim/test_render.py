"""MiniWorld renderer: shapes, determinism, camera geometry, doors, furniture, speed.

The scenes are built by hand (a 3x2 grid of 4 m rooms), so that the expected distances are
known exactly and the tests do not depend on the house generator.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from mapdream.sim.furniture import BUILDERS
from mapdream.sim.render import DOOR_HEIGHT_M, MiniWorldRenderer, RenderedView
from mapdream.sim.scene import (
    CATEGORIES,
    WALL_HEIGHT_M,
    WALL_THICKNESS_M,
    Door,
    Rect,
    Room,
    Scene,
    SceneObject,
)

ROOM_M = 4.0
PITCH_M = ROOM_M + WALL_THICKNESS_M
LOOKS = [
    ("wood", "stucco"),
    ("floor_tiles_bw", "white"),
    ("marble", "brick_wall"),
    ("floor_tiles_white", "marble"),  # a texture file without MiniWorld's _N suffix
    ("concrete", "cinder_blocks"),
    ("asphalt", "concrete"),
]

NORTH, SOUTH, EAST, WEST = 0.0, math.pi, -math.pi / 2, math.pi / 2  # headings: -z, +z, +x, -x


def room_rect(col: int, row: int) -> Rect:
    x0, z0 = col * PITCH_M, row * PITCH_M
    return Rect(x0, x0 + ROOM_M, z0, z0 + ROOM_M)


def grid_scene(objects: tuple[SceneObject, ...] = ()) -> Scene:
    """Rooms 0 1 2 over 3 4 5, each 4x4 m; doors 0-1, 1-2, 0-3, 1-4, 2-5, 3-4, 4-5."""
    rooms = tuple(Room(i, "living room", room_rect(i % 3, i // 3), *LOOKS[i]) for i in range(6))
    doors = []

    def door_x(a: int, b: int, z0: float, z1: float) -> None:  # wall at constant x
        ra, rb = rooms[a].rect, rooms[b].rect
        doors.append(Door(len(doors), a, b, Rect(ra.max_x, rb.min_x, z0, z1), "x"))

    def door_z(a: int, b: int, x0: float, x1: float) -> None:  # wall at constant z
        ra, rb = rooms[a].rect, rooms[b].rect
        doors.append(Door(len(doors), a, b, Rect(x0, x1, ra.max_z, rb.min_z), "z"))

    door_x(0, 1, 1.5, 2.5)  # through room 0's east wall at z = 2
    door_x(1, 2, 0.5, 1.4)
    door_x(3, 4, PITCH_M + 1.5, PITCH_M + 2.5)
    door_x(4, 5, PITCH_M + 2.5, PITCH_M + 3.5)
    door_z(0, 3, 1.5, 2.5)
    door_z(1, 4, PITCH_M + 0.5, PITCH_M + 1.5)
    door_z(2, 5, 2 * PITCH_M + 1.5, 2 * PITCH_M + 2.5)
    return Scene("test/grid", 7, rooms, tuple(doors), objects)


# a mid-range size (w, d, h) per category, like house.py draws them
SIZES_M: dict[str, tuple[float, float, float]] = {
    "bed": (1.6, 2.0, 0.55),
    "sofa": (1.9, 0.9, 0.85),
    "armchair": (0.82, 0.82, 0.9),
    "table": (1.3, 0.9, 0.75),
    "chair": (0.45, 0.45, 0.9),
    "desk": (1.25, 0.65, 0.75),
    "fridge": (0.72, 0.7, 1.82),
    "stove": (0.68, 0.62, 0.88),
    "sink": (0.62, 0.5, 0.88),
    "toilet": (0.42, 0.65, 0.75),
    "bathtub": (0.75, 1.6, 0.55),
    "plant": (0.42, 0.42, 1.2),
    "tv": (1.15, 0.4, 1.1),
    "lamp": (0.35, 0.35, 1.55),
    "shelf": (1.05, 0.36, 1.8),
    "wardrobe": (1.25, 0.6, 2.0),
    "nightstand": (0.45, 0.42, 0.55),
    "washing machine": (0.6, 0.6, 0.86),
}


def obj(category: str, center: tuple[float, float], yaw_deg: int = 0, color: str = "red"):
    """A mid-sized object of `category`."""
    return SceneObject(0, category, color, 0, center, SIZES_M[category], yaw_deg)


@pytest.fixture(scope="module")
def grid_renderer():
    """A 64x64 RGB-D renderer of the empty grid house."""
    with MiniWorldRenderer(grid_scene(), 64, 64, depth=True) as r:
        yield r


def centre_depth(view: RenderedView) -> float:
    """Mean depth of the central 2x2 pixels."""
    h, w = view.depth_m.shape
    return float(view.depth_m[h // 2 - 1 : h // 2 + 1, w // 2 - 1 : w // 2 + 1].mean())


def test_shapes_and_dtypes(grid_renderer):
    v = grid_renderer.render(2.0, 2.0, NORTH)
    assert v.rgb.shape == (64, 64, 3) and v.rgb.dtype == np.uint8
    assert v.depth_m.shape == (64, 64) and v.depth_m.dtype == np.float32
    assert v.rgb.flags.c_contiguous and v.depth_m.flags.c_contiguous
    with MiniWorldRenderer(grid_scene(), 96, 48) as r:
        v = r.render(2.0, 2.0, NORTH)
        assert v.rgb.shape == (48, 96, 3) and v.depth_m is None


def test_deterministic_and_fresh_arrays(grid_renderer):
    a = grid_renderer.render(1.3, 2.7, 0.7)
    grid_renderer.render(6.0, 6.0, 2.0)
    b = grid_renderer.render(1.3, 2.7, 0.7)
    assert np.array_equal(a.rgb, b.rgb) and np.array_equal(a.depth_m, b.depth_m)
    assert a.rgb is not b.rgb  # each frame is a new array, safe to keep
    assert a.rgb.std() > 5  # not a blank frame


def test_camera_params_survive_reset(grid_renderer):
    # MiniWorldEnv.reset lets Agent.randomize reset the camera; ours must hold
    agent = grid_renderer.env.agent
    assert agent.cam_height == pytest.approx(1.25)
    assert agent.cam_fov_y == pytest.approx(90.0)
    assert agent.cam_pitch == 0 and agent.cam_fwd_disp == 0


@pytest.mark.parametrize(
    ("x", "z", "theta", "expected_m"),
    [
        (2.0, 2.5, NORTH, 2.5),  # north wall of room 0 at z = 0
        (0.8, 1.0, SOUTH, 3.0),  # south wall at z = 4, off its door (x 1.5..2.5)
        (1.0, 3.3, EAST, 3.0),  # east wall at x = 4, below the door (z 1.5..2.5)
        (3.2, 1.0, WEST, 3.2),  # west wall at x = 0
    ],
)
def test_wall_depth_and_heading_convention(grid_renderer, x, z, theta, expected_m):
    assert centre_depth(grid_renderer.render(x, z, theta)) == pytest.approx(expected_m, abs=0.03)


def test_hfov_holds_for_non_square_frames():
    # facing the north wall 3 m away from the middle of a 4 m room: the side walls meet it
    # 2 m to either side, at tan = 2/3 of the half-width with a 90 degree hfov
    with MiniWorldRenderer(grid_scene(), 96, 64, depth=True) as r:
        d = r.render(2.0, 3.0, NORTH).depth_m
    row = d[32]
    corner = 48 + 48 * (2 / 3)  # column 80
    assert row[48] == pytest.approx(3.0, abs=0.03)
    assert row[int(corner) - 4] == pytest.approx(3.0, abs=0.03)
    assert row[int(corner) + 5] < 2.9 and row[int(48 - 48 * 2 / 3) - 6] < 2.9


def test_wall_height_and_ceiling(grid_renderer):
    # looking at the north wall 2.5 m away: find the wall's top edge in the centre column
    d = grid_renderer.render(2.0, 2.5, NORTH).depth_m[:, 31:33].mean(axis=1)
    on_wall = np.flatnonzero(np.abs(d - 2.5) < 0.03)
    top_row = on_wall.min()
    f = 32 / math.tan(math.radians(45))  # focal length in pixels
    height_at = 1.25 + 2.5 * (32 - (top_row + 0.5)) / f
    assert height_at == pytest.approx(WALL_HEIGHT_M, abs=2.5 / f + 0.02)
    # above it is the ceiling: nearer than the wall, and nearer the higher the row
    ceiling = d[: top_row - 1]
    assert ceiling.size > 0 and np.all(ceiling < 2.5) and np.all(np.diff(ceiling) > 0)
    # the top row's ray is ~44 degrees up; it meets a ceiling at WALL_HEIGHT_M
    tan_top = (32 - 0.5) / f
    assert d[0] == pytest.approx((WALL_HEIGHT_M - 1.25) / tan_top, abs=0.03)


def test_door_is_an_opening(grid_renderer):
    wall = grid_renderer.render(1.0, 3.3, EAST)  # east wall, 3 m, no door
    door = grid_renderer.render(1.0, 2.0, EAST)  # through the 0-1 door into room 1
    # room 1's far (east) wall is at x = 4.15 + 4 = 8.15; its door to room 2 is at z 0.5..1.4
    assert centre_depth(door) == pytest.approx(8.15 - 1.0, abs=0.05)
    assert np.abs(door.rgb[28:36, 28:36].astype(int) - wall.rgb[28:36, 28:36]).mean() > 10


def test_door_has_a_lintel(grid_renderer):
    # in the door, looking up at the top rows: the wall above the opening is ~3 m away
    v = grid_renderer.render(1.0, 2.0, EAST)
    f = 32.0
    row = int(32 - f * (DOOR_HEIGHT_M + 0.1 - 1.25) / 3.0)
    assert v.depth_m[row, 32] == pytest.approx(3.0, abs=0.05)


def test_furniture_changes_the_image(grid_renderer):
    pose = (2.0, 3.0, NORTH)
    empty = grid_renderer.render(*pose)
    with MiniWorldRenderer(grid_scene((obj("wardrobe", (2.0, 1.5)),)), 64, 64, depth=True) as r:
        full = r.render(*pose)
    # the wardrobe's front is at z = 1.5 + 0.3 = 1.8, 1.2 m ahead
    assert centre_depth(empty) == pytest.approx(3.0, abs=0.03)
    assert centre_depth(full) == pytest.approx(1.2, abs=0.05)
    assert not np.array_equal(empty.rgb, full.rgb)


def test_builders_cover_every_category():
    assert set(BUILDERS) == set(CATEGORIES)


@pytest.mark.parametrize("category", CATEGORIES)
def test_each_category_renders(grid_renderer, category):
    pose = (2.0, 3.4, NORTH)
    scene = grid_scene((obj(category, (2.0, 1.6)),))
    with MiniWorldRenderer(scene, 64, 64, depth=True) as r:
        v = r.render(*pose)
    empty = grid_renderer.render(*pose)
    changed = np.abs(v.rgb.astype(int) - empty.rgb).sum(axis=2) > 30
    assert changed.sum() > 40, f"{category} hardly shows"
    assert float(v.depth_m.min()) < 3.4 - 0.3  # something stands in front of the wall


def test_yaw_turns_the_front():
    # a white tv with its black screen: yaw 90 faces -x, so it shows from the -x side only
    tv = obj("tv", (2.0, 2.0), yaw_deg=90, color="white")
    with MiniWorldRenderer(grid_scene((tv,)), 64, 64, camera_height_m=0.85) as r:
        from_west = r.render(0.6, 2.0, EAST).rgb  # standing at -x, looking +x
        from_east = r.render(3.4, 2.0, WEST).rgb
    assert from_west[30:38, 28:36].mean() < 40  # screen
    assert from_east[30:38, 28:36].mean() > 120  # white back of the bezel


def test_two_renderers_in_one_process():
    scene_a = grid_scene()
    scene_b = grid_scene((obj("bed", (2.0, 2.0)),))
    a = MiniWorldRenderer(scene_a, 64, 64)
    before = a.render(2.0, 3.5, NORTH).rgb
    b = MiniWorldRenderer(scene_b, 64, 64)
    with_bed = b.render(2.0, 3.5, NORTH).rgb
    assert not np.array_equal(before, with_bed)
    assert np.array_equal(a.render(2.0, 3.5, NORTH).rgb, before)  # b did not clobber a
    b.close()
    assert np.array_equal(a.render(2.0, 3.5, NORTH).rgb, before)
    a.close()
    a.close()  # idempotent
    with pytest.raises(RuntimeError):
        a.render(2.0, 3.5, NORTH)


def test_top_down(grid_renderer):
    ppm = 10.0
    img = grid_renderer.top_down(px_per_m=ppm, margin_m=0.5)
    b = grid_renderer.scene.bounds
    assert img.shape == (
        math.ceil((b.depth_m + 1.0) * ppm),
        math.ceil((b.width_m + 1.0) * ppm),
        3,
    )

    def px(x: float, z: float) -> np.ndarray:
        return img[int((z - b.min_z + 0.5) * ppm), int((x - b.min_x + 0.5) * ppm)].astype(int)

    background = px(-0.3, -0.3)
    assert np.abs(px(2.0, 2.0) - background).sum() > 30  # a floor, seen through no ceiling
    assert np.abs(px(ROOM_M + 0.075, 3.5) - background).sum() < 10  # wall gap
    assert np.abs(px(ROOM_M + 0.075, 2.0) - background).sum() > 30  # door passage floor


def test_generated_house_renders():
    house = pytest.importorskip("mapdream.sim.house")
    scene = house.generate_house(3, n_rooms=6)
    with MiniWorldRenderer(scene, 64, 64, depth=True) as r:
        for room in scene.rooms:
            v = r.render(*room.rect.center, 0.3)
            assert v.rgb.std() > 3
            assert float(v.depth_m.min()) > 0.03 and float(v.depth_m.max()) < 30


def _size_cases() -> list[tuple[str, tuple[float, float, float]]]:
    """Every category at its mid size, and at the corners of house.py's ranges if present."""
    cases = [(c, SIZES_M[c]) for c in CATEGORIES]
    try:
        from mapdream.sim import house
    except ImportError:
        return cases
    for c, (ws, ds, hs) in house.SIZES_M.items():
        cases += [(c, (w, d, h)) for w in ws for d in ds for h in hs]
    return cases


@pytest.mark.parametrize(("category", "size"), _size_cases())
def test_mesh_fills_its_box(monkeypatch, category, size):
    # record the vertices a builder emits, with GL itself stubbed out
    from mapdream.sim import furniture

    verts = []
    monkeypatch.setattr(furniture, "glVertex3f", lambda x, y, z: verts.append((x, y, z)))
    for name in ("glBegin", "glEnd", "glColor3f", "glNormal3f", "glEnable", "glDisable"):
        monkeypatch.setattr(furniture, name, lambda *a: None)
    w, d, h = size
    furniture.BUILDERS[category](w, d, h, (0.5, 0.5, 0.5))
    v = np.array(verts)
    lo, hi = v.min(axis=0), v.max(axis=0)
    eps = 1e-6
    assert np.all(lo >= (-w / 2 - eps, -eps, -d / 2 - eps)), lo
    assert np.all(hi <= (w / 2 + eps, h + eps, d / 2 + eps)), hi
    if category in ("plant", "lamp"):  # round: as wide as the narrower side allows
        w = d = min(w, d)
    assert np.all(hi - lo >= 0.9 * np.array([w, h, d])), hi - lo
