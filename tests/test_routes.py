"""Route-difference figures (analysis/detours.py ``route_figures``): planned against shortest
routes and re-plans that change the route, by hand; in ``analysis detours`` and in every
published study (``routes.csv`` and its table in results.md)."""

from __future__ import annotations

import csv
import json
import math

import pandas as pd
import pytest

from analysis.__main__ import main
from analysis.detours import route_figures, route_table
from analysis.fakeruns import write_fake_run, write_fake_world
from analysis.runs import find_runs


def _plans(lengths, shortest, kinds):
    return pd.DataFrame({"length_m": lengths, "shortest_length_m": shortest, "kind": kinds})


def test_route_figures_by_hand():
    """Pick-up plans 1000/1000, 1200/1000, 1000.05/1000 (a tie within 0.1 m), 1100/1000: two of
    four longer, ratios 1, 1.2, 1.00005, 1.1; three re-plans, one sending a new route."""
    plans = _plans([1000.0, 1200.0, 1000.05, 1100.0, 900.0, 800.0, 700.0],
                   [1000.0] * 4 + [800.0, 800.0, 700.0],
                   ["pickup"] * 4 + ["replan", "replan_kept", "replan_kept"])
    got = route_figures(plans)
    assert got["route_differs_pct"] == pytest.approx(50.0)
    ratios = [1.0, 1.2, 1.00005, 1.1]
    assert got["route_ratio_mean"] == pytest.approx(sum(ratios) / 4)
    # numpy's linear percentile: 95 % of the way between the 3rd and 4th sorted ratio
    assert got["route_ratio_p95"] == pytest.approx(1.1 + 0.85 * 0.1)
    assert got["replans_changing_pct"] == pytest.approx(100.0 / 3)


def test_route_figures_without_replans_or_kind():
    plans = _plans([1000.0, 1000.0], [1000.0, 1000.0], ["pickup", "pickup"])
    got = route_figures(plans)
    assert got["route_differs_pct"] == 0.0 and got["route_ratio_p95"] == 1.0
    assert math.isnan(got["replans_changing_pct"])
    got = route_figures(plans.drop(columns=["kind"]))  # plans.csv before re-planning
    assert got["route_ratio_mean"] == 1.0 and math.isnan(got["replans_changing_pct"])
    assert all(math.isnan(v) for v in route_figures(plans.iloc[:0]).values())


def _with_plans(run, lengths, shortest, kinds):
    plans = pd.read_csv(run / "plans.csv").head(len(lengths)).copy()
    plans["length_m"], plans["shortest_length_m"], plans["kind"] = lengths, shortest, kinds
    plans.to_csv(run / "plans.csv", index=False)


def test_in_detours_and_published(tmp_path, capsys):
    world = write_fake_world(tmp_path / "world")
    study = tmp_path / "study"
    for seed, longer in ((1, 1100.0), (2, 1300.0)):
        run = write_fake_run(study, world, "proposed", seed)
        _with_plans(run, [1000.0, longer, 1000.0, 1000.0], [1000.0] * 4,
                    ["pickup", "pickup", "replan", "replan_kept"])
        run = write_fake_run(study, world, "shortest", seed)
        _with_plans(run, [1000.0, 1000.0], [1000.0, 1000.0], ["pickup", "pickup"])
    rows, without = route_table(find_runs([study]).runs)
    assert without == 0 and [r.policy for r in rows] == ["proposed", "shortest"]
    # per seed: half the pick-up plans longer, ratios (1 + 1.1) / 2 and (1 + 1.3) / 2
    assert rows[0].values["route_differs_pct"].mean == pytest.approx(50.0)
    assert rows[0].values["route_ratio_mean"].mean == pytest.approx(1.1)
    assert rows[0].values["replans_changing_pct"].mean == pytest.approx(50.0)
    assert rows[1].values["route_differs_pct"].mean == 0.0
    assert main(["detours", str(study), "--network-dir", str(world.network_dir)]) == 0
    text = capsys.readouterr().out
    line = next(ln for ln in text.splitlines() if ln.startswith("routes: planned / shortest, mean"))
    assert "1.1000 ±" in line and "1.0000 ± 0.0000" in line

    docs = tmp_path / "docs"
    docs.mkdir()
    assert main(["publish", str(study), "--name", "s", "--docs", str(docs)]) == 0
    with open(docs / "studies" / "s" / "routes.csv") as fh:
        published = {r["policy"]: r for r in csv.DictReader(fh)}
    assert float(published["proposed"]["route_ratio_mean"]) == pytest.approx(1.1)
    assert published["proposed"]["n_seeds"] == "2"
    src = json.loads((docs / "studies" / "s" / "source.json").read_text())
    assert src["route_figures_from_runs"] == 4
    md = (docs / "results.md").read_text()
    assert "### Planned routes against the shortest route" in md
    routes = md[md.index("### Planned routes against the shortest route"):]
    row = next(ln for ln in routes.splitlines() if ln.startswith("| proposed | 100 | 2 |"))
    assert "50.0 ± 0.0" in row and "1.1000 ±" in row

    # restored runs keep no plans.csv: the routes table made from the records stays
    restored = tmp_path / "restored"
    assert main(["restore", str(docs / "studies" / "s"), "--into", str(restored)]) == 0
    before = (docs / "studies" / "s" / "routes.csv").read_text()
    assert main(["publish", str(restored), "--name", "s", "--docs", str(docs)]) == 0
    assert (docs / "studies" / "s" / "routes.csv").read_text() == before
    assert json.loads((docs / "studies" / "s" / "source.json").read_text()
                      )["route_figures_from_runs"] == 0
