"""The en-route route planner: match probabilities → pruned trip graph → exact solve → Plan.

Conventions (see also :mod:`planner.graph` and :mod:`planner.probability`):

- A route is a tuple of edge indices from ``origin_edge`` (the taxi's edge at pickup) to
  ``dest_edge`` (the passenger's drop-off edge), each consecutive pair a SUMO connection, that
  visits each junction at most once, ``to[e0] = O^A, …, from[dest_edge] = D^A``, unless the
  network forces it to (into a dead end and back out: :mod:`planner.graph` has the exact rule).
  The junction behind the taxi and the one after the drop-off are not visits of the ride. Its
  length is what a car drives from the start of the origin edge to the end of the destination
  edge: all its edges and the internal (junction) lanes between them
  (:meth:`planner.graph.EdgeGraph.route_length_m`).
- The budget: ``plan(..., budget_m=B)`` bounds that length by B; the caller converts its own
  ride budget (the co-simulation: ``budget_factor × direct distance`` of the rider, see
  :meth:`sumo_net.shortest.RoadGraph.route_budget_m`). Without ``budget_m`` it is
  ``alpha × drivable_length_m``, the shortest *drivable* route (junctions may repeat). When no
  simple route fits the budget the plan is that shortest drivable route, status
  ``SHORTEST_DRIVABLE_NO_SIMPLE_FIT`` (``NO_SIMPLE_ROUTE`` when there is no simple route at
  all); an unreachable destination raises NoRouteError. So a plan's length never exceeds
  ``max(budget_m, drivable_length_m)``.
- In the probability model O^A = ``edge_to[origin_edge]`` and D^A = ``edge_from[dest_edge]``.
- The objective and J are taken over all edges of the route, origin and destination included
  (both are on every route, so they do not change which route is best).
- ``hazard_scale`` c and ``base_hazard`` a (the fitted match model): log(1 − P_ij) is c × the
  paper's on every edge, so the weights are c × theirs, and J = 1 − exp(−a)·Π(1 − P_ij)^c.
  Without a detour price the route is the same as for c = 1 (the objective is only scaled).
- With ``detour_price_per_m`` = μ > 0 the route maximises Σ w − μ × length instead
  (``proposed-aware``); ``Plan.objective`` stays Σ w and ``Plan.priced_objective`` is the
  maximised value. Exactness: the search's bound stays valid (proof in :mod:`planner.search`,
  "Priced arcs"), and the ILP gets the same per-arc costs.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass
from enum import StrEnum

import numpy as np
import scipy.sparse as sp

from planner import search as bnb
from planner.errors import InvalidInputError, NoRouteError, PlannerError
from planner.graph import (
    BUDGET_RTOL,
    EdgeGraph,
    ForcedEnds,
    TripGraph,
    build_trip_graph,
    distinct,
    forced_ends,
    is_simple,
    walk_distances,
)
from planner.ilp import (
    BackendMissing,
    IlpOutcome,
    LicenceRefused,
    PathModel,
    build_path_model,
    split_solution,
)
from planner.params import Backend, Formulation, Objective, PlannerParams
from planner.probability import (
    FleetSnapshot,
    MatchProbabilityModel,
    TripProbabilities,
    edge_log_no_match,
)
from sumo_net.network import Network, NetworkError

log = logging.getLogger(__name__)

#: the warm-up plans trips this many junctions long, and gives up after this many trips
WARM_UP_HOPS = 6
WARM_UP_TRIPS = 20


def _edge_hops_away(eg: EdgeGraph, origin: int, hops: int) -> int | None:
    """An edge ``hops`` connections from ``origin`` (breadth first), if the origin has a
    choice of ways to take; None otherwise."""
    if len(eg.successors_of(origin)) < 2:
        return None
    seen, frontier = {origin}, [origin]
    for _ in range(hops):
        nxt = []
        for e in frontier:
            for f in eg.successors_of(e).tolist():
                if f not in seen:
                    seen.add(f)
                    nxt.append(f)
        if not nxt:
            return None
        frontier = nxt
    return frontier[-1]

#: route lengths :meth:`RoutePlanner._length` keeps (it forgets them all when full)
ROUTE_LENGTHS_KEPT = 64

#: the pip package's restricted licence: at most this many variables and this many rows
GUROBI_PIP_LICENCE_LIMIT = 2000


class PlanStatus(StrEnum):
    """How a plan's route was obtained."""

    OPTIMAL = "optimal"
    """Proven optimal over all simple, connection-valid routes within the budget."""
    TIME_LIMITED = "time_limited"
    """The time limit ran out: the best simple route found, not proven optimal."""
    FALLBACK_SHORTEST = "fallback_shortest"
    """No route was found in time (or no solver could run): the shortest route."""
    SHORTEST = "shortest"
    """:meth:`RoutePlanner.shortest`: the shortest route by length, as asked."""
    NO_SIMPLE_ROUTE = "no_simple_route"
    """Every connection-valid route visits some junction twice (e.g. a loop round the block
    to turn back): ``edges`` is the shortest connection-valid route, which does; nothing was
    optimised. (A destination that cannot be reached at all raises :class:`NoRouteError`.)"""
    SHORTEST_DRIVABLE_NO_SIMPLE_FIT = "shortest_drivable_no_simple_fit"
    """Simple routes exist but none fits the budget (e.g. the shortest drivable route turns
    back round a block and every simple route is longer than the budget): ``edges`` is the
    shortest drivable route, which may visit a junction twice; nothing was optimised."""
    PAPER_OPTIMAL = "paper_optimal"
    """``formulation='paper'``: the paper's ILP (no subtour elimination) solved to optimality;
    ``edges`` is its origin→destination path and ``detached_cycles`` the cycles it added.
    Not an optimum over simple routes."""


@dataclass(frozen=True)
class PlanTimings:
    """Wall-clock milliseconds of one plan: probabilities (λ_Att, n(i), p_node, weights),
    build (shortest route, pruning, contraction, ILP rows), solve, and the whole call."""

    probabilities_ms: float
    build_ms: float
    solve_ms: float
    total_ms: float


@dataclass(frozen=True)
class ModelSize:
    """Size of the trip's problem: usable edges of the ellipse, segments and arcs of the
    contracted graph, and the ILP's variables and rows (0 when no ILP was built)."""

    edges: int
    segments: int
    arcs: int
    variables: int
    constraints: int


@dataclass(frozen=True)
class Plan:
    """A planned route and how it came about.

    edges              the route (edge indices), origin edge first, destination edge last.
    length_m           its length (all its edges and the internal lanes between them).
    shortest_edges     the shortest simple route (the shortest drivable one when there is no
                       simple route); ``shortest_length_m`` its length.
    drivable_length_m  the length of the shortest drivable route (junctions may repeat).
    budget_m           the budget on ``length_m`` (module docstring).
    objective          Σ of the objective's weights over ``edges`` (exact: −log(1 − J)).
    J, J_shortest      1 − Π(1 − P_ij) over ``edges`` / ``shortest_edges``, computed exactly.
    status             :class:`PlanStatus`.
    backend            who produced ``edges``: "bnb", "gurobi", "highs", "trivial" (the trip
                       graph holds one route) or "dijkstra" (:meth:`RoutePlanner.shortest`).
    timings, size      :class:`PlanTimings`, :class:`ModelSize`.
    detached_cycles    formulation "paper" only: the cycles its solution added (edge tuples).
    attempts           one line per solver tried, in order (e.g. a refused Gurobi licence).
    """

    edges: tuple[int, ...]
    length_m: float
    shortest_edges: tuple[int, ...]
    shortest_length_m: float
    budget_m: float
    objective: float
    J: float
    J_shortest: float
    status: PlanStatus
    backend: str
    timings: PlanTimings
    size: ModelSize
    detached_cycles: tuple[tuple[int, ...], ...] = ()
    attempts: tuple[str, ...] = ()
    drivable_length_m: float = math.nan
    priced_objective: float = math.nan  # Σ w − μ × length_m (μ = detour_price_per_m)

    @property
    def detour_ratio(self) -> float:
        return self.length_m / self.shortest_length_m


@dataclass(frozen=True)
class _Solved:
    segments: tuple[int, ...] | None
    cycles: tuple[tuple[int, ...], ...]
    status: PlanStatus
    backend: str
    attempts: tuple[str, ...]
    model: PathModel | None


@dataclass(frozen=True, eq=False)
class _Trip:
    """One trip, checked and prepared: its graph is None when there is nothing to choose."""

    origin: int
    dest: int
    ends: ForcedEnds
    shortest: tuple[int, ...]
    drivable: tuple[int, ...]  # the shortest drivable route
    budget_m: float
    status: PlanStatus  # OPTIMAL, or NO_SIMPLE_ROUTE / ..._NO_SIMPLE_FIT: nothing to choose
    graph: TripGraph | None
    inputs: tuple

    @property
    def forced(self) -> bool:
        return self.ends.complete


class RoutePlanner:
    """Plans the route of a taxi that has just picked up its first passenger.

    Construction precomputes, once per network, all-pairs junction distances and the edge
    graph; :meth:`plan` and :meth:`shortest` then take plain arrays only.
    """

    def __init__(self, net: Network, params: PlannerParams | None = None):
        self.net = net
        self.params = params or PlannerParams()
        self.edge_graph = EdgeGraph.of(net)
        self.model = MatchProbabilityModel(net, self.params)
        self._noted: set[str] = set()
        self._gurobi_env = None
        self._gurobi_unusable = ""
        self._gurobi_size_limited = False
        self._lengths: dict[tuple[int, ...], float] = {}  # route → length (:meth:`_length`)
        self._warm_up()

    def _warm_up(self) -> None:
        """Plan a few small trips of this network so that numba compiles the planner's kernels
        now (seconds on a fresh cache, milliseconds from it), not inside a plan's
        ``time_limit_s``, where the compile time could leave the first plan unproven. The
        kernels run with the types and layouts real plans give them; what they log is held
        back, and the model's caches and the notes are reset afterwards, so no later plan or
        message depends on these."""
        quiet = logging.getLogger("planner")
        level = quiet.level
        quiet.setLevel(logging.CRITICAL)
        try:
            self._plan_warm_up_trips()
        finally:
            quiet.setLevel(level)
        self.model.forget()
        self._lengths.clear()
        self._noted.clear()

    def _plan_warm_up_trips(self) -> None:
        net, eg = self.net, self.edge_graph
        n = net.n_junctions
        rates = sp.csr_matrix((np.full(n, 1e-4), (np.arange(n), np.zeros(n, dtype=int))),
                              shape=(n, n))  # every junction sends requests to junction 0
        searching = self.params.backend in (Backend.AUTO, Backend.BNB)
        tried, planned = 0, None
        for origin in range(net.n_edges):
            dest = _edge_hops_away(eg, origin, WARM_UP_HOPS)
            if dest is None:
                continue
            xy = net.junction_xy[net.edge_to[[origin, dest]]]
            fleet = FleetSnapshot(xy[:1], xy[1:], (np.array([origin, dest]),),
                                  np.array([origin]), np.zeros(1))
            tried += 1
            try:
                plan = self.plan(origin, dest, rates, fleet, net.edge_length_m / 10.0, 10.0,
                                 pool_slack_m=1e9 if self.params.budget_aware else None)
            except PlannerError:
                plan = None
            if plan is not None:
                planned = (origin, dest, fleet)
            if (plan is not None and (plan.backend == "bnb" or not searching)) \
                    or tried >= WARM_UP_TRIPS:
                break
        if searching and planned is not None:
            # the search's budget table, which only searches of many nodes reach
            origin, dest, fleet = planned
            g = self._prepare(origin, dest, rates, fleet, net.edge_length_m / 10.0, 10.0).graph
            if g is not None and bnb.budget_table(g, np.zeros(g.n_arcs), g.budget_m)[0].size:
                bnb.priced_budget_table(g, np.zeros(g.n_segments), np.zeros(g.n_arcs),
                                        g.budget_m, 0.0, steps=1)

    # -- public API -----------------------------------------------------------------------------
    def plan(self, origin_edge, dest_edge, rates, fleet: FleetSnapshot, edge_time_s,
             speed_mps: float, budget_m: float | None = None,
             pool_slack_m: float | None = None) -> Plan:
        """The route maximising the match probability J within the detour budget (metres of
        route length; default ``alpha × drivable_length_m``; module docstring).

        ``pool_slack_m`` (``budget_aware`` only): the metres rider A may still ride from O^A to
        D^A under the pooling check's cumulative rule (None: the remaining rule); see
        :meth:`MatchProbabilityModel.attraction_aware`."""
        start = time.perf_counter()
        trip = self._prepare(origin_edge, dest_edge, rates, fleet, edge_time_s, speed_mps,
                             budget_m, pool_slack_m)
        t_graph = time.perf_counter()
        probs = self._probabilities(trip)
        weight = np.zeros(self.net.n_edges)
        log_q = np.zeros(self.net.n_edges)  # log(1 − P) per edge, filled on the trip's edges
        weight[probs.edges] = probs.weight
        log_q[probs.edges] = probs.log_no_match
        t_prob = time.perf_counter()
        g = trip.graph
        if g is None:  # forced all the way, or no simple route fits: nothing to choose
            status = trip.status
            if trip.forced and self.params.formulation is Formulation.PAPER:
                status = PlanStatus.PAPER_OPTIMAL
            why = ("forced route" if trip.forced else "no simple route"
                   if status is PlanStatus.NO_SIMPLE_ROUTE else "no simple route within budget")
            solved = _Solved(None, (), status, "trivial" if trip.forced else "dijkstra",
                             (why,), None)
            build_s = solve_s = 0.0
            if status is PlanStatus.NO_SIMPLE_ROUTE:
                self._note_once("no-simple-route", "no simple route for some trips (e.g. %s → "
                                "%s): planned along the shortest route, which visits a junction "
                                "twice", self.net.edge_ids[trip.origin],
                                self.net.edge_ids[trip.dest])
        else:
            solved, build_s, solve_s = self._solve(g, g.segment_sums(weight),
                                                   self.params.time_limit_s)
        shortest = trip.shortest
        if solved.segments is not None:
            assert g is not None  # a solver ran, on the trip's graph
            route = trip.ends.route(g.route_edges(solved.segments))
        elif trip.forced:
            route = shortest
        elif (solved.status is PlanStatus.FALLBACK_SHORTEST
              and self._length(shortest) <= trip.budget_m * (1 + BUDGET_RTOL)):
            route = shortest
        else:  # nothing fits the budget, or the shortest simple route does not: drivable
            route = trip.drivable
        cycles = tuple(g.route_edges(c) for c in solved.cycles) if g is not None else ()
        end = time.perf_counter()
        model = solved.model
        objective = float(weight[list(route)].sum())
        return Plan(
            edges=route, length_m=self._length(route),
            shortest_edges=shortest, shortest_length_m=self._length(shortest),
            drivable_length_m=self._length(trip.drivable), budget_m=trip.budget_m,
            objective=objective,
            priced_objective=objective - self.params.detour_price_per_m * self._length(route),
            J=self._match_probability(log_q[list(route)].sum()),
            J_shortest=self._match_probability(log_q[list(shortest)].sum()),
            status=solved.status, backend=solved.backend,
            timings=PlanTimings(
                probabilities_ms=(t_prob - t_graph) * 1e3,
                build_ms=((t_graph - start) + build_s) * 1e3,
                solve_ms=solve_s * 1e3, total_ms=(end - start) * 1e3),
            size=ModelSize(len(g.edges) if g is not None else 0,
                           g.n_segments if g is not None else 0, g.n_arcs if g is not None else 0,
                           model.n_vars if model else 0, model.n_rows if model else 0),
            detached_cycles=cycles, attempts=solved.attempts,
        )

    def trip_probabilities(self, origin_edge, dest_edge, rates, fleet: FleetSnapshot,
                           edge_time_s, speed_mps: float, budget_m: float | None = None,
                           pool_slack_m: float | None = None) -> TripProbabilities:
        """The match-probability model on every edge a route of the trip may use within the
        budget (what :meth:`plan` optimises)."""
        return self._probabilities(self._prepare(origin_edge, dest_edge, rates, fleet,
                                                 edge_time_s, speed_mps, budget_m,
                                                 pool_slack_m))

    def shortest(self, origin_edge, dest_edge) -> Plan:
        """The shortest valid route (status ``SHORTEST``, or ``NO_SIMPLE_ROUTE`` with the
        shortest connection-valid route); no probabilities, so J is NaN."""
        start = time.perf_counter()
        origin, dest = self._trip(origin_edge, dest_edge)
        _, route, status, _, drivable = self._shortest_route(origin, dest)
        length = self._length(route)
        total = (time.perf_counter() - start) * 1e3
        if status is not PlanStatus.NO_SIMPLE_ROUTE:
            status = PlanStatus.SHORTEST
        return Plan(
            edges=route, length_m=length, shortest_edges=route, shortest_length_m=length,
            drivable_length_m=self._length(drivable),
            budget_m=self.params.alpha * self._length(drivable), objective=math.nan, J=math.nan,
            J_shortest=math.nan, status=status, backend="dijkstra",
            timings=PlanTimings(0.0, total, 0.0, total), size=ModelSize(0, 0, 0, 0, 0))

    # -- inputs -----------------------------------------------------------------------------------
    def _prepare(self, origin_edge, dest_edge, rates, fleet, edge_time_s, speed_mps,
                 budget_m: float | None = None, pool_slack_m: float | None = None) -> _Trip:
        """Checked inputs, the shortest routes and the graph of the trip's free middle."""
        origin, dest = self._trip(origin_edge, dest_edge)
        rates = self.model.check_rates(rates)
        edge_time = self._edge_times(edge_time_s)
        speed = float(speed_mps)
        if not (math.isfinite(speed) and speed > 0):
            raise InvalidInputError(f"speed_mps must be a positive number, got {speed_mps!r}")
        if not isinstance(fleet, FleetSnapshot):
            raise InvalidInputError("fleet must be a FleetSnapshot")
        walks, shortest, status, ends, drivable = self._shortest_route(origin, dest, budget_m)
        if budget_m is None:
            budget = self.params.alpha * self._length(drivable)
        else:
            budget = float(budget_m)
            if not math.isfinite(budget):
                raise InvalidInputError(f"budget_m must be a finite length in m, got {budget_m!r}")
        if pool_slack_m is not None and not math.isfinite(float(pool_slack_m)):
            raise InvalidInputError(f"pool_slack_m must be a finite length in m, "
                                    f"got {pool_slack_m!r}")
        graph = None
        if walks is not None:
            try:
                graph = build_trip_graph(
                    self.edge_graph, walks, budget - ends.fixed_length(self.edge_graph,
                                                                       self._length),
                    drop_uturns=self.params.formulation is Formulation.SIMPLE_PATH)
            except NoRouteError:  # no simple route within the budget
                status = PlanStatus.SHORTEST_DRIVABLE_NO_SIMPLE_FIT
        return _Trip(origin, dest, ends, shortest, drivable, budget, status, graph,
                     (rates, fleet, edge_time, speed, pool_slack_m))

    def _probabilities(self, trip: _Trip) -> TripProbabilities:
        net = self.net
        rates, fleet, edge_time, speed, pool_slack_m = trip.inputs
        edges = np.array(trip.shortest + trip.drivable, dtype=np.int64)
        if trip.graph is not None:
            edges = np.concatenate([edges, trip.graph.edges, trip.ends.prefix, trip.ends.suffix])
        edges = distinct(edges, net.n_edges)
        junctions = distinct(np.concatenate([net.edge_from[edges], net.edge_to[edges]]),
                             net.n_junctions)
        nodes = self.model.node_probabilities(int(net.edge_to[trip.origin]),
                                              int(net.edge_from[trip.dest]),
                                              rates, fleet, junctions, speed, pool_slack_m,
                                              edge_time_s=edge_time)
        p_node = np.zeros(net.n_junctions)
        p_node[junctions] = nodes.probability
        log_q = edge_log_no_match(p_node[net.edge_from[edges]], p_node[net.edge_to[edges]],
                                  edge_time[edges])
        if self.params.hazard_scale != 1.0:  # the fitted match model
            log_q = self.params.hazard_scale * log_q
        weight = -log_q if self.params.objective is Objective.EXACT else -np.expm1(log_q)
        return TripProbabilities(nodes, edges, log_q, weight)

    def _match_probability(self, log_no_match: float) -> float:
        """J = 1 − exp(−base_hazard + Σ log(1 − P_ij)) (base_hazard 0: the paper's J)."""
        return float(-np.expm1(log_no_match - self.params.base_hazard))

    def _edge_index(self, edge, what: str) -> int:
        n = self.net.n_edges
        if isinstance(edge, str):
            try:
                return self.net.edge(edge)
            except NetworkError as exc:
                raise InvalidInputError(f"{what} {exc}") from None
        if isinstance(edge, bool) or not isinstance(edge, (int, np.integer)):
            raise InvalidInputError(f"{what} must be an edge index (int), got {edge!r}")
        if not 0 <= int(edge) < n:
            raise InvalidInputError(f"{what} {int(edge)} is not an edge of the network "
                                    f"(indices 0..{n - 1})")
        return int(edge)

    def _trip(self, origin_edge, dest_edge) -> tuple[int, int]:
        origin = self._edge_index(origin_edge, "origin_edge")
        dest = self._edge_index(dest_edge, "dest_edge")
        if origin == dest:
            raise InvalidInputError(f"origin and destination are the same edge "
                                    f"({self.net.edge_ids[origin]})")
        return origin, dest

    def _edge_times(self, edge_time_s) -> np.ndarray:
        t = np.asarray(edge_time_s, dtype=float)
        if t.shape != (self.net.n_edges,):
            raise InvalidInputError(f"edge_time_s must hold one travel time per edge "
                                    f"({self.net.n_edges}), has shape {t.shape}")
        if not np.isfinite(t).all() or (t < 0).any():
            raise InvalidInputError("edge_time_s must be finite and ≥ 0 (seconds)")
        return t

    def _length(self, route) -> float:
        """:meth:`EdgeGraph.route_length_m`; a plan measures the same few routes (the shortest,
        the drivable one, the plan's) more than once, so the last few tuples' are kept."""
        if not isinstance(route, tuple):
            return self.edge_graph.route_length_m(route)
        length = self._lengths.get(route)
        if length is None:
            if len(self._lengths) >= ROUTE_LENGTHS_KEPT:
                self._lengths.clear()
            length = self._lengths[route] = self.edge_graph.route_length_m(route)
        return length

    # -- the shortest route -----------------------------------------------------------------------
    def _drivable(self, origin: int, dest: int) -> tuple[int, ...] | None:
        """The shortest drivable route (junctions may repeat), None if there is none."""
        anyhow = walk_distances(self.edge_graph, origin, dest, restricted=False,
                                to_dest=False, limit_m=0.0)  # only the way to dest is read
        return anyhow.shortest_walk() if anyhow.reachable else None

    def _shortest_route(self, origin: int, dest: int, budget_m: float | None = math.inf):
        """(walks of the free middle, the shortest valid route, status, forced ends, the
        shortest drivable route).

        Walks are None when there is nothing to choose: the route is forced (status OPTIMAL) or
        no route is valid (status NO_SIMPLE_ROUTE, with the shortest connection-valid route).
        They hold the distances a trip graph of ``budget_m`` reads (None: the default budget,
        :meth:`plan`; ∞: all). NoRouteError when the destination cannot be reached at all.
        """
        net, eg = self.net, self.edge_graph
        ids = net.edge_ids
        ends = forced_ends(eg, origin, dest)
        if ends.complete:  # one successor after another: the only drivable route
            return None, ends.prefix, PlanStatus.OPTIMAL, ends, ends.prefix
        drivable = self._drivable(origin, dest)
        if drivable is None:
            raise NoRouteError(f"destination edge {ids[dest]} cannot be reached from origin "
                               f"edge {ids[origin]} through the network's connections")
        start, end = ends.prefix[-1], ends.suffix[0]
        budget = self.params.alpha * self._length(drivable) if budget_m is None else budget_m
        limit = math.inf
        if math.isfinite(budget):  # the trip graph's limit (build_trip_graph), with a margin
            limit = (abs((budget - ends.fixed_length(eg, self._length)) * (1 + BUDGET_RTOL))
                     * (1 + 1e-9))
        walks = walk_distances(eg, start, end, avoid=ends.avoid, limit_m=limit)
        if not walks.reachable:  # only by entering some junction twice
            return None, drivable, PlanStatus.NO_SIMPLE_ROUTE, ends, drivable
        walk = walks.shortest_walk()
        if is_simple(net, walk):
            return walks, ends.route(walk), PlanStatus.OPTIMAL, ends, drivable
        # the shortest walk repeats a junction: search simple routes in growing ellipses
        if math.isfinite(walks.limit_m):
            walks = walk_distances(eg, start, end, avoid=ends.avoid)
        walk_len = self._length(walk)
        for factor in (1.1, 1.3, 1.7, 2.5, 4.0, math.inf):
            budget = walk_len * factor if factor < math.inf else float(net.edge_length_m.sum())
            try:
                g = build_trip_graph(eg, walks, budget)
            except NoRouteError:
                continue
            found = bnb.search(g, np.zeros(g.n_segments), self.params.time_limit_s,
                               arc_weight=-g.arc_length)
            if found.segments is not None:
                if not found.proven_optimal:
                    log.warning("shortest simple route %s → %s not proven shortest within the "
                                "time limit", ids[origin], ids[dest])
                return (walks, ends.route(g.route_edges(found.segments)), PlanStatus.OPTIMAL,
                        ends, drivable)
        return None, drivable, PlanStatus.NO_SIMPLE_ROUTE, ends, drivable

    # -- solving -----------------------------------------------------------------------------------
    def _note_once(self, key: str, message: str, *args) -> None:
        if key not in self._noted:
            self._noted.add(key)
            log.warning(message, *args)

    def _solve(self, g: TripGraph, seg_weight: np.ndarray,
               time_limit_s: float) -> tuple[_Solved, float, float]:
        """The route's segments, with (build seconds, solve seconds)."""
        p = self.params
        if g.source == g.sink:
            status = (PlanStatus.PAPER_OPTIMAL if p.formulation is Formulation.PAPER
                      else PlanStatus.OPTIMAL)
            return _Solved((g.source,), (), status, "trivial", ("only one route",), None), 0, 0
        t0 = time.perf_counter()
        deadline = t0 + time_limit_s
        attempts: list[str] = []
        start = None
        # the detour price: −μ per metre an arc adds (the source segment is on every route)
        arc_price = -p.detour_price_per_m * g.arc_length if p.detour_price_per_m > 0 else None
        if p.formulation is Formulation.SIMPLE_PATH and p.backend in (Backend.AUTO, Backend.BNB):
            nodes = None if p.backend is Backend.BNB else p.search_nodes
            found = bnb.search(g, seg_weight, time_limit_s, arc_weight=arc_price, node_limit=nodes)
            stop = ("optimal" if found.proven_optimal else
                    "node limit" if found.nodes == nodes else "time limit")
            attempts.append(f"bnb: {stop} after {found.nodes} nodes")
            if found.proven_optimal or p.backend is Backend.BNB:
                status = (PlanStatus.SHORTEST_DRIVABLE_NO_SIMPLE_FIT
                          if found.proven_optimal and found.segments is None else
                          PlanStatus.OPTIMAL if found.proven_optimal else
                          PlanStatus.TIME_LIMITED if found.segments else
                          PlanStatus.FALLBACK_SHORTEST)
                return (_Solved(found.segments, (), status, "bnb", tuple(attempts), None),
                        0.0, time.perf_counter() - t0)
            start = found.segments
        t_build = time.perf_counter()
        model = build_path_model(g, seg_weight, arc_weight=arc_price)
        build_s = time.perf_counter() - t_build
        start_arcs = model.arcs_of(start) if start else None
        order = ["highs"] if p.backend is Backend.HIGHS else ["gurobi", "highs"]
        outcome, used = None, ""
        for name in order:
            try:
                outcome = self._run_ilp(name, model, deadline - time.perf_counter(), start_arcs)
            except (LicenceRefused, BackendMissing) as exc:
                attempts.append(f"{name}: {exc}")
                continue
            used = name
            attempts.append(f"{name}: {outcome.message}, {outcome.cuts} subtour cuts")
            break
        solve_s = time.perf_counter() - t0 - build_s
        return self._result(g, model, outcome, used, start, attempts), build_s, solve_s

    def _run_ilp(self, name: str, model: PathModel, time_left: float,
                 start_arcs) -> IlpOutcome:
        p = self.params
        kwargs = dict(eliminate_subtours=p.formulation is Formulation.SIMPLE_PATH,
                      time_limit_s=max(time_left, 1e-3), rel_gap=p.mip_rel_gap,
                      threads=p.threads, start_arcs=start_arcs)
        if name == "highs":
            from planner import _highs

            return _highs.solve(model, **kwargs)
        from planner import _gurobi

        if self._gurobi_unusable:
            raise LicenceRefused(self._gurobi_unusable)
        limit = GUROBI_PIP_LICENCE_LIMIT
        if self._gurobi_size_limited and (model.n_vars > limit or model.n_rows > limit):
            raise LicenceRefused(f"model of {model.n_vars} variables and {model.n_rows} rows "
                                 "exceeds the size-limited licence")
        if self._gurobi_env is None:
            try:
                self._gurobi_env = _gurobi.make_env()
            except (BackendMissing, LicenceRefused) as exc:
                self._gurobi_unusable = str(exc)
                self._note_once("gurobi-missing", "Gurobi unusable (%s); using HiGHS", exc)
                raise
        try:
            return _gurobi.solve(model, self._gurobi_env, **kwargs)
        except LicenceRefused as exc:
            if exc.size_limited:
                self._gurobi_size_limited = True
                self._note_once("gurobi-size", "Gurobi licence refused a model (%s); models "
                                "over %d variables or rows go to HiGHS", exc, limit)
            else:
                self._gurobi_unusable = str(exc)
                self._note_once("gurobi-missing", "Gurobi unusable (%s); using HiGHS", exc)
            raise

    def _result(self, g: TripGraph, model: PathModel, outcome: IlpOutcome | None, used: str,
                start, attempts: list[str]) -> _Solved:
        paper = self.params.formulation is Formulation.PAPER
        if outcome is None or outcome.arcs is None:
            if start:
                return _Solved(tuple(start), (), PlanStatus.TIME_LIMITED, "bnb",
                               tuple(attempts), model)
            return _Solved(None, (), PlanStatus.FALLBACK_SHORTEST, used or "none",
                           tuple(attempts), model)
        path, cycles = split_solution(g, outcome.arcs)
        if path[-1] != g.sink:  # cannot happen for a feasible solution; be safe
            return _Solved(None, (), PlanStatus.FALLBACK_SHORTEST, used, tuple(attempts), model)
        if start and not paper:
            value = model.c[model.arcs_of(path)].sum()
            if model.c[model.arcs_of(list(start))].sum() > value:
                path, used = list(start), "bnb"
        if outcome.proven_optimal:
            status = PlanStatus.PAPER_OPTIMAL if paper else PlanStatus.OPTIMAL
        else:
            status = PlanStatus.TIME_LIMITED
        return _Solved(tuple(path), tuple(tuple(c) for c in cycles) if paper else (), status,
                       used, tuple(attempts), model)
