"""`mapdream-client`: --help, a folder run against the loopback server, one-line errors."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import cv2
import pytest

from mapdream_client.cli import build_parser, main
from tests.client.conftest import INSTRUCTION, frames, free_port


def test_help_explains_every_option(capsys):
    with pytest.raises(SystemExit) as done:
        main(["--help"])
    assert done.value.code == 0
    text = capsys.readouterr().out
    for action in build_parser()._actions:
        for flag in action.option_strings:
            assert flag in text
        if action.option_strings and action.dest != "help":
            assert action.help, f"{action.option_strings} has no help"
    for flag in (
        "--camera",
        "--video",
        "--folder",
        "--sim",
        "--server",
        "--zenoh",
        "--robot-id",
        "--instruction",
        "--actuator",
        "--max-steps",
        "--save-video",
    ):
        assert flag in text
    assert "examples:" in text


def test_a_folder_run_against_the_server_prints_each_chunk(live_server, tmp_path, capsys):
    folder = tmp_path / "frames"
    folder.mkdir()
    for i, rgb in enumerate(frames(4, 7, size=64)):
        cv2.imwrite(str(folder / f"{i:02d}.jpg"), rgb)
    video = tmp_path / "run.mp4"
    argv = [
        "--folder",
        str(folder),
        "--server",
        live_server.url,
        "--instruction",
        INSTRUCTION,
        "--robot-id",
        "cli-robot",
        "--max-steps",
        "3",
        "--save-video",
        str(video),
    ]
    assert main(argv) == 0
    captured = capsys.readouterr()
    lines = captured.out.strip().splitlines()
    assert [line.split(":")[0] for line in lines] == ["step 0", "step 1", "step 2"]
    names = {"STOP", "MOVE_FORWARD", "TURN_LEFT", "TURN_RIGHT"}
    assert all(set(line.split(": ")[1].split()) <= names for line in lines)
    assert "server model v1" in captured.err and "3 steps" in captured.err
    assert "round trip" in captured.err and "p95" in captured.err
    capture = cv2.VideoCapture(str(video))
    assert int(capture.get(cv2.CAP_PROP_FRAME_COUNT)) == 3
    capture.release()


def test_an_unreachable_server_is_one_line_and_exit_code_1(tmp_path):
    folder = tmp_path / "frames"
    folder.mkdir()
    cv2.imwrite(str(folder / "0.png"), frames(1, 0)[0])
    url = f"http://127.0.0.1:{free_port()}"
    argv = ["--folder", str(folder), "--server", url, "--instruction", "go", "--retries", "0"]
    code = f"import sys; from mapdream_client.cli import main; sys.exit(main({argv!r}))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 1 and "Traceback" not in out.stderr
    assert out.stderr.strip().count("\n") == 0
    assert out.stderr.startswith("mapdream-client: error: unreachable: cannot reach " + url)


def test_usage_errors_are_one_line(tmp_path, capsys):
    assert (
        main(
            [
                "--folder",
                str(tmp_path / "none"),
                "--instruction",
                "go",
                "--server",
                "http://127.0.0.1:1",
                "--retries",
                "0",
            ]
        )
        == 1
    )
    assert main(["--folder", str(tmp_path), "--server", "http://127.0.0.1:1"]) == 1
    assert (
        main(
            [
                "--folder",
                str(tmp_path),
                "--actuator",
                "sim",
                "--instruction",
                "go",
                "--server",
                "ftp://x",
            ]
        )
        == 1
    )
    cv2.imwrite(str(tmp_path / "0.png"), frames(1, 0)[0])
    argv = ["--folder", str(tmp_path), "--instruction", "go", "--server", "ftp://x"]
    assert main(argv) == 1
    errors = capsys.readouterr().err.strip().splitlines()
    assert len(errors) == 4 and all(e.startswith("mapdream-client: error: ") for e in errors)
    assert "--instruction is needed" in errors[1]
    assert "--actuator sim needs --sim" in errors[2]  # the inputs are checked first
    assert "http://" in errors[3]


# --- the inputs are checked before the network (issue 40) ------------------------------------


def _run_cli(argv: list[str]) -> subprocess.CompletedProcess:
    """The CLI in a subprocess against a port nobody listens on, with the default 90 s retry
    deadline: a test that reached the network would run into its 30 s timeout."""
    url = f"http://127.0.0.1:{free_port()}"
    argv = [*argv, "--server", url]
    code = f"import sys; from mapdream_client.cli import main; sys.exit(main({argv!r}))"
    return subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True, text=True, timeout=30,
    )  # fmt: skip


@pytest.mark.parametrize(
    ("make", "option", "message"),
    [
        (lambda d: d / "missing.mp4", "--video", "video file {p} does not exist"),
        (lambda d: _write(d / "notes.mp4", b"not a video"), "--video", "cannot open video file"),
        (lambda d: d / "missing", "--folder", "image folder {p} does not exist"),
        (lambda d: _mkdir(d / "empty"), "--folder", "no images"),
        (lambda d: _write(d / "a.png", b"x"), "--folder", "is not a folder"),
    ],
    ids=["missing-video", "unreadable-video", "missing-folder", "no-images", "file-not-folder"],
)
def test_a_bad_input_is_one_line_before_any_server_is_contacted(tmp_path, make, option, message):
    path = make(tmp_path)
    done = _run_cli([option, str(path), "--instruction", "go"])
    assert done.returncode == 1 and "Traceback" not in done.stderr
    (line,) = done.stderr.strip().splitlines()  # nothing about the server: never asked
    assert line.startswith("mapdream-client: error: ")
    assert message.format(p=path) in line


@pytest.mark.parametrize(
    ("extra", "message"),
    [(["--episodes", "0"], "--episodes must be >= 1"), (["--split", "nope"], "unknown split")],
)
def test_bad_simulator_options_fail_before_any_server_is_contacted(extra, message):
    done = _run_cli(["--sim", *extra])
    assert done.returncode == 1
    (line,) = done.stderr.strip().splitlines()
    assert line.startswith("mapdream-client: error: ") and message in line


def _write(path, data: bytes):
    path.write_bytes(data)
    return path


def _mkdir(path):
    path.mkdir()
    (path / "readme.txt").write_text("no images here")
    return path


def test_the_examples_use_a_placeholder_host_not_a_private_address():
    """The README and --help examples name `server.local` (a placeholder), never an address of
    a private network (10/8, 172.16/12, 192.168/16) that a reader might copy as it is."""
    readme = (Path(__file__).resolve().parents[2] / "client" / "README.md").read_text()
    for text in (readme, build_parser().epilog):
        private = re.findall(r"\b(?:10\.\d+|172\.(?:1[6-9]|2\d|3[01])|192\.168)\.\d+\.\d+", text)
        assert not private, private
        assert "server.local" in text
    assert "http://server.local:8000" in readme and "tcp/server.local:7447" in readme
