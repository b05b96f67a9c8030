"""The ride-pooling controller: one step is observe → decide → apply once → advance → record.

1. observe   one snapshot of the world (:class:`cosim.observe.StepSnapshot`): who boarded and
             who arrived, distances by occupancy, new reservations;
2. decide    on plain data, in this order: requests whose time has come become persons;
             :func:`cosim.matching.match` decides on the pool (FCFS: the nearest empty taxi
             within T_w, else the nearest partially occupied taxi that keeps both riders within
             α, else wait; cancel after T_m), and its decisions are booked; then the policy
             (:mod:`cosim.policy`) routes every taxi that just picked up its first rider, and
             every partially occupied taxi due for a re-plan, each plan seeing the routes
             planned before it in the step as values (:func:`cosim.planning.decide_route`);
3. apply     every decision of the step goes to the world at once, in the order it was made
             (:func:`cosim.actions.apply_actions`: a refused route falls back to the shortest
             path and the refusal is recorded);
4. advance   the world one step;
5. record    :class:`cosim.recorder.Recorder`: edge samples (T̂), network and edge figures.
"""

from __future__ import annotations

import logging
from collections import deque
from typing import Any

import numpy as np

from cosim.actions import Action, RemovePassenger, SetRoute, apply_actions
from cosim.booking import (
    alight,
    board,
    book_empty,
    book_pool,
    issue_request,
    lose_taxis,
    waiting_of,
)
from cosim.demand.source import Request
from cosim.eta import EtaFactor, PickupRoutes
from cosim.kinds import MatchOrder, PartialRadius, PartialSearch
from cosim.matching import (
    AssignEmpty,
    Cancel,
    Decision,
    MatchParams,
    PartialChecked,
    PartialStage,
    Pool,
    Waiting,
    match,
)
from cosim.observe import StepSnapshot, junction_links_by_index
from cosim.planning import PlannerInputs, PlanView, RouteAsk, RoutePlan, decide_route
from cosim.policy import RoutingPolicy
from cosim.recorder import Recorder
from cosim.state import StepCounters, TaxiState, Trip, TripStatus
from cosim.world import World
from sumo_net.network import Network
from sumo_net.shortest import RoadGraph

log = logging.getLogger(__name__)


#: the state a request still open when the run ends is recorded in
AT_END = {TripStatus.WAITING: TripStatus.WAITING_AT_END,
          TripStatus.ASSIGNED: TripStatus.ASSIGNED_AT_END,
          TripStatus.RIDING: TripStatus.RIDING_AT_END}


def match_settings(scenario, policy: RoutingPolicy) -> dict[str, Any]:
    """The keyword settings of :class:`~cosim.matching.MatchParams` but the step's clock: the
    scenario's matching rule, with the policy's pooling and match order."""
    order = policy.match_order or scenario.matching.order
    return dict(
        max_wait_s=scenario.matching.max_wait_s, max_pool_s=scenario.matching.max_pool_s,
        alpha=scenario.matching.alpha, detour_rule=scenario.matching.detour_rule,
        pooling=policy.pools and scenario.fleet.capacity >= 2,
        pool_first=order is MatchOrder.POOL_FIRST,
        partial_nearest_only=scenario.matching.partial_search is PartialSearch.NEAREST,
        partial_within_wait=scenario.matching.partial_radius is PartialRadius.D_M)


def fleet_starts(net: Network, rng: np.random.Generator, size: int) -> list[int]:
    """Start edges of ``size`` taxis: edges of at least 20 m drawn uniformly at random."""
    candidates = np.flatnonzero(net.edge_length_m >= 20.0)
    return rng.choice(candidates, size=size, replace=True).tolist()


def taxi_groups(fleet, n: int) -> list[str]:
    """The groups of taxi0 … taxi(n-1): dealt to ``fleet.groups`` in their order ("" all of
    them without groups, or past the groups' sizes)."""
    groups = [name for name, size in fleet.groups for _ in range(size)]
    return (groups + [""] * n)[:n]


class Controller:
    """Drives a :class:`~cosim.world.World` with a routing policy under the scenario's
    matching rule (module docstring). ``trusted``: the policy is a built-in (a user's own
    policy has its routes checked)."""

    def __init__(self, scenario, net: Network, graph: RoadGraph, world: World,
                 requests: list[Request], rates_at, policy: RoutingPolicy, recorder: Recorder,
                 rng: np.random.Generator, trusted: bool = True):
        self.s = scenario
        self.net = net
        self.graph = graph
        self.world = world
        self.rates_at = rates_at  # time_s -> csr matrix of λ (requests/s), for the planner
        self.policy = policy
        self.trusted = trusted
        self.recorder = recorder
        self.rng = rng
        self.trips = [Trip(r) for r in sorted(requests, key=lambda r: r.time_s)]
        self.issued = 0  #: requests issued so far (trips[:issued])
        self.issuing = True  #: False in a wind-down: no request is issued any more
        self.window_end_s: float | None = None  #: when the demand window ended (wind-down)
        self.by_person: dict[str, int] = {}
        self.pool: deque[int] = deque()
        self.taxis: list[TaxiState] = []
        self.counters = StepCounters()
        self.tt = recorder.tt
        self.routes = PickupRoutes(graph, self.tt)
        self.eta = EtaFactor(scenario.matching.eta_learning_pickups)
        self.start_edges = np.zeros(0, dtype=int)
        self.junction_links = junction_links_by_index(net, world.junction_links)
        self.inserted_at_s = np.zeros(0)  # when the world inserted each taxi (NaN: not yet)
        self._booked_waiting: dict[int, Waiting] = {}  # matching's view of booked requests
        self._route_arrays: dict[int, tuple[list[int], np.ndarray]] = {}  # StepSnapshot's
        self._just_picked: list[int] = []
        factor = scenario.planner.budget_factor
        assert factor is not None  # the scenario resolves it to matching.alpha
        self.budget_factor = float(factor)
        self.match_params = match_settings(scenario, policy)

    # -- set-up ----------------------------------------------------------------------------
    def add_fleet(self, edges: list[int] | None = None) -> None:
        """Insert the fleet: on the given edges (at their start), or on edges of at least 20 m
        drawn uniformly at random, at a random position; each taxi of its :func:`taxi_groups`."""
        starts, pos = (fleet_starts(self.net, self.rng, self.s.fleet.size), "random") \
            if edges is None else (edges, "0")
        for k, (e, group) in enumerate(zip(starts, taxi_groups(self.s.fleet, len(starts)),
                                           strict=True)):
            self.world.add_taxi(f"taxi{k}", str(self.net.edge_ids[e]), pos, group=group)
            self.taxis.append(TaxiState(f"taxi{k}", group=group))
        self.recorder.add_fleet(self.taxis)
        self.start_edges = np.asarray(starts, dtype=int)
        self.inserted_at_s = np.full(len(self.taxis), np.nan)

    # -- the step --------------------------------------------------------------------------
    def step(self) -> None:
        """One control step (module docstring)."""
        clock = self.counters.clock
        clock.start()
        now = self.world.time_s
        snap = self.observe(now)
        clock.lap("observe")
        actions = self.inject(now)
        actions += self.match(now, snap)
        clock.lap("match")
        plans = self.plan(now, snap)
        clock.lap("plan")
        actions += [SetRoute(taxi=d.taxi, edges=tuple(d.edges or ()),
                             prefix=tuple(snap.route_prefix(d.taxi)),
                             stop_gap_m=float(snap.taxis.brake_gap_m[d.taxi]),
                             fallback=tuple(d.fallback), planned=True)
                    for d, _ in plans if d.send]
        refusals = apply_actions(self.world, actions, self.taxis, self.graph, self.counters)
        sent = iter(refusals[len(refusals) - sum(d.send for d, _ in plans):])
        for d, ask in plans:
            self._book_plan(now, d, ask, next(sent) if d.send else None)
        clock.lap("apply")
        self.world.step()
        clock.lap("world")
        self.recorder.after_step(self.world.time_s, self.world, self.taxis, self.trips,
                                 len(self.pool), self.issued, self.eta.value)
        clock.lap("record")

    # 1. observe ----------------------------------------------------------------------------
    def read_world(self, now: float) -> tuple[StepSnapshot, set[int], set[str]]:
        """The world's snapshot, with insertions, distances and the rider peak booked; the
        taxis whose rider count changed or one of whose riders arrived (only those need their
        riders read: a swap in one step shows in ``arrived``), and the arrived persons."""
        taxis = self.world.taxis()
        self._book_removed_taxis(now)
        self.inserted_at_s[taxis.in_network & np.isnan(self.inserted_at_s)] = now
        aboard = self.aboard_counts()
        self.recorder.account_distance(taxis, aboard)
        self.counters.max_aboard = max(self.counters.max_aboard, int(taxis.persons.max(initial=0)))
        changed = set(np.flatnonzero(taxis.persons != aboard).tolist())
        arrived = set(self.world.arrived_passengers())
        for person in arrived:
            t = self.by_person.get(person)
            if t is not None and self.trips[t].taxi >= 0:
                changed.add(self.trips[t].taxi)
        snap = StepSnapshot(taxis, self.net, self.start_edges, self.junction_links,
                            lambda k: self.world.route(self.taxis[k].id), self._route_arrays)
        return snap, changed, arrived

    def _book_removed_taxis(self, now: float) -> None:
        self.counters.taxis_put_back += lose_taxis(
            self.world.removed_taxis(), self.taxis, self.trips,
            lambda trip: self.recorder.request(trip, self.taxis, now), now)

    def observe(self, now: float) -> StepSnapshot:
        snap, changed, arrived = self.read_world(now)
        odometer = snap.taxis.odometer_m
        for k in sorted(changed):
            taxi = self.taxis[k]
            if taxi.is_empty:
                continue
            riders = set(self.world.riders(taxi.id))
            for t in list(taxi.to_pick):
                trip = self.trips[t]
                if trip.request.id in riders or trip.request.id in arrived:
                    self._picked_up(k, t, now, odometer[k])
            for t in list(taxi.aboard):
                if self.trips[t].request.id not in riders:
                    self.dropped_off(k, t, now, odometer[k])
        for person, res in self.world.new_reservations().items():
            booked = self.by_person.get(person)
            if booked is not None:
                self.trips[booked].reservation = res
        return snap

    def aboard_counts(self) -> np.ndarray:
        return np.array([len(tx.aboard) for tx in self.taxis], dtype=int)

    def _picked_up(self, k: int, t: int, now: float, odometer: float) -> None:
        trip = self.trips[t]
        first = board(self.taxis[k], trip, t, self.trips, now, odometer)
        if np.isfinite(trip.eta_unscaled_s):
            self.eta.learn(now - trip.match_time_s, trip.eta_unscaled_s)
        if first:
            self._just_picked.append(k)

    def dropped_off(self, k: int, t: int, now: float, odometer: float) -> None:
        alight(self.taxis[k], self.trips[t], t, now, odometer)
        self.recorder.request(self.trips[t], self.taxis, now)

    # 2. decide: requests, matching, routes -------------------------------------------------
    def inject(self, now: float) -> list[Action]:
        """Requests whose time has come enter the pool (as persons of the world); one from a
        point to itself is recorded as zero_length and never offered to a taxi."""
        trips = self.trips
        actions: list[Action] = []
        while self.issuing and self.issued < len(trips) \
                and trips[self.issued].request.time_s <= now:
            t = self.issued
            self.issued += 1
            add = issue_request(trips[t], self.world.pickup_fraction,
                                self.world.dropoff_fraction, self.graph, self.s.matching.alpha)
            if add is None:
                self.recorder.request(trips[t], self.taxis, now)
                continue
            actions.append(add)
            self.by_person[add.person] = t
            self.pool.append(t)
        return actions

    def decide_matching(self, now: float, snap: StepSnapshot) -> list[Decision]:
        """The matcher's decisions on the pool (:func:`cosim.matching.match`, plain data)."""
        self.routes.refresh()
        if not self.pool:
            return []
        params = MatchParams(now_s=now, eta_factor=self.eta.value, **self.match_params)
        pool = [self._waiting(t) for t in self.pool]
        fleet = snap.fleet(self.taxis, self.trips)
        if fleet.empty or fleet.partial:  # the ETAs of the booked requests, in one batch
            self.routes.prefetch([w.origin_edge for w in pool if w.booked
                                  and now - w.request_time_s < params.max_pool_s])
        return match(pool, fleet, self.routes, params)

    def match(self, now: float, snap: StepSnapshot) -> list[Action]:
        """Book the matcher's decisions in their order; the world's part of them, as actions."""
        decisions = self.decide_matching(now, snap)
        actions: list[Action] = []
        gone = set()
        for d in decisions:
            trip = self.trips[d.trip]
            if isinstance(d, Cancel):
                gone.add(d.trip)
                trip.status = TripStatus.CANCELLED
                actions.append(RemovePassenger(trip.request.id))
                self.recorder.request(trip, self.taxis, now)
            elif isinstance(d, AssignEmpty):
                gone.add(d.trip)
                trip.predicted_pickup_s = now + d.eta_s * self.eta.value
                trip.eta_unscaled_s = d.eta_s
                actions += book_empty(self.taxis[d.taxi], d.taxi, trip, d.trip, now, snap,
                                      self.routes, self.graph)
            elif isinstance(d, PartialChecked):
                trip.partial_stage_steps += 1
                if d.stage is not None:
                    trip.partial = d.stage
                elif trip.partial is None:
                    trip.partial = PartialStage(taxis=0, failed_a=0, failed_b=0, best_a_slack_m=np.nan)
            elif isinstance(d, Pool):
                gone.add(d.trip)
                actions += book_pool(d, self.taxis[d.taxi], self.trips, now, snap, self.graph,
                                     self.eta.value)
        self.pool = deque(t for t in self.pool if t not in gone)
        for t in gone:
            self._booked_waiting.pop(t, None)
        return actions

    def _waiting(self, t: int) -> Waiting:
        w = self._booked_waiting.get(t) or waiting_of(self.trips[t], t)
        if w.booked:  # nothing of a booked request in the pool changes any more
            self._booked_waiting[t] = w
        return w

    def plan(self, now: float, snap: StepSnapshot) -> list[tuple[RoutePlan, RouteAsk]]:
        """The policy's routes: every taxi that just picked up its first rider (unless pooled
        while fetching it: the pooled route stands), then every partially occupied taxi due for
        a re-plan; each plan sees the routes planned before it in this step."""
        interval = self.policy.replan_interval_s
        asks = []
        picked, self._just_picked = self._just_picked, []
        for k in picked:
            taxi = self.taxis[k]
            if len(taxi.aboard) != 1 or taxi.to_pick:
                continue
            asks.append(snap.route_ask(k, self.trips[taxi.aboard[0]], replan=False))
            if interval > 0:
                taxi.replan_at_s = now + interval
        if interval > 0:
            for k, taxi in enumerate(self.taxis):
                if taxi.is_partial and taxi.planned_route and now + 1e-9 >= taxi.replan_at_s:
                    taxi.replan_at_s = now + interval
                    asks.append(snap.route_ask(k, self.trips[taxi.aboard[0]], replan=True))
        planned: dict[int, list[int]] = {}
        plans = []
        for ask in asks:
            view = PlanView(now_s=now, graph=self.graph, alpha=self.s.matching.alpha,
                            budget_factor=self.budget_factor,
                            detour_rule=self.s.matching.detour_rule,
                            inputs=self._planner_inputs(now, snap, ask.taxi, planned))
            d = decide_route(ask, view, self.policy, self.trusted)
            if d is None:
                continue
            if d.ride_bound_m is not None:
                trip = self.trips[self.taxis[d.taxi].aboard[0]]
                trip.ride_bound_m = max(trip.ride_bound_m, d.ride_bound_m)
            if d.planner_error:
                self.counters.planner_errors += 1
            if d.edges is None:
                continue  # a re-plan whose planner failed: the route stands
            if d.send:
                planned[d.taxi] = snap.route_prefix(d.taxi) + d.edges
            plans.append((d, ask))
        return plans

    def _planner_inputs(self, now: float, snap: StepSnapshot, k: int,
                        planned: dict[int, list[int]]) -> PlannerInputs:
        """The planner's inputs for taxi k, computed when a policy asks for them: λ now, the
        other taxis (with the routes ``planned`` earlier in this step), T̂, the network speed."""
        def inputs() -> tuple[Any, Any, Any, float]:
            fleet = snap.planner_fleet(k, self.taxis, self.trips, self.eta.value, planned,
                                       self.world.keeps_driven_edges)
            return self.rates_at(now), fleet, self.tt.edge_time_s, self.tt.network_speed_mps
        return inputs

    def _book_plan(self, now: float, d: RoutePlan, ask: RouteAsk, refusal: str | None) -> None:
        """A plan applied: book the ride it predicts and log its row."""
        taxi = self.taxis[d.taxi]
        trip = self.trips[taxi.aboard[0]]
        self.counters.plan_times_ms.append(d.plan_ms)
        self.counters.plan_cpu_ms.append(d.plan_cpu_ms)
        route = taxi.planned_route
        if ask.edge in route:  # the part from the taxi's position on
            trip.predicted_ride_m = (ask.ridden_m + self.graph.route_ride_length(
                route[route.index(ask.edge):], ask.pos_m, trip.arrival_pos_m))
        self.recorder.plan(now, d, ask, taxi, refusal)

    def riders_open(self) -> bool:
        """Whether some issued request still waits, is on its way to a taxi or rides."""
        open_ = (TripStatus.WAITING, TripStatus.ASSIGNED, TripStatus.RIDING)
        return any(t.status in open_ for t in self.trips[:self.issued])

    def finish(self) -> None:
        """Book the last step's distance; write the requests still open with their end state."""
        end_s = float("nan")  # unknown if the world cannot be read
        try:
            end_s = self.world.time_s
            taxis = self.world.taxis()
            self._book_removed_taxis(end_s)  # taken out in the last step
            self.recorder.account_distance(taxis, self.aboard_counts())
        except Exception as exc:  # the world may be the reason the run stopped
            log.warning("could not read the final taxi state: %s", exc)
        for trip in self.trips[:self.issued]:
            if trip.status in AT_END:
                trip.status = AT_END[trip.status]
                self.recorder.request(trip, self.taxis, end_s)
