"""The run files' schema, shared by the simulation and :mod:`analysis`: columns, statuses and the
model versions (which runs are what the code simulates today). A plain module that imports
nothing of cosim (``analysis`` may import it and nothing else of cosim)."""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Callable
from enum import StrEnum
from pathlib import Path

#: Scenario fields added after published runs were made, with the value those runs ran at (the
#: field's default, tested equal to cosim.scenario's): the analysis fills them in, so an older run
#: groups with newer runs at the default and apart from runs that set the field.
ADDED_FIELD_DEFAULTS: dict[str, float | str | tuple] = {
    "demand.min_ride_m": 0.0, "matching.order": "empty-first",
    "demand.wind_down_s": 0.0, "matching.partial_search": "nearest-feasible",
    "matching.partial_radius": "none",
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
                     "dropoff_time_s", "end_time_s", "wait_s", "ride_distance_m",
                     "predicted_ride_m", "direct_distance_m", "detour_ratio"],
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
    wait = float(scenario.get("matching", {}).get("max_wait_s", 300.0))
    parts = [f"SUMO's {policy.removeprefix('sumo-')} dispatcher, period "
             f"{float(sd.get('period_s', 10.0)):g} s",
             f"T_w {wait:g} s (offered to SUMO once an empty taxi is within it)"
             if sd.get("max_wait") else "no T_w (SUMO bounds no wait; T_m still cancels)"]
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


# -- model versions -----------------------------------------------------------------------------

#: What a run simulates for a given scenario, as a number kept in every summary.json. Bump it
#: when a change alters the outcome of a run (the same scenario and seed giving other requests,
#: routes or metrics): the sweep then redoes complete runs of an older version instead of
#: skipping them, and the analysis warns when it mixes versions.
#: 1: up to commit 01500bc. 2: a stop less than the taxi's braking distance ahead is behind it.
#: 3: one direct distance and one budget: the planner's budget is planner.budget_factor × the
#: rider's direct distance (internal lanes included), else the shortest drivable route.
#: 4: in SUMO, the competition term n(i) reads a partial taxi's remaining planned route from the
#: taxi's edge on (SUMO keeps driven edges in front of a replaced route; the paper world is as in 3).
#: 5: sumo-meso only: the odometer follows the pass of an edge the taxi's route is on (a route
#: round the block holds edges twice; before, a second pass could add the loop once more).
#: 6: sumo and sumo-meso: a request whose pick-up and drop-off are one point (a ride within one
#: edge, mid-edge to mid-edge) is recorded as zero_length and never offered to a taxi (SUMO's
#: taxi device merged the two stops into one where the rider never alighted).
#: 7: sumo and sumo-meso: the default world is the calibrated one (background.calibrated: per-edge
#: speed limits fitted to the observed speeds, sumo_net/shenzhen_calibration.csv).
MODEL_VERSION = 7

WORLDS = ("sumo", "sumo-meso", "paper")
#: the worlds a version changed, where it left the others as they were (any other version
#: changed them all): a run is outdated only when a later version changed its world
CHANGED_WORLDS: dict[int, tuple[str, ...]] = {5: ("sumo-meso",), 6: ("sumo", "sumo-meso"),
                                              7: ("sumo", "sumo-meso")}


def _has_a_ride_within_one_edge(run_dir: Path) -> bool:
    """Whether the run's requests.csv holds a request whose two ends are on one edge (in the
    SUMO worlds, one point); a run folder without a readable requests.csv counts as holding one."""
    try:
        with open(run_dir / "requests.csv", newline="", encoding="utf-8") as f:
            return any(r["origin_edge"] == r["destination_edge"] for r in csv.DictReader(f))
    except (OSError, KeyError, ValueError, csv.Error):  # ValueError: not UTF-8
        return True


def _on_the_default_network(run_dir: Path) -> bool:
    """Whether the run drove the default Shenzhen network (its scenario's ``net`` empty), the one
    version 7 calibrated; a run folder whose summary.json does not say counts as one."""
    try:
        doc = json.loads((run_dir / "summary.json").read_text(encoding="utf-8"))
        return not doc["scenario"]["net"]
    except (OSError, ValueError, KeyError, TypeError):
        return True


#: the versions that changed only the runs holding what they are about, with the test on a run
#: folder that says whether they changed it (the runs without it came out byte for byte the same)
CHANGED_RUNS: dict[int, Callable[[Path], bool]] = {6: _has_a_ride_within_one_edge,
                                                   7: _on_the_default_network}
#: a run folder written back from a published study (``analysis restore``): no CSV records,
#: but, under ``unchanged_by``, the versions of CHANGED_RUNS that the publish found had left
#: the run as it was (read while the run's files were there)
RESTORED_FILE = "restored.json"


def _unchanged_when_published(run_dir: Path) -> set[int]:
    try:
        doc = json.loads((run_dir / RESTORED_FILE).read_text(encoding="utf-8"))
        return {int(v) for v in doc.get("unchanged_by", [])}
    except (OSError, ValueError, TypeError, AttributeError):
        return set()


def _changed(version: int, run_dir: Path) -> bool:
    return version not in _unchanged_when_published(run_dir) and CHANGED_RUNS[version](run_dir)


def unchanged_by(model_version: int, world: str, run_dir: Path) -> list[int]:
    """The later versions of :data:`CHANGED_RUNS` that changed some runs of ``world`` and left
    the run in ``run_dir`` (made by ``model_version``) as it was: what a published study keeps
    so that its restored runs, which lack the files the tests read, stay current."""
    return [v for v in sorted(CHANGED_RUNS) if v > model_version
            and world in CHANGED_WORLDS.get(v, WORLDS) and not _changed(v, run_dir)]


def current_version(world: str) -> int:
    """The oldest model version whose runs of ``world`` are all what the code simulates today."""
    for version in range(MODEL_VERSION, 1, -1):
        if world in CHANGED_WORLDS.get(version, WORLDS):
            return version
    return 1


def is_current(model_version: int, world: str, run_dir: Path | None = None) -> bool:
    """Whether a run of ``world`` made by ``model_version`` is what the code simulates today;
    with its ``run_dir``, a version that changed only some runs (:data:`CHANGED_RUNS`) asks
    the run's files whether it is one of them."""
    try:
        model_version = int(model_version)
    except (TypeError, ValueError):
        return False
    if not 1 <= model_version <= MODEL_VERSION:
        return False
    for version in range(model_version + 1, MODEL_VERSION + 1):
        if world in CHANGED_WORLDS.get(version, WORLDS):
            if version not in CHANGED_RUNS or run_dir is None \
                    or _changed(version, Path(run_dir)):
                return False
    return True
