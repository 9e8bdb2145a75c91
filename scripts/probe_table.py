"""Print probe reports side by side as one markdown table (`probe --out DIR` dirs).

    .venv/bin/python scripts/probe_table.py runs/probe/v2-spt-b runs/probe/v2-rft ...
    .venv/bin/python scripts/probe_table.py --opening runs/probe/opening-spt ...

A column per directory (labelled by its name), a row per headline figure of
`mapdream-trainer probe` (its `--help` defines each). `--opening` takes probes of first
states only (`--every 1000`), where only the opening-turn row means much, and prints it
with the episode count.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable
from pathlib import Path

from mapdream_trainer.probe import fmt_num as _num
from mapdream_trainer.probe import fmt_pct as _pct


def _generated(r: dict, pixels: str, figure: str) -> float | None:
    return r["pixels"]["generated"][pixels][figure] if r["pixels"] else None


def _swapped(r: dict, pixels: str, figure: str) -> float | None:
    """The map generated from another episode's instruction (None in older reports)."""
    swapped = (r["pixels"] or {}).get("instruction_swapped")
    return swapped[pixels][figure] if swapped else None


ROWS: list[tuple[str, Callable[[dict], str]]] = [
    ("map NLL of the GT tokens", lambda r: _num(r["sensitivity"]["map"]["nll"])),
    (
        "... change, instruction swapped / no history",
        lambda r: " / ".join(
            _num(r["sensitivity"]["map"]["delta"][k], signed=True)
            for k in ("instruction", "no_history")
        ),
    ),
    (
        "policy NLL change, instruction swapped",
        lambda r: _num(r["sensitivity"]["policy"]["delta"]["instruction"], signed=True),
    ),
    (
        "occupancy correct: observed / seen only in history",
        lambda r: " / ".join(
            _pct(_generated(r, p, "occupancy_accuracy")) for p in ("observed", "history_only")
        ),
    ),
    (
        "distance MAE: observed / unobserved",
        lambda r: " / ".join(
            _num(_generated(r, p, "distance_mae")) for p in ("observed", "unobserved")
        ),
    ),
    ("landmark IoU, observed", lambda r: _num(_generated(r, "observed", "landmark_iou"))),
    (
        "landmark IoU, observed, instruction swapped",
        lambda r: _num(_swapped(r, "observed", "landmark_iou")),
    ),
    (
        "goal direction within 45 deg: generated / instruction swapped / straight ahead",
        lambda r: " / ".join(
            _pct(r["goal_direction"]["accuracy"].get(k))
            for k in ("generated", "instruction_swapped", "straight_ahead")
        ),
    ),
    (
        "instruction swapped: distance MAE ratio, observed / unobserved",
        lambda r: " / ".join(
            "x" + _num(r["instruction_effect"]["distance_mae_ratio"][k], 2)
            for k in ("observed", "unobserved")
        ),
    ),
    (
        "instruction swapped: goal direction, points",
        lambda r: _num(r["instruction_effect"]["goal_direction_points"], 1, signed=True),
    ),
    ("opening turn: the policy turns that way", lambda r: _opening(r, "policy_turns_that_way")),
    (
        "opening turn: the map puts the goal that side",
        lambda r: _opening(r, "map_goal_on_that_side"),
    ),
    (
        "first-action agreement: generated / constant maps",
        lambda r: " / ".join(
            _num(r["first_action_agreement"][k]) for k in ("generated", "constant")
        ),
    ),
    (
        "first-action agreement: GT tokens on the observed / on the unobserved patches",
        lambda r: " / ".join(
            _num(r["first_action_agreement"].get(k)) for k in ("gt_observed", "gt_unobserved")
        ),
    ),
    (
        "goal head on the BOS state, within 45 deg: as served / instruction swapped",
        lambda r: " / ".join(
            _pct(r["goal_head"]["accuracy"][k]) for k in ("as_served", "instruction_swapped")
        ),
    ),
]


def _opening(r: dict, key: str) -> str:
    o = r.get("opening_turn")
    return "-" if not o else f"{_pct(o[key])} of {o['episodes']}"


def table(reports: dict[str, dict], rows: list[tuple[str, Callable[[dict], str]]]) -> str:
    """The markdown table: a row per figure, a column per report."""
    out = ["| figure | " + " | ".join(reports) + " |", "|---|" + "---|" * len(reports)]
    for name, cell in rows:
        cells = []
        for r in reports.values():
            try:
                cells.append(cell(r))
            except (KeyError, TypeError):  # an older report, or a no-map checkpoint
                cells.append("-")
        out.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("dirs", nargs="+", type=Path, help="probe --out directories")
    p.add_argument("--opening", action="store_true", help="the opening-turn rows only")
    args = p.parse_args(argv)
    reports = {}
    for d in args.dirs:
        path = d / "probe.json"
        if not path.is_file():
            raise SystemExit(f"error: {path} not found (run `mapdream-trainer probe --out {d}`)")
        reports[d.name] = json.loads(path.read_text())
    rows = [r for r in ROWS if r[0].startswith("opening")] if args.opening else ROWS
    print(table(reports, rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
