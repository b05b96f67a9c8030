"""Benchmark: one policy's run against the same SUMO world stepped bare.

``python -m cosim bench [--policy P] [--world W] [--duration S] [--repeat N]`` runs N pairs,
alternately (bare, controlled, bare, controlled, …), each arm in a fresh process: (a) *bare*:
the scenario's SUMO world (the same kind, made by the same :func:`cosim.worlds.make_world`
with the same command line: background traffic, the taxis cruising, SUMO's outputs) stepped
with no controller; (b) *controlled*: the full run. Both arms are timed alike, phase by phase:

- *set-up*: from the network file read to the first step (the network's routable part, the
  demand model and background routes, the tables, the planner's kernels, SUMO's load);
- *loop*: the stepping loop (the fleet's insertion included), of which *SUMO's steps* are the
  time inside ``simulationStep``; in the controlled arm the rest is the *controller*;
- *total*: the arm in its process once :mod:`cosim.run` is imported (the network file's read,
  set-up, loop, outputs); Python's start and that import (about 1.7 s of CPU here) are left
  out, which a whole-process timer counts.

Wall and CPU time (user + system; set-up with its children such as duarouter) of each phase
are the medians over the pairs, and each ratio controlled / bare is the median of the
pairwise ratios with their spread (min–max), so a drift in the machine's speed cancels within
a pair. ``--json`` prints the same as one object, with every pair's figures.

``--controlled-only`` runs the controlled arm alone (set-up and loop times, CPU, peak memory,
planner p50/p95), for scale checks such as ``--fleet 1000 --set
demand.requests_per_hour=[8000] --duration 300``. ``--scale`` runs it at the scale points of
``--scale-fleets`` (default 100, 300, 1,000 taxis, with 8 requests per taxi and hour: the
issue's 8,000 requests/h at 1,000; 3,000 taxis is ``--scale-fleets 100,300,1000,3000``), 30
simulated minutes unless ``--duration`` says otherwise (3 h: ``--duration 10800``), and prints
one row per point; the controller's time per request is what should stay flat.
"""

from __future__ import annotations

import dataclasses
import multiprocessing
import resource
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

from cosim.scenario import Scenario

#: what each arm's child reports: wall and CPU seconds per phase, peak memory
PHASES = ("setup", "loop", "sumo_step", "total")
SUMMARY_KEYS = ("requests", "answer_rate_pct", "plans", "plan_ms_p50", "plan_ms_p95",
                "plan_ms_max", "plan_cpu_ms_p50", "plan_cpu_ms_p95", "last_taxi_inserted_s",
                "taxis_never_inserted", "status")


def _peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _bare(scenario: Scenario, out: str) -> dict:
    """The bare arm (module docstring): the run's world, its taxis cruising, no controller."""
    from cosim.run import cpu_s

    t_start, c_start = time.perf_counter(), cpu_s()
    import numpy as np

    from cosim.worlds import make_world, routable_world_network, world_demand, world_network

    run_dir = Path(out)
    run_dir.mkdir(parents=True, exist_ok=True)
    net_path, net = world_network(scenario)
    t_setup, c_setup = time.perf_counter(), cpu_s()
    net_path, net, _ = routable_world_network(scenario, net_path, net, run_dir)
    demand = world_demand(scenario, net, net_path, run_dir)
    # the run's command line; run.sumocfg is left out (a set-up step that saves the fleet file
    # only a controlled run writes): it changes nothing SUMO simulates
    bare = dataclasses.replace(scenario, outputs=dataclasses.replace(scenario.outputs,
                                                                     sumocfg=False))
    world = make_world(bare, net_path, net, None, demand, run_dir)
    t0, c0 = time.perf_counter(), cpu_s()
    try:
        # the taxis on the edges a controlled run draws for them (Controller.add_fleet)
        rng = np.random.default_rng(scenario.seed)
        candidates = np.flatnonzero(net.edge_length_m >= 20.0)
        for k, e in enumerate(rng.choice(candidates, size=scenario.fleet.size, replace=True)):
            world.add_taxi(f"taxi{k}", str(net.edge_ids[e]))
        for _ in range(int(round(scenario.duration_s / scenario.step_length_s))):
            world.step()
        t1, c1 = time.perf_counter(), cpu_s()
    finally:
        world.close()
    return {"world_class": type(world).__name__,
            "setup_wall_s": t0 - t_setup, "setup_cpu_s": c0 - c_setup,
            "loop_wall_s": t1 - t0, "loop_cpu_s": c1 - c0,
            # the SUMO worlds' counters (not part of the World protocol)
            "sumo_step_wall_s": getattr(world, "step_wall_s", 0.0),
            "sumo_step_cpu_s": getattr(world, "step_cpu_s", 0.0),
            "steps": getattr(world, "steps", 0), "total_wall_s": time.perf_counter() - t_start,
            "total_cpu_s": cpu_s() - c_start, "peak_mb": _peak_mb()}


def _controlled(scenario: Scenario, out: str) -> dict:
    """The controlled arm: the full run (:func:`cosim.run.run`), its phases from timing.json."""
    from cosim.run import cpu_s

    t_start, c_start = time.perf_counter(), cpu_s()
    from cosim.run import run

    s = run(scenario, Path(out), run_dir=Path(out) / "run").summary
    return {"setup_wall_s": s["setup_time_s"], "setup_cpu_s": s["setup_cpu_s"],
            "loop_wall_s": s["wall_time_s"], "loop_cpu_s": s["loop_cpu_s"],
            "sumo_step_wall_s": s.get("world_step_time_s") or 0.0,
            "sumo_step_cpu_s": s.get("world_step_cpu_s") or 0.0, "steps": s.get("steps"),
            "total_wall_s": time.perf_counter() - t_start, "total_cpu_s": cpu_s() - c_start,
            "peak_mb": _peak_mb(), "summary": {k: s.get(k) for k in SUMMARY_KEYS}}


def _in_fresh_process(arm: Callable[[Scenario, str], dict], scenario: Scenario) -> dict:
    ctx = multiprocessing.get_context("spawn")
    with tempfile.TemporaryDirectory() as tmp, ctx.Pool(1) as pool:
        return pool.apply(in_pool_worker, (arm, scenario, tmp))


def in_pool_worker(fn: Callable[..., dict], *args) -> dict:
    """``fn(*args)`` in a ``multiprocessing.Pool`` worker. A run stopped during set-up raises
    RunInterrupted, a BaseException: the worker would die of it and ``apply`` wait for ever,
    so it comes back as an error the caller sees."""
    from cosim.run import RunInterrupted

    try:
        return fn(*args)
    except RunInterrupted as exc:
        raise RuntimeError(f"the run was stopped during its set-up ({exc})") from None


def _scenario_figures(scenario: Scenario) -> dict:
    return {"world": str(scenario.world), "policy": str(scenario.policy),
            "duration_s": scenario.duration_s, "fleet": scenario.fleet.size,
            "requests_per_hour": list(scenario.demand.requests_per_hour),
            "background_veh_h": scenario.background.vehicles_per_hour}


def _with_controller(arm: dict) -> dict:
    """The arm with the controller's part of the loop (the loop less SUMO's steps)."""
    steps = arm.get("steps") or 0
    ctl_cpu = arm["loop_cpu_s"] - arm["sumo_step_cpu_s"]
    return {**arm, "controller_wall_s": arm["loop_wall_s"] - arm["sumo_step_wall_s"],
            "controller_cpu_s": ctl_cpu,
            "controller_cpu_ms_per_step": 1000.0 * ctl_cpu / steps if steps else float("nan")}


def _median(values: list[float]) -> float:
    return statistics.median(values) if values else float("nan")


def summarise_pairs(scenario: Scenario, pairs: list[tuple[dict, dict]]) -> dict:
    """Medians of each arm's figures, and per ratio controlled / bare the median of the
    pairwise ratios with its min and max (plain data: the pairs' figures in, one dict out)."""
    bares = [_with_controller(b) for b, _ in pairs]
    ctrls = [_with_controller(c) for _, c in pairs]
    out = {**_scenario_figures(scenario), "pairs": len(pairs)}
    figures = [f"{p}_{kind}_s" for p in PHASES for kind in ("wall", "cpu")]
    for key in [*figures, "controller_wall_s", "controller_cpu_s",
                "controller_cpu_ms_per_step", "peak_mb"]:
        out[f"bare_{key}"] = _median([b[key] for b in bares])
        out[f"controlled_{key}"] = _median([c[key] for c in ctrls])
    for key in figures:
        ratios = [c[key] / b[key] for b, c in zip(bares, ctrls, strict=True) if b[key] > 0]
        name = key.removesuffix("_s") + "_ratio"
        out[name] = _median(ratios)
        out[f"{name}_min"] = min(ratios, default=float("nan"))
        out[f"{name}_max"] = max(ratios, default=float("nan"))
    # the controller's part of the loop against the bare loop: whose time the overhead is
    share = [c["controller_wall_s"] / b["loop_wall_s"] for b, c in zip(bares, ctrls, strict=True)
             if b["loop_wall_s"] > 0]
    out["controller_share_of_bare_loop"] = _median(share)
    out.update(ctrls[-1].get("summary", {}) if ctrls else {})
    out["pair_figures"] = [{"bare": b, "controlled": c} for b, c in zip(bares, ctrls, strict=True)]
    return out


def bench(scenario: Scenario, repeat: int = 1) -> dict:
    """``repeat`` pairs run alternately, bare then controlled, each arm in a fresh process;
    their figures by :func:`summarise_pairs`."""
    pairs = []
    for _ in range(repeat):
        bare = _in_fresh_process(_bare, scenario)
        pairs.append((bare, _in_fresh_process(_controlled, scenario)))
    return summarise_pairs(scenario, pairs)


#: rows of :func:`bench_table`: heading, key (after ``bare_`` / ``controlled_``), ratio key
TABLE_ROWS = (("set-up wall s", "setup_wall_s", "setup_wall_ratio"),
              ("set-up CPU s", "setup_cpu_s", "setup_cpu_ratio"),
              ("loop wall s", "loop_wall_s", "loop_wall_ratio"),
              ("loop CPU s", "loop_cpu_s", "loop_cpu_ratio"),
              ("SUMO steps wall s", "sumo_step_wall_s", "sumo_step_wall_ratio"),
              ("SUMO steps CPU s", "sumo_step_cpu_s", "sumo_step_cpu_ratio"),
              ("controller wall s", "controller_wall_s", None),
              ("controller CPU s", "controller_cpu_s", None),
              ("controller CPU ms/step", "controller_cpu_ms_per_step", None),
              ("total wall s", "total_wall_s", "total_wall_ratio"),
              ("total CPU s", "total_cpu_s", "total_cpu_ratio"),
              ("peak MB", "peak_mb", None))


def bench_table(res: dict) -> str:
    """The pairs' medians as a plain-text table: bare, controlled, ratio (min–max)."""
    def num(v) -> str:
        return "-" if v is None or v != v else f"{v:.3f}" if abs(v) < 10 else f"{v:.1f}"

    lines = [f"world {res['world']}, policy {res['policy']}, {res['duration_s']:g} s simulated, "
             f"{res['fleet']} taxis, {res['pairs']} pair(s) run alternately (medians)",
             f"{'':<24}{'bare':>10}{'controlled':>12}  ratio (min–max)"]
    for head, key, ratio in TABLE_ROWS:
        bare = num(res[f"bare_{key}"])
        cell = (f"{num(res[ratio])} ({num(res[ratio + '_min'])}–{num(res[ratio + '_max'])})"
                if ratio else "")
        lines.append(f"{head:<24}{bare:>10}{num(res[f'controlled_{key}']):>12}  {cell}")
    lines.append(f"controller's wall time / bare loop: {num(res['controller_share_of_bare_loop'])}")
    lines.append(f"plans {res.get('plans')}, p50 {num(res.get('plan_ms_p50'))} ms, "
                 f"p95 {num(res.get('plan_ms_p95'))} ms; status {res.get('status')}")
    return "\n".join(lines)


def bench_controlled(scenario: Scenario, repeat: int = 1) -> dict:
    """The controlled arm alone (a fresh process per repeat), for scale checks: median wall
    times (s) of set-up and loop, CPU time, the largest peak memory (MB), the controller's CPU
    per step, and the planner's p50/p95 (ms) and the run's figures (last repeat)."""
    arms = [_with_controller(_in_fresh_process(_controlled, scenario)) for _ in range(repeat)]
    keys = ("setup_wall_s", "loop_wall_s", "sumo_step_wall_s", "loop_cpu_s", "total_cpu_s",
            "controller_wall_s", "controller_cpu_s", "controller_cpu_ms_per_step")
    return {**_scenario_figures(scenario), "repeat": repeat,
            **{k: _median([a[k] for a in arms]) for k in keys},
            "peak_mb": max(a["peak_mb"] for a in arms), **arms[-1]["summary"]}


#: (fleet size, requests per hour) of ``bench --scale``: demand grows with the fleet
SCALE_POINTS: tuple[tuple[int, float], ...] = ((100, 800.0), (300, 2400.0), (1000, 8000.0))
REQUESTS_PER_TAXI_HOUR = 8.0  #: the scale points' demand per taxi


def scale_points(fleets: list[int]) -> tuple[tuple[int, float], ...]:
    """(fleet, requests per hour) for each fleet size, at 8 requests per taxi and hour."""
    return tuple((f, REQUESTS_PER_TAXI_HOUR * f) for f in fleets)


def scale_scenario(scenario: Scenario, fleet: int, requests_per_hour: float) -> Scenario:
    """``scenario`` with ``fleet`` taxis and a constant ``requests_per_hour``."""
    return dataclasses.replace(
        scenario, fleet=dataclasses.replace(scenario.fleet, size=fleet),
        demand=dataclasses.replace(scenario.demand, requests_per_hour=(requests_per_hour,)))


def bench_scale(scenario: Scenario, points=SCALE_POINTS, repeat: int = 1) -> list[dict]:
    """One :func:`bench_controlled` row per scale point, with the controller's own time (loop
    wall time minus SUMO's steps) per request."""
    rows = []
    for fleet, per_hour in points:
        r = bench_controlled(scale_scenario(scenario, fleet, per_hour), repeat)
        requests = r["requests"] or 0
        rows.append({**r, "controller_ms_per_request": (1000.0 * r["controller_wall_s"] / requests
                                                        if requests else float("nan"))})
    return rows


SCALE_COLUMNS = (("fleet", "fleet", "d"), ("req/h", "requests_per_hour", "g"),
                 ("requests", "requests", "d"), ("loop s", "loop_wall_s", ".1f"),
                 ("world s", "sumo_step_wall_s", ".1f"), ("ctrl s", "controller_wall_s", ".1f"),
                 ("ctrl ms/req", "controller_ms_per_request", ".1f"),
                 ("ctrl CPU ms/step", "controller_cpu_ms_per_step", ".2f"),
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
