"""``measured`` vs ``mfd`` travel times: prediction errors and the paper's metrics.

Runs are paired when their scenarios differ only in ``travel_time.mode`` (and the seed: runs
of the same seed form a pair; the interval of a difference is the paired Student-t interval
over the seeds both modes have). The MFD parameters (``travel_time.mfd_*``) are not compared:
a measured run does not use them. What the outputs allow to measure, per run:

- **ride distance**: ``requests.csv`` ``predicted_ride_m`` (the ride length of the route the
  controller chose at the last route decision, pick-up or pooling) vs ``ride_distance_m``
  (odometer from pick-up to drop-off), completed requests; the error is (predicted −
  realised) and its absolute value relative to the realised distance.
- **ride time, network-speed approximation**: ``predicted_ride_m`` divided by
  ``network.csv`` ``planner_speed_mps`` of the last minute before the pick-up, vs the realised
  ``dropoff_time_s − pickup_time_s``. In ``mfd`` mode this is the planner's own T̂ (one network
  speed); in ``measured`` mode the planner uses per-edge speeds, which are not recorded, so
  this is an approximation there.
- **network travel-time error**: per minute, the travel time implied by the planner's network
  speed vs by SUMO's measured space-mean speed, T_pred / T_real − 1 = v_real / v_pred − 1.
- **match → pick-up time**: realised ``pickup_time_s − match_time_s``; the matching predicted it
  to be at most T_w (``matching.max_wait_s``) but the prediction itself is not recorded, so
  the share of pick-ups that took longer than T_w is the measurable error.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd

from analysis.runs import Run, RunError, flatten, scenario_key
from analysis.table import METRICS, MeanCI, mean_ci, metric_value

MODES = ("measured", "mfd")


@dataclass(frozen=True)
class ErrorMetric:
    key: str
    heading: str
    fmt: str


ERROR_METRICS: tuple[ErrorMetric, ...] = (
    ErrorMetric("ride_distance_error_m", "ride distance: predicted − realised (m)", ".1f"),
    ErrorMetric("ride_distance_abs_error_pct", "ride distance: |error| / realised (%)", ".2f"),
    ErrorMetric("ride_time_error_pct", "ride time (network speed): predicted / realised − 1 (%)",
                ".1f"),
    ErrorMetric("ride_time_abs_error_pct", "ride time (network speed): |error| (%)", ".1f"),
    ErrorMetric("network_time_error_pct", "network travel time, planner vs SUMO: error (%)", ".1f"),
    ErrorMetric("network_time_abs_error_pct", "network travel time: |error| (%)", ".1f"),
    ErrorMetric("match_to_pickup_s", "match → pick-up, realised mean (s)", ".1f"),
    ErrorMetric("match_to_pickup_p95_s", "match → pick-up, realised p95 (s)", ".1f"),
    ErrorMetric("pickup_over_tw_pct", "pick-ups later than T_w after the match (%)", ".2f"),
)


def prediction_errors(run: Run) -> dict[str, float]:
    """The run's prediction-error figures (see the module docstring), keyed as ERROR_METRICS."""
    req = run.read_csv("requests.csv", "the measured-vs-mfd comparison")
    net = run.read_csv("network.csv", "the measured-vs-mfd comparison")
    out: dict[str, float] = {}
    done = req[req.status == "completed"].copy()
    d = done.dropna(subset=["predicted_ride_m", "ride_distance_m"])
    d = d[d.ride_distance_m > 0]
    err = d.predicted_ride_m - d.ride_distance_m
    out["ride_distance_error_m"] = float(err.mean()) if len(d) else math.nan
    out["ride_distance_abs_error_pct"] = float((err.abs() / d.ride_distance_m).mean() * 100) \
        if len(d) else math.nan
    t = d.assign(ride_s=d.dropoff_time_s - d.pickup_time_s).dropna(subset=["pickup_time_s"])
    t = t[t.ride_s > 0].astype({"pickup_time_s": float}).sort_values("pickup_time_s")
    speeds = (net[["time_s", "planner_speed_mps"]].dropna().astype({"time_s": float})
              .sort_values("time_s"))
    if len(t) and len(speeds):
        m = pd.merge_asof(t, speeds, left_on="pickup_time_s", right_on="time_s",
                          direction="backward")
        m["planner_speed_mps"] = m["planner_speed_mps"].fillna(speeds.planner_speed_mps.iloc[0])
        rel = m.predicted_ride_m / m.planner_speed_mps / m.ride_s - 1.0
        out["ride_time_error_pct"] = float(rel.mean() * 100)
        out["ride_time_abs_error_pct"] = float(rel.abs().mean() * 100)
    else:
        out["ride_time_error_pct"] = out["ride_time_abs_error_pct"] = math.nan
    n = net.dropna(subset=["space_mean_speed_mps", "planner_speed_mps"])
    n = n[(n.space_mean_speed_mps > 0) & (n.planner_speed_mps > 0)]
    rel = n.space_mean_speed_mps / n.planner_speed_mps - 1.0
    out["network_time_error_pct"] = float(rel.mean() * 100) if len(n) else math.nan
    out["network_time_abs_error_pct"] = float(rel.abs().mean() * 100) if len(n) else math.nan
    picked = req.dropna(subset=["match_time_s", "pickup_time_s"])
    wait = (picked.pickup_time_s - picked.match_time_s).to_numpy(float)
    tw = float(run.scenario.get("matching", {}).get("max_wait_s", 300.0))
    out["match_to_pickup_s"] = float(wait.mean()) if len(wait) else math.nan
    out["match_to_pickup_p95_s"] = float(np.percentile(wait, 95)) if len(wait) else math.nan
    out["pickup_over_tw_pct"] = float((wait > tw).mean() * 100) if len(wait) else math.nan
    return out


@dataclass(frozen=True)
class ComparedValue:
    """One figure under both modes and the paired difference mfd − measured."""

    heading: str
    fmt: str
    measured: MeanCI
    mfd: MeanCI
    difference: MeanCI


@dataclass(frozen=True)
class ModeComparison:
    """Runs of one scenario under both travel-time modes."""

    label: str
    measured: tuple[Run, ...]
    mfd: tuple[Run, ...]
    paired_seeds: tuple[int, ...]
    paper_metrics: tuple[ComparedValue, ...]
    errors: tuple[ComparedValue, ...]


#: Used only by the mfd mode (in a measured run they feed nothing but the logged column
#: network.csv mfd_speed_mps), so a measured run is paired with mfd runs whatever they hold.
MFD_FIELDS = ("travel_time.mfd_free_speed_mps", "travel_time.mfd_jam_accumulation",
              "travel_time.mfd_min_speed_mps")


def _mfd_params(run: Run) -> tuple:
    flat = flatten(run.scenario)
    return tuple(flat.get(f) for f in MFD_FIELDS)


def mode_groups(runs: Sequence[Run]) -> list[tuple[list[Run], list[Run]]]:
    """Groups of runs whose scenarios differ only in travel_time.mode (and seed; the mfd-only
    parameters ``MFD_FIELDS`` are ignored), with runs of both modes: (measured runs, mfd runs),
    one group per distinct set of mfd parameters."""
    groups: dict[str, list[Run]] = {}
    for r in runs:
        groups.setdefault(scenario_key(r, ("travel_time.mode", "seed", *MFD_FIELDS)), []).append(r)
    out: list[tuple[list[Run], list[Run]]] = []
    for members in groups.values():
        meas = [r for r in members if r.mode == "measured"]
        by_params: dict[tuple, list[Run]] = {}
        for r in members:
            if r.mode == "mfd":
                by_params.setdefault(_mfd_params(r), []).append(r)
        if meas:
            out.extend((meas, mfd) for mfd in by_params.values())
    return out


def _compare(values_meas: dict[int, float], values_mfd: dict[int, float], heading: str,
             fmt: str) -> ComparedValue:
    common = sorted(set(values_meas) & set(values_mfd))
    diff = [values_mfd[s] - values_meas[s] for s in common]
    return ComparedValue(heading, fmt, mean_ci(list(values_meas.values())),
                         mean_ci(list(values_mfd.values())), mean_ci(diff))


def compare_modes(runs: Sequence[Run]) -> list[ModeComparison]:
    """Every measured-vs-mfd comparison among ``runs``; :class:`RunError` if there is none."""
    groups = mode_groups(runs)
    if not groups:
        modes = sorted({r.mode for r in runs})
        raise RunError("no runs that differ only in travel_time.mode among the "
                       f"{len(runs)} run(s) given (modes present: {', '.join(modes)}); run the "
                       "same scenario with --travel-time measured and --travel-time mfd")
    out = []
    for meas, mfd in groups:
        flat = flatten(meas[0].scenario)
        vf, nj, vmin = _mfd_params(mfd[0])
        label = (f"{flat.get('policy')}, fleet {flat.get('fleet.size')}, "
                 f"{float(flat.get('duration_s', 0)) / 3600:g} h; mfd v_free = {vf:g} m/s, "
                 f"n_jam = {nj:g} veh, v_min = {vmin:g} m/s")
        m_seed = {r.seed: r for r in meas}
        f_seed = {r.seed: r for r in mfd}
        paper = tuple(
            _compare({s: metric_value(r, m) for s, r in m_seed.items()},
                     {s: metric_value(r, m) for s, r in f_seed.items()}, m.heading, m.fmt)
            for m in METRICS)
        em = {s: prediction_errors(r) for s, r in m_seed.items()}
        ef = {s: prediction_errors(r) for s, r in f_seed.items()}
        errors = tuple(
            _compare({s: e[x.key] for s, e in em.items()}, {s: e[x.key] for s, e in ef.items()},
                     x.heading, x.fmt) for x in ERROR_METRICS)
        out.append(ModeComparison(label, tuple(meas), tuple(mfd),
                                  tuple(sorted(set(m_seed) & set(f_seed))), paper, errors))
    return out


def format_comparison(comparisons: Sequence[ModeComparison], fmt: str = "text") -> str:
    """Text, Markdown or CSV of the comparisons."""
    lines: list[str] = []
    if fmt == "csv":
        lines.append("scenario,section,quantity,measured_mean,measured_ci95_half,measured_n,"
                     "mfd_mean,mfd_ci95_half,mfd_n,diff_mean,diff_ci95_half,diff_n")
        for c in comparisons:
            for section, vals in (("metrics", c.paper_metrics), ("prediction", c.errors)):
                for v in vals:
                    cells = [c.label, section, v.heading]
                    for x in (v.measured, v.mfd, v.difference):
                        cells += [_num(x.mean), _num(x.half_width), str(x.n)]
                    lines.append(",".join(f'"{s}"' if "," in s else s for s in cells))
        return "\n".join(lines) + "\n"
    for c in comparisons:
        head = ["quantity", "measured", "mfd", "mfd − measured"]
        rows = [[v.heading, v.measured.format(v.fmt), v.mfd.format(v.fmt),
                 v.difference.format(v.fmt)] for v in c.paper_metrics + c.errors]
        title = (f"{c.label}: {len(c.measured)} measured and {len(c.mfd)} mfd run(s), paired "
                 f"seeds {', '.join(map(str, c.paired_seeds)) or 'none'} "
                 "(mean ± 95 % CI half-width)")
        if fmt == "markdown":
            lines += [f"**{title}**", "", "| " + " | ".join(head) + " |",
                      "| --- | ---: | ---: | ---: |"]
            lines += ["| " + " | ".join(r) + " |" for r in rows]
        else:
            w = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(head)]
            lines += [title, "  ".join(h.ljust(w[0]) if i == 0 else h.rjust(w[i])
                                       for i, h in enumerate(head)), "-" * (sum(w) + 6)]
            lines += ["  ".join(x.ljust(w[0]) if i == 0 else x.rjust(w[i])
                                for i, x in enumerate(r)) for r in rows]
        lines.append("")
    lines.append("prediction errors: see `python -m analysis mfd-compare --help` for what each "
                 "compares (ride time uses the planner's network speed, exact only in mfd mode)")
    return "\n".join(lines) + "\n"


def _num(x: float) -> str:
    return "" if not math.isfinite(x) else f"{x:.6g}"
