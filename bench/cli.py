"""`mapdream-bench`: benchmark scripts that print their figures (JSON with --json).

sim: simulator steps/s and BEV maps/s on one core; model: the step's latency, throughput,
FLOPs and token budgets; profile: where the step's time goes, by kind of operator; serve:
step latency and throughput of the server over HTTP and Zenoh with 1..N simulated robots,
against the in-process floor (docs/bench.md).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from mapdream.runtime import CHOICES, DEFAULT_RUNTIME, RUNTIMES  # light: no torch, no ORT


def _pin_one_core() -> int:
    """Run on one core: the CPU affinity, and one thread for Mesa's llvmpipe and BLAS."""
    for var in ("LP_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = "1"
    cpu = min(os.sched_getaffinity(0))
    os.sched_setaffinity(0, {cpu})
    return cpu


def _model_arguments(p: argparse.ArgumentParser, steps: int, what: str) -> None:
    """The options of the benches that time the model's step (model, profile)."""
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument(
        "--checkpoint", type=Path, help="checkpoint directory (default: untrained model)"
    )
    p.add_argument("--steps", type=int, default=steps, help=f"{what} (default {steps})")
    p.add_argument("--threads", type=int, default=2, help="torch intra-op threads (default 2)")


def _runtime_list(text: str) -> tuple[str, ...]:
    names = tuple(part.strip() for part in text.split(",") if part.strip())
    if names in ((), ("none",)):
        return ()
    bad = [n for n in names if n not in RUNTIMES]
    if bad:
        raise argparse.ArgumentTypeError(f"{bad}: expected some of {', '.join(RUNTIMES)}")
    return names


def main(argv: list[str] | None = None) -> int:
    """Entry point of `mapdream-bench`."""
    parser = argparse.ArgumentParser(prog="mapdream-bench", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    sim = sub.add_parser("sim", help="simulator steps/s and BEV maps/s on one core")
    sim.add_argument("--json", action="store_true", help="print one JSON object")
    sim.add_argument("--steps", type=int, default=600, help="env steps per run (default 600)")
    sim.add_argument("--runs", type=int, default=3, help="runs; medians are reported (default 3)")
    sim.add_argument("--rgb", type=int, default=128, help="RGB frame size in px (default 128)")
    sim.add_argument("--bev", type=int, default=96, help="BEV size in px (default 96)")
    mdl = sub.add_parser(
        "model",
        help="step latency, throughput, FLOPs, token budgets and runtimes (about 6 min)",
        description="The step's latency, throughput, FLOPs and token budgets, and the whole "
        "step on each runtime side by side (the `runtimes` block). Takes about 4.5 minutes "
        "on a 2-core CPU at the defaults (--steps 30 --threads 2), plus about 1.3 min for "
        "the runtimes block (--runtimes none: without it; --baseline adds about 3 min): it "
        "prints its estimate at the start, then one line per phase with the time elapsed "
        "and left, on stderr (stdout keeps the figures).",
    )
    _model_arguments(mdl, steps=30, what="timed steps at batch 1")
    mdl.add_argument(
        "--baseline",
        type=Path,
        help="another checkpoint: also time its batch-1 step, in alternating rounds of the"
        " same run, and report the ratio (vs_baseline)",
    )
    mdl.add_argument(
        "--runtime",
        choices=CHOICES,
        default=DEFAULT_RUNTIME,
        help="where the main figures' steps decode their tokens: eager torch or ONNX Runtime "
        "(ort, at --threads intra-op threads; the runtime extra); auto: ort where it applies "
        f"(the compact model on the CPU, --threads 1), else torch (default {DEFAULT_RUNTIME})",
    )
    mdl.add_argument(
        "--runtimes",
        type=_runtime_list,
        default=RUNTIMES,
        help="runtimes compared side by side in the JSON's `runtimes` block, whole step at "
        "batch 1, 8 and 16, interleaved step by step (about 1.3 min more); 'none': no block "
        f"(default {','.join(RUNTIMES)}; one missing its extra is skipped and said)",
    )
    prof = sub.add_parser(
        "profile",
        help="where the step's time goes: operators per step by kind, per batch size",
        description="Per batch size: the step's p50 and stages, then a few steps under "
        "torch.profiler with their ATen operators grouped by kind (calls per step, share of "
        "the operators' own time) and the dispatch floor (operators x the cost of a trivial "
        "one). About 1 minute at the defaults on a 2-core CPU.",
    )
    _model_arguments(prof, steps=12, what="timed steps per batch")
    prof.add_argument(
        "--batches", default="1,8,16", help="batch sizes, comma-separated (default 1,8,16)"
    )
    from mapdream_bench.serve_cli import add_serve_parser, run_serve

    add_serve_parser(sub)
    args = parser.parse_args(argv)
    if args.command == "serve":
        return run_serve(args, parser)
    if args.command == "profile":
        try:
            batches = [int(b) for b in args.batches.split(",") if b.strip()]
        except ValueError:
            parser.error(f"--batches: expected sizes like 1,8,16, got {args.batches!r}")
        if not batches or min(batches) < 1 or args.steps < 3 or args.threads < 1:
            parser.error("--batches must be >= 1, --steps >= 3 and --threads >= 1")
        from mapdream_bench.profile_bench import run_profile_bench

        result = run_profile_bench(args.checkpoint, batches, args.steps, args.threads)
        print(json.dumps(result) if args.json else json.dumps(result, indent=2))
        return 0
    if args.command == "model":
        if args.steps < 5 or args.threads < 1:
            parser.error("--steps must be >= 5 and --threads >= 1")
        from mapdream_bench.model_bench import run_model_bench

        try:
            result = run_model_bench(
                args.checkpoint, args.steps, args.threads, args.baseline,
                runtime=args.runtime, runtimes=args.runtimes,
            )  # fmt: skip
        except (ValueError, ImportError) as err:  # ort on a Janus model, or without its extra
            print(f"mapdream-bench model: error: {err}", file=sys.stderr)
            return 2
    else:
        if args.steps < 1 or args.runs < 1:
            parser.error("--steps and --runs must be positive")
        cpu = _pin_one_core()
        from mapdream_bench.sim_bench import run_sim_bench  # after pinning: GL reads LP_NUM_THREADS

        result = run_sim_bench(args.steps, args.runs, args.rgb, args.bev)
        result["cpu"] = f"1 core (cpu {cpu})"
    if args.json:
        print(json.dumps(result))
    else:
        for key, value in result.items():
            print(f"{key:>18}: {value}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
