"""The planner against brute force: every simple route enumerated on small random networks.

Lengths are what a car drives: edges plus the connections' internal lanes (random here). The
budget is a factor × the shortest *drivable* route (junctions may repeat), given or default.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.sparse.csgraph import dijkstra

import planner.search as bnb
from planner import FleetSnapshot, NoRouteError, PlannerParams, PlanStatus, RoutePlanner
from planner.graph import (
    BUDGET_RTOL,
    EdgeGraph,
    build_trip_graph,
    forced_ends,
    route_problems,
    walk_distances,
)
from planner.ilp import BackendMissing, LicenceRefused, build_path_model, split_solution
from planner.search import budget_table, priced_budget_table, search
from sumo_net.network import Network

BACKENDS = ["auto", "bnb", "gurobi", "highs"]


def make_network(xy, edges, connections=None, lengths=None, conn_lengths=None) -> Network:
    """A Network from junction coordinates, (from, to) edge pairs and (edge, edge) connections
    (default: every edge may follow every edge into its start junction, U-turns included)."""
    xy = np.asarray(xy, dtype=float)
    edges = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    if lengths is None:
        lengths = np.maximum(np.linalg.norm(xy[edges[:, 1]] - xy[edges[:, 0]], axis=1), 1.0)
    if connections is None:
        connections = [(e, f) for e in range(len(edges)) for f in range(len(edges))
                       if edges[e, 1] == edges[f, 0]]
    conn = np.asarray(connections, dtype=np.int64).reshape(-1, 2)
    n_e = len(edges)
    return Network(
        junction_ids=np.array([f"j{i}" for i in range(len(xy))], dtype=object),
        junction_xy=xy,
        edge_ids=np.array([f"e{k}" for k in range(n_e)], dtype=object),
        edge_from=edges[:, 0].copy(), edge_to=edges[:, 1].copy(),
        edge_length_m=np.asarray(lengths, dtype=float),
        edge_speed_mps=np.full(n_e, 13.9), edge_lanes=np.ones(n_e, dtype=np.int64),
        conn_from=conn[:, 0].copy(), conn_to=conn[:, 1].copy(),
        conn_length_m=(np.zeros(len(conn)) if conn_lengths is None
                       else np.asarray(conn_lengths, dtype=float)),
    )


def random_network(rng: np.random.Generator, max_junctions: int = 12) -> Network:
    """Random junctions, two-way or one-way links, random lengths and forbidden turns."""
    n = int(rng.integers(4, max_junctions + 1))
    xy = rng.uniform(0, 1000, (n, 2))
    pairs = set()
    order = rng.permutation(n)
    for a, b in zip(order, order[1:], strict=False):  # a spanning chain keeps it connected-ish
        pairs.add((int(a), int(b)))
    for _ in range(int(rng.integers(n, 3 * n + 1))):
        a, b = (int(x) for x in rng.choice(n, 2, replace=False))
        pairs.add((min(a, b), max(a, b)))
    edges = []
    for a, b in sorted(pairs):
        kind = rng.random()
        if kind < 0.7:
            edges += [(a, b), (b, a)]
        else:
            edges.append((a, b) if kind < 0.85 else (b, a))
    edges = np.array(edges)
    lengths = np.linalg.norm(xy[edges[:, 1]] - xy[edges[:, 0]], axis=1) * rng.uniform(1, 1.6,
                                                                                      len(edges))
    conns = []
    for e, (_, v) in enumerate(edges):
        for f in np.flatnonzero(edges[:, 0] == v):
            uturn = edges[f, 1] == edges[e, 0]
            if rng.random() < (0.3 if uturn else 0.85):
                conns.append((e, int(f)))
    internal = rng.uniform(0, 30, len(conns)) * (rng.random(len(conns)) < 0.8)
    return make_network(xy, edges, conns, np.maximum(lengths, 1.0), internal)


def random_inputs(rng: np.random.Generator, net: Network):
    n = net.n_junctions
    dense = rng.exponential(1.0, (n, n)) * (rng.random((n, n)) < 0.4) * 1e-3
    rates = sp.csr_matrix(dense)
    k = int(rng.integers(0, 4))
    fleet = FleetSnapshot(rng.uniform(0, 1000, (k, 2)), rng.uniform(0, 1000, (1, 2)),
                          (rng.integers(0, net.n_edges, 3),))
    times = rng.uniform(0, 60, net.n_edges) * (rng.random(net.n_edges) < 0.9)
    return rates, fleet, times, float(rng.uniform(1, 10))


def simple_routes(net: Network, origin: int, dest: int):
    """Every valid route: the forced start (single successors from the origin) and end (single
    predecessors to the destination), and between them a free middle whose entered junctions
    are distinct and outside those of the forced parts (its hand-over junction excepted)."""
    succ = {e: net.successors_of(e).tolist() for e in range(net.n_edges)}
    pred = {e: [] for e in range(net.n_edges)}
    for e, fs in succ.items():
        for f in fs:
            pred[f].append(e)
    to = net.edge_to.tolist()
    prefix = [origin]
    while len(succ[prefix[-1]]) == 1 and succ[prefix[-1]][0] not in prefix:
        prefix.append(succ[prefix[-1]][0])
        if prefix[-1] == dest:
            return [tuple(prefix)]
    suffix = [dest]
    while (len(pred[suffix[-1]]) == 1 and pred[suffix[-1]][0] not in prefix
           and pred[suffix[-1]][0] not in suffix):
        suffix.append(pred[suffix[-1]][0])
    suffix.reverse()
    avoid = {to[e] for e in prefix} | {to[e] for e in suffix[:-1]}
    avoid.discard(int(net.edge_from[suffix[0]]))
    routes = []
    stack = [([prefix[-1]], {to[prefix[-1]]})]
    while stack:
        middle, seen = stack.pop()
        for f in succ[middle[-1]]:
            if f == suffix[0]:
                routes.append(tuple(prefix[:-1] + middle + suffix))
            elif to[f] not in seen and to[f] not in avoid:
                stack.append((middle + [f], seen | {to[f]}))
    return routes


def route_length(net: Network, route) -> float:
    """Edges plus the internal lanes of the connections between them, computed plainly."""
    conn = {(int(a), int(b)): float(c) for a, b, c in
            zip(net.conn_from, net.conn_to, net.conn_length_m, strict=True)}
    return float(net.edge_length_m[list(route)].sum()
                 + sum(conn[(a, b)] for a, b in zip(route, route[1:], strict=False)))


def drivable_length(net: Network, origin: int, dest: int) -> float:
    """Shortest drivable route (junctions may repeat), by Dijkstra on the connection arcs."""
    n = net.n_edges
    w = net.edge_length_m[net.conn_to] + net.conn_length_m + 1e-12  # (0 would mean no arc)
    dist = dijkstra(sp.csr_matrix((w, (net.conn_from, net.conn_to)), shape=(n, n)),
                    indices=origin)
    return float(net.edge_length_m[origin] + dist[dest])


def brute_force(net: Network, origin: int, dest: int, budget: float, weight: dict[int, float]):
    """(shortest simple length, best objective within the budget or None if none fits)."""
    routes = simple_routes(net, origin, dest)
    if not routes:
        return None, None
    lengths = [route_length(net, r) for r in routes]
    fitting = [sum(weight[e] for e in r) for r, length in zip(routes, lengths, strict=True)
               if length <= budget * (1 + 1e-9)]
    return min(lengths), (max(fitting) if fitting else None)


def random_case(seed: int):
    rng = np.random.default_rng(seed)
    net = random_network(rng)
    o, d = (int(x) for x in rng.choice(net.n_edges, 2, replace=False))
    params = dict(alpha=float(rng.choice([1.0, 1.1, 1.3, 1.6, 2.5])), eta=0.01,
                  zeta=float(rng.uniform(0.5, 1.0)),
                  objective=str(rng.choice(["exact", "paper"])), time_limit_s=30.0)
    # half the cases give the budget explicitly, as the co-simulation does
    factor = float(rng.choice([1.0, 1.05, 1.2, 1.5, 2.0])) if rng.random() < 0.5 else None
    return net, o, d, params, random_inputs(rng, net), factor


@pytest.mark.parametrize("chunk", range(6))
def test_planner_matches_brute_force_on_every_backend(chunk):
    """50 random networks with a route per chunk (300 in all), four backends each: the optimum
    over simple routes within the budget, or the shortest drivable route when none fits."""
    checked, seed = 0, chunk * 10_000
    while checked < 50:
        seed += 1
        net, o, d, params, inputs, factor = random_case(seed)
        planners = {b: RoutePlanner(net, PlannerParams(backend=b, **params)) for b in BACKENDS}
        routes = simple_routes(net, o, d)
        if not routes:  # unreachable (an error), or reachable only by a route that is not simple
            for planner in planners.values():
                try:
                    plan = planner.plan(o, d, *inputs)
                except NoRouteError:
                    continue
                assert plan.status is PlanStatus.NO_SIMPLE_ROUTE
                assert route_problems(net, plan.edges, o, d) == ["visits a junction twice"]
                assert plan.length_m == pytest.approx(drivable_length(net, o, d), rel=1e-9)
            continue
        drivable = drivable_length(net, o, d)
        budget = (factor if factor is not None else params["alpha"]) * drivable
        given = budget if factor is not None else None
        probs = planners["bnb"].trip_probabilities(o, d, *inputs, budget_m=given)
        weight = dict(zip(probs.edges.tolist(), probs.weight.tolist(), strict=True))
        # (an edge missing from the trip's weights would be a pruning bug: KeyError)
        shortest, best = brute_force(net, o, d, budget, weight)
        for backend, planner in planners.items():
            plan = planner.plan(o, d, *inputs, budget_m=given)
            assert plan.budget_m == pytest.approx(budget, rel=1e-12)
            assert plan.drivable_length_m == pytest.approx(drivable, rel=1e-9)
            assert plan.shortest_length_m == pytest.approx(shortest, rel=1e-9)
            assert plan.length_m == pytest.approx(route_length(net, plan.edges), rel=1e-9)
            # the invariant: never longer than the budget, unless nothing is (then drivable)
            assert plan.length_m <= max(budget, drivable) * (1 + 1e-9)
            if best is None:
                assert plan.status is PlanStatus.SHORTEST_DRIVABLE_NO_SIMPLE_FIT, (seed, backend)
                assert plan.length_m == pytest.approx(drivable, rel=1e-9)
                continue
            assert plan.status is PlanStatus.OPTIMAL, (seed, backend, plan.attempts)
            assert route_problems(net, plan.edges, o, d, plan.budget_m) == [], (seed, backend)
            assert plan.edges in routes
            assert plan.objective == pytest.approx(best, rel=1e-6, abs=1e-12), (seed, backend)
            assert plan.objective == pytest.approx(sum(weight[e] for e in plan.edges), rel=1e-9,
                                                   abs=1e-12)
        assert all(route_problems(net, r, o, d) == [] for r in routes)
        checked += 1


@pytest.mark.parametrize("seed", range(60))
def test_search_and_ilps_match_brute_force_with_arbitrary_segment_weights(seed):
    """Weights unrelated to lengths (zeros included): the solvers alone, on the trip graph."""
    rng = np.random.default_rng(10_000 + seed)
    net = random_network(rng)
    o, d = (int(x) for x in rng.choice(net.n_edges, 2, replace=False))
    routes = simple_routes(net, o, d)
    if not routes:
        return
    lengths = {r: route_length(net, r) for r in routes}
    shortest = min(lengths.values())
    alpha = float(rng.choice([1.0, 1.2, 1.5, 3.0]))
    edge_w = rng.exponential(1.0, net.n_edges) * (rng.random(net.n_edges) < 0.7)
    best = max(edge_w[list(r)].sum() for r in routes if lengths[r] <= alpha * shortest * (1 + 1e-9))
    eg = EdgeGraph.of(net)
    ends = forced_ends(eg, o, d)
    if ends.complete:
        assert routes == [ends.prefix]
        return
    walks = walk_distances(eg, ends.prefix[-1], ends.suffix[0], avoid=ends.avoid)
    g = build_trip_graph(eg, walks, alpha * shortest - ends.fixed_length(eg))
    fixed = edge_w[list(ends.prefix[:-1] + ends.suffix[1:])].sum()
    seg_w = g.segment_sums(edge_w)
    found = search(g, seg_w, 30.0)
    assert found.proven_optimal
    assert found.value + fixed == pytest.approx(best, rel=1e-9, abs=1e-12)
    assert ends.route(g.route_edges(found.segments)) in routes
    # with the budget table from the first node: it only prunes, so the same route
    tabled = search(g, seg_w, 30.0, table_after_nodes=0)
    assert tabled.proven_optimal and tabled.segments == found.segments
    assert tabled.nodes <= found.nodes
    if g.source == g.sink:
        return
    model = build_path_model(g, seg_w)
    from planner import _gurobi, _highs

    kwargs = dict(eliminate_subtours=True, time_limit_s=30, rel_gap=1e-9, threads=1,
                  start_arcs=None)
    outcomes = [_highs.solve(model, **kwargs)]
    try:
        outcomes.append(_gurobi.solve(model, _gurobi.make_env(), **kwargs))
    except (BackendMissing, LicenceRefused):
        pass  # no Gurobi here: HiGHS alone
    for outcome in outcomes:
        assert outcome.proven_optimal
        path, cycles = split_solution(g, outcome.arcs)
        assert cycles == []
        assert ends.route(g.route_edges(path)) in routes
        assert model.c[outcome.arcs].sum() + model.c0 + fixed == pytest.approx(best, rel=1e-6,
                                                                              abs=1e-9)


def random_trip_graph(rng: np.random.Generator, alpha: float):
    """The trip graph of a random trip on a random network with a budget of ``alpha`` × its
    shortest simple route (None: no simple route, or the route is forced)."""
    net = random_network(rng)
    o, d = (int(x) for x in rng.choice(net.n_edges, 2, replace=False))
    routes = simple_routes(net, o, d)
    eg = EdgeGraph.of(net)
    ends = forced_ends(eg, o, d)
    if not routes or ends.complete:
        return None
    shortest = min(route_length(net, r) for r in routes)
    walks = walk_distances(eg, ends.prefix[-1], ends.suffix[0], avoid=ends.avoid)
    return build_trip_graph(eg, walks, alpha * shortest - ends.fixed_length(eg))


def _segment_routes(g, budget):
    """Every route of a trip graph by brute force: segment sequences from the source to the
    sink entering no junction twice, with their lengths, within ``budget``."""
    succ = {}
    for a, (t, h) in enumerate(zip(g.arc_tail.tolist(), g.arc_head.tolist(), strict=True)):
        succ.setdefault(t, []).append((h, float(g.arc_length[a])))
    routes = []
    stack = [([g.source], set(g.seg_junctions[g.source].tolist()), float(g.seg_length[g.source]))]
    while stack:
        path, seen, length = stack.pop()
        if path[-1] == g.sink:
            routes.append((path, length))
            continue
        for h, arc_m in succ.get(path[-1], []):
            junctions = set(g.seg_junctions[h].tolist())
            if not junctions & seen and length + arc_m <= budget:
                stack.append((path + [h], seen | junctions, length + arc_m))
    return routes


def _weighted_random_trip(rng: np.random.Generator, alphas):
    """A random trip graph (budget α × its shortest route, α drawn from ``alphas``) with
    random segment weights and, in half the cases, a price per metre on the arcs: (g,
    weight, gain per arc, budget), or None (no trip graph)."""
    g = random_trip_graph(rng, float(rng.choice(alphas)))
    if g is None:
        return None
    weight = rng.exponential(1.0, g.n_segments) * (rng.random(g.n_segments) < 0.7)
    gain = weight[g.arc_head]
    if rng.random() < 0.5:
        gain = gain - float(rng.uniform(0, 0.01)) * g.arc_length
    return g, weight, gain, g.budget_m * (1 + BUDGET_RTOL)


def _arc_index(g) -> dict[tuple[int, int], int]:
    """(tail, head) segments → the arc between them."""
    return {(int(t), int(h)): a for a, (t, h) in enumerate(zip(g.arc_tail, g.arc_head,
                                                            strict=True))}


def _route_points(g, gain, routes):
    """Every point of every route: (route, i, t, slack, rest) for the route's (i + 1)-th
    segment t, the metres of budget slack left on entering it and the gain of the rest."""
    arc_of = _arc_index(g)
    budget = g.budget_m * (1 + BUDGET_RTOL)
    for path, _ in routes:
        arcs = [arc_of[(a, b)] for a, b in zip(path, path[1:], strict=False)]
        used = float(g.seg_length[g.source])
        for i, t in enumerate(path[1:]):
            used += float(g.arc_length[arcs[i]])
            yield path, i, t, budget - used - float(g.to_sink_m[t]), float(gain[arcs[i + 1:]].sum())


def test_budget_table_bounds_every_route_from_every_point():
    """U[⌊(e + m)/Δ⌋, t] ≥ what the rest of any route collects, at every segment t of every
    route within the budget (e: the slack left there), on random trips with bins of 25 m and
    of 1–400 m, random weights and, in half the cases, a price per metre on the arcs; and
    equal to it somewhere (the table is not loose everywhere)."""
    graphs = points = tight = 0
    for seed in range(150):
        rng = np.random.default_rng(20_000 + seed)
        trip = _weighted_random_trip(rng, [1.0, 1.3, 2.0, 3.0])
        if trip is None:
            continue
        g, _, gain, budget = trip
        # bins of 25 m, of 1–400 m, and widened to keep the table within 10 entries
        for bin_m, most in ((25.0, None), (float(rng.uniform(1, 400)), None), (25.0, 10)):
            saved = bnb.BUDGET_TABLE_BIN_M, bnb.BUDGET_TABLE_MAX_ENTRIES
            bnb.BUDGET_TABLE_BIN_M = bin_m
            bnb.BUDGET_TABLE_MAX_ENTRIES = most or saved[1]
            try:
                table, used_bin, margin = budget_table(g, gain, budget)
            finally:
                bnb.BUDGET_TABLE_BIN_M, bnb.BUDGET_TABLE_MAX_ENTRIES = saved
            if not table.size:
                continue
            assert used_bin >= bin_m and (used_bin == bin_m or table.size <= 10 + g.n_segments)
            graphs += 1
            for _, _, t, slack, rest in _route_points(g, gain, _segment_routes(g, budget)):
                j = min(int((slack + margin) / used_bin), table.shape[0] - 1)
                assert rest <= table[j, t] + 1e-9 * (1 + abs(table[j, t]))
                tight += rest >= table[j, t] - 1e-9 * (1 + abs(table[j, t]))
                points += 1
    assert graphs >= 50 and points >= 1000 and tight >= 100, (graphs, points, tight)


def test_priced_budget_table_bounds_every_route_from_every_point():
    """With the junction prices the subgradient steps find (towards a random share of the
    best route's value), U_π[⌊(e + m)/Δ⌋, t] + the prices of the junctions not yet visited ≥
    what the rest of any route collects, at every segment t of every route within the budget,
    and at the source; on random trips, random weights and in half the cases a price per metre.
    Non-vacuous: prices are set on many trips and lower the source's bound below the unpriced
    table's on some."""
    graphs = priced = lowered = points = 0
    for seed in range(150):
        rng = np.random.default_rng(40_000 + seed)
        trip = _weighted_random_trip(rng, [1.3, 2.0, 3.0])
        if trip is None:
            continue
        g, weight, gain, budget = trip
        plain, bin_m, margin = budget_table(g, gain, budget)
        if not plain.size:
            continue
        routes = _segment_routes(g, budget)
        arc_of = _arc_index(g)
        values = [float(weight[g.source] + sum(gain[arc_of[(a, b)]] for a, b in
                                                zip(path, path[1:], strict=False)))
                  for path, _ in routes]
        lower = max(values) * float(rng.uniform(0.5, 1.0))
        table, price, price_all = priced_budget_table(g, weight, gain, budget, lower)
        graphs += 1
        priced += price_all > 0
        root = weight[g.source] + table[-1, g.source] + price_all - price[g.source]
        assert max(values) <= root + 1e-9 * (1 + abs(root))
        lowered += root < weight[g.source] + plain[-1, g.source] - 1e-9
        for path, i, t, slack, rest in _route_points(g, gain, routes):
            j = min(int((slack + margin) / bin_m), table.shape[0] - 1)
            bound = table[j, t] + price_all - float(price[path[:i + 2]].sum())
            assert rest <= bound + 1e-9 * (1 + abs(bound))
            points += 1
    assert graphs >= 50 and priced >= 20 and lowered >= 5 and points >= 1000, (
        graphs, priced, lowered, points)


def test_budget_table_margin_gives_back_a_bin_a_negative_slack_took():
    """By hand: the chain 0 → 1 → 2 → 3 (sink) of 10-m arcs, segment 0 of 10 m, budget 40.5 m,
    and a distance to the sink at 2 one metre short (9 m instead of 10, the kind of error a
    float sum makes, here large): arc 1 → 2 then takes −1 m of slack, counted as 0, and
    2 → 3 takes +1 m. Entered at 1 with 0.5 m of slack, the route's rest is within it (−1 + 1
    = 0), yet its binned slacks sum to 1 bin of 1 m: only the margin (n × 1 m + 1 mm) lets the
    table see it."""
    from types import SimpleNamespace

    g = SimpleNamespace(
        n_segments=4, source=0, sink=3, seg_length=np.array([10.0, 10.0, 10.0, 10.0]),
        arc_tail=np.array([0, 1, 2]), arc_head=np.array([1, 2, 3]),
        arc_length=np.array([10.0, 10.0, 10.0]), to_sink_m=np.array([30.0, 20.0, 9.0, 0.0]))
    gain = np.array([1.0, 2.0, 4.0])  # the heads' weights: segments 1, 2, 3
    saved = bnb.BUDGET_TABLE_BIN_M
    bnb.BUDGET_TABLE_BIN_M = 1.0
    try:
        table, bin_m, margin = budget_table(g, gain, 40.5)
    finally:
        bnb.BUDGET_TABLE_BIN_M = saved
    assert bin_m == 1.0 and margin == pytest.approx(4.001)
    slack_at_1 = 40.5 - 10.0 - 10.0 - 20.0
    j = min(int((slack_at_1 + margin) / bin_m), table.shape[0] - 1)
    assert table[j, 1] == 6.0  # the rest of the route: segments 2 and 3
    assert table[int(slack_at_1 / bin_m), 1] == -np.inf  # without the margin: no route


def test_budget_table_is_skipped_when_arcs_in_one_bin_close_a_cycle():
    """With one bin wider than the whole slack every arc stays in bin 0: a trip graph with a
    cycle gets no table, and the search (told to use it from the first node) is still exact."""
    for seed in range(200):
        rng = np.random.default_rng(30_000 + seed)
        g = random_trip_graph(rng, 3.0)
        if g is None:
            continue
        weight = rng.exponential(1.0, g.n_segments)
        bnb.BUDGET_TABLE_BIN_M, saved = 1e9, bnb.BUDGET_TABLE_BIN_M
        try:
            table, _, _ = budget_table(g, weight[g.arc_head], g.budget_m)
            tabled = search(g, weight, 30.0, table_after_nodes=0)
        finally:
            bnb.BUDGET_TABLE_BIN_M = saved
        if table.size:
            continue  # no cycle in this trip graph
        plain = search(g, weight, 30.0)
        assert tabled.proven_optimal and tabled.segments == plain.segments
        return
    pytest.fail("no random trip graph with a cycle")
