"""English navigation instructions generated from what a path does in a scene.

Synthetic episodes need language grounded in their path, like R2R's and RxR's human
instructions: the rooms left and entered, the turns, the furniture passed and where to stop,
so that a policy learns the same cues, and so that the objects named feed the BEV landmark
channel. The path is first reduced to `PathSemantics` (geometry only), then rendered as
clauses of varied phrasing; how many are said is fitted to a word count drawn from R2R's
length distribution, or from a wider, finer-grained range for RxR.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, replace

import numpy as np

from mapdream.sim.motion import Pose
from mapdream.sim.scene import Door, Room, Scene, SceneObject, wrap_angle

WORD_RANGE: dict[str, tuple[int, int]] = {"r2r": (15, 45), "rxr": (60, 150)}
# R2R val_unseen word-count quantiles: an r2r target is drawn from them, then clamped
_R2R_P = (0.0, 0.05, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 0.95, 1.0)
_R2R_WORDS = (9, 12, 14, 17, 20, 22, 25, 28, 31, 35, 42, 48, 70)
LANDMARK_REACH_M = 1.5  # objects this close to the path count as passed
STOP_REACH_M = 2.0  # the stop is told by the nearest object this close
TURN_MIN_DEG = 40.0
_MUST = math.inf  # the keep of clauses that are always said
_LINK_WORDS = 0.6  # words that joining adds per clause ("and", "then"), on average

_ORDINALS = ("first", "second", "third", "fourth", "fifth", "sixth", "seventh")
_NUMBERS = ("zero", "one", "two", "three", "four", "five", "six", "seven", "eight", "nine")
_NUMBERS += ("ten", "eleven", "twelve")
_PASS = ("walk past", "go past", "walk by", "continue past", "pass", "head past", "walk passing")
_STOP = ("stop", "wait", "halt")
_NEAR = ("next to", "by", "near", "beside")
_EXIT = ("exit the {}", "leave the {}", "walk out of the {}", "go out of the {}")
_ENTER = ("enter the {}", "walk into the {}", "go into the {}", "head into the {}")
_HALL = ("walk down the {}", "go along the {}", "head down the {}", "continue down the {}")
_TURN = ("turn {}", "make a {}", "take a {}", "turn to your {}")
_AROUND = ("turn around", "turn back", "turn around to face the other way")
_THROUGH = ("go through {}", "take {}", "walk through {}", "head through {}")
_STRAIGHT = ("walk straight", "walk forward", "go straight ahead", "continue straight")
_DONE = ("that is your destination", "you have arrived", "that is the goal", "you are done")
_RXR_PADS = (
    "that is your destination",
    "make sure that you are in the {} before you stop",
    "you have reached the end of the path",
    "if you are not in the {} yet, keep going until you are",
    "this part of the {} is where the path ends, so stay there and do not move any further",
    "take a look around the {} to be sure, and then you are done",
)


@dataclass(frozen=True)
class Instruction:
    """An instruction and the ids of the scene objects its text mentions."""

    text: str
    landmark_object_ids: tuple[int, ...]


@dataclass(frozen=True)
class DoorChoice:
    """How to pick out the door a visit leaves by."""

    kind: str  # "ordinal" (along a long room), "end" (of a long room) or "relative"
    side: str  # "left", "right" or "ahead"
    ordinal: int  # 1-based among the doors on that side, along the way
    last: bool  # no further door on that side
    passed: tuple[tuple[str, str], ...]  # (room type, side) of the doors passed before it


@dataclass(frozen=True)
class Visit:
    """A stretch of the path in one room; `first`/`last` index `PathSemantics.points`."""

    room: Room
    first: int
    last: int
    door_out: Door | None  # the door to the next visit
    heading_in: float  # travel heading on entering (for the first visit: its first move)
    axis: int | None  # 0 (x) or 1 (z) for a room at least 1.6 times longer than wide
    choice: DoorChoice | None = None  # how door_out is picked out


@dataclass(frozen=True)
class Turn:
    """A significant heading change of the path at point `index` (degrees > 0: left)."""

    index: int
    degrees: float


@dataclass(frozen=True)
class Landmark:
    """An object passed within reach and sight of the path, and how to refer to it."""

    index: int  # the point of closest approach
    side: str  # "left", "right" or "ahead" of the direction of travel
    phrase: str  # unambiguous: "the blue sofa", "the red chair next to the brown table"
    ids: tuple[int, ...]  # the objects the phrase names


@dataclass(frozen=True)
class Stop:
    """Where the path ends: by an object, in a doorway, at a room's entrance or middle."""

    kind: str  # "object", "doorway", "entrance", "middle" or "room"
    room: Room
    phrase: str = ""
    ids: tuple[int, ...] = ()
    facing: bool = False  # the agent ends in front of the object
    gap_m: float = 0.0  # how far from the object


@dataclass(frozen=True, eq=False)
class PathSemantics:
    """What a path does: the rooms it visits and their doors, its turns, landmarks and stop."""

    points: np.ndarray  # (K, 2) distinct positions (x, z)
    arc_m: np.ndarray  # (K,) path length up to each point
    start_heading: float  # the start pose's heading
    start_turn_deg: float  # from the start heading to the first move (> 0: left)
    visits: tuple[Visit, ...]
    turns: tuple[Turn, ...]
    landmarks: tuple[Landmark, ...]
    references: dict[int, tuple[str, tuple[int, ...]]]  # object id -> (phrase, ids)
    stop: Stop


@dataclass(frozen=True)
class _Clause:
    """One phrase of an instruction, its place along the path and how much it matters."""

    order: float
    keep: float  # clauses of higher keep are dropped later; _MUST ones never
    text: str
    ids: tuple[int, ...] = ()
    long: str = ""  # a fuller phrasing, said when more words are wanted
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
    goal = sem.stop.room.room_type
    if style == "r2r":
        target = float(np.interp(rng.random(), _R2R_P, _R2R_WORDS))
        pads = [*(_DONE[k] for k in rng.permutation(len(_DONE))), f"you will be in the {goal}"]
    else:
        target = float(rng.normal(95.0, 20.0))
        pads = [p.format(goal) for p in _RXR_PADS]
    lo, hi = WORD_RANGE[style]
    clauses = _clauses(scene, sem, rng, fine=style == "rxr")
    return _fit(clauses, pads, min(max(target, lo), hi), (lo, hi), rng)


def extract_semantics(scene: Scene, poses: list[Pose]) -> PathSemantics:
    """Reduce a path to its rooms, door choices, turns, landmarks and stop."""
    if len(poses) < 2:
        raise ValueError(f"a path needs at least 2 poses to be described, got {len(poses)}")
    xz = np.array([(p.x, p.z) for p in poses], np.float64)
    pts = xz[np.r_[True, np.any(np.abs(np.diff(xz, axis=0)) > 1e-6, axis=1)]]
    arc = np.r_[0.0, np.cumsum(np.hypot(*np.diff(pts, axis=0).T))]
    raw, rooms = _rooms_along(scene, pts)
    refs = _references(scene)
    fps = [o.footprint for o in scene.objects]  # gaps: point-to-footprint distances
    boxes = np.array([(f.min_x, f.max_x, f.min_z, f.max_z) for f in fps]).reshape(-1, 4)
    x, z = pts[:, :1], pts[:, 1:]
    dx = np.maximum(np.maximum(boxes[:, 0] - x, 0.0), x - boxes[:, 1])
    gaps = np.hypot(dx, np.maximum(np.maximum(boxes[:, 2] - z, 0.0), z - boxes[:, 3]))
    h0, j = poses[0].heading_rad, int(np.searchsorted(arc, min(0.5, arc[-1])))
    first_move = _heading(pts[j] - pts[0]) if j > 0 else h0
    visits = _visits(scene, pts, rooms, first_move)
    stop = _stop(scene, pts, raw[-1] < 0, gaps, refs, visits)
    start_turn = math.degrees(wrap_angle(first_move - h0))
    marks = _landmarks(scene, pts, arc, rooms, gaps, refs, stop)
    turns = _turns(pts, arc)
    return PathSemantics(pts, arc, h0, start_turn, visits, turns, marks, refs, stop)


def _heading(v: np.ndarray) -> float:
    """The heading that faces the (dx, dz) direction `v`."""
    return math.atan2(-float(v[0]), -float(v[1]))


def _bearing(heading: float, v: np.ndarray, ahead_deg: float = 35.0) -> str:
    """Where direction `v` lies seen from `heading`: ahead, behind, left or right."""
    deg = math.degrees(wrap_angle(_heading(v) - heading))
    if abs(deg) < ahead_deg or abs(deg) > 145.0:
        return "ahead" if abs(deg) < ahead_deg else "behind"
    return "left" if deg > 0 else "right"


def _rooms_along(scene: Scene, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Room id of each point (-1 in doorways), and the same with doorways filled."""
    raw = np.full(len(pts), -1)
    for room in reversed(scene.rooms):  # the first room holding a point wins, as in room_at
        r = room.rect
        inside = (pts[:, 0] >= r.min_x) & (pts[:, 0] <= r.max_x)
        raw[inside & (pts[:, 1] >= r.min_z) & (pts[:, 1] <= r.max_z)] = room.room_id
    known = np.nonzero(raw >= 0)[0]
    if len(known) == 0:
        return raw, np.full(len(raw), scene.nearest_room(*pts[-1]).room_id)
    # a doorway point belongs to the room it came from (leading ones to the first room)
    idx = np.maximum.accumulate(np.where(raw >= 0, np.arange(len(raw)), -1))
    return raw, raw[np.where(idx < 0, known[0], idx)]


def _visits(scene: Scene, pts: np.ndarray, rooms: np.ndarray, heading0: float) -> tuple:
    cuts = [0, *(np.nonzero(np.diff(rooms))[0] + 1).tolist(), len(pts)]
    visits = []
    for a, b in itertools.pairwise(cuts):
        door = None
        if b < len(pts):
            pair, mid = {int(rooms[a]), int(rooms[b])}, (pts[b - 1] + pts[b]) / 2
            cands = [d for d in scene.doors if {d.room_a, d.room_b} == pair] or scene.doors
            door = min(cands, key=lambda d: math.dist(d.center, mid))
        ahead = pts[min(a + 3, len(pts) - 1)] - pts[max(a - 1, 0)]
        heading = heading0 if a == 0 or not ahead.any() else _heading(ahead)
        room = scene.room(int(rooms[a]))
        w, d = room.rect.width_m, room.rect.depth_m
        axis = 0 if w >= 1.6 * d else (1 if d >= 1.6 * w else None)
        visit = Visit(room, a, b - 1, door, heading, axis)
        visits.append(replace(visit, choice=_door_choice(scene, visit, pts)))
    return tuple(visits)


def _gap(a: SceneObject, b: SceneObject) -> float:
    fa, fb = a.footprint, b.footprint
    dx = max(fa.min_x - fb.max_x, fb.min_x - fa.max_x, 0.0)
    return math.hypot(dx, max(fa.min_z - fb.max_z, fb.min_z - fa.max_z, 0.0))


def _references(scene: Scene) -> dict[int, tuple[str, tuple[int, ...]]]:
    """An unambiguous phrase for each object that has one: by name, by room or by neighbour."""
    names = [o.name for o in scene.objects]
    refs = {}
    for o in scene.objects:
        twins = [p for p in scene.objects if p.name == o.name and p is not o]
        in_room = [p for p in twins if p.room_id == o.room_id]
        room, oid = scene.room(o.room_id).room_type, o.object_id
        if not twins:
            refs[oid] = (f"the {o.name}", (oid,))
        elif not in_room:
            refs[oid] = (f"the {o.name} in the {room}", (oid,))
        else:  # a neighbour unique in the house, clearly closer to it than to its twins
            near = [p for p in scene.objects_in(o.room_id) if names.count(p.name) == 1]
            near = sorted((p for p in near if _gap(p, o) < 1.0), key=lambda p: _gap(p, o))
            for p in near:
                if all(_gap(p, t) > _gap(p, o) + 0.75 for t in in_room):
                    refs[oid] = (f"the {o.name} next to the {p.name}", (oid, p.object_id))
                    break
    return refs


def _stop(scene, pts, in_doorway: bool, gaps, refs, visits) -> Stop:
    room, doors = visits[-1].room, scene.doors_of(visits[-1].room.room_id)
    if in_doorway and doors:  # name the room the door leads to, not the one left behind
        door = min(doors, key=lambda d: math.dist(d.center, pts[-1]))
        return Stop("doorway", scene.room(door.room_a + door.room_b - room.room_id))
    cands = [o for o in scene.objects_in(room.room_id) if o.object_id in refs]
    cands = [o for o in cands if gaps[-1, o.object_id] <= STOP_REACH_M]
    if cands:
        o = min(cands, key=lambda o: gaps[-1, o.object_id])
        yaw = math.radians(o.yaw_deg)
        to_agent = pts[-1] - np.array(o.center)
        front = -math.sin(yaw) * to_agent[0] - math.cos(yaw) * to_agent[1]
        facing = bool(front > 0.7 * np.hypot(*to_agent))
        return Stop("object", room, *refs[o.object_id], facing, float(gaps[-1, o.object_id]))
    door = visits[-2].door_out if len(visits) > 1 else None
    if door is not None and math.dist(door.center, pts[-1]) < 1.3:
        return Stop("entrance", room)
    r = room.rect
    near_middle = math.dist(r.center, pts[-1]) < 0.3 * min(r.width_m, r.depth_m)
    return Stop("middle" if near_middle else "room", room)


def _rdp(pts: np.ndarray, eps: float) -> list[int]:
    """Vertices of the Ramer-Douglas-Peucker simplification of a polyline."""
    keep, stack = {0, len(pts) - 1}, [(0, len(pts) - 1)]
    while stack:
        i, j = stack.pop()
        if j <= i + 1:
            continue
        seg, rel = pts[j] - pts[i], pts[i + 1 : j] - pts[i]
        d = np.abs(seg[0] * rel[:, 1] - seg[1] * rel[:, 0]) / max(np.hypot(*seg), 1e-9)
        k = i + 1 + int(np.argmax(d))
        if d[k - i - 1] > eps:
            keep.add(k)
            stack += [(i, k), (k, j)]
    return sorted(keep)


def _turns(pts: np.ndarray, arc: np.ndarray) -> tuple[Turn, ...]:
    """Significant turns: corners of the simplified path, merged when close together."""
    v = _rdp(pts, 0.3)
    heads = [_heading(pts[b] - pts[a]) for a, b in itertools.pairwise(v)]
    groups: list[list[tuple[int, float]]] = []
    for k in range(1, len(v) - 1):
        corner = (v[k], math.degrees(wrap_angle(heads[k] - heads[k - 1])))
        if groups and arc[v[k]] - arc[groups[-1][-1][0]] < 1.0:
            groups[-1].append(corner)
        else:
            groups.append([corner])
    sums = [(max(g, key=lambda c: abs(c[1]))[0], sum(c[1] for c in g)) for g in groups]
    return tuple(Turn(i, deg) for i, deg in sums if abs(deg) >= TURN_MIN_DEG)


def _landmarks(scene, pts, arc, rooms, gaps, refs, stop: Stop) -> tuple[Landmark, ...]:
    """Objects passed: near the path, in the room the agent is in, not only reached at the end."""
    out = []
    for o in scene.objects:
        i = int(np.argmin(gaps[:, o.object_id]))
        if o.object_id not in refs or o.object_id in stop.ids or rooms[i] != o.room_id:
            continue
        if gaps[i, o.object_id] > LANDMARK_REACH_M or arc[-1] - arc[i] < 0.75:
            continue
        travel = pts[min(i + 2, len(pts) - 1)] - pts[max(i - 2, 0)]
        side = _bearing(_heading(travel), np.array(o.center) - pts[i], 30.0)
        if side != "behind":
            out.append(Landmark(i, side, *refs[o.object_id]))
    return tuple(sorted(out, key=lambda m: m.index))


def _door_choice(scene: Scene, visit: Visit, pts: np.ndarray) -> DoorChoice | None:
    """Pick out the exit door: by its order along a long room, at its end, or by bearing."""
    door, room_id = visit.door_out, visit.room.room_id
    if door is None:
        return None
    p0, c, axis = pts[visit.first], np.array(door.center), visit.axis
    if axis is None or abs(c[axis] - p0[axis]) < 0.6:
        return DoorChoice("relative", _bearing(visit.heading_in, c - p0), 1, True, ())
    u = np.zeros(2)
    u[axis] = 1.0 if c[axis] > p0[axis] else -1.0
    end_axis = "xz"[axis]  # doors in the end walls open along the long axis

    def side_of(q: np.ndarray) -> str:
        return "left" if float((q - p0) @ np.array([u[1], -u[0]])) > 0 else "right"

    t_door, side = float((c - p0) @ u), side_of(c)
    before, after, passed = 0, False, []
    for d in scene.doors_of(room_id):
        q = np.array(d.center)
        t = float((q - p0) @ u)
        if d.door_id == door.door_id or d.axis == end_axis or t < 0.3:
            continue
        if t < t_door - 0.2:
            passed.append((scene.room(d.room_a + d.room_b - room_id).room_type, side_of(q)))
            before += side_of(q) == side
        after |= t > t_door + 0.2 and side_of(q) == side
    if door.axis == end_axis:
        return DoorChoice("end", "ahead", before + 1, True, tuple(passed))
    return DoorChoice("ordinal", side, before + 1, not after, tuple(passed))


def _pick(rng: np.random.Generator, options: tuple[str, ...] | list[str]) -> str:
    return options[int(rng.integers(len(options)))]


def _door_phrase(choice: DoorChoice, room: str, rng: np.random.Generator) -> str:
    side = choice.side
    if choice.kind == "end":
        return f"the door at the end of the {room}"
    if choice.kind == "relative" or (choice.ordinal == 1 and choice.last):
        if side == "behind":
            return "the door behind you"
        if side == "ahead":
            return _pick(rng, ("the door ahead of you", "the doorway in front of you"))
        return _pick(rng, (f"the door on your {side}", f"the doorway to your {side}"))
    if choice.last and choice.ordinal > 1 and rng.random() < 0.4:
        return f"the last door on the {side}"
    return f"the {_ORDINALS[min(choice.ordinal, 7) - 1]} door on the {side}"


def _stop_clause(sem: PathSemantics, rng: np.random.Generator) -> _Clause:
    """The stop; its long form names the room, which a one-room path always says."""
    s, room, verb = sem.stop, sem.stop.room.room_type, _pick(rng, _STOP)
    if s.kind == "object":
        near = (*_NEAR, "in front of") if s.facing else _NEAR
        near = _pick(rng, near if s.gap_m < 1.0 else ("near", "close to"))
        text = f"{verb} {near} {s.phrase.removesuffix(f' in the {room}')}"
        long = f"{text} in the {room}"
    else:
        where = {
            "doorway": ("{} in the doorway of the {}", "{} at the entrance to the {}"),
            "entrance": ("{} just inside the door", "{} once you are through the doorway"),
            "middle": ("{} in the middle of the {}", "{} in the center of the {}"),
            "room": ("{} inside the {}", "{} in the {}"),
        }[s.kind]
        text = _pick(rng, where).format(verb, room)
        long = f"{text} and {_pick(rng, ('wait there', 'stay there'))}"
    single = len(sem.visits) == 1
    return _Clause(len(sem.points) + 1.0, _MUST, long if single else text, s.ids, long)


def _visit_clauses(sem: PathSemantics, rng: np.random.Generator, fine: bool) -> list[_Clause]:
    """Leaving, crossing and entering rooms, with the doors taken and the rooms passed."""
    out, n, seen = [], len(sem.visits), set()
    for v, visit in enumerate(sem.visits):
        room, choice, axis = visit.room.room_type, visit.choice, visit.axis
        name = f"other {room}" if room in seen else room
        seen.add(room)
        door = _door_phrase(choice, room, rng) if choice else ""
        ends = sem.points[[visit.first, visit.last]]
        along = axis is not None and abs(ends[1, axis] - ends[0, axis]) > 1.5
        if v == 0 and n > 1:
            text = _pick(rng, _HALL if along else _EXIT).format(room)
            long = f"{text} and take {door}" if along else f"{text} through {door}"
            out.append(_Clause(visit.last + 0.5, _MUST, text, long=long))
        if v > 0:
            prev, text = sem.visits[v - 1].choice, _pick(rng, _ENTER).format(name)
            side = prev.side if prev and prev.side in ("left", "right") else ""
            long = f"{text} on your {side}" if side else f"{text} ahead"
            keep = _MUST if v == n - 1 else 6.5 + rng.random()
            out.append(_Clause(visit.first - 0.3, keep, text, long=long))
        if v > 0 and choice is not None:
            text = _pick(rng, _THROUGH).format(door)
            out.append(_Clause(visit.last + 0.4, 5.5 + rng.random(), text))
            if along:
                text = _pick(rng, _HALL).format(room)
                out.append(_Clause(visit.first + 0.2, 4 + rng.random(), text))
        for k, (other, side) in enumerate(choice.passed[:2] if choice else ()):
            text = _pick(rng, ("pass the {} on your {}", "walk past the {} on your {}"))
            keep = (4 if fine else 1.5) + rng.random()
            out.append(_Clause(visit.first + 0.3 + 0.01 * k, keep, text.format(other, side)))
    return out


def _turn_clauses(sem: PathSemantics, rng: np.random.Generator, fine: bool) -> list[_Clause]:
    """The turn at the start, then each turn (r2r leaves out those a door clause says)."""
    out, start = [], [(-1, sem.start_turn_deg)] if abs(sem.start_turn_deg) > 50 else []
    for index, deg in start + [(t.index, t.degrees) for t in sem.turns]:
        side = "left" if deg > 0 else "right"
        exits = [v for v in sem.visits if v.choice and v.choice.side == side and index >= 0]
        if not fine and any(0 <= sem.arc_m[v.last] - sem.arc_m[index] < 1.2 for v in exits):
            continue
        if abs(deg) > 145:
            text = _pick(rng, _AROUND)
        elif fine and abs(deg) < 65:
            text = _pick(rng, (f"turn slightly {side}", f"bear {side}", f"veer to the {side}"))
        elif fine and abs(deg) > 120:
            text = _pick(rng, (f"turn sharply {side}", f"make a sharp {side}"))
        else:
            text = _pick(rng, _TURN).format(side)
        long = "" if fine else f"{text} and {_pick(rng, _STRAIGHT)}"  # rxr says distances
        out.append(_Clause(float(index), 8 + rng.random(), text, long=long))
    return out


def _landmark_clauses(sem: PathSemantics, rng: np.random.Generator, fine: bool) -> list[_Clause]:
    out = []
    for m in sem.landmarks:
        alone, long = False, ""
        if m.side == "ahead":
            text = f"{_pick(rng, ('walk', 'head', 'go'))} towards {m.phrase}"
        elif fine and rng.random() < 0.5:
            text, alone = f"you will pass {m.phrase} on your {m.side}", True
            long = f"you will pass {m.phrase}, keeping it on your {m.side}"
        else:
            text = f"{_pick(rng, _PASS)} {m.phrase}"
            long = f"{text} on your {m.side}"
        keep = (4 if fine else 3) + 3 * rng.random()
        out.append(_Clause(m.index + 0.1, keep, text, m.ids, long, alone))
    return out


def _around(sem: PathSemantics, scene: Scene, visit: Visit, rng) -> tuple[str, tuple[int, ...]]:
    """What stands around where a visit begins: 'the red bed on your left and ...'."""
    p, room = sem.points[visit.first], visit.room
    heading = sem.start_heading if visit.first == 0 else visit.heading_in
    objs = [o for o in scene.objects_in(room.room_id) if o.object_id in sem.references]
    objs = sorted(objs, key=lambda o: math.dist(o.center, p))[: 2 + int(rng.integers(2))]
    groups: dict[str, list[str]] = {}
    ids: tuple[int, ...] = ()
    for o in objs:
        phrase, oids = sem.references[o.object_id]
        side = _bearing(heading, np.array(o.center) - p, 40.0)
        where = {"ahead": "in front of you", "behind": "behind you"}.get(side, f"on your {side}")
        groups.setdefault(where, []).append(phrase.removesuffix(f" in the {room.room_type}"))
        ids += oids
    return _and_list([f"{_and_list(names)} {w}" for w, names in groups.items()]), ids


def _and_list(items: list[str]) -> str:
    """'a', 'a and b', 'a, b and c'."""
    return ", ".join(items[:-1]) + f" and {items[-1]}" if len(items) > 1 else "".join(items)


def _clauses(scene: Scene, sem: PathSemantics, rng: np.random.Generator, fine: bool) -> list:
    """Every clause the path offers; `fine` (RxR) adds views and distances."""
    out = _visit_clauses(sem, rng, fine) + _turn_clauses(sem, rng, fine)
    out += [*_landmark_clauses(sem, rng, fine), _stop_clause(sem, rng)]
    if not fine:  # r2r: a "walk straight" to spare, unless a start turn says it
        filler = [] if abs(sem.start_turn_deg) > 50 else [_pick(rng, _STRAIGHT)]
        return out + [_Clause(0.5, 1 + rng.random(), text) for text in filler]
    for visit in sem.visits:
        room = visit.room.room_type
        around, ids = _around(sem, scene, visit, rng)
        if visit.first == 0:
            text = f"you are {_pick(rng, ('standing', 'starting'))} in the {room}"
            text += f", with {around}" if around else ""
            out.append(_Clause(-2.0, _MUST, text, ids, alone=True))
        elif around:
            lead = _pick(rng, ("in the {} you will see", "once inside the {} you can see"))
            text = f"{lead.format(room)} {around}"
            out.append(_Clause(visit.first - 0.2, 5 + rng.random(), text, ids, alone=True))
    marks = {0, len(sem.points) - 1, *(t.index for t in sem.turns), *(v.first for v in sem.visits)}
    for a, b in itertools.pairwise(sorted(marks)):
        m = round(sem.arc_m[b] - sem.arc_m[a])
        steps = _NUMBERS[min(round((sem.arc_m[b] - sem.arc_m[a]) / 0.7), 12)]
        num = _NUMBERS[min(m, 12)]
        walk = (f"walk forward about {num} meters", f"go straight for about {num} meters")
        walk += (f"walk about {steps} steps forward", f"continue for roughly {num} meters")
        walk = walk if m > 1 else ("walk forward a few steps", "take a few steps forward")
        if sem.arc_m[b] - sem.arc_m[a] >= 0.8:
            out.append(_Clause(a + 0.15, 6 + rng.random(), _pick(rng, walk)))
    return out


def _fit(clauses, pads, target: float, bounds: tuple[int, int], rng) -> Instruction:
    """Choose clauses and phrasings to come near `target` words, within `bounds`."""
    chosen = [c for c in clauses if c.keep == _MUST]
    n = sum(_words(c.said) + _LINK_WORDS for c in chosen)
    for c in sorted((c for c in clauses if c.keep != _MUST), key=lambda c: -c.keep):
        if n + _words(c.text) / 2 <= target:
            chosen.append(c)
            n += _words(c.text) + _LINK_WORDS
    for k, c in sorted(enumerate(chosen), key=lambda kc: -kc[1].keep):
        extra = _words(c.long) - _words(c.text)
        if c.long and n + extra / 2 <= target:
            chosen[k], n = replace(c, use_long=True), n + extra
    text, (lo, hi) = _join(chosen, rng), bounds
    while _words(text) > hi:  # shorten phrasings first, then drop the least kept
        longs = [k for k, c in enumerate(chosen) if c.use_long]
        optional = [k for k, c in enumerate(chosen) if c.keep != _MUST]
        if not longs and not optional:
            break
        k = min(longs or optional, key=lambda k: chosen[k].keep)
        chosen[k : k + 1] = [replace(chosen[k], use_long=False)] if longs else []
        text = _join(chosen, rng)
    for k, pad in enumerate(pads):
        if _words(text) >= lo:
            break
        chosen.append(_Clause(1e9 + k, 0.0, pad, alone=True))
        text = _join(chosen, rng)
    return Instruction(text, tuple(dict.fromkeys(i for c in chosen for i in c.ids)))


def _words(text: str) -> int:
    return len(text.split())


def _join(clauses: list[_Clause], rng: np.random.Generator) -> str:
    """Clauses in path order, joined into capitalised sentences of one to three clauses."""
    sentences: list[list[str]] = []
    alone = True
    for c in sorted(clauses, key=lambda c: c.order):
        size = (len(sentences[-1]) + 1) // 2 if sentences else 0  # clauses, links between
        if alone or c.alone or size >= 3 or rng.random() < (0.3, 0.3, 0.6)[size]:
            sentences.append([c.said])
        else:
            used = set(" ".join(["".join(sentences[-1]), c.said]).split())  # one and, one then
            links = [k for k in (", ", " and ", ", then ") if k.split(" ")[-2] not in used]
            sentences[-1].append(_pick(rng, links))
            sentences[-1].append(c.said)
        alone = c.alone
    return " ".join(f"{s[0][0].upper()}{''.join(s)[1:]}." for s in sentences)
