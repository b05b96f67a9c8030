"""Issue 33, second and third rounds (examples/policies/beyond2.py, ``Reach`` and ``Learned``):
the objective V(R) and the route chosen against brute force on the 5×5 grid (every demand pair
checked one by one with Floyd–Warshall distances; every via edge tried), and, on a scripted grid
run, every rider inside their detour rule and every planned ride within α × direct."""

from __future__ import annotations

import csv
import itertools
import json
import math
from pathlib import Path

import numpy as np
import pytest
import scipy.sparse as sp

from cosim.kinds import DetourRule
from cosim.planning import PlanView, RouteAsk, decide_route, shortest_route
from cosim.policy import _module as policy_module
from sumo_net.shortest import RoadGraph

ROOT = Path(__file__).resolve().parent.parent
BEYOND2 = ROOT / "examples" / "policies" / "beyond2.py"
ALPHA = 1.6
W = 25.0  #: the policy's grid (bin_m)


def _module():
    """The policy file, imported by the loader `--policy` uses."""
    return policy_module(str(BEYOND2), str(BEYOND2))


@pytest.fixture(scope="module")
def grid(grid_net):
    from sumo_net.network import load_network

    net = load_network(grid_net)
    return net, RoadGraph(net)


def floyd_warshall(net) -> np.ndarray:
    """Junction distances by Floyd–Warshall over the edges (the shortest of parallel edges)."""
    n = net.n_junctions
    d = np.full((n, n), np.inf)
    np.fill_diagonal(d, 0.0)
    for e in range(net.n_edges):
        a, b = int(net.edge_from[e]), int(net.edge_to[e])
        d[a, b] = min(d[a, b], float(net.edge_length_m[e]))
    for k in range(n):
        d = np.minimum(d, d[:, [k]] + d[[k], :])
    return d


class FakeModel:
    """The planner's match model as Reach uses it: junction distances and P_free."""

    def __init__(self, distance, free):
        self.distance, self.free = distance, free

    def free_probability(self, fleet, junctions, edge_time_s):
        return self.free[np.asarray(junctions)]


def naive_value(net, graph, L, lam, free, edges, pos, limit_plus_tail, speed) -> float:
    """V(R) from its definition, pair by pair and point by point."""
    value, metres = 0.0, 0.0
    d = int(net.edge_to[edges[-1]])
    for k, e in enumerate(edges):
        if k == 0:
            drive = float(net.edge_length_m[e]) - pos
        else:
            drive = float(graph.route_ride_length(  # the arc: e's length and its connection
                [edges[k - 1], e], float(net.edge_length_m[edges[k - 1]]),
                float(net.edge_length_m[e])))
        metres += drive
        sigma = math.floor(round((limit_plus_tail - metres) / W, 9))  # bins, rounded down
        if sigma < 0:
            continue
        x = int(net.edge_to[e])
        rate = 0.0
        for o, j in itertools.product(range(net.n_junctions), repeat=2):
            if o == j or lam[o, j] <= 0:
                continue
            if L[o, d] + L[d, j] <= L[o, j] + L[j, d]:  # A first, the shorter order
                if L[o, d] + L[d, j] > ALPHA * L[o, j] + 1e-6:
                    continue
                tail = L[o, d]
            else:
                tail = L[o, j] + L[j, d]
            if math.ceil(round(L[x, o] / W, 9)) + math.ceil(round(tail / W, 9)) <= sigma:
                rate += lam[o, j] * free[o]
        value += drive / speed * rate
    return value


def setup(grid, seed=0, clustered=True):
    net, graph = grid
    rng = np.random.default_rng(seed)
    n = net.n_junctions
    lam = rng.uniform(0, 2e-4, (n, n)) * (rng.uniform(size=(n, n)) < 0.3)
    if clustered:  # a hot corner off the straight way, free of empty taxis
        hot = [i for i, jid in enumerate(net.junction_ids) if jid in ("A4", "B4", "A3")]
        lam[hot, :] *= 50
    np.fill_diagonal(lam, 0.0)
    free = rng.uniform(0.2, 1.0, n)
    L = floyd_warshall(net)
    return net, graph, L, lam, free


def make_ask(net, graph, edge, dest, ridden=0.0, pos=0.0):
    e, d = net.edge(edge), net.edge(dest)
    drop = float(net.edge_length_m[d])
    direct = graph.ride_length(e, pos, d, drop) + ridden
    return RouteAsk(taxi=0, request_id="A", edge=e, pos_m=pos, brake_gap_m=5.0, dest_edge=d,
                    dropoff_pos_m=drop, direct_m=direct, ridden_m=ridden)


def make_view(graph, lam, speed=10.0, rule=DetourRule.CUMULATIVE):
    rates = sp.csr_matrix(lam)
    inputs = lambda: (rates, None, graph.net.edge_length_m / speed, speed)  # noqa: E731
    return PlanView(now_s=0.0, graph=graph, alpha=ALPHA, budget_factor=ALPHA, detour_rule=rule,
                    inputs=inputs)


def one_via_family(net, graph, ask, shortest_edges, limit_m):
    """Reach's family by brute force: the shortest route, then every edge as the via point
    (simple routes with A's ride within ``limit_m``), once each."""
    family = [tuple(shortest_edges)]
    for v in range(net.n_edges):
        if v in (ask.edge, ask.dest_edge):
            continue
        r = tuple(graph.shortest_path(ask.edge, v) + graph.shortest_path(v, ask.dest_edge)[1:])
        ride = graph.route_ride_length(list(r), ask.pos_m, ask.dropoff_pos_m)
        if len(set(r)) == len(r) and ride <= limit_m + 1e-6 and r not in family:
            family.append(r)
    return family


def reach_policy(mod, L, free, **settings):
    policy = mod.Reach(mod.Reach.Settings(**settings))
    policy.model = FakeModel(L, free)
    return policy


@pytest.mark.parametrize("seed, edge, dest, ridden", [
    (0, "A0B0", "D4E4", 0.0), (1, "A0A1", "E3E4", 0.0), (2, "B1C1", "D4E4", 150.0),
    (3, "A0B0", "E0E1", 0.0),
    # the prune at the taxi's junction keeps what rounding gives back one bin later (A2's pairs)
    (2, "B1C1", "D4E4", 0.0), (4, "C0C1", "A4B4", 0.0), (5, "E0D0", "A3A4", 80.0),
    (6, "B0B1", "E2E3", 0.0), (7, "A1B1", "D3D4", 40.0)])
def test_value_and_choice_match_brute_force(grid, seed, edge, dest, ridden):
    mod = _module()
    net, graph, L, lam, free = setup(grid, seed)
    ask = make_ask(net, graph, edge, dest, ridden)
    view = make_view(graph, lam)
    policy = reach_policy(mod, L, free)
    speed = 10.0
    limit = ALPHA * ask.direct_m - ask.ridden_m
    tail = float(net.edge_length_m[ask.dest_edge]) - ask.dropoff_pos_m
    short = shortest_route(ask, view).edges
    family = one_via_family(net, graph, ask, short, limit)
    assert len(family) > 3
    naive = [naive_value(net, graph, L, lam, free, r, ask.pos_m, limit + tail, speed)
             for r in family]
    # the policy's own values of the same routes
    demand = mod.poolable_demand(L, sp.csr_matrix(lam), lambda js: free[js],
                                 int(net.edge_to[ask.edge]), int(net.edge_to[ask.dest_edge]),
                                 limit + tail - (float(net.edge_length_m[ask.edge]) - ask.pos_m),
                                 ALPHA, W)
    points = [mod.route_points(graph, r, ask.pos_m, speed) for r in family]
    fast = mod.route_values(L, demand, points, limit + tail)
    assert fast == pytest.approx(naive, rel=1e-9, abs=1e-12)
    # the choice: the best expected value over the family (ties: the shortest route)
    lengths = [p[1][-1] for p in points]
    for cost in (0.0, 0.05, 0.5):
        policy = reach_policy(mod, L, free, cost_per_km=cost, max_vias=0, bin_m=W)
        score = [(1 - math.exp(-v)) - cost * max(ln - lengths[0], 0) / 1000
                 for v, ln in zip(naive, lengths, strict=True)]
        got = policy.route(ask, view)
        assert got.edges in family
        k = family.index(got.edges)
        assert score[k] == pytest.approx(max(score), abs=1e-9)
        if max(score) <= score[0] + 1e-12:
            assert got.edges == tuple(short)
        # a few vias only: a route of the family, never worse than the shortest
        few = reach_policy(mod, L, free, cost_per_km=cost, max_vias=3, bin_m=W).route(ask, view)
        assert few.edges in family and score[family.index(few.edges)] >= score[0] - 1e-12


def test_the_hot_corner_pulls_the_route_and_a_high_cost_keeps_it_straight(grid):
    mod = _module()
    net, graph, L, lam, free = setup(grid, 0)
    ask = make_ask(net, graph, "A0B0", "D4E4")
    view = make_view(graph, lam)
    short = shortest_route(ask, view)
    got = reach_policy(mod, L, free).route(ask, view)
    assert got.status == "reach" and got.J > got.J_shortest
    assert graph.route_ride_length(list(got.edges), 0.0, ask.dropoff_pos_m) <= \
        ALPHA * ask.direct_m + 1e-6
    # a high price for detours: a route as short as the shortest (the grid has many)
    dear = reach_policy(mod, L, free, cost_per_km=100.0).route(ask, view)
    assert graph.route_ride_length(list(dear.edges), 0.0, ask.dropoff_pos_m) == \
        pytest.approx(short.length_m)
    # the remaining rule is not the objective's: the shortest route
    rem = make_view(graph, lam, rule=DetourRule.REMAINING)
    assert reach_policy(mod, L, free).route(ask, rem).edges == short.edges


def test_no_slack_no_detour_and_the_decision_is_checked(grid):
    mod = _module()
    net, graph, L, lam, free = setup(grid, 0)
    a = make_ask(net, graph, "A0B0", "D4E4")
    view = make_view(graph, lam)
    # A has ridden so much that only the shortest route is left within α
    tight = RouteAsk(**{**a.__dict__, "ridden_m": (ALPHA - 1.0) * a.direct_m})
    got = reach_policy(mod, L, free).route(tight, view).edges
    assert graph.route_ride_length(list(got), 0.0, a.dropoff_pos_m) == \
        pytest.approx(shortest_route(a, view).length_m)
    # as a user policy, its route is checked and kept: inside α × direct
    d = decide_route(a, view, reach_policy(mod, L, free), trusted=False)
    assert d is not None and d.row["status"] == "reach"
    assert d.row["planned_ride_m"] <= ALPHA * a.direct_m + 1e-6
    assert d.row["length_m"] > d.row["shortest_length_m"]


def rows(path: Path) -> list[dict]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


@pytest.mark.sumo
@pytest.mark.parametrize("name, settings", [
    ("Reach", ()), ("Reach", ("policy.replan_interval_s=60", "policy.pool_first=true")),
    ("Reach", ("policy.cost_per_km=0.05", "policy.use_free=false")),
    ("Learned", ("policy.cost_per_km=0", "policy.b_const=-0.7", "policy.b_log_reach=0.8",
                 "policy.b_ride_km=0.2", "policy.b_time_h=-0.3"))])
def test_reach_keeps_both_riders_inside_their_detour_rule(grid_net, tmp_path, name, settings):
    from cosim.run import run
    from cosim.scenario import load_scenario

    sc = load_scenario(None, [f"net={grid_net}", "world=paper", f"policy={BEYOND2}:{name}",
                              "demand.synthetic_uniform=true", "demand.requests_per_hour=[1500]",
                              "background.vehicles_per_hour=0", "fleet.size=6",
                              f"matching.alpha={ALPHA}", "duration_s=1500",
                              "demand.wind_down_s=600", *settings])
    result = run(sc, tmp_path)
    summary = json.loads((result.run_dir / "summary.json").read_text())
    assert result.status == "complete", summary.get("failed_checks")
    assert summary["shared_completed"] > 0
    done = [r for r in rows(result.run_dir / "requests.csv") if r["status"] == "completed"]
    assert done
    for r in done:  # the detour rule, as the matcher and the checks read it (odometer slack)
        assert float(r["ride_distance_m"]) <= ALPHA * float(r["direct_distance_m"]) + 100.0, r
    plans = rows(result.run_dir / "plans.csv")
    assert plans
    detours = 0
    for p in plans:  # every plan keeps A within α × direct: A keeps the matcher's rule
        assert float(p["planned_ride_m"]) <= ALPHA * float(p["direct_distance_m"]) + 1e-3, p
        detours += float(p["length_m"]) > float(p["shortest_length_m"]) + 0.1
    if "policy.cost_per_km=0.05" not in settings:
        assert detours > 0  # the rule is tested on real detours


# -- Learned: Reach's family valued by a learned chance of a second pickup ---------------------

def learned_policy(mod, L, free, coefficients, **settings):
    names = ("b_const", "b_log_reach", "b_ride_km", "b_time_h")
    policy = mod.Learned(mod.Learned.Settings(**dict(zip(names, coefficients, strict=True)),
                                              **settings))
    policy.model = FakeModel(L, free)
    return policy


@pytest.mark.parametrize("seed, edge, dest, coefficients, cost", [
    (0, "A0B0", "D4E4", (-0.7, 0.8, 0.2, -0.3), 0.15),
    (1, "A0A1", "E3E4", (-2.0, 1.5, 0.0, 0.0), 0.0),
    (3, "A0B0", "E0E1", (0.5, 0.3, -0.1, 0.2), 0.05),
    (2, "B1C1", "D4E4", (-1.0, 0.0, 0.3, 0.0), 0.1)])   # V plays no part: the shortest
def test_learned_choice_matches_brute_force(grid, seed, edge, dest, coefficients, cost):
    """Learned takes, of every one-via route within A's rule, the one with the highest
    σ(b · [1, log(V + V0), ride_km, time_h]) − cost × detour km, V by brute force."""
    mod = _module()
    net, graph, L, lam, free = setup(grid, seed)
    ask = make_ask(net, graph, edge, dest)
    view = PlanView(**{**make_view(graph, lam).__dict__, "now_s": 5400.0})
    limit = ALPHA * ask.direct_m
    tail = float(net.edge_length_m[ask.dest_edge]) - ask.dropoff_pos_m
    short = shortest_route(ask, view)
    family = one_via_family(net, graph, ask, short.edges, limit)
    values = [naive_value(net, graph, L, lam, free, r, ask.pos_m, limit + tail, 10.0)
              for r in family]
    lengths = [graph.route_ride_length(list(r), ask.pos_m, float(net.edge_length_m[r[-1]]))
               for r in family]
    b0, b1, b2, b3 = coefficients
    score = [1 / (1 + math.exp(-(b0 + b1 * math.log(v + 0.01) + b2 * short.length_m / 1000
                                 + b3 * 1.5))) - cost * max(ln - lengths[0], 0) / 1000
             for v, ln in zip(values, lengths, strict=True)]
    got = learned_policy(mod, L, free, coefficients, cost_per_km=cost, max_vias=0).route(ask, view)
    assert got.edges in family
    assert score[family.index(got.edges)] == pytest.approx(max(score), abs=1e-9)
    if max(score) <= score[0] + 1e-12:
        assert got.edges == tuple(short.edges)
    if b1 == 0.0:  # V plays no part: no detour buys anything
        assert got.edges == tuple(short.edges)
    # J is still Reach's 1 − exp(−V) of the route taken (what a later fit reads)
    assert got.J == pytest.approx(1 - math.exp(-values[family.index(got.edges)]), abs=1e-12)
