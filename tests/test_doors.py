"""The architecture's doors: the model and the step pipeline never pull in the simulator."""

from __future__ import annotations

import subprocess
import sys


def test_model_and_pipeline_import_no_simulator():
    code = (
        "import sys, mapdream.pipeline, mapdream.model.mapdream_model, mapdream.model.interfaces;"
        "sim = ('mapdream.sim', 'miniworld', 'pyglet');"
        "bad = sorted(m for m in sys.modules if m.startswith(sim));"
        "print(bad); sys.exit(1 if bad else 0)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, f"the model imports simulator modules: {out.stdout}{out.stderr}"
