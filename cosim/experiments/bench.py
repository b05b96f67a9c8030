"""Benchmark: one policy's run against the same SUMO scenario stepped bare.

``python -m cosim bench [--policy P] [--duration S] [--repeat N]`` runs, side by side in one
invocation, (a) the scenario with its background traffic and taxis but no controller decisions
and (b) the full controlled run, each in a fresh process, and prints wall times of the stepping
loops (median over repeats), the ratio (b)/(a), the same for each process's CPU time (user +
system, whole run including set-up: robust when other work shares the machine), and each
process's peak resident memory. The controlled loop is split into SUMO's own steps
(``sumo_step_ratio``: those steps against the bare run's) and the controller's Python around them
(``controller_share_of_bare``), so the ratio says whose time it is. ``--controlled-only``
skips the bare run: the controlled run's
set-up and loop wall times, CPU time, peak memory and planner p50/p95, for scale checks such as
``--fleet 1000 --set demand.requests_per_hour=[8000] --duration 300``.

``--scale`` runs the controlled run at three scale points of :data:`SCALE_POINTS` (fleets
100/300/1,000 with 800/2,400/8,000 requests per hour, 30 simulated minutes unless
``--duration`` says otherwise) and prints one table row per point: loop wall time, the part of
it inside the world's steps, the controller's part (the rest) per request, planner p50/p95 and
peak memory. The controller's time per request is what should stay flat as the fleet grows.
"""

from __future__ import annotations

import dataclasses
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
    loop, setup, world, cpu, mem = [], [], [], [], []
    summary: dict = {}
    for _ in range(repeat):
        with tempfile.TemporaryDirectory() as tmp, ctx.Pool(1) as pool:
            w, c, m, summary = pool.apply(_controlled, (scenario, tmp))
        loop.append(w)
        setup.append(summary["setup_time_s"])
        world.append(summary.get("world_step_time_s") or 0.0)
        cpu.append(c)
        mem.append(m)
    return {"policy": str(scenario.policy), "duration_s": scenario.duration_s,
            "fleet": scenario.fleet.size,
            "requests_per_hour": list(scenario.demand.requests_per_hour),
            "background_veh_h": scenario.background.vehicles_per_hour, "repeat": repeat,
            "setup_wall_s": statistics.median(setup), "loop_wall_s": statistics.median(loop),
            "world_step_s": statistics.median(world),
            "cpu_s": statistics.median(cpu), "peak_mb": max(mem),
            "requests": summary.get("requests"), "answer_rate_pct": summary.get("answer_rate_pct"),
            "plans": summary.get("plans"), "plan_ms_p50": summary.get("plan_ms_p50"),
            "plan_ms_p95": summary.get("plan_ms_p95"), "plan_ms_max": summary.get("plan_ms_max"),
            "plan_cpu_ms_p50": summary.get("plan_cpu_ms_p50"),
            "plan_cpu_ms_p95": summary.get("plan_cpu_ms_p95"),
            "last_taxi_inserted_s": summary.get("last_taxi_inserted_s"),
            "taxis_never_inserted": summary.get("taxis_never_inserted"),
            "status": summary.get("status")}


def bench(scenario: Scenario, repeat: int = 1) -> dict:
    """Median wall times (s) of bare and controlled runs, their ratio, peak memory (MB)."""
    ctx = multiprocessing.get_context("spawn")
    bare, ctrl, bare_cpu, ctrl_cpu, mem_bare, mem_ctrl = [], [], [], [], [], []
    ctrl_world = []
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
            ctrl_world.append(summary.get("world_step_time_s") or 0.0)
            ctrl_cpu.append(c)
            mem_ctrl.append(m)
    b, c = statistics.median(bare), statistics.median(ctrl)
    world = statistics.median(ctrl_world)
    bc, cc = statistics.median(bare_cpu), statistics.median(ctrl_cpu)
    return {"policy": str(scenario.policy), "duration_s": scenario.duration_s,
            "background_veh_h": scenario.background.vehicles_per_hour, "repeat": repeat,
            "bare_wall_s": b, "controlled_wall_s": c, "ratio": c / b if b > 0 else float("nan"),
            # where the extra time goes: SUMO's own steps in the controlled run (persons, stops,
            # dispatches and re-routes make them slower than bare ones) and our Python around them
            "controlled_sumo_step_s": world, "sumo_step_ratio": world / b if b > 0 else float("nan"),
            "controller_s": c - world,
            "controller_share_of_bare": (c - world) / b if b > 0 else float("nan"),
            "bare_cpu_s": bc, "controlled_cpu_s": cc,
            "cpu_ratio": cc / bc if bc > 0 else float("nan"),
            "bare_peak_mb": max(mem_bare), "controlled_peak_mb": max(mem_ctrl),
            "plans": summary.get("plans"), "plan_ms_p50": summary.get("plan_ms_p50"),
            "plan_ms_p95": summary.get("plan_ms_p95"),
            "plan_cpu_ms_p50": summary.get("plan_cpu_ms_p50"),
            "plan_cpu_ms_p95": summary.get("plan_cpu_ms_p95"), "status": summary.get("status")}


#: (fleet size, requests per hour) of ``bench --scale``: demand grows with the fleet
SCALE_POINTS: tuple[tuple[int, float], ...] = ((100, 800.0), (300, 2400.0), (1000, 8000.0))


def scale_scenario(scenario: Scenario, fleet: int, requests_per_hour: float) -> Scenario:
    """``scenario`` with ``fleet`` taxis and a constant ``requests_per_hour``."""
    return dataclasses.replace(
        scenario, fleet=dataclasses.replace(scenario.fleet, size=fleet),
        demand=dataclasses.replace(scenario.demand, requests_per_hour=(requests_per_hour,)))


def bench_scale(scenario: Scenario, points=SCALE_POINTS, repeat: int = 1) -> list[dict]:
    """One :func:`bench_controlled` row per scale point, with the controller's own time (loop
    wall time minus the world's steps) in total and per request."""
    rows = []
    for fleet, per_hour in points:
        r = bench_controlled(scale_scenario(scenario, fleet, per_hour), repeat)
        controller_s = r["loop_wall_s"] - r["world_step_s"]
        requests = r["requests"] or 0
        rows.append({**r, "controller_s": controller_s,
                     "controller_ms_per_request": (1000.0 * controller_s / requests
                                                   if requests else float("nan"))})
    return rows


SCALE_COLUMNS = (("fleet", "fleet", "d"), ("req/h", "requests_per_hour", "g"),
                 ("requests", "requests", "d"), ("loop s", "loop_wall_s", ".1f"),
                 ("world s", "world_step_s", ".1f"), ("ctrl s", "controller_s", ".1f"),
                 ("ctrl ms/req", "controller_ms_per_request", ".1f"),
                 ("plan p50 ms", "plan_ms_p50", ".1f"), ("plan p95 ms", "plan_ms_p95", ".1f"),
                 ("plan CPU p95 ms", "plan_cpu_ms_p95", ".1f"),
                 ("peak MB", "peak_mb", ".0f"), ("answer %", "answer_rate_pct", ".1f"))


def scale_table(rows: list[dict]) -> str:
    """The scale rows as a plain-text table, and the growth of the controller's time per
    request from the first point to the last."""
    def cell(row: dict, key: str, fmt: str) -> str:
        v = row.get(key)
        if key == "requests_per_hour" and v is not None:
            v = v[0]
        return "-" if v is None else format(v, fmt)

    widths = [max(len(h), 8) for h, _, _ in SCALE_COLUMNS]
    lines = ["  ".join(h.rjust(w) for (h, _, _), w in zip(SCALE_COLUMNS, widths, strict=True))]
    lines += ["  ".join(cell(r, k, f).rjust(w)
                        for (_, k, f), w in zip(SCALE_COLUMNS, widths, strict=True))
              for r in rows]
    first, last = rows[0]["controller_ms_per_request"], rows[-1]["controller_ms_per_request"]
    if first > 0:
        lines.append(f"controller time per request, largest / smallest point: "
                     f"{last / first:.2f}x")
    return "\n".join(lines)
