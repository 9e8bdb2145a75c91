"""Print a Markdown table of evaluation summaries (`mapdream-trainer eval --out DIR` dirs).

    .venv/bin/python scripts/results_table.py runs/eval/random runs/eval/spt ...
    .venv/bin/python scripts/results_table.py --map-quality runs/eval/abl-*

Rows in the order given, labelled by directory name; metrics as percentages where the
paper reports them so (SR, SPL, OSR, nDTW, SDTW), NE in metres. `--map-quality` adds what
the SPT run that made the checkpoint recorded of its map module (`metrics.jsonl` beside the
checkpoint): the last map-stage training loss and the share of greedily generated BEV tokens
equal to the GT map's over the training samples (the policy stage's map cache).
`--episodes N` re-summarizes each directory's first N episodes (its `episodes.jsonl`), so
that runs evaluated on different episode counts compare on the same episodes.
`--paired` compares each directory's successes with the first one's, episode by episode:
how many succeed under both, under one only, and McNemar's exact two-sided p-value (the
binomial test of the discordant episodes), since a few SR points apart is often noise.
A directory argument `A,B` joins the episodes of several evaluations of one agent (on
disjoint episodes, e.g. `--skip-episodes`) into one row, labelled `A+B`; its metrics are
re-computed over all their episodes, its step time and model version are A's.
`--endings` counts how each directory's episodes end: by a successful STOP, by a STOP
outside the success distance (split by whether the agent had come within it before: a wrong
route, or a goal passed and left), or at the step budget, there either still walking or turning
in place (no forward move in the last `TURN_LOOP_ACTIONS` actions: greedy decoding caught in
a left/right cycle such as LLL, RRR, LLL, ...).
`--routes` then looks at the wrong STOPs never near the goal: how many started toward it
(nearer after the first `EARLY_ACTIONS` actions than at the start: the agent read the opening
right and went wrong later), how near they came, and how long their path was against the
reference path, and where they left the reference path (first more than `OFF_PATH_M` from
it): how far along it, and whether at a bend of it (within `NEAR_BEND_M` of a vertex turning
more than `BEND_DEG`) more often than the share of the path that lies near a bend.
`--rooms` says in which room each STOP ended, by how the episode ended: the goal's room
(where the reference path ends), another room of the goal's room type, the start room, or
another room (the house's, a doorway counting as its nearest room).
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import statistics
from pathlib import Path
from typing import Any

from mapdream.sim.metrics import read_records, summarize

PERCENT = ("sr", "spl", "osr", "ndtw", "sdtw")
TURN_LOOP_ACTIONS = 30  # ten chunks without a forward move: no longer going anywhere
EARLY_ACTIONS = 20  # about the opening leg: a turn and a few metres
OFF_PATH_M = 1.5  # farther than this from the reference path: the agent has left it
BEND_DEG = 30.0  # a reference vertex turning more than this is a bend
NEAR_BEND_M = 2.0  # along the reference, this near a bend counts as at it
ENDINGS = (
    "success",
    "wrong STOP, never near the goal",
    "wrong STOP after passing the goal",
    "out of steps, walking",
    "out of steps, turning in place",
)


def map_quality(checkpoint: str | None) -> list[str]:
    """[map-stage loss, map token accuracy in %] from the SPT run of a checkpoint, or dashes."""
    metrics = Path(checkpoint or "").parent / "metrics.jsonl"
    loss = accuracy = "-"
    if checkpoint and metrics.is_file():
        for line in metrics.read_text().splitlines():
            record = json.loads(line)
            if record.get("stage") == "map" and "loss" in record:
                loss = f"{record['loss']:.2f}"
            elif record.get("stage") == "map_cache":
                accuracy = f"{100 * record['token_accuracy_vs_gt']:.1f}"
    return [loss, accuracy]


def parts(directory: Path) -> list[Path]:
    """The evaluation directories an argument names: one, or several joined by commas."""
    return [Path(p) for p in str(directory).split(",")]


def label(directory: Path) -> str:
    """A row's name: the directory's, or the joined directories' names with '+'."""
    return "+".join(p.name for p in parts(directory))


def records_by_id(directory: Path) -> list[dict[str, Any]]:
    """DIR/episodes.jsonl (of each joined DIR), validated, in episode-id order."""
    records = [r for p in parts(directory) for r in read_records(p / "episodes.jsonl")]
    ids = [r["episode_id"] for r in records]
    if len(set(ids)) != len(ids):
        raise SystemExit(f"{label(directory)}: the joined evaluations share episodes")
    return sorted(records, key=lambda r: r["episode_id"])


def load_summary(directory: Path, episodes: int | None = None) -> dict[str, Any]:
    """DIR/summary.json, with its metrics re-computed over the first `episodes` if given
    (and over all the joined directories' episodes)."""
    s = json.loads((parts(directory)[0] / "summary.json").read_text())
    if episodes is not None or len(parts(directory)) > 1:
        records = records_by_id(directory)
        if episodes is not None and len(records) < episodes:
            raise SystemExit(f"{directory}: {len(records)} episodes, fewer than {episodes}")
        s.update(summarize(records[:episodes]))
    return s


def row(directory: Path, with_map_quality: bool = False, episodes: int | None = None) -> str:
    """One table row from DIR/summary.json (or its first `episodes` episodes)."""
    s = load_summary(directory, episodes)
    cells = [label(directory), str(s["episodes"])]
    cells += [f"{100 * s[k]:.1f}" for k in PERCENT] + [f"{s['ne']:.2f}", f"{s['steps']:.1f}"]
    latency = s.get("step_latency_ms")
    cells += ["-" if latency is None else f"{latency:.1f}", s.get("model_version") or "-"]
    if with_map_quality:
        cells += map_quality(s.get("checkpoint"))
    return "| " + " | ".join(cells) + " |"


def mcnemar_exact_p(only_a: int, only_b: int) -> float:
    """Two-sided exact McNemar p-value: the discordant pairs under Binomial(n, 1/2)."""
    n = only_a + only_b
    tail = sum(math.comb(n, k) for k in range(min(only_a, only_b) + 1)) / 2**n
    return min(1.0, 2 * tail)


def paired(base: Path, other: Path, episodes: int | None = None) -> str:
    """One row: successes under both / base only / other only, and McNemar's p."""

    def successes(directory: Path) -> dict[str, bool]:
        return {str(r["episode_id"]): r["sr"] > 0 for r in records_by_id(directory)[:episodes]}

    a, b = successes(base), successes(other)
    if a.keys() != b.keys():
        raise SystemExit(f"{label(base)} and {label(other)} hold different episodes")
    both = sum(a[k] and b[k] for k in a)
    only_a = sum(a[k] and not b[k] for k in a)
    only_b = sum(b[k] and not a[k] for k in a)
    p = mcnemar_exact_p(only_a, only_b)
    return f"| {label(other)} | {len(a)} | {both} | {only_a} | {only_b} | {p:.2f} |"


def ending(record: dict[str, Any]) -> str:
    """How an episode ended: one of `ENDINGS`."""
    if record["stop_called"]:
        if record["sr"] > 0:
            return ENDINGS[0]
        return ENDINGS[2] if record["osr"] > 0 else ENDINGS[1]  # OSR: once within it
    tail = record["actions"][-TURN_LOOP_ACTIONS:]
    return ENDINGS[3] if "MOVE_FORWARD" in tail else ENDINGS[4]


def endings(directory: Path, episodes: int | None = None) -> str:
    """One row: the number of episodes ending each way (`ENDINGS`)."""
    records = records_by_id(directory)[:episodes]
    counts = [sum(ending(r) == e for r in records) for e in ENDINGS]
    return f"| {label(directory)} | {len(records)} | " + " | ".join(map(str, counts)) + " |"


def routes(directory: Path, episodes: int | None = None) -> str:
    """One row on the wrong STOPs never near the goal: how many there are, the share that
    started toward the goal, the median closest approach and path / reference length."""
    lost = [r for r in records_by_id(directory)[:episodes] if ending(r) == ENDINGS[1]]
    if not lost:
        return f"| {label(directory)} | 0 | - | - | - |"
    early = [r["distances_m"][min(EARLY_ACTIONS, len(r["distances_m"]) - 1)] for r in lost]
    started = sum(d < r["distances_m"][0] for d, r in zip(early, lost, strict=True))
    closest = statistics.median(min(r["distances_m"]) for r in lost)
    ratio = statistics.median(r["path_length_m"] / reference_length(r) for r in lost)
    share = 100 * started / len(lost)
    return f"| {label(directory)} | {len(lost)} | {share:.1f}% | {closest:.2f} | {ratio:.2f} |"


ROOMS = ("the goal's room", "another room of its type", "the start room", "another room")


def stop_room(record: dict[str, Any]) -> str:
    """Where an episode's last pose lies: one of `ROOMS`."""
    from mapdream.sim.house import load_scene

    scene = load_scene(record["scene_id"])
    room = [scene.nearest_room(p[0], p[2]) for p in (record["positions"][-1],
            record["gt_locations"][-1], record["positions"][0])]  # fmt: skip
    if room[0].room_id == room[1].room_id:
        return ROOMS[0]
    if room[0].room_type == room[1].room_type:
        return ROOMS[1]
    return ROOMS[2] if room[0].room_id == room[2].room_id else ROOMS[3]


def stop_rooms(directory: Path, episodes: int | None = None) -> list[str]:
    """Rows of the STOP endings (`ENDINGS[:3]`): how many ended in each of `ROOMS`."""
    records = [r for r in records_by_id(directory)[:episodes] if r["stop_called"]]
    where = [(ending(r), stop_room(r)) for r in records]
    return [
        f"| {label(directory)} | {e} | "
        + " | ".join(str(where.count((e, k))) for k in ROOMS)
        + " |"
        for e in ENDINGS[:3]
    ]


def _flat(points: list) -> list[tuple[float, float]]:
    return [(float(q[0]), float(q[2])) for q in points]  # the floor plane (x, z)


def nearest_on(point: tuple[float, float], line: list[tuple[float, float]]) -> tuple[float, float]:
    """(distance from `point` to the polyline, arc length along it of its nearest point)."""
    best, arc, at = math.inf, 0.0, 0.0
    for a, b in itertools.pairwise(line):
        ab = (b[0] - a[0], b[1] - a[1])
        n2 = ab[0] ** 2 + ab[1] ** 2
        t = 0.0 if n2 == 0 else ((point[0] - a[0]) * ab[0] + (point[1] - a[1]) * ab[1]) / n2
        t = min(1.0, max(0.0, t))
        d = math.dist(point, (a[0] + t * ab[0], a[1] + t * ab[1]))
        if d < best:
            best, at = d, arc + t * math.sqrt(n2)
        arc += math.sqrt(n2)
    return best, at


def bend_arcs(line: list[tuple[float, float]]) -> list[float]:
    """Arc lengths of the polyline's vertices where it turns by more than BEND_DEG."""
    out, arc = [], 0.0
    for a, b, c in zip(line, line[1:], line[2:], strict=False):
        arc += math.dist(a, b)
        h1, h2 = math.atan2(b[1] - a[1], b[0] - a[0]), math.atan2(c[1] - b[1], c[0] - b[0])
        if abs((math.degrees(h2 - h1) + 180) % 360 - 180) > BEND_DEG:
            out.append(arc)
    return out


def strayed(record: dict[str, Any]) -> float | None:
    """Arc length along the reference path where the agent first strays more than
    OFF_PATH_M from it (None: never)."""
    line = _flat(record["gt_locations"])
    for q in _flat(record["positions"]):
        d, arc = nearest_on(q, line)
        if d > OFF_PATH_M:
            return arc
    return None


def strays(directory: Path, episodes: int | None = None) -> str:
    """One row on where the wrong STOPs never near the goal left the reference path: how
    many did, the median share of its length done by then, the share that left within
    NEAR_BEND_M of a bend, and the share of the reference's length that lies that near one
    (what leaving anywhere at random would give)."""
    lost = [r for r in records_by_id(directory)[:episodes] if ending(r) == ENDINGS[1]]
    rows = []
    for r in lost:
        line = _flat(r["gt_locations"])
        total, bends = reference_length(r), bend_arcs(line)
        at = strayed(r)
        grid = _grid(total)
        near = sum(any(abs(s - b) < NEAR_BEND_M for b in bends) for s in grid)
        base = near / len(grid) if grid else 0.0
        rows.append((at, total, bends, base))
    left = [(at, total, bends) for at, total, bends, _ in rows if at is not None]
    if not left:
        return f"| {label(directory)} | {len(lost)} | 0 | - | - | - |"
    share = statistics.median(at / total for at, total, _ in left)
    at_bend = sum(any(abs(at - b) < NEAR_BEND_M for b in bends) for at, _, bends in left)
    base = statistics.mean(r[3] for r in rows)
    return (
        f"| {label(directory)} | {len(lost)} | {len(left)} | {share:.2f} | "
        f"{100 * at_bend / len(left):.1f}% | {100 * base:.1f}% |"
    )


def _grid(total: float, step: float = 0.1) -> list[float]:
    return [i * step for i in range(int(total / step) + 1)] if math.isfinite(total) else []


def reference_length(record: dict[str, Any]) -> float:
    """Length of the episode's reference path (its `gt_locations`), in metres."""
    points = record["gt_locations"]
    return sum(math.dist(a, b) for a, b in itertools.pairwise(points)) or float("nan")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("dirs", nargs="+", type=Path, help="eval output directories")
    parser.add_argument(
        "--map-quality", action="store_true",
        help="add the map-stage loss and map token accuracy recorded by each checkpoint's run",
    )  # fmt: skip
    parser.add_argument(
        "--episodes", type=int, default=None, metavar="N",
        help="summarize only the first N episodes (by id) of each directory's episodes.jsonl",
    )  # fmt: skip
    parser.add_argument(
        "--paired", action="store_true",
        help="then compare each directory's successes with the first's (McNemar's exact test)",
    )  # fmt: skip
    parser.add_argument(
        "--endings", action="store_true",
        help="then count how each directory's episodes end (STOP, out of steps, turn loop)",
    )  # fmt: skip
    parser.add_argument(
        "--routes", action="store_true",
        help="then, of the wrong STOPs never near the goal: how many started toward it, how"
        " near they came, their path against the reference's length",
    )  # fmt: skip
    parser.add_argument(
        "--rooms", action="store_true",
        help="then, for each way a STOP ended: how many ended in the goal's room, another room"
        " of its type, the start room, another room",
    )  # fmt: skip
    args = parser.parse_args()
    for d in args.dirs:
        for part in parts(d):
            if not (part / "summary.json").is_file():
                parser.error(
                    f"{part}/summary.json not found (run `mapdream-trainer eval --out {part}`)"
                )
    head = ["agent", "episodes", "SR", "SPL", "OSR", "nDTW", "SDTW", "NE (m)", "steps"]
    head += ["step ms", "model version"]
    if args.map_quality:
        head += ["map loss", "map token acc %"]
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    for d in args.dirs:
        print(row(d, args.map_quality, args.episodes))
    if args.paired:
        base = label(args.dirs[0])
        print(f"\n| agent | episodes | successes under both | {base} only | agent only | p |")
        print("|---|---|---|---|---|---|")
        for d in args.dirs[1:]:
            print(paired(args.dirs[0], d, args.episodes))
    if args.endings:
        print("\n| agent | episodes | " + " | ".join(ENDINGS) + " |")
        print("|" + "---|" * (len(ENDINGS) + 2))
        for d in args.dirs:
            print(endings(d, args.episodes))
    if args.routes:
        print(f"\n| agent | {ENDINGS[1]} | started toward the goal (first {EARLY_ACTIONS} actions)"
              " | closest approach, median (m) | path / reference length, median |")  # fmt: skip
        print("|---|---|---|---|---|")
        for d in args.dirs:
            print(routes(d, args.episodes))
        print(f"\n| agent | {ENDINGS[1]} | left the reference (> {OFF_PATH_M} m off) | share of"
              f" its length done by then, median | left within {NEAR_BEND_M} m of a bend"
              f" (> {BEND_DEG:.0f} deg) | reference length that near a bend |")  # fmt: skip
        print("|---|---|---|---|---|---|")
        for d in args.dirs:
            print(strays(d, args.episodes))
    if args.rooms:
        print("\n| agent | ending | " + " | ".join(ROOMS) + " |")
        print("|" + "---|" * (len(ROOMS) + 2))
        for d in args.dirs:
            print("\n".join(stop_rooms(d, args.episodes)))


if __name__ == "__main__":
    main()
