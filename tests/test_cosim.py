"""The controller on a 5×5 grid (200 m blocks) with scripted requests whose outcome is known.

Grid junctions are named by column letter and row digit (A0 at the origin, B0 200 m east,
A1 200 m north); edge "A0B0" runs from A0 to B0.
"""

from __future__ import annotations

import csv
import json
import subprocess
from collections import deque

import numpy as np
import pytest

from cosim.demand.source import DemandInputs, Request
from cosim.matching import AssignEmpty, pooling_check
from cosim.observe import StepSnapshot
from cosim.run import RunInputError, close_run, open_run, run, run_checks
from cosim.scenario import DetourRule, ScenarioError, load_scenario
from cosim.state import TripStatus
from sumo_net.network import load_network


@pytest.fixture(scope="module")
def grid(grid_net):
    return grid_net, load_network(grid_net)


def scenario(**over):
    items = [f"{k.replace('__', '.')}={v}" for k, v in over.items()]
    return load_scenario(None, ["demand.synthetic_uniform=true", "fleet.size=1",
                                "background.vehicles_per_hour=0",
                                "record_interval_s=30", *items])


def request(net, rid, t, o_edge, d_edge, shares=True):
    o, d = net.edge(o_edge), net.edge(d_edge)
    return Request(rid, float(t), int(net.edge_from[o]), int(net.edge_to[d]), o, d, shares)


def start(grid, tmp_path, sc, requests, taxi_edges):
    net_path, net = grid
    demand = DemandInputs(requests, lambda t: None, [])
    ctl = open_run(sc, net_path, net, demand, tmp_path / "run", np.random.default_rng(0))
    ctl.add_fleet([net.edge(e) for e in taxi_edges])
    return ctl


def step_until(ctl, t_end):
    while ctl.world.time_s < t_end:
        ctl.step()


def trips_by_id(ctl):
    return {t.request.id: t for t in ctl.trips}


def test_nearest_empty_taxi_within_wait_is_chosen(grid, tmp_path):
    net = grid[1]
    sc = scenario(fleet__size=2, policy="noshare")
    ctl = start(grid, tmp_path, sc, [request(net, "r0", 2, "A0B0", "D0E0")], ["E4D4", "A1A0"])
    step_until(ctl, 200)
    r0 = trips_by_id(ctl)["r0"]
    assert r0.taxi == 1  # taxi1 starts 200 m away; taxi0 is 1.4 km away
    assert r0.status is TripStatus.COMPLETED
    ctl.finish()
    assert run_checks(ctl, sc) == {}
    close_run(ctl, tmp_path / "run", "complete", {})


def test_no_taxi_within_wait_cancels_after_max_pool(grid, tmp_path):
    net = grid[1]
    sc = scenario(policy="noshare", matching__max_wait_s=5, matching__max_pool_s=60)
    ctl = start(grid, tmp_path, sc, [request(net, "r0", 2, "A0B0", "D0E0")], ["E4D4"])
    step_until(ctl, 120)
    r0 = trips_by_id(ctl)["r0"]
    assert r0.status is TripStatus.CANCELLED and r0.taxi == -1
    ctl.finish()
    close_run(ctl, tmp_path / "run", "complete", {})
    rows = list(csv.DictReader(open(tmp_path / "run" / "requests.csv", newline="")))
    assert len(rows) == 1 and rows[0]["status"] == "cancelled"
    # issued at the first step at or after t = 2 (the steps are 1 s), cancelled once it has
    # waited T_m = 60 s: the step at t = 62
    assert float(rows[0]["end_time_s"]) == 62.0


def test_pooling_within_alpha_shorter_dropoff_order_and_cancel(grid, tmp_path):
    """One taxi. A rides A0B0 → E0E1. B (C0D0 → D0E0) lies on A's way: pooled, dropped first.
    C (A2A3 → A3A4) is behind the taxi: pooling would break α, so it cancels after T_m."""
    net = grid[1]
    sc = scenario(policy="shortest", matching__max_wait_s=300, matching__max_pool_s=60)
    reqs = [request(net, "A", 1, "A0B0", "E0E1"), request(net, "C", 28, "A2A3", "A3A4"),
            request(net, "B", 30, "C0D0", "D0E0")]
    ctl = start(grid, tmp_path, sc, reqs, ["A1A0"])
    step_until(ctl, 400)
    t = trips_by_id(ctl)
    assert t["A"].status is TripStatus.COMPLETED and t["B"].status is TripStatus.COMPLETED
    assert t["A"].shared and t["B"].shared
    assert t["B"].dropoff_time_s < t["A"].dropoff_time_s  # the shorter order: B first
    assert t["C"].status is TripStatus.CANCELLED
    for trip in (t["A"], t["B"]):
        assert trip.odometer_dropoff_m - trip.odometer_pickup_m <= 1.2 * trip.direct_m + 50
    ctl.finish()
    assert run_checks(ctl, sc) == {}
    summary = close_run(ctl, tmp_path / "run", "complete", {})
    assert summary["shared_orders"] == 2 and summary["shared_km"] > 0
    assert summary["cancelled"] == 1


def test_noshare_never_pools(grid, tmp_path):
    net = grid[1]
    sc = scenario(policy="noshare")
    reqs = [request(net, "A", 1, "A0B0", "E0E1"), request(net, "B", 30, "C0D0", "D0E0")]
    ctl = start(grid, tmp_path, sc, reqs, ["A1A0"])
    step_until(ctl, 400)
    t = trips_by_id(ctl)
    assert t["A"].status is TripStatus.COMPLETED and not t["A"].shared
    assert t["B"].status is TripStatus.CANCELLED
    ctl.finish()
    close_run(ctl, tmp_path / "run", "complete", {})


def test_shortest_route_is_driven(grid, tmp_path):
    net = grid[1]
    sc = scenario(policy="shortest")
    ctl = start(grid, tmp_path, sc, [request(net, "A", 1, "A0B0", "E2E3")], ["A1A0"])
    while trips_by_id(ctl)["A"].status is not TripStatus.RIDING:
        ctl.step()
    ctl.step()  # the plan is applied in the step after the pickup is seen
    route = ctl.world.route("taxi0")
    expected = [net.edge_ids[e] for e in ctl.taxis[0].planned_route]
    assert list(route[-len(expected):]) == expected
    assert route[-1] == "E2E3"
    length = sum(net.edge_length_m[net.edge(e)] for e in expected)
    assert length == pytest.approx(200 * 6, rel=0.1)  # 4 blocks east, 2 north (grid lengths)
    ctl.finish()
    close_run(ctl, tmp_path / "run", "complete", {})


def _snapshot(road, pos, speed_mps=0.0, odometer_m=0.0, persons=0):
    from cosim.world import TaxiSnapshot, brake_gap_m

    return TaxiSnapshot(ids=("taxi0",), road=(road,), lane_pos_m=np.array([pos]),
                        odometer_m=np.array([odometer_m]), persons=np.array([persons]),
                        route_index=np.zeros(1, int),
                        brake_gap_m=brake_gap_m(np.array([speed_mps]), 4.5, 1.0))


def view(ctl, snap):
    """The controller's step snapshot of a world snapshot."""
    return StepSnapshot(snap, ctl.net, ctl.start_edges, ctl.junction_links,
                        lambda k: ctl.world.route(ctl.taxis[k].id))


def etas(ctl, t, snap, taxis):
    """Seconds for the taxis to reach trip t's pickup, as matching is given them."""
    edges, pos, _ = view(ctl, snap).where()
    return ctl.routes.etas(ctl._waiting(t), edges[taxis], pos[taxis], snap.brake_gap_m[taxis])


def pooling(ctl, t, snap):
    """matching's pooling check of trip t against the controller's partial taxis."""
    fleet = view(ctl, snap).fleet(ctl.taxis, ctl.trips)
    m = ctl.s.matching
    return pooling_check(ctl._waiting(t), list(fleet.partial), fleet, ctl.routes, m.alpha,
                         m.detour_rule)


def test_eta_on_the_pickup_edge_by_hand(grid, tmp_path):
    """Free flow everywhere (all limits 13.89 m/s), so ETA = metres / 13.89. A taxi ahead of the
    pickup point drives straight to it; one past it must go round the block (not ETA ≈ 0)."""
    net = grid[1]
    ctl = start(grid, tmp_path, scenario(policy="noshare"),
                [request(net, "r0", 1000, "A0B0", "D0E0")], ["A1A0"])
    trip = ctl.trips[0]
    trip.depart_pos_m = 100.0
    o, v = net.edge("A0B0"), 13.89
    assert etas(ctl, 0, _snapshot("A0B0", 40.0), [0])[0] == pytest.approx(60 / v)
    behind = etas(ctl, 0, _snapshot("A0B0", 150.0), [0])[0]
    block_m = ctl.graph.cycle_m[o]  # round the block from the end of A0B0 to its end
    assert block_m > 720  # four 200 m sides (edges end at the junction shapes)
    assert behind == pytest.approx((50 + block_m - 100) / v, rel=1e-3)
    # 5 m short of the pickup: reached straight when standing, round the block at 13 m/s (it
    # needs 12.5 m to stop: 13 + 8.5 + 4 m in three 1 s steps at 4.5 m/s²)
    assert etas(ctl, 0, _snapshot("A0B0", 95.0), [0])[0] == pytest.approx(5 / v)
    moving = etas(ctl, 0, _snapshot("A0B0", 95.0, speed_mps=13.0), [0])[0]
    assert moving == pytest.approx((5 + block_m) / v, rel=1e-3)
    loop = ctl.routes.times_to(o).path_from(o, behind=True)
    assert loop[0] == loop[-1] == o and len(loop) == 5
    assert ctl.graph.route_ride_length(loop, 0.0, net.edge_length_m[o]) == pytest.approx(
        net.edge_length_m[o] + block_m, rel=1e-3)
    ctl.world.close()


def test_pickup_leg_follows_the_fastest_route(grid, tmp_path, monkeypatch):
    """With B1C1 made slow, the shortest way from A2A1 to C1C0 (A1B1, B1C1) is not the fastest:
    the taxi is sent round it, along the route its ETA was computed on."""
    net = grid[1]
    ctl = start(grid, tmp_path, scenario(policy="noshare"),
                [request(net, "r0", 1, "C1C0", "D0E0")], ["A2A1"])
    monkeypatch.setattr(ctl.tt, "update", lambda *a, **k: None)  # keep T̂ as set here
    ctl.tt.edge_speed_mps = ctl.tt.edge_speed_mps.copy()
    ctl.tt.edge_speed_mps[net.edge("B1C1")] = 0.5
    ctl.tt.version += 1
    trip = ctl.trips[0]
    while trip.status is not TripStatus.ASSIGNED and ctl.world.time_s < 10:
        ctl.step()
    assert trip.status is TripStatus.ASSIGNED
    route = list(ctl.world.route("taxi0"))
    assert "B1C1" not in route and route[-3:] == ["C1C0", "C0D0", "D0E0"]
    eta = trip.predicted_pickup_s - trip.match_time_s
    driven_m = ctl.graph.route_ride_length([net.edge(e) for e in route[:-2]], 0.0,
                                           trip.depart_pos_m)
    assert eta < 300 and driven_m < 1300  # round the slow edge: 5 sides, not 380 s on it
    ctl.world.close()


def test_short_run_on_grid_end_to_end_and_reproducible(grid, tmp_path):
    net_path, _ = grid
    sc = scenario(net=str(net_path), fleet__size=4, duration_s=600, policy="shortest",
                  demand__requests_per_hour="[120]")
    a = run(sc, tmp_path, run_dir=tmp_path / "a")
    run(sc, tmp_path, run_dir=tmp_path / "b")
    assert a.status == "complete", a.summary
    assert (tmp_path / "a" / "requests.csv").read_bytes() == \
        (tmp_path / "b" / "requests.csv").read_bytes()
    assert (tmp_path / "a" / "summary.json").read_bytes() == \
        (tmp_path / "b" / "summary.json").read_bytes()
    assert json.loads((tmp_path / "a" / "summary.json").read_text())["requests"] > 5


@pytest.mark.parametrize("override, message", [
    ("fleet.size=0", r"fleet.size = 0: expected at least 1 taxi"),
    ("policy=greedy", r"policy = .greedy.: expected one of proposed, proposed-aware, shortest, "
                      r"noshare"),
    ("matching.alpha=0.9", r"matching.alpha = 0.9: expected a detour factor >= 1"),
    ("fleet.seats=3", r"unknown scenario field fleet.seats"),
    ("duration_s=abc", r"duration_s = 'abc': expected a number"),
    ("matching.detour_rule=both", r"matching.detour_rule = 'both': expected one of "
                                  r"cumulative, remaining"),
    ("planner.budget_factor=0.9", r"planner.budget_factor = 0.9: expected a finite factor >= 1"),
    ("planner.budget_factor=nan", r"planner.budget_factor = nan: expected a finite"),
    ("planner.budget_factor=inf", r"planner.budget_factor = inf: expected a finite"),
    ("planner.budget_factor=x", r"planner.budget_factor = 'x': expected a number"),
])
def test_bad_scenario_values(override, message):
    with pytest.raises(ScenarioError, match=message):
        load_scenario(None, [override])


def test_budget_factor_follows_alpha_unless_set(tmp_path):
    from cosim.scenario import scenario_to_toml

    assert load_scenario(None, []).planner.budget_factor == 1.2
    assert load_scenario(None, ["matching.alpha=1.5"]).planner.budget_factor == 1.5
    sc = load_scenario(None, ["matching.alpha=1.5", "planner.budget_factor=1.1",
                              "matching.detour_rule=remaining"])
    assert sc.planner.budget_factor == 1.1 and sc.matching.detour_rule is DetourRule.REMAINING
    (tmp_path / "s.toml").write_text(scenario_to_toml(sc))  # the resolved file reads back
    assert load_scenario(tmp_path / "s.toml") == sc
    # at their defaults the new fields leave run ids as they were; set, they tell runs apart
    ids = {load_scenario(None, over).run_id() for over in (
        [], ["matching.detour_rule=cumulative", "planner.budget_factor=1.2"])}
    assert len(ids) == 1
    assert load_scenario(None, ["matching.detour_rule=remaining"]).run_id() not in ids
    assert load_scenario(None, ["planner.budget_factor=1.1"]).run_id() not in ids


def test_missing_network(tmp_path):
    sc = load_scenario(None, [f"net={tmp_path / 'nope.net.xml'}"])
    with pytest.raises(RunInputError, match="nope.net.xml not found"):
        run(sc, tmp_path)


def test_sumo_error_mid_run_fails_the_run_loudly(grid, tmp_path, monkeypatch):
    from cosim.world import SumoError, SumoWorld

    net_path, _ = grid
    sc = scenario(net=str(net_path), fleet__size=2, duration_s=120, policy="shortest")
    real_step = SumoWorld.step

    def failing_step(self):
        if self.time_s >= 60:
            raise SumoError("simulated SUMO failure")
        real_step(self)

    monkeypatch.setattr(SumoWorld, "step", failing_step)
    result = run(sc, tmp_path, run_dir=tmp_path / "r")
    assert result.status == "failed"
    summary = json.loads((tmp_path / "r" / "summary.json").read_text())
    assert summary["status"] == "failed" and "simulated SUMO failure" in summary["error"]


@pytest.mark.parametrize("policy", ["shortest", "proposed"])
def test_short_shenzhen_run_passes_its_checks(shenzhen_build, tmp_path, policy):
    """A few simulated minutes on the real network with real demand (x3 so things happen)."""
    from sumo_net.build import NET_FILE

    sc = load_scenario(None, [f"net={shenzhen_build / NET_FILE}", f"policy={policy}",
                              "duration_s=420", "fleet.size=30",
                              "demand.requests_per_hour=[2400]",
                              "background.vehicles_per_hour=600", "seed=3"])
    result = run(sc, tmp_path, run_dir=tmp_path / "r")
    s = result.summary
    assert result.status == "complete", (s["failed_checks"], s["error"])
    assert s["requests"] > 100 and s["picked_up"] > 10
    assert sum(s["status_counts"].values()) == s["requests"]
    lines = (tmp_path / "r" / "requests.csv").read_text().splitlines()
    assert len(lines) == s["requests"] + 1  # every issued request has exactly one row
    plans = (tmp_path / "r" / "plans.csv").read_text().splitlines()
    assert len(plans) - 1 == s["plans"] > 0


def test_sigterm_leaves_consistent_files_and_status_interrupted(grid, tmp_path):
    import signal
    import sys
    import time

    net_path, _ = grid
    out = tmp_path / "runs"
    cmd = [sys.executable, "-m", "cosim", "run", "--net", str(net_path), "--duration", "200000",
           "--fleet", "3", "--policy", "shortest", "--no-progress", "--out", str(out),
           "--set", "demand.synthetic_uniform=true", "--set", "background.vehicles_per_hour=0",
           "--set", "demand.requests_per_hour=[600]"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 120
    summary = None
    while time.monotonic() < deadline:  # wait until requests are being written
        found = list(out.glob("*/requests.csv"))
        if found and len(found[0].read_text().splitlines()) > 5:
            summary = found[0].parent / "summary.json"
            break
        time.sleep(0.2)
    assert summary is not None, "the run never got going"
    proc.send_signal(signal.SIGTERM)
    proc.wait(timeout=60)
    assert proc.returncode == 1
    s = json.loads(summary.read_text())
    assert s["status"] == "interrupted"
    rows = (summary.parent / "requests.csv").read_text().splitlines()
    assert len(rows) - 1 == s["requests"]  # every issued request has its row, none cut short
    assert all(len(r.split(",")) == len(rows[0].split(",")) for r in rows)
    assert (summary.parent / "taxi_distance.csv").is_file()


def test_replayed_trip_csv_runs_end_to_end(shenzhen_build, shenzhen_data, tmp_path):
    from sumo_net.build import NET_FILE

    sc = load_scenario(None, [f"net={shenzhen_build / NET_FILE}", "policy=proposed",
                              f"demand.trips_csv={shenzhen_data / 'taxi-price.csv'}",
                              "demand.start_hour=9", "duration_s=600", "fleet.size=20",
                              "background.vehicles_per_hour=0"])
    result = run(sc, tmp_path, run_dir=tmp_path / "r")
    assert result.status == "complete", result.summary["error"]
    assert result.summary["requests"] >= 5  # the records' pickups from 09:00 to 09:10


def test_ride_lengths_match_the_scalar_form(grid):
    """The vectorised pooling check uses ride_lengths; it must agree with ride_length, which
    the by-hand tests above pin down, on every kind of pair (same edge ahead/behind, others)."""
    from sumo_net.shortest import RoadGraph

    net = grid[1]
    g = RoadGraph(net)
    rng = np.random.default_rng(3)
    a = rng.integers(0, net.n_edges, 400)
    b = np.where(rng.random(400) < 0.3, a, rng.integers(0, net.n_edges, 400))
    pa = rng.random(400) * net.edge_length_m[a]
    pb = rng.random(400) * net.edge_length_m[b]
    want = [g.ride_length(int(x), p, int(y), q) for x, p, y, q in zip(a, pa, b, pb, strict=True)]
    assert np.array_equal(g.ride_lengths(a, pa, b, pb), want)
    gap = rng.random(400) * 30
    want = [g.ride_length(int(x), p, int(y), q, s) for x, p, y, q, s in zip(a, pa, b, pb, gap,
                                                                              strict=True)]
    assert np.array_equal(g.ride_lengths(a, pa, b, pb, gap), want)
    same = (a == b) & (pb >= pa) & (pb - pa < gap)  # ahead, but too close to stop
    assert same.any()
    assert np.allclose(g.ride_lengths(a, pa, b, pb, gap)[same],
                       (pb - pa + g.cycle_m[a])[same])
    assert np.array_equal(g.ride_lengths(a, pa, int(b[0]), float(pb[0])),
                          [g.ride_length(int(x), p, int(b[0]), pb[0]) for x, p in zip(a, pa,
                                                                                      strict=True)])


def test_eta_factor_is_learnt_from_pickups_and_gates_t_w(grid, tmp_path):
    """The factor is Σ actual / Σ predicted over the last N pickups (1 before 10 are seen); a
    taxi whose ETA on T̂ is within T_w but whose scaled ETA is not is not sent."""
    net = grid[1]
    ctl = start(grid, tmp_path, scenario(policy="noshare", matching__eta_learning_pickups=20,
                                         matching__max_wait_s=30),
                [request(net, "r0", 1000, "A0B0", "D0E0")], ["A1A0"])
    for _ in range(9):
        ctl.eta.learn(30.0, 20.0)
    assert ctl.eta.value == 1.0
    ctl.eta.learn(60.0, 20.0)
    assert ctl.eta.value == pytest.approx((9 * 30 + 60) / (10 * 20))
    for _ in range(20):  # only the last 20 count
        ctl.eta.learn(40.0, 20.0)
    assert ctl.eta.value == pytest.approx(2.0)
    trip = ctl.trips[0]
    trip.depart_pos_m = 100.0
    trip.reservation = "booked"
    ctl.pool = deque([0])
    snap = _snapshot("A0B0", 0.0)  # 100 m ahead: 7.2 s on T̂, 14.4 s scaled
    assert ctl.decide_matching(ctl.trips[0].request.time_s, view(ctl, snap)) == [
        AssignEmpty(0, 0, pytest.approx(100 / 13.89))]
    ctl.eta.value = 5.0  # 36 s > T_w = 30 s
    assert ctl.decide_matching(ctl.trips[0].request.time_s, view(ctl, snap)) == []
    assert etas(ctl, 0, snap, [0])[0] == pytest.approx(100 / 13.89)
    ctl.world.close()

    off = start(grid, tmp_path / "off", scenario(matching__eta_learning_pickups=0), [], ["A1A0"])
    for _ in range(30):
        off.eta.learn(40.0, 20.0)
    assert off.eta.value == 1.0
    off.world.close()


def test_brake_gap_is_sumos_too_close_to_brake_threshold(grid, tmp_path):
    """The snapshot's brake gap is where SUMO starts refusing a stop on the taxi's own edge
    ("too close to brake"), at several speeds; on a junction it is 0, as SUMO then takes a stop
    anywhere on the next edge."""
    import libsumo  # only to probe SUMO here; the project reaches it through SumoWorld

    from cosim.world import brake_gap_m

    net = grid[1]
    ctl = start(grid, tmp_path, scenario(policy="noshare"), [], ["A1A0"])
    seen = junctions = 0
    for _ in range(400):
        if seen >= 3 and junctions >= 2:
            break
        ctl.step()
        snap = ctl.world.taxis()
        road, pos, gap = snap.road[0], snap.lane_pos_m[0], snap.brake_gap_m[0]
        if road.startswith(":"):
            assert gap == 0.0
            left = libsumo.lane.getLength(libsumo.vehicle.getLaneID("taxi0")) - pos
            if left + 0.5 >= brake_gap_m(libsumo.vehicle.getSpeed("taxi0"), 4.5, 1.0):
                continue  # the next edge's first 0.5 m is beyond its brake gap anyway
            route = ctl.world.route("taxi0")
            ahead = route[int(snap.route_index[0]) + 1]
            n_stops = len(libsumo.vehicle.getStops("taxi0"))
            libsumo.vehicle.setStop("taxi0", ahead, pos=0.5, duration=1)
            assert len(libsumo.vehicle.getStops("taxi0")) == n_stops + 1
            libsumo.vehicle.replaceStop("taxi0", n_stops, "")
            junctions += 1
            continue
        if road not in net.edge_index or gap <= 1.0 \
                or pos + gap + 1.0 > net.edge_length_m[net.edge(road)]:
            continue
        with pytest.raises(libsumo.TraCIException, match="too close to brake"):
            libsumo.vehicle.setStop("taxi0", road, pos=pos + gap - 0.3, duration=1)
        n_stops = len(libsumo.vehicle.getStops("taxi0"))
        libsumo.vehicle.setStop("taxi0", road, pos=pos + gap + 0.05, duration=1)
        assert len(libsumo.vehicle.getStops("taxi0")) == n_stops + 1
        libsumo.vehicle.replaceStop("taxi0", n_stops, "")  # remove it again
        seen += 1
    assert seen >= 3 and junctions >= 2
    ctl.world.close()


def test_pooling_counts_the_loop_when_the_partial_taxi_cannot_stop(grid, tmp_path):
    """A rides A0B0 → E0E1; its taxi is on C0D0, 5 m short of where B waits, and B goes to
    D0E0, on A's way. Standing, the taxi takes B straight on (A rides its direct distance);
    at 13 m/s it needs 12.5 m to stop, so it must come back (a U-turn at D0) and A would
    break α."""
    net = grid[1]
    sc = scenario(policy="shortest")
    ctl = start(grid, tmp_path, sc, [request(net, "A", 1, "A0B0", "E0E1"),
                                     request(net, "B", 2, "C0D0", "D0E0")], ["A1A0"])
    a, b = ctl.trips
    g = ctl.graph
    for trip in (a, b):
        o, d = trip.request.origin_edge, trip.request.destination_edge
        trip.depart_pos_m, trip.arrival_pos_m = net.edge_length_m[o] / 2, net.edge_length_m[d] / 2
        trip.direct_m = g.ride_length(o, trip.depart_pos_m, d, trip.arrival_pos_m)
    ctl.taxis[0].aboard = [0]
    a.odometer_pickup_m = 0.0
    c0d0 = net.edge("C0D0")
    pos = b.depart_pos_m - 5.0
    done = g.ride_length(a.request.origin_edge, a.depart_pos_m, c0d0, pos)
    for speed, extra in ((0.0, 0.0), (13.0, g.cycle_m[c0d0])):
        snap = _snapshot("C0D0", pos, speed_mps=speed, odometer_m=done, persons=1)
        check = pooling(ctl, 1, snap)
        order_a, ride_a, ride_b, ok = check.order_a, check.ride_a, check.ride_b, check.ok
        assert not order_a[0]  # B's drop-off comes first on A's way
        assert ride_a[0] == pytest.approx(a.direct_m + extra, abs=0.01)
        assert ride_b[0] == pytest.approx(b.direct_m, abs=0.01)
        assert bool(ok[0]) == (extra == 0.0)
    ctl.world.close()


def _rule_case(ctl, net, extra_ridden_m: float):
    """A (A0B0 → D0E0) aboard; the taxi stands on B0C0 at 50 m, on A's shortest way, having
    driven A ``extra_ridden_m`` farther than that way; B waits on C0C1 (to C1D1), a block
    north of A's way: B's drop-off comes first, then A goes round C1D1, D1D0."""
    a, b = ctl.trips
    g = ctl.graph
    for trip in (a, b):
        o, d = trip.request.origin_edge, trip.request.destination_edge
        trip.depart_pos_m, trip.arrival_pos_m = net.edge_length_m[o] / 2, net.edge_length_m[d] / 2
        trip.direct_m = g.direct_distance_m(o, trip.depart_pos_m, d, trip.arrival_pos_m)
    ctl.taxis[0].aboard = [0]
    a.odometer_pickup_m = 0.0
    e, pos = net.edge("B0C0"), 50.0
    done = g.ride_length(a.request.origin_edge, a.depart_pos_m, e, pos) + extra_ridden_m
    snap = _snapshot("B0C0", pos, odometer_m=done, persons=1)
    # the legs by hand: taxi → B's pickup → B's drop-off → A's drop-off
    rest_a = (g.ride_length(e, pos, b.request.origin_edge, b.depart_pos_m)
              + g.ride_length(b.request.origin_edge, b.depart_pos_m, b.request.destination_edge,
                              b.arrival_pos_m)
              + g.ride_length(b.request.destination_edge, b.arrival_pos_m,
                              a.request.destination_edge, a.arrival_pos_m))
    shortest_rest_a = g.ride_length(e, pos, a.request.destination_edge, a.arrival_pos_m)
    return a, b, snap, done, rest_a, shortest_rest_a


@pytest.mark.parametrize("alpha, extra, cumulative_ok, remaining_ok", [
    # on A's shortest way, the cumulative rule also lends A the (α − 1) × what A has ridden
    (1.7, 0.0, True, False),
    # after a 600 m detour A has used that up: only the remaining rule lets B in
    (2.0, 600.0, False, True),
])
def test_detour_rules_on_hand_computed_grid_cases(grid, tmp_path, alpha, extra, cumulative_ok,
                                                  remaining_ok):
    import dataclasses

    net = grid[1]
    sc = scenario(policy="shortest", matching__alpha=alpha)
    ctl = start(grid, tmp_path, sc, [request(net, "A", 1, "A0B0", "D0E0"),
                                     request(net, "B", 2, "C0C1", "C1D1")], ["A1A0"])
    a, b, snap, done, rest_a, shortest_rest_a = _rule_case(ctl, net, extra)
    # the grid's numbers: A's direct 604 m, what is left of it 447 m, the way round B 830 m
    assert a.direct_m == pytest.approx(604.0, abs=1.0)
    assert shortest_rest_a == pytest.approx(a.direct_m - done + extra, abs=0.01)
    assert rest_a - shortest_rest_a == pytest.approx(383.0, abs=10.0)
    for rule, expected in (("cumulative", cumulative_ok), ("remaining", remaining_ok)):
        ctl.s = dataclasses.replace(sc, matching=dataclasses.replace(
            sc.matching, detour_rule=DetourRule(rule)))
        check = pooling(ctl, 1, snap)
        assert not check.order_a[0]  # B's drop-off first
        assert check.ride_a[0] == pytest.approx(done + rest_a, abs=0.01)
        bound = alpha * a.direct_m if rule == "cumulative" else done + alpha * shortest_rest_a
        assert check.bound_a[0] == pytest.approx(bound, abs=0.01)
        assert check.slack_a[0] == pytest.approx(bound - done - rest_a, abs=0.01)
        assert bool(check.ok_a[0]) is expected, (rule, check)
        assert bool(check.ok_b[0])  # B rides its direct distance under both rules
        assert check.ride_b[0] == pytest.approx(b.direct_m, abs=0.01)
    ctl.world.close()


def test_partial_stage_diagnostics_on_a_scripted_run(grid, tmp_path):
    """One taxi. A (A0B0 → E0E1) takes it empty; C (A2A3 → A3A4) is behind it: at every step
    until C cancels, the one partial taxi fails A's α (C itself would ride straight); B
    (C0D0 → D0E0) lies on A's way and is pooled, with slack left for A."""
    import csv

    net = grid[1]
    sc = scenario(policy="shortest", matching__max_wait_s=300, matching__max_pool_s=60)
    reqs = [request(net, "A", 1, "A0B0", "E0E1"), request(net, "C", 28, "A2A3", "A3A4"),
            request(net, "B", 30, "C0D0", "D0E0")]
    ctl = start(grid, tmp_path, sc, reqs, ["A1A0"])
    step_until(ctl, 400)
    ctl.finish()
    assert run_checks(ctl, sc) == {}
    close_run(ctl, tmp_path / "run", "complete", {})
    with open(tmp_path / "run" / "requests.csv") as f:
        rows = {r["request_id"]: r for r in csv.DictReader(f)}
    # A waits a few steps for its reservation to reach the taxi device, with no partial taxi
    assert rows["A"]["partial_taxis"] in ("", "0") and rows["A"]["partial_best_a_slack_m"] == ""
    b, c = rows["B"], rows["C"]
    assert int(b["partial_stage_steps"]) >= 1
    assert (b["partial_taxis"], b["partial_failed_a_alpha"], b["partial_failed_b_alpha"]) == \
        ("1", "0", "0")
    assert float(b["partial_best_a_slack_m"]) > 0
    assert c["status"] == "cancelled"
    # C is issued at 28 s; its reservation shows a step later; it cancels at 28 + 60 s
    assert 55 <= int(c["partial_stage_steps"]) <= 60
    assert (c["partial_taxis"], c["partial_failed_a_alpha"], c["partial_failed_b_alpha"]) == \
        ("1", "1", "0")
    assert float(c["partial_best_a_slack_m"]) < 0
    # everyone's bound is α × direct (no plans under shortest, cumulative rule)
    for r in rows.values():
        assert float(r["ride_bound_m"]) == pytest.approx(1.2 * float(r["direct_distance_m"]),
                                                         rel=1e-5)


def test_partial_routes_come_from_the_plan_of_the_step_not_an_older_one(grid):
    """The snapshot converts a partial taxi's planned route once and keeps the array across
    steps (``route_arrays``); a new plan (a new list, even with the same edges or length) is
    converted again, and each step cuts it at the taxi's route index."""
    from cosim.state import TaxiState, Trip
    from cosim.world import TaxiSnapshot

    net = grid[1]

    def edges(*ids):
        return [net.edge(e) for e in ids]

    trip = Trip(request(net, "A", 0, "A0B0", "E0E1"))
    taxi = TaxiState("taxi0", aboard=[0], planned_route=edges("A0B0", "B0C0", "C0D0"))
    arrays: dict = {}

    def partial_route(route_index):
        snap = TaxiSnapshot(ids=("taxi0",), road=("B0C0",), lane_pos_m=np.zeros(1),
                            odometer_m=np.zeros(1), persons=np.ones(1, int),
                            route_index=np.array([route_index]), brake_gap_m=np.zeros(1),
                            in_network=np.ones(1, bool))
        s = StepSnapshot(snap, net, np.zeros(1, int), {}, lambda k: [], arrays)
        (route,) = s.planner_fleet(-1, [taxi], [trip], 1.0, {}, True).partial_routes
        return route.tolist()

    assert partial_route(1) == edges("B0C0", "C0D0")
    first = arrays[0][1]
    assert partial_route(2) == edges("C0D0") and arrays[0][1] is first  # converted once
    taxi.planned_route = edges("B0C0", "C0D0", "D0E0")  # a new plan, as long as the old one
    taxi.planned_route_start = 1
    assert partial_route(1) == edges("B0C0", "C0D0", "D0E0") and arrays[0][1] is not first
    second = arrays[0][1]
    taxi.planned_route = list(taxi.planned_route)  # a new list with the same edges
    assert partial_route(2) == edges("C0D0", "D0E0") and arrays[0][1] is not second


def test_other_taxis_see_a_partial_taxis_remaining_planned_route(grid, tmp_path):
    """n(i) counts partial taxis along the rest of their planned routes. SUMO keeps the edges
    already driven in front of a replaced route, so the remaining route is cut at SUMO's route
    index less the driven edges: at every step of A's ride it starts on the taxi's edge and
    ends at A's drop-off edge."""
    net = grid[1]
    sc = scenario(policy="shortest", fleet__size=2)
    ctl = start(grid, tmp_path, sc, [request(net, "A", 1, "B0C0", "E2E3")], ["A0B0", "E4D4"])
    while trips_by_id(ctl)["A"].status is not TripStatus.RIDING:
        ctl.step()
    ctl.step()  # the plan is applied in the step after the pickup is seen
    checked = 0
    while trips_by_id(ctl)["A"].status is TripStatus.RIDING:
        snap = ctl.world.taxis()
        edge, _ = view(ctl, snap).position(0)
        if snap.road[0] in net.edge_index:  # on an edge, not inside a junction
            (route,) = view(ctl, snap).planner_fleet(
                1, ctl.taxis, ctl.trips, ctl.eta.value, {}, ctl.world.keeps_driven_edges).partial_routes
            assert int(route[0]) == edge and net.edge_ids[route[-1]] == "E2E3"
            checked += 1
        ctl.step()
    assert checked > 20
    ctl.finish()
    close_run(ctl, tmp_path / "run", "complete", {})
