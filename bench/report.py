"""What `mapdream-bench serve` writes: bench.json, the markdown table, the targets and a plot.

The targets are issue 7's, evaluated on the measured figures (printed, never asserted): at
the default 36-token budget, HTTP adds under 3 ms and Zenoh under 1 ms to the in-process
step of one robot; 16 robots get at least 3x the steps/s of one (batching) with a p99 under
5x the one-robot p50; and no request fails.

"Adds to the in-process step" is read per step, paired: the robot's latency minus that same
step's model stages as the server timed them (`outside_model_p50_ms`). The difference of two
p50s measured a minute apart (`overhead_p50_ms`, also reported) carries the machine's drift,
which on these VMs is larger than the overhead itself (one-robot in-process p50s of 28 to
55 ms in one session).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

SCHEMA_VERSION = 1
DEFAULT_TOKENS = 36
OVERHEAD_LIMITS_MS = {"http": 3.0, "zenoh": 1.0}
MIN_FLEET_SPEEDUP = 3.0
MAX_P99_OVER_P50 = 5.0
FLEET = 16
STAGE_COLUMNS = ("queue_ms", "encode_ms", "map_ms", "policy_ms")


@dataclass(frozen=True)
class Target:
    """One target, its measured value and whether it is met (None: not measured)."""

    name: str
    value: float | None
    limit: str
    met: bool | None

    def as_dict(self) -> dict:
        """For bench.json."""
        return {"target": self.name, "value": self.value, "limit": self.limit, "met": self.met}


def _find(records: list[dict], transport: str, robots: int, tokens: int) -> dict | None:
    for r in records:
        if (r["transport"], r["robots"], r["tokens"]) == (transport, robots, tokens):
            return r
    return None


def evaluate_targets(records: list[dict], tokens: int = DEFAULT_TOKENS) -> list[Target]:
    """Issue 7's targets on the records of `tokens` (the default model's budget)."""
    targets = []
    for kind, limit in OVERHEAD_LIMITS_MS.items():
        r = _find(records, kind, 1, tokens)
        value = r.get("outside_model_p50_ms") if r else None
        met = None if value is None else value < limit
        name = f"{kind} overhead over the in-process step, p50, 1 robot"
        if value is not None and value < 0:  # below the model's own time: clocks disagree
            met = None
        targets.append(Target(name, value, f"< {limit} ms", met))
    for kind in ("http", "zenoh"):
        one, fleet = _find(records, kind, 1, tokens), _find(records, kind, FLEET, tokens)
        speedup = p99_ratio = None
        if one and fleet and one["steps_per_s"] and one["p50_ms"] and fleet["p99_ms"]:
            speedup = round(fleet["steps_per_s"] / one["steps_per_s"], 2)
            p99_ratio = round(fleet["p99_ms"] / one["p50_ms"], 2)
        targets.append(
            Target(
                f"{kind} steps/s, {FLEET} robots over 1",
                speedup,
                f">= {MIN_FLEET_SPEEDUP}x",
                None if speedup is None else speedup >= MIN_FLEET_SPEEDUP,
            )
        )
        targets.append(
            Target(
                f"{kind} p99 of {FLEET} robots over the p50 of 1",
                p99_ratio,
                f"< {MAX_P99_OVER_P50}x",
                None if p99_ratio is None else p99_ratio < MAX_P99_OVER_P50,
            )
        )
    errors = sum(r["errors"] for r in records)
    targets.append(Target("request errors, every configuration", float(errors), "0", errors == 0))
    return targets


def _fmt(value: float | None, digits: int = 1) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def markdown_table(records: list[dict]) -> str:
    """One row per record: latency, throughput, overhead, stages, batching, CPU, RSS, errors."""
    head = (
        "| tokens | transport | robots | steps | p50 ms | p95 ms | p99 ms | steps/s "
        "| overhead p50 ms | outside model p50 ms | wire p50 ms "
        "| queue / encode / map / policy p50 ms | batch "
        "| CPU cores (server / client) | peak RSS MiB | errors |"
    )
    lines = [head, "|" + "---|" * 16]
    for r in records:
        st = r.get("stages_p50_ms") or {}
        stages = " / ".join(_fmt(st.get(k)) for k in STAGE_COLUMNS)
        tokens = f"{r['tokens']}" + ("" if r.get("trained") is not False else " (untrained)")
        cpu = f"{_fmt(r.get('server_cpu_cores'), 2)} / {_fmt(r.get('client_cpu_cores'), 2)}"
        lines.append(
            f"| {tokens} | {r['transport']} | {r['robots']} | {r['steps']} "
            f"| {_fmt(r['p50_ms'])} | {_fmt(r['p95_ms'])} | {_fmt(r['p99_ms'])} "
            f"| {_fmt(r['steps_per_s'])} | {_fmt(r.get('overhead_p50_ms'), 2)} "
            f"| {_fmt(r.get('outside_model_p50_ms'), 2)} | {_fmt(r.get('wire_p50_ms'), 2)} "
            f"| {stages} | {_fmt(r.get('mean_batch'))} "
            f"| {cpu} | {_fmt(r.get('server_peak_rss_mb'), 0)} | {r['errors']} |"
        )
    return "\n".join(lines)


def targets_table(targets: list[Target]) -> str:
    """The targets as a markdown table (met / NOT met / not measured)."""
    lines = ["| target | measured | limit | status |", "|---|---|---|---|"]
    for t in targets:
        if t.met is None:
            status = "not measured" if t.value is None else "no verdict: below the floor (noise)"
        else:
            status = "met" if t.met else "NOT met"
        lines.append(f"| {t.name} | {_fmt(t.value, 2)} | {t.limit} | {status} |")
    return "\n".join(lines)


def floors_table(floors: list[dict], records: list[dict], tokens: int = DEFAULT_TOKENS) -> str:
    """The bare transports against what our server adds to one robot's step (per transport)."""
    lines = [
        "| transport | payload B | bare round trip p50 ms (back to back) "
        "| bare, after a step-long pause (ms) | ours: outside the model p50 ms "
        "| ours over the bare floor ms |",
        "|---|---|---|---|---|---|",
    ]
    for f in floors:
        r = _find(records, f["transport"], 1, tokens)
        ours = r.get("outside_model_p50_ms") if r else None
        extra = None if ours is None else round(ours - f["p50_ms"], 2)
        lines.append(
            f"| {f['transport']} | {f['payload_bytes']} | {_fmt(f['back_to_back_p50_ms'], 2)} "
            f"| {_fmt(f['p50_ms'], 2)} ({f['pause_ms']:.0f} ms pause) | {_fmt(ours, 2)} "
            f"| {_fmt(extra, 2)} |"
        )
    return "\n".join(lines)


def markdown_report(
    records: list[dict], targets: list[Target], notes: list[str], floors: Sequence[dict] = ()
) -> str:
    """bench.md: the results table, the targets, the bare-transport floor and the notes."""
    parts = ["## Serving benchmark results", "", markdown_table(records), ""]
    parts += ["### Targets (default model, 36 tokens)", "", targets_table(targets), ""]
    if floors:
        parts += ["### The bare transports (the floor under the overhead)", ""]
        parts += [floors_table(floors, records), ""]
    if notes:
        parts += ["### Notes", "", *[f"- {n}" for n in notes], ""]
    return "\n".join(parts)


def _minor_label(value: float, _pos: int) -> str:
    """Label the 2x and 5x minor ticks of a log axis (20, 50, 200, ...), leave the rest."""
    return f"{value:g}" if f"{value:g}"[0] in "25" else ""


def plot_latency(records: list[dict], path: Path) -> Path:
    """bench.png: p50 (line) to p99 (band) latency, and steps/s, against robots per budget."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import FuncFormatter

    budgets = sorted({r["tokens"] for r in records})
    fig, axes = plt.subplots(2, len(budgets), figsize=(4.2 * len(budgets), 6.4), squeeze=False)
    for col, tokens in enumerate(budgets):
        top, bottom = axes[0][col], axes[1][col]
        for kind in ("in-process", "http", "zenoh"):
            rows = sorted(
                (r for r in records if r["tokens"] == tokens and r["transport"] == kind),
                key=lambda r: r["robots"],
            )
            rows = [r for r in rows if r["p50_ms"] is not None]
            if not rows:
                continue
            x = [r["robots"] for r in rows]
            (line,) = top.plot(x, [r["p50_ms"] for r in rows], marker="o", label=kind)
            top.fill_between(
                x,
                [r["p50_ms"] for r in rows],
                [r["p99_ms"] for r in rows],
                color=line.get_color(),
                alpha=0.15,
            )
            bottom.plot(x, [r["steps_per_s"] for r in rows], marker="o", label=kind)
        counts = sorted({r["robots"] for r in records if r["tokens"] == tokens})
        for ax in (top, bottom):
            ax.set_xscale("log", base=2)
            ax.set_xticks(counts, [str(c) for c in counts])
            ax.minorticks_off()
            ax.set_xlabel("robots")
            ax.grid(True, alpha=0.3)
        top.set_yscale("log")
        top.yaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
        top.yaxis.set_minor_formatter(FuncFormatter(_minor_label))
        top.set_title(f"{tokens} BEV tokens")
        top.set_ylabel("step latency ms (p50; band to p99)")
        bottom.set_ylabel("steps/s")
        top.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def bench_json(
    records: list[dict],
    targets: list[Target],
    notes: list[str],
    settings: dict,
    floors: Sequence[dict] = (),
) -> dict:
    """The bench.json document: `records` first (the documented schema), then the context."""
    return {
        "records": records,
        "targets": [t.as_dict() for t in targets],
        "floors": list(floors),
        "notes": notes,
        "settings": settings,
        "schema_version": SCHEMA_VERSION,
    }


def write_outputs(
    out_dir: Path,
    records: list[dict],
    targets: list[Target],
    notes: list[str],
    settings: dict,
    with_json: bool,
    floors: Sequence[dict] = (),
) -> list[Path]:
    """bench.md and bench.png (and bench.json when asked) in `out_dir`; the paths written."""
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    md = out_dir / "bench.md"
    md.write_text(markdown_report(records, targets, notes, floors))
    written.append(md)
    if with_json:
        path = out_dir / "bench.json"
        doc = bench_json(records, targets, notes, settings, floors)
        path.write_text(json.dumps(doc, indent=2) + "\n")
        written.append(path)
    if any(r["p50_ms"] is not None for r in records):
        written.append(plot_latency(records, out_dir / "bench.png"))
    return written
