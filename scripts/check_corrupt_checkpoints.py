"""Issue 18's corrupt-checkpoint check, against a live `mapdream-server` on the shipped model.

Every variant of tests/server/corrupt.py (truncated weights, safetensors headers that lie,
links out of the checkpoint, NaN/Inf weights, a warm-up that overflows, ...) is announced
over one keep-alive HTTP connection (each followed by a step on the same connection) and
over Zenoh. Prints each answer with the refusal's time and the server's resident memory
after it (issue 39: a config that lies about d_model must be refused in < 1 s, RSS + < 50
MB), the refusals, the connection resets and the Zenoh results.

    .venv/bin/python scripts/check_corrupt_checkpoints.py [--checkpoint DIR]
"""

from __future__ import annotations

import argparse
import base64
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import httpx
import numpy as np
import zenoh

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from mapdream_client import mapdream_pb2 as pb
from mapdream_server import zenoh_keys as keys
from tests.server.corrupt import VARIANTS, corrupt_copy

TOKEN = "check-token"
HTTP_PORT, ZENOH_ENDPOINT = 18200, "tcp/127.0.0.1:17600"


def serve(checkpoint: Path, log: Path) -> subprocess.Popen:
    argv = [sys.executable, "-m", "mapdream_server.cli", "--checkpoint-dir", str(checkpoint)]
    argv += ["--port", str(HTTP_PORT), "--zenoh-listen", ZENOH_ENDPOINT, "--log-level", "warning"]
    env = os.environ | {"MAPDREAM_ADMIN_TOKEN": TOKEN}
    server = subprocess.Popen(argv, env=env, stdout=log.open("w"), stderr=subprocess.STDOUT)
    for _ in range(600):
        try:
            if httpx.get(f"http://127.0.0.1:{HTTP_PORT}/readyz").status_code == 200:
                return server
        except httpx.HTTPError:
            pass
        time.sleep(0.2)
    server.kill()
    raise SystemExit(f"the server did not get ready; see {log}")


def rss_mb(pid: int) -> float:
    """A process's resident memory now, MB (Linux /proc)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def over_http(bad: dict[str, Path], pid: int) -> None:
    frame = np.full((128, 128, 3), 100, np.uint8)
    image = base64.b64encode(cv2.imencode(".png", frame)[1].tobytes()).decode()
    transport, resets, refused, served = httpx.HTTPTransport(), 0, 0, 0
    auth = {"authorization": f"Bearer {TOKEN}"}
    with httpx.Client(
        base_url=f"http://127.0.0.1:{HTTP_PORT}", transport=transport, timeout=60
    ) as c:
        rss0 = rss_mb(pid)
        print(f"  server RSS before: {rss0:.0f} MB")
        for variant, path in bad.items():
            try:
                t0 = time.perf_counter()
                load = c.post("/v1/admin/checkpoint", json={"path": str(path)}, headers=auth)
                load_s = time.perf_counter() - t0
                step = c.post("/step", json={
                    "session_id": f"check-{variant}", "instruction": "walk forward and stop",
                    "frames": [{"image": image, "sequence": 0}],
                })  # fmt: skip
            except httpx.TransportError as err:
                resets += 1
                print(f"  {variant:28s} connection error: {err}")
                continue
            code = load.json().get("code", "")
            refused += (load.status_code, code) == (422, "bad_checkpoint")
            served += step.status_code == 200
            print(f"  {variant:28s} load {load.status_code} {code:15s} in {load_s:6.3f} s, "
                  f"RSS {rss_mb(pid) - rss0:+6.1f} MB; next step {step.status_code} on "
                  f"{step.json().get('model_version')}")  # fmt: skip
        connections = len(transport._pool.connections)
    print(
        f"HTTP: {refused} of {len(bad)} refused with 422 bad_checkpoint; the next step "
        f"answered {served} times; {resets} connection resets; {connections} connection(s) used"
    )


def over_zenoh(bad: dict[str, Path]) -> None:
    config = zenoh.Config()
    config.insert_json5("mode", '"peer"')
    config.insert_json5("connect/endpoints", f'["{ZENOH_ENDPOINT}"]')
    config.insert_json5("scouting/multicast/enabled", "false")
    results: list[pb.CheckpointResult] = []
    with zenoh.open(config) as z:
        z.declare_subscriber(
            keys.ADMIN_CHECKPOINT_RESULT,
            lambda s: results.append(pb.CheckpointResult.FromString(s.payload.to_bytes())),
        )
        publisher = z.declare_publisher(keys.ADMIN_CHECKPOINT)
        for _ in range(100):
            if publisher.matching_status.matching:
                break
            time.sleep(0.1)
        for path in bad.values():
            publisher.put(
                pb.CheckpointAnnouncement(path=str(path), token=TOKEN).SerializeToString()
            )
        for _ in range(1200):
            if len(results) >= len(bad):
                break
            time.sleep(0.1)
    statuses = sorted({(r.error.status, r.error.code) for r in results})
    print(f"Zenoh: {len(results)} results for {len(bad)} announcements, statuses {statuses}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", type=Path, default=Path("mapdream/checkpoints/default"))
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        bad = {v: corrupt_copy(args.checkpoint, Path(tmp) / v, v) for v in sorted(VARIANTS)}
        server = serve(args.checkpoint, Path(tmp) / "server.log")
        try:
            over_http(bad, server.pid)
            over_zenoh(bad)
        finally:
            server.terminate()
            server.wait(30)


if __name__ == "__main__":
    main()
