"""Print a Markdown table of evaluation summaries (`mapdream-trainer eval --out DIR` dirs).

    .venv/bin/python scripts/results_table.py runs/eval/random runs/eval/spt ...

Rows in the order given, labelled by directory name; metrics as percentages where the
paper reports them so (SR, SPL, OSR, nDTW, SDTW), NE in metres.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

PERCENT = ("sr", "spl", "osr", "ndtw", "sdtw")


def row(directory: Path) -> str:
    """One table row from DIR/summary.json."""
    s = json.loads((directory / "summary.json").read_text())
    cells = [directory.name, str(s["episodes"])]
    cells += [f"{100 * s[k]:.1f}" for k in PERCENT] + [f"{s['ne']:.2f}", f"{s['steps']:.1f}"]
    latency = s.get("step_latency_ms")
    cells += ["-" if latency is None else f"{latency:.1f}", s.get("model_version") or "-"]
    return "| " + " | ".join(cells) + " |"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("dirs", nargs="+", type=Path, help="eval output directories")
    args = parser.parse_args()
    head = ["agent", "episodes", "SR", "SPL", "OSR", "nDTW", "SDTW", "NE (m)", "steps"]
    head += ["step ms", "model version"]
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    for d in args.dirs:
        print(row(d))


if __name__ == "__main__":
    main()
