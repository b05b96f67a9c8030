"""The run files' schema, shared by the simulation and :mod:`analysis`: a plain module that
imports nothing of cosim (``analysis`` may import it and nothing else of cosim)."""

from __future__ import annotations

import math
from enum import StrEnum

#: Scenario fields added after published runs were made, with the value those runs ran at (the
#: field's default, tested equal to cosim.scenario's): the analysis fills them in, so an older run
#: groups with newer runs at the default and apart from runs that set the field.
ADDED_FIELD_DEFAULTS: dict[str, float | str | tuple] = {
    "demand.min_ride_m": 0.0, "matching.order": "empty-first",
    # the [sumo] section: left out of scenario.toml and summary.json at its defaults
    "sumo.route_files": (), "sumo.additional_files": (), "sumo.extra_args": (),
    "sumo.dispatch_params": "", "sumo.taxi_params": ()}

#: Columns each record must have (a subset of what cosim writes; extra columns are fine).
COLUMNS = {
    "requests.csv": ["request_id", "request_time_s", "status", "match_time_s", "pickup_time_s",
                     "dropoff_time_s", "wait_s", "shared", "ride_distance_m", "predicted_ride_m",
                     "direct_distance_m", "detour_ratio"],
    "plans.csv": ["time_s", "taxi", "request_id", "policy", "backend", "status", "plan_time_ms",
                  "J", "J_shortest", "length_m", "shortest_length_m", "edges", "applied"],
    "network.csv": ["time_s", "accumulation_veh", "space_mean_speed_mps", "planner_speed_mps",
                    "taxis_empty", "taxis_one_aboard", "taxis_two_aboard"],
    "edge_speeds.csv": ["time_s", "edge", "vehicles_mean", "speed_mps"],
    "taxi_distance.csv": ["taxi", "km_empty", "km_one_aboard", "km_two_aboard"],
}

#: Columns that hold numbers (empty = not applicable); reading a record refuses anything else.
NUMERIC_COLUMNS = {
    "requests.csv": ["request_time_s", "match_time_s", "predicted_pickup_s", "pickup_time_s",
                     "dropoff_time_s", "wait_s", "ride_distance_m", "predicted_ride_m",
                     "direct_distance_m", "detour_ratio"],
    "plans.csv": ["time_s", "plan_time_ms", "plan_cpu_ms", "probabilities_ms", "solve_ms", "J",
                  "J_shortest", "objective", "length_m", "shortest_length_m"],
    "network.csv": ["time_s", "accumulation_veh", "space_mean_speed_mps", "planner_speed_mps",
                    "mfd_speed_mps", "teleports_total", "taxis_empty", "taxis_one_aboard",
                    "taxis_two_aboard", "requests_waiting", "requests_total", "completed_total",
                    "cancelled_total", "taxi_km_empty", "taxi_km_one", "taxi_km_two",
                    "eta_factor"],
    "edge_speeds.csv": ["time_s", "vehicles_mean", "speed_mps"],
    "taxi_distance.csv": ["km_empty", "km_one_aboard", "km_two_aboard", "km_total",
                          "odometer_km"],
}

#: scenario fields (dotted) that name input files: a run id hashes what each file contains, and
#: summary.json keeps the digests under ``inputs`` (only for runs that set one of them)
INPUT_FILE_FIELDS = ("net", "demand.trips_csv", "demand.persons_file", "sumo.route_files",
                     "sumo.additional_files")

def baseline_label(scenario: dict) -> str | None:
    """How SUMO is configured for a ``sumo-*`` baseline (a resolved scenario as summary.json
    holds it), for tables: "period 10 s, no T_w, ..."; None for our own policies."""
    policy = str(scenario.get("policy", ""))
    if not policy.startswith("sumo-"):
        return None
    sd = scenario.get("sumo_dispatch", {})
    parts = [f"SUMO's {policy.removeprefix('sumo-')} dispatcher, period "
             f"{float(sd.get('period_s', 10.0)):g} s",
             "no T_w (SUMO bounds no wait; T_m still cancels)"]
    if policy == "sumo-greedyShared":
        alpha = float(scenario.get("matching", {}).get("alpha", 1.2))
        parts.append(f"relLossThreshold {alpha - 1:g}, absLossThreshold "
                     f"{float(sd.get('abs_loss_threshold_s', 300.0)):g} s")
    params = scenario.get("sumo", {}).get("dispatch_params", "")
    if params:
        parts.append(f"params {params}")
    return ", ".join(parts)


#: the paper's five metrics, as summary.json names them
METRICS = ("answer_rate_pct", "avg_wait_s", "shared_orders", "shared_km", "empty_km")


def jsonable(o):
    """NaN/inf → None, so the JSON files are strict JSON."""
    if isinstance(o, dict):
        return {k: jsonable(v) for k, v in o.items()}
    if isinstance(o, list | tuple):
        return [jsonable(v) for v in o]
    if isinstance(o, float) and not math.isfinite(o):
        return None
    return o


class RunStatus(StrEnum):
    """A run's ``status`` in summary.json (the first five) and in a sweep's study.csv (all)."""

    RUNNING = "running"  #: still stepping, or killed without a word
    COMPLETE = "complete"
    INTERRUPTED = "interrupted"  #: Ctrl-C / SIGTERM; what it wrote is kept
    FAILED = "failed"  #: an exception (traceback in ``error``)
    CHECK_FAILED = "check_failed"  #: an end-of-run invariant did not hold
    PENDING = "pending"  #: a sweep point not run yet
    TIMEOUT = "timeout"  #: the sweep stopped it after ``timeout_s``
    LOST = "lost"  #: its dask worker died
    MISSING = "missing"  #: no summary.json where the run should be
    OUTDATED = "outdated"  #: complete under an older cosim.MODEL_VERSION
