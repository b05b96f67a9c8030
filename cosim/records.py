"""Append-only CSV records of a run, with fixed columns (units in the names).

Each writer flushes after every row so an interrupted run leaves complete rows on disk.
"""

from __future__ import annotations

import csv
from collections.abc import Callable
from dataclasses import dataclass, fields, is_dataclass
from operator import attrgetter
from pathlib import Path


@dataclass(frozen=True)
class RequestRow:
    """One row of requests.csv: a request at its end (served, cancelled or open at the end)."""

    request_id: str
    request_time_s: float
    origin_junction: str
    destination_junction: str
    origin_edge: str
    destination_edge: str
    shares: bool
    status: str
    taxi: str  #: "" if never matched
    match_time_s: float
    predicted_pickup_s: float
    pickup_time_s: float
    dropoff_time_s: float
    #: when it took its final status: dropped off, cancelled, lost, or the run's end
    end_time_s: float
    wait_s: float
    shared: bool
    ride_distance_m: float
    predicted_ride_m: float
    direct_distance_m: float
    detour_ratio: float
    ride_bound_m: float
    partial_stage_steps: int
    # the partial-taxi stage at the last step it had one (None: never reached it)
    partial_taxis: int | None = None
    partial_failed_a_alpha: int | None = None
    partial_failed_b_alpha: int | None = None
    partial_best_a_slack_m: float | None = None


@dataclass(frozen=True)
class PlanRow:
    """One row of plans.csv: a route decision for a taxi with one rider (None: not applicable)."""

    time_s: float
    taxi: str
    request_id: str
    policy: str
    backend: str
    status: str
    plan_time_ms: float
    probabilities_ms: float
    solve_ms: float
    J: float | None
    J_shortest: float | None
    objective: float | None
    length_m: float
    shortest_length_m: float
    edges: str  #: SUMO edge ids, space-separated
    applied: bool
    refusal: str
    direct_distance_m: float
    ride_budget_m: float
    planned_ride_m: float
    ride_slack_m: float
    kind: str  #: pickup, replan or replan_kept
    plan_cpu_ms: float  #: the process's CPU time over the plan (plan_time_ms: wall-clock)


@dataclass(frozen=True)
class NetworkRow:
    """One row of network.csv: the network and the fleet every ``record_interval_s``."""

    time_s: float
    accumulation_veh: float
    space_mean_speed_mps: float
    planner_speed_mps: float
    mfd_speed_mps: float
    teleports_total: int
    taxis_empty: int
    taxis_one_aboard: int
    taxis_two_aboard: int
    requests_waiting: int
    requests_total: int
    completed_total: int
    cancelled_total: int
    taxi_km_empty: float
    taxi_km_one: float
    taxi_km_two: float
    eta_factor: float


@dataclass(frozen=True)
class EdgeSpeedRow:
    """One row of edge_speeds.csv: an edge's mean vehicles and speed over an interval."""

    time_s: float
    edge: str
    vehicles_mean: float
    speed_mps: float


def columns(row_type) -> list[str]:
    return [f.name for f in fields(row_type)]


REQUEST_COLUMNS = columns(RequestRow)
PLAN_COLUMNS = columns(PlanRow)
NETWORK_COLUMNS = columns(NetworkRow)
EDGE_SPEED_COLUMNS = columns(EdgeSpeedRow)
TAXI_DISTANCE_COLUMNS = ["taxi", "km_empty", "km_one_aboard", "km_two_aboard", "km_total",
                         "odometer_km"]
POSITION_COLUMNS = ["time_s", "taxi", "x_m", "y_m", "edge", "aboard", "state"]
#: taxi states in positions.csv, numbered as SUMO's taxi device does (1 = fetching, 2 = riders)
TAXI_STATES = ("empty", "pickup", "occupied", "pickup_occupied")


class CsvLog:
    """One CSV file with a fixed header, appended row by row."""

    def __init__(self, path: Path, columns: list[str]):
        self.path = path
        self.columns = columns
        self._column_set = frozenset(columns)
        self._file = path.open("w", newline="", encoding="utf-8")
        self._rows = csv.writer(self._file)  # the dialect csv.DictWriter writes with
        self._fields: dict[type, Callable] = {}  # a row dataclass's values getter, once checked
        self._rows.writerow(columns)
        self._file.flush()

    def write(self, row) -> None:
        """One row: a dict by column, or a row dataclass (its fields are the columns)."""
        self._rows.writerow(self._values(row))
        self._file.flush()

    def write_many(self, rows) -> None:
        self._rows.writerows([self._values(row) for row in rows])
        self._file.flush()

    def write_lists(self, rows) -> None:
        """Rows given as values in column order."""
        fmt = _fmt
        self._rows.writerows([[fmt(v) for v in row] for row in rows])
        self._file.flush()

    def _values(self, row) -> list:
        fmt = _fmt
        if isinstance(row, dict):
            extra = row.keys() - self._column_set
            if extra:  # as csv.DictWriter(extrasaction="raise") refuses them
                raise ValueError("dict contains fields not in fieldnames: "
                                 + ", ".join(repr(x) for x in extra))
            return [fmt(row.get(k, "")) for k in self.columns]
        getter = self._fields.get(type(row))
        if getter is None:
            if not is_dataclass(row):
                raise TypeError(f"a row is a dict or a row dataclass, not {type(row).__name__}")
            names = [f.name for f in fields(row)]  # its fields are the columns, in order
            if names != self.columns:
                raise ValueError(f"{type(row).__name__} fields are not the columns "
                                 f"of {self.path.name}")
            getter = self._fields[type(row)] = attrgetter(*names)
        return [fmt(v) for v in getter(row)]

    def close(self) -> None:
        if not self._file.closed:
            self._file.close()


class PositionLog(CsvLog):
    """positions.csv: every taxi's position every ``interval_s`` of simulated time (first at
    ``interval_s``, as network.csv): network x/y (m, as junctions.csv), SUMO road id, riders
    aboard and state as the controller knows them at that moment (the counts of network.csv)."""

    def __init__(self, path: Path, interval_s: float):
        super().__init__(path, POSITION_COLUMNS)
        self.interval_s = interval_s
        self._next_s = interval_s

    def due(self, now: float) -> bool:
        return now + 1e-9 >= self._next_s

    def record(self, now: float, snap, xy, taxis) -> None:
        """One row per taxi of ``snap`` (a TaxiSnapshot) at ``xy`` (the world's
        ``positions_xy()``) with ``taxis`` (the controller's TaxiStates, same order)."""
        self._next_s += self.interval_s
        self.write_lists([
            (now, tx.id, round(x, 2), round(y, 2), road, len(tx.aboard),
             TAXI_STATES[bool(tx.to_pick) + 2 * bool(tx.aboard)])
            for tx, (x, y), road in zip(taxis, xy.tolist(), snap.road, strict=True)])


def _fmt(v):
    if isinstance(v, float):
        return "" if v != v else f"{v:.6g}" if abs(v) < 1e15 else repr(v)
    if v is None:
        return ""
    return v
