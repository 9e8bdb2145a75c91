"""`mapdream-client`: --help, a folder run against the loopback server, one-line errors."""

from __future__ import annotations

import subprocess
import sys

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
    errors = capsys.readouterr().err.strip().splitlines()
    assert len(errors) == 3 and all(e.startswith("mapdream-client: error: ") for e in errors)
    assert "--instruction is needed" in errors[1] and "http://" in errors[2]
