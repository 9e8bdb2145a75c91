"""Procedural houses: a seed gives a floor plan of 3 to 8 typed rooms with doors and furniture.

Rooms are rectangles 2.5 to 6 m on a side (a hallway, the corridor of larger homes, may run
longer) separated by a wall gap of `WALL_THICKNESS_M`; doors are openings through that gap.
Room types are told apart by their wall and floor textures (`ROOM_LOOKS`) and by their
furniture (`ROOM_FURNITURE`). Everything is drawn from one `numpy` generator seeded with the
house seed, so a scene id names a house exactly.
"""

from __future__ import annotations

import itertools

import numpy as np

from mapdream.sim.scene import (
    COLORS,
    WALL_THICKNESS_M,
    Door,
    Rect,
    Room,
    Scene,
    SceneObject,
)

MIN_ROOM_M = 2.5
MAX_ROOM_M = 6.0
DOOR_WIDTH_M = (0.9, 1.1)
OPEN_PLAN_WIDTH_M = (1.6, 2.2)
DOOR_CLEARANCE_M = 0.9  # furniture keeps this far from a door's centre line

# (floor texture, wall texture): MiniWorld texture names, one look per room type.
ROOM_LOOKS: dict[str, tuple[str, str]] = {
    "bedroom": ("wood_planks", "stucco"),
    "kitchen": ("floor_tiles_bw", "white"),
    "living room": ("wood", "brick_wall"),
    "bathroom": ("floor_tiles_white", "marble"),
    "hallway": ("concrete_tiles", "drywall"),
    "office": ("concrete", "cinder_blocks"),
    "dining room": ("marble", "wood"),
    "laundry room": ("asphalt", "concrete"),
}

# Per room type: (category, probability, how many) of wall-standing furniture.
ROOM_FURNITURE: dict[str, list[tuple[str, float, int]]] = {
    "bedroom": [
        ("bed", 1.0, 1),
        ("nightstand", 0.8, 1),
        ("wardrobe", 0.7, 1),
        ("lamp", 0.4, 1),
        ("plant", 0.3, 1),
        ("desk", 0.2, 1),
    ],
    "kitchen": [
        ("fridge", 1.0, 1),
        ("stove", 1.0, 1),
        ("sink", 1.0, 1),
        ("plant", 0.25, 1),
        ("shelf", 0.3, 1),
    ],
    "living room": [
        ("sofa", 1.0, 1),
        ("tv", 0.9, 1),
        ("armchair", 0.7, 1),
        ("plant", 0.6, 1),
        ("shelf", 0.6, 1),
        ("lamp", 0.5, 1),
    ],
    "bathroom": [("toilet", 1.0, 1), ("sink", 1.0, 1), ("bathtub", 0.7, 1), ("plant", 0.2, 1)],
    "hallway": [("plant", 0.6, 1), ("shelf", 0.35, 1), ("lamp", 0.3, 1), ("table", 0.2, 1)],
    "office": [
        ("desk", 1.0, 1),
        ("shelf", 0.8, 1),
        ("plant", 0.4, 1),
        ("lamp", 0.4, 1),
        ("armchair", 0.3, 1),
    ],
    "dining room": [("shelf", 0.5, 1), ("plant", 0.6, 1), ("lamp", 0.3, 1)],
    "laundry room": [("washing machine", 1.0, 2), ("sink", 0.7, 1), ("shelf", 0.6, 1)],
}

# Room types with a free-standing table and chairs in the middle.
TABLE_ROOMS = {"kitchen": 0.6, "dining room": 1.0}

# (width, depth, height) ranges in metres, in the object's own frame (front is -z).
SIZES_M: dict[str, tuple[tuple[float, float], tuple[float, float], tuple[float, float]]] = {
    "bed": ((1.4, 1.8), (1.9, 2.1), (0.5, 0.6)),
    "sofa": ((1.7, 2.2), (0.8, 0.95), (0.8, 0.9)),
    "armchair": ((0.75, 0.9), (0.75, 0.9), (0.85, 0.95)),
    "table": ((1.0, 1.6), (0.8, 1.0), (0.72, 0.78)),
    "chair": ((0.42, 0.48), (0.42, 0.48), (0.85, 0.95)),
    "desk": ((1.1, 1.4), (0.6, 0.7), (0.72, 0.78)),
    "fridge": ((0.65, 0.8), (0.65, 0.75), (1.75, 1.9)),
    "stove": ((0.6, 0.75), (0.6, 0.65), (0.85, 0.92)),
    "sink": ((0.55, 0.7), (0.45, 0.55), (0.85, 0.92)),
    "toilet": ((0.38, 0.45), (0.6, 0.7), (0.7, 0.8)),
    "bathtub": ((0.7, 0.8), (1.5, 1.7), (0.5, 0.6)),
    "plant": ((0.35, 0.5), (0.35, 0.5), (0.9, 1.5)),
    "tv": ((1.0, 1.3), (0.35, 0.45), (1.05, 1.2)),
    "lamp": ((0.3, 0.4), (0.3, 0.4), (1.45, 1.65)),
    "shelf": ((0.9, 1.2), (0.32, 0.4), (1.7, 1.9)),
    "wardrobe": ((1.0, 1.5), (0.55, 0.65), (1.9, 2.1)),
    "nightstand": ((0.4, 0.5), (0.38, 0.45), (0.5, 0.6)),
    "washing machine": ((0.58, 0.62), (0.58, 0.62), (0.84, 0.88)),
}

# Colours an instruction may use for each category (plausible, and varied enough to refer by).
_ALL = tuple(COLORS)
CATEGORY_COLORS: dict[str, tuple[str, ...]] = {
    "bed": ("blue", "red", "green", "yellow", "purple", "grey", "white", "orange"),
    "sofa": ("blue", "red", "green", "grey", "brown", "black", "yellow", "purple", "orange"),
    "armchair": ("blue", "red", "green", "grey", "brown", "yellow", "orange", "purple"),
    "table": ("brown", "white", "black", "grey"),
    "chair": ("brown", "white", "black", "red", "blue", "green"),
    "desk": ("brown", "white", "black", "grey"),
    "fridge": ("white", "grey", "black", "red"),
    "stove": ("white", "black", "grey"),
    "sink": ("white", "grey"),
    "toilet": ("white", "grey", "black"),
    "bathtub": ("white", "blue", "grey"),
    "plant": ("green", "red", "yellow", "purple"),
    "tv": ("black", "grey", "white"),
    "lamp": ("yellow", "white", "red", "blue", "green", "orange"),
    "shelf": ("brown", "white", "black", "grey"),
    "wardrobe": ("brown", "white", "black", "grey"),
    "nightstand": ("brown", "white", "black"),
    "washing machine": ("white", "grey"),
}


def generate_house(seed: int, n_rooms: int | None = None) -> Scene:
    """Build the house of `seed` (3 to 8 rooms; drawn from the seed when `n_rooms` is None)."""
    rng = np.random.default_rng(seed)
    if n_rooms is None:
        n_rooms = int(rng.choice([3, 4, 5, 6, 7, 8], p=[0.05, 0.1, 0.2, 0.25, 0.25, 0.15]))
    if not 3 <= n_rooms <= 8:
        raise ValueError(f"n_rooms must be between 3 and 8, got {n_rooms}")
    cells, links = _hallway_plan(rng, n_rooms) if n_rooms >= 5 else _grid_plan(rng, n_rooms)
    types = _assign_types(rng, cells, hallway=n_rooms >= 5)
    rooms = tuple(
        Room(i, t, _shrink(c), ROOM_LOOKS[t][0], ROOM_LOOKS[t][1])
        for i, (c, t) in enumerate(zip(cells, types, strict=True))
    )
    doors = tuple(_make_door(rng, k, rooms, a, b) for k, (a, b) in enumerate(links))
    objects = _furnish(rng, rooms, doors)
    scene = Scene(f"mapdream/house_{seed:06d}", seed, rooms, doors, objects)
    return _keep_connected(scene)


def _hallway_plan(rng: np.random.Generator, n_rooms: int) -> tuple[list[Rect], list[tuple]]:
    """Two rows of rooms on either side of a hallway; every room opens onto the hallway."""
    k = n_rooms - 1
    k_top = (k + 1) // 2
    k_bottom = k - k_top
    for _ in range(200):
        top = rng.uniform(3.0, 5.5, k_top)
        bottom = rng.uniform(3.0, 5.5, k_bottom)
        bottom *= top.sum() / bottom.sum()
        if bottom.min() >= MIN_ROOM_M + 0.3 and bottom.max() <= MAX_ROOM_M:
            break
    depth_top, depth_bottom = rng.uniform(3.0, 5.5, 2)
    hall_w = rng.uniform(1.4, 2.0)
    length = float(top.sum())
    cells = [Rect(0.0, length, depth_top, depth_top + hall_w)]  # the hallway is room 0
    links: list[tuple[int, int]] = []
    for widths, z0, z1 in (
        (top, 0.0, depth_top),
        (bottom, depth_top + hall_w, depth_top + hall_w + depth_bottom),
    ):
        x = 0.0
        row = []
        for w in widths:
            row.append(len(cells))
            cells.append(Rect(x, x + float(w), z0, z1))
            x += float(w)
        links += [(0, r) for r in row]
        links += [(a, b) for a, b in itertools.pairwise(row) if rng.random() < 0.3]
    return cells, links


def _grid_plan(rng: np.random.Generator, n_rooms: int) -> tuple[list[Rect], list[tuple]]:
    """Three rooms in an L or a row, or four in a 2x2 block, joined by a spanning tree of doors."""
    w = rng.uniform(3.5, 5.8, 2)
    d = rng.uniform(3.5, 5.8, 2)
    x = [0.0, float(w[0]), float(w[0] + w[1])]
    z = [0.0, float(d[0]), float(d[0] + d[1])]
    grid = [Rect(x[i], x[i + 1], z[j], z[j + 1]) for j in range(2) for i in range(2)]
    if n_rooms == 4:
        cells = grid
        edges = [(0, 1), (0, 2), (1, 3), (2, 3)]
    elif rng.random() < 0.5:  # L shape
        cells = grid[:3]
        edges = [(0, 1), (0, 2)]
    else:  # a row of three
        w3 = rng.uniform(3.0, 5.5)
        cells = [grid[0], grid[1], Rect(x[2], x[2] + w3, 0.0, z[1])]
        edges = [(0, 1), (1, 2)]
    order = rng.permutation(len(edges))
    # a spanning tree first, then each remaining adjacency becomes a door with p = 0.4
    parent = list(range(len(cells)))

    def find(i: int) -> int:
        while parent[i] != i:
            i = parent[i]
        return i

    links = []
    for e in order:
        a, b = edges[e]
        if find(a) != find(b):
            parent[find(a)] = find(b)
            links.append((a, b))
        elif rng.random() < 0.4:
            links.append((a, b))
    return cells, links


def _assign_types(rng: np.random.Generator, cells: list[Rect], hallway: bool) -> list[str]:
    """Living room in the largest room, then kitchen, bedroom, bathroom, then extras."""
    n_typed = len(cells) - int(hallway)
    wanted = ["living room", "kitchen", "bedroom", "bathroom"][:n_typed]
    extras = ["bedroom", "office", "dining room", "bathroom", "laundry room", "bedroom"]
    rng.shuffle(extras)
    wanted += extras[: n_typed - len(wanted)]
    idx = list(range(int(hallway), len(cells)))
    by_area = sorted(idx, key=lambda i: -cells[i].width_m * cells[i].depth_m)
    types = ["hallway"] * len(cells)
    types[by_area[0]] = wanted[0]
    rest = by_area[1:]
    rng.shuffle(rest)
    for i, t in zip(rest, wanted[1:], strict=True):
        types[i] = t
    return types


def _shrink(cell: Rect) -> Rect:
    """The room's interior: the cell less half a wall on each side."""
    h = WALL_THICKNESS_M / 2
    return Rect(cell.min_x + h, cell.max_x - h, cell.min_z + h, cell.max_z - h)


def _make_door(rng: np.random.Generator, door_id: int, rooms: tuple[Room, ...], a: int, b: int):
    """An opening through the wall shared by rooms a and b, away from the corners."""
    ra, rb = rooms[a].rect, rooms[b].rect
    open_plan = {rooms[a].room_type, rooms[b].room_type} in (
        {"living room", "dining room"},
        {"kitchen", "dining room"},
    )
    width = rng.uniform(*(OPEN_PLAN_WIDTH_M if open_plan else DOOR_WIDTH_M))
    if abs(ra.max_z - rb.min_z) < 0.3 or abs(rb.max_z - ra.min_z) < 0.3:
        lo, hi = max(ra.min_x, rb.min_x) + 0.3, min(ra.max_x, rb.max_x) - 0.3
        width = min(width, hi - lo)
        c = rng.uniform(lo + width / 2, hi - width / 2)
        z0, z1 = (ra.max_z, rb.min_z) if ra.max_z < rb.min_z else (rb.max_z, ra.min_z)
        return Door(door_id, a, b, Rect(c - width / 2, c + width / 2, z0, z1), "z")
    lo, hi = max(ra.min_z, rb.min_z) + 0.3, min(ra.max_z, rb.max_z) - 0.3
    width = min(width, hi - lo)
    c = rng.uniform(lo + width / 2, hi - width / 2)
    x0, x1 = (ra.max_x, rb.min_x) if ra.max_x < rb.min_x else (rb.max_x, ra.min_x)
    return Door(door_id, a, b, Rect(x0, x1, c - width / 2, c + width / 2), "x")


def _sample_size(rng: np.random.Generator, category: str) -> tuple[float, float, float]:
    (w0, w1), (d0, d1), (h0, h1) = SIZES_M[category]
    return (
        round(float(rng.uniform(w0, w1)), 3),
        round(float(rng.uniform(d0, d1)), 3),
        round(float(rng.uniform(h0, h1)), 3),
    )


def _overlaps(fp: Rect, others: list[Rect], margin_m: float) -> bool:
    return any(
        fp.min_x < o.max_x + margin_m
        and o.min_x - margin_m < fp.max_x
        and fp.min_z < o.max_z + margin_m
        and o.min_z - margin_m < fp.max_z
        for o in others
    )


def _door_zones(room: Room, doors: tuple[Door, ...]) -> list[Rect]:
    """Keep-out rectangles in front of each door of the room."""
    zones = []
    for d in doors:
        if room.room_id in (d.room_a, d.room_b):
            r = d.rect
            c = DOOR_CLEARANCE_M
            zones.append(Rect(r.min_x - c, r.max_x + c, r.min_z - c, r.max_z + c))
    return zones


def _against_wall(rng: np.random.Generator, rect: Rect, size: tuple[float, float, float]):
    """A (center, yaw) with the object's back to a random wall of `rect`."""
    w, d, _ = size
    yaw = int(rng.choice([0, 90, 180, 270]))
    # yaw 0 faces -z, so its back is on the max_z wall; 90 faces -x (back on max_x) ...
    if yaw in (0, 180):
        if rect.width_m < w + 0.1:
            return None
        x = rng.uniform(rect.min_x + w / 2 + 0.05, rect.max_x - w / 2 - 0.05)
        z = rect.max_z - d / 2 - 0.02 if yaw == 0 else rect.min_z + d / 2 + 0.02
    else:
        if rect.depth_m < w + 0.1:
            return None
        z = rng.uniform(rect.min_z + w / 2 + 0.05, rect.max_z - w / 2 - 0.05)
        x = rect.max_x - d / 2 - 0.02 if yaw == 90 else rect.min_x + d / 2 + 0.02
    return (round(float(x), 3), round(float(z), 3)), yaw


def _furnish(rng: np.random.Generator, rooms: tuple[Room, ...], doors: tuple[Door, ...]):
    """Furniture for every room: wall-standing pieces, then a table with chairs where fitting."""
    objects: list[SceneObject] = []

    def add(room: Room, category: str, center, size, yaw: int) -> None:
        color = str(rng.choice(CATEGORY_COLORS[category]))
        objects.append(SceneObject(len(objects), category, color, room.room_id, center, size, yaw))

    for room in rooms:
        taken = _door_zones(room, doors)
        wanted = [
            cat
            for cat, p, count in ROOM_FURNITURE[room.room_type]
            for _ in range(count)
            if rng.random() < p
        ]
        for cat in wanted:
            size = _sample_size(rng, cat)
            for _ in range(30):
                placed = _against_wall(rng, room.rect, size)
                if placed is None:
                    break
                center, yaw = placed
                fp = SceneObject(0, cat, "", 0, center, size, yaw).footprint
                if not _overlaps(fp, taken, 0.15):
                    add(room, cat, center, size, yaw)
                    taken.append(fp)
                    break
        if rng.random() < TABLE_ROOMS.get(room.room_type, 0.0):
            _table_with_chairs(rng, room, taken, add)
    return tuple(objects)


def _table_with_chairs(rng: np.random.Generator, room: Room, taken: list[Rect], add) -> None:
    """A free-standing table near the room's centre, with chairs facing it on its long sides."""
    size = _sample_size(rng, "table")
    cx, cz = room.rect.center
    center = (
        round(float(cx + rng.uniform(-0.3, 0.3)), 3),
        round(float(cz + rng.uniform(-0.3, 0.3)), 3),
    )
    table = SceneObject(0, "table", "", 0, center, size, 0)
    fp = table.footprint
    chairs = []
    for side, yaw in ((-1, 180), (1, 0)):  # a chair north of the table faces +z (yaw 180)
        for offset in rng.permutation([-0.3, 0.3])[: int(rng.integers(1, 3))]:
            csize = _sample_size(rng, "chair")
            cc = (
                round(center[0] + float(offset) * size[0], 3),
                round(center[1] + side * (size[1] / 2 + csize[1] / 2 + 0.05), 3),
            )
            chairs.append((cc, csize, yaw))
    rect_all = [fp] + [SceneObject(0, "chair", "", 0, c, s, y).footprint for c, s, y in chairs]
    inside = all(room.rect.contains(r.min_x, r.min_z, -0.6) for r in rect_all) and all(
        room.rect.contains(r.max_x, r.max_z, -0.6) for r in rect_all
    )
    if inside and not any(_overlaps(r, taken, 0.5) for r in rect_all):
        add(room, "table", center, size, 0)
        for c, s, y in chairs:
            add(room, "chair", c, s, y)
        taken.extend(rect_all)


def _keep_connected(scene: Scene) -> Scene:
    """Drop furniture, last placed first, until every room is reachable from every other."""
    from mapdream.sim.navgrid import NavGrid  # navgrid reads scenes; avoid a cycle at import

    objects = list(scene.objects)
    while True:
        candidate = Scene(scene.scene_id, scene.seed, scene.rooms, scene.doors, tuple(objects))
        if NavGrid.from_scene(candidate).all_rooms_connected() or not objects:
            break
        objects.pop()
    # object ids are positions in the tuple; popping from the end keeps them consistent
    return candidate


def load_scene(scene_id: str) -> Scene:
    """The house named by a synthetic scene id ("mapdream/house_000123").

    Raises:
        SceneUnavailableError: for real R2R-CE scene ids (their Matterport3D meshes are
            not distributed with this project) and for ids that name no house.
    """
    from mapdream.sim.simulator import SceneUnavailableError

    prefix = "mapdream/house_"
    if scene_id.startswith(prefix) and scene_id[len(prefix) :].isdigit():
        return generate_house(int(scene_id[len(prefix) :]))
    if scene_id.startswith("mp3d/") or scene_id.endswith(".glb"):
        raise SceneUnavailableError(
            f"scene {scene_id!r} is a Matterport3D scene: its meshes are not available here "
            "(licence), so its episodes can be read and analysed but not run; run the "
            "synthetic splits (scene ids like 'mapdream/house_000123') instead"
        )
    raise SceneUnavailableError(
        f"unknown scene id {scene_id!r}; expected 'mapdream/house_<seed digits>'"
    )
