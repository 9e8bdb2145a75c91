"""Packaging: every package folder is listed in pyproject (the list is explicit)."""

from __future__ import annotations

import tomllib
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
    patterns = tool["package-data"]["mapdream"]
    shipped = [p for p in (ROOT / "mapdream" / "checkpoints" / "default").iterdir()]
    assert shipped, "no shipped default checkpoint"
    for path in shipped:
        rel = path.relative_to(ROOT / "mapdream")
        assert any(rel.match(pattern) for pattern in patterns), f"{rel} is not package data"
