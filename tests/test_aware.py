"""``proposed-aware``: the detour price and the budget-aware attraction against brute force, the
settings, and rolling re-planning on scripted grid runs.

Brute force enumerates every simple route (tests/test_planner_bruteforce.py) and scores it by
Σ w − μ × length; the budget-aware λ_Att is recomputed term by term with plain loops.
"""

from __future__ import annotations

import csv
import json
import math
from itertools import pairwise

import numpy as np
import pandas as pd
import pytest
import scipy.sparse as sp

from cosim.scenario import Policy, ScenarioError, load_scenario
from planner import InvalidParameterError, PlannerParams, PlanStatus, RoutePlanner
from planner.graph import EdgeGraph, build_trip_graph, forced_ends, route_problems, walk_distances
from planner.search import search
from tests.test_planner_bruteforce import (
    drivable_length,
    random_case,
    random_network,
    route_length,
    simple_routes,
)


def priced_best(net, routes, budget, weight, mu):
    """max Σ w − μ × length over the routes within the budget (None if none fits)."""
    values = [sum(weight[e] for e in r) - mu * route_length(net, r) for r in routes
              if route_length(net, r) <= budget * (1 + 1e-9)]
    return max(values) if values else None


@pytest.mark.parametrize("chunk", range(4))
def test_priced_plan_matches_brute_force_on_every_backend(chunk):
    """40 random networks per chunk, prices from 0 to far above any weight per metre: the
    plan maximises Σ w − μ × length over the simple routes within the budget, on the search
    and on the ILP; at the largest price it is a shortest simple route."""
    checked, seed = 0, 50_000 + chunk * 10_000
    while checked < 40:
        seed += 1
        net, o, d, params, inputs, factor = random_case(seed)
        routes = simple_routes(net, o, d)
        if not routes:
            continue
        budget = (factor or params["alpha"]) * drivable_length(net, o, d)
        probe = RoutePlanner(net, PlannerParams(backend="bnb", **params))
        probs = probe.trip_probabilities(o, d, *inputs, budget_m=budget)
        weight = dict(zip(probs.edges.tolist(), probs.weight.tolist(), strict=True))
        density = max(probs.weight.max() / max(net.edge_length_m.min(), 1.0), 1e-12)
        shortest = min(route_length(net, r) for r in routes)
        for mu in (0.0, 0.03 * density, 0.3 * density, 1e3 * density):
            best = priced_best(net, routes, budget, weight, mu)
            for backend in ("bnb", "highs", "auto"):
                plan = RoutePlanner(net, PlannerParams(
                    backend=backend, detour_price_per_m=mu, **params)).plan(
                        o, d, *inputs, budget_m=budget)
                if best is None:
                    assert plan.status is PlanStatus.SHORTEST_DRIVABLE_NO_SIMPLE_FIT
                    continue
                assert plan.status is PlanStatus.OPTIMAL, (seed, mu, backend, plan.attempts)
                assert route_problems(net, plan.edges, o, d, budget) == []
                assert plan.priced_objective == pytest.approx(best, rel=1e-6, abs=1e-9), \
                    (seed, mu, backend)
                assert plan.priced_objective == pytest.approx(
                    plan.objective - mu * plan.length_m, rel=1e-9, abs=1e-9)
                if mu == 1e3 * density:  # the price dominates: a shortest simple route
                    assert plan.length_m == pytest.approx(shortest, rel=1e-9)
        checked += 1


@pytest.mark.parametrize("seed", range(40))
def test_search_is_exact_with_arbitrary_arc_weights(seed):
    """The search's Lagrangian bound with a negative or positive weight on every arc."""
    rng = np.random.default_rng(70_000 + seed)
    net = random_network(rng)
    o, d = (int(x) for x in rng.choice(net.n_edges, 2, replace=False))
    routes = simple_routes(net, o, d)
    eg = EdgeGraph.of(net)
    ends = forced_ends(eg, o, d)
    if not routes or ends.complete:
        return
    alpha = float(rng.choice([1.1, 1.5, 3.0]))
    budget = alpha * min(route_length(net, r) for r in routes)
    walks = walk_distances(eg, ends.prefix[-1], ends.suffix[0], avoid=ends.avoid)
    g = build_trip_graph(eg, walks, budget - ends.fixed_length(eg))
    seg_w = rng.exponential(1.0, g.n_segments)
    mu = float(rng.choice([0.0, 1e-3, 1e-2, 0.1]))
    arc_w = -mu * g.arc_length + rng.normal(0, 0.2, g.n_arcs)
    found = search(g, seg_w, 30.0, arc_weight=arc_w)
    assert found.proven_optimal

    def value(segments):
        arcs = {(int(a), int(b)): k
                for k, (a, b) in enumerate(zip(g.arc_tail, g.arc_head, strict=True))}
        return seg_w[segments[0]] + sum(seg_w[t] + arc_w[arcs[(s, t)]]
                                        for s, t in zip(segments, segments[1:], strict=False))

    # brute force over the segment graph's simple paths within the budget
    best = -np.inf
    succ = g.successors()
    stack = [([g.source], set(g.seg_junctions[g.source].tolist()), float(g.seg_length[0]))]
    arc_len = {(int(a), int(b)): float(x) for a, b, x in zip(g.arc_tail, g.arc_head,
                                                               g.arc_length, strict=False)}
    while stack:
        path, seen, used = stack.pop()
        if path[-1] == g.sink:
            best = max(best, value(path))
            continue
        for t in succ[path[-1]]:
            js = set(g.seg_junctions[t].tolist())
            length = used + arc_len[(path[-1], t)]
            if js & seen or length > g.budget_m * (1 + 1e-9):
                continue
            stack.append((path + [t], seen | js, length))
    assert found.value == pytest.approx(best, rel=1e-9, abs=1e-9)


def aware_by_hand(model, origin, dest, rates, junctions, slack, alpha):
    """λ_Att(i) with the pooling check's acceptance, one term at a time."""
    dist = model.distance
    lam = rates.toarray()
    out = []
    for i in junctions:
        total = 0.0
        for j in range(lam.shape[1]):
            if i == j or lam[i, j] == 0 or not np.isfinite(dist[i, j]):
                continue
            a_first = dist[i, dest] + dist[dest, j]
            b_first = dist[i, j] + dist[j, dest]
            if not (np.isfinite(a_first) or np.isfinite(b_first)):
                continue
            if not (np.isfinite(dist[j, dest]) and np.isfinite(dist[dest, j])):
                continue
            if a_first <= b_first:
                ride_a, ride_b = dist[i, dest], a_first
            else:
                ride_a, ride_b = b_first, dist[i, j]
            if ride_b > alpha * dist[i, j]:
                continue
            if slack is None:
                if ride_a > alpha * dist[i, dest]:
                    continue
            elif dist[origin, i] + ride_a > slack:
                continue
            l_p = dist[origin, i] + min(a_first, b_first)
            if not np.isfinite(l_p) or l_p <= 0:
                continue
            total += lam[i, j] * (dist[origin, dest] + dist[i, j]) / (2 * l_p)
        out.append(total)
    return np.array(out)


@pytest.mark.parametrize("seed", range(12))
def test_budget_aware_attraction_by_hand(seed):
    rng = np.random.default_rng(80_000 + seed)
    net = random_network(rng, max_junctions=10)
    n = net.n_junctions
    rates = sp.csr_matrix(rng.exponential(1.0, (n, n)) * (rng.random((n, n)) < 0.6) * 1e-3)
    planner = RoutePlanner(net, PlannerParams(alpha=1.3, budget_aware=True))
    model = planner.model
    o, d = (int(x) for x in rng.choice(n, 2, replace=False))
    if not np.isfinite(model.distance[o, d]):
        return
    junctions = np.arange(n)
    direct = model.distance[o, d]
    plain = model.attraction(o, d, rates, junctions)
    previous = None
    for slack in (direct * 3.0, direct * 1.3, direct * 1.05, direct * 0.5, None):
        got = model.attraction_aware(o, d, rates, junctions, slack)
        np.testing.assert_allclose(got, aware_by_hand(model, o, d, rates, junctions, slack, 1.3),
                                   rtol=1e-12, atol=1e-18)
        assert (got <= plain * (1 + 1e-12) + 1e-18).all()  # a subset of the paper's terms
        if previous is not None and slack is not None:
            assert (got <= previous * (1 + 1e-12) + 1e-18).all()  # less slack, fewer riders
        previous = got
    # with a huge α and slack every request counts: the paper's λ_Att
    huge = RoutePlanner(net, PlannerParams(alpha=10.0, budget_aware=True)).model
    np.testing.assert_allclose(huge.attraction_aware(o, d, rates, junctions, 1e12), plain,
                               rtol=1e-12, atol=1e-18)


@pytest.mark.parametrize("chunk", range(2))
def test_budget_aware_priced_plan_matches_brute_force(chunk):
    """The planner with both (weights from the budget-aware model) against brute force."""
    checked, seed = 0, 90_000 + chunk * 10_000
    while checked < 30:
        seed += 1
        net, o, d, params, inputs, factor = random_case(seed)
        routes = simple_routes(net, o, d)
        if not routes:
            continue
        budget = (factor or params["alpha"]) * drivable_length(net, o, d)
        slack = float(np.random.default_rng(seed).uniform(0.5, 1.5)) * budget
        for mu in (0.0, 1e-4):
            planner = RoutePlanner(net, PlannerParams(backend="auto", budget_aware=True,
                                                      detour_price_per_m=mu, **params))
            probs = planner.trip_probabilities(o, d, *inputs, budget_m=budget, pool_slack_m=slack)
            weight = dict(zip(probs.edges.tolist(), probs.weight.tolist(), strict=True))
            best = priced_best(net, routes, budget, weight, mu)
            plan = planner.plan(o, d, *inputs, budget_m=budget, pool_slack_m=slack)
            if best is None:
                assert plan.status is PlanStatus.SHORTEST_DRIVABLE_NO_SIMPLE_FIT
                continue
            assert plan.status is PlanStatus.OPTIMAL
            assert plan.priced_objective == pytest.approx(best, rel=1e-6, abs=1e-9), (seed, mu)
        checked += 1


def test_aware_weights_differ_from_the_papers_and_the_default_is_unchanged():
    """budget_aware off: the paper's weights bit for bit; on with little slack: smaller."""
    net, o, d, params, inputs, _ = random_case(3)
    for seed in range(4, 200):
        if simple_routes(net, o, d):
            break
        net, o, d, params, inputs, _ = random_case(seed)
    base = RoutePlanner(net, PlannerParams(**params)).trip_probabilities(o, d, *inputs)
    off = RoutePlanner(net, PlannerParams(detour_price_per_m=0.0, **params)).trip_probabilities(
        o, d, *inputs, pool_slack_m=0.0)
    assert np.array_equal(base.weight, off.weight)
    tight = RoutePlanner(net, PlannerParams(budget_aware=True, **params)).trip_probabilities(
        o, d, *inputs, pool_slack_m=0.0)
    assert (tight.nodes.attraction <= base.nodes.attraction * (1 + 1e-12)).all()


@pytest.mark.parametrize("value", [-0.1, float("nan"), float("inf")])
def test_planner_params_refuse_a_bad_price(value):
    with pytest.raises(InvalidParameterError, match="detour_price_per_m"):
        PlannerParams(detour_price_per_m=value)


@pytest.mark.parametrize("override, message", [
    ("planner.detour_price_per_km=-1", r"planner.detour_price_per_km = -1.0: expected a price in"),
    ("planner.detour_price_per_km=nan", r"planner.detour_price_per_km = nan: expected a finite"),
    ("planner.detour_price_per_km=1e9", r"planner.detour_price_per_km = 1000000000.0: expected"),
    ("planner.replan_interval_s=0.5", r"planner.replan_interval_s = 0.5: expected 0 \(never\)"),
    ("planner.replan_interval_s=inf", r"planner.replan_interval_s = inf: expected a finite"),
    ("planner.aware_attraction=maybe", r"planner.aware_attraction = 'maybe': expected true or"),
])
def test_bad_aware_settings_are_one_line_errors(override, message):
    with pytest.raises(ScenarioError, match=message):
        load_scenario(None, [override])


def test_run_ids_proposed_unchanged_aware_settings_in_aware_ids_only():
    base = load_scenario(None, ["policy=proposed"])
    priced = load_scenario(None, ["policy=proposed", "planner.detour_price_per_km=3",
                                  "planner.replan_interval_s=0"])
    assert base.run_id() == priced.run_id()
    # the ids the code gave before proposed-aware existed (SUMO: at the volume of the default
    # before model version 7; the paper world's ids ignore the volume)
    old = "background.vehicles_per_hour=10000"
    assert load_scenario(None, ["policy=proposed", old]).run_id() \
        == "shenzhen-proposed-s1-28ab137d6a"
    assert base.run_id() == "shenzhen-proposed-s1-3e9a2bbf35"
    assert load_scenario(None, ["policy=proposed", "world=paper", "fleet.idle=stop"]).run_id() \
        == "shenzhen-proposed-s1-06700273fa"
    assert load_scenario(None, ["policy=shortest", old]).run_id() \
        == "shenzhen-shortest-s1-a5cc88c15c"
    a = load_scenario(None, ["policy=proposed-aware"])
    b = load_scenario(None, ["policy=proposed-aware", "planner.detour_price_per_km=7"])
    assert a.policy is Policy.PROPOSED_AWARE and a.run_id() != b.run_id()
    assert "proposed-aware" in a.run_id()
    s1 = load_scenario(None, ["policy=shortest"])
    s2 = load_scenario(None, ["policy=shortest", "planner.detour_price_per_km=3"])
    assert s1.run_id() == s2.run_id()


# -- rolling re-planning on the 5×5 grid (SUMO) -----------------------------------------------
def uniform_rates(net, rate=1e-5):
    """λ = ``rate`` requests per second between every two junctions."""
    n = net.n_junctions
    return sp.csr_matrix(np.full((n, n), rate) - np.diag(np.full(n, rate)))


def _grid_run(grid, tmp_path, sc, requests, taxi_edges, rates_at=None):
    """A scripted run; λ(t) = ``rates_at(t)`` (default :func:`uniform_rates`)."""
    from cosim.demand.source import DemandInputs
    from cosim.run import open_run

    net_path, net = grid
    if rates_at is None:
        rates = uniform_rates(net)
        rates_at = lambda t: rates  # noqa: E731
    demand = DemandInputs(requests, rates_at, [])
    ctl = open_run(sc, net_path, net, demand, tmp_path / "run", np.random.default_rng(0))
    ctl.add_fleet([net.edge(e) for e in taxi_edges])
    return ctl


@pytest.fixture(scope="module")
def grid(grid_net):
    from sumo_net.network import load_network

    return grid_net, load_network(grid_net)


def _plans(tmp_path):
    with open(tmp_path / "run" / "plans.csv") as f:
        return list(csv.DictReader(f))


def test_replanning_stops_once_pooled_and_keeps_both_riders_within_alpha(grid, tmp_path):
    """Three taxis, proposed-aware without a price, a re-plan every 10 s. A (A0B0 → E4D4) is
    re-planned along the way (its route stays); C rides in another taxi; B (D1E1 → E2E3, on
    A's way, no empty taxi within T_w = 20 s) joins A's taxi at 71 s, after which that taxi
    is never re-planned. Every rider arrives within their bound."""
    from cosim.controller import TripStatus
    from cosim.run import close_run, run_checks
    from tests.test_cosim import request, scenario, step_until, trips_by_id

    net = grid[1]
    sc = scenario(fleet__size=3, policy="proposed-aware", planner__detour_price_per_km=0,
                  planner__replan_interval_s=10, matching__max_wait_s=20)
    reqs = [request(net, "A", 1, "A0B0", "E4D4"), request(net, "C", 5, "A3A4", "A4B4"),
            request(net, "B", 70, "D1E1", "E2E3")]
    ctl = _grid_run(grid, tmp_path, sc, reqs, ["A1A0", "A4A3", "E2E3"])
    step_until(ctl, 400)
    t = trips_by_id(ctl)
    ctl.finish()
    assert run_checks(ctl, sc) == {}
    close_run(ctl, tmp_path / "run", "complete", {})
    for rid in ("A", "B", "C"):
        assert t[rid].status is TripStatus.COMPLETED, rid
        assert t[rid].odometer_dropoff_m - t[rid].odometer_pickup_m \
            <= 1.2 * t[rid].direct_m + sc.matching.ride_tolerance_m
    assert t["A"].shared and t["B"].shared and t["B"].taxi == t["A"].taxi
    plans = _plans(tmp_path)
    a_plans = [p for p in plans if p["request_id"] == "A"]
    assert a_plans[0]["kind"] == "pickup"
    times = [float(p["time_s"]) for p in a_plans]
    assert len(times) >= 3 and all(b - a == pytest.approx(10.0) for a, b in pairwise(times))
    assert times[-1] < t["B"].match_time_s  # none once B is assigned
    for p in plans:
        assert float(p["planned_ride_m"]) <= float(p["ride_budget_m"]) + 1e-6, p
        assert p["applied"] == "True"
        assert 0.0 <= float(p["plan_cpu_ms"]) <= float(p["plan_time_ms"]) + 1.0, p
    timing = json.loads((tmp_path / "run" / "timing.json").read_text())
    cpu = sorted(float(p["plan_cpu_ms"]) for p in plans)
    assert timing["plan_cpu_ms_max"] == pytest.approx(cpu[-1], abs=1e-3)  # CSV: 6 digits
    assert timing["plan_cpu_ms_p50"] == pytest.approx(float(np.percentile(cpu, 50)), abs=1e-3)


def test_a_replan_reroutes_towards_new_demand_and_keeps_the_stop(grid, tmp_path):
    """λ switches at 45 s to heavy demand around C2, D2 and D3, off A's planned route: a
    re-plan sends the taxi through them, SUMO keeps the drop-off on the new route, A arrives
    at E4D4 within α; later re-plans of the new route send nothing."""
    from cosim.controller import TripStatus
    from cosim.run import close_run, run_checks
    from tests.test_cosim import request, scenario, trips_by_id

    net = grid[1]
    before = uniform_rates(net, 1e-6)
    hot = before.toarray()
    for j in ("C2", "D2", "D3"):
        hot[list(net.junction_ids).index(j), :] = 1e-3
    after = sp.csr_matrix(hot)
    sc = scenario(fleet__size=1, policy="proposed-aware", planner__detour_price_per_km=0.01,
                  planner__replan_interval_s=10)
    ctl = _grid_run(grid, tmp_path, sc, [request(net, "A", 1, "A0B0", "E4D4")], ["A1A0"],
                    rates_at=lambda now: before if now < 45 else after)
    a = trips_by_id(ctl)["A"]
    driven = ()
    while a.status is not TripStatus.COMPLETED and ctl.world.time_s < 300:
        ctl.step()
        if a.status is TripStatus.RIDING:
            driven = ctl.world.route("taxi0")  # SUMO's route of the taxi, driven edges included
    ctl.finish()
    assert run_checks(ctl, sc) == {}
    close_run(ctl, tmp_path / "run", "complete", {})
    assert a.status is TripStatus.COMPLETED
    assert a.odometer_dropoff_m - a.odometer_pickup_m <= 1.2 * a.direct_m + 100
    plans = _plans(tmp_path)
    moved = [p for p in plans if p["kind"] == "replan"]
    assert len(moved) == 1, [(p["time_s"], p["kind"], p["edges"]) for p in plans]
    assert {"C1C2", "C2D2", "D2D3"} <= set(moved[0]["edges"].split())
    assert not {"C2D2", "D2D3"} & set(plans[0]["edges"].split())
    assert all(p["kind"] == "replan_kept" for p in plans if float(p["time_s"]) >
               float(moved[0]["time_s"]))
    assert {"C2D2", "D2D3", "E4D4"} <= set(driven)


def test_a_high_price_plans_the_shortest_route_and_replans_keep_it(grid, tmp_path):
    """At 1000 per km no detour pays: every plan (pick-up and re-plans) is a shortest simple
    route, and a re-plan sends nothing to SUMO (kind replan_kept)."""
    from cosim.run import close_run, run_checks
    from tests.test_cosim import request, scenario, step_until

    net = grid[1]
    sc = scenario(fleet__size=2, policy="proposed-aware", planner__detour_price_per_km=1000,
                  planner__replan_interval_s=15)
    ctl = _grid_run(grid, tmp_path, sc, [request(net, "A", 1, "A0B0", "E3E4")],
                    ["A1A0", "E4E3"])
    step_until(ctl, 300)
    ctl.finish()
    assert run_checks(ctl, sc) == {}
    close_run(ctl, tmp_path / "run", "complete", {})
    plans = _plans(tmp_path)
    assert plans[0]["kind"] == "pickup" and len(plans) >= 3
    for p in plans:
        assert float(p["length_m"]) == pytest.approx(float(p["shortest_length_m"]), rel=1e-9)
    assert {p["kind"] for p in plans[1:]} == {"replan_kept"}


# -- calibration report ------------------------------------------------------------------------
def test_calibration_report_by_hand(tmp_path, capsys):
    """Hand-made plans and outcomes: plans joined to their rider by request_id, riders not
    completed left out, re-plans apart, binned shares and the Brier score by hand."""
    from analysis.__main__ import main
    from analysis.calibration import calibration_table, wilson
    from analysis.fakeruns import write_fake_run, write_fake_world
    from analysis.runs import find_runs, require_runs

    world = write_fake_world(tmp_path / "world")
    run = write_fake_run(tmp_path / "runs", world, policy="proposed-aware", seed=1)
    write_fake_run(tmp_path / "runs", world, policy="shortest", seed=1)  # no J: left out
    def rewrite(name, columns, rows):  # the fake file's other columns kept, its rows replaced
        df = pd.read_csv(run / name).iloc[:len(rows)].copy()
        for col, values in zip(columns, zip(*rows, strict=True), strict=True):
            df[col] = list(values)
        df.to_csv(run / name, index=False)

    rewrite("requests.csv", ("request_id", "status", "shared"), [
        ("r1", "completed", True), ("r2", "completed", False), ("r3", "completed", True),
        ("r4", "cancelled", False), ("r5", "completed", False)])
    rewrite("plans.csv", ("request_id", "J", "kind"), [
        ("r1", 0.05, "pickup"), ("r2", 0.02, "pickup"), ("r3", 0.93, "pickup"),
        ("r5", 0.91, "pickup"), ("r1", 0.5, "replan"), ("r1", 0.55, "replan_kept"),
        ("r4", 0.9, "pickup"), ("r2", None, "pickup")])
    rows = calibration_table(require_runs(find_runs([tmp_path / "runs"])))
    pickup, replan = rows
    assert "(pickup plans)" in pickup.label and pickup.plans == 4 and pickup.runs == 1
    assert pickup.mean_j == pytest.approx((0.05 + 0.02 + 0.93 + 0.91) / 4)
    assert pickup.pooled_share == pytest.approx(0.5)
    assert pickup.brier == pytest.approx((0.95 ** 2 + 0.02 ** 2 + 0.07 ** 2 + 0.91 ** 2) / 4)
    low, high = pickup.bins
    assert (low.low, low.high, low.plans, low.pooled_share) == (0.0, 0.1, 2, 0.5)
    assert (high.low, high.high, high.plans, high.pooled_share) == (0.9, 0.95, 2, 0.5)
    assert (low.ci_low, low.ci_high) == pytest.approx(wilson(1, 2))
    assert replan.plans == 2 and replan.pooled_share == 1.0 and len(replan.bins) == 1
    # the Wilson interval of 1 in 2 by hand: (p + z²/2n ± z√(p(1−p)/n + z²/4n²)) / (1 + z²/n)
    z = 1.959964
    centre = (0.5 + z * z / 4) / (1 + z * z / 2)
    half = z * math.sqrt(0.25 / 2 + z * z / 16) / (1 + z * z / 2)
    assert wilson(1, 2) == pytest.approx((centre - half, centre + half))
    assert main(["calibration", str(tmp_path / "runs")]) == 0
    out = capsys.readouterr().out
    assert "proposed-aware" in out and "Brier" in out and "0.90–0.95" in out


def test_table_paired_against_another_reference(tmp_path, capsys):
    from analysis.__main__ import main
    from analysis.fakeruns import write_fake_run, write_fake_world

    """Each aware price pairs with the one shortest group: shortest runs written with
    different planner settings (which shortest never reads) are one group."""
    from analysis.runs import find_runs, require_runs
    from analysis.table import build_table, paired_differences

    world = write_fake_world(tmp_path / "world")
    for seed, (a, b, c) in enumerate(((80.0, 78.0, 77.0), (84.0, 79.0, 80.0)), start=1):
        write_fake_run(tmp_path / "runs", world, policy="proposed-aware", seed=seed,
                       metrics={"answer_rate_pct": a}, planner__detour_price_per_km=1.0)
        write_fake_run(tmp_path / "runs", world, policy="proposed-aware", seed=seed,
                       metrics={"answer_rate_pct": c}, planner__detour_price_per_km=3.0)
        write_fake_run(tmp_path / "runs", world, policy="shortest", seed=seed,
                       metrics={"answer_rate_pct": b},
                       planner__detour_price_per_km=0.1 * seed, planner__zeta=0.5 * seed)
    rows = build_table(require_runs(find_runs([tmp_path / "runs"])))
    assert [(r.policy, r.variant, r.seeds) for r in rows] == [
        ("shortest", "", (1, 2)),
        ("proposed-aware", "planner.detour_price_per_km=1", (1, 2)),
        ("proposed-aware", "planner.detour_price_per_km=3", (1, 2))]
    diffs = {d.row.variant: d.values["answer_rate_pct"].mean
             for d in paired_differences(rows, "shortest")}
    assert diffs == {"planner.detour_price_per_km=1": pytest.approx(3.5),  # (2 + 5) / 2
                     "planner.detour_price_per_km=3": pytest.approx(0.0)}  # (−1 + 1) / 2
    assert main(["table", str(tmp_path / "runs"), "--reference", "shortest"]) == 0
    out = capsys.readouterr().out
    assert "shortest (fleet 100)" in out and "+3.5 ±" in out
