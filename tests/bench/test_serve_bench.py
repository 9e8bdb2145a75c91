"""`mapdream-bench serve`: its options, failure paths, files and the running-server mode.

Figures are never asserted (they are noisy and belong to the bench's printout); only that
the run happens, is bounded, writes the documented files and counts what it should. A tiny
checkpoint keeps the end-to-end runs to a few seconds.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from mapdream.model.mapdream_model import MapDreamModel, build_model
from mapdream_bench import report
from mapdream_bench.cli import main
from mapdream_bench.proc_stats import UsageMeter, cpu_seconds, peak_rss_mb
from mapdream_bench.serve_bench import add_overheads, untrained_checkpoint
from mapdream_bench.server_proc import ServerProcess, ServerStartError, free_port
from tests.client.conftest import serving
from tests.tiny_models import tiny_config

REQUIRED = ("transport", "robots", "tokens", "p50_ms", "p95_ms", "p99_ms", "steps_per_s", "errors")
SMALL = [
    "--steps",
    "3",
    "--warmup",
    "1",
    "--max-seconds",
    "5",
    "--threads",
    "1",
    "--floor-rounds",
    "3",
]


@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory, tokenizer) -> Path:
    """A tiny 36-token checkpoint (32 px frames): the model the runs serve."""
    model = build_model(tiny_config(tokenizer.vocab_size), tokenizer, seed=0).eval()
    return model.save(tmp_path_factory.mktemp("ckpt") / "tiny", "tiny-v1", "bench-test")


def _serve(argv: list[str]) -> int:
    return main(["serve", *argv])


def test_help_explains_every_option(capsys):
    with pytest.raises(SystemExit) as exit_info:
        _serve(["--help"])
    assert exit_info.value.code == 0
    text = capsys.readouterr().out
    for option in (
        "--json", "--out-dir", "--tokens", "--robots", "--transports", "--checkpoint",
        "--steps", "--warmup", "--max-seconds", "--timeout", "--threads", "--frame-px",
        "--image-format", "--return-bev", "--server-arg", "--start-timeout", "--server",
        "--zenoh", "--server-pid", "--allow-remote", "--runtime",
    ):  # fmt: skip
        assert option in text, option
    assert "default" in text and "loopback" in text


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--tokens", "37"], "tokens"),
        (["--tokens", "a,b"], "comma-separated integers"),
        (["--robots", "0"], "robots"),
        (["--transports", "grpc"], "transports"),
        (["--steps", "0"], "steps"),
        (["--server", "http://10.1.2.3:8000", "--transports", "http"], "loopback"),
        (["--server", "http://127.0.0.1:8000"], "needs --zenoh"),
        (["--zenoh", "tcp/127.0.0.1:7447", "--transports", "http"], "needs --server"),
        (["--runtime", "onnx"], "invalid choice"),
    ],
)
def test_bad_options_exit_2_with_a_reason(argv, message, capsys):
    with pytest.raises(SystemExit) as exit_info:
        _serve(argv)
    assert exit_info.value.code == 2
    assert message in capsys.readouterr().err


def test_a_server_that_is_down_is_one_line_and_status_1(capsys):
    url = f"http://127.0.0.1:{free_port()}"
    assert _serve(["--server", url, "--transports", "http", "--robots", "1", *SMALL]) == 1
    err = capsys.readouterr().err
    assert "error" in err and "cannot reach" in err


def test_a_full_run_writes_json_markdown_and_plot_here(tiny_checkpoint, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # bench.json goes to the working directory by default
    argv = ["--json", "--checkpoint", str(tiny_checkpoint), "--tokens", "36", "--robots", "1,2"]
    assert _serve([*argv, "--frame-px", "32", *SMALL]) == 0
    doc = json.loads((tmp_path / "bench.json").read_text())
    records = doc["records"]
    assert {(r["transport"], r["robots"]) for r in records} == {
        (t, n) for t in ("in-process", "http", "zenoh") for n in (1, 2)
    }
    for r in records:
        assert all(key in r for key in REQUIRED), r
        assert r["tokens"] == 36 and r["errors"] == 0 and r["steps"] >= 1
        assert r["p50_ms"] <= r["p95_ms"] <= r["p99_ms"]
        assert r["server_peak_rss_mb"] > 0 and r["server_cpu_cores"] is not None
        if r["transport"] != "in-process":
            assert r["overhead_p50_ms"] is not None and r["mean_batch"] >= 1
            assert r["wire_p50_ms"] is not None and r["outside_model_p50_ms"] is not None
            assert {"decode_ms", "queue_ms", "map_ms", "total_ms"} <= set(r["stages_p50_ms"])
    assert {t["target"] for t in doc["targets"]} and doc["settings"]["frame_px"] == 32
    assert [f["transport"] for f in doc["floors"]] == ["http", "zenoh"]
    assert "| 36 | http | 2 |" in (tmp_path / "bench.md").read_text()
    assert (tmp_path / "bench.png").read_bytes().startswith(b"\x89PNG")


def test_the_runtime_reaches_the_floor_and_the_started_server(tiny_checkpoint, tmp_path):
    argv = ["--json", "--checkpoint", str(tiny_checkpoint), "--tokens", "36", "--robots", "1"]
    argv += ["--transports", "in-process,http", "--runtime", "ort", "--out-dir", str(tmp_path)]
    assert _serve([*argv, "--frame-px", "32", *SMALL]) == 0
    doc = json.loads((tmp_path / "bench.json").read_text())
    assert doc["settings"]["runtime"] == "ort"
    assert [r["errors"] for r in doc["records"]] == [0, 0]


def test_a_running_server_is_driven_over_both_transports(tiny_checkpoint, tmp_path):
    with serving(tiny_checkpoint) as live:
        argv = ["--server", live.url, "--zenoh", live.zenoh_endpoint, "--transports", "http,zenoh"]
        assert _serve([*argv, "--robots", "2", "--out-dir", str(tmp_path), "--json", *SMALL]) == 0
    doc = json.loads((tmp_path / "bench.json").read_text())
    assert [(r["transport"], r["robots"]) for r in doc["records"]] == [("http", 2), ("zenoh", 2)]
    for r in doc["records"]:
        assert r["errors"] == 0 and r["model_version"] == "tiny-v1"
        assert r["overhead_p50_ms"] is None  # no in-process floor was run
        assert r["server_cpu_cores"] is None  # no --server-pid
    assert any("running server" in n for n in doc["notes"])


def test_more_tokens_get_an_untrained_model_of_the_same_architecture(tokenizer, tmp_path):
    base = build_model(tiny_config(tokenizer.vocab_size), tokenizer, seed=0)
    path = untrained_checkpoint(base, 144, tmp_path)
    bigger = MapDreamModel.load(path)
    assert bigger.config.bev.n_tokens == 144 and bigger.version == "untrained-bev192"
    assert bigger.config.frame == base.config.frame and bigger.config.policy.d_model == 32


def test_a_server_that_cannot_start_is_reported_with_its_log(tiny_checkpoint, tmp_path):
    server = ServerProcess(tiny_checkpoint, tmp_path / "log", extra_args=["--max-batch", "0"])
    with pytest.raises(ServerStartError, match="exited with status 2") as err:
        server.__enter__()  # what `with ServerProcess(...)` does first
    assert "max_batch" in str(err.value)  # the server's own message, from its log


def test_a_refused_checkpoint_fails_fast(tmp_path):
    server = ServerProcess(tmp_path / "missing", tmp_path / "log", start_timeout_s=120)
    with pytest.raises(ServerStartError, match="refused its checkpoint"):
        server.__enter__()
    assert server.process.poll() is not None  # stopped, not left running


def _record(
    transport: str, robots: int, p50: float, p99: float, rate: float, errors=0, outside=None
):
    return {
        "transport": transport, "robots": robots, "tokens": 36, "p50_ms": p50,
        "p95_ms": p99, "p99_ms": p99, "steps_per_s": rate, "errors": errors, "steps": 10,
        "outside_model_p50_ms": outside,
    }  # fmt: skip


def test_targets_are_evaluated_on_the_figures_not_asserted():
    records = [
        _record("in-process", 1, 40.0, 45.0, 25.0),
        _record("http", 1, 36.5, 50.0, 23.0, outside=2.5),  # a faster minute than the floor's
        _record("http", 16, 150.0, 170.0, 80.0, outside=20.0),
        _record("zenoh", 1, 41.5, 44.0, 24.0, errors=1, outside=1.5),
    ]
    add_overheads(records)
    assert records[1]["overhead_p50_ms"] == -3.5 and records[0]["overhead_p50_ms"] is None
    targets = {t.name: t for t in report.evaluate_targets(records)}
    # the overhead is read per step (latency minus the step's own model time), not p50 - p50
    assert targets["http overhead over the in-process step, p50, 1 robot"].value == 2.5
    assert targets["http overhead over the in-process step, p50, 1 robot"].met is True
    assert targets["zenoh overhead over the in-process step, p50, 1 robot"].met is False
    assert targets["http steps/s, 16 robots over 1"].value == round(80 / 23, 2)
    assert targets["http p99 of 16 robots over the p50 of 1"].met is True  # 170 / 36.5
    assert targets["zenoh steps/s, 16 robots over 1"].met is None  # not measured
    assert targets["request errors, every configuration"].met is False
    table = report.markdown_table(records)
    assert "| 36 | zenoh | 1 |" in table and "| - |" in table  # missing figures as "-"
    records[1]["outside_model_p50_ms"] = -1.0  # server and robot clocks disagree: no verdict
    (http,) = [t for t in report.evaluate_targets(records) if t.name.startswith("http overhead")]
    assert http.value == -1.0 and http.met is None
    assert "no verdict" in report.targets_table([http])


def test_the_bare_transport_floor_is_reported_under_the_overhead():
    records = [_record("zenoh", 1, 40.0, 44.0, 24.0, outside=2.5)]
    floors = [
        {"transport": "zenoh", "pause_ms": 30.0, "payload_bytes": 3500, "rounds": 40,
         "p50_ms": 1.0, "back_to_back_p50_ms": 0.35},
    ]  # fmt: skip
    table = report.floors_table(floors, records)
    assert "| zenoh | 3500 | 0.35 | 1.00 (30 ms pause) | 2.50 | 1.50 |" in table
    doc = report.bench_json(records, [], [], {}, floors)
    assert doc["floors"] == floors and next(iter(doc)) == "records"


def test_the_bare_transports_answer_back_to_back_and_after_a_pause():
    from mapdream_bench.transport_floor import measure_floors

    floors = measure_floors(pause_ms=5.0, payload_bytes=2000, rounds=3)
    assert [f["transport"] for f in floors] == ["http", "zenoh"]
    for f in floors:
        assert f["p50_ms"] > 0 and f["back_to_back_p50_ms"] > 0 and f["payload_bytes"] == 2000


def test_cpu_and_peak_rss_come_from_proc():
    assert cpu_seconds() > 0 and cpu_seconds(os.getpid()) > 0
    assert peak_rss_mb() > 1 and peak_rss_mb(os.getpid()) > 1
    meter = UsageMeter(os.getpid())
    meter.start()
    sum(i * i for i in range(200_000))
    usage = meter.stop()
    assert usage.wall_s > 0 and usage.cpu_s >= 0 and usage.peak_rss_mb > 1
    with pytest.raises(OSError):
        cpu_seconds(2**22 + 12345)  # no such process
