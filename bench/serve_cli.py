"""The `serve` subcommand of `mapdream-bench`: its options, and the run that writes the files.

Kept apart from serve_bench.py so that `mapdream-bench --help` imports neither torch nor the
simulator. Exit status: 0 when the run finished (whether or not the targets are met: they
are printed), 1 when it could not run (server down, no GL, a server that does not start),
2 for bad options.
"""

from __future__ import annotations

import argparse
import ipaddress
import sys
from pathlib import Path
from urllib.parse import urlsplit

from mapdream.runtime import CHOICES, DEFAULT_RUNTIME  # light: no torch, no ORT

EPILOG = """examples:
  mapdream-bench serve --json                        # everything (~8 min), bench.json/md/png
  mapdream-bench serve --tokens 36 --robots 1,16     # the default model, 1 and 16 robots
  mapdream-bench serve --transports in-process,zenoh --steps 20 --max-seconds 5
  mapdream-bench serve --server http://127.0.0.1:8000 --zenoh tcp/127.0.0.1:7447 \\
      --server-pid $(pgrep -f mapdream-server)       # a server that is already running
  mapdream-bench serve --server-arg=--batch-window-ms=15  # tune the servers it starts
"""


def _int_list(text: str) -> tuple[int, ...]:
    try:
        values = tuple(int(part) for part in text.split(",") if part.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected comma-separated integers") from None
    if not values:
        raise argparse.ArgumentTypeError("expected at least one value")
    return values


def _name_list(text: str) -> tuple[str, ...]:
    return tuple(part.strip() for part in text.split(",") if part.strip())


def add_serve_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """The `serve` subcommand and every option it takes (the text of its --help)."""
    p = sub.add_parser(
        "serve",
        help="server step latency over HTTP and Zenoh, 1..N robots, vs in-process",
        description=(
            "Drive mapdream-server with N simulated robots (closed loop, real simulator "
            "frames) over HTTP and Zenoh, and run the same steps in-process as the floor; "
            "per token budget, transport and robot count report p50/p95/p99 step latency, "
            "steps/s, the server's stage breakdown, the overhead over in-process, CPU and "
            "peak RSS. Starts one server per token budget on 127.0.0.1 (free ports) unless "
            "--server/--zenoh name a running one. Writes bench.md and bench.png (and "
            "bench.json with --json) to --out-dir and prints the table and the targets."
        ),
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--json", action="store_true", help="also write bench.json (docs/bench.md)")
    p.add_argument(
        "--out-dir",
        type=Path,
        default=Path("."),
        metavar="DIR",
        help="where the files go (default: the working directory)",
    )
    what = p.add_argument_group("what to measure")
    what.add_argument(
        "--tokens",
        type=_int_list,
        default=(36, 144, 576),
        help="BEV token budgets, comma-separated (default 36,144,576; 144 and 576 run "
        "untrained models of the default architecture: no trained one exists)",
    )
    what.add_argument(
        "--robots",
        type=_int_list,
        default=(1, 4, 16),
        help="concurrent robot counts, comma-separated (default 1,4,16)",
    )
    what.add_argument(
        "--transports",
        type=_name_list,
        default=("in-process", "http", "zenoh"),
        help="comma-separated: in-process (the floor), http, zenoh (default: all three)",
    )
    what.add_argument(
        "--checkpoint",
        type=Path,
        metavar="DIR",
        help="the 36-token model (default: the shipped mapdream/checkpoints/default)",
    )
    bounds = p.add_argument_group("bounds (per configuration)")
    bounds.add_argument(
        "--steps", type=int, default=40, help="timed steps per robot at most (default 40)"
    )
    bounds.add_argument(
        "--warmup", type=int, default=3, help="untimed steps per robot first (default 3)"
    )
    bounds.add_argument(
        "--max-seconds",
        type=float,
        default=20.0,
        help="the timed window at most, seconds; robots finish the step in flight (default 20)",
    )
    bounds.add_argument(
        "--timeout", type=float, default=30.0, help="seconds to wait for one answer (default 30)"
    )
    bounds.add_argument(
        "--floor-rounds",
        type=int,
        default=40,
        help="round trips of the bare transports (a trivial FastAPI route and Zenoh queryable "
        "in a child process), back to back and paused like a robot; 0: skip (default 40)",
    )
    robot = p.add_argument_group("robots and server")
    robot.add_argument(
        "--threads",
        type=int,
        default=2,
        help="torch intra-op threads, in-process and in the started servers (default 2)",
    )
    robot.add_argument(
        "--frame-px", type=int, help="rendered frame side in px (default: the model's, 96)"
    )
    robot.add_argument(
        "--image-format",
        choices=("jpeg", "png"),
        default="jpeg",
        help="how robots encode frames (default jpeg, quality 90)",
    )
    robot.add_argument(
        "--return-bev",
        action="store_true",
        help="robots ask for the BEV map each step (default: actions only)",
    )
    robot.add_argument(
        "--runtime",
        choices=CHOICES,
        default=DEFAULT_RUNTIME,
        help="where the model decodes its tokens, in-process and in the started servers "
        "(their --runtime): eager torch, ONNX Runtime (ort; the runtime extra), or auto: ort "
        f"where it applies (the compact model on the CPU, --threads 1), else torch (default "
        f"{DEFAULT_RUNTIME})",
    )
    robot.add_argument(
        "--server-arg",
        action="append",
        default=[],
        metavar="ARG",
        help="an extra mapdream-server option for the servers the bench starts, e.g. "
        "--server-arg=--batch-window-ms=15 (repeatable)",
    )
    robot.add_argument(
        "--start-timeout",
        type=float,
        default=180.0,
        help="seconds to wait for a started server's /readyz (default 180)",
    )
    running = p.add_argument_group("a running server (instead of starting one)")
    running.add_argument("--server", metavar="URL", help="its HTTP URL, e.g. http://127.0.0.1:8000")
    running.add_argument(
        "--zenoh",
        metavar="ENDPOINT",
        action="append",
        default=[],
        help="its Zenoh endpoint, e.g. tcp/127.0.0.1:7447 (repeatable)",
    )
    running.add_argument(
        "--server-pid",
        type=int,
        metavar="PID",
        help="its process id, to read its CPU and peak RSS (/proc)",
    )
    running.add_argument(
        "--allow-remote",
        action="store_true",
        help="allow a --server / --zenoh that is not on loopback (default: loopback only)",
    )
    return p


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def _hosts(args: argparse.Namespace) -> list[str]:
    hosts = [urlsplit(args.server).hostname or ""] if args.server else []
    for endpoint in args.zenoh:
        address = endpoint.partition("/")[2]
        hosts.append(address.rsplit(":", 1)[0])
    return hosts


def run_serve(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    """Run `mapdream-bench serve` with parsed `args`; the exit status."""
    if not args.allow_remote and not all(_is_loopback(h) for h in _hosts(args)):
        parser.error("--server/--zenoh must be on loopback (127.0.0.1) unless --allow-remote")
    from mapdream_bench.serve_bench import ServeBenchConfig

    try:
        cfg = ServeBenchConfig(
            tokens=args.tokens,
            robots=args.robots,
            transports=args.transports,
            steps=args.steps,
            warmup=args.warmup,
            max_seconds=args.max_seconds,
            threads=args.threads,
            frame_px=args.frame_px,
            image_format=args.image_format,
            return_bev=args.return_bev,
            checkpoint=args.checkpoint,
            server_url=args.server,
            zenoh_endpoints=tuple(args.zenoh),
            server_pid=args.server_pid,
            server_args=tuple(args.server_arg),
            timeout_s=args.timeout,
            start_timeout_s=args.start_timeout,
            floor_rounds=args.floor_rounds,
            runtime=args.runtime,
        )
    except (ValueError, ImportError) as err:  # ImportError: ort without the runtime extra
        parser.error(str(err))
    return _run(cfg, args.out_dir, args.json)


def _run(cfg, out_dir: Path, with_json: bool) -> int:
    from mapdream_bench import report
    from mapdream_bench.serve_bench import run_serve_bench
    from mapdream_bench.server_proc import ServerStartError
    from mapdream_client import MapDreamClientError

    try:
        run = run_serve_bench(cfg)
    except (
        MapDreamClientError,
        ServerStartError,
        OSError,
        RuntimeError,
        ValueError,
        ImportError,
    ) as err:
        print(f"mapdream-bench serve: error: {err}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("mapdream-bench serve: interrupted (servers stopped)", file=sys.stderr)
        return 130
    targets = report.evaluate_targets(run.records)
    written = report.write_outputs(
        out_dir, run.records, targets, run.notes, run.settings, with_json, run.floors
    )
    print(report.markdown_report(run.records, targets, run.notes, run.floors))
    print("wrote " + ", ".join(str(p) for p in written), file=sys.stderr)
    return 0
