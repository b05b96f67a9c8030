"""The ride-pooling controller: FCFS matching, capacity-2 pooling, en-route planning.

One call of :meth:`Controller.step` does, in this order:

1. read state      taxi positions, odometers, who boarded and who arrived (SUMO snapshot);
2. inject          requests whose time has come become SUMO persons with a taxi ride;
3. match (FCFS)    :func:`cosim.matching.match` decides on plain data (the pool, where every
                   taxi is, who is empty or partial): each waiting request, oldest first:
                   nearest empty taxi (by travel time) within T_w, else the nearest partially
                   occupied taxi that keeps both riders within α (``matching.detour_rule``),
                   else it waits; after T_m it cancels. The decisions (values) are then
                   applied in their order: bookings, and dispatches and routes to the world;
4. plan            :func:`cosim.planning.plan_route` decides on plain data: every taxi that
                   just picked up its first passenger gets its route to that passenger's
                   destination (planner for ``proposed`` and ``proposed-aware``, within
                   ``planner.budget_factor`` × the rider's direct distance; shortest path
                   otherwise); ``proposed-aware`` also plans every partially occupied taxi
                   again every ``planner.replan_interval_s`` (plans.csv ``kind``);
5. apply           each decision goes to SUMO as it is made (:meth:`_apply_route`: a refused
                   route falls back to the shortest path and the refusal is recorded), so a
                   taxi planned later in the step sees the routes planned before it;
6. advance SUMO    one step;
7. record          distances by occupancy every step, network and edge figures every interval.
"""

from __future__ import annotations

import logging
from collections import OrderedDict, deque
from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np

from cosim.demand.source import Request
from cosim.matching import (
    AssignEmpty,
    Cancel,
    Decision,
    Fleet,
    MatchParams,
    PartialChecked,
    PartialStage,
    Pool,
    Rider,
    Waiting,
    match,
)
from cosim.planning import PlanAsk, PlanSettings, RoutePlan, plan_route
from cosim.records import CsvLog, NetworkRow, PlanRow, PositionLog, RequestRow
from cosim.routing import RoadGraph
from cosim.scenario import MatchOrder, Policy, Scenario
from cosim.traveltime import TravelTimes
from cosim.world import TaxiSnapshot, World
from sumo_net.network import Network

log = logging.getLogger(__name__)

#: targets whose fastest routes are kept (48 kB each on Shenzhen), the least recently used
#: dropped first
TIMES_TO_CACHE_SIZE = 512


class TripStatus(StrEnum):
    """Where a request is in its life; the last five are final states."""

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


@dataclass(frozen=True)
class _TimesTo:
    """Fastest routes to one edge: seconds from the end of every edge to the end of the target
    (the target's own entry: round the block from its end back to it, ``cycle_s``), the next
    edge on the way, and the first edge of that way round the block."""

    target: int
    to_end_s: np.ndarray
    next_edge: np.ndarray
    cycle_s: float
    cycle_via: int

    @classmethod
    def compute(cls, graph: RoadGraph, reverse_time_graph, target: int) -> _TimesTo:
        seconds, nxt = graph.times_to(target, reverse_time_graph, with_next=True)
        nxt = nxt.astype(np.int32)
        succ = graph.net.successors_of(target)
        if len(succ) == 0:
            cycle_s, via = float("inf"), -1
        else:
            # the arc target -> s sits at [s, target] of the transposed graph
            loop = np.array([reverse_time_graph[s, target] for s in succ]) + seconds[succ]
            i = int(np.argmin(loop))
            cycle_s, via = float(loop[i]), int(succ[i])
        seconds[target] = cycle_s  # a taxi on the target goes round the block to reach it
        return cls(target, seconds, nxt, cycle_s, via)

    def path_from(self, edge: int, behind: bool = False) -> list[int]:
        """Edges from ``edge`` to the target, both included; ``behind``: the taxi is on the
        target past the point it must reach, so the route goes round the block."""
        route = [edge]
        if edge == self.target:
            if not behind:
                return route
            route.append(self.cycle_via)
        while route[-1] != self.target:
            nxt = int(self.next_edge[route[-1]])
            if nxt < 0:
                raise ValueError(f"edge {route[-1]} cannot reach edge {self.target}")
            route.append(nxt)
        return route


class _Routes:
    """:class:`cosim.matching.Routes` on the controller's road graph and current T̂."""

    def __init__(self, controller: Controller):
        self.etas = controller.pickup_etas
        self.ride_lengths = controller.graph.ride_lengths


@dataclass
class StepCounters:
    """Running totals the records and the summary read."""

    teleports: int = 0
    max_aboard: int = 0
    refused_routes: int = 0
    planner_errors: int = 0
    plan_times_ms: list[float] = field(default_factory=list)
    plan_cpu_ms: list[float] = field(default_factory=list)  #: the same plans' CPU time


class Controller:
    """Drives a :class:`~cosim.world.World` with the scenario's policy."""

    def __init__(self, scenario: Scenario, net: Network, graph: RoadGraph, world: World,
                 requests: list[Request], rates_at, planner, logs: dict[str, CsvLog],
                 rng: np.random.Generator):
        self.s = scenario
        self.net = net
        self.graph = graph
        self.world = world
        self.rates_at = rates_at  # time_s -> csr matrix of λ (requests/s), for the planner
        self.planner = planner
        self.logs = logs
        self.rng = rng
        self.trips = [Trip(r) for r in sorted(requests, key=lambda r: r.time_s)]
        self._next_trip = 0
        self._by_person: dict[str, int] = {}
        self.pool: deque[int] = deque()
        self.taxis: list[TaxiState] = []
        self.counters = StepCounters()
        self.tt = TravelTimes(scenario.travel_time, net.edge_length_m, net.edge_speed_mps,
                              world.uniform_speed_mps)
        self._rev_time = graph.reverse_time_graph(self.tt.edge_time_s)
        self._rev_version = self.tt.version
        self._times_to_cache: OrderedDict[int, _TimesTo] = OrderedDict()
        self._booked_waiting: dict[int, Waiting] = {}  # matching's view of booked requests
        self._where_now: tuple[np.ndarray, np.ndarray, dict[int, list[int]]] | None = None
        self._last_odometer = np.zeros(0)
        self._km = np.zeros((0, 3))
        self._start_edges = np.zeros(0, dtype=int)
        self.inserted_at_s = np.zeros(0)  # when SUMO inserted each taxi (NaN: not yet)
        self._interval_n = np.zeros(net.n_edges)
        self._interval_nv = np.zeros(net.n_edges)
        self._interval_samples = 0
        self._last_sample: tuple[float, float] = (0.0, float("nan"))  # accumulation, speed
        self._next_sample_s = 0.0
        self._next_record_s = scenario.record_interval_s
        self._just_picked: list[int] = []
        # (actual, predicted on T̂) seconds from match to pickup of recent empty-taxi pickups
        self._pickup_times: deque[tuple[float, float]] = deque(
            maxlen=max(scenario.matching.eta_learning_pickups, 1))
        self.eta_factor = 1.0  # scales matching ETAs; see _learn_eta
        factor = scenario.planner.budget_factor
        assert factor is not None  # the scenario resolves it to matching.alpha
        self._plan_settings = PlanSettings(
            scenario.policy, factor, scenario.matching.alpha, scenario.matching.detour_rule,
            planner is not None and planner.params.budget_aware)

    # -- set-up ----------------------------------------------------------------------------
    def add_fleet(self, edges: list[int] | None = None) -> None:
        """Insert the fleet: on the given edges (at their start), or on edges of at least 20 m
        drawn uniformly at random, at a random position."""
        if edges is None:
            candidates = np.flatnonzero(self.net.edge_length_m >= 20.0)
            starts = self.rng.choice(candidates, size=self.s.fleet.size, replace=True).tolist()
            pos = "random"
        else:
            starts, pos = edges, "0"
        for k, e in enumerate(starts):
            taxi_id = f"taxi{k}"
            self.world.add_taxi(taxi_id, str(self.net.edge_ids[e]), pos)
            self.taxis.append(TaxiState(taxi_id))
        self._last_odometer = np.zeros(len(self.taxis))
        self._km = np.zeros((len(self.taxis), 3))  # km by occupancy; each taxi holds its row
        self._start_edges = np.asarray(starts, dtype=int)
        self.inserted_at_s = np.full(len(self.taxis), np.nan)
        for k, taxi in enumerate(self.taxis):
            taxi.km_by_occupancy = self._km[k]

    # -- the step --------------------------------------------------------------------------
    def step(self) -> None:
        """One control step; see the module docstring for the order."""
        now = self.world.time_s
        snap = self._read_state(now)
        self._inject(now)
        self._match(now, snap)
        self._plan(now, snap)
        if self.s.policy is Policy.PROPOSED_AWARE and self.s.planner.replan_interval_s > 0:
            self._replan(now, snap)
        self.world.step()
        self._record(self.world.time_s)

    # 1. read state -------------------------------------------------------------------------
    def _observe(self, now: float) -> tuple[TaxiSnapshot, set[int], set[str]]:
        """The world's snapshot, with insertions, distances and the rider peak booked; the
        taxis whose rider count changed or one of whose riders arrived (only those need their
        riders read: a swap in one step shows in ``arrived``), and the arrived persons."""
        snap = self.world.taxis()
        self.inserted_at_s[snap.in_network & np.isnan(self.inserted_at_s)] = now
        aboard = self._aboard_counts()
        self._account_distance(snap, aboard)
        self.counters.max_aboard = max(self.counters.max_aboard, int(snap.persons.max(initial=0)))
        changed = set(np.flatnonzero(snap.persons != aboard).tolist())
        arrived = set(self.world.arrived_passengers())
        for person in arrived:
            t = self._by_person.get(person)
            if t is not None and self.trips[t].taxi >= 0:
                changed.add(self.trips[t].taxi)
        return snap, changed, arrived

    def _read_state(self, now: float) -> TaxiSnapshot:
        self._where_now = None
        snap, changed, arrived = self._observe(now)
        for k in sorted(changed):
            taxi = self.taxis[k]
            if taxi.is_empty:
                continue
            riders = set(self.world.riders(taxi.id))
            for t in list(taxi.to_pick):
                trip = self.trips[t]
                if trip.request.id in riders or trip.request.id in arrived:
                    self._picked_up(k, t, now, snap.odometer_m[k])
            for t in list(taxi.aboard):
                trip = self.trips[t]
                if trip.request.id not in riders:
                    self._dropped_off(k, t, now, snap.odometer_m[k])
        for person, res in self.world.new_reservations().items():
            booked = self._by_person.get(person)
            if booked is not None:
                self.trips[booked].reservation = res
        return snap

    def _aboard_counts(self) -> np.ndarray:
        return np.array([len(tx.aboard) for tx in self.taxis], dtype=int)

    def _account_distance(self, snap: TaxiSnapshot, aboard: np.ndarray) -> None:
        """Distance since the last step, booked to the occupancy the taxi had during it; a taxi
        SUMO has not inserted yet has driven nothing."""
        delta = np.where(snap.in_network, snap.odometer_m - self._last_odometer, 0.0)
        self._last_odometer = np.where(snap.in_network, snap.odometer_m, self._last_odometer)
        self._km[np.arange(len(self.taxis)), np.minimum(aboard, 2)] += delta / 1000.0

    def _picked_up(self, k: int, t: int, now: float, odometer: float) -> None:
        taxi, trip = self.taxis[k], self.trips[t]
        taxi.to_pick.remove(t)
        taxi.dispatch_order.remove(trip.reservation)  # its first occurrence: the pickup
        first = not taxi.aboard
        taxi.aboard.append(t)
        trip.status = TripStatus.RIDING
        trip.pickup_time_s = now
        if np.isfinite(trip.eta_unscaled_s):
            self._learn_eta(now - trip.match_time_s, trip.eta_unscaled_s)
        trip.odometer_pickup_m = odometer
        if len(taxi.aboard) == 2:
            for other in taxi.aboard:
                self.trips[other].shared = True
        if first:
            self._just_picked.append(k)

    def _dropped_off(self, k: int, t: int, now: float, odometer: float) -> None:
        taxi, trip = self.taxis[k], self.trips[t]
        taxi.aboard.remove(t)
        if trip.reservation in taxi.dispatch_order:
            taxi.dispatch_order.remove(trip.reservation)
        trip.status = TripStatus.COMPLETED
        trip.dropoff_time_s = now
        trip.odometer_dropoff_m = odometer
        if taxi.is_empty:
            taxi.pooled = False
            taxi.planned_route = []
        self._write_request(trip)

    # 2. inject -----------------------------------------------------------------------------
    def _inject(self, now: float) -> None:
        trips = self.trips
        while self._next_trip < len(trips) and trips[self._next_trip].request.time_s <= now:
            t = self._next_trip
            self._next_trip += 1
            trip = self.trips[t]
            r = trip.request
            o, d = r.origin_edge, r.destination_edge
            trip.depart_pos_m = self.world.pickup_fraction * self.net.edge_length_m[o]
            trip.arrival_pos_m = self.world.dropoff_fraction * self.net.edge_length_m[d]
            trip.direct_m = self.graph.direct_distance_m(o, trip.depart_pos_m, d,
                                                         trip.arrival_pos_m)
            trip.ride_bound_m = self.s.matching.alpha * trip.direct_m
            if o == d and trip.arrival_pos_m == trip.depart_pos_m:
                trip.status = TripStatus.ZERO_LENGTH
                self._write_request(trip)
                continue
            self.world.add_passenger(r.id, str(self.net.edge_ids[o]), trip.depart_pos_m,
                                     str(self.net.edge_ids[d]), trip.arrival_pos_m)
            self._by_person[r.id] = t
            trip.status = TripStatus.WAITING
            self.pool.append(t)

    # 3. match ------------------------------------------------------------------------------
    def _position(self, k: int, snap: TaxiSnapshot) -> tuple[int, float]:
        """(edge index, position) of taxi k; on a junction, the start of the edge it enters."""
        edges, pos, _ = self._where(snap)
        return int(edges[k]), float(pos[k])

    def _route_prefix(self, k: int, snap: TaxiSnapshot) -> list[int]:
        """Edges a new route must start with: the edge behind the junction the taxi is on."""
        return self._where(snap)[2].get(k, [])

    def _where(self, snap: TaxiSnapshot) -> tuple[np.ndarray, np.ndarray, dict[int, list[int]]]:
        """Every taxi's (edge, position) and, for taxis on a junction, its route prefix: read
        once per step, before any dispatch of this step changes a taxi's SUMO route. A taxi
        not yet inserted is at the start of its start edge (it is never a candidate)."""
        if self._where_now is None:
            index = self.net.edge_index
            edges = np.empty(len(self.taxis), dtype=int)
            pos = snap.lane_pos_m.astype(float)
            prefixes: dict[int, list[int]] = {}
            for k, road in enumerate(snap.road):
                e = index.get(road)
                if not snap.in_network[k]:
                    e = int(self._start_edges[k])
                    pos[k] = 0.0
                elif e is None:  # on a junction: the edge it enters, at its start
                    route = self.world.route(self.taxis[k].id)
                    ri = int(snap.route_index[k])
                    e = index[route[min(ri + 1, len(route) - 1)]]
                    pos[k] = 0.0
                    if ri + 1 < len(route):
                        prefixes[k] = [index[route[ri]]]
                edges[k] = e
            self._where_now = (edges, pos, prefixes)
        return self._where_now

    def _match(self, now: float, snap: TaxiSnapshot) -> None:
        """Decide on the pool (:func:`cosim.matching.match`, on plain data), then apply the
        decisions in their order."""
        self._apply_matching(self._decide(now, snap), now, snap)

    def _decide(self, now: float, snap: TaxiSnapshot) -> list[Decision]:
        if self._rev_version != self.tt.version:
            self._rev_time = self.graph.reverse_time_graph(self.tt.edge_time_s)
            self._rev_version = self.tt.version
            self._times_to_cache.clear()
        if not self.pool:
            return []
        m = self.s.matching
        params = MatchParams(now, m.max_wait_s, m.max_pool_s, m.alpha, m.detour_rule,
                             self.s.policy is not Policy.NOSHARE and self.s.fleet.capacity >= 2,
                             self.eta_factor, m.order is MatchOrder.POOL_FIRST)
        pool = [self._waiting(t) for t in self.pool]
        return match(pool, self._fleet_view(snap), _Routes(self), params)

    def _waiting(self, t: int) -> Waiting:
        w = self._booked_waiting.get(t)
        if w is not None:
            return w
        trip = self.trips[t]
        r = trip.request
        w = Waiting(t, r.time_s, bool(trip.reservation), r.shares, r.origin_edge,
                    trip.depart_pos_m, r.destination_edge, trip.arrival_pos_m, trip.direct_m)
        if w.booked:  # nothing of a booked request in the pool changes any more
            self._booked_waiting[t] = w
        return w

    def _fleet_view(self, snap: TaxiSnapshot) -> Fleet:
        """Where every taxi is (:meth:`_where`), the empty ones in the network and the partial
        ones whose rider shares, with that rider."""
        edges, pos, _ = self._where(snap)
        in_network = snap.in_network.tolist()
        trips = self.trips
        empty = []
        partial = {}
        for k, tx in enumerate(self.taxis):
            if tx.is_empty:
                if in_network[k]:
                    empty.append(k)
            elif tx.is_partial and (a := trips[tx.aboard[0]]).request.shares:
                partial[k] = Rider(a.request.destination_edge, a.arrival_pos_m,
                                   snap.odometer_m[k] - a.odometer_pickup_m, a.direct_m)
        return Fleet(edges, pos, snap.brake_gap_m, tuple(empty), partial)

    def _apply_matching(self, decisions: list[Decision], now: float, snap: TaxiSnapshot) -> None:
        """Book and dispatch what matching decided, in its order; the rest stays in the pool."""
        gone = set()
        for d in decisions:
            trip = self.trips[d.trip]
            if isinstance(d, Cancel):
                gone.add(d.trip)
                self._cancel(trip)
            elif isinstance(d, AssignEmpty):
                gone.add(d.trip)
                trip.predicted_pickup_s = now + d.eta_s * self.eta_factor
                trip.eta_unscaled_s = d.eta_s
                self._assign_empty(d.taxi, d.trip, now, snap)
            elif isinstance(d, PartialChecked):
                trip.partial_stage_steps += 1
                if d.stage is not None:
                    trip.partial = d.stage
                elif trip.partial is None:
                    trip.partial = PartialStage(0, 0, 0, float("nan"))
            elif isinstance(d, Pool):
                gone.add(d.trip)
                self._pool_with_partial(d, now, snap)
        self.pool = deque(t for t in self.pool if t not in gone)
        for t in gone:
            self._booked_waiting.pop(t, None)

    def _times_to(self, edge: int) -> _TimesTo:
        """Fastest way from every edge to ``edge`` under the current T̂ (kept until T̂ changes,
        so a request waiting in the pool costs one Dijkstra per travel-time update, not per
        step)."""
        cache = self._times_to_cache
        found = cache.get(edge)
        if found is not None:
            cache.move_to_end(edge)
            return found
        if len(cache) >= TIMES_TO_CACHE_SIZE:  # T̂ may hold for a whole run (paper world)
            cache.popitem(last=False)
        found = cache[edge] = _TimesTo.compute(self.graph, self._rev_time, edge)
        return found

    def pickup_etas(self, w: Waiting, e: np.ndarray, pos: np.ndarray,
                    brake_gap_m: np.ndarray) -> np.ndarray:
        """Seconds for taxis at (e, pos) to reach w's pickup position along the fastest route
        (the route an empty taxi is then sent along)."""
        o = w.origin_edge
        tt = self._times_to(o)
        v = self.tt.edge_speed_mps
        length = self.net.edge_length_m
        back = (length[o] - w.pickup_pos_m) / v[o]
        # a taxi on the pickup edge past the pickup point, or too close to stop there, goes
        # round the block (tt.to_end_s): cycle time, not 0
        via_end = (length[e] - pos) / v[e] + tt.to_end_s[e] - back
        on_pickup_edge = e == o
        if not on_pickup_edge.any():
            return via_end
        ahead = on_pickup_edge & (w.pickup_pos_m - pos >= brake_gap_m)
        return np.where(ahead, (w.pickup_pos_m - pos) / v[o], via_end)

    def _learn_eta(self, actual_s: float, predicted_s: float) -> None:
        """Fold in one pickup by an empty taxi: the ETA factor becomes actual / predicted time
        from match to pickup over the last pickups (1 until 10 are seen, or when learning is
        off). T̂ misses what a dispatched taxi meets that the edge means do not show (stopping
        at the kerb, turns, lane changes onto its new route); the fleet's own pickups measure
        it."""
        self._pickup_times.append((actual_s, predicted_s))
        if self.s.matching.eta_learning_pickups and len(self._pickup_times) >= 10:
            actual, predicted = np.sum(self._pickup_times, axis=0)
            self.eta_factor = float(actual / predicted) if predicted > 0 else 1.0

    def _assign_empty(self, k: int, t: int, now: float, snap: TaxiSnapshot) -> None:
        taxi, trip = self.taxis[k], self.trips[t]
        trip.status, trip.taxi, trip.match_time_s = TripStatus.ASSIGNED, k, now
        taxi.to_pick.append(t)
        taxi.dispatch_order = [trip.reservation, trip.reservation]
        self.world.dispatch(taxi.id, taxi.dispatch_order)
        e, pos = self._position(k, snap)
        # to the pickup along the fastest route (what the ETA assumed), then the shortest ride
        to_pickup = self._times_to(trip.request.origin_edge).path_from(
            e, behind=e == trip.request.origin_edge
            and trip.depart_pos_m - pos < snap.brake_gap_m[k])
        ride = self.graph.path_through([self._pickup(trip), self._dropoff(trip)])
        self._apply_route(k, snap, to_pickup + ride[1:],
                          fallback=[(e, pos), self._pickup(trip), self._dropoff(trip)])

    def _pool_with_partial(self, d: Pool, now: float, snap: TaxiSnapshot) -> None:
        """Book request B on the partial taxi and dispatch it: B's pickup, then the drop-offs
        in the order matching chose."""
        trip, k = self.trips[d.trip], d.taxi
        taxi = self.taxis[k]
        a = self.trips[taxi.aboard[0]]
        a.predicted_ride_m, trip.predicted_ride_m = d.ride_a_m, d.ride_b_m
        a.ride_bound_m = d.bound_a_m
        trip.predicted_pickup_s = now + d.eta_s * self.eta_factor
        trip.status, trip.taxi, trip.match_time_s = TripStatus.ASSIGNED, k, now
        taxi.to_pick.append(d.trip)
        taxi.pooled = True
        first, second = (a, trip) if d.a_first else (trip, a)
        taxi.dispatch_order = [trip.reservation, first.reservation, second.reservation]
        self.world.dispatch(taxi.id, taxi.dispatch_order)
        self._apply_route(k, snap, self.graph.path_through(
            [self._position(k, snap), self._pickup(trip), self._dropoff(first),
             self._dropoff(second)], stop_gap_m=snap.brake_gap_m[k]))

    @staticmethod
    def _pickup(trip: Trip) -> tuple[int, float]:
        return trip.request.origin_edge, trip.depart_pos_m

    @staticmethod
    def _dropoff(trip: Trip) -> tuple[int, float]:
        return trip.request.destination_edge, trip.arrival_pos_m

    def _cancel(self, trip: Trip) -> None:
        trip.status = TripStatus.CANCELLED
        self.world.remove_passenger(trip.request.id)
        self._write_request(trip)

    # 4. plan -------------------------------------------------------------------------------
    def _plan(self, now: float, snap: TaxiSnapshot) -> None:
        picked, self._just_picked = self._just_picked, []
        for k in picked:
            taxi = self.taxis[k]
            if len(taxi.aboard) != 1 or taxi.to_pick:
                continue  # already pooled while fetching: the pooled route stands
            self._plan_taxi(k, now, snap)
            if self.s.policy is Policy.PROPOSED_AWARE and self.s.planner.replan_interval_s > 0:
                taxi.replan_at_s = now + self.s.planner.replan_interval_s

    def _replan(self, now: float, snap: TaxiSnapshot) -> None:
        """``proposed-aware``: every ``planner.replan_interval_s``, plan each partially
        occupied taxi again from where it is, with what is left of its rider's budget and the
        fleet as it is now. The price makes the plan the shortest route when the expected
        gain no longer pays for the detour; the budget (the rider's whole ride ≤
        budget_factor × direct, from the odometer) keeps the detour rule."""
        interval = self.s.planner.replan_interval_s
        for k, taxi in enumerate(self.taxis):
            if not (taxi.is_partial and taxi.planned_route and now + 1e-9 >= taxi.replan_at_s):
                continue
            taxi.replan_at_s = now + interval
            self._plan_taxi(k, now, snap, replan=True)

    def _plan_taxi(self, k: int, now: float, snap: TaxiSnapshot, replan: bool = False) -> None:
        """Plan taxi k's route to its one rider's drop-off (:func:`cosim.planning.plan_route`,
        on plain data), apply the decision and log it."""
        taxi = self.taxis[k]
        trip = self.trips[taxi.aboard[0]]
        e, pos = self._position(k, snap)
        ask = PlanAsk(k, trip.request.id, e, pos, float(snap.brake_gap_m[k]),
                      trip.request.destination_edge, trip.arrival_pos_m, trip.direct_m,
                      float(snap.odometer_m[k] - trip.odometer_pickup_m), replan,
                      tuple(self._route_ahead(k, snap)) if replan else None)
        decision = plan_route(ask, self._plan_settings, self.graph, self.planner,
                              lambda: (self.rates_at(now), self._fleet_snapshot(k, snap),
                                       self.tt.edge_time_s, self.tt.network_speed_mps))
        if decision is not None:
            self._apply_plan(decision, ask, now, snap)

    def _apply_plan(self, d: RoutePlan, ask: PlanAsk, now: float, snap: TaxiSnapshot) -> None:
        """Send a planning decision to the world, book what it predicts and log its row."""
        k, taxi = d.taxi, self.taxis[d.taxi]
        trip = self.trips[taxi.aboard[0]]
        if d.ride_bound_m is not None:
            trip.ride_bound_m = max(trip.ride_bound_m, d.ride_bound_m)
        if d.planner_error:
            self.counters.planner_errors += 1
        if d.edges is None:
            return  # a re-plan whose planner failed: the route stands
        self.counters.plan_times_ms.append(d.plan_ms)
        self.counters.plan_cpu_ms.append(d.plan_cpu_ms)
        refusal = None
        if d.send:
            refusal = self._apply_route(k, snap, d.edges, planned=True, fallback=d.fallback)
        route = taxi.planned_route
        if ask.edge in route:  # the part from the taxi's position on
            trip.predicted_ride_m = (ask.ridden_m + self.graph.route_ride_length(
                route[route.index(ask.edge):], ask.pos_m, trip.arrival_pos_m))
        self.logs["plans"].write(PlanRow(
            time_s=now, taxi=taxi.id, request_id=trip.request.id, policy=self.s.policy.value,
            plan_time_ms=d.plan_ms, **d.row, edges=" ".join(self.net.edge_ids[d.edges]),
            applied=refusal is None, refusal=refusal or "", kind=d.kind,
            plan_cpu_ms=d.plan_cpu_ms))

    def _route_ahead(self, k: int, snap: TaxiSnapshot) -> list[int]:
        """The route taxi k is driving, from the edge it is on (as :meth:`_position` names
        it), read from the world (SUMO keeps the edges already driven in a vehicle's route)."""
        index = self.net.edge_index
        ahead = [index[r] for r in self.world.route(self.taxis[k].id)[int(snap.route_index[k]):]]
        e, _ = self._position(k, snap)
        return ahead[ahead.index(e):] if e in ahead else []

    def _fleet_snapshot(self, k_self: int, snap: TaxiSnapshot):
        from planner import FleetSnapshot

        edges, pos, _ = self._where(snap)
        in_network = snap.in_network.tolist()
        route_index = snap.route_index.tolist()
        empty_k: list[int] = []  # whose (edge, position) the fcfs competition's ETAs start from
        drop_edges: list[int] = []
        routes = []
        for k, taxi in enumerate(self.taxis):
            if k == k_self or not in_network[k]:
                continue
            if taxi.is_empty:
                empty_k.append(k)
            elif taxi.is_dropping_last:
                drop_edges.append(self.trips[taxi.aboard[0]].request.destination_edge)
            elif taxi.is_partial and taxi.planned_route:
                idx = route_index[k] - taxi.planned_route_start
                idx = min(max(idx, 0), len(taxi.planned_route) - 1)
                routes.append(np.asarray(taxi.planned_route[idx:], dtype=int))
        xy = self.net.junction_xy
        empty_edges = edges[empty_k]
        return FleetSnapshot(empty_xy=xy[self.net.edge_to[empty_edges]].reshape(-1, 2),
                             drop_xy=xy[self.net.edge_from[np.array(drop_edges, dtype=int)]]
                             .reshape(-1, 2), partial_routes=tuple(routes),
                             empty_edges=empty_edges, empty_pos_m=pos[empty_k],
                             eta_factor=self.eta_factor)

    # 5. apply ------------------------------------------------------------------------------
    def _apply_route(self, k: int, snap: TaxiSnapshot, route: list[int],
                     fallback: list[tuple[int, float]] | None = None,
                     planned: bool = False) -> str | None:
        """Give taxi k ``route`` (edges from its position on). SUMO must keep every stop of the
        taxi's dispatch on it; a refused route falls back to the shortest path through the
        ``fallback`` (edge, position) points, else to SUMO's own dispatch route. ``planned``
        keeps the route as the taxi's plan (seen by the planner of other taxis).
        Returns the refusal, if any."""
        taxi = self.taxis[k]
        prefix = self._route_prefix(k, snap)
        stops = self.world.stop_count(taxi.id)
        refusal = self.world.set_route(taxi.id, self._ids(prefix + route))
        if refusal is None and self.world.stop_count(taxi.id) < stops:
            refusal = "the route skips a stop of the dispatch"
        if refusal is not None:
            self.counters.refused_routes += 1
            log.info("SUMO refused the route of %s: %s", taxi.id, refusal)
            self.world.dispatch(taxi.id, taxi.dispatch_order)  # restores stops, SUMO's route
            route = []
            if fallback:
                alt = self.graph.path_through(fallback, stop_gap_m=snap.brake_gap_m[k])
                if self.world.set_route(taxi.id, self._ids(prefix + alt)) is None \
                        and self.world.stop_count(taxi.id) >= stops:
                    route = alt
                else:
                    self.world.dispatch(taxi.id, taxi.dispatch_order)
        taxi.planned_route = prefix + route if planned and route else []
        if taxi.planned_route:
            # SUMO keeps the edges already driven in front of a replaced route (the route
            # index goes on counting from them); the paper world starts the route anew
            taxi.planned_route_start = len(self.world.route(taxi.id)) - len(taxi.planned_route)
        return refusal

    def _ids(self, edges: list[int]) -> list[str]:
        return [str(self.net.edge_ids[e]) for e in edges]

    # 7. record -----------------------------------------------------------------------------
    def _record(self, now: float) -> None:
        if now + 1e-9 >= self._next_sample_s:
            self._next_sample_s += self.s.travel_time.sample_period_s
            sample = self.world.sample_edges()
            acc = self.world.vehicles_in_network()
            self.tt.update(now, sample.vehicles, sample.mean_speed_mps, acc)
            self._interval_n += sample.vehicles
            self._interval_nv += sample.vehicles * sample.mean_speed_mps
            self._interval_samples += 1
            total = sample.vehicles.sum()
            speed = float((sample.vehicles * sample.mean_speed_mps).sum() / total) if total \
                else float("nan")
            self._last_sample = (acc, speed)
        if now + 1e-9 >= self._next_record_s:
            self._next_record_s += self.s.record_interval_s
            self.write_interval(now)
        positions = self.logs.get("positions")  # a PositionLog when record_positions_s > 0
        if isinstance(positions, PositionLog) and positions.due(now):
            positions.record(now, self.world.taxis(), self.taxis)

    def write_interval(self, now: float) -> None:
        """One row of network.csv and the interval's per-edge speeds."""
        n, nv, m = self._interval_n, self._interval_nv, max(self._interval_samples, 1)
        seen = np.flatnonzero(n > 0)
        self.logs["edge_speeds"].write_lists(  # EdgeSpeedRow's columns
            (now, e, vm, v)
            for e, vm, v in zip(self.net.edge_ids[seen].tolist(), (n[seen] / m).tolist(),
                                (nv[seen] / n[seen]).tolist(), strict=True))
        total_n = n.sum()
        km = np.sum([tx.km_by_occupancy for tx in self.taxis], axis=0)
        occ = [sum(1 for tx in self.taxis if len(tx.aboard) == i) for i in (0, 1, 2)]
        done = sum(1 for tr in self.trips if tr.status is TripStatus.COMPLETED)
        cancelled = sum(1 for tr in self.trips if tr.status is TripStatus.CANCELLED)
        self.logs["network"].write(NetworkRow(
            time_s=now, accumulation_veh=self._last_sample[0],
            space_mean_speed_mps=float(nv.sum() / total_n) if total_n else float("nan"),
            planner_speed_mps=self.tt.network_speed_mps,
            mfd_speed_mps=self.tt.mfd_speed(self._last_sample[0]),
            teleports_total=self.world.teleports,
            taxis_empty=occ[0], taxis_one_aboard=occ[1], taxis_two_aboard=occ[2],
            requests_waiting=len(self.pool), requests_total=self._next_trip,
            completed_total=done, cancelled_total=cancelled,
            taxi_km_empty=km[0], taxi_km_one=km[1], taxi_km_two=km[2],
            eta_factor=self.eta_factor))
        self._interval_n = np.zeros(self.net.n_edges)
        self._interval_nv = np.zeros(self.net.n_edges)
        self._interval_samples = 0

    def _write_request(self, trip: Trip) -> None:
        r = trip.request
        ride = trip.odometer_dropoff_m - trip.odometer_pickup_m
        p = trip.partial
        self.logs["requests"].write(RequestRow(
            request_id=r.id, request_time_s=r.time_s,
            origin_junction=self.net.junction_ids[r.origin],
            destination_junction=self.net.junction_ids[r.destination],
            origin_edge=self.net.edge_ids[r.origin_edge],
            destination_edge=self.net.edge_ids[r.destination_edge],
            shares=r.shares, status=trip.status.value,
            taxi=self.taxis[trip.taxi].id if trip.taxi >= 0 else "",
            match_time_s=trip.match_time_s, predicted_pickup_s=trip.predicted_pickup_s,
            pickup_time_s=trip.pickup_time_s, dropoff_time_s=trip.dropoff_time_s,
            wait_s=trip.pickup_time_s - r.time_s, shared=trip.shared,
            ride_distance_m=ride, predicted_ride_m=trip.predicted_ride_m,
            direct_distance_m=trip.direct_m, ride_bound_m=trip.ride_bound_m,
            detour_ratio=ride / trip.direct_m if trip.direct_m > 0 else float("nan"),
            partial_stage_steps=trip.partial_stage_steps,
            partial_taxis=p.taxis if p else None,
            partial_failed_a_alpha=p.failed_a if p else None,
            partial_failed_b_alpha=p.failed_b if p else None,
            partial_best_a_slack_m=p.best_a_slack_m if p else None))

    def finish(self) -> None:
        """Book the last step's distance; write the requests still open with their end state."""
        try:
            self._account_distance(self.world.taxis(), self._aboard_counts())
        except Exception as exc:  # the world may be the reason the run stopped
            log.warning("could not read the final taxi state: %s", exc)
        ends = {TripStatus.WAITING: TripStatus.WAITING_AT_END,
                TripStatus.ASSIGNED: TripStatus.ASSIGNED_AT_END,
                TripStatus.RIDING: TripStatus.RIDING_AT_END}
        for trip in self.trips[:self._next_trip]:
            if trip.status in ends:
                trip.status = ends[trip.status]
                self._write_request(trip)
