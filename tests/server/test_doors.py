"""The server's doors: model, pipeline and protos only; never the simulator or the trainer."""

from __future__ import annotations

import subprocess
import sys


def test_the_server_imports_no_simulator_or_trainer():
    code = (
        "import sys, mapdream_server.http_app, mapdream_server.cli, mapdream_server.service;"
        "bad = ('mapdream.sim', 'miniworld', 'pyglet', 'mapdream_trainer', 'mapdream_bench');"
        "found = sorted(m for m in sys.modules if m.startswith(bad));"
        "print(found); sys.exit(1 if found else 0)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, f"the server imports forbidden modules: {out.stdout}{out.stderr}"
