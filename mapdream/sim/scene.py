"""The floor plan of a procedural house: rooms, doors and furniture, in metres.

Frame: habitat's. Positions are [x, y, z] with y up and the floor at y = 0; the floor plan
lives in the (x, z) plane. A heading (yaw) theta is a rotation about +y; the agent at
theta faces (-sin theta, -cos theta) in (x, z), so theta = 0 faces -z and TURN_LEFT adds to
theta. Everything here is plain data: the renderer, the navigation grid and the instruction
generator all read the same `Scene`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

ROOM_TYPES: tuple[str, ...] = (
    "bedroom",
    "kitchen",
    "living room",
    "bathroom",
    "hallway",
    "office",
    "dining room",
    "laundry room",
)

# Furniture categories. height_m decides whether an object blocks the camera's line of
# sight (taller than the 1.25 m camera) in the BEV visibility model.
CATEGORIES: tuple[str, ...] = (
    "bed",
    "sofa",
    "armchair",
    "table",
    "chair",
    "desk",
    "fridge",
    "stove",
    "sink",
    "toilet",
    "bathtub",
    "plant",
    "tv",
    "lamp",
    "shelf",
    "wardrobe",
    "nightstand",
    "washing machine",
)

# Named colours (sRGB 0..1) used both for rendering and in instruction text.
COLORS: dict[str, tuple[float, float, float]] = {
    "red": (0.78, 0.15, 0.15),
    "blue": (0.15, 0.30, 0.80),
    "green": (0.20, 0.60, 0.25),
    "yellow": (0.92, 0.80, 0.20),
    "white": (0.93, 0.93, 0.93),
    "black": (0.12, 0.12, 0.12),
    "brown": (0.50, 0.32, 0.18),
    "grey": (0.55, 0.55, 0.58),
    "orange": (0.95, 0.50, 0.12),
    "purple": (0.50, 0.25, 0.65),
}

WALL_THICKNESS_M = 0.15
WALL_HEIGHT_M = 2.6


@dataclass(frozen=True)
class Rect:
    """An axis-aligned rectangle in the (x, z) plane, metres."""

    min_x: float
    max_x: float
    min_z: float
    max_z: float

    @property
    def width_m(self) -> float:
        return self.max_x - self.min_x

    @property
    def depth_m(self) -> float:
        return self.max_z - self.min_z

    @property
    def center(self) -> tuple[float, float]:
        return ((self.min_x + self.max_x) / 2, (self.min_z + self.max_z) / 2)

    @property
    def polygon(self) -> list[tuple[float, float]]:
        """Corners counter-clockwise seen from above (+y), as (x, z)."""
        return [
            (self.max_x, self.max_z),
            (self.max_x, self.min_z),
            (self.min_x, self.min_z),
            (self.min_x, self.max_z),
        ]

    def contains(self, x: float, z: float, margin_m: float = 0.0) -> bool:
        return (
            self.min_x - margin_m <= x <= self.max_x + margin_m
            and self.min_z - margin_m <= z <= self.max_z + margin_m
        )


@dataclass(frozen=True)
class Room:
    """A room: its type, its interior rectangle (inside the walls) and its look."""

    room_id: int
    room_type: str
    rect: Rect
    floor_texture: str
    wall_texture: str

    @property
    def polygon(self) -> list[tuple[float, float]]:
        return self.rect.polygon


@dataclass(frozen=True)
class Door:
    """An opening through the wall between two rooms.

    `rect` covers the opening through the wall's thickness (it is walkable floor);
    `axis` is the direction one walks through it: "x" for a wall at constant x, "z" for a
    wall at constant z.
    """

    door_id: int
    room_a: int
    room_b: int
    rect: Rect
    axis: str

    @property
    def center(self) -> tuple[float, float]:
        return self.rect.center

    @property
    def width_m(self) -> float:
        return self.rect.depth_m if self.axis == "x" else self.rect.width_m


@dataclass(frozen=True)
class SceneObject:
    """A static piece of furniture.

    `size_m` is (width along the object's own x, depth along its own z, height); `yaw_deg`
    is one of 0, 90, 180, 270 (furniture stands square to the walls), and the object's
    front faces (-sin yaw, -cos yaw) like the agent's heading convention.
    """

    object_id: int
    category: str
    color: str
    room_id: int
    center: tuple[float, float]
    size_m: tuple[float, float, float]
    yaw_deg: int

    @property
    def footprint(self) -> Rect:
        """Axis-aligned footprint on the floor."""
        w, d, _ = self.size_m
        if self.yaw_deg % 180 == 90:
            w, d = d, w
        cx, cz = self.center
        return Rect(cx - w / 2, cx + w / 2, cz - d / 2, cz + d / 2)

    @property
    def height_m(self) -> float:
        return self.size_m[2]

    @property
    def name(self) -> str:
        """How an instruction calls it: 'blue sofa'."""
        return f"{self.color} {self.category}"


@dataclass(frozen=True)
class Scene:
    """A whole house, deterministic from `seed`."""

    scene_id: str
    seed: int
    rooms: tuple[Room, ...]
    doors: tuple[Door, ...]
    objects: tuple[SceneObject, ...]
    meta: dict = field(default_factory=dict, compare=False)

    @property
    def bounds(self) -> Rect:
        """The bounding rectangle of all rooms, walls excluded."""
        return Rect(
            min(r.rect.min_x for r in self.rooms),
            max(r.rect.max_x for r in self.rooms),
            min(r.rect.min_z for r in self.rooms),
            max(r.rect.max_z for r in self.rooms),
        )

    def room_at(self, x: float, z: float) -> Room | None:
        """The room whose interior holds (x, z); None in a doorway or outside."""
        for room in self.rooms:
            if room.rect.contains(x, z):
                return room
        return None

    def nearest_room(self, x: float, z: float) -> Room:
        """The room holding (x, z), or the closest one (for points in doorways)."""
        inside = self.room_at(x, z)
        if inside is not None:
            return inside

        def gap(room: Room) -> float:
            r = room.rect
            dx = max(r.min_x - x, 0.0, x - r.max_x)
            dz = max(r.min_z - z, 0.0, z - r.max_z)
            return math.hypot(dx, dz)

        return min(self.rooms, key=gap)

    def room(self, room_id: int) -> Room:
        return self.rooms[room_id]

    def doors_of(self, room_id: int) -> list[Door]:
        return [d for d in self.doors if room_id in (d.room_a, d.room_b)]

    def objects_in(self, room_id: int) -> list[SceneObject]:
        return [o for o in self.objects if o.room_id == room_id]


def heading_to_quaternion(theta_rad: float) -> list[float]:
    """Yaw about +y as the [x, y, z, w] quaternion of habitat's episode files."""
    return [0.0, math.sin(theta_rad / 2), 0.0, math.cos(theta_rad / 2)]


def quaternion_to_heading(q: list[float] | tuple[float, ...]) -> float:
    """Inverse of `heading_to_quaternion` for any quaternion that is a pure yaw."""
    x, y, z, w = q
    # yaw of a rotation about +y; robust to sign flips of (y, w)
    return math.atan2(2.0 * (w * y + x * z), 1.0 - 2.0 * (y * y + x * x))


def heading_vector(theta_rad: float) -> tuple[float, float]:
    """The unit forward direction (dx, dz) of heading theta."""
    return (-math.sin(theta_rad), -math.cos(theta_rad))


def wrap_angle(a_rad: float) -> float:
    """Wrap an angle to (-pi, pi]."""
    a = math.fmod(a_rad + math.pi, 2 * math.pi)
    if a <= 0:
        a += 2 * math.pi
    return a - math.pi
