"""The three worlds behind :class:`cosim.world.World`: the paper world by hand on a 3×3 grid,
and one contract run on the 5×5 SUMO grid in every world (same requests, same decisions)."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from cosim.controller import TripStatus
from cosim.demand.source import DemandInputs, Request
from cosim.paper_world import PaperWorld, as_paper_network, junction_stop_edges, paper_speed_mps
from cosim.run import close_run, open_run, run, run_checks
from cosim.scenario import ScenarioError, load_scenario
from cosim.world import MESO_OPTIONS, SumoMesoWorld, sumo_command, taxi_additional_xml
from sumo_net.network import Network, load_network
from sumo_net.shortest import RoadGraph

V = 10.0  # m/s, the paper world's fixed speed in the hand-computed cases


def grid3() -> Network:
    """3×3 junctions J<c><r> 200 m apart (x = 200 c, y = 200 r), every street both ways."""
    ids = [f"J{c}{r}" for c in range(3) for r in range(3)]
    index = {j: k for k, j in enumerate(ids)}
    xy = np.array([[200.0 * int(j[1]), 200.0 * int(j[2])] for j in ids])
    pairs = []
    for c in range(3):
        for r in range(3):
            if c < 2:
                pairs += [(f"J{c}{r}", f"J{c + 1}{r}"), (f"J{c + 1}{r}", f"J{c}{r}")]
            if r < 2:
                pairs += [(f"J{c}{r}", f"J{c}{r + 1}"), (f"J{c}{r + 1}", f"J{c}{r}")]
    n = len(pairs)
    net = Network(
        junction_ids=np.array(ids, dtype=object), junction_xy=xy,
        edge_ids=np.array([a + b for a, b in pairs], dtype=object),
        edge_from=np.array([index[a] for a, _ in pairs]),
        edge_to=np.array([index[b] for _, b in pairs]),
        edge_length_m=np.full(n, 200.0), edge_speed_mps=np.full(n, V),
        edge_lanes=np.ones(n, dtype=int), conn_from=np.zeros(0, dtype=int),
        conn_to=np.zeros(0, dtype=int), conn_length_m=np.zeros(0), source="grid3")
    return as_paper_network(net, V)


def paper_scenario(**over):
    items = [f"{k.replace('__', '.')}={v}" for k, v in over.items()]
    return load_scenario(None, ["world=paper", "demand.synthetic_uniform=true", "fleet.size=1",
                                "background.vehicles_per_hour=0", "record_interval_s=30",
                                "paper_world.speed=fixed", f"paper_world.fixed_speed_mps={V}",
                                *items])


def request(net, rid, t, o_edge, d_edge, shares=True):
    o, d = net.edge(o_edge), net.edge(d_edge)
    return Request(rid, float(t), int(net.edge_from[o]), int(net.edge_to[d]), o, d, shares)


def start(net, tmp_path, sc, requests, taxi_edges, net_path=None):
    ctl = open_run(sc, net_path, net, DemandInputs(requests, lambda t: None, []),
                   tmp_path / "run", np.random.default_rng(0))
    ctl.add_fleet([net.edge(e) for e in taxi_edges])
    return ctl


def step_until(ctl, t_end):
    while ctl.world.time_s < t_end:
        ctl.step()


def trips(ctl):
    return {t.request.id: t for t in ctl.trips}


def test_every_turn_allowed_u_turns_included():
    net = grid3()
    succ = {net.edge_ids[e]: set(net.edge_ids[net.successors_of(e)]) for e in range(net.n_edges)}
    assert succ["J00J10"] == {"J10J20", "J10J11", "J10J00"}  # straight, left, U-turn
    assert net.conn_length_m.sum() == 0 and net.is_strongly_connected()


def test_pickup_and_dropoff_times_by_hand(tmp_path):
    """Taxi at the start of J00J10, standing. r0 asks at t = 2 to go from J10 (leaving along
    J10J20) to J21 (arriving along J20J21). Its reservation shows at t = 3, when it is matched;
    200 m to J10 at 10 m/s: picked up at 23 s; 400 m: dropped off at 63 s."""
    net = grid3()
    sc = paper_scenario(policy="shortest", fleet__idle="stop")
    ctl = start(net, tmp_path, sc, [request(net, "r0", 2, "J10J20", "J20J21")], ["J00J10"])
    step_until(ctl, 80)
    r0 = trips(ctl)["r0"]
    assert r0.status is TripStatus.COMPLETED
    assert r0.match_time_s == 3.0
    assert r0.predicted_pickup_s == pytest.approx(23.0)  # exact ETA
    assert r0.pickup_time_s == 23.0 and r0.dropoff_time_s == 63.0
    assert r0.odometer_pickup_m == pytest.approx(200.0)
    assert r0.odometer_dropoff_m - r0.odometer_pickup_m == pytest.approx(400.0)
    assert r0.direct_m == pytest.approx(400.0)
    # idle "stop": the taxi stands at J21 after the drop-off
    assert ctl.world.taxis().odometer_m[0] == pytest.approx(600.0)
    ctl.finish()
    assert run_checks(ctl, sc) == {}
    close_run(ctl, tmp_path / "run", "complete", {})


def test_u_turn_to_a_pickup_behind(tmp_path):
    """The taxi runs east on J00J10; the rider waits at J00 to go north. The fastest way is a
    U-turn at J10 (200 m + 200 m back), not round a block (800 m)."""
    net = grid3()
    sc = paper_scenario(policy="shortest", fleet__idle="stop")
    ctl = start(net, tmp_path, sc, [request(net, "r0", 0, "J00J01", "J01J02")], ["J00J10"])
    step_until(ctl, 5)
    assert ctl.world.route("taxi0")[:3] == ("J00J10", "J10J00", "J00J01")
    step_until(ctl, 100)
    r0 = trips(ctl)["r0"]
    assert r0.pickup_time_s == 1.0 + 40.0  # matched at 1 s, 400 m at 10 m/s
    assert r0.dropoff_time_s == 41.0 + 40.0
    ctl.finish()
    close_run(ctl, tmp_path / "run", "complete", {})


def test_idle_random_walk_stays_on_the_graph_at_speed_v():
    net = grid3()
    sc = paper_scenario(fleet__size=5)
    world = PaperWorld(net, RoadGraph(net), sc, np.random.default_rng(7))
    for k in range(5):
        world.add_taxi(f"taxi{k}", str(net.edge_ids[k]), "0")
    arcs = {(net.edge_ids[a], net.edge_ids[b]) for a, b in zip(net.conn_from, net.conn_to,
                                                                  strict=True)}
    prev = world.taxis().road
    seen = set()
    for _ in range(600):
        world.step()
        snap = world.taxis()
        for a, b in zip(prev, snap.road, strict=True):
            assert a == b or (a, b) in arcs  # 10 m a step: at most one junction per step
        assert np.all((snap.lane_pos_m >= 0) & (snap.lane_pos_m <= 200.0))
        seen.update(snap.road)
        prev = snap.road
    np.testing.assert_allclose(world.taxis().odometer_m, 600 * V)  # never stops
    assert len(seen) > 12  # it wanders, not a fixed loop
    # seeded: the same walk again
    again = PaperWorld(net, RoadGraph(net), sc, np.random.default_rng(7))
    for k in range(5):
        again.add_taxi(f"taxi{k}", str(net.edge_ids[k]), "0")
    for _ in range(600):
        again.step()
    assert again.taxis().road == world.taxis().road


def test_set_route_that_misses_a_stop_is_refused():
    net = grid3()
    sc = paper_scenario(fleet__idle="stop")
    world = PaperWorld(net, RoadGraph(net), sc, np.random.default_rng(0))
    world.add_taxi("taxi0", "J00J10", "0")
    world.add_passenger("p", "J10J20", 0.0, "J20J21", 200.0)
    world.step()
    (res,) = world.new_reservations().values()
    world.dispatch("taxi0", [res, res])
    assert world.stop_count("taxi0") == 2
    assert world.route("taxi0") == ("J00J10", "J10J20", "J20J21")
    assert "misses a stop" in world.set_route("taxi0", ["J00J10", "J10J11", "J11J21"])
    assert "no connection" in world.set_route("taxi0", ["J00J10", "J20J21"])
    assert world.set_route("taxi0", ["J00J10", "J10J20", "J20J21"]) is None


def test_junction_stop_edges_make_the_direct_ride_the_node_shortest_path():
    net = grid3()
    r = Request("r", 0.0, net.junction_index["J00"], net.junction_index["J20"],
                net.edge("J00J01"), net.edge("J10J20"))
    (s,) = junction_stop_edges(net, [r])
    assert net.edge_ids[s.origin_edge] == "J00J10" and net.edge_ids[s.destination_edge] == "J10J20"
    assert RoadGraph(net).ride_length(s.origin_edge, 0.0, s.destination_edge, 200.0) == 400.0


def test_paper_speed_from_the_mfd():
    sc = load_scenario(None, ["world=paper"])
    t = sc.travel_time
    n = sc.fleet.size + sc.paper_world.background_accumulation
    assert paper_speed_mps(sc) == pytest.approx(t.mfd_free_speed_mps * (1 - n / t.mfd_jam_accumulation))
    assert 10.2 < paper_speed_mps(sc) < 10.4  # the observed 05-08 h mean


@pytest.mark.parametrize("world", ["sumo", "sumo-meso", "paper"])
def test_contract_same_requests_same_decisions(grid_net, tmp_path, world):
    """One taxi at A1A0. A rides A0B0 → E0E1 (t = 1). C (A2A3 → A3A4, t = 28) lies behind:
    pooling breaks α, it cancels after T_m = 30 s (before the taxi is free in any world: meso,
    the fastest, drops A at t ≈ 75 s). B (C0D0 → D0E0, t = 30) lies on A's way: pooled into the
    same taxi and dropped first. The same in every world, whatever its timing."""
    sc = load_scenario(None, [f"world={world}", "demand.synthetic_uniform=true", "fleet.size=1",
                              "background.vehicles_per_hour=0", "record_interval_s=30",
                              "policy=shortest", "matching.max_pool_s=30"])
    net = load_network(grid_net)
    if world == "paper":
        net = as_paper_network(net, paper_speed_mps(sc))
    reqs = [request(net, "A", 1, "A0B0", "E0E1"), request(net, "C", 28, "A2A3", "A3A4"),
            request(net, "B", 30, "C0D0", "D0E0")]
    ctl = start(net, tmp_path, sc, reqs, ["A1A0"], net_path=grid_net)
    step_until(ctl, 400)
    t = trips(ctl)
    assert (t["A"].taxi, t["B"].taxi, t["C"].taxi) == (0, 0, -1)
    assert t["A"].status is TripStatus.COMPLETED and t["B"].status is TripStatus.COMPLETED
    assert t["C"].status is TripStatus.CANCELLED
    assert t["A"].pickup_time_s < t["B"].pickup_time_s < t["B"].dropoff_time_s \
        < t["A"].dropoff_time_s
    assert t["A"].shared and t["B"].shared
    assert ctl.counters.refused_routes == 0
    # T̂: the paper world's one speed to the bit, for the whole run; SUMO's measured
    if world == "paper":
        assert ctl.tt.uniform_speed_mps == paper_speed_mps(sc)
        assert np.array_equal(ctl.tt.edge_time_s, net.edge_length_m / paper_speed_mps(sc))
        assert ctl.tt.version == 0
    else:
        assert ctl.tt.uniform_speed_mps is None and ctl.tt.version > 0
    ctl.finish()
    assert run_checks(ctl, sc) == {}
    close_run(ctl, tmp_path / "run", "complete", {})


def test_bad_world_name():
    with pytest.raises(ScenarioError, match=r"scenario field world = 'micro': expected one of "
                                            r"sumo, sumo-meso, paper"):
        load_scenario(None, ["world=micro"])
    with pytest.raises(ScenarioError, match=r"paper_world.speed = 'slow': expected mfd or fixed"):
        load_scenario(None, ["paper_world.speed=slow"])


def test_cli_bad_world_and_missing_network_are_one_line_errors(tmp_path):
    bad = subprocess.run([sys.executable, "-m", "cosim", "run", "--world", "nope"],
                         capture_output=True, text=True)
    assert bad.returncode == 2
    assert bad.stderr.strip().splitlines() == [
        "error: scenario field world = 'nope': expected one of sumo, sumo-meso, paper"]
    missing = subprocess.run([sys.executable, "-m", "cosim", "run", "--world", "paper",
                              "--net", str(tmp_path / "none.net.xml"), "--out", str(tmp_path)],
                             capture_output=True, text=True)
    assert missing.returncode == 2
    assert len(missing.stderr.strip().splitlines()) == 1
    assert missing.stderr.startswith("error: world paper: network file") \
        and "none.net.xml not found" in missing.stderr


def test_paper_world_without_data_is_a_clear_error(tmp_path, monkeypatch):
    from sumo_net.data import DataError

    monkeypatch.setenv("SHENZHEN_DATA_DIR", str(tmp_path / "nowhere"))
    with pytest.raises(DataError, match="PROVENANCE.md not found"):
        run(load_scenario(None, ["world=paper"]), tmp_path)


def test_sumo_run_ids_unchanged_by_the_world_fields():
    """Runs of the SUMO world keep their ids (the sweep must not redo them): this is the id
    of the 30-min default run before the world field existed, at the volume of the default
    before model version 7 (the calibrated default runs 1,500 veh/h: a new id)."""
    old = ["duration_s=1800", "background.vehicles_per_hour=10000"]
    assert load_scenario(None, old).run_id() == "shenzhen-proposed-s1-d9f137b213"
    assert load_scenario(None, ["duration_s=1800"]).run_id() == "shenzhen-proposed-s1-cde891ef66"
    assert load_scenario(None, [*old, "world=paper"]).run_id() != \
        "shenzhen-proposed-s1-d9f137b213"


def grid_world(grid_net, tmp_path, meso: bool = True, dwell_s: float = 0.0):
    """A SUMO world on the 5×5 grid (meso unless ``meso`` is False), two-seat taxis that dwell
    ``dwell_s`` at a pick-up or drop-off."""
    from cosim.world import SumoWorld

    add = tmp_path / "taxi.add.xml"
    add.write_text(taxi_additional_xml(2, dwell_s, dwell_s))
    cmd = sumo_command(grid_net, [add], [], 1, 1.0, "randomCircling")
    world = SumoMesoWorld if meso else SumoWorld
    return world(cmd + MESO_OPTIONS if meso else cmd, list(load_network(grid_net).edge_ids))


def test_the_meso_odometer_counts_the_pass_of_an_edge_the_route_is_on():
    """A route round the block that holds edges twice (as a pooled taxi's can: it passes B's
    drop-off edge on the way to the pick-up): from the second pass of R onto the second pass of
    S is the 40 m between them, not the loop from the first pass of R (the first occurrence of
    S in the route is the wrong one). Lengths: R 10 m, S 30 m, A 100 m, B 200 m, C 50 m."""
    world = object.__new__(SumoMesoWorld)
    world._edge_ids = ["R", "S", "A", "B", "C"]
    world._length = {"R": 10.0, "S": 30.0, "A": 100.0, "B": 200.0, "C": 50.0}
    world._edge_index = {e: i for i, e in enumerate(world._edge_ids)}
    world._last_edge, world._last_pos, world._odometer = np.array([-1]), np.zeros(1), np.zeros(1)
    route = ("R", "A", "S", "B", "C", "R", "S")
    world.route = lambda taxi_id: route

    def drive(edge, pos, index):
        return float(world._drive(("t",), [edge], np.array([pos]), np.array([index]))[0])

    assert drive("R", 2.0, 0) == 0.0  # first seen
    assert drive(":J_0", 0.0, 0) == 0.0  # on a junction: counted once it is on the next edge
    assert drive("A", 50.0, 1) == pytest.approx(8.0 + 50.0)
    assert drive("A", 49.0, 1) == pytest.approx(58.0)  # nothing for a step back; from 49 on
    assert drive("C", 5.0, 4) == pytest.approx(58.0 + 51.0 + 30.0 + 200.0 + 5.0)
    assert drive("R", 4.0, 5) == pytest.approx(344.0 + 45.0 + 4.0)
    assert drive("S", 10.0, 6) == pytest.approx(393.0 + 6.0 + 10.0)


def test_meso_positions_move_with_the_taxi_and_a_stop_on_its_segment_is_behind(grid_net,
                                                                                 tmp_path):
    """Meso reports a taxi at its segment's start; the world moves it along the segment at its
    speed (about one step's drive at a time, never back). B0C0 (185.6 m) is two segments of 92.8 m:
    on the second, a pick-up at 150 m is behind the taxi (meso would pass it). Round the
    block, the stops SUMO would bind to this pass are held and the rider is fetched next time
    by: she rides to D0E0 and the taxi stays in the simulation."""
    world = grid_world(grid_net, tmp_path)
    try:
        world.add_taxi("t", "A1A0", depart_pos="50")
        world.add_passenger("p", "B0C0", 150.0, "D0E0", 100.0)
        last, reservations = ("", 0.0, 0.0), {}
        while world.time_s < 1000:  # it cruises at random until it is there
            world.step()
            reservations.update(world.new_reservations())
            snap = world.taxis()
            road, pos, odo = snap.road[0], float(snap.lane_pos_m[0]), float(snap.odometer_m[0])
            assert odo - last[2] <= 30.0  # ~14 m a step; two at a junction (no position there)
            if road == last[0]:
                assert pos >= last[1]
            last = (road, pos, odo)
            if road == "B0C0" and pos > 92.8:
                break
        res = reservations["p"]
        segment_end = 185.6
        assert road == "B0C0" and pos > 92.8
        assert snap.brake_gap_m[0] == pytest.approx(segment_end - pos + 0.01)
        assert 150.0 - pos < snap.brake_gap_m[0]
        world.dispatch("t", [res, res])
        assert world.set_route("t", ["B0C0", "C0D0", "D0E0"]) == \
            "the route misses the stop behind t on B0C0"
        world.dispatch("t", [res, res])
        assert world.set_route("t", ["B0C0", "C0C1", "C1B1", "B1B0", "B0C0", "C0D0",
                                     "D0E0"]) is None
        assert world.stop_count("t") == 2
        aboard_on = arrived = None
        dispatched_s = world.time_s
        while world.time_s < dispatched_s + 300 and arrived is None:
            world.step()
            snap = world.taxis()
            if aboard_on is None and world.riders("t") == ("p",):
                aboard_on = (snap.road[0], snap.odometer_m[0])
            if "p" in world.arrived_passengers():
                arrived = snap.road[0]
        assert aboard_on is not None and aboard_on[0] == "B0C0"
        assert aboard_on[1] - odo > 3 * 185.6  # round the block first
        assert arrived == "D0E0" and world.stop_count("t") == 0
    finally:
        world.close()


@pytest.mark.parametrize("meso", [False, True], ids=["sumo", "sumo-meso"])
def test_the_sumo_worlds_refuse_a_ride_from_a_point_to_itself(grid_net, tmp_path, meso):
    """SUMO's taxi device merges a pick-up and a drop-off at one point into one stop where the
    rider boards and never alights (the taxi then leaves the network at its route's end, meso
    seed 10's r1352 up to model version 5): the world refuses such a person, naming the point;
    a ride along the same edge to a point further on is taken."""
    from cosim.world import SumoError

    world = grid_world(grid_net, tmp_path, meso=meso)
    try:
        with pytest.raises(SumoError, match=r"passenger p: pick-up and drop-off are one point "
                                            r"\(B0C0 at 150.00 m\)"):
            world.add_passenger("p", "B0C0", 150.0, "B0C0", 150.0)
        world.add_passenger("q", "B0C0", 100.0, "B0C0", 150.0)
        world.step()
        assert "q" in world.new_reservations() and "p" not in world.new_reservations()
    finally:
        world.close()


@pytest.mark.parametrize("meso", [False, True], ids=["sumo", "sumo-meso"])
def test_a_drop_off_and_a_pick_up_at_one_point_are_one_stop_that_serves_both(grid_net,
                                                                              tmp_path, meso):
    """With mid-edge stops, a pooled taxi's drop-off of A and pick-up of B on one edge are one
    point: SUMO makes them one stop ("dropOff a, pickup b"), where A alights and B boards (the
    case that, for one rider, loses the taxi); then B rides on and alights."""
    world = grid_world(grid_net, tmp_path, meso=meso, dwell_s=10.0)
    arrived, reservations, dispatched = [], {}, False
    try:
        world.add_taxi("t", "A1A0", depart_pos="50")
        world.add_passenger("a", "A0B0", 100.0, "B0C0", 100.0)
        world.add_passenger("b", "B0C0", 100.0, "D0E0", 100.0)
        while world.time_s < 600 and len(arrived) < 2:
            world.step()
            world.taxis()  # raises SumoError once the taxi has left the simulation
            reservations.update(world.new_reservations())
            if not dispatched and {"a", "b"} <= set(reservations):
                ra, rb = reservations["a"], reservations["b"]
                world.dispatch("t", [ra, ra, rb, rb])
                dispatched = True
                assert world.stop_count("t") == 3  # A's drop-off and B's pick-up: one stop
            for p in world.arrived_passengers():
                if p not in arrived:
                    arrived.append(p)
                    assert p not in world.riders("t")
    finally:
        world.close()
    assert arrived == ["a", "b"]


@pytest.mark.parametrize("world", ["sumo", "sumo-meso", "paper"])
def test_a_request_from_a_point_to_itself_is_never_offered_to_a_taxi(grid_net, tmp_path, world):
    """Z rides within B0C0. In SUMO its stops are one point (mid-edge to mid-edge): Z is
    recorded as zero_length, unanswered, and the one taxi serves A as if Z were not there. In
    the paper world Z rides from B0 to C0, the whole edge, and is served."""
    sc = load_scenario(None, [f"world={world}", "demand.synthetic_uniform=true", "fleet.size=1",
                              "background.vehicles_per_hour=0", "record_interval_s=30",
                              "policy=shortest"])
    net = load_network(grid_net)
    if world == "paper":
        net = as_paper_network(net, paper_speed_mps(sc))
    reqs = [request(net, "Z", 1, "B0C0", "B0C0"), request(net, "A", 2, "A0B0", "D0E0")]
    ctl = start(net, tmp_path, sc, reqs, ["A1A0"], net_path=grid_net)
    step_until(ctl, 400)
    t = trips(ctl)
    assert t["A"].status is TripStatus.COMPLETED and t["A"].taxi == 0
    if world == "paper":
        assert t["Z"].status is TripStatus.COMPLETED
        assert t["Z"].direct_m == pytest.approx(net.edge_length_m[net.edge("B0C0")])
    else:
        assert t["Z"].status is TripStatus.ZERO_LENGTH and t["Z"].taxi == -1
        assert t["Z"].direct_m == 0.0 and "Z" not in ctl.by_person
    ctl.finish()
    assert run_checks(ctl, sc) == {}
    close_run(ctl, tmp_path / "run", "complete", {})
    with open(tmp_path / "run" / "requests.csv", newline="") as f:
        status = {row["request_id"]: row["status"] for row in csv.DictReader(f)}
    assert status == {"Z": "completed" if world == "paper" else "zero_length", "A": "completed"}
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["answer_rate_pct"] == (100.0 if world == "paper" else 50.0)
    assert summary["status_counts"]["zero_length"] == (0 if world == "paper" else 1)
    replay = tmp_path / "run" / "requests.rou.xml"  # SUMO's replay gets only what it can serve
    if world != "paper":
        persons = [p.get("id") for p in ET.parse(replay).getroot().iter("person")]
        assert persons == ["A"]


@pytest.mark.sumo
def test_a_run_past_eight_hours_keeps_its_taxis_in_service(grid_net, tmp_path):
    """SUMO's taxi device ends service at 8 h by default (the taxi then leaves the network):
    a 9-h run on the grid keeps its taxi, serves a rider after 8 h and passes its checks;
    a 3-h run's taxi type is written as it always was."""
    from cosim.run import run
    from cosim.world import taxi_additional_xml

    assert "device.taxi.end" not in taxi_additional_xml(2, 0.0, 0.0, (), run_end_s=10800.0)
    assert 'value="36000"' in taxi_additional_xml(2, 0.0, 0.0, (), run_end_s=32400.0)
    sc = load_scenario(None, [f"net={grid_net}", "demand.synthetic_uniform=true",
                              "demand.requests_per_hour=[4,4,4,4,4,4,4,4,4]", "fleet.size=1",
                              "background.vehicles_per_hour=0", "duration_s=32400",
                              "record_positions_s=0", "outputs.sumocfg=false",
                              "outputs.tripinfo=false"])
    result = run(sc, tmp_path)
    assert result.status == "complete", result.summary.get("error")
    with open(result.run_dir / "requests.csv", newline="") as f:
        late = [r for r in csv.DictReader(f) if r["status"] == "completed"
                and float(r["pickup_time_s"]) > 28800.0]
    assert late


def _take_out(taxi_id):
    """Take a taxi out of the simulation as SUMO does by itself (its subscription goes too)."""
    import libsumo

    libsumo.vehicle.unsubscribe(taxi_id)
    libsumo.vehicle.remove(taxi_id)


@pytest.mark.parametrize("meso", [False, True], ids=["sumo", "sumo-meso"])
def test_a_taxi_sumo_removed_is_put_back_with_its_odometer_going_on(grid_net, tmp_path, meso):
    """A taxi SUMO takes out (at heavy load, a jam teleport past its last stop does) is put back
    at once, under its id, on the edge it was last on, empty; it is named once by
    removed_taxis(), reads as not inserted until SUMO inserts it and its odometer never goes
    back; a taxi that leaves after its service ended is an error naming it."""
    from cosim.world import SumoError

    world = grid_world(grid_net, tmp_path, meso=meso)
    try:
        world.add_taxi("t", "A1A0", depart_pos="50")
        for _ in range(20):  # read every step, as the controller does (meso's odometer)
            world.step()
            before = world.taxis()
        assert before.in_network[0] and before.odometer_m[0] > 50.0
        edge = before.road[0]
        _take_out("t")
        world.step()  # SUMO takes a vehicle out within a step
        assert world.past_stops() == 0  # the day bench's sample: a taxi gone counts none
        gone = world.taxis()
        assert world.removed_taxis() == ("t",) and world.removed_taxis() == ()
        assert not gone.in_network[0] and gone.persons[0] == 0
        assert gone.odometer_m[0] >= before.odometer_m[0]
        odometers = [gone.odometer_m[0]]
        for _ in range(20):
            world.step()
            odometers.append(world.taxis().odometer_m[0])
        now = world.taxis()
        assert now.in_network[0] and world.route("t")[0] == edge
        assert np.all(np.diff(odometers) >= 0) and odometers[-1] > odometers[0] + 20.0
        assert world.removed_taxis() == ()
        world._ts.vehicletype.setParameter("taxi", "device.taxi.end", "10")
        _take_out("t")
        with pytest.raises(SumoError, match=r"taxi t left the simulation at t=42 s, after its "
                                            r"service ended \(device.taxi.end = 10 s\)"):
            world.step()  # meso reads its taxis in the step
            world.taxis()
    finally:
        world.close()


def one_taxi_run(grid_net, tmp_path, world, policy, requests, *sets):
    """A run of one taxi starting on A1A0 of the 5×5 grid, no background, for ``requests``
    ((id, time, origin edge, destination edge)): its scenario, controller and trips by id."""
    sc = load_scenario(None, [f"world={world}", "demand.synthetic_uniform=true", "fleet.size=1",
                              "background.vehicles_per_hour=0", "record_interval_s=30",
                              f"policy={policy}", *sets])
    net = load_network(grid_net)
    ctl = start(net, tmp_path, sc, [request(net, *r) for r in requests], ["A1A0"],
                net_path=grid_net)
    return sc, ctl, trips(ctl)


@pytest.mark.parametrize("world", ["sumo", "sumo-meso"])
def test_a_run_survives_a_taxi_sumo_removes_and_its_riders_trips_end_lost(grid_net, tmp_path,
                                                                          world):
    """The contract run's taxi (A aboard, B pooled on the way, not yet picked up) is taken out
    as SUMO does: A and B end ``lost`` (B is left waiting in SUMO: removing it crashes SUMO),
    the taxi is put back empty and serves D, a later request, and the run passes every
    end-of-run check (distances by occupancy add up to the odometer across both lives)."""
    from cosim.run import summarise

    sc, ctl, t = one_taxi_run(grid_net, tmp_path, world, "shortest",
                              [("A", 1, "A0B0", "E0E1"), ("B", 30, "C0D0", "D0E0"),
                               ("D", 200, "B2C2", "C2C3")], "matching.max_pool_s=30")
    while not (t["A"].status is TripStatus.RIDING and t["B"].status is TripStatus.ASSIGNED):
        ctl.step()
        assert ctl.world.time_s < 200
    km_before = ctl.taxis[0].km_by_occupancy.sum()
    _take_out("taxi0")
    ctl.world.step()  # SUMO takes a vehicle out within a step
    lost_at_s = ctl.world.time_s  # the controller sees it gone at its next step
    step_until(ctl, 600)
    assert t["A"].status is TripStatus.LOST and t["B"].status is TripStatus.LOST
    assert "B" in ctl.world._ts.person.getIDList()
    assert t["D"].status is TripStatus.COMPLETED and t["D"].taxi == 0
    assert ctl.counters.taxis_put_back == 1
    assert ctl.taxis[0].km_by_occupancy.sum() > km_before
    ctl.finish()
    assert run_checks(ctl, sc) == {}
    s = summarise(ctl.trips, ctl, sc)
    assert s["taxis_put_back"] == 1 and s["status_counts"]["lost"] == 2
    assert s["riding_at_end"] == 0 and s["completed"] == 1
    close_run(ctl, tmp_path / "run", "complete", {})
    with open(tmp_path / "run" / "requests.csv", newline="") as f:
        rows = {r["request_id"]: r for r in csv.DictReader(f)}
    assert {k: r["status"] for k, r in rows.items()} == {
        "A": "lost", "B": "lost", "D": "completed"}
    assert float(rows["A"]["end_time_s"]) == float(rows["B"]["end_time_s"]) == lost_at_s
    assert float(rows["D"]["end_time_s"]) == float(rows["D"]["dropoff_time_s"]) > lost_at_s


@pytest.mark.parametrize("world", ["sumo", "sumo-meso"])
def test_micro_keeps_every_past_stop_of_a_taxi_and_meso_drops_them(grid_net, tmp_path, world):
    """What docs/design.md says of memory ("Why micro's memory grows"): one taxi serves three
    riders one after the other, far apart. Micro keeps all six stops (a replaced route keeps
    the edges driven, and a past stop goes only when its edge leaves the route); meso starts a
    replaced route anew, so the stops of earlier riders go with their edges."""
    _, ctl, t = one_taxi_run(grid_net, tmp_path, world, "noshare",
                             [("A", 1, "A0B0", "E0E1"), ("B", 250, "E3E4", "D4C4"),
                              ("C", 500, "A4A3", "A2A1")])
    while not all(trip.status is TripStatus.COMPLETED for trip in t.values()):
        ctl.step()
        assert ctl.world.time_s < 1500
    past = ctl.world.past_stops()
    if world == "sumo":
        assert past == 6
    else:
        assert 2 <= past < 6
    ctl.finish()
    close_run(ctl, tmp_path / "run", "complete", {})


def test_taxis_taken_out_survive_with_freed_memory_poisoned():
    """glibc's MALLOC_PERTURB_ fills freed memory, so that a stale pointer in SUMO crashes at
    once rather than now and then (removing a rider whose reservation names the taxi SUMO
    deleted did, once in a whole test run): the put-back tests pass under it."""
    import os
    from pathlib import Path

    here = Path(__file__)
    tests = [f"{here}::{name}" for name in (
        "test_a_taxi_sumo_removed_is_put_back_with_its_odometer_going_on",
        "test_a_run_survives_a_taxi_sumo_removes_and_its_riders_trips_end_lost",
        "test_a_taxi_sumo_removes_in_the_last_step_ends_its_riders_trips_lost")]
    out = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
                          *tests], cwd=here.parent.parent, capture_output=True, text=True,
                         env={**os.environ, "MALLOC_PERTURB_": "165"}, timeout=600)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    assert "5 passed" in out.stdout


def test_a_taxi_sumo_removes_in_the_last_step_ends_its_riders_trips_lost(grid_net, tmp_path):
    """Taken out in the run's last step, the taxi is seen gone only by the end-of-run read:
    its rider's trip still ends lost (not riding_at_end) and the checks pass."""
    sc = load_scenario(None, ["demand.synthetic_uniform=true", "fleet.size=1",
                              "background.vehicles_per_hour=0", "record_interval_s=30",
                              "policy=shortest"])
    net = load_network(grid_net)
    ctl = start(net, tmp_path, sc, [request(net, "A", 1, "A0B0", "E0E1")], ["A1A0"],
                net_path=grid_net)
    t = trips(ctl)
    while t["A"].status is not TripStatus.RIDING:
        ctl.step()
        assert ctl.world.time_s < 200
    _take_out("taxi0")
    ctl.world.step()
    ctl.finish()
    assert t["A"].status is TripStatus.LOST and ctl.counters.taxis_put_back == 1
    assert run_checks(ctl, sc) == {}
    close_run(ctl, tmp_path / "run", "complete", {})


@pytest.mark.parametrize("meso", [False, True], ids=["sumo", "sumo-meso"])
def test_teleports_are_counted_in_both_sumo_worlds(grid_net, tmp_path, meso):
    """Four crossing flows far above the grid's capacity with a 5-s teleport time: the world
    counts SUMO's teleports as SUMO's statistics output does, in meso too (libsumo's
    getStartingTeleportNumber counts none of meso's)."""
    import libsumo

    from cosim.world import SumoWorld

    flows = "".join(
        f'<flow id="f{i}" begin="0" end="300" vehsPerHour="3600" from="{a}" to="{b}" '
        f'departLane="best"/>' for i, (a, b) in enumerate(
            [("A2B2", "D2E2"), ("E2D2", "B2A2"), ("C0C1", "C3C4"), ("C4C3", "C1C0")]))
    routes = tmp_path / "flows.rou.xml"
    routes.write_text(f"<routes>{flows}</routes>")
    add = tmp_path / "taxi.add.xml"
    add.write_text(taxi_additional_xml(2, 0.0, 0.0))
    stats = tmp_path / "stats.xml"
    cmd = sumo_command(grid_net, [add], [routes], 1, 1.0, "randomCircling",
                       ["--time-to-teleport", "5", "--statistic-output", str(stats)])
    world = SumoMesoWorld(cmd + MESO_OPTIONS, list(load_network(grid_net).edge_ids)) if meso \
        else SumoWorld(cmd, list(load_network(grid_net).edge_ids))
    starting = 0
    try:
        for _ in range(300):
            world.step()
            starting += libsumo.simulation.getStartingTeleportNumber()
    finally:
        world.close()
    counted = world.teleports  # read after the close, as the summary is: the count at the end
    total = int(ET.parse(stats).getroot().find("teleports").attrib["total"])
    assert counted == total > 10
    assert starting == (0 if meso else total)


def shenzhen_run(shenzhen_build, tmp_path, world, background_veh_h):
    """300 s of 40 proposed taxis × 2,400 requests/h on the real network (seed 4): its status."""
    from sumo_net.build import NET_FILE

    sc = load_scenario(None, [f"net={shenzhen_build / NET_FILE}", f"world={world}",
                              "policy=proposed", "duration_s=300", "fleet.size=40",
                              "demand.requests_per_hour=[2400]",
                              f"background.vehicles_per_hour={background_veh_h}", "seed=4"])
    return run(sc, tmp_path, run_dir=tmp_path / "r").status


@pytest.mark.parametrize("world", ["sumo", "sumo-meso"])
def test_edge_samples_are_every_edges_count_and_speed(shenzhen_build, tmp_path, world,
                                                     monkeypatch):
    """The world asks only the edges some vehicle is on: on the real network with background
    traffic, every sample of a run equals asking SUMO for every edge's count and mean speed
    (brute force), in micro and meso."""
    from cosim.world import SumoWorld

    compared: list[int] = []
    real_sample = SumoWorld.sample_edges

    def checked_sample(self):
        got = real_sample(self)
        ts = self._ts
        n = np.array([ts.edge.getLastStepVehicleNumber(e) for e in self._edge_ids], float)
        v = np.array([ts.edge.getLastStepMeanSpeed(e) if c > 0 else 0.0
                      for e, c in zip(self._edge_ids, n, strict=True)])
        assert np.array_equal(got.vehicles, n) and np.array_equal(got.mean_speed_mps, v)
        compared.append(int((n > 0).sum()))
        return got

    monkeypatch.setattr(SumoWorld, "sample_edges", checked_sample)
    assert shenzhen_run(shenzhen_build, tmp_path, world, background_veh_h=1500) == "complete"
    assert len(compared) >= 25 and max(compared) > 60  # samples with many busy edges


@pytest.mark.parametrize("world", ["sumo", "sumo-meso"])
def test_a_taxi_on_a_junction_is_between_the_edges_its_junction_links(shenzhen_build, tmp_path,
                                                                      world, monkeypatch):
    """Where a taxi on a junction is going comes from the world's ``junction_links`` and not
    from its route: on the real network (left turns with an internal stop line have two
    junction edges), at every step of a run, every taxi on a junction is between edges
    ``route[i]`` and ``route[i + 1]`` of its route (i: its route index) as the links say."""
    from cosim.observe import StepSnapshot

    seen: list[tuple] = []
    real_where = StepSnapshot.where

    def checked_where(self):
        index = self.net.edge_index
        for k, road in enumerate(self.taxis.road if self._where is None else ()):
            if road.startswith(":"):
                route, i = self._route_of(k), int(self.taxis.route_index[k])
                seen.append((road, self._links.get(road),
                             (index[route[i]], index[route[i + 1]])))
        return real_where(self)

    monkeypatch.setattr(StepSnapshot, "where", checked_where)
    assert shenzhen_run(shenzhen_build, tmp_path, world, background_veh_h=600) == "complete"
    assert len(seen) > 200
    assert [s for s in seen if s[1] != s[2]] == []
    assert len({road for road, _, _ in seen}) > 50
