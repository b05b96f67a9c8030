"""Benchmark: one policy's run against the same SUMO scenario stepped bare.

``python -m cosim bench [--policy P] [--duration S] [--repeat N]`` runs, side by side in one
invocation, (a) the scenario with its background traffic and taxis but no controller decisions
and (b) the full controlled run, each in a fresh process, and prints wall times of the stepping
loops (median over repeats), the ratio (b)/(a), the same for each process's CPU time (user +
system, whole run including set-up: robust when other work shares the machine), and each
process's peak resident memory. ``--controlled-only`` skips the bare run: the controlled run's
set-up and loop wall times, CPU time, peak memory and planner p50/p95, for scale checks such as
``--fleet 1000 --set demand.requests_per_hour=[8000] --duration 300``.
"""

from __future__ import annotations

import multiprocessing
import resource
import statistics
import tempfile
from pathlib import Path

from cosim.scenario import Scenario


def _cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def _bare(scenario: Scenario, out: str) -> tuple[float, float, float]:
    from cosim.experiments.calibrate import bare_run

    c0 = _cpu_s()
    r = bare_run(scenario, Path(out), sample=False)
    cpu = _cpu_s() - c0  # includes set-up (demand, duarouter runs in a child, not counted)
    return r.wall_s, cpu, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _controlled(scenario: Scenario, out: str) -> tuple[float, float, float, dict]:
    from cosim.run import run

    c0 = _cpu_s()
    result = run(scenario, Path(out), run_dir=Path(out) / "run")
    cpu = _cpu_s() - c0
    wall = result.summary["wall_time_s"]  # the stepping loop, set-up excluded
    return wall, cpu, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, result.summary


def bench_controlled(scenario: Scenario, repeat: int = 1) -> dict:
    """The controlled run alone (a fresh process per repeat), for scale checks: median wall
    times (s) of set-up and stepping loop, CPU time, the largest peak memory (MB), and the
    planner's p50/p95 (ms) and the run's figures from its summary (last repeat)."""
    ctx = multiprocessing.get_context("spawn")
    loop, setup, cpu, mem = [], [], [], []
    summary: dict = {}
    for _ in range(repeat):
        with tempfile.TemporaryDirectory() as tmp, ctx.Pool(1) as pool:
            w, c, m, summary = pool.apply(_controlled, (scenario, tmp))
        loop.append(w)
        setup.append(summary["setup_time_s"])
        cpu.append(c)
        mem.append(m)
    return {"policy": scenario.policy.value, "duration_s": scenario.duration_s,
            "fleet": scenario.fleet.size,
            "requests_per_hour": list(scenario.demand.requests_per_hour),
            "background_veh_h": scenario.background.vehicles_per_hour, "repeat": repeat,
            "setup_wall_s": statistics.median(setup), "loop_wall_s": statistics.median(loop),
            "cpu_s": statistics.median(cpu), "peak_mb": max(mem),
            "requests": summary.get("requests"), "answer_rate_pct": summary.get("answer_rate_pct"),
            "plans": summary.get("plans"), "plan_ms_p50": summary.get("plan_ms_p50"),
            "plan_ms_p95": summary.get("plan_ms_p95"), "plan_ms_max": summary.get("plan_ms_max"),
            "last_taxi_inserted_s": summary.get("last_taxi_inserted_s"),
            "taxis_never_inserted": summary.get("taxis_never_inserted"),
            "status": summary.get("status")}


def bench(scenario: Scenario, repeat: int = 1) -> dict:
    """Median wall times (s) of bare and controlled runs, their ratio, peak memory (MB)."""
    ctx = multiprocessing.get_context("spawn")
    bare, ctrl, bare_cpu, ctrl_cpu, mem_bare, mem_ctrl = [], [], [], [], [], []
    summary: dict = {}
    for _ in range(repeat):
        with tempfile.TemporaryDirectory() as tmp, ctx.Pool(1) as pool:
            w, c, m = pool.apply(_bare, (scenario, tmp + "/bare"))
            bare.append(w)
            bare_cpu.append(c)
            mem_bare.append(m)
        with tempfile.TemporaryDirectory() as tmp, ctx.Pool(1) as pool:
            w, c, m, summary = pool.apply(_controlled, (scenario, tmp))
            ctrl.append(w)
            ctrl_cpu.append(c)
            mem_ctrl.append(m)
    b, c = statistics.median(bare), statistics.median(ctrl)
    bc, cc = statistics.median(bare_cpu), statistics.median(ctrl_cpu)
    return {"policy": scenario.policy.value, "duration_s": scenario.duration_s,
            "background_veh_h": scenario.background.vehicles_per_hour, "repeat": repeat,
            "bare_wall_s": b, "controlled_wall_s": c, "ratio": c / b if b > 0 else float("nan"),
            "bare_cpu_s": bc, "controlled_cpu_s": cc,
            "cpu_ratio": cc / bc if bc > 0 else float("nan"),
            "bare_peak_mb": max(mem_bare), "controlled_peak_mb": max(mem_ctrl),
            "plans": summary.get("plans"), "plan_ms_p50": summary.get("plan_ms_p50"),
            "plan_ms_p95": summary.get("plan_ms_p95"), "status": summary.get("status")}
