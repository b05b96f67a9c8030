"""The planner on hand-made networks: the probability model by hand, the demand claim, bad input,
solver fallbacks, time limits and the paper's subtours."""

from __future__ import annotations

import logging
import math
import sys
from types import SimpleNamespace

import numpy as np
import pytest
import scipy.sparse as sp

import planner.search
from planner import (
    FleetSnapshot,
    InvalidInputError,
    InvalidParameterError,
    NoRouteError,
    PlannerError,
    PlannerParams,
    PlanStatus,
    RoutePlanner,
)
from planner.graph import route_problems
from planner.ilp import LicenceRefused
from planner.paper import solve_paper_ilp
from planner.probability import edge_log_no_match
from tests.test_planner_bruteforce import make_network

# -- the probability model by hand ---------------------------------------------------------------

A, B, C = 0, 1, 2


def line_network():
    """A(0,0) — B(100,0) — C(300,0), two-way."""
    return make_network([[0, 0], [100, 0], [300, 0]], [(A, B), (B, A), (B, C), (C, B)])


def line_rates():
    r = np.zeros((3, 3))
    r[A, C], r[B, C], r[B, A], r[C, A] = 0.01, 0.02, 0.03, 0.05
    return sp.csr_matrix(r)


def test_attraction_by_hand():
    net = line_network()
    model = RoutePlanner(net).model
    att = model.attraction(A, C, line_rates(), np.array([A, B, C]))
    # L_s(A,C) = 300. A→C: L_p = 300, ratio (300+300)/600 = 1.
    # B→C: L_p = min(100+200+0, 100+200+0) = 300, ratio (300+200)/600 = 5/6.
    # B→A: L_p = min(100+100+300, 100+200+300) = 500, ratio (300+100)/1000 = 0.4.
    # C→A: L_p = min(300+300+300, 300+0+300) = 600, ratio (300+300)/1200 = 0.5.
    assert att == pytest.approx([0.01, 0.02 * 5 / 6 + 0.03 * 0.4, 0.05 * 0.5], rel=1e-12)


def test_taxis_node_probability_and_edge_probability_by_hand_with_an_empty_junction():
    net = line_network()
    params = PlannerParams(zeta=0.9, eta=0.1, wait_s=12.0)
    model = RoutePlanner(net, params).model
    fleet = FleetSnapshot(empty_xy=np.array([[0.0, 50.0]]),   # 50 m from A, 111.8 m from B
                          drop_xy=np.array([[300.0, 130.0]]),  # 130 m from C: too far
                          partial_routes=(np.array([0]),))     # along A→B: A and B, not C
    nodes = model.node_probabilities(A, C, line_rates(), fleet, np.array([A, B, C]), 10.0)
    assert nodes.taxis == pytest.approx([1.5, 1.5, 0.0])
    att = np.array([0.01, 0.02 * 5 / 6 + 0.03 * 0.4, 0.025])
    # n(C) = 0 is floored at min_taxis = 0.5 (the planning taxi itself)
    expected = 1 - 0.9 * np.exp(-att / (0.1 * np.array([1.5, 1.5, 0.5])))
    assert nodes.probability == pytest.approx(expected, rel=1e-12)
    # P_AB = 1 − (1 − p_edge)^T̂ with p_edge the mean of its end nodes
    p_edge = (expected[A] + expected[B]) / 2
    log_q = edge_log_no_match(expected[[A]], expected[[B]], np.array([10.0]))
    assert -np.expm1(log_q[0]) == pytest.approx(1 - (1 - p_edge) ** 10, rel=1e-12)


def test_no_taxi_and_no_demand_is_not_degenerate_and_huge_demand_is_capped():
    net = line_network()
    model = RoutePlanner(net, PlannerParams(zeta=1.0, min_taxis=0.25)).model
    junctions = np.array([A, B, C])
    none = model.node_probabilities(A, C, sp.csr_matrix((3, 3)), FleetSnapshot.empty(),
                                    junctions, 10.0)
    assert none.taxis.tolist() == [0, 0, 0]
    assert none.probability.tolist() == [0.0, 0.0, 0.0]  # 0 / (η·n_min), not 0/0
    huge = model.node_probabilities(A, C, line_rates() * 1e6, FleetSnapshot.empty(),
                                    junctions, 10.0)
    assert np.all(huge.probability == model.params.max_node_probability)
    assert np.isfinite(edge_log_no_match(huge.probability[[0]], huge.probability[[1]],
                                         np.array([100.0]))).all()


def test_a_partial_route_counts_once_where_it_passes_mid_edge():
    net = make_network([[0, 0], [1000, 0], [500, 100], [500, -100]],
                       [(0, 1), (1, 0), (2, 3), (3, 2)])
    model = RoutePlanner(net, PlannerParams(wait_s=11.0)).model
    route = np.array([0, 1, 0])  # A→B→A: passes (500, ±100) at 100 m, its vertices 510 m away
    counts = model.taxis_near(FleetSnapshot(np.zeros((0, 2)), np.zeros((0, 2)), (route,)),
                              np.array([0, 2, 3]), radius_m=110.0)
    assert counts.tolist() == [0.5, 0.5, 0.5]


# -- the planner on a two-way choice ---------------------------------------------------------------

JX, JO, JS1, JS2, JR, JD, JY = range(7)


def choice_network():
    """Origin edge X→O, destination edge D→Y; a short route O→S1→S2→D and a long one O→R→D."""
    xy = [[-100, 0], [0, 0], [300, 100], [600, 100], [450, -400], [900, 0], [1000, 0]]
    edges = [(JX, JO), (JO, JS1), (JS1, JS2), (JS2, JD), (JO, JR), (JR, JD), (JD, JY)]
    conns = [(0, 1), (0, 4), (1, 2), (2, 3), (3, 6), (4, 5), (5, 6)]
    return make_network(xy, edges, conns)


SHORT, LONG = (0, 1, 2, 3, 6), (0, 4, 5, 6)


def choice_inputs(planner_: RoutePlanner, x_short: float, x_long: float):
    """Rates that give λ_Att/(η·n_min) = x at S1, S2 and R (requests towards Y), no taxis."""
    model, p = planner_.model, planner_.params
    unit = sp.csr_matrix(([1.0, 1.0, 1.0], ([JS1, JS2, JR], [JY, JY, JY])), shape=(7, 7))
    ratio = model.attraction(JO, JD, unit, np.array([JS1, JS2, JR]))
    target = np.array([x_short, x_short, x_long]) * p.eta * p.min_taxis
    rates = sp.csr_matrix((target / ratio, ([JS1, JS2, JR], [JY, JY, JY])), shape=(7, 7))
    times = np.array([0.0, 60, 60, 60, 60, 60, 0.0])
    return rates, FleetSnapshot.empty(), times, 10.0


def test_doubled_demand_gives_a_route_no_longer_than_the_original():
    """With equal travel times the short route collects 2f(x_S) + x_S (its middle edge has demand
    at both ends, −log(1 − p) = x there) and the long one 2f(x_R), f(x) = −log((1 + e^−x)/2).
    f saturates, x does not: at x_S = 0.2, x_R = 0.47 the long route wins (0.415 > 0.390);
    doubling demand (0.4, 0.94) makes the short route win (0.760 > 0.727)."""
    planner_ = RoutePlanner(choice_network(), PlannerParams(alpha=1.3))
    rates, fleet, times, speed = choice_inputs(planner_, 0.2, 0.47)
    once = planner_.plan(0, 6, rates, fleet, times, speed)
    twice = planner_.plan(0, 6, rates * 2, fleet, times, speed)
    assert once.edges == LONG and twice.edges == SHORT
    assert twice.length_m <= once.length_m
    assert once.status is twice.status is PlanStatus.OPTIMAL


def test_plan_fields_and_exact_J():
    net = choice_network()
    planner_ = RoutePlanner(net, PlannerParams(alpha=1.3))
    rates, fleet, times, speed = choice_inputs(planner_, 0.2, 0.47)
    inputs = rates, fleet, times / 60, speed  # J well away from 1
    plan = planner_.plan(0, 6, *inputs)
    probs = planner_.trip_probabilities(0, 6, *inputs)
    P = dict(zip(probs.edges.tolist(), probs.match_probability.tolist(), strict=True))
    assert plan.J == pytest.approx(1 - math.prod(1 - P[e] for e in plan.edges), rel=1e-12)
    assert plan.J_shortest == pytest.approx(1 - math.prod(1 - P[e] for e in SHORT), rel=1e-12)
    assert plan.objective == pytest.approx(-math.log(1 - plan.J), rel=1e-12)
    assert plan.shortest_edges == SHORT
    assert plan.length_m == pytest.approx(net.edge_length_m[list(LONG)].sum())
    assert plan.budget_m == pytest.approx(1.3 * plan.shortest_length_m)
    assert plan.backend == "bnb" and plan.size.segments >= 2
    t = plan.timings
    assert min(t.probabilities_ms, t.build_ms, t.solve_ms) >= 0
    assert t.total_ms >= t.probabilities_ms + t.solve_ms
    paper = RoutePlanner(net, PlannerParams(alpha=1.3, objective="paper")).plan(0, 6, *inputs)
    assert paper.objective == pytest.approx(sum(P[e] for e in paper.edges), rel=1e-12)
    short = planner_.shortest(0, 6)
    assert short.edges == SHORT and short.status is PlanStatus.SHORTEST
    assert math.isnan(short.J)


def test_string_edge_ids_are_accepted():
    planner_ = RoutePlanner(choice_network())
    assert planner_.shortest("e0", "e6").edges == SHORT


# -- bad input -------------------------------------------------------------------------------------


@pytest.fixture
def choice():
    planner_ = RoutePlanner(choice_network(), PlannerParams(alpha=1.3))
    return planner_, choice_inputs(planner_, 0.2, 0.47)


def test_origin_equal_to_destination(choice):
    planner_, inputs = choice
    with pytest.raises(InvalidInputError, match="origin and destination are the same edge"):
        planner_.plan(3, 3, *inputs)


def test_edge_not_in_the_network(choice):
    planner_, inputs = choice
    with pytest.raises(InvalidInputError, match="dest_edge 99 is not an edge of the network"):
        planner_.plan(0, 99, *inputs)
    with pytest.raises(InvalidInputError, match="origin_edge -1 is not an edge"):
        planner_.shortest(-1, 6)
    with pytest.raises(InvalidInputError, match="'nope' is not in the network"):
        planner_.shortest("nope", 6)
    with pytest.raises(InvalidInputError, match="must be an edge index"):
        planner_.shortest(1.5, 6)


def test_unreachable_destination(choice):
    planner_, inputs = choice
    with pytest.raises(NoRouteError, match="cannot be reached from origin edge e6"):
        planner_.plan(6, 0, *inputs)  # one-way network: nothing leads back


def test_a_route_may_pass_the_junction_behind_the_taxi_again():
    """Picked up on A→B, dropping off on B→A: U-turn at B; A is behind the taxi, not a visit."""
    net = line_network()
    plan = RoutePlanner(net).shortest(0, 1)
    assert plan.edges == (0, 1)
    assert route_problems(net, plan.edges, 0, 1) == []


def test_a_forced_detour_may_repeat_a_junction():
    """P→A, then A→B→A (U-turn at the dead end B) is the only way on to A→Q: forced, valid."""
    net = make_network([[0, 0], [100, 0], [200, 0], [100, 100]],
                       [(0, 1), (1, 2), (2, 1), (1, 3)], [(0, 1), (1, 2), (2, 3)])
    rates = sp.csr_matrix(([1e-3], ([1], [3])), shape=(4, 4))
    plan = RoutePlanner(net).plan(0, 3, rates, FleetSnapshot.empty(), np.full(4, 10.0), 10.0)
    assert plan.edges == (0, 1, 2, 3) and plan.status is PlanStatus.OPTIMAL
    assert plan.backend == "trivial" and 0 < plan.J < 1
    assert route_problems(net, plan.edges, 0, 3) == []


def loop_network():
    """P→A→B→M; at M two loops M→K1→M and M→K2→M are the only way on to M→N→Q."""
    xy = [[-100, 0], [0, 0], [100, 0], [200, 0], [200, 100], [200, -100], [300, 0], [400, 0]]
    P, A, B, M, K1, K2, N, Q = range(8)
    edges = [(P, A), (A, B), (B, M), (M, K1), (K1, M), (M, K2), (K2, M), (M, N), (N, Q)]
    conns = [(0, 1), (1, 2), (2, 3), (2, 5), (3, 4), (5, 6), (4, 7), (6, 7), (7, 8)]
    return make_network(xy, edges, conns)


def test_without_a_valid_route_the_shortest_route_is_returned_and_says_so():
    """Either loop re-enters M by choice: no valid route; the shortest one is returned."""
    net = loop_network()
    planner_ = RoutePlanner(net)
    rates = sp.csr_matrix(([1e-3], ([2], [7])), shape=(8, 8))
    for plan in (planner_.shortest(0, 8),
                 planner_.plan(0, 8, rates, FleetSnapshot.empty(), np.full(9, 10.0), 10.0)):
        assert plan.status is PlanStatus.NO_SIMPLE_ROUTE
        assert plan.edges in ((0, 1, 2, 3, 4, 7, 8), (0, 1, 2, 5, 6, 7, 8))
        assert route_problems(net, plan.edges, 0, 8) == ["visits a junction twice"]
    assert 0 < plan.J < 1


def test_alpha_below_one():
    with pytest.raises(InvalidParameterError, match=r"alpha = 0\.9 must be ≥ 1"):
        PlannerParams(alpha=0.9)


def test_negative_rate(choice):
    planner_, (rates, fleet, times, speed) = choice
    bad = rates.copy()
    bad.data[0] = -1e-3
    with pytest.raises(InvalidInputError, match="rates must be ≥ 0"):
        planner_.plan(0, 6, bad, fleet, times, speed)


def test_unknown_backend():
    with pytest.raises(InvalidParameterError, match="unknown backend 'cplex'"):
        PlannerParams(backend="cplex")


def test_other_bad_inputs(choice):
    planner_, (rates, fleet, times, speed) = choice
    with pytest.raises(InvalidInputError, match="one travel time per edge"):
        planner_.plan(0, 6, rates, fleet, times[:3], speed)
    with pytest.raises(InvalidInputError, match="finite and ≥ 0"):
        planner_.plan(0, 6, rates, fleet, -times, speed)
    with pytest.raises(InvalidInputError, match="speed_mps must be a positive number"):
        planner_.plan(0, 6, rates, fleet, times, 0.0)
    with pytest.raises(InvalidInputError, match=r"rates must be an \(n_junctions"):
        planner_.plan(0, 6, sp.csr_matrix((3, 3)), fleet, times, speed)
    with pytest.raises(InvalidInputError, match="shape"):
        FleetSnapshot(np.zeros((2, 3)), np.zeros((0, 2)))
    with pytest.raises(InvalidParameterError, match="needs an ILP backend"):
        PlannerParams(formulation="paper", backend="bnb")
    with pytest.raises(InvalidParameterError, match="unknown objective"):
        PlannerParams(objective="approx")


def test_errors_are_value_errors():
    for cls in (InvalidInputError, InvalidParameterError, NoRouteError):
        assert issubclass(cls, PlannerError) and issubclass(cls, ValueError)


# -- solver fallbacks ------------------------------------------------------------------------------


def _planner_warnings(caplog):
    return [r for r in caplog.records if r.name == "planner.planner" and r.levelno >= logging.WARNING]


def test_missing_gurobipy_falls_back_to_highs_logged_once(choice, monkeypatch, caplog):
    _, inputs = choice
    monkeypatch.setitem(sys.modules, "gurobipy", None)  # `import gurobipy` raises ImportError
    planner_ = RoutePlanner(choice_network(), PlannerParams(alpha=1.3, backend="gurobi"))
    with caplog.at_level(logging.WARNING):
        plans = [planner_.plan(0, 6, *inputs) for _ in range(2)]
    assert all(p.backend == "highs" and p.status is PlanStatus.OPTIMAL for p in plans)
    assert plans[0].edges == LONG
    assert "gurobipy is not installed" in plans[0].attempts[0]
    assert len(_planner_warnings(caplog)) == 1


def test_licence_refusing_the_model_falls_back_to_highs_logged_once(choice, monkeypatch, caplog):
    _, inputs = choice
    from planner import _gurobi

    def refuse(*args, **kwargs):
        raise LicenceRefused("Model too large for size-limited license", size_limited=True)

    monkeypatch.setattr(_gurobi, "make_env", lambda: object())
    monkeypatch.setattr(_gurobi, "solve", refuse)
    planner_ = RoutePlanner(choice_network(), PlannerParams(alpha=1.3, backend="gurobi"))
    with caplog.at_level(logging.WARNING):
        plans = [planner_.plan(0, 6, *inputs) for _ in range(3)]
    assert all(p.backend == "highs" and p.status is PlanStatus.OPTIMAL for p in plans)
    assert len(_planner_warnings(caplog)) == 1


def grid_network(n: int):
    """An n × n grid of 100 m blocks, two-way, every turn allowed but U-turns."""
    xy = [[100 * i, 100 * j] for i in range(n) for j in range(n)]
    edges = []
    for i in range(n):
        for j in range(n):
            k = i * n + j
            if i + 1 < n:
                edges += [(k, k + n), (k + n, k)]
            if j + 1 < n:
                edges += [(k, k + 1), (k + 1, k)]
    edges = np.array(edges)
    conns = [(e, f) for e in range(len(edges)) for f in np.flatnonzero(edges[:, 0] == edges[e, 1])
             if edges[f, 1] != edges[e, 0]]
    return make_network(xy, edges, conns)


def grid_inputs(net, seed=0):
    rng = np.random.default_rng(seed)
    n = net.n_junctions
    rates = sp.random(n, n, density=0.3, random_state=seed, format="csr") * 1e-3
    return rates, FleetSnapshot.empty(), rng.uniform(5, 20, net.n_edges), 10.0


def test_real_gurobi_licence_limit_on_a_large_model():
    """Over 2,000 variables: the pip licence refuses, HiGHS solves (a full licence just solves)."""
    pytest.importorskip("gurobipy")
    net = grid_network(22)
    planner_ = RoutePlanner(net, PlannerParams(backend="gurobi", alpha=3.0, time_limit_s=60))
    rates, fleet, times, speed = grid_inputs(net)
    origin = int(np.flatnonzero((net.edge_from == 0) & (net.edge_to == 1))[0])
    dest = int(np.flatnonzero((net.edge_from == net.n_junctions - 2)
                              & (net.edge_to == net.n_junctions - 1))[0])
    plan = planner_.plan(origin, dest, sp.csr_matrix(rates.shape), fleet, times, speed)
    assert plan.size.variables > 2000
    assert plan.status is PlanStatus.OPTIMAL
    assert route_problems(net, plan.edges, origin, dest, plan.budget_m) == []
    if plan.backend == "highs":
        assert "size-limited" in plan.attempts[0]


def test_time_limit_returns_the_shortest_route_when_nothing_was_found(monkeypatch):
    net = grid_network(7)
    inputs = grid_inputs(net)
    monkeypatch.setattr(planner.search, "NODES_PER_CLOCK_CHECK", 1)
    for backend in ("bnb", "auto"):
        planner_ = RoutePlanner(net, PlannerParams(backend=backend, alpha=1.6, time_limit_s=1e-9))
        plan = planner_.plan(0, net.n_edges - 1, *inputs)
        assert plan.status in (PlanStatus.FALLBACK_SHORTEST, PlanStatus.TIME_LIMITED)
        assert route_problems(net, plan.edges, 0, net.n_edges - 1, plan.budget_m) == []
        if plan.status is PlanStatus.FALLBACK_SHORTEST:
            assert plan.edges == plan.shortest_edges


def test_time_limited_search_keeps_its_best_route(monkeypatch):
    net = grid_network(7)
    inputs = grid_inputs(net)
    full = RoutePlanner(net, PlannerParams(backend="bnb", alpha=1.6)).plan(0, net.n_edges - 1,
                                                                           *inputs)
    assert full.status is PlanStatus.OPTIMAL
    monkeypatch.setattr(planner.search, "NODES_PER_CLOCK_CHECK", 50)
    # the search's clock advances 1 s per look: with a 2 s limit it stops after ~150 nodes
    ticks = iter(range(10**9))
    monkeypatch.setattr(planner.search, "time", SimpleNamespace(perf_counter=lambda: next(ticks)))
    plan = RoutePlanner(net, PlannerParams(backend="bnb", alpha=1.6, time_limit_s=2.0)).plan(
        0, net.n_edges - 1, *inputs)
    assert plan.status is PlanStatus.TIME_LIMITED, plan.attempts
    assert route_problems(net, plan.edges, 0, net.n_edges - 1, plan.budget_m) == []
    assert plan.objective <= full.objective + 1e-12


# -- the paper's formulation and its subtours ------------------------------------------------------


def subtour_network():
    """Path O→M→D without demand; a side street P⇄Q with U-turns at both ends and demand."""
    Xj, Oj, Mj, Dj, Yj, Pj, Qj = range(7)
    xy = [[-100, 0], [0, 0], [500, 0], [1000, 0], [1100, 0], [500, 200], [500, 300]]
    edges = [(Xj, Oj), (Oj, Mj), (Mj, Dj), (Dj, Yj), (Oj, Pj), (Pj, Qj), (Qj, Pj), (Qj, Dj),
             (Pj, Dj)]
    conns = [(0, 1), (0, 4), (1, 2), (2, 3), (4, 5), (4, 8), (5, 6), (5, 7), (6, 5), (6, 8),
             (7, 3), (8, 3)]
    net = make_network(xy, edges, conns)
    rates = sp.csr_matrix(([2e-4, 2e-4], ([Pj, Qj], [Yj, Yj])), shape=(7, 7))
    times = np.array([0.0, 50, 50, 0, 1, 60, 60, 1, 1])
    return net, (rates, FleetSnapshot.empty(), times, 10.0)


def test_paper_formulation_adds_a_detached_cycle_the_simple_path_model_does_not():
    net, inputs = subtour_network()
    paper = RoutePlanner(net, PlannerParams(alpha=1.5, objective="paper", formulation="paper"))
    plan = paper.plan(0, 3, *inputs)
    assert plan.status is PlanStatus.PAPER_OPTIMAL
    assert plan.edges == (0, 1, 2, 3)
    assert [sorted(c) for c in plan.detached_cycles] == [[5, 6]]
    simple = RoutePlanner(net, PlannerParams(alpha=1.5, objective="paper")).plan(0, 3, *inputs)
    assert simple.status is PlanStatus.OPTIMAL and simple.detached_cycles == ()
    assert simple.edges == (0, 4, 5, 7, 3)
    for backend in ("gurobi", "highs"):
        other = RoutePlanner(net, PlannerParams(alpha=1.5, objective="paper",
                                                formulation="paper", backend=backend))
        assert other.plan(0, 3, *inputs).detached_cycles == plan.detached_cycles
    literal = solve_paper_ilp(paper, 0, 3, *inputs)
    assert literal.optimal and literal.cycles == 1


def test_auto_hands_a_slow_search_over_to_the_ilp_warm_started(monkeypatch):
    net = grid_network(7)
    inputs = grid_inputs(net)
    full = RoutePlanner(net, PlannerParams(backend="bnb", alpha=1.6)).plan(0, net.n_edges - 1,
                                                                           *inputs)
    needed = int(full.attempts[0].split(" after ")[1].split()[0])
    assert needed > 20
    # the clock never moves: only the node count can hand over, whatever the machine's load
    monkeypatch.setattr(planner.search, "time", SimpleNamespace(perf_counter=lambda: 0.0))
    auto = RoutePlanner(net, PlannerParams(alpha=1.6, search_nodes=20, time_limit_s=60.0))
    plan = auto.plan(0, net.n_edges - 1, *inputs)
    assert plan.attempts[0] == "bnb: node limit after 20 nodes"
    assert plan.backend in ("gurobi", "highs") and plan.status is PlanStatus.OPTIMAL
    assert plan.objective == pytest.approx(full.objective, rel=1e-6)
    assert plan.size.variables > 0 and plan.size.constraints > 0


def test_partial_route_counts_match_point_to_polyline_distances():
    rng = np.random.default_rng(5)
    net = make_network(rng.uniform(0, 3000, (40, 2)),
                       [(i, j) for i in range(40) for j in range(40) if i != j and (i + j) % 7 == 0])
    model = RoutePlanner(net).model
    routes = tuple(rng.integers(0, net.n_edges, int(rng.integers(1, 12))) for _ in range(15))
    points = rng.uniform(0, 3000, (300, 2))
    for radius in (50.0, 400.0, 1500.0):
        counts = model._routes_near(routes, points, radius)
        expected = np.zeros(len(points))
        for r in routes:
            a, b = net.junction_xy[net.edge_from[r]], net.junction_xy[net.edge_to[r]]
            ab = b - a
            t = np.clip(np.einsum("psk,sk->ps", points[:, None] - a[None], ab)
                        / np.maximum((ab**2).sum(1), 1e-12), 0, 1)
            d = np.linalg.norm(points[:, None] - (a[None] + t[..., None] * ab[None]), axis=2)
            expected += d.min(axis=1) <= radius
        assert counts.tolist() == expected.tolist()


def _grid_trip(n: int, alpha: float):
    """The trip graph and segment weights of the corner-to-corner trip on an n × n grid."""
    net = grid_network(n)
    planner_ = RoutePlanner(net, PlannerParams(backend="bnb", alpha=alpha))
    trip = planner_._prepare(0, net.n_edges - 1, *grid_inputs(net))
    probs = planner_._probabilities(trip)
    weight = np.zeros(net.n_edges)
    weight[probs.edges] = probs.weight
    return trip.graph, trip.graph.segment_sums(weight)


def test_budget_table_built_mid_search_prunes_and_keeps_the_route():
    """On an 8×8 grid (about 10,800 nodes without the table) the budget table, built at the
    first node or at a clock check part-way, gives the same route and value in fewer nodes."""
    g, seg_w = _grid_trip(8, 1.6)
    plain = planner.search.search(g, seg_w, 600.0, table_after_nodes=10**9)
    assert plain.proven_optimal and plain.nodes > 5000
    for after in (0, 512, 2048):
        tabled = planner.search.search(g, seg_w, 600.0, table_after_nodes=after)
        assert tabled.proven_optimal
        assert tabled.segments == plain.segments and tabled.value == plain.value
        assert after <= tabled.nodes < plain.nodes


def test_junction_prices_prune_more_and_keep_the_route(monkeypatch):
    """The budget table with junction prices (made once a route is found) on the 8×8 grid:
    the same route and value as the search without any table, in fewer nodes than with the
    unpriced table alone (no price steps)."""
    g, seg_w = _grid_trip(8, 1.6)
    plain = planner.search.search(g, seg_w, 600.0, table_after_nodes=10**9)
    for after in (0, 2048):
        priced = planner.search.search(g, seg_w, 600.0, table_after_nodes=after)
        monkeypatch.setattr(planner.search, "PRICE_STEPS", 0)
        unpriced = planner.search.search(g, seg_w, 600.0, table_after_nodes=after)
        monkeypatch.undo()
        assert priced.proven_optimal and unpriced.proven_optimal
        assert priced.segments == unpriced.segments == plain.segments
        assert priced.value == unpriced.value == plain.value
        assert priced.nodes < unpriced.nodes


def test_near_and_inside_equals_every_pair_compared():
    """The route-by-route scan with its box skip and early stop gives the (point, route)
    answers of comparing every point with every sample, d² ≤ reach² and √d² ≤ radius."""
    from planner.probability import _near_and_inside

    rng = np.random.default_rng(11)
    for trial in range(30):
        n_routes = int(rng.integers(1, 40))
        centres = rng.uniform(0, 20_000, (n_routes, 2))
        per_route = rng.integers(1, 30, n_routes)
        route_of_sample = np.repeat(np.arange(n_routes), per_route)
        samples = centres[route_of_sample] + rng.normal(0, rng.uniform(10, 3000),
                                                        (len(route_of_sample), 2))
        shuffle = rng.permutation(len(samples)) if trial % 2 else np.arange(len(samples))
        samples, route_of_sample = samples[shuffle], route_of_sample[shuffle]
        points = rng.uniform(-2000, 22_000, (200, 2))
        points[:20] = samples[rng.integers(0, len(samples), 20)]  # on a sample
        radius = float(rng.choice([0.0, 30.0, 800.0, 3000.0, 30_000.0]))
        reach = radius + max(radius / 8.0, 25.0) / 2
        near, inside = _near_and_inside(points, samples, route_of_sample, n_routes, radius,
                                        reach)
        d2 = ((points[:, None, :] - samples[None]) ** 2).sum(axis=2)
        want_near = np.zeros((len(points), n_routes), bool)
        want_inside = np.zeros((len(points), n_routes), bool)
        for r in range(n_routes):
            of_r = d2[:, route_of_sample == r]
            want_near[:, r] = (of_r <= reach * reach).any(axis=1)
            want_inside[:, r] = (np.sqrt(of_r) <= radius).any(axis=1)
        assert (near == want_near).all() and (inside == want_inside).all()
        assert want_near.any() and not want_near.all() or radius in (0.0, 30_000.0)


def test_planner_never_imports_the_sumo_bindings():
    import subprocess

    code = ("import sys, planner, planner.bench, planner.paper, planner._highs, planner._gurobi; "
            "print([m for m in ('libsumo', 'traci', 'sumolib') if m in sys.modules])")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_the_competition_radius_factor_scales_the_radius_of_n():
    net = line_network()
    fleet = FleetSnapshot(empty_xy=np.array([[0.0, 50.0]]),   # 50 m from A, 111.8 m from B
                          drop_xy=np.zeros((0, 2)), partial_routes=())
    junctions = np.array([A, B, C])
    counts = {}
    for factor in (1.0, 0.5, 0.4):  # radius 120 m, 60 m, 48 m (T_w = 12 s at 10 m/s)
        model = RoutePlanner(net, PlannerParams(wait_s=12.0, radius_factor=factor)).model
        counts[factor] = model.node_probabilities(A, C, line_rates(), fleet, junctions,
                                                  10.0).taxis.tolist()
    assert counts == {1.0: [1, 1, 0], 0.5: [1, 0, 0], 0.4: [0, 0, 0]}
    with pytest.raises(InvalidParameterError, match="radius_factor"):
        PlannerParams(radius_factor=0.0)
