"""The demand model on a tiny hand-made network and data set: λ by hand, rescaling, the
sampler, replay, background routes in SUMO, the command line and the error messages."""

from __future__ import annotations

import json
import subprocess

import numpy as np
import pandas as pd
import pyproj
import pytest
import scipy.sparse as sp

from cosim.demand import (
    DemandConfig,
    DemandError,
    DemandModel,
    GridSpec,
    RateTable,
    Scenario,
    TripColumns,
    TripFilters,
    background_trips,
    estimate_demand,
    replay_requests,
    sample_requests,
    write_background_routes,
)
from cosim.demand.__main__ import main as demand_cli
from cosim.demand.rates import SLOTS_CSV
from sumo_net.binaries import sumo_binary, sumo_env
from sumo_net.build import NET_FILE, NET_PROJ, build_network
from sumo_net.network import Network
from tests.conftest import write_dataset, write_provenance

GRID = GridSpec()
A, B, C, D, E, F = (60, 20), (62, 20), (60, 22), (64, 20), (65, 20), (40, 40)
IDS = ["a0", "a1", "b", "c", "e"]


def _at(cell, east_m=0.0, north_m=0.0):
    """lon/lat of a point ``east_m``/``north_m`` grid metres from a cell's centre."""
    lon, lat = GRID.centre_of(*cell)
    return (float(lon + east_m / GRID.size_m * GRID.delta_lon),
            float(lat + north_m / GRID.size_m * GRID.delta_lat))


# a0, a1 in cell A (200 m apart), b in B, c in C, e in E, 280 m east of empty cell D's centre
POINTS = [_at(A, -100), _at(A, 100), _at(B), _at(C), _at(D, 280)]


def tiny_network() -> Network:
    lon, lat = np.array(POINTS).T
    x, y = pyproj.Proj(NET_PROJ)(lon, lat)
    xy = np.column_stack([x, y])
    pairs = [(0, 1), (1, 2), (2, 4), (0, 3)]
    frm = np.array([p for a, b in pairs for p in (a, b)])
    to = np.array([p for a, b in pairs for p in (b, a)])
    none = np.zeros(0, dtype=int)
    return Network(
        junction_ids=np.array(IDS, dtype=object), junction_xy=xy,
        edge_ids=np.array([f"e{k}" for k in range(len(frm))], dtype=object),
        edge_from=frm, edge_to=to, edge_length_m=np.linalg.norm(xy[frm] - xy[to], axis=1),
        edge_speed_mps=np.full(len(frm), 13.9), edge_lanes=np.ones(len(frm), dtype=int),
        conn_from=none, conn_to=none, conn_length_m=np.zeros(0), proj_params=NET_PROJ,
        source="tiny")


# (Stime, Etime, origin point, destination point, distance m); off = far away in cell F
OFF = _at(F)
TRIPS = [
    ("08:05:00", "08:20:00", POINTS[0], POINTS[2], 3000),  # kept
    ("08:10:00", "08:25:00", POINTS[2], POINTS[1], 3000),  # kept
    ("08:20:00", "08:30:00", POINTS[0], POINTS[3], 2000),  # kept
    ("08:50:00", "09:05:00", POINTS[1], POINTS[2], 3000),  # kept
    ("08:40:00", "08:50:00", POINTS[0], POINTS[2], 0),  # distance_below_min
    ("08:35:00", "23:35:00", POINTS[0], POINTS[2], 9000),  # duration_above_max
    ("08:12:00", "08:22:00", OFF, POINTS[2], 3000),  # origin_outside_network (profile: yes)
    ("08:55:00", "08:56:00", POINTS[0], POINTS[2], 5000),  # speed_above_max
    ("08:30:00", "08:35:00", POINTS[0], _at(A, -80), 500),  # same_junction (profile: yes)
    ("07:30:00", "07:50:00", POINTS[1], POINTS[3], 2500),  # kept, another hour
]
# 08:00 hour's 15-min bins of the profile trips (the first four, the 7th and the 9th): 3, 1, 1, 1
OD_ROWS = [  # (origin cell, destination cell, trips)
    (A, B, 10), (B, A, 4), (A, C, 6), (D, B, 2),  # D has no junction: its centre snaps to e
    (E, D, 3),  # e -> e: same junction
    (F, A, 5), (A, F, 7),  # off the network
    (A, A, 1),  # a0/a1 x a0/a1: half of it a junction to itself
]


def write_demand_data(directory, trips=TRIPS, od_rows=OD_ROWS, trips_text=None):
    directory.mkdir(parents=True, exist_ok=True)
    if trips_text is None:
        rows = ["orderid,VehicleNum,Stime,Lng,Lat,isd,Etime,ELng,ELat,distance"]
        for k, (s, e, o, d, dist) in enumerate(trips):
            rows.append(f"{k},1,2020-01-20 {s},{o[0]:.7f},{o[1]:.7f},0,2020-01-20 {e},"
                        f"{d[0]:.7f},{d[1]:.7f},{dist}")
        trips_text = "\n".join(rows) + "\n"
    (directory / "taxi-price.csv").write_text(trips_text)
    od = ["SLONCOL,SLATCOL,ELONCOL,ELATCOL,VehicleNum"]
    od += [f"{o[0]},{o[1]},{d[0]},{d[1]},{n}" for o, d, n in od_rows]
    (directory / "taxi_od_grid.csv").write_text("\n".join(od) + "\n")
    write_provenance(directory, ["taxi-price.csv", "taxi_od_grid.csv"])
    return directory


SCENARIO = Scenario(hourly_requests=(360.0,), start_time_s=8 * 3600.0, slot_length_s=900.0)


@pytest.fixture
def net() -> Network:
    return tiny_network()


@pytest.fixture
def model(net, tmp_path) -> DemandModel:
    return estimate_demand(net, write_demand_data(tmp_path / "data"), DemandConfig())


def test_lambda_by_hand(model):
    rates = model.rates(SCENARIO)
    # spatial pattern: trips per junction pair, 22.5 in all (38 less 12 off, 3.5 same junction)
    pattern = np.zeros((5, 5))
    pattern[0, 2] = pattern[1, 2] = 5  # A -> B: 10 over a0, a1
    pattern[2, 0] = pattern[2, 1] = 2  # B -> A: 4
    pattern[0, 3] = pattern[1, 3] = 3  # A -> C: 6
    pattern[4, 2] = 2  # D -> B: D's centre is 280 m from e
    pattern[0, 1] = pattern[1, 0] = 0.25  # A -> A: a0->a1, a1->a0 (a0->a0, a1->a1 dropped)
    assert pattern.sum() == 22.5
    # time profile 3, 1, 1, 1 of 6 trips; 360 requests in the hour
    slot_rate = 360 * np.array([3, 1, 1, 1]) / 6 / 900
    assert rates.n_slots == 4 and rates.slot_length_s == 900
    for t in range(4):
        m = rates.matrix(t)
        assert isinstance(m, sp.csr_matrix) and m.shape == (5, 5)
        np.testing.assert_allclose(m.toarray(), slot_rate[t] * pattern / 22.5, rtol=1e-12)
    grid = model.provenance["od_grid"]
    assert grid["grid_trips"] == 38
    assert grid["grid_trips_dropped"] == {"origin_cell_off_network": 5,
                                          "destination_cell_off_network": 7,
                                          "same_junction": 3.5}
    assert grid["od_pairs"] == 9


def test_filter_report_counts_each_reason(model):
    report = model.provenance["trip_records"]
    assert report["trips_read"] == 10
    assert report["trips_dropped"] == {
        "distance_below_min": 1, "distance_above_max": 0, "duration_below_min": 0,
        "duration_above_max": 1, "speed_below_min": 0, "speed_above_max": 1,
        "origin_outside_network": 1, "destination_outside_network": 0, "same_junction": 1}
    assert report["profile_trips"] == 7 and report["trips_kept"] == 5
    assert model.provenance["filters"] == {
        "min_distance_m": 200.0, "max_distance_m": 100000.0, "min_duration_s": 60.0,
        "max_duration_s": 10800.0, "min_speed_mps": 1.0, "max_speed_mps": 120 / 3.6,
        "max_snap_m": 300.0}
    assert [f["file"] for f in model.provenance["files"]] == ["taxi-price.csv", "taxi_od_grid.csv"]


def test_a_tighter_snap_distance_drops_the_empty_cell(net, tmp_path):
    data = write_demand_data(tmp_path / "data")
    model = estimate_demand(net, data, DemandConfig(filters=TripFilters(max_snap_m=250)))
    dropped = model.provenance["od_grid"]["grid_trips_dropped"]
    # D (centre 280 m from e) is now off the network: D -> B counts as an off-network origin and
    # E -> D as an off-network destination
    assert dropped["origin_cell_off_network"] == 5 + 2
    assert dropped["destination_cell_off_network"] == 7 + 3
    assert model.share[4].nnz == 0


def test_rescaling_meets_the_schedule_and_slot_lookup(model):
    for slot_s in (900.0, 3600.0):
        rates = model.rates(Scenario((400.0, 800.0), 7 * 3600.0, slot_s))
        np.testing.assert_allclose(rates.requests_per_hour(), [400, 800], rtol=1e-3)
        assert rates.n_slots == 2 * 3600 / slot_s
    rates = model.rates(Scenario((400.0, 800.0), 7 * 3600.0))
    # 07:00 hour: its one trip starts at 07:30, so all 400 requests fall in slot 2
    np.testing.assert_allclose(rates.slot_rate_per_s[:4] * 900, [0, 0, 400, 0])
    assert rates.slot_of(0) == 0 and rates.slot_of(899.9) == 0 and rates.slot_of(900) == 1
    assert rates.slot_of(7199) == 7
    with pytest.raises(DemandError, match=r"time_s = 7200 is outside .* 0 ≤ time_s < 7200"):
        rates.slot_of(7200)
    with pytest.raises(DemandError, match=r"no trip record starts between 09:00 and 10:00, so "
                                          r"hour 2 of the schedule \(400 requests\) cannot"):
        model.rates(Scenario((400.0, 800.0, 400.0), 7 * 3600.0))


def test_rate_table_round_trips_through_its_files(model, net, tmp_path):
    rates = model.rates(SCENARIO)
    rates.write(tmp_path / "rates")
    back = RateTable.read(tmp_path / "rates", net)
    for t in range(rates.n_slots):
        np.testing.assert_allclose(back.matrix(t).toarray(), rates.matrix(t).toarray(), rtol=1e-8)
    assert back.start_time_s == 8 * 3600 and back.slot_length_s == 900
    meta = json.loads((tmp_path / "rates" / "rates.json").read_text())
    assert meta["scenario"]["hourly_requests"] == [360.0]
    assert meta["trip_records"]["trips_kept"] == 5


def test_sampler_counts_agree_with_lambda(model):
    rates = model.rates(SCENARIO)
    seeds = range(200)
    expected = np.stack([rates.matrix(t).toarray() * rates.slot_length_s
                         for t in range(rates.n_slots)]) * len(seeds)
    counts = np.zeros_like(expected)
    shares = total = 0
    for seed in seeds:
        s = sample_requests(rates, np.random.default_rng(seed), share_probability=0.3)
        assert np.all(np.diff(s.time_s) >= 0) and np.all(s.origin != s.destination)
        slot = (s.time_s // rates.slot_length_s).astype(int)
        np.add.at(counts, (slot, s.origin, s.destination), 1)
        shares += s.shares.sum()
        total += len(s)
    # Each cell's count over the seeds is Poisson with mean mu (sum of independent Poissons),
    # so |count - mu| <= 4 sqrt(mu) fails with probability < 1e-4 per cell at random seeds; the
    # seeds are fixed, so the test is deterministic. Cells with mu = 0 must stay empty.
    assert np.all(np.abs(counts - expected) <= 4 * np.sqrt(expected))
    assert counts[expected == 0].sum() == 0
    assert expected.sum() == pytest.approx(200 * 360)
    # shares ~ Binomial(total, 0.3): 4 standard deviations
    assert abs(shares - 0.3 * total) <= 4 * np.sqrt(total * 0.3 * 0.7)


def test_same_seed_same_stream_byte_for_byte(model, tmp_path):
    rates = model.rates(SCENARIO)
    a, b, c = (sample_requests(rates, np.random.default_rng(s), 0.5) for s in (7, 7, 8))
    a.to_csv(tmp_path / "a.csv")
    b.to_csv(tmp_path / "b.csv")
    c.to_csv(tmp_path / "c.csv")
    assert (tmp_path / "a.csv").read_bytes() == (tmp_path / "b.csv").read_bytes()
    assert (tmp_path / "a.csv").read_bytes() != (tmp_path / "c.csv").read_bytes()
    for name in ("time_s", "origin", "destination", "shares"):
        assert getattr(a, name).tobytes() == getattr(b, name).tobytes()
    assert list(pd.read_csv(tmp_path / "a.csv").columns) == ["time_s", "origin", "destination",
                                                            "shares"]


def test_replay_snaps_and_windows_a_user_csv(net, tmp_path):
    path = tmp_path / "mine.csv"
    rows = ["when,plon,plat,dlon,dlat",
            f"2021-03-01 08:10:00,{POINTS[0][0]},{POINTS[0][1]},{POINTS[2][0]},{POINTS[2][1]}",
            f"2021-03-01 08:05:30,{POINTS[3][0]},{POINTS[3][1]},{POINTS[1][0]},{POINTS[1][1]}",
            f"2021-03-01 10:00:00,{POINTS[0][0]},{POINTS[0][1]},{POINTS[2][0]},{POINTS[2][1]}",
            f"2021-03-01 08:20:00,{OFF[0]},{OFF[1]},{POINTS[2][0]},{POINTS[2][1]}"]
    path.write_text("\n".join(rows) + "\n")
    columns = TripColumns(time="when", origin_lon="plon", origin_lat="plat",
                          destination_lon="dlon", destination_lat="dlat")
    stream, report = replay_requests(path, net, np.random.default_rng(0), scenario=SCENARIO,
                                     columns=columns)
    assert list(stream.time_s) == [330.0, 600.0]
    assert [IDS[i] for i in stream.origin] == ["c", "a0"]
    assert [IDS[j] for j in stream.destination] == ["a1", "b"]
    assert report["dropped"]["outside_time_window"] == 1
    assert report["dropped"]["origin_outside_network"] == 1
    assert report["requests"] == 2


def test_background_routes_load_in_sumo(tmp_path):
    sumo_net_dir = tmp_path / "net"
    net = build_network(write_dataset(tmp_path / "netdata"), sumo_net_dir)
    n = net.n_junctions
    share = sp.csr_matrix(np.ones((n, n)) - np.eye(n)) / (n * (n - 1))
    model = DemandModel(net.junction_ids, share, np.arange(0, 86400, 600.0))
    scenario = Scenario((0.0,), start_time_s=8 * 3600.0)
    rates = model.background_rates(scenario, vehicles_per_hour=360)
    np.testing.assert_allclose(rates.requests_per_hour(), [360])
    # every trip leaves its origin junction and enters its destination junction
    trips = background_trips(rates, net, np.random.default_rng(5))
    stream = sample_requests(rates, np.random.default_rng(5))
    edge = net.edge_index
    assert [net.edge_from[edge[e]] for e in trips.from_edge] == list(stream.origin)
    assert [net.edge_to[edge[e]] for e in trips.to_edge] == list(stream.destination)
    assert trips.depart_s.is_monotonic_increasing
    files = write_background_routes(rates, net, sumo_net_dir / NET_FILE,
                                    tmp_path / "bg" / "bg.rou.xml", np.random.default_rng(5))
    assert files.n_vehicles == len(trips) > 0
    assert files.trips_file.name == "bg.trips.xml"
    text = files.routes_file.read_text()
    assert 'vClass="passenger"' in text and text.count("<vehicle ") == len(trips)
    proc = subprocess.run([sumo_binary("sumo"), "-n", str(sumo_net_dir / NET_FILE),
                           "-r", str(files.routes_file), "--end", "300", "--no-step-log", "true"],
                          capture_output=True, text=True, env=sumo_env(), timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "Error" not in proc.stderr


def test_cli_build_json(net, tmp_path, capsys):
    data = write_demand_data(tmp_path / "data")
    net.write_tables(tmp_path / "net")
    rc = demand_cli(["build", "--json", "--data-dir", str(data), "--net", str(tmp_path / "net"),
                     "--out", str(tmp_path / "out"), "--start", "08:00",
                     "--requests-per-hour", "360"])
    assert rc == 0
    fig = json.loads(capsys.readouterr().out)
    assert fig["trips_read"] == 10 and fig["trips_kept"] == 5 and fig["od_pairs"] == 9
    assert fig["requests_per_hour"] == pytest.approx([360])
    assert (tmp_path / "out" / SLOTS_CSV).is_file()
    rc = demand_cli(["build", "--data-dir", str(data), "--net", str(tmp_path / "net"),
                     "--out", str(tmp_path / "out"), "--start", "08:00",
                     "--requests-per-hour", "360", "--max-duration-s", "36000"])
    text = capsys.readouterr().out
    assert rc == 0 and "duration > 10 h" in text and "requests per hour  360.0" in text


def test_build_reports_trip_lengths_by_hand(net, tmp_path, capsys):
    """Kept records a0→b, b→a1, a0→c, a1→b, a1→c on the path a0–a1–b(–e), a0–c: their
    shortest distances by hand from the edge lengths, metered (3 + 3 + 2 + 3 + 2.5) / 5 km;
    the model's mean weighted by its OD share."""
    from scipy.sparse.csgraph import dijkstra

    data = write_demand_data(tmp_path / "data")
    net.write_tables(tmp_path / "net")
    assert demand_cli(["build", "--json", "--data-dir", str(data), "--net", str(tmp_path / "net"),
                       "--out", str(tmp_path / "out"), "--start", "08:00",
                       "--requests-per-hour", "360"]) == 0
    got = json.loads(capsys.readouterr().out)["trip_lengths"]
    length = {(int(a), int(b)): float(m) for a, b, m in
              zip(net.edge_from, net.edge_to, net.edge_length_m, strict=True)}
    l01, l12, l03 = length[0, 1], length[1, 2], length[0, 3]
    by_hand = [l01 + l12, l12, l03, l12, l01 + l03]
    assert got["records"] == 5
    assert got["records_mean_km"] == pytest.approx(np.mean(by_hand) / 1000.0)
    assert got["records_median_km"] == pytest.approx(np.median(by_hand) / 1000.0)
    assert got["records_metered_mean_km"] == pytest.approx(2.7)
    share = RateTable.read(tmp_path / "out", net).share.tocoo()
    d = dijkstra(net.junction_graph, directed=True)[share.row, share.col]
    assert got["model_mean_km"] == pytest.approx(np.sum(share.data * d) / share.data.sum() / 1000)


def test_without_short_rides_keeps_the_long_pairs_and_every_slot_total(net):
    """Pairs a0→a1 (one edge), a0→b (two edges) and a1→b (one edge) with shares ½, ¼, ¼: a
    minimum ride between the one- and two-edge distances keeps a0→b alone, with share 1, the
    slot rates unchanged and its distance as the mean ride."""
    from cosim.demand import without_short_rides

    length = {(int(a), int(b)): float(m) for a, b, m in
              zip(net.edge_from, net.edge_to, net.edge_length_m, strict=True)}
    l01, l12 = length[0, 1], length[1, 2]
    share = sp.csr_matrix(([0.5, 0.25, 0.25], ([0, 0, 1], [1, 2, 2])), shape=(5, 5))
    rates = RateTable(net.junction_ids, share, np.array([0.1, 0.3]), 900.0)
    long = without_short_rides(rates, net, max(l01, l12) + 1.0)
    assert long.share.toarray()[0, 2] == pytest.approx(1.0) and long.share.nnz == 1
    np.testing.assert_array_equal(long.slot_rate_per_s, rates.slot_rate_per_s)
    assert long.provenance["kept_share"] == pytest.approx(0.25)
    assert long.provenance["mean_ride_km"] == pytest.approx((l01 + l12) / 1000.0)
    assert without_short_rides(rates, net, 0.0).share.nnz == 3
    with pytest.raises(DemandError, match=r"demand\.min_ride_m = .* leaves no OD pair"):
        without_short_rides(rates, net, l01 + l12 + 1.0)


def test_min_ride_m_is_checked_and_left_out_of_default_run_ids():
    from cosim.scenario import ScenarioError, load_scenario

    base = load_scenario(None, ["policy=shortest"])
    assert load_scenario(None, ["policy=shortest", "demand.min_ride_m=0"]).run_id() == \
        base.run_id()
    assert load_scenario(None, ["policy=shortest", "demand.min_ride_m=3000"]).run_id() != \
        base.run_id()
    with pytest.raises(ScenarioError, match=r"demand\.min_ride_m = -1\.0: expected a distance"):
        load_scenario(None, ["demand.min_ride_m=-1"])
    with pytest.raises(ScenarioError, match=r"demand\.min_ride_m = 3000\.0: expected 0 unless"):
        load_scenario(None, ["demand.min_ride_m=3000", "demand.synthetic_uniform=true",
                             "background.vehicles_per_hour=0"])


# -- bad input ----------------------------------------------------------------------------------

def test_missing_column(net, tmp_path):
    text = "orderid,Stime,Lng,Lat,ELng,ELat,distance\n1,2020-01-20 08:00:00,114,22.5,114,22.5,1\n"
    data = write_demand_data(tmp_path / "data", trips_text=text)
    with pytest.raises(DemandError, match=r"taxi-price\.csv has no column 'Etime'; expected "
                                          r"columns Stime, Etime, Lng"):
        estimate_demand(net, data)


def test_unparseable_times(net, tmp_path):
    trips = list(TRIPS)
    data = write_demand_data(tmp_path / "data", trips=trips)
    text = (data / "taxi-price.csv").read_text().replace("2020-01-20 08:10:00", "yesterday")
    data = write_demand_data(tmp_path / "data", trips_text=text)
    with pytest.raises(DemandError, match=r"taxi-price\.csv column 'Stime', data row 2: "
                                          r"'yesterday' is not a date-time \(expected e\.g\."):
        estimate_demand(net, data)


def test_every_trip_outside_the_network(net, tmp_path):
    far = [("08:05:00", "08:20:00", OFF, _at(F, 2000), 3000)] * 3
    data = write_demand_data(tmp_path / "data", trips=far)
    with pytest.raises(DemandError, match=r"all 3 trips .* outside the network \(farther than "
                                          r"max_snap_m = 300 m from a junction of tiny\)"):
        estimate_demand(net, data)


def test_negative_rate(model, net, tmp_path):
    rates = model.rates(SCENARIO)
    rates.write(tmp_path / "rates")
    slots = pd.read_csv(tmp_path / "rates" / SLOTS_CSV)
    slots.loc[2, "rate_per_s"] = -0.5
    slots.to_csv(tmp_path / "rates" / SLOTS_CSV, index=False)
    with pytest.raises(DemandError, match=r"slots\.csv slot 2: rate_per_s = -0\.5; rates must "
                                          r"be ≥ 0"):
        RateTable.read(tmp_path / "rates", net)
    with pytest.raises(DemandError, match=r"slot_rate_per_s\[1\] = -1; rates are requests per "
                                          r"second, finite and ≥ 0"):
        RateTable(rates.junction_ids, rates.share, [0.1, -1.0], 900.0)


def test_empty_schedule():
    with pytest.raises(DemandError, match=r"hourly_requests is empty; expected at least one hour"):
        Scenario(hourly_requests=())


def test_other_bad_settings():
    with pytest.raises(DemandError, match=r"hourly_requests\[1\] = -5; requests per hour must"):
        Scenario((400, -5))
    with pytest.raises(DemandError, match=r"slot_length_s = 1000; expected a divisor of 3600"):
        Scenario(slot_length_s=1000)
    with pytest.raises(DemandError, match=r"min_speed_mps = 40 must be smaller than "
                                          r"max_speed_mps = 33\.3"):
        TripFilters(min_speed_mps=40)


def test_cli_builds_the_network_first_when_missing(tmp_path, monkeypatch, capsys):
    import cosim.demand.__main__ as cli
    from tests.conftest import TINY_NODES

    # the tiny SUMO data set's nodes 1 and 3 (opposite corners of its square) as lon/lat
    lon, lat = pyproj.Transformer.from_crs("EPSG:4526", "EPSG:4326", always_xy=True).transform(
        TINY_NODES[:5, 1], TINY_NODES[:5, 0])
    n1, n3 = (lon[0], lat[0]), (lon[2], lat[2])
    (c1, r1), (c3, r3) = (tuple(int(v) for v in GRID.cell_of(*p)) for p in (n1, n3))
    data = write_dataset(tmp_path / "data")
    write_demand_data(data, trips=[("08:05:00", "08:10:00", n1, n3, 400)],
                      od_rows=[((c1, r1), (c3, r3), 4)])
    write_provenance(data, ["NODES.mat", "LINKS.mat", "taxi-price.csv", "taxi_od_grid.csv"])
    build_dir = tmp_path / "build" / "shenzhen"
    monkeypatch.setattr(cli, "DEFAULT_BUILD_DIR", build_dir)
    rc = cli.main(["build", "--json", "--data-dir", str(data), "--out", str(tmp_path / "out"),
                   "--start", "08:00", "--requests-per-hour", "60"])
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    assert "building the network" in captured.err and (build_dir / NET_FILE).is_file()
    fig = json.loads(captured.out)
    assert fig["trips_kept"] == 1 and fig["requests_per_hour"] == pytest.approx([60])
    rc = cli.main(["requests", "--seed", "3", "--net", str(build_dir), "--rates",
                   str(tmp_path / "out"), "--out", str(tmp_path / "req.csv")])
    assert rc == 0
    assert list(pd.read_csv(tmp_path / "req.csv").columns) == ["time_s", "origin", "destination",
                                                              "shares"]
