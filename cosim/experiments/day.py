"""A 24-hour day on the default network: its demand, its background traffic, and what an hour
of it costs.

``python -m cosim.experiments.day profile [--start H] [--hours N]`` prints the day's profile
(requests and background vehicles per hour of day, with the trip records behind them) and the
``--set`` options that run hours H to H + N of it from ``scenarios/shenzhen_day.toml``.
``python -m cosim.experiments.day bench [--start H] [--hours N] [--world W] [--set ...]`` runs
that slice (default: the whole day) in a fresh process and prints, per simulated hour of day,
wall and CPU time, SUMO's own part, requests issued, resident memory, malloc's heap in use and
the stops SUMO keeps of its taxis' pasts, then set-up, loop wall time and peak memory.

Both profiles follow the pickup times of the trip records (``taxi-price.csv``, the same
filtered records that shape every scenario's slots), hour by hour:

- requests: the default scenario's 05–08 h total (``scenarios/shenzhen.toml``: 1,600) spread
  over the day in proportion to the records: hour h gets 1,600 × c_h / Σ_{05–08} c;
- background: the calibrated 05–08 h volume (``background.vehicles_per_hour`` of the default
  scenario, 1,500 veh/h, fitted there against the observed 05–08 h speeds) scaled hour by hour
  by the same counts: hour h gets 1,500 × c_h / mean_{05–08} c. A run's background is shaped
  slot by slot like the records with ``vehicles_per_hour`` its mean
  (:meth:`cosim.demand.rates.DemandModel.background_rates`), so the day's setting is that mean
  over the day and a slice's the mean over its hours; every 15-min slot then gets the rate it
  has in the calibrated 05–08 h run scaled by its records.
Outside 05–08 h there are no observed speeds: the volume there is this extrapolation.
"""

from __future__ import annotations

import json
import multiprocessing
import resource
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cosim.scenario import DEFAULT_SCENARIO, PROJECT_ROOT, Scenario, load_scenario
from sumo_net.cli import ArgumentParser

DAY_SCENARIO = PROJECT_ROOT / "scenarios" / "shenzhen_day.toml"
#: the hours of day (from, to) of the observed speeds the background is calibrated on
CALIBRATION_HOURS = (5, 8)


@dataclass(frozen=True)
class DayProfile:
    """Per hour of day (index 0 = 00:00–01:00): trip records, requests, background veh/h."""

    records: np.ndarray
    requests_per_hour: np.ndarray
    background_veh_h: np.ndarray

    def slice_overrides(self, start_hour: int, hours: int) -> list[str]:
        """``--set`` options (for ``scenarios/shenzhen_day.toml``) running hours ``start_hour``
        to ``start_hour + hours`` of the day (wrapping past midnight)."""
        if not (0 <= start_hour < 24 and 1 <= hours <= 24):
            raise ValueError(f"a slice starts at an hour in 0..23 and lasts 1..24 hours "
                             f"(got {start_hour}, {hours})")
        at = (start_hour + np.arange(hours)) % 24
        per_hour = ", ".join(f"{r:.1f}" for r in self.requests_per_hour[at])
        return [f"demand.start_hour={start_hour}", f"demand.requests_per_hour=[{per_hour}]",
                f"background.vehicles_per_hour={self.background_veh_h[at].mean():.10g}",
                f"duration_s={hours * 3600.0:g}"]


def day_profile(pickup_s: np.ndarray, requests_in_window: float, window_veh_h: float,
                window: tuple[int, int] = CALIBRATION_HOURS) -> DayProfile:
    """The module docstring's profile from the records' pickup times (s after midnight):
    ``requests_in_window`` requests over the ``window`` hours, ``window_veh_h`` their mean
    background volume, every other hour in proportion to its records."""
    counts = np.bincount((np.asarray(pickup_s) // 3600).astype(int) % 24, minlength=24)
    inside = counts[window[0]:window[1]]
    if inside.sum() == 0:
        raise ValueError(f"no trip record starts between {window[0]:02d}:00 and "
                         f"{window[1]:02d}:00: nothing to scale the day by")
    return DayProfile(counts, requests_in_window * counts / inside.sum(),
                      window_veh_h * counts / inside.mean())


def default_profile() -> DayProfile:
    """The profile of the Shenzhen data, scaled to the default scenario's 05–08 h figures."""
    from cosim.demand.rates import estimate_demand
    from cosim.worlds import resolve_net
    from sumo_net.network import load_network

    base = load_scenario(DEFAULT_SCENARIO)
    if base.demand.start_hour != CALIBRATION_HOURS[0] or base.duration_s != 3 * 3600.0:
        raise ValueError("the default scenario no longer covers 05–08 h: rescale the day")
    net = load_network(resolve_net(base).parent)
    model = estimate_demand(net)
    return day_profile(model.profile_pickup_s, float(sum(base.demand.requests_per_hour)),
                       base.background.vehicles_per_hour)


def profile_table(p: DayProfile) -> str:
    lines = [f"{'hour':>5}  {'records':>7}  {'requests/h':>10}  {'background veh/h':>16}"]
    for h in range(24):
        lines.append(f"{h:02d}:00  {p.records[h]:7d}  {p.requests_per_hour[h]:10.1f}  "
                     f"{p.background_veh_h[h]:16.1f}")
    lines.append(f"{'day':>5}  {p.records.sum():7d}  {p.requests_per_hour.sum():10.1f}  "
                 f"{p.background_veh_h.mean():16.1f} (mean)")
    return "\n".join(lines)


# -- the benchmark ------------------------------------------------------------------------------
def _rss_mb() -> float:
    """Resident memory now (MB), not the peak: what shows whether memory stays flat."""
    with open("/proc/self/statm") as f:
        pages = int(f.read().split()[1])
    return pages * resource.getpagesize() / 2**20


def _heap_mb() -> float | None:
    """MB in use in malloc's heap (glibc's ``mallinfo2().uordblks``): SUMO's objects and
    numpy's small arrays; not what malloc holds freed (which resident memory counts), not the
    large blocks malloc maps on their own (``hblkhd``) and not Python's own object arenas;
    None where the C library is not glibc 2.33+."""
    import ctypes

    class MallInfo2(ctypes.Structure):
        _fields_ = [(name, ctypes.c_size_t) for name in (
            "arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks", "uordblks",
            "fordblks", "keepcost")]

    try:
        mallinfo2 = ctypes.CDLL("libc.so.6").mallinfo2
    except (OSError, AttributeError):
        return None
    mallinfo2.restype = MallInfo2
    return mallinfo2().uordblks / 2**20


def _cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def _timed_run(scenario: Scenario, out: str, sample_s: float) -> dict:
    """One run with a sample (wall, CPU, SUMO's step time, requests issued, resident memory)
    at every ``sample_s`` of simulated time, taken by wrapping the run's step."""
    import cosim.run as run_module

    samples: list[dict] = []  # the first one: before the first step
    step = run_module._step

    own = {"wall_s": 0.0, "cpu_s": 0.0}  # the samples' own cost, kept out of the intervals

    def sample(controller) -> dict:
        wall, cpu = time.perf_counter(), _cpu_s()
        past_stops = getattr(controller.world, "past_stops", None)
        row = {"sim_s": controller.world.time_s, "wall_s": wall - own["wall_s"],
               "cpu_s": cpu - own["cpu_s"],
               "sumo_s": getattr(controller.world, "step_wall_s", 0.0) or 0.0,
               "issued": controller.issued, "rss_mb": _rss_mb(), "heap_mb": _heap_mb(),
               "past_stops": past_stops() if past_stops else None}
        own["wall_s"] += time.perf_counter() - wall
        own["cpu_s"] += _cpu_s() - cpu
        return row

    def sampled(controller, screenshot):
        if not samples:
            samples.append(sample(controller))
        step(controller, screenshot)
        if controller.world.time_s >= len(samples) * sample_s - 1e-9:
            samples.append(sample(controller))

    run_module._step = sampled
    c0 = _cpu_s()
    try:
        summary = run_module.run(scenario, Path(out), run_dir=Path(out) / "run").summary
    finally:
        run_module._step = step
    rows = [{"sim_s": s["sim_s"],
             **{k: s[k] - p[k] for k in ("wall_s", "cpu_s", "sumo_s", "issued")},
             **{k: s[k] for k in ("rss_mb", "heap_mb", "past_stops")}}
            for p, s in zip(samples, samples[1:], strict=False)]
    return {"status": summary.get("status"), "setup_s": summary.get("setup_time_s"),
            "loop_wall_s": summary.get("wall_time_s"), "cpu_s": _cpu_s() - c0,
            "peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
            "requests": summary.get("requests"), "answer_rate_pct": summary.get("answer_rate_pct"),
            "plan_ms_p95": summary.get("plan_ms_p95"),
            "failed_checks": summary.get("failed_checks"), "teleports": summary.get("teleports"),
            "taxis_put_back": summary.get("taxis_put_back", 0),
            "lost": summary.get("status_counts", {}).get("lost", 0),
            "completed": summary.get("completed"), "samples": rows}


def bench_day(scenario: Scenario, sample_s: float = 3600.0) -> dict:
    """:func:`_timed_run` in a fresh process (its own peak memory), in a temporary folder."""
    from cosim.experiments.bench import in_pool_worker

    ctx = multiprocessing.get_context("spawn")
    with tempfile.TemporaryDirectory() as tmp, ctx.Pool(1) as pool:
        out = pool.apply(in_pool_worker, (_timed_run, scenario, tmp, sample_s))
    out["start_hour"] = scenario.demand.start_hour
    return out


def bench_table(r: dict) -> str:
    """One line per sample: clock time, wall and CPU seconds, SUMO's and the controller's part,
    requests issued, resident memory, malloc's heap in use (:func:`_heap_mb`) and the stops
    SUMO keeps of its taxis' pasts (``-``: not known); then the totals."""
    lines = [f"{'hour':>5}  {'wall s':>7}  {'cpu s':>7}  {'sumo s':>7}  {'ctrl s':>7}  "
             f"{'requests':>8}  {'rss MB':>7}  {'heap MB':>7}  {'past stops':>10}"]
    start = r["start_hour"] * 3600.0
    prev = 0.0
    for s in r["samples"]:
        t = int((start + prev) // 60) % (24 * 60)
        prev = s["sim_s"]
        lines.append(f"{t // 60:02d}:{t % 60:02d}  {s['wall_s']:7.1f}  {s['cpu_s']:7.1f}  "
                     f"{s['sumo_s']:7.1f}  {s['wall_s'] - s['sumo_s']:7.1f}  {s['issued']:8d}  "
                     f"{s['rss_mb']:7.0f}  "
                     + (f"{s['heap_mb']:7.0f}" if s.get("heap_mb") is not None else f"{'-':>7}")
                     + "  " + (f"{s['past_stops']:10d}" if s.get("past_stops") is not None
                               else f"{'-':>10}"))
    lines.append(f"status {r['status']}: set-up {r['setup_s']:.1f} s, loop {r['loop_wall_s']:.1f} s "
                 f"wall, CPU {r['cpu_s']:.1f} s, peak {r['peak_mb']:.0f} MB, "
                 f"{r['requests']} requests, plan p95 {r['plan_ms_p95']} ms"
                 + (f", {r['taxis_put_back']} taxis put back ({r['lost']} trips lost)"
                    if r.get("taxis_put_back") else ""))
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = ArgumentParser(prog="python -m cosim.experiments.day",
                            description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    for name, text in (("profile", "the day's profile and a slice's --set options"),
                       ("bench", "run a slice of the day and time every simulated hour")):
        p = sub.add_parser(name, help=text)
        p.add_argument("--start", type=int, default=0, help="first hour of day (default 0)")
        p.add_argument("--hours", type=int, default=24, help="hours to run (default 24)")
        p.add_argument("--json", action="store_true", help="print JSON")
    b = sub.choices["bench"]
    b.add_argument("--world", default=None, help="sumo (the scenario's default) or sumo-meso")
    b.add_argument("--policy", default=None)
    b.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                   help="any further scenario override (repeatable)")
    b.add_argument("--sample-s", type=float, default=3600.0,
                   help="simulated seconds between samples (default 3600: by hour of day)")
    a = parser.parse_args(argv)
    profile = default_profile()
    try:
        overrides = profile.slice_overrides(a.start, a.hours)
    except ValueError as exc:
        parser.error(str(exc))
    if a.command == "profile":
        if a.json:
            print(json.dumps({"records": profile.records.tolist(),
                              "requests_per_hour": profile.requests_per_hour.tolist(),
                              "background_veh_h": profile.background_veh_h.tolist(),
                              "overrides": overrides}, indent=2))
            return 0
        print(profile_table(profile))
        where = DAY_SCENARIO.relative_to(PROJECT_ROOT)
        print(f"\nhours {a.start:02d}:00 + {a.hours} h: --config {where} "
              + " ".join(f"--set '{o}'" for o in overrides))
        return 0
    extra = [f"world={a.world}"] * bool(a.world) + [f"policy={a.policy}"] * bool(a.policy)
    scenario = load_scenario(DAY_SCENARIO, [*overrides, *extra, *a.set])
    result = bench_day(scenario, a.sample_s)
    print(json.dumps(result, indent=2) if a.json else bench_table(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
