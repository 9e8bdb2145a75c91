"""`mapdream-bench sim` prints its figures (the figures themselves are not asserted: noisy)."""

from __future__ import annotations

import json

from mapdream_bench.sim_bench import run_sim_bench


def test_sim_bench_reports_its_figures():
    result = run_sim_bench(steps=20, runs=1, rgb_px=32, bev_px=96)
    assert result["rooms"] == 6 and result["steps_per_run"] == 20
    assert result["steps_per_s"] > 0 and result["bev_per_s"] > 0
    json.dumps(result)
