"""The calibrated default world (issue 32): the committed table, its build, the default scenario
loading it, and one clear line for a missing or damaged table."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pandas as pd
import pytest

from sumo_net import calibrated
from sumo_net.calibrated import (
    CalibrationError,
    ensure_calibrated,
    read_calibration,
    write_calibration,
)


def _tiny_table(path, factors=(0.5, 1.25, 1.0, 2.0, 0.8)):
    write_calibration(path, [1, 2, 3], [[1, 4], [2], [3, 5]], ["train", "heldout", "train"],
                      [factors[0], factors[1], factors[3]], header=["made by hand", "for tests"])
    return path


@pytest.fixture
def tiny_build(tiny_data, tmp_path):
    from sumo_net.build import build_network

    build_network(tiny_data, tmp_path / "base")
    return tmp_path / "base"


def test_table_round_trip_and_limits_by_hand(tiny_build, tmp_path):
    from sumo_net.network import load_network

    table = _tiny_table(tmp_path / "cal.csv")
    assert table.read_text().startswith("# made by hand\n# for tests\nsmoothed_edge,links,set")
    cal = read_calibration(table)
    assert cal["links"].tolist() == [[1, 4], [2], [3, 5]]
    assert cal["set"].tolist() == ["train", "heldout", "train"]
    np.testing.assert_allclose(cal["factor"], [0.5, 1.25, 2.0])
    net = ensure_calibrated(tiny_build, tmp_path / "cal", table)
    base = load_network(tiny_build)
    got = load_network(tmp_path / "cal")
    limit = dict(zip(got.edge_ids, got.edge_speed_mps, strict=True))
    # class limits 18.06 (49001, 49003) and 15.28 (49002); link 3 and 5 (49003) x 2 hit 80 km/h
    want = {"l1f": 18.056 * 0.5, "l4f": 15.278 * 0.5, "l2f": 15.278 * 1.25,
            "l3f": 80 / 3.6, "l5r": 80 / 3.6}
    for eid, v in want.items():
        assert limit[eid] == pytest.approx(v, abs=0.01)
    assert limit["l1r"] == pytest.approx(limit["l1f"])
    assert base.n_edges == got.n_edges and net == tmp_path / "cal" / "shenzhen.net.xml.gz"
    stamp = json.loads((tmp_path / "cal" / "calibration.json").read_text())
    assert stamp["edges_patched"] == 10


def test_the_build_follows_the_table_and_is_left_alone_when_current(tiny_build, tmp_path):
    from sumo_net.network import load_network

    table = _tiny_table(tmp_path / "cal.csv")
    out = tmp_path / "cal"
    path = ensure_calibrated(tiny_build, out, table)
    mtime = path.stat().st_mtime_ns
    assert calibrated.is_current(tiny_build, out, table)
    assert ensure_calibrated(tiny_build, out, table).stat().st_mtime_ns == mtime
    _tiny_table(table, factors=(1.0, 1.0, 1.0, 1.0, 1.0))
    assert not calibrated.is_current(tiny_build, out, table)
    ensure_calibrated(tiny_build, out, table)
    got = load_network(out)
    np.testing.assert_allclose(got.edge_speed_mps, load_network(tiny_build).edge_speed_mps,
                               atol=0.01)


@pytest.mark.parametrize("damage, why", [
    (None, "is missing"),
    ("smoothed_edge,links,factor\n1,1,0.5\n", "has columns"),
    ("smoothed_edge,links,set,factor\n1,1,train,zero\n", "not a number"),
    ("smoothed_edge,links,set,factor\n1,1,train,7.5\n", "outside"),
    ("smoothed_edge,links,set,factor\n1,1,train,0.5\n2,1,heldout,0.5\n", "a link twice"),
    ("smoothed_edge,links,set,factor\n1,1,test,0.5\n", "a set other than"),
    (b"\xff\xfe\x00garbage", "cannot be read"),
])
def test_a_missing_or_damaged_table_is_one_line_naming_the_command(damage, why, tmp_path):
    table = tmp_path / "cal.csv"
    if isinstance(damage, bytes):
        table.write_bytes(damage)
    elif damage is not None:
        table.write_text(damage)
    with pytest.raises(CalibrationError) as err:
        read_calibration(table)
    msg = str(err.value)
    assert why in msg and "\n" not in msg and str(table) in msg
    assert "python -m cosim calibrate --fit" in msg and "background.calibrated=false" in msg


def test_a_table_naming_a_link_the_network_lacks_is_refused(tiny_build, tmp_path):
    table = tmp_path / "cal.csv"
    write_calibration(table, [1], [[9]], ["train"], [0.5])
    with pytest.raises(CalibrationError, match=r"link 9 \(l9f\) is not in the network"):
        ensure_calibrated(tiny_build, tmp_path / "cal", table)


@pytest.fixture
def default_world(tiny_build, tmp_path, monkeypatch):
    """The default network and its calibration pointed at the tiny build."""
    import cosim.worlds

    monkeypatch.setattr(cosim.worlds, "DEFAULT_NET", tiny_build / "shenzhen.net.xml.gz")
    monkeypatch.setattr(calibrated, "CALIBRATION_CSV", _tiny_table(tmp_path / "cal.csv"))
    monkeypatch.setattr(calibrated, "CALIBRATED_DIR", tmp_path / "shenzhen-calibrated")
    return tmp_path


def test_the_default_scenario_runs_on_the_calibrated_network(default_world, tiny_build):
    from cosim.run import resolve_net
    from cosim.scenario import PROJECT_ROOT, WorldKind, load_scenario

    sc = load_scenario(PROJECT_ROOT / "scenarios" / "shenzhen.toml")
    assert sc.background.calibrated is True
    path = resolve_net(sc)
    assert path == default_world / "shenzhen-calibrated" / "shenzhen.net.xml.gz"
    assert resolve_net(dataclasses.replace(sc, world=WorldKind.SUMO_MESO)) == path
    uncal = dataclasses.replace(sc, background=dataclasses.replace(sc.background,
                                                                   calibrated=False))
    assert resolve_net(uncal) == tiny_build / "shenzhen.net.xml.gz"
    custom = dataclasses.replace(sc, net=str(tiny_build / "shenzhen.net.xml.gz"))
    assert resolve_net(custom) == tiny_build / "shenzhen.net.xml.gz"


def test_a_run_with_a_damaged_table_stops_with_one_line(default_world, tmp_path, capsys):
    from cosim.__main__ import main

    calibrated.CALIBRATION_CSV.write_text("smoothed_edge,links,set,factor\n1,1,train,nan\n")
    assert main(["run", "--duration", "60", "--out", str(tmp_path / "runs"),
                 "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: calibration table ") and err.count("\n") == 1
    assert "python -m cosim calibrate --fit" in err


def test_run_ids_keep_the_calibrated_default_and_name_the_uncalibrated_world():
    from cosim.scenario import PROJECT_ROOT, WorldKind, load_scenario

    sc = load_scenario(PROJECT_ROOT / "scenarios" / "shenzhen.toml")
    off = dataclasses.replace(sc, background=dataclasses.replace(sc.background, calibrated=False))
    assert sc.run_id() != off.run_id()
    # the paper world and a scenario with its own network are not changed by the setting
    for change in ({"world": WorldKind.PAPER}, {"net": "my.net.xml"}):
        assert dataclasses.replace(sc, **change).run_id() == \
            dataclasses.replace(off, **change).run_id()
    meso = dataclasses.replace(sc, world=WorldKind.SUMO_MESO)
    assert meso.run_id() != dataclasses.replace(off, world=WorldKind.SUMO_MESO).run_id()


def test_the_model_version_outdates_the_sumo_worlds_only():
    from cosim import CHANGED_WORLDS, MODEL_VERSION, current_version, is_current

    assert MODEL_VERSION == 7 and CHANGED_WORLDS[7] == ("sumo", "sumo-meso")
    assert current_version("sumo") == current_version("sumo-meso") == 7
    assert not is_current(6, "sumo") and not is_current(6, "sumo-meso")
    assert is_current(6, "paper") and current_version("paper") == 4


def test_the_committed_table_is_the_fit_of_the_observed_edges():
    """618 simplified edges, the fit's seed-1 split, every link once, factors in bounds."""
    from cosim.experiments.calibrate import split_edges

    cal = read_calibration()
    assert len(cal) == 618 and cal["smoothed_edge"].is_unique
    train, held = split_edges(cal["smoothed_edge"].to_numpy(), seed=1)
    assert set(cal.loc[cal["set"] == "heldout", "smoothed_edge"]) == set(held)
    assert set(cal.loc[cal["set"] == "train", "smoothed_edge"]) == set(train)
    text = calibrated.CALIBRATION_CSV.read_text()
    assert "python -m cosim calibrate --fit" in text.split("smoothed_edge,")[0]
    try:
        from cosim.experiments.calibrate import observed_by_day

        observed = observed_by_day()
    except Exception:  # noqa: BLE001 - the data folder is optional here
        pytest.skip("Shenzhen data not found")
    merged = cal.merge(observed[["smoothed_edge", "links"]], on="smoothed_edge")
    assert (merged["links_x"].map(tuple) == merged["links_y"].map(tuple)).all()
    factor = pd.Series(cal["factor"])
    assert factor.between(0.25, 2.0).all() and (factor.round(3) != 1.0).mean() > 0.9
