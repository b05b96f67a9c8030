"""Benchmark: one policy's run against the same SUMO scenario stepped bare.

``python -m cosim bench [--policy P] [--duration S] [--repeat N]`` runs, side by side in one
invocation, (a) the scenario with its background traffic and taxis but no controller decisions
and (b) the full controlled run, each in a fresh process, and prints wall times (median over
repeats), the ratio (b)/(a), and each process's peak resident memory.
"""

from __future__ import annotations

import multiprocessing
import resource
import statistics
import tempfile
import time
from pathlib import Path

from cosim.scenario import Scenario


def _bare(scenario: Scenario, out: str) -> tuple[float, float]:
    from cosim.calibrate import bare_run

    r = bare_run(scenario, Path(out), sample=False)
    return r.wall_s, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _controlled(scenario: Scenario, out: str) -> tuple[float, float, dict]:
    from cosim.run import run

    t0 = time.perf_counter()
    result = run(scenario, Path(out), run_dir=Path(out) / "run")
    wall = time.perf_counter() - t0 - result.summary.get("setup_time_s", 0.0)
    return wall, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, result.summary


def bench(scenario: Scenario, repeat: int = 1) -> dict:
    """Median wall times (s) of bare and controlled runs, their ratio, peak memory (MB)."""
    ctx = multiprocessing.get_context("spawn")
    bare, ctrl, mem_bare, mem_ctrl = [], [], [], []
    summary: dict = {}
    for _ in range(repeat):
        with tempfile.TemporaryDirectory() as tmp, ctx.Pool(1) as pool:
            w, m = pool.apply(_bare, (scenario, tmp + "/bare"))
            bare.append(w)
            mem_bare.append(m)
        with tempfile.TemporaryDirectory() as tmp, ctx.Pool(1) as pool:
            w, m, summary = pool.apply(_controlled, (scenario, tmp))
            ctrl.append(w)
            mem_ctrl.append(m)
    b, c = statistics.median(bare), statistics.median(ctrl)
    return {"policy": scenario.policy.value, "duration_s": scenario.duration_s,
            "background_veh_h": scenario.background.vehicles_per_hour, "repeat": repeat,
            "bare_wall_s": b, "controlled_wall_s": c, "ratio": c / b if b > 0 else float("nan"),
            "bare_peak_mb": max(mem_bare), "controlled_peak_mb": max(mem_ctrl),
            "plans": summary.get("plans"), "plan_ms_p50": summary.get("plan_ms_p50"),
            "plan_ms_p95": summary.get("plan_ms_p95"), "status": summary.get("status")}
