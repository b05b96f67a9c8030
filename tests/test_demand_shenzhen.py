"""The demand model on the real Shenzhen data: filters, the paper's schedule, request counts
over seeds, the command line, and background traffic routed by duarouter and run in SUMO."""

from __future__ import annotations

import json
import subprocess

import numpy as np
import pytest

from cosim.demand import (
    DemandModel,
    Scenario,
    estimate_demand,
    sample_requests,
    write_background_routes,
)
from cosim.demand.__main__ import main as demand_cli
from sumo_net.binaries import sumo_binary, sumo_env
from sumo_net.build import NET_FILE
from sumo_net.network import Network, load_network

pytestmark = pytest.mark.shenzhen


@pytest.fixture(scope="module")
def net(shenzhen_build) -> Network:
    return load_network(shenzhen_build)


@pytest.fixture(scope="module")
def model(net, shenzhen_data) -> DemandModel:
    return estimate_demand(net, shenzhen_data)


def test_filters_account_for_every_record(model):
    report = model.provenance["trip_records"]
    assert report["trips_read"] == 10_619
    assert report["trips_kept"] + sum(report["trips_dropped"].values()) == 10_619
    # the ~24 h records (pickup just after midnight, drop-off late at night) are dropped
    assert report["trips_dropped"]["duration_above_max"] > 300
    assert 3_000 < report["trips_kept"] < report["profile_trips"] < 10_619
    grid = model.provenance["od_grid"]
    assert grid["grid_trips"] == 456_111
    dropped = sum(grid["grid_trips_dropped"].values())
    assert grid["grid_trips_used"] + dropped == pytest.approx(456_111)
    assert 0.2 < grid["grid_share_inside_network"] < 0.5
    n = len(model.junction_ids)
    assert model.share.shape == (n, n)
    assert model.share.sum() == pytest.approx(1) and not model.share.diagonal().any()


@pytest.mark.parametrize("slot_s", [900.0, 3600.0])
def test_paper_schedule_is_met_per_hour(model, slot_s):
    rates = model.rates(Scenario(slot_length_s=slot_s))
    np.testing.assert_allclose(rates.requests_per_hour(), [400, 800, 400], rtol=1e-3)
    slot = rates.slot_of(4000.0)  # 06:06:40, in the high-demand hour
    m = rates.matrix(slot)
    assert m.shape == (len(model.junction_ids),) * 2
    assert m.sum() == pytest.approx(rates.total_rate_per_s(slot))
    if slot_s == 3600:
        assert m.sum() * 3600 == pytest.approx(800)


def test_three_hour_stream_has_1600_requests_on_average(model):
    rates = model.rates(Scenario())
    counts = [len(sample_requests(rates, np.random.default_rng(seed))) for seed in range(20)]
    # mean of 20 Poisson(1600) counts: standard deviation 1600**0.5 / 20**0.5 ≈ 9, far inside 5 %
    assert np.mean(counts) == pytest.approx(1600, rel=0.05)


def test_cli_build_prints_the_figures(shenzhen_build, shenzhen_data, tmp_path, capsys):
    rc = demand_cli(["build", "--json", "--data-dir", str(shenzhen_data),
                     "--net", str(shenzhen_build), "--out", str(tmp_path / "demand")])
    assert rc == 0
    fig = json.loads(capsys.readouterr().out)
    assert fig["trips_read"] == 10_619 and fig["od_pairs"] > 100_000
    assert fig["requests_per_hour"] == pytest.approx([400, 800, 400], rel=1e-3)
    assert len(fig["slots"]) == 12 and fig["slots"][0]["time_of_day"] == "05:00"


@pytest.mark.sumo
def test_background_routes_load_in_sumo(model, net, shenzhen_build, tmp_path):
    rates = model.background_rates(Scenario((0.0,)), vehicles_per_hour=1200)
    files = write_background_routes(rates, net, shenzhen_build / NET_FILE,
                                    tmp_path / "bg.rou.xml", np.random.default_rng(1))
    assert 1000 < files.n_vehicles < 1400
    proc = subprocess.run([sumo_binary("sumo"), "-n", str(shenzhen_build / NET_FILE),
                           "-r", str(files.routes_file), "--end", "300", "--no-step-log", "true"],
                          capture_output=True, text=True, env=sumo_env(), timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert "Error" not in proc.stderr
