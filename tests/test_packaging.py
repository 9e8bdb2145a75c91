"""Packaging: every package folder is listed in pyproject (the list is explicit)."""

from __future__ import annotations

import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_every_package_is_installed():
    tool = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    listed = set(tool["packages"])
    for name, folder in tool["package-dir"].items():
        for init in (ROOT / folder).rglob("__init__.py"):
            rel = init.parent.relative_to(ROOT / folder)
            package = ".".join([name, *rel.parts])
            assert package in listed, (
                f"{package} ({init.parent}) is missing from pyproject's packages"
            )


def test_the_shipped_checkpoint_is_package_data():
    tool = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    # a data-only package of its own: setuptools warns about package data in a folder that
    # is not in `packages`
    assert "mapdream.checkpoints.default" in tool["packages"]
    patterns = tool["package-data"]["mapdream.checkpoints.default"]
    shipped = [p for p in (ROOT / "mapdream" / "checkpoints" / "default").iterdir()]
    assert shipped, "no shipped default checkpoint"
    for path in shipped:
        assert any(path.match(pattern) for pattern in patterns), f"{path} is not package data"
    assert "r2r_ce_reference.json" in tool["package-data"]["mapdream.sim"]


def test_the_metadata_is_the_current_form():
    """An SPDX license string (PEP 639, setuptools >= 77), in both projects."""
    for project in (ROOT, ROOT / "client"):
        data = tomllib.loads((project / "pyproject.toml").read_text())
        assert data["build-system"]["requires"] == ["setuptools>=77"], project
        if "license" in data["project"]:
            assert data["project"]["license"] == "Apache-2.0"
    assert "tqdm" in " ".join(
        tomllib.loads((ROOT / "client" / "pyproject.toml").read_text())["project"]["dependencies"]
    )
    pinned = (ROOT / "scripts" / "constraints.txt").read_text().splitlines()
    assert any(line.startswith("tqdm==") for line in pinned)


BUILD_WARNINGS = ("DeprecationWarning", "BuildBackendWarning", "absent from the `packages`")


def _build_wheel(project: Path, out: Path) -> tuple[Path, str]:
    """The project's wheel, built offline by the installed setuptools (about 4 s)."""
    done = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "-v", "--no-deps", "--no-build-isolation",
         "--no-index", "-w", str(out), str(project)],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-2000:]
    (wheel,) = out.glob("*.whl")
    return wheel, done.stdout + done.stderr


def test_the_wheel_builds_without_warnings_and_ships_the_data(tmp_path):
    wheel, log = _build_wheel(ROOT, tmp_path / "core")
    for warning in BUILD_WARNINGS:
        assert warning not in log, warning
    with zipfile.ZipFile(wheel) as archive:
        names = set(archive.namelist())
        metadata = archive.read(next(n for n in names if n.endswith(".dist-info/METADATA")))
    for path in (ROOT / "mapdream" / "checkpoints" / "default").iterdir():
        assert f"mapdream/checkpoints/default/{path.name}" in names
    assert "mapdream/sim/r2r_ce_reference.json" in names
    assert "License-Expression: Apache-2.0" in metadata.decode()


def test_the_client_wheel_builds_without_warnings(tmp_path):
    wheel, log = _build_wheel(ROOT / "client", tmp_path / "client")
    for warning in BUILD_WARNINGS:
        assert warning not in log, warning
    with zipfile.ZipFile(wheel) as archive:
        assert "mapdream_client/progress.py" in archive.namelist()
