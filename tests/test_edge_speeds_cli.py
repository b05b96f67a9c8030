"""python -m analysis edge-speeds: SUMO vs observed speed per simplified edge, checked by hand."""

from __future__ import annotations

import json
import math

import pandas as pd
import pytest

from analysis.__main__ import main
from analysis.fakeruns import write_fake_run, write_fake_world


@pytest.fixture
def tiny_run(tmp_path):
    """Edges 1-3 (links 1, 3, 4) with SUMO at 10, 12 and 8 m/s; edge 4 (link 5) saw no traffic.
    Observed: the three-day means 9, 13, 8 (and 10); on D9 alone 11, 13, 8 (and 10)."""
    world = write_fake_world(tmp_path / "world")
    pd.DataFrame({"smoothed_edge": [1, 2, 3, 4], "orig_link_ids": ["1", "3", "4", "5"],
                  "D7_mps": [8.0, 13.0, 8.0, 10.0], "D8_mps": [8.0, 13.0, 8.0, 10.0],
                  "D9_mps": [11.0, 13.0, 8.0, 10.0]}).to_csv(world.observed_csv, index=False)
    run = write_fake_run(tmp_path / "runs", world, "shortest", 1)
    # link 1 pooled over both directions and two intervals: (1 x 9 + 1 x 11 + 2 x 10) / 4 = 10
    pd.DataFrame({"time_s": [60, 60, 120, 60, 60], "edge": ["l1f", "l1r", "l1f", "l3f", "l4r"],
                  "vehicles_mean": [1.0, 1.0, 2.0, 1.0, 3.0],
                  "speed_mps": [9.0, 11.0, 10.0, 12.0, 8.0]}).to_csv(run / "edge_speeds.csv",
                                                                      index=False)
    return world, run


def _json(capsys, world, run, *more):
    assert main(["edge-speeds", str(run), "--json", "--network-dir", str(world.network_dir),
                 "--observed-csv", str(world.observed_csv), *more]) == 0
    return json.loads(capsys.readouterr().out)


def test_edge_speeds_by_hand(tiny_run, capsys):
    world, run = tiny_run
    got = _json(capsys, world, run)
    # SUMO (10, 12, 8) against (9, 13, 8): deviations (0, 2, -2) and (-1, 3, -2) from the means
    assert set(got) == {"pearson_r", "rmse_mps", "mean_ratio", "edges"}
    assert got["edges"] == 3
    assert got["pearson_r"] == pytest.approx(10 / math.sqrt(8 * 14))
    assert got["rmse_mps"] == pytest.approx(math.sqrt(2 / 3))
    assert got["mean_ratio"] == pytest.approx(1.0)
    d9 = _json(capsys, world, run, "--day", "D9")  # against (11, 13, 8)
    assert d9["mean_ratio"] == pytest.approx(30 / 32)
    assert d9["rmse_mps"] == pytest.approx(math.sqrt(2 / 3))
    assert d9["pearson_r"] == pytest.approx(10 / math.sqrt(8 * 114 / 9))


def test_edge_speeds_on_the_calibrations_held_out_edges(tiny_run, capsys, monkeypatch, tmp_path):
    from sumo_net import calibrated

    world, run = tiny_run
    table = tmp_path / "cal.csv"
    calibrated.write_calibration(table, [1, 2, 3, 4], [[1], [3], [4], [5]],
                                 ["train", "heldout", "train", "heldout"], [1.0] * 4)
    monkeypatch.setattr(calibrated, "CALIBRATION_CSV", table)
    held = _json(capsys, world, run, "--edges", "heldout")
    # edge 2 alone has traffic: 12 against 13; no correlation from one edge
    assert held == {"pearson_r": None, "rmse_mps": pytest.approx(1.0),
                    "mean_ratio": pytest.approx(12 / 13), "edges": 1}
    train = _json(capsys, world, run, "--edges", "train")  # edges 1 and 3: (10, 8) vs (9, 8)
    assert train["edges"] == 2 and train["mean_ratio"] == pytest.approx(18 / 17)
    assert main(["edge-speeds", str(run), "--network-dir", str(world.network_dir),
                 "--observed-csv", str(world.observed_csv), "--figure", str(tmp_path / "fig"),
                 "--edges", "train"]) == 0
    text = capsys.readouterr().out
    assert "2 of 2 training simplified edges" in text and "mean ratio  1.059" in text
    assert (tmp_path / "fig" / "edge_speeds.png").stat().st_size > 10_000
    table.write_text("not a table\n")
    assert main(["edge-speeds", str(run), "--edges", "heldout", "--network-dir",
                 str(world.network_dir), "--observed-csv", str(world.observed_csv)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: calibration table") and err.count("\n") == 1
