"""Issue 33, second round: route a partially occupied taxi to keep poolable demand *reachable*.

Why the clairvoyant headroom exists (analysis/headroom.py): a request B that went unanswered
could have been pooled had rider A's taxi, at B's request time, stood where the matcher's
pooling check passes: A's ride so far s, plus the way to B's pick-up, plus the rest of the
pooled ride, within α × A's direct distance (the cumulative rule), and B within α × B's. Under
FCFS the partial stage only sees requests no empty taxi reaches within T_w. The paper's planner
maximises the chance of *passing* demand (a request at a junction on the route), and its
detours spend s, which closes the check for every request it did not drive towards. What a
route decides is the set of requests that are poolable at each moment:

    F(x, σ) = {(o, j) : L(x, o) + T(o, j) ≤ σ}

for the taxi at junction x with σ = α·direct_A − s metres left of A's rule, L the junction
distance (L_s of the planner, turn restrictions ignored, so never longer than a drivable way),
and T(o, j) the rest of A's pooled ride from B's pick-up o in the matcher's order (the shorter
of A-first and B-first): L(o, D) if A-first and B's ride L(o, D) + L(D, j) ≤ α·L(o, j), ∞ if
A-first fails B, L(o, j) + L(j, D) if B-first. Following a route, s grows at least as fast as
L(x, o) shrinks, so a request that fails when it appears never passes later; what counts is
the demand that *appears* while poolable. :class:`Reach` maximises its expected count

    V(R) = Σ_k τ_k · Σ_{(o, j) ∈ F(x_k, σ_k)} λ(o, j) · P_free(o)

over the points k of the route (the end of each edge: x_k its junction, τ_k the seconds driven
on the edge at the network speed, σ_k the slack left there), λ the demand model now (requests
per second between junctions) and P_free(o) the calibrated chance that no empty taxi reaches o
within T_w (:meth:`planner.probability.MatchProbabilityModel.free_probability`: the demand the
matcher will actually offer a partial taxi). The route taken maximises the expected value

    (1 − exp(−V(R))) − cost_per_km × (extra km over the shortest route)

(the chance of a second pickup against the busy time a detour costs the fleet) over the
shortest route and the one-via routes: the shortest path to an edge v, then the shortest path
to A's drop-off, simple, with A's whole ride within α × direct (so A keeps the matcher's rule
whatever happens); ``max_vias`` > 0 tries only that many v, those with the most poolable
demand where the taxi reaches them. Distances are counted on a grid of ``bin_m`` metres (L
and T rounded up, the slack down: a pair counts only if it passes), which makes V one table
sum per distinct route point: G(x, slack bins) (:func:`point_rates`). The maximum over the family
is exact (tests/test_beyond2.py checks V and the choice against brute force, pair by pair,
on a small grid); ties go to the shortest route, and among equally short routes V decides.
``replan_interval_s`` > 0 plans again (the route ahead is a candidate too) as the empty taxis
move and A's slack is spent. Settings: ``policy.cost_per_km``, ``policy.replan_interval_s``,
``policy.pool_first`` (the pool-first match order), ``policy.use_free`` (P_free; false: 1),
``policy.bin_m``, ``policy.max_vias``.

    python -m cosim run --world paper --policy examples/policies/beyond2.py:Reach \\
        --set policy.cost_per_km=0.05

**Learned** (issue 33, "detour only where it pays") is Reach with its guess of the chance of a
second pickup, 1 − exp(−V), replaced by one fitted on logged runs of Reach
(:mod:`analysis.detour_model`, a logistic regression on the first plans of tuning seeds):

    P(pooled | R) = σ(b_const + b_log_reach · log(V(R) + V0) + b_ride_km · ride_km + b_time_h · time_h)

(``ride_km`` the shortest ride left in km, as plans.csv logs it, ``time_h`` the run's clock).
It takes the route of Reach's family with the highest P(pooled | R) − ``cost_per_km`` × km of
detour (default 0.15, Reach's a-priori price): a detour is driven only where the fitted gain
pays for the busy time. The coefficients are the settings ``policy.b_*``; ``python -m analysis
detour-model RUNS`` fits them and prints the ``--set`` overrides.

Evaluated in docs/studies/beyond/ (studies/beyond2_tune.toml, studies/beyond2_eval.toml;
Learned: studies/beyond3_tune.toml, studies/beyond3_eval.toml).
"""

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from analysis.detour_model import FEATURES, features, sigmoid
from cosim.kinds import DetourRule, MatchOrder
from cosim.planning import PlanView, Route, RouteAsk, shortest_route
from cosim.policy import BasePolicy, PolicyEnv

_EPS = 1e-6


@dataclass(frozen=True)
class Demand:
    """The demand that some route could make poolable on this trip, per origin junction o:
    ``cum[o, b]`` = Σ λ(o, j) · P_free(o) over the j with ⌈T(o, j) / w⌉ ≤ b (requests/s)."""

    origins: np.ndarray
    cum: np.ndarray
    bin_m: float


def pair_tails(L: Any, origins: np.ndarray, dests: np.ndarray, d: int, alpha: float
               ) -> np.ndarray:
    """T(o, j) of each pair (module docstring): the rest of A's ride from B's pick-up o to A's
    drop-off d in the matcher's order, ∞ where that order breaks B's α."""
    o_d = _rows(L, origins, np.full(len(origins), d))
    d_j = _rows(L, np.full(len(dests), d), dests)
    o_j = _rows(L, origins, dests)
    j_d = _rows(L, dests, np.full(len(dests), d))
    a_first = o_d + d_j <= o_j + j_d
    ok_b = o_d + d_j <= alpha * o_j + _EPS
    return np.where(a_first, np.where(ok_b, o_d, np.inf), o_j + j_d)


def _rows(L: Any, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """L[a, b] element-wise (a matrix or a :class:`sumo_net.shortest.DistanceTable`)."""
    return np.asarray(L[np.asarray(a, dtype=np.intp), np.asarray(b, dtype=np.intp)], float)


def up(metres: np.ndarray, bin_m: float) -> np.ndarray:
    """Metres rounded up to the grid, in bins."""
    return np.ceil(np.asarray(metres, float) / bin_m - 1e-9).astype(np.int64)


def poolable_demand(L: Any, rates: Any, free: Any, x0: int, d: int, slack0_m: float,
                    alpha: float, bin_m: float) -> Demand:
    """Every pair with λ > 0 that some route could make poolable: ⌈L(x0, o)⌉ + ⌈T(o, j)⌉ ≤
    ⌊``slack0_m``⌋ + 1 on the grid (along any route the slack falls at least as fast as the way
    to o shortens, and L obeys the triangle inequality; the one bin is what rounding L up and
    the slack down can give back at a later point) and ⌈T(o, j)⌉ ≤ ⌊``slack0_m``⌋.
    ``free(origins)``: P_free per origin."""
    n = rates.shape[0]
    top = int(math.floor(slack0_m / bin_m + 1e-9))
    cand = np.arange(n)
    reach = up(_rows(L, np.full(n, x0), cand), bin_m) + up(_rows(L, cand, np.full(n, d)), bin_m)
    near = cand[reach <= top + 1]
    empty = Demand(np.zeros(0, np.intp), np.zeros((0, 1)), bin_m)
    if top < 0 or not len(near):
        return empty
    sub = rates[near].tocoo()
    o, j, lam = near[sub.row], sub.col.astype(np.intp), np.asarray(sub.data, float)
    keep = (o != j) & (lam > 0)
    o, j, lam = o[keep], j[keep], lam[keep]
    tails = pair_tails(L, o, j, d, alpha)
    fin = np.isfinite(tails)
    o, lam, tails = o[fin], lam[fin], tails[fin]
    tb = up(tails, bin_m)
    ok = (up(_rows(L, np.full(len(o), x0), o), bin_m) + tb <= top + 1) & (tb <= top)
    o, lam, tb = o[ok], lam[ok], tb[ok]
    if not len(o):
        return empty
    uo, inv = np.unique(o, return_inverse=True)
    lam = lam * np.asarray(free(uo), float)[inv]
    hist = np.zeros((len(uo), top + 1))
    np.add.at(hist, (inv, tb), lam)
    return Demand(uo, np.cumsum(hist, axis=1), bin_m)


def point_rates(L: Any, demand: Demand, junctions: np.ndarray, bins: np.ndarray) -> np.ndarray:
    """G(x, s) at each point (junction x, s ≥ 0 bins of slack left): the rate of the poolable
    pairs, Σ_o cum[o, min(s − ⌈L(x, o)⌉, top)] over the o with s ≥ ⌈L(x, o)⌉; each distinct
    point computed once."""
    junctions = np.asarray(junctions, np.intp)
    bins = np.asarray(bins, np.int64)
    out = np.zeros(len(junctions))
    if not len(demand.origins) or not len(junctions):
        return out
    key = junctions.astype(np.int64) * (int(bins.max()) + 1) + bins
    _, first, back = np.unique(key, return_index=True, return_inverse=True)
    xs, sb = junctions[first], bins[first]
    ux, row = np.unique(xs, return_inverse=True)
    if isinstance(L, np.ndarray):
        dist = L[np.ix_(ux, demand.origins)]
    else:
        dist = np.stack([_rows(L, np.full(len(demand.origins), x), demand.origins) for x in ux])
    lb = up(dist, demand.bin_m)
    top = demand.cum.shape[1] - 1
    cum = np.concatenate([np.zeros((len(demand.origins), 1)), demand.cum], axis=1)
    k = np.clip(sb[:, None] - lb[row], -1, top) + 1  # 0: no slack left for o
    rates = cum[np.arange(len(demand.origins))[None, :], k].sum(axis=1)
    return rates[back.ravel()]


def route_points(graph: Any, edges: tuple[int, ...], pos_m: float, speed_mps: float,
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per edge of the route: its end junction, the metres from the taxi to that end, and the
    seconds driven on it at ``speed_mps``."""
    net = graph.net
    e = np.asarray(edges, dtype=np.intp)
    drive = net.edge_length_m[e].astype(float)
    if len(e) > 1:
        arcs = np.array([graph.arc_length_m[graph._arc(int(a), int(b))]
                         for a, b in zip(e[:-1], e[1:], strict=True)], float)
        drive[1:] = arcs
    drive[0] = max(float(net.edge_length_m[e[0]]) - pos_m, 0.0)
    metres = np.cumsum(drive)
    return net.edge_to[e].astype(np.intp), metres, drive / speed_mps


def slack_bins(slack_m: np.ndarray, bin_m: float) -> np.ndarray:
    """Slack rounded down to the grid, in bins (negative: none left)."""
    return np.floor(np.asarray(slack_m, float) / bin_m + 1e-9).astype(np.int64)


def route_values(L: Any, demand: Demand,
                 routes: list[tuple[np.ndarray, np.ndarray, np.ndarray]],
                 slack_at_taxi_m: float) -> np.ndarray:
    """V(R) of each route (junctions, metres from the taxi, seconds per point): Σ_k τ_k ×
    G(x_k, ⌊(slack_at_taxi_m − metres_k) / w⌋) (no slack left: 0; :func:`point_rates`)."""
    if not routes:
        return np.zeros(0)
    xs = np.concatenate([r[0] for r in routes])
    sb = slack_bins(slack_at_taxi_m - np.concatenate([r[1] for r in routes]), demand.bin_m)
    tau = np.concatenate([r[2] for r in routes])
    owner = np.repeat(np.arange(len(routes)), [len(r[0]) for r in routes])
    live = sb >= 0
    gain = np.zeros(len(xs))
    if live.any():
        gain[live] = point_rates(L, demand, xs[live], sb[live])
    return np.bincount(owner, weights=tau * gain, minlength=len(routes))


def via_edges(graph: Any, edge: int, dest: int, max_extra_m: float) -> np.ndarray:
    """The edges v with the shortest way end of ``edge`` → end of v → end of ``dest`` at most
    ``max_extra_m`` longer than the shortest (``edge`` and ``dest`` left out), and the metres
    from the end of ``edge`` to the end of each."""
    dist = graph.dist_m
    n = graph.net.n_edges
    to_v = np.asarray(dist[edge], float)
    from_v = np.asarray(dist[np.arange(n), np.full(n, dest)], float)
    base = float(dist[edge, dest])
    vias = np.nonzero(to_v + from_v <= base + max_extra_m + _EPS)[0]
    vias = vias[(vias != edge) & (vias != dest)]
    return vias, to_v[vias]


def via_routes(graph: Any, edge: int, dest: int, vias: np.ndarray) -> list[tuple[int, ...]]:
    """The simple routes 'shortest path from ``edge`` to v, then the shortest path to
    ``dest``' for v in ``vias``, once each, in the order of v."""
    seen: set[tuple[int, ...]] = set()
    out = []
    for v in np.sort(np.asarray(vias)).tolist():
        route = tuple(graph.shortest_path(edge, v) + graph.shortest_path(v, dest)[1:])
        if len(set(route)) == len(route) and route not in seen:
            seen.add(route)
            out.append(route)
    return out


class Reach(BasePolicy):
    """The route that keeps the most offered demand poolable (module docstring)."""

    @dataclass(frozen=True)
    class Settings:
        cost_per_km: float = 0.0  #: chance of a second pickup a detour km must buy
        replan_interval_s: float = 0.0  #: plan again this often (0: never)
        pool_first: bool = False  #: the pool-first match order
        use_free: bool = True  #: weight demand by P(no empty taxi within T_w)
        bin_m: float = 25.0  #: the grid of L, T and the slack (m)
        max_vias: int = 48  #: via edges tried (those of most demand where reached; 0: all)

    def __init__(self, settings: Settings | None = None) -> None:
        settings = settings or Reach.Settings()
        if settings.cost_per_km < 0:
            raise ValueError(f"cost_per_km = {settings.cost_per_km}: expected >= 0")
        if settings.bin_m <= 0 or settings.max_vias < 0:
            raise ValueError(f"bin_m = {settings.bin_m}, max_vias = {settings.max_vias}: "
                             "expected bin_m > 0, max_vias >= 0")
        if settings.replan_interval_s < 0:
            raise ValueError(f"replan_interval_s = {settings.replan_interval_s}: expected >= 0")
        self.settings = settings
        self.replan_interval_s = float(settings.replan_interval_s)
        self.match_order = MatchOrder.POOL_FIRST if settings.pool_first else None
        self.model: Any = None

    def bind(self, env: PolicyEnv) -> None:
        self.model = env.make_planner(False).model

    def route(self, ask: RouteAsk, view: PlanView) -> Route:
        shortest = shortest_route(ask, view)
        if view.detour_rule is not DetourRule.CUMULATIVE:  # the objective is the cumulative rule's
            return shortest
        return self.choose(ask, view, shortest)

    def choose(self, ask: RouteAsk, view: PlanView, shortest: Route) -> Route:
        graph, net = view.graph, view.graph.net
        assert shortest.edges is not None and shortest.length_m is not None
        start = (float(net.edge_length_m[ask.edge]) - ask.pos_m)
        tail = float(net.edge_length_m[ask.dest_edge]) - ask.dropoff_pos_m
        limit = view.alpha * ask.direct_m - ask.ridden_m  # metres A may still ride
        ride_short = graph.route_ride_length(list(shortest.edges), ask.pos_m, ask.dropoff_pos_m)
        spare = limit - ride_short
        if spare <= _EPS:
            return shortest
        rates, fleet, edge_time_s, speed = view.inputs()
        L = self.model.distance
        x0, d = int(net.edge_to[ask.edge]), int(net.edge_to[ask.dest_edge])
        slack0 = limit - start + tail  # slack at x0, to the end of the drop-off edge

        def free(junctions: np.ndarray) -> np.ndarray:
            if not self.settings.use_free:
                return np.ones(len(junctions))
            return self.model.free_probability(fleet, junctions, edge_time_s)

        w = self.settings.bin_m
        demand = poolable_demand(L, rates, free, x0, d, slack0, view.alpha, w)
        candidates = [tuple(shortest.edges)]
        if ask.replan and ask.route_ahead is not None and tuple(ask.route_ahead) != candidates[0]:
            ahead = tuple(ask.route_ahead)
            if ride_ok(graph, ahead, ask, limit):
                candidates.append(ahead)
        if not len(demand.origins):
            return shortest
        vias, to_v = via_edges(graph, ask.edge, ask.dest_edge, spare)
        slack_taxi = limit + tail  # slack at the taxi, to the end of the drop-off edge
        if self.settings.max_vias and len(vias) > self.settings.max_vias:
            # the vias of most poolable demand where the taxi reaches them
            sb = slack_bins(slack_taxi - start - to_v, w)
            at_v = np.zeros(len(vias))
            live = sb >= 0
            at_v[live] = point_rates(L, demand, net.edge_to[vias[live]], sb[live])
            vias = vias[np.argsort(-at_v, kind="stable")[:self.settings.max_vias]]
        for r in via_routes(graph, ask.edge, ask.dest_edge, vias):
            if r not in candidates and ride_ok(graph, r, ask, limit):
                candidates.append(r)
        points = [route_points(graph, r, ask.pos_m, speed) for r in candidates]
        values = route_values(L, demand, points, slack_taxi)
        lengths = np.array([p[1][-1] for p in points])
        score = self.score(values, np.maximum(lengths - lengths[0], 0.0), ask, view, shortest)
        best = int(np.argmax(score))  # the first of equals: the shortest route
        if score[best] <= score[0] + 1e-12:
            best = 0
        route = candidates[best]
        return Route(edges=route, backend="reach", status="shortest" if best == 0 else "reach",
                     J=float(1.0 - math.exp(-values[best])),
                     J_shortest=float(1.0 - math.exp(-values[0])),
                     objective=float(score[best]), shortest_length_m=shortest.length_m)

    def score(self, values: np.ndarray, extra_m: np.ndarray, ask: RouteAsk, view: PlanView,
              shortest: Route) -> np.ndarray:
        """The expected value of each candidate route (V = ``values``, ``extra_m`` metres
        longer than the ``shortest`` route): the chance of a second pickup, 1 − exp(−V), less
        ``cost_per_km`` per km of detour."""
        return (1.0 - np.exp(-values)) - self.settings.cost_per_km * extra_m / 1000.0


def ride_ok(graph: Any, route: tuple[int, ...], ask: RouteAsk, limit_m: float) -> bool:
    """A's ride along ``route`` stays within the metres left of α × direct."""
    if route[0] != ask.edge or route[-1] != ask.dest_edge:
        return False
    return graph.route_ride_length(list(route), ask.pos_m, ask.dropoff_pos_m) <= limit_m + _EPS


class Learned(Reach):
    """Reach's routes valued by a chance of a second pickup learned from logged runs (module
    docstring, "Learned")."""

    @dataclass(frozen=True)
    class Settings(Reach.Settings):
        cost_per_km: float = 0.15  #: chance of a second pickup a detour km must buy
        b_const: float = 0.0  #: the learned model's coefficients (analysis.detour_model)
        b_log_reach: float = 0.0
        b_ride_km: float = 0.0
        b_time_h: float = 0.0

    def __init__(self, settings: Settings | None = None) -> None:
        settings = settings or Learned.Settings()
        super().__init__(settings)
        self.coefficients = np.array([getattr(settings, name) for name in FEATURES])

    def score(self, values: np.ndarray, extra_m: np.ndarray, ask: RouteAsk, view: PlanView,
              shortest: Route) -> np.ndarray:
        assert shortest.length_m is not None
        x = features(values, shortest.length_m / 1000.0, view.now_s / 3600.0)
        return sigmoid(x @ self.coefficients) - self.settings.cost_per_km * extra_m / 1000.0
