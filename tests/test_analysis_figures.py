"""analysis.figures: each figure writes PNG and SVG, and fails naming the missing input."""

from __future__ import annotations

import numpy as np
import pytest

from analysis import figures
from analysis.fakeruns import write_fake_comparison, write_fake_run, write_fake_world
from analysis.runs import MissingInputError, RunError, load_run


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    return write_fake_world(tmp_path_factory.mktemp("world"))


@pytest.fixture(scope="module")
def runs(tmp_path_factory, world):
    return write_fake_comparison(tmp_path_factory.mktemp("runs"), world, seeds=(1, 2))


def _check(paths):
    png, svg = paths
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000
    assert svg.read_text().lstrip().startswith("<?xml") and "<svg" in svg.read_text()


def test_route_map(runs, world, tmp_path):
    _check(figures.plot_route_map(runs, tmp_path, world.network_dir, world.demand_dir))


def test_route_map_needs_a_proposed_run_and_its_plans(runs, world, tmp_path):
    shortest = [r for r in runs if "shortest" in r.name]
    with pytest.raises(RunError, match="policy proposed"):
        figures.plot_route_map(shortest, tmp_path, world.network_dir, world.demand_dir)
    lacking = write_fake_run(tmp_path / "r", world, "proposed", 5, skip_files=("plans.csv",))
    with pytest.raises(MissingInputError, match=r"plans\.csv"):
        figures.plot_route_map(lacking, tmp_path, world.network_dir, world.demand_dir)
    with pytest.raises(MissingInputError, match=r"od_share\.csv"):
        figures.plot_route_map(runs, tmp_path, world.network_dir, tmp_path / "no-demand")
    with pytest.raises(MissingInputError, match=r"no-net/junctions\.csv not found"):
        figures.plot_route_map(runs, tmp_path, tmp_path / "no-net", world.demand_dir)


def test_route_map_refuses_a_demand_build_of_another_snap_distance(runs, world, tmp_path):
    import json
    import shutil

    demand = tmp_path / "demand"
    shutil.copytree(world.demand_dir, demand)
    proposed = [r for r in runs if "proposed" in r.name]  # fake runs: max_snap_m = 300
    (demand / "rates.json").write_text(json.dumps({"filters": {"max_snap_m": 300.0}}))
    _check(figures.plot_route_map(proposed, tmp_path, world.network_dir, demand))
    (demand / "rates.json").write_text(json.dumps({"filters": {"max_snap_m": 200.0}}))
    with pytest.raises(RunError, match=r"max_snap_m = 200 m, the run with demand\.max_snap_m "
                                       r"= 300 m.*--max-snap-m 300"):
        figures.plot_route_map(proposed, tmp_path, world.network_dir, demand)


def test_route_map_with_only_one_hour(world, tmp_path):
    short = write_fake_run(tmp_path / "r", world, "proposed", 1, duration_s=1800.0)
    _check(figures.plot_route_map(short, tmp_path, world.network_dir, world.demand_dir))


def test_occupancy_and_mfd(runs, tmp_path):
    _check(figures.plot_occupancy(runs[:4], tmp_path))
    _check(figures.plot_occupancy(runs[0], tmp_path, name="one"))
    _check(figures.plot_mfd(runs, tmp_path))


@pytest.mark.parametrize("plot", [figures.plot_occupancy, figures.plot_mfd])
def test_network_figures_name_the_missing_file(plot, world, tmp_path):
    lacking = write_fake_run(tmp_path / "r", world, "shortest", 1, skip_files=("network.csv",))
    with pytest.raises(MissingInputError, match=r"network\.csv not found"):
        plot([lacking], tmp_path)


def test_mfd_fit_recovers_a_line():
    n = np.array([100.0, 500.0, 1000.0, 2000.0, 0.0])
    fit = figures.fit_mfd(n, 12.0 * (1 - n / 6000.0))
    assert fit.free_speed_mps == pytest.approx(12.0)
    assert fit.jam_accumulation == pytest.approx(6000.0)
    assert fit.r2 == pytest.approx(1.0) and fit.samples == 4  # n = 0 left out
    with pytest.raises(RunError, match="at least 3 samples"):
        figures.fit_mfd([1.0, 1.0, 1.0], [5.0, 6.0, 7.0])


def test_edge_speeds(runs, world, tmp_path):
    _check(figures.plot_edge_speeds(runs, tmp_path, world.network_dir, world.observed_csv))
    per_edge = figures.simplified_edge_speeds([load_run(runs[0])], world.network_dir,
                                              world.observed_csv)
    assert per_edge.sumo_mps.notna().any()
    assert per_edge.observed_mps.between(5, 16).all()


def test_edge_speeds_by_hand(world, tmp_path):
    """Link 1 pooled over both directions, link 2 alone; combined as Σ L / Σ (L / v)."""
    import pandas as pd

    from analysis.network import load_network

    run = write_fake_run(tmp_path / "r", world, "shortest", 1)
    pd.DataFrame({"time_s": [60, 60, 120, 60], "edge": ["l1f", "l1r", "l1f", "l2f"],
                  "vehicles_mean": [1.0, 1.0, 2.0, 1.0], "speed_mps": [10.0, 6.0, 7.0, 12.0]}
                 ).to_csv(run / "edge_speeds.csv", index=False)
    net = load_network(world.network_dir)
    length = {int(e[1:-1]): float(x) for e, x in zip(net.edge_ids, net.edge_data_length_m,
                                                     strict=True)}
    v1 = (10 + 6 + 2 * 7) / 4.0
    expect = (length[1] + length[2]) / (length[1] / v1 + length[2] / 12.0)
    got = figures.simplified_edge_speeds([load_run(run)], world.network_dir, world.observed_csv)
    assert got.set_index("smoothed_edge").loc[1, "sumo_mps"] == pytest.approx(expect)
    assert got.set_index("smoothed_edge").loc[2, "sumo_mps"] != got.loc[0, "sumo_mps"]


def test_edge_speeds_name_the_missing_file(world, tmp_path):
    lacking = write_fake_run(tmp_path / "r", world, "shortest", 1, skip_files=("edge_speeds.csv",))
    with pytest.raises(MissingInputError, match=r"edge_speeds\.csv not found"):
        figures.plot_edge_speeds(lacking, tmp_path, world.network_dir, world.observed_csv)
    ok = write_fake_run(tmp_path / "r2", world, "shortest", 1)
    with pytest.raises(MissingInputError, match="observed"):
        figures.plot_edge_speeds(ok, tmp_path, world.network_dir, tmp_path / "none.csv")


def test_answer_rate_vs_fleet(runs, tmp_path):
    _check(figures.plot_answer_rate_vs_fleet(runs, tmp_path))


def test_answer_rate_needs_summaries(world, tmp_path):
    lacking = write_fake_run(tmp_path / "r", world, "noshare", 1, skip_files=("summary.json",))
    with pytest.raises(RunError, match=r"summary\.json not found"):
        figures.plot_answer_rate_vs_fleet(lacking, tmp_path)


def test_plan_times(runs, world, tmp_path):
    _check(figures.plot_plan_times(runs, tmp_path))
    lacking = write_fake_run(tmp_path / "r", world, "proposed", 1, skip_files=("plans.csv",))
    with pytest.raises(MissingInputError, match=r"plans\.csv not found"):
        figures.plot_plan_times(lacking, tmp_path)


def test_all_figures_reports_what_it_could_not_draw(runs, world, tmp_path):
    done = figures.all_figures(runs[:4], tmp_path, world.network_dir, world.demand_dir,
                               tmp_path / "missing.csv")
    assert isinstance(done["edge_speeds"], str) and "missing.csv" in done["edge_speeds"]
    assert all(not isinstance(v, str) for k, v in done.items() if k != "edge_speeds")


def _drawn(monkeypatch):
    """The figures the plotting functions save, kept for inspection."""
    kept = []
    real = figures._save

    def keep(fig, out_dir, name):
        kept.append(fig)
        return real(fig, out_dir, name)

    monkeypatch.setattr(figures, "_save", keep)
    return kept


def test_answer_rate_vs_fleet_draws_each_policys_seed_means_at_its_fleets(runs, tmp_path,
                                                                          monkeypatch):
    """One line per policy (fleet on x, the mean of its seeds' answer rates on y, computed here
    from the summaries), axes labelled, the paper's points only for the paper's scenario."""
    import json
    from collections import defaultdict

    kept = _drawn(monkeypatch)
    figures.plot_answer_rate_vs_fleet(runs, tmp_path)
    (ax,) = kept[0].axes
    assert ax.get_xlabel() == "fleet size (taxis)" and ax.get_ylabel() == "answer rate (%)"
    by_hand: dict[str, dict[int, list[float]]] = defaultdict(lambda: defaultdict(list))
    for run_dir in runs:
        s = json.loads((run_dir / "summary.json").read_text())
        by_hand[s["policy"]][s["fleet"]].append(s["answer_rate_pct"])
    # each policy's curve is an errorbar: its label and its data line
    lines = {c.get_label().split(" ")[0]: c.lines[0] for c in ax.containers}
    assert set(lines) == set(by_hand)
    for policy, fleets in by_hand.items():
        x, y = lines[policy].get_xdata(), lines[policy].get_ydata()
        assert list(x) == sorted(fleets)
        assert list(y) == pytest.approx([np.mean(fleets[f]) for f in sorted(fleets)])


def test_occupancy_draws_the_three_counts_of_network_csv_per_run(runs, tmp_path, monkeypatch):
    import json

    import pandas as pd

    kept = _drawn(monkeypatch)
    run_dirs = runs[:2]  # proposed and shortest, seed 1: two panels in the policies' order
    figures.plot_occupancy(run_dirs, tmp_path)
    axes = [ax for ax in kept[0].axes if ax.get_visible()]
    assert len(axes) == 2
    for ax in axes:
        labels = [ln.get_label() for ln in ax.get_lines()]
        assert labels == ["empty", "1 aboard", "2 aboard"]
    for ax, run_dir in zip(axes, run_dirs, strict=True):
        df = pd.read_csv(run_dir / "network.csv")
        shown = {ln.get_label(): list(ln.get_ydata()) for ln in ax.get_lines()}
        assert shown == {"empty": list(df.taxis_empty), "1 aboard": list(df.taxis_one_aboard),
                         "2 aboard": list(df.taxis_two_aboard)}
        assert ax.get_title().startswith(json.loads((run_dir / "summary.json").read_text())
                                         ["policy"])
