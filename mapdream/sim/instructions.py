"""English navigation instructions generated from what a path does in a scene.

Synthetic episodes need language grounded in their path, like R2R's and RxR's human
instructions: the rooms left and entered, the turns, the furniture passed and where to stop,
so that a policy learns the same cues, and so that the objects named feed the BEV landmark
channel. The path is first reduced to `PathSemantics` (geometry only), then rendered as
clauses of varied phrasing; how many are said is fitted to a word count drawn from the
dataset's length distribution (R2R) or a finer-grained range (RxR).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from mapdream.sim.motion import Pose
from mapdream.sim.scene import Door, Rect, Room, Scene, wrap_angle

WORD_RANGE: dict[str, tuple[int, int]] = {"r2r": (15, 45), "rxr": (60, 150)}
# R2R val_unseen word-count quantiles; a target is drawn from them, then clamped.
_R2R_P = (0.0, 0.05, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 0.95, 1.0)
_R2R_WORDS = (9, 12, 14, 17, 20, 22, 25, 28, 31, 35, 42, 48, 70)
LANDMARK_REACH_M = 1.5
TURN_MIN_DEG = 40.0
_MUST = math.inf
_LINK_WORDS = 0.6  # words that joining adds per clause, on average

_ORDINALS = ("first", "second", "third", "fourth", "fifth", "sixth", "seventh")
_NUMBERS = ("zero", "one", "two", "three", "four", "five", "six", "seven", "eight", "nine")
_NUMBERS += ("ten", "eleven", "twelve", "thirteen", "fourteen", "fifteen")
_WALK = ("walk", "go", "head", "continue")
_PASS = ("walk past", "go past", "walk by", "continue past", "pass", "head past", "walk passing")
_STOP = ("stop", "wait", "halt")
_NEAR = ("next to", "by", "near", "beside")
_EXIT = ("exit the {}", "leave the {}", "walk out of the {}", "go out of the {}", "step out of the {}")
_ENTER = ("enter the {}", "walk into the {}", "go into the {}", "head into the {}", "step into the {}")
_HALL = ("walk down the {}", "go along the {}", "head down the {}", "continue down the {}")
_TURN = ("turn {}", "make a {}", "take a {}", "turn to your {}")
_AROUND = ("turn around", "turn back", "turn around to face the other way")
_THROUGH = ("go through {}", "take {}", "walk through {}", "head through {}")
_STRAIGHT = ("walk straight", "walk forward", "go straight ahead", "continue straight")
_DONE = ("that is your destination", "you have arrived", "that is the goal", "wait there")


@dataclass(frozen=True)
class Instruction:
    """An instruction and the ids of the scene objects its text mentions."""

    text: str
    landmark_object_ids: tuple[int, ...]


@dataclass(frozen=True)
class Visit:
    """A stretch of the path inside one room; `first`/`last` index `PathSemantics.points`."""

    room: Room
    first: int
    last: int
    door_out: Door | None
    heading_in: float  # travel heading on entering; the start pose's heading for the first


@dataclass(frozen=True)
class Turn:
    """A significant heading change of the path at point `index` (degrees > 0: left)."""

    index: int
    degrees: float

    @property
    def side(self) -> str:
        """'left' or 'right'."""
        return "left" if self.degrees > 0 else "right"


@dataclass(frozen=True)
class Landmark:
    """An object passed within reach and sight of the path, and how to refer to it."""

    index: int
    side: str  # "left", "right" or "ahead", relative to the direction of travel
    phrase: str  # unambiguous: "the blue sofa", "the red chair next to the brown table"
    ids: tuple[int, ...]


@dataclass(frozen=True)
class DoorChoice:
    """How to pick out the door a visit leaves by."""

    kind: str  # "ordinal" (along a long room), "end" (its end wall) or "relative"
    side: str  # "left", "right" or "ahead"
    ordinal: int  # 1-based among the doors on that side, along the way
    last: bool  # no further door on that side
    passed: tuple[tuple[str, str], ...]  # (room type, side) of the doors passed before it


@dataclass(frozen=True)
class Stop:
    """Where the path ends: by an object, in a doorway, at a room's entrance or middle."""

    kind: str  # "object", "doorway", "entrance", "middle" or "room"
    room: Room
    phrase: str = ""
    ids: tuple[int, ...] = ()
    facing: bool = False  # the agent ends in front of the object


@dataclass(frozen=True, eq=False)
class PathSemantics:
    """What a path does: rooms, doors, turns, landmarks and its stop."""

    points: np.ndarray  # (K, 2) distinct positions (x, z)
    arc_m: np.ndarray  # (K,) path length up to each point
    start_turn_deg: float  # from the start heading to the first move (> 0: left)
    visits: tuple[Visit, ...]
    doors: tuple[DoorChoice | None, ...]  # per visit: how its exit door is picked out
    turns: tuple[Turn, ...]
    landmarks: tuple[Landmark, ...]
    references: dict[int, tuple[str, tuple[int, ...]]]  # object id -> (phrase, ids)
    stop: Stop


@dataclass(frozen=True)
class _Clause:
    """One phrase of an instruction, its place along the path and how much it matters."""

    order: float
    keep: float  # higher is dropped later; _MUST is always said
    text: str
    ids: tuple[int, ...] = ()
    long: str = ""  # a fuller phrasing, said when more words are wanted
    long_ids: tuple[int, ...] = ()
    alone: bool = False  # a sentence of its own
    use_long: bool = False

    @property
    def said(self) -> str:
        return self.long if self.use_long else self.text


def describe_path(
    scene: Scene, poses: list[Pose], rng: np.random.Generator, style: str = "r2r"
) -> Instruction:
    """An R2R- or RxR-style instruction for the path `poses` through `scene`."""
    if style not in WORD_RANGE:
        raise ValueError(f"style must be one of {sorted(WORD_RANGE)}, got {style!r}")
    sem = extract_semantics(scene, poses)
    if style == "r2r":
        target = float(np.interp(rng.random(), _R2R_P, _R2R_WORDS))
        clauses, pads = _r2r_clauses(sem, rng), _r2r_pads(sem, rng)
    else:
        target = float(rng.normal(95.0, 20.0))
        clauses, pads = _rxr_clauses(scene, sem, rng), _rxr_pads(sem)
    lo, hi = WORD_RANGE[style]
    return _fit(clauses, pads, min(max(target, lo), hi), (lo, hi), rng)


def extract_semantics(scene: Scene, poses: list[Pose]) -> PathSemantics:
    """Reduce a path to its rooms, door choices, turns, landmarks and stop."""
    if len(poses) < 2:
        raise ValueError(f"a path needs at least 2 poses to describe, got {len(poses)}")
    xz = np.array([(p.x, p.z) for p in poses], np.float64)
    moved = np.r_[True, np.any(np.abs(np.diff(xz, axis=0)) > 1e-6, axis=1)]
    pts = xz[moved]
    arc = np.r_[0.0, np.cumsum(np.hypot(*np.diff(pts, axis=0).T))]
    raw = _room_index(scene, pts)
    rooms = _fill_rooms(raw, scene, pts)
    refs = _references(scene)
    gaps = _gaps(pts, scene)  # (K, M) distance of every point to every footprint
    visits = _visits(scene, pts, rooms, poses[0].heading_rad)
    stop = _stop(scene, pts, raw, rooms, gaps, refs, visits)
    j = int(np.searchsorted(arc, min(0.5, arc[-1])))
    first_move = _heading(pts[j] - pts[0]) if j > 0 else poses[0].heading_rad
    return PathSemantics(
        pts,
        arc,
        math.degrees(wrap_angle(first_move - poses[0].heading_rad)),
        visits,
        tuple(_door_choice(scene, v, pts) for v in visits),
        _turns(pts, arc),
        _landmarks(scene, pts, arc, rooms, gaps, refs, stop),
        refs,
        stop,
    )


def _heading(v: np.ndarray) -> float:
    """The heading that faces the (dx, dz) direction `v`."""
    return math.atan2(-float(v[0]), -float(v[1]))


def _relative_deg(heading: float, v: np.ndarray) -> float:
    """Bearing of direction `v` seen from `heading`, degrees (> 0: to the left)."""
    return math.degrees(wrap_angle(_heading(v) - heading))


def _side(deg: float, ahead_deg: float = 35.0) -> str:
    if abs(deg) < ahead_deg:
        return "ahead"
    if abs(deg) > 145.0:
        return "behind"
    return "left" if deg > 0 else "right"


def _rect_gap(r: Rect, x: np.ndarray, z: np.ndarray) -> np.ndarray:
    dx = np.maximum(np.maximum(r.min_x - x, 0.0), x - r.max_x)
    dz = np.maximum(np.maximum(r.min_z - z, 0.0), z - r.max_z)
    return np.hypot(dx, dz)


def _gaps(pts: np.ndarray, scene: Scene) -> np.ndarray:
    cols = [_rect_gap(o.footprint, pts[:, 0], pts[:, 1]) for o in scene.objects]
    return np.stack(cols, axis=1) if cols else np.zeros((len(pts), 0))


def _room_index(scene: Scene, pts: np.ndarray) -> np.ndarray:
    """Room id of each point, -1 in a doorway."""
    out = np.full(len(pts), -1)
    for room in reversed(scene.rooms):  # the first room holding a point wins, as in room_at
        r = room.rect
        inside = (pts[:, 0] >= r.min_x) & (pts[:, 0] <= r.max_x)
        out[inside & (pts[:, 1] >= r.min_z) & (pts[:, 1] <= r.max_z)] = room.room_id
    return out


def _fill_rooms(raw: np.ndarray, scene: Scene, pts: np.ndarray) -> np.ndarray:
    """Doorway points take the room they came from (the first room seen, before it)."""
    known = np.nonzero(raw >= 0)[0]
    if len(known) == 0:
        return np.full(len(raw), scene.nearest_room(*pts[-1]).room_id)
    idx = np.maximum.accumulate(np.where(raw >= 0, np.arange(len(raw)), -1))
    return raw[np.where(idx < 0, known[0], idx)]


def _visits(scene: Scene, pts: np.ndarray, rooms: np.ndarray, heading0: float) -> tuple:
    cuts = [0, *(np.nonzero(np.diff(rooms))[0] + 1).tolist(), len(pts)]
    visits = []
    for k, (a, b) in enumerate(zip(cuts, cuts[1:], strict=False)):
        door = None
        if b < len(pts):
            pair = {int(rooms[a]), int(rooms[b])}
            cands = [d for d in scene.doors if {d.room_a, d.room_b} == pair] or list(scene.doors)
            mid = (pts[b - 1] + pts[b]) / 2
            door = min(cands, key=lambda d: math.dist(d.center, mid)) if cands else None
        ahead = pts[min(a + 3, len(pts) - 1)] - pts[max(a - 1, 0)]
        heading = heading0 if k == 0 or not ahead.any() else _heading(ahead)
        visits.append(Visit(scene.room(int(rooms[a])), a, b - 1, door, heading))
    return tuple(visits)


def _references(scene: Scene) -> dict[int, tuple[str, tuple[int, ...]]]:
    """An unambiguous phrase for each object that has one: by name, room or neighbour."""
    names = [o.name for o in scene.objects]
    refs = {}
    for o in scene.objects:
        same = [p for p in scene.objects if p.name == o.name and p.object_id != o.object_id]
        in_room = [p for p in same if p.room_id == o.room_id]
        room = scene.room(o.room_id).room_type
        if not same:
            refs[o.object_id] = (f"the {o.name}", (o.object_id,))
        elif not in_room:
            refs[o.object_id] = (f"the {o.name} in the {room}", (o.object_id,))
        else:
            anchor = _anchor(scene, o, in_room, names)
            if anchor is not None:
                refs[o.object_id] = (f"the {o.name} next to the {anchor.name}", (o.object_id, anchor.object_id))
    return refs


def _anchor(scene: Scene, obj, twins: list, names: list[str]):
    """A neighbour, unique in the scene, near `obj` and not near any of its twins."""
    def gap(a, b) -> float:
        fa, fb = a.footprint, b.footprint
        dx = max(fa.min_x - fb.max_x, fb.min_x - fa.max_x, 0.0)
        return math.hypot(dx, max(fa.min_z - fb.max_z, fb.min_z - fa.max_z, 0.0))

    near = [p for p in scene.objects_in(obj.room_id) if names.count(p.name) == 1 and gap(p, obj) < 1.0]
    for p in sorted(near, key=lambda p: gap(p, obj)):
        if all(gap(p, t) > gap(p, obj) + 0.75 for t in twins):
            return p
    return None


def _stop(scene, pts, raw, rooms, gaps, refs, visits) -> Stop:
    room = scene.room(int(rooms[-1]))
    if raw[-1] < 0:
        return Stop("doorway", room)
    cands = [o for o in scene.objects_in(room.room_id) if o.object_id in refs]
    cands = [o for o in cands if gaps[-1, o.object_id] <= LANDMARK_REACH_M]
    if cands:
        o = min(cands, key=lambda o: gaps[-1, o.object_id])
        front = np.array([-math.sin(math.radians(o.yaw_deg)), -math.cos(math.radians(o.yaw_deg))])
        to_agent = pts[-1] - np.array(o.center)
        facing = float(front @ to_agent) > 0.7 * float(np.linalg.norm(to_agent))
        return Stop("object", room, *refs[o.object_id], facing=facing)
    door = visits[-1].door_out or (visits[-2].door_out if len(visits) > 1 else None)
    if door is not None and math.dist(door.center, pts[-1]) < 1.3:
        return Stop("entrance", room)
    r = room.rect
    if math.dist(r.center, pts[-1]) < 0.3 * min(r.width_m, r.depth_m):
        return Stop("middle", room)
    return Stop("room", room)


def _rdp(pts: np.ndarray, eps: float) -> list[int]:
    """Vertices of the Ramer-Douglas-Peucker simplification of a polyline."""
    keep, stack = {0, len(pts) - 1}, [(0, len(pts) - 1)]
    while stack:
        i, j = stack.pop()
        if j <= i + 1:
            continue
        seg, rel = pts[j] - pts[i], pts[i + 1 : j] - pts[i]
        norm = float(np.hypot(*seg))
        d = np.abs(seg[0] * rel[:, 1] - seg[1] * rel[:, 0]) / norm if norm > 1e-9 else np.hypot(*rel.T)
        k = int(np.argmax(d))
        if d[k] > eps:
            keep.add(i + 1 + k)
            stack += [(i, i + 1 + k), (i + 1 + k, j)]
    return sorted(keep)


def _turns(pts: np.ndarray, arc: np.ndarray) -> tuple[Turn, ...]:
    """Significant turns: RDP corners, merged when the leg between them is short."""
    if len(pts) < 3:
        return ()
    v = _rdp(pts, 0.3)
    heads = [_heading(pts[b] - pts[a]) for a, b in zip(v, v[1:], strict=False)]
    groups: list[list[tuple[int, float]]] = []
    for k in range(1, len(v) - 1):
        deg = math.degrees(wrap_angle(heads[k] - heads[k - 1]))
        if groups and arc[v[k]] - arc[groups[-1][-1][0]] < 1.0:
            groups[-1].append((v[k], deg))
        else:
            groups.append([(v[k], deg)])
    turns = []
    for g in groups:
        total = sum(d for _, d in g)
        if abs(total) >= TURN_MIN_DEG:
            turns.append(Turn(max(g, key=lambda t: abs(t[1]))[0], total))
    return tuple(turns)


def _landmarks(scene, pts, arc, rooms, gaps, refs, stop: Stop) -> tuple[Landmark, ...]:
    out = []
    for o in scene.objects:
        if o.object_id not in refs or o.object_id in stop.ids:
            continue
        i = int(np.argmin(gaps[:, o.object_id]))
        if gaps[i, o.object_id] > LANDMARK_REACH_M or rooms[i] != o.room_id:
            continue
        if arc[-1] - arc[i] < 0.75:
            continue  # reached at the end, not passed
        a, b = pts[max(i - 2, 0)], pts[min(i + 2, len(pts) - 1)]
        side = _side(_relative_deg(_heading(b - a), np.array(o.center) - pts[i]), 30.0)
        if side != "behind":
            out.append(Landmark(i, side, *refs[o.object_id]))
    return tuple(sorted(out, key=lambda m: m.index))


def _long_axis(r: Rect) -> int | None:
    if r.width_m >= 1.6 * r.depth_m:
        return 0
    return 1 if r.depth_m >= 1.6 * r.width_m else None


def _door_choice(scene: Scene, visit: Visit, pts: np.ndarray) -> DoorChoice | None:
    """Pick out the exit door: by order along a long room, at its end, or by bearing."""
    door = visit.door_out
    if door is None:
        return None
    p0, c = pts[visit.first], np.array(door.center)
    axis = _long_axis(visit.room.rect)
    rel = _side(_relative_deg(visit.heading_in, c - p0))
    if axis is None or abs(c[axis] - p0[axis]) < 0.6:
        return DoorChoice("relative", "left" if rel == "behind" else rel, 1, True, ())
    u = np.zeros(2)
    u[axis] = 1.0 if c[axis] > p0[axis] else -1.0
    end_axis = "xz"[axis]

    def side_of(q: np.ndarray) -> str:
        return "left" if float((q - p0) @ np.array([u[1], -u[0]])) > 0 else "right"

    t_door, side = float((c - p0) @ u), side_of(c)
    before, after, passed = 0, False, []
    for d in scene.doors_of(visit.room.room_id):
        q = np.array(d.center)
        t = float((q - p0) @ u)
        if d.door_id == door.door_id or d.axis == end_axis or t < 0.3:
            continue
        other = scene.room(d.room_b if d.room_a == visit.room.room_id else d.room_a)
        if t < t_door - 0.2:
            passed.append((other.room_type, side_of(q)))
            before += side_of(q) == side
        after |= t > t_door + 0.2 and side_of(q) == side
    kind = "end" if door.axis == end_axis else "ordinal"
    return DoorChoice(kind, "ahead" if kind == "end" else side, before + 1, not after, tuple(passed))


def _pick(rng: np.random.Generator, options: tuple[str, ...] | list[str]) -> str:
    return options[int(rng.integers(len(options)))]


def _door_phrase(choice: DoorChoice, room: str, rng: np.random.Generator) -> str:
    if choice.kind == "end":
        return f"the door at the end of the {room}"
    if choice.kind == "relative" or (choice.ordinal == 1 and choice.last):
        if choice.side == "ahead":
            return _pick(rng, ("the door ahead of you", "the doorway in front of you"))
        return _pick(rng, (f"the door on your {choice.side}", f"the doorway to your {choice.side}"))
    if choice.last and choice.ordinal > 1 and rng.random() < 0.4:
        return f"the last door on the {choice.side}"
    return f"the {_ORDINALS[min(choice.ordinal, 7) - 1]} door on the {choice.side}"


def _turn_text(deg: float, rng: np.random.Generator, fine: bool) -> str:
    if abs(deg) > 145:
        return _pick(rng, _AROUND)
    side = "left" if deg > 0 else "right"
    if fine and abs(deg) < 65:
        return _pick(rng, (f"turn slightly {side}", f"bear {side}", f"veer to the {side}"))
    if fine and abs(deg) > 120:
        return _pick(rng, (f"turn sharply {side}", f"make a sharp {side}"))
    return _pick(rng, _TURN).format(side)


def _stop_text(sem: PathSemantics, rng: np.random.Generator) -> tuple[str, str]:
    """The stop clause, short and long (the long one names the room)."""
    s, room = sem.stop, sem.stop.room.room_type
    verb = _pick(rng, _STOP)
    if s.kind == "object":
        near = _pick(rng, (*_NEAR, "in front of") if s.facing else _NEAR)
        text = f"{verb} {near} {s.phrase}"
        return text, text if " in the " in s.phrase else f"{text} in the {room}"
    text = {
        "doorway": _pick(rng, ("{} in the doorway of the {}", "{} at the entrance to the {}")),
        "entrance": _pick(rng, ("{} just inside the {}", "{} once you are inside the {}")),
        "middle": _pick(rng, ("{} in the middle of the {}", "{} in the center of the {}")),
        "room": _pick(rng, ("{} inside the {}", "{} in the {}")),
    }[s.kind].format(verb, room)
    return text, f"{text} and {_pick(rng, ('wait there', 'stay there'))}"


def _visit_clauses(sem: PathSemantics, rng: np.random.Generator, fine: bool) -> list[_Clause]:
    """Leaving, crossing and entering rooms, with the doors taken and rooms passed."""
    out, n = [], len(sem.visits)
    for v, visit in enumerate(sem.visits):
        room, choice = visit.room.room_type, sem.doors[v]
        door = _door_phrase(choice, room, rng) if choice else ""
        if v == 0 and n > 1:
            text = _pick(rng, _HALL if room == "hallway" else _EXIT).format(room)
            long = f"{text} through {door}" if room != "hallway" else f"{text} and take {door}"
            out.append(_Clause(visit.last + 0.5, _MUST, text, long=long))
        if v > 0:
            prev = sem.doors[v - 1]
            text = _pick(rng, _ENTER).format(room)
            long = f"{text} on your {prev.side}" if prev and prev.side in ("left", "right") else ""
            keep = _MUST if v == n - 1 else 5 + rng.random()
            out.append(_Clause(visit.first - 0.3, keep, text, long=long or f"{text} ahead"))
        if v > 0 and choice is not None:
            out.append(_Clause(visit.last + 0.4, 6 + rng.random(), _pick(rng, _THROUGH).format(door)))
            if _long_axis(visit.room.rect) is not None:
                text = _pick(rng, _HALL).format(room)
                out.append(_Clause(visit.first + 0.2, 4 + rng.random(), text))
        for k, (other, side) in enumerate(choice.passed[:2] if choice else ()):
            text = _pick(rng, ("pass the {} on your {}", "walk past the {} on your {}"))
            keep = (4 if fine else 1.5) + rng.random()
            out.append(_Clause(visit.first + 0.3 + 0.01 * k, keep, text.format(other, side)))
    return out


def _turn_clauses(sem: PathSemantics, rng: np.random.Generator, fine: bool) -> list[_Clause]:
    out = []
    if abs(sem.start_turn_deg) > 50:
        out.append(_Clause(-1.0, 8.5, _turn_text(sem.start_turn_deg, rng, fine)))
    exits = {v.last: sem.doors[k] for k, v in enumerate(sem.visits) if sem.doors[k] is not None}
    for t in sem.turns:
        # a turn just before a door on the same side is said by the door clause
        absorbed = any(
            0 <= sem.arc_m[last] - sem.arc_m[t.index] < 1.2 and c.side == t.side
            for last, c in exits.items()
        )
        if not absorbed or fine:
            text = _turn_text(t.degrees, rng, fine)
            long = f"{text} and {_pick(rng, _STRAIGHT)}"
            out.append(_Clause(float(t.index), 8 + rng.random(), text, long=long))
    return out


def _landmark_clauses(sem: PathSemantics, rng: np.random.Generator, fine: bool) -> list[_Clause]:
    out = []
    for m in sem.landmarks:
        if m.side == "ahead":
            text = f"{_pick(rng, _WALK)} {_pick(rng, ('toward', 'towards'))} {m.phrase}"
            long = ""
        elif fine and rng.random() < 0.5:
            text = f"you will pass {m.phrase} on your {m.side}"
            long = f"you will pass {m.phrase}, keeping it on your {m.side}"
        else:
            text = f"{_pick(rng, _PASS)} {m.phrase}"
            long = f"{text} on your {m.side}"
        keep = (4 if fine else 3) + 3 * rng.random()
        out.append(_Clause(m.index + 0.1, keep, text, m.ids, long, m.ids))
    return out


def _r2r_clauses(sem: PathSemantics, rng: np.random.Generator) -> list[_Clause]:
    out = _visit_clauses(sem, rng, False) + _turn_clauses(sem, rng, False)
    out += _landmark_clauses(sem, rng, False)
    text, long = _stop_text(sem, rng)
    single = len(sem.visits) == 1
    out.append(_Clause(len(sem.points) + 1.0, _MUST, long if single else text, sem.stop.ids, long, sem.stop.ids))
    if sem.arc_m[-1] > 2.0:
        out.append(_Clause(0.5, 1 + rng.random(), _pick(rng, _STRAIGHT)))
    return out


def _r2r_pads(sem: PathSemantics, rng: np.random.Generator) -> list[str]:
    goal = sem.stop.room.room_type
    return [*(_DONE[k] for k in rng.permutation(len(_DONE))), f"you will be in the {goal}"]


def _around(scene: Scene, sem: PathSemantics, visit: Visit, at: int, rng) -> tuple[str, tuple]:
    """What stands around point `at` of a visit: 'the red bed on your left and ...'."""
    p = sem.points[at]
    objs = [o for o in scene.objects_in(visit.room.room_id) if o.object_id in sem.references]
    objs = sorted(objs, key=lambda o: math.dist(o.center, p))[: 2 + int(rng.integers(2))]
    where = {"ahead": "in front of you", "behind": "behind you", "left": "on your left"}
    where["right"] = "on your right"
    groups: dict[str, list[str]] = {}
    ids: tuple[int, ...] = ()
    for o in objs:
        phrase, oids = sem.references[o.object_id]
        side = _side(_relative_deg(visit.heading_in, np.array(o.center) - p), 40.0)
        groups.setdefault(where[side], []).append(phrase)
        ids += oids
    return _and_list([f"{_and_list(names)} {w}" for w, names in groups.items()]), ids


def _and_list(items: list[str]) -> str:
    """'a', 'a and b', 'a, b and c'."""
    return ", ".join(items[:-1]) + f" and {items[-1]}" if len(items) > 1 else "".join(items)


def _distance_text(d: float, rng: np.random.Generator) -> str:
    m = round(d)
    if m <= 1:
        return _pick(rng, ("walk forward a few steps", "take a few steps forward"))
    num, steps = _NUMBERS[min(m, 15)], _NUMBERS[min(round(d / 0.7), 15)]
    return _pick(
        rng,
        (f"walk forward about {num} meters", f"go straight for about {num} meters",
         f"walk about {steps} steps forward", f"continue straight for roughly {num} meters"),
    )


def _rxr_clauses(scene: Scene, sem: PathSemantics, rng: np.random.Generator) -> list[_Clause]:
    out = _visit_clauses(sem, rng, True) + _turn_clauses(sem, rng, True)
    out += _landmark_clauses(sem, rng, True)
    start = sem.visits[0]
    text = f"you are {_pick(rng, ('standing', 'starting'))} in the {start.room.room_type}"
    around, ids = _around(scene, sem, start, 0, rng)
    long = f"{text}, with {around}" if around else ""
    out.append(_Clause(-2.0, _MUST, text, (), long, ids, alone=True, use_long=bool(long)))
    for visit in sem.visits[1:]:
        around, ids = _around(scene, sem, visit, visit.first, rng)
        if around:
            lead = _pick(rng, ("in the {} you will see", "once inside the {} you can see"))
            out.append(_Clause(visit.first - 0.2, 5 + rng.random(), f"{lead.format(visit.room.room_type)} {around}", ids, alone=True))
    marks = sorted({0, len(sem.points) - 1, *(t.index for t in sem.turns), *(v.first for v in sem.visits)})
    for a, b in zip(marks, marks[1:], strict=False):
        if sem.arc_m[b] - sem.arc_m[a] >= 0.8:
            out.append(_Clause(a + 0.15, 6 + rng.random(), _distance_text(sem.arc_m[b] - sem.arc_m[a], rng)))
    text, long = _stop_text(sem, rng)
    out.append(_Clause(len(sem.points) + 1.0, _MUST, text, sem.stop.ids, long, sem.stop.ids))
    return out


def _rxr_pads(sem: PathSemantics) -> list[str]:
    goal = sem.stop.room.room_type
    return [
        "that is your destination",
        f"make sure that you are in the {goal} before you stop",
        "you have reached the end of the path",
        f"if you are not in the {goal} yet, keep going until you are",
        f"this part of the {goal} is where the path ends",
        "stay there and do not move any further",
        f"take a look around the {goal} to be sure",
        "you are done",
    ]


def _fit(clauses, pads, target: float, bounds: tuple[int, int], rng) -> Instruction:
    """Choose clauses and phrasings to come near `target` words, within `bounds`."""
    chosen = [c for c in clauses if c.keep == _MUST]
    n = sum(_words(c.said) + _LINK_WORDS for c in chosen)  # links: "and", "then"
    for c in sorted((c for c in clauses if c.keep != _MUST), key=lambda c: -c.keep):
        if n + _words(c.text) / 2 <= target:
            chosen.append(c)
            n += _words(c.text) + _LINK_WORDS
    for k, c in sorted(enumerate(chosen), key=lambda kc: -kc[1].keep):
        extra = _words(c.long) - _words(c.text)
        if c.long and not c.use_long and n + extra / 2 <= target:
            chosen[k], n = replace(c, use_long=True), n + extra
    text, lo, hi = _join(chosen, rng), *bounds
    while _words(text) > hi:
        longs = [k for k, c in enumerate(chosen) if c.use_long and c.keep != _MUST]
        opts = [k for k, c in enumerate(chosen) if c.keep != _MUST]
        if not longs and not opts:
            break
        if longs:
            k = min(longs, key=lambda k: chosen[k].keep)
            chosen[k] = replace(chosen[k], use_long=False)
        else:
            chosen.pop(min(opts, key=lambda k: chosen[k].keep))
        text = _join(chosen, rng)
    for k, pad in enumerate(pads):
        if _words(text) >= lo:
            break
        chosen.append(_Clause(1e9 + k, 0.0, pad, alone=True))
        text = _join(chosen, rng)
    ids = dict.fromkeys(i for c in chosen for i in (c.long_ids if c.use_long else c.ids))
    return Instruction(text, tuple(ids))


def _words(text: str) -> int:
    return len(text.split())


def _join(clauses: list[_Clause], rng: np.random.Generator) -> str:
    """Clauses in path order, joined into capitalised sentences of one to three clauses."""
    sentences: list[list[str]] = []
    alone = True
    for c in sorted(clauses, key=lambda c: c.order):
        size = len(sentences[-1]) if sentences else 0
        if alone or c.alone or size >= 3 or rng.random() < (0.3, 0.3, 0.65)[size]:
            sentences.append([c.said])
        else:
            link = ", then " if "and" in " ".join(sentences[-1]).split() else _pick(rng, (", ", " and ", ", then "))
            sentences[-1].append(link + c.said)
        alone = c.alone
    return " ".join(f"{s[0][0].upper()}{''.join(s)[1:]}." for s in sentences)
