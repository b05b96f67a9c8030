"""Large fleets on small networks, taxis SUMO has not inserted yet, networks that are not
strongly connected, and replayed trips dropped by reason (issue 13, items 3 and 4).

The hand-made network: a two-way ring a-b-c-d (200 m sides, 8 edges), a one-way dead-end
branch c→e, a one-way entry g→a, and an island p↔q. The largest strongly connected component
is the ring; left out are junctions e, g, p, q and edges ce, ga, pq, qp (4 and 4).
"""

from __future__ import annotations

import json
import subprocess

import numpy as np
import pytest

from cosim.__main__ import main as cosim_cli
from cosim.demand.__main__ import main as demand_cli
from cosim.demand.source import DemandInputs, Request, uniform_demand
from cosim.run import COMPONENT_NET, close_run, open_run, run, run_checks
from cosim.scenario import load_scenario
from sumo_net.binaries import sumo_binary, sumo_env
from sumo_net.component import largest_component, write_component_net
from sumo_net.network import load_network
from tests.conftest import write_dataset

pytestmark = pytest.mark.sumo

RING = ["ab", "ba", "bc", "cb", "cd", "dc", "da", "ad"]
NODES = {"a": (0, 0), "b": (200, 0), "c": (200, 200), "d": (0, 200), "e": (400, 200),
         "g": (-200, 0), "p": (1000, 1000), "q": (1200, 1000)}
EDGES = [(e, e[0], e[1]) for e in RING] + [("ce", "c", "e"), ("ga", "g", "a"),
                                           ("pq", "p", "q"), ("qp", "q", "p")]


@pytest.fixture(scope="module")
def branchy_net(tmp_path_factory):
    """The hand-made network of the module docstring, made by netconvert from nod/edg XML."""
    d = tmp_path_factory.mktemp("branchy")
    (d / "n.nod.xml").write_text("<nodes>\n" + "".join(
        f'  <node id="{n}" x="{x}" y="{y}"/>\n' for n, (x, y) in NODES.items()) + "</nodes>\n")
    (d / "e.edg.xml").write_text("<edges>\n" + "".join(
        f'  <edge id="{e}" from="{f}" to="{t}" numLanes="1" speed="13.89"/>\n'
        for e, f, t in EDGES) + "</edges>\n")
    path = d / "branchy.net.xml"
    subprocess.run([sumo_binary("netconvert"), "-n", str(d / "n.nod.xml"), "-e",
                    str(d / "e.edg.xml"), "-o", str(path)], check=True, env=sumo_env(),
                   capture_output=True)
    return path


def _scenario(net_path, *over):
    return load_scenario(None, [f"net={net_path}", "demand.synthetic_uniform=true",
                                "background.vehicles_per_hour=0", "policy=shortest", *over])


# -- strongly connected component ------------------------------------------------------------
def test_largest_component_leaves_out_the_hand_counted_parts(branchy_net, tmp_path):
    net = load_network(branchy_net)
    assert net.n_junctions == 8 and net.n_edges == 12 and not net.is_strongly_connected()
    reduced, report = largest_component(net)
    assert report.to_dict() == {"junctions": 8, "edges": 12, "junctions_left_out": 4,
                                "edges_left_out": 4}
    assert sorted(reduced.edge_ids) == sorted(RING)
    assert sorted(reduced.junction_ids) == ["a", "b", "c", "d"]
    assert reduced.is_strongly_connected()
    # every remaining junction has an edge in and an edge out
    assert set(reduced.edge_from) == set(reduced.edge_to) == set(range(4))
    # connections between kept edges only, all of them
    kept = {(f, t) for f, t in zip(net.edge_ids[net.conn_from], net.edge_ids[net.conn_to],
                                   strict=True) if f in RING and t in RING}
    assert set(zip(reduced.edge_ids[reduced.conn_from], reduced.edge_ids[reduced.conn_to],
                   strict=True)) == kept
    written = write_component_net(branchy_net, net, tmp_path / "ring.net.xml")
    assert sorted(written.edge_ids) == sorted(RING) and written.is_strongly_connected()
    # a strongly connected network is returned as it is
    same, none_left = largest_component(reduced)
    assert same is reduced and none_left.edges_left_out == 0 == none_left.junctions_left_out


def test_uniform_demand_never_draws_a_junction_without_edges(branchy_net):
    """Even on the unreduced network: e has no edge out, g none in; p, q are fine but every
    request must have a pickup edge out of its origin and a drop-off edge into its destination."""
    net = load_network(branchy_net)
    sc = _scenario(branchy_net, "demand.requests_per_hour=[20000]", "duration_s=3600")
    demand = uniform_demand(net, sc, np.random.default_rng(0))
    assert len(demand.requests) > 15000
    ids = net.junction_ids
    origins = {ids[r.origin] for r in demand.requests}
    destinations = {ids[r.destination] for r in demand.requests}
    assert origins == destinations == {"a", "b", "c", "d", "p", "q"}
    for r in demand.requests[:500]:
        assert net.edge_from[r.origin_edge] == r.origin and net.edge_to[r.destination_edge] \
            == r.destination and r.origin != r.destination


def test_uniform_run_on_a_network_with_dead_ends_completes_and_says_what_was_left_out(
        branchy_net, tmp_path, capsys):
    """Before: a crash drawing junction g (no edge in) or an idle taxi vanishing into c→e."""
    out = tmp_path / "runs"
    code = cosim_cli(["run", "--net", str(branchy_net), "--duration", "600", "--fleet", "6",
                      "--policy", "shortest", "--no-progress", "--out", str(out),
                      "--set", "demand.synthetic_uniform=true",
                      "--set", "background.vehicles_per_hour=0",
                      "--set", "demand.requests_per_hour=[600]"])
    printed = capsys.readouterr().out
    assert code == 0, printed
    assert ("network: left out 4 junctions and 4 edges outside the largest strongly connected "
            "component (using 4 junctions, 8 edges)") in printed
    (run_dir,) = out.iterdir()
    s = json.loads((run_dir / "summary.json").read_text())
    assert s["status"] == "complete" and s["failed_checks"] == {}
    assert s["network"] == {"junctions": 8, "edges": 12, "junctions_left_out": 4,
                            "edges_left_out": 4}
    assert s["requests"] > 50 and s["completed"] > 10
    assert sorted(load_network(run_dir / COMPONENT_NET).edge_ids) == sorted(RING)
    rows = (run_dir / "requests.csv").read_text().splitlines()
    used = {c for r in rows[1:] for c in r.split(",")[4:6]}  # origin_edge, destination_edge
    assert used <= set(RING)


# -- replay: every dropped trip counted by reason -----------------------------------------------
@pytest.fixture(scope="module")
def georef_net(tmp_path_factory):
    """The tiny data set (a square of 200 m sides and a 150 m spur) built into a SUMO network
    with a geo-reference, so lon/lat trip records can be snapped to it."""
    from sumo_net.build import NET_FILE, build_network

    d = tmp_path_factory.mktemp("georef")
    net = build_network(write_dataset(d / "data"), d / "net")
    return d / "net" / NET_FILE, net


def _trips_csv(path, net):
    """9 records: 3 kept, 2 outside the run's window (08:00-08:10; one within the hour), 1
    pickup and 2 drop-offs more than 300 m from a junction, 1 with both ends at one junction."""
    lon, lat = net.junction_lonlat[:, 0], net.junction_lonlat[:, 1]
    far = (lon[0] + 0.02, lat[0] + 0.02)  # about 2.8 km from every junction
    j = [(float(lon[k]), float(lat[k])) for k in range(net.n_junctions)]
    rows = [("08:01:00", j[0], j[2]), ("08:03:30", j[1], j[3]), ("08:06:00", j[2], j[0]),
            ("08:15:00", j[0], j[2]), ("10:00:00", far, far),
            ("08:02:00", far, j[1]),
            ("08:04:00", j[1], far), ("08:05:00", j[3], far),
            ("08:07:00", j[2], j[2])]
    lines = ["Stime,Lng,Lat,ELng,ELat"] + [f"2020-01-20 {t},{o[0]},{o[1]},{d[0]},{d[1]}"
                                            for t, o, d in rows]
    path.write_text("\n".join(lines) + "\n")
    return path


EXPECTED_DROPS = {"outside_time_window": 2, "origin_outside_network": 1,
                  "destination_outside_network": 2, "same_junction": 1}


def test_replayed_run_counts_every_dropped_trip_by_reason(georef_net, tmp_path, capsys):
    net_file, net = georef_net
    trips = _trips_csv(tmp_path / "trips.csv", net)
    out = tmp_path / "runs"
    code = cosim_cli(["run", "--net", str(net_file), "--duration", "600", "--fleet", "2",
                      "--policy", "shortest", "--no-progress", "--out", str(out),
                      "--set", f"demand.trips_csv={trips}", "--set", "demand.start_hour=8",
                      "--set", "background.vehicles_per_hour=0"])
    printed = capsys.readouterr().out
    assert code == 0, printed
    (run_dir,) = out.iterdir()
    s = json.loads((run_dir / "summary.json").read_text())
    assert s["replay"] == {"file": str(trips), "rows_read": 9, "dropped": EXPECTED_DROPS,
                           "requests": 3}
    assert s["requests"] == 3  # all three kept pickups fall inside the run
    assert f"replay: 9 trip records in {trips}, 3 requests kept" in printed
    for line in ("dropped      2  pickup outside the scenario's hours",
                 "dropped      1  pickup > 300 m from a junction",
                 "dropped      2  drop-off > 300 m from a junction",
                 "dropped      1  pickup and drop-off snap to one junction"):
        assert line in printed


def test_demand_cli_replay_prints_every_drop_reason(georef_net, tmp_path, capsys):
    net_file, net = georef_net
    trips = _trips_csv(tmp_path / "trips.csv", net)
    code = demand_cli(["requests", "--net", str(net_file), "--seed", "1", "--replay",
                       str(trips), "--start", "08:00", "--hours", "1",
                       "--out", str(tmp_path / "req.csv"), "--json"])
    fig = json.loads(capsys.readouterr().out)
    assert code == 0
    # a one-hour window keeps the 08:15 pickup that the 10-minute run dropped
    assert fig["rows_read"] == 9 and fig["requests"] == 4
    assert fig["dropped"] == {**EXPECTED_DROPS, "outside_time_window": 1}
    assert fig["requests"] + sum(fig["dropped"].values()) == fig["rows_read"]


# -- scale: more taxis than the network takes at once -------------------------------------------
def test_fleet_larger_than_the_number_of_edges_runs(grid_net, tmp_path):
    """100 taxis on the 80 edges of the 5×5 grid, a request per second from the start: SUMO
    inserts the taxis over several steps. Before: IndexError matching while some taxis were not
    yet inserted, and a summary with millions of negative kilometres."""
    sc = _scenario(grid_net, "fleet.size=100", "duration_s=120",
                   "demand.requests_per_hour=[3600]")
    assert sc.fleet.size > load_network(grid_net).n_edges
    result = run(sc, tmp_path, run_dir=tmp_path / "r")
    s = result.summary
    assert result.status == "complete", s["error"]
    assert s["failed_checks"] == {}
    assert s["last_taxi_inserted_s"] > 1.0  # some taxis did wait for room
    assert s["taxis_never_inserted"] == 0
    assert s["requests"] > 80 and s["picked_up"] > 40
    assert 0 <= s["empty_km"] < 100 * 120 * 14 / 1000  # at most every taxi at the limit


def test_taxis_never_inserted_count_no_distance_and_are_never_matched(grid_net, tmp_path):
    """40 taxis on one 200 m edge for 5 s: most cannot be inserted. Their distance is 0 (not
    SUMO's invalid odometer, about -1.07e9 m), no request is given to one of them, and the
    checks pass. (T_w is raised: T̂ starts pessimistic, before any taxi has been measured.)"""
    net = load_network(grid_net)
    sc = _scenario(grid_net, "fleet.size=40", "duration_s=5", "matching.max_wait_s=3000")
    edge = net.edge("B1C1")
    o, d = net.edge("A0B0"), net.edge("D0E0")
    requests = [Request("r0", 1.0, int(net.edge_from[o]), int(net.edge_to[d]), o, d)]
    ctl = open_run(sc, grid_net, net, DemandInputs(requests, lambda t: None, []),
                   tmp_path / "run", np.random.default_rng(0))
    ctl.add_fleet([edge] * 40)
    while ctl.world.time_s < 5:
        ctl.step()
    snap = ctl.world.taxis()
    waiting = ~snap.in_network
    assert waiting.sum() >= 20
    assert (snap.odometer_m[waiting] == 0).all() and (snap.route_index[waiting] == 0).all()
    assert all(snap.road[k] == "" for k in np.flatnonzero(waiting))
    ctl.finish()
    assert ctl.trips[0].taxi >= 0 and snap.in_network[ctl.trips[0].taxi]
    km = np.array([tx.km_by_occupancy for tx in ctl.taxis])
    assert (km[waiting] == 0).all() and (km >= 0).all() and km.sum() > 0
    assert run_checks(ctl, sc) == {}
    summary = close_run(ctl, tmp_path / "run", "complete", {})
    assert summary["taxis_never_inserted"] == int(waiting.sum())
    assert summary["empty_km"] >= 0 and summary["one_aboard_km"] >= 0


@pytest.mark.parametrize("bad", [-1073741.824, float("nan"), float("inf")])
def test_checks_fail_a_run_with_negative_or_non_finite_distance(grid_net, tmp_path, bad):
    net = load_network(grid_net)
    sc = _scenario(grid_net, "fleet.size=2", "duration_s=3")
    ctl = open_run(sc, grid_net, net, DemandInputs([], lambda t: None, []), tmp_path / "run",
                   np.random.default_rng(0))
    ctl.add_fleet([net.edge("A0B0"), net.edge("B0C0")])
    for _ in range(3):
        ctl.step()
    ctl.finish()
    assert "distance_sign" not in run_checks(ctl, sc)
    ctl.taxis[1].km_by_occupancy[0] = bad
    failed = run_checks(ctl, sc)
    assert failed["distance_sign"].startswith("1 taxis with a negative or non-finite distance, "
                                              "e.g. taxi1")
    close_run(ctl, tmp_path / "run", "check_failed", {})
