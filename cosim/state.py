"""The controller's plain state: what happened to each request, each taxi's view, run totals.

Plain data only (no world, no scenario): the decision step reads it, the apply step and the
recorder update it."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np

from cosim.demand.source import Request
from cosim.matching import PartialStage


class TripStatus(StrEnum):
    """Where a request is in its life; from ``completed`` on, final states."""

    PENDING = "pending"  #: not yet issued
    WAITING = "waiting"  #: in the matching pool
    ASSIGNED = "assigned"  #: matched, taxi on its way
    RIDING = "riding"  #: aboard
    COMPLETED = "completed"  #: dropped off
    CANCELLED = "cancelled"  #: nobody took it within T_m
    WAITING_AT_END = "waiting_at_end"  #: still in the pool when the run ended
    ASSIGNED_AT_END = "assigned_at_end"  #: matched, not yet picked up at the end
    RIDING_AT_END = "riding_at_end"  #: aboard when the run ended
    #: its pick-up and drop-off are one point (in SUMO: a ride within one edge, mid-edge to
    #: mid-edge), which SUMO's taxi device cannot serve: never offered to a taxi, not answered
    ZERO_LENGTH = "zero_length"
    #: aboard or matched when SUMO took its taxi out of the simulation (a jam teleport at
    #: heavy load): the trip ends there, the taxi is put back empty
    LOST = "lost"


@dataclass
class Trip:
    """What happened to one request."""

    request: Request
    status: TripStatus = TripStatus.PENDING
    reservation: str = ""
    depart_pos_m: float = 0.0
    arrival_pos_m: float = 0.0
    taxi: int = -1
    match_time_s: float = float("nan")
    pickup_time_s: float = float("nan")
    dropoff_time_s: float = float("nan")
    odometer_pickup_m: float = float("nan")
    odometer_dropoff_m: float = float("nan")
    direct_m: float = float("nan")  # RoadGraph.direct_distance_m
    ride_bound_m: float = float("nan")  # the ride the rules allow (α × direct, or as pooled)
    predicted_ride_m: float = float("nan")  # at the last route decision (plan or pooling)
    predicted_pickup_s: float = float("nan")  # the matched taxi's ETA at the match
    eta_unscaled_s: float = float("nan")  # that ETA on T̂ alone (empty taxis: for learning)
    shared: bool = False
    # the partial-taxi stage at the last step it had a partial taxi to check (else all zero)
    partial: PartialStage | None = None
    partial_stage_steps: int = 0  # how many steps it reached that stage


@dataclass
class TaxiState:
    """The controller's view of one taxi."""

    id: str
    group: str = ""  # its taxi group (fleet.groups); "" the fleet is one
    aboard: list[int] = field(default_factory=list)  # trip indices
    to_pick: list[int] = field(default_factory=list)
    pooled: bool = False  # a second rider joined during the current occupied spell
    planned_route: list[int] = field(default_factory=list)  # SUMO route of the current plan
    planned_route_start: int = 0  # the world's route index of planned_route[0]
    replan_at_s: float = float("inf")  # proposed-aware: when to plan the route again
    dispatch_order: list[str] = field(default_factory=list)  # reservations, in stop order
    km_by_occupancy: np.ndarray = field(default_factory=lambda: np.zeros(3))

    @property
    def is_empty(self) -> bool:
        return not self.aboard and not self.to_pick

    @property
    def is_partial(self) -> bool:
        """One rider aboard, nobody to fetch, not yet pooled: can take a second rider."""
        return len(self.aboard) == 1 and not self.to_pick and not self.pooled

    @property
    def is_dropping_last(self) -> bool:
        return len(self.aboard) == 1 and not self.to_pick and self.pooled


@dataclass
class PhaseClock:
    """CPU seconds of this process per phase of the step (timing.json), lap by lap."""

    cpu_s: dict[str, float] = field(default_factory=dict)
    _last: float = 0.0

    def start(self) -> None:
        self._last = time.process_time()

    def lap(self, phase: str) -> None:
        """Book the CPU time since the last lap (or start) to ``phase``."""
        now = time.process_time()
        self.cpu_s[phase] = self.cpu_s.get(phase, 0.0) + now - self._last
        self._last = now


@dataclass
class StepCounters:
    """Running totals the records and the summary read."""

    teleports: int = 0
    max_aboard: int = 0
    refused_routes: int = 0
    taxis_put_back: int = 0  #: taxis SUMO took out and the world put back
    planner_errors: int = 0
    plan_times_ms: list[float] = field(default_factory=list)
    plan_cpu_ms: list[float] = field(default_factory=list)  #: the same plans' CPU time
    clock: PhaseClock = field(default_factory=PhaseClock)
