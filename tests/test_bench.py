"""`cosim bench`: both arms on the same world, the pairs' medians and spread, the scale
points and tables; the commands run on a small case (no timed tests)."""

from __future__ import annotations

import json

import pytest

from cosim.experiments import bench as bench_mod
from cosim.experiments.bench import (
    SCALE_POINTS,
    bench_table,
    scale_points,
    scale_scenario,
    scale_table,
    summarise_pairs,
)
from cosim.scenario import load_scenario


def test_scale_points_are_the_issue_s_fleets_and_demands():
    assert SCALE_POINTS == ((100, 800.0), (300, 2400.0), (1000, 8000.0))
    assert scale_points([100, 300, 1000]) == SCALE_POINTS
    assert scale_points([3000]) == ((3000, 24000.0),)


def test_scale_scenario_sets_fleet_and_a_constant_demand_only():
    base = load_scenario(None, ["duration_s=1800"])
    s = scale_scenario(base, 300, 2400.0)
    assert s.fleet.size == 300 and s.demand.requests_per_hour == (2400.0,)
    assert s.duration_s == 1800 and s.fleet.capacity == base.fleet.capacity
    assert s.run_id() != base.run_id()


def _row(fleet, per_hour, requests, ms_per_request):
    return {"fleet": fleet, "requests_per_hour": [per_hour], "requests": requests,
            "loop_wall_s": 10.0, "sumo_step_wall_s": 6.0, "controller_wall_s": 4.0,
            "controller_ms_per_request": ms_per_request, "plan_ms_p50": None,
            "plan_ms_p95": 3.25, "peak_mb": 512.4, "answer_rate_pct": 88.0}


def test_scale_table_has_a_row_per_point_and_the_growth_ratio():
    text = scale_table([_row(100, 800.0, 400, 10.0), _row(1000, 8000.0, 4000, 13.0)])
    lines = text.splitlines()
    assert lines[0].split()[:2] == ["fleet", "req/h"]
    assert lines[1].split()[:3] == ["100", "800", "400"]
    assert lines[2].split()[:3] == ["1000", "8000", "4000"]
    assert "-" in lines[1].split()  # no planner p50: a dash, not "None"
    assert lines[-1].endswith("1.30x")


def _arm(loop_wall, loop_cpu, step_wall, step_cpu, steps=100):
    return {"setup_wall_s": 2.0, "setup_cpu_s": 1.0, "loop_wall_s": loop_wall,
            "loop_cpu_s": loop_cpu, "sumo_step_wall_s": step_wall, "sumo_step_cpu_s": step_cpu,
            "steps": steps, "total_wall_s": loop_wall + 3.0, "total_cpu_s": loop_cpu + 2.0,
            "peak_mb": 100.0}


def test_the_ratios_are_medians_of_pairwise_ratios_with_their_spread():
    sc = load_scenario(None, ["duration_s=600"])
    pairs = [(_arm(10.0, 8.0, 9.0, 7.0), {**_arm(12.0, 10.0, 9.5, 7.5), "summary": {"plans": 3}}),
             (_arm(20.0, 16.0, 18.0, 14.0), {**_arm(30.0, 20.0, 19.0, 15.0),
                                             "summary": {"plans": 4}}),
             (_arm(10.0, 8.0, 9.0, 7.0), {**_arm(13.0, 9.6, 9.0, 7.0), "summary": {"plans": 5}})]
    r = summarise_pairs(sc, pairs)
    # pairwise loop ratios 1.2, 1.5, 1.3: their median, not a ratio of medians
    assert r["loop_wall_ratio"] == pytest.approx(1.3)
    assert (r["loop_wall_ratio_min"], r["loop_wall_ratio_max"]) == pytest.approx((1.2, 1.5))
    assert r["loop_cpu_ratio"] == pytest.approx(1.25)  # 1.25, 1.25, 1.2
    assert r["bare_loop_wall_s"] == 10.0 and r["controlled_loop_wall_s"] == 13.0
    # the controller: the controlled loop less SUMO's steps, CPU per step
    assert r["controlled_controller_cpu_s"] == pytest.approx(2.6)  # 2.5, 5.0, 2.6
    assert r["controlled_controller_cpu_ms_per_step"] == pytest.approx(26.0)
    assert r["controller_share_of_bare_loop"] == pytest.approx(0.4)  # 0.25, 0.55, 0.4
    assert r["pairs"] == 3 and r["plans"] == 5 and len(r["pair_figures"]) == 3
    table = bench_table(r)
    assert "3 pair(s)" in table.splitlines()[0]
    assert "loop wall s" in table and "1.300 (1.200–1.500)" in table


def _small(world, *more):
    """A 90-s run on the 5×5 grid: three taxis, uniform demand, no background."""
    return ["--world", world, "--policy", "proposed", "--duration", "90", "--fleet", "3",
            "--set", "demand.synthetic_uniform=true", "--set", "background.vehicles_per_hour=0",
            "--set", "demand.requests_per_hour=[300]", *more]


@pytest.mark.parametrize("world", ["sumo", "sumo-meso"])
def test_both_arms_start_the_same_world_with_the_same_command_line(grid_net, tmp_path,
                                                                   monkeypatch, world):
    """The meso bench once stepped micro SUMO bare against a meso run: both arms now start
    the scenario's world class with one command line (up to the arm's own folder)."""
    from cosim.world import SumoWorld

    started = []
    init = SumoWorld.__init__

    def record(self, command, edge_ids, gui=False):
        started.append((type(self).__name__, list(command)))
        init(self, command, edge_ids, gui)

    monkeypatch.setattr(SumoWorld, "__init__", record)
    sc = load_scenario(None, [f"net={grid_net}", f"world={world}", "duration_s=60",
                              "fleet.size=3", "demand.synthetic_uniform=true",
                              "background.vehicles_per_hour=0", "policy=shortest"])
    bare = bench_mod._bare(sc, str(tmp_path / "bare"))
    ctrl = bench_mod._controlled(sc, str(tmp_path / "ctrl"))
    (b_cls, b_cmd), (c_cls, c_cmd) = started
    expected = "SumoMesoWorld" if world == "sumo-meso" else "SumoWorld"
    assert b_cls == c_cls == bare["world_class"] == expected
    assert ("--mesosim" in b_cmd) == (world == "sumo-meso")
    assert [a.replace(str(tmp_path / "bare"), "RUN") for a in b_cmd] == \
        [a.replace(str(tmp_path / "ctrl" / "run"), "RUN") for a in c_cmd]
    # the same steps, each arm's phases timed
    assert bare["steps"] == ctrl["steps"] == 60
    for arm in (bare, ctrl):
        assert arm["loop_wall_s"] >= arm["sumo_step_wall_s"] > 0
        assert arm["total_wall_s"] > arm["setup_wall_s"] > 0 and arm["loop_cpu_s"] > 0
    assert ctrl["summary"]["status"] == "complete"


def test_bench_pairs_and_scale_commands_run_on_a_small_case(grid_net, tmp_path, capsys):
    from cosim.__main__ import main

    base = ["--net", str(grid_net), "--out", str(tmp_path)]
    assert main(["bench", *base, *_small("sumo-meso"), "--repeat", "2", "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["world"] == "sumo-meso" and r["pairs"] == 2 and r["status"] == "complete"
    assert {p["bare"]["world_class"] for p in r["pair_figures"]} == {"SumoMesoWorld"}
    assert r["loop_wall_ratio_min"] <= r["loop_wall_ratio"] <= r["loop_wall_ratio_max"]
    assert main(["bench", *base, *_small("sumo"), "--scale", "--scale-fleets", "2,4",
                 "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert [(row["fleet"], row["requests_per_hour"]) for row in rows] == [(2, [16.0]),
                                                                          (4, [32.0])]
    assert all(row["status"] == "complete" and row["duration_s"] == 90 for row in rows)


# -- the caches behind the speed-ups: same answers as computing afresh ------------------------
def test_shortest_paths_from_the_kept_tables_are_shortest():
    from scipy.sparse.csgraph import dijkstra

    from sumo_net import shortest as routing
    from tests.test_worlds import grid3

    net = grid3()
    graph = routing.RoadGraph(net)
    for a in range(net.n_edges):
        exact = dijkstra(graph._length_graph, indices=a)
        for b in range(net.n_edges):
            path = graph.shortest_path(a, b)
            assert path[0] == a and path[-1] == b
            # a shortest path by length, edge to edge: its arcs sum to the all-pairs distance
            length = sum(graph.arc_length_m[graph._arc(x, y)]
                         for x, y in zip(path, path[1:], strict=False))
            assert length == pytest.approx(exact[b])


def test_travel_time_version_moves_only_when_the_speeds_change():
    import numpy as np

    from cosim.scenario import TravelTimeMode
    from cosim.traveltime import TravelTimes

    s = load_scenario(None, ["travel_time.mode=mfd"]).travel_time
    assert s.mode is TravelTimeMode.MFD
    tt = TravelTimes(s, np.full(4, 100.0), np.full(4, 13.9))
    n, v = np.array([1.0, 0, 0, 2]), np.array([5.0, 0, 0, 6])
    tt.update(0.0, n, v, 1000.0)
    assert tt.version == 1
    before = tt.edge_time_s
    tt.update(10.0, n, v, 1000.0)  # the same accumulation: the same MFD speed, to the bit
    assert tt.version == 1 and np.array_equal(tt.edge_time_s, before)
    tt.update(20.0, n, v, 2000.0)
    assert tt.version == 2 and np.all(tt.edge_time_s > before)


def test_reverse_time_graph_refilled_in_place_is_the_one_built_from_scratch():
    """The transposed time graph reuses its layout across T̂ updates; arcs, order and weights
    must be exactly those of building it anew (Dijkstra's ties follow the storage order)."""
    import numpy as np

    from sumo_net import shortest as routing
    from tests.test_worlds import grid3

    net = grid3()
    graph = routing.RoadGraph(net)
    rng = np.random.default_rng(7)
    for _ in range(3):
        t = rng.uniform(0.0, 30.0, net.n_edges)
        t[0] = 0.0  # a free edge: the arc weight is floored, never an explicit zero
        got = graph.reverse_time_graph(t)
        arc_s = t[net.conn_to] + net.conn_length_m / np.maximum(net.edge_speed_mps[net.conn_to], 1.0)
        want = graph._graph(arc_s).T.tocsr()
        assert np.array_equal(got.indptr, want.indptr)
        assert np.array_equal(got.indices, want.indices)
        assert np.array_equal(got.data, want.data)


def test_fastest_routes_prefetched_in_one_batch_are_those_computed_one_by_one():
    """The matcher's ETAs: Dijkstra trees computed for many pickups in one call are, to the
    bit, the trees of one call per pickup (so are the ETAs and routes drawn from them)."""
    import numpy as np

    from cosim.eta import PickupRoutes, TimesTo
    from cosim.scenario import TravelTimeMode
    from cosim.traveltime import TravelTimes
    from sumo_net.shortest import RoadGraph
    from tests.test_worlds import grid3

    net = grid3()
    graph = RoadGraph(net)
    tt = TravelTimes(load_scenario(None, []).travel_time, net.edge_length_m, net.edge_speed_mps)
    assert tt.settings.mode is TravelTimeMode.MEASURED
    rng = np.random.default_rng(3)
    tt.update(0.0, rng.integers(0, 4, net.n_edges).astype(float),
              rng.uniform(2.0, 14.0, net.n_edges), 30.0)
    routes = PickupRoutes(graph, tt)
    targets = [5, 0, 5, 11, net.n_edges - 1]
    routes.prefetch(targets)
    for e in targets:
        got, want = routes.times_to(e), TimesTo.compute(graph, routes._rev_time, e)
        assert np.array_equal(got.to_end_s, want.to_end_s)
        assert np.array_equal(got.next_edge, want.next_edge)
        assert (got.cycle_s, got.cycle_via) == (want.cycle_s, want.cycle_via)
        assert got.path_from(3) == want.path_from(3)


def test_the_phase_clock_books_each_lap_to_its_phase(monkeypatch):
    from cosim import state

    ticks = iter([1.0, 1.5, 4.0, 4.25, 10.0, 10.5])
    monkeypatch.setattr(state.time, "process_time", lambda: next(ticks))
    clock = state.PhaseClock()
    clock.start()
    clock.lap("observe")
    clock.lap("world")
    clock.start()
    clock.lap("observe")
    clock.lap("world")
    assert clock.cpu_s == {"observe": 0.5 + 5.75, "world": 2.5 + 0.5}


def _stopped_in_set_up(*args):
    from cosim.run import RunInterrupted

    raise RunInterrupted("SIGTERM during set-up")


def test_a_run_stopped_in_its_set_up_comes_back_from_the_pool_worker():
    """RunInterrupted is a BaseException: raised in a Pool worker it killed the worker and
    left ``apply`` waiting for ever; through in_pool_worker it is an error the caller sees."""
    import multiprocessing

    from cosim.experiments.bench import in_pool_worker

    with multiprocessing.get_context("fork").Pool(1) as pool:
        job = pool.apply_async(in_pool_worker, (_stopped_in_set_up, "scenario", "/tmp"))
        with pytest.raises(RuntimeError, match="stopped during its set-up"):
            job.get(timeout=60)
