"""The 24-hour day: its profile from the records' pickups (hand-computed and against the demand
model's own slot rates), a slice's overrides, the committed scenario, and the benchmark on a
small case."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest
import scipy.sparse as sp

from cosim.demand import DemandModel
from cosim.demand import Scenario as DemandScenario
from cosim.experiments.day import DAY_SCENARIO, bench_day, bench_table, day_profile, default_profile
from cosim.scenario import load_scenario

H = 3600.0


def test_profile_by_hand():
    # records: 2 at 00 h, 1 at 05 h, 2 at 06 h, 3 at 07 h, 4 at 23 h (05–08 h: 6 records)
    hours = [0, 0, 5, 6, 6, 7, 7, 7, 23, 23, 23, 23]
    p = day_profile(np.array(hours) * H + 120.0, requests_in_window=600.0, window_veh_h=1500.0)
    expect_req = np.zeros(24)
    expect_req[[0, 5, 6, 7, 23]] = [200.0, 100.0, 200.0, 300.0, 400.0]  # 600 / 6 a record
    np.testing.assert_allclose(p.requests_per_hour, expect_req)
    expect_bg = np.zeros(24)  # 1,500 / (6 / 3) = 750 veh/h a record
    expect_bg[[0, 5, 6, 7, 23]] = [1500.0, 750.0, 1500.0, 2250.0, 3000.0]
    np.testing.assert_allclose(p.background_veh_h, expect_bg)
    assert p.records.tolist() == [Counter(hours)[h] for h in range(24)]


def test_profile_follows_the_records_hourly_counts_and_keeps_the_window():
    rng = np.random.default_rng(3)
    pickup = rng.uniform(0, 24 * H, 5000)
    p = day_profile(pickup, requests_in_window=1600.0, window_veh_h=1500.0)
    counts = Counter(int(t // H) for t in pickup)  # counted independently, one record at a time
    c = np.array([counts[h] for h in range(24)], dtype=float)
    np.testing.assert_allclose(p.requests_per_hour, 1600.0 * c / c[5:8].sum())
    assert p.requests_per_hour[5:8].sum() == pytest.approx(1600.0)
    assert p.requests_per_hour.sum() == pytest.approx(1600.0 * len(pickup) / c[5:8].sum())
    assert p.background_veh_h[5:8].mean() == pytest.approx(1500.0)


def test_profile_without_records_in_the_window_is_refused():
    with pytest.raises(ValueError, match="05:00"):
        day_profile(np.array([1.0, 10 * H]), 1600.0, 1500.0)


def _model(pickup_s: np.ndarray) -> DemandModel:
    share = sp.csr_matrix(np.array([[0.0, 0.7], [0.3, 0.0]]))
    return DemandModel(np.array(["a", "b"]), share, pickup_s)


def test_day_slot_rates_are_the_calibrated_run_s_at_05_to_08_and_a_slice_s_everywhere():
    """The background of the day (its mean volume) gives each 15-min slot of 05–08 h the rate
    the default 05–08 h scenario gives it at 1,500 veh/h; a slice's gives the day's slots."""
    rng = np.random.default_rng(5)
    pickup = rng.uniform(0, 24 * H, 4000)
    model = _model(pickup)
    p = day_profile(pickup, 1600.0, 1500.0)
    day = DemandScenario(tuple(p.requests_per_hour), start_time_s=0.0, slot_length_s=900.0)
    day_bg = model.background_rates(day, float(p.background_veh_h.mean())).slot_rate_per_s
    default = DemandScenario((400.0, 800.0, 400.0), start_time_s=5 * H, slot_length_s=900.0)
    calibrated = model.background_rates(default, 1500.0).slot_rate_per_s
    np.testing.assert_allclose(day_bg[20:32], calibrated, rtol=1e-12)
    over = dict(o.split("=", 1) for o in p.slice_overrides(22, 4))  # 22:00 to 02:00
    assert over["demand.start_hour"] == "22" and over["duration_s"] == "14400"
    piece = DemandScenario(tuple(float(x) for x in over["demand.requests_per_hour"]
                                 .strip("[]").split(",")), start_time_s=22 * H,
                           slot_length_s=900.0)
    assert piece.hourly_requests == pytest.approx(p.requests_per_hour[[22, 23, 0, 1]], abs=0.05)
    piece_bg = model.background_rates(piece, float(over["background.vehicles_per_hour"]))
    np.testing.assert_allclose(piece_bg.slot_rate_per_s,
                               np.concatenate([day_bg[88:], day_bg[:8]]), rtol=1e-9)
    # the requests: each hour's total as the profile says, hours 05–08 the window's 1,600
    per_hour = model.rates(day).requests_per_hour()
    np.testing.assert_allclose(per_hour, p.requests_per_hour)
    assert per_hour[5:8].sum() == pytest.approx(1600.0)


def test_slice_overrides_load_on_the_day_scenario_and_bad_slices_are_refused():
    p = day_profile(np.arange(24 * 4) * 900.0, 1600.0, 1500.0)  # 4 records an hour
    s = load_scenario(DAY_SCENARIO, p.slice_overrides(2, 2))
    assert s.demand.start_hour == 2 and s.duration_s == 7200
    assert s.demand.requests_per_hour == (533.3, 533.3)
    assert s.background.vehicles_per_hour == 1500.0
    for start, hours in ((24, 1), (0, 0), (3, 25)):
        with pytest.raises(ValueError):
            p.slice_overrides(start, hours)


@pytest.mark.shenzhen
def test_committed_day_scenario_is_the_data_s_profile(shenzhen_data):
    p = default_profile()
    s = load_scenario(DAY_SCENARIO)
    assert s.duration_s == 24 * H and s.demand.start_hour == 0
    np.testing.assert_allclose(s.demand.requests_per_hour, p.requests_per_hour, atol=0.05)
    assert s.background.vehicles_per_hour == pytest.approx(p.background_veh_h.mean(), rel=1e-12)
    default = load_scenario(None)
    assert p.requests_per_hour[5:8].sum() == pytest.approx(sum(default.demand.requests_per_hour))


def test_bench_runs_a_small_case_and_samples_every_interval(grid_net):
    s = load_scenario(None, [f"net={grid_net}", "demand.synthetic_uniform=true",
                             "background.vehicles_per_hour=0", "policy=shortest",
                             "world=sumo-meso", "fleet.size=5", "duration_s=120",
                             "demand.requests_per_hour=[600]", "demand.start_hour=23"])
    r = bench_day(s, sample_s=60.0)
    assert r["status"] == "complete"
    assert [x["sim_s"] for x in r["samples"]] == [60.0, 120.0]
    assert sum(x["issued"] for x in r["samples"]) == r["requests"]
    assert all(x["wall_s"] >= x["sumo_s"] >= 0 and x["rss_mb"] > 0 for x in r["samples"])
    assert r["peak_mb"] >= max(x["rss_mb"] for x in r["samples"]) * 0.99
    assert all(0 < x["heap_mb"] < x["rss_mb"] for x in r["samples"])
    # SUMO keeps two stops (pick-up and drop-off) of every rider a taxi has served
    served = r["completed"]
    assert served > 0 and r["samples"][-1]["past_stops"] >= 2 * served
    assert "past stops" in bench_table(r)


@pytest.mark.shenzhen
def test_profile_command_prints_the_day_and_a_slice_that_loads(shenzhen_data, capsys):
    from cosim.experiments.day import main

    assert main(["profile", "--start", "23", "--hours", "2"]) == 0
    out = capsys.readouterr().out
    assert out.splitlines()[1].startswith("00:00") and "day" in out.splitlines()[25]
    sets = [part.split("'")[1] for part in out.split("--set ")[1:]]
    s = load_scenario(DAY_SCENARIO, sets)
    assert s.demand.start_hour == 23 and len(s.demand.requests_per_hour) == 2
