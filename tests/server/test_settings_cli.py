"""Settings: MAPDREAM_* environment, CLI options on top, every option documented."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

import mapdream
from mapdream_server import cli, settings
from mapdream_server.settings import ServerSettings, get_settings


def test_defaults_and_the_shipped_checkpoint():
    s = ServerSettings()
    expected = Path(mapdream.__file__).resolve().parent / "checkpoints" / "default"
    assert s.checkpoint_dir == expected == settings.default_checkpoint_dir()
    assert s.host == "127.0.0.1" and not s.admin_enabled()


def test_environment_then_command_line(monkeypatch):
    monkeypatch.setenv("MAPDREAM_PORT", "9001")
    monkeypatch.setenv("MAPDREAM_MAX_SESSIONS", "7")
    monkeypatch.setenv("MAPDREAM_ADMIN_TOKEN", "tok")
    s = cli.parse_settings(["--max-sessions", "3", "--batch-window-ms", "2.5"])
    assert (s.port, s.max_sessions, s.batch_window_ms) == (9001, 3, 2.5)
    assert s.admin_enabled() and s.summary()["admin_token"] == "(set)"
    get_settings.cache_clear()
    try:
        assert get_settings().port == 9001 and get_settings() is get_settings()
    finally:
        get_settings.cache_clear()


def test_invalid_options_exit_with_a_message(capsys):
    with pytest.raises(SystemExit) as exit_:
        cli.parse_settings(["--port", "99999"])
    assert exit_.value.code == 2 and "port" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli.parse_settings(["--device", "tpu"])


def test_help_explains_every_option():
    out = subprocess.run(
        [sys.executable, "-m", "mapdream_server.cli", "--help"],
        capture_output=True, text=True, timeout=60, check=True,
    ).stdout  # fmt: skip
    for name, field in ServerSettings.model_fields.items():
        assert f"--{name.replace('_', '-')}" in out
        assert f"MAPDREAM_{name.upper()}" in out
        assert field.description, f"{name} is undocumented"
