"""analysis: loading runs, the table with its t-intervals, mfd-compare, the CLI and the report.

Every run directory here is written by hand (analysis.fakeruns), no SUMO.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from io import StringIO
from pathlib import Path

import pandas as pd
import pytest

from analysis.__main__ import main
from analysis.fakeruns import write_fake_comparison, write_fake_run, write_fake_world
from analysis.mfdcompare import compare_modes, prediction_errors
from analysis.report import build_report
from analysis.runs import RunError, find_runs, latest_comparison, load_run, require_runs
from analysis.table import PAPER_TABLE, build_table, format_table, mean_ci, paired_differences

T_975_DF1 = 12.706204736174698  # Student t, 97.5 % quantile, 1 degree of freedom
T_975_DF2 = 4.302652729749464  # 2 degrees of freedom


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    return write_fake_world(tmp_path_factory.mktemp("world"))


def _two_by_two(root: Path, world) -> None:
    """proposed and shortest, seeds 1 and 2, with known metrics and planner times."""
    known = {
        ("proposed", 1): dict(answer_rate_pct=80.0, avg_wait_s=150.0, shared_orders=300,
                              shared_km=250.0, empty_km=1500.0, cancelled=40),
        ("proposed", 2): dict(answer_rate_pct=84.0, avg_wait_s=160.0, shared_orders=320,
                              shared_km=270.0, empty_km=1540.0, cancelled=30),
        ("shortest", 1): dict(answer_rate_pct=78.0, avg_wait_s=155.0, shared_orders=280,
                              shared_km=230.0, empty_km=1600.0, cancelled=45),
        ("shortest", 2): dict(answer_rate_pct=79.0, avg_wait_s=157.0, shared_orders=290,
                              shared_km=236.0, empty_km=1610.0, cancelled=47),
    }
    plan_ms = {("proposed", 1): (10.0, 50.0), ("proposed", 2): (20.0, 70.0),
               ("shortest", 1): (0.5, 0.9), ("shortest", 2): (0.7, 1.1)}
    for (policy, seed), m in known.items():
        write_fake_run(root, world, policy, seed, metrics=m, plan_ms=plan_ms[policy, seed])


def test_mean_ci_by_hand():
    ci = mean_ci([80.0, 84.0])
    assert ci.n == 2 and ci.mean == 82.0
    # s = 2·√2, s/√n = 2
    assert ci.half_width == pytest.approx(T_975_DF1 * 2.0)
    three = mean_ci([1.0, 2.0, 6.0, float("nan"), None])
    assert three.n == 3 and three.mean == 3.0
    assert three.half_width == pytest.approx(T_975_DF2 * math.sqrt(7.0) / math.sqrt(3.0))
    one = mean_ci([5.0])
    assert one.n == 1 and math.isnan(one.half_width) and one.format(".1f") == "5.0"
    assert mean_ci([]).format(".1f") == "–"


def test_table_numbers_by_hand(tmp_path, world):
    _two_by_two(tmp_path, world)
    rows = build_table(require_runs(find_runs([tmp_path])))
    assert [(r.label, r.fleet, r.seeds) for r in rows] == [("proposed", 100, (1, 2)),
                                                           ("shortest", 100, (1, 2))]
    prop, short = rows
    assert prop.values["answer_rate_pct"].mean == pytest.approx(82.0)
    assert prop.values["answer_rate_pct"].half_width == pytest.approx(2.0 * T_975_DF1)
    assert prop.values["avg_wait_s"].mean == pytest.approx(155.0)
    assert prop.values["avg_wait_s"].half_width == pytest.approx(5.0 * T_975_DF1)
    assert prop.values["shared_orders"].mean == pytest.approx(310.0)
    assert prop.values["empty_km"].half_width == pytest.approx(20.0 * T_975_DF1)
    assert prop.values["cancelled"].mean == pytest.approx(35.0)
    assert prop.values["plan_ms_p50"].mean == pytest.approx(15.0)
    assert prop.values["plan_ms_p95"].half_width == pytest.approx(10.0 * T_975_DF1)
    assert short.values["answer_rate_pct"].mean == pytest.approx(78.5)
    assert short.values["answer_rate_pct"].half_width == pytest.approx(0.5 * T_975_DF1)
    assert prop.paper == PAPER_TABLE["proposed"] and short.paper == PAPER_TABLE["shortest"]
    text = format_table(rows, "text")
    assert f"82.0 ± {2 * T_975_DF1:.1f}" in text and "81.4" in text and "paper" in text
    md = format_table(rows, "markdown")
    assert "| proposed | 100 | 2 | ours | 82.0 ± 25.4 |" in md
    csv = pd.read_csv(StringIO(format_table(rows, "csv")))
    p = csv.set_index("label").loc["proposed"]
    assert p.answer_rate_pct_ci95_low == pytest.approx(82.0 - 2 * T_975_DF1, abs=1e-3)
    assert p.answer_rate_pct_ci95_high == pytest.approx(82.0 + 2 * T_975_DF1, abs=1e-3)
    assert p.paper_answer_rate_pct == 81.4 and p.n_seeds == 2


def test_paired_differences_by_hand(tmp_path, world):
    _two_by_two(tmp_path, world)
    rows = build_table(require_runs(find_runs([tmp_path])))
    (d,) = paired_differences(rows)
    assert (d.row.policy, d.reference.policy, d.seeds) == ("shortest", "proposed", (1, 2))
    # answer rate: 78 − 80 = −2, 79 − 84 = −5 → mean −3.5, s = 3/√2, s/√2 = 1.5
    assert d.values["answer_rate_pct"].mean == pytest.approx(-3.5)
    assert d.values["answer_rate_pct"].half_width == pytest.approx(1.5 * T_975_DF1)
    # empty km: 1600 − 1500 = 100, 1610 − 1540 = 70 → mean 85, s/√2 = 15
    assert d.values["empty_km"].mean == pytest.approx(85.0)
    assert d.values["empty_km"].half_width == pytest.approx(15.0 * T_975_DF1)
    text = format_table(rows, "text")
    assert "Paired by seed" in text and f"-3.5 ± {1.5 * T_975_DF1:.1f}" in text
    assert f"+85.0 ± {15 * T_975_DF1:.1f}" in text
    # one seed in common is not a paired comparison
    one = build_table([r for r in find_runs([tmp_path]).runs
                       if not (r.policy == "shortest" and r.seed == 2)])
    assert paired_differences(one) == []


def test_a_fleet_sweep_pairs_each_fleet_with_its_own_reference(tmp_path, world):
    """proposed and shortest at fleets 60 and 100: shortest (60) − proposed (60) only; noshare
    at 110 alone pairs with the one proposed fleet it can (100 and 60 both exist: none
    shares its fleet, so both)."""
    rates = {("proposed", 60): (60.0, 62.0), ("shortest", 60): (63.0, 66.0),
             ("proposed", 100): (80.0, 84.0), ("shortest", 100): (78.0, 79.0),
             ("noshare", 110): (81.0, 80.0)}
    for (policy, fleet), per_seed in rates.items():
        for seed, rate in zip((1, 2), per_seed, strict=True):
            write_fake_run(tmp_path, world, policy, seed, fleet=fleet,
                           metrics={"answer_rate_pct": rate})
    rows = build_table(require_runs(find_runs([tmp_path])))
    got = {(d.row.policy, d.row.fleet, d.reference.fleet): d.values["answer_rate_pct"].mean
           for d in paired_differences(rows)}
    assert got[("shortest", 60, 60)] == pytest.approx(3.5)  # (3 + 4) / 2
    assert got[("shortest", 100, 100)] == pytest.approx(-3.5)
    assert ("shortest", 60, 100) not in got and ("shortest", 100, 60) not in got
    assert got[("noshare", 110, 100)] == pytest.approx(-1.5)
    assert got[("noshare", 110, 60)] == pytest.approx(19.5)


def test_one_seed_says_n1_and_no_interval(tmp_path, world, capsys):
    write_fake_run(tmp_path, world, "proposed", 1, metrics={"answer_rate_pct": 70.0})
    assert main(["table", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    line = next(ln for ln in out.splitlines() if ln.startswith("proposed"))
    assert " 1 " in line and "70.0" in line and "±" not in line


def test_noshare_plus_20_and_variants_kept_apart(tmp_path, world):
    write_fake_comparison(tmp_path, world, seeds=(1,))
    write_fake_run(tmp_path, world, "proposed", 1, mode="mfd")
    rows = build_table(find_runs([tmp_path]).runs)
    labels = [(r.label, r.fleet, r.variant) for r in rows]
    assert ("noshare +20%", 120, "travel_time.mode=measured") in labels
    assert ("noshare", 100, "travel_time.mode=measured") in labels
    assert ("proposed", 100, "travel_time.mode=mfd") in labels
    assert ("proposed", 100, "travel_time.mode=measured") in labels
    plus = next(r for r in rows if r.label == "noshare +20%")
    assert plus.paper == PAPER_TABLE["noshare +20%"]
    # a fleet the paper did not run has no paper row
    write_fake_run(tmp_path, world, "noshare", 1, fleet=110)
    rows = build_table(find_runs([tmp_path]).runs)
    other = next(r for r in rows if r.fleet == 110)
    assert other.label == "noshare" and other.paper is None
    assert "–" in format_table(rows, "text")  # the paper has no shared km for noshare


def test_missing_run_directory_is_a_clear_error(tmp_path, capsys):
    with pytest.raises(RunError, match="does not exist"):
        find_runs([tmp_path / "nope"])
    assert main(["table", str(tmp_path / "nope")]) == 2
    assert "error: run directory" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    with pytest.raises(RunError, match="neither a run directory"):
        find_runs([tmp_path / "empty"])


def test_run_without_summary_is_named(tmp_path, world):
    run = write_fake_run(tmp_path, world, "proposed", 1, skip_files=("summary.json",))
    with pytest.raises(RunError, match=r"summary\.json not found.*never started"):
        load_run(run)
    found = find_runs([tmp_path])
    assert not found.runs and "summary.json not found" in found.skipped[0][1]
    with pytest.raises(RunError, match="no complete run"):
        require_runs(found)


def test_bad_summary_json_and_status(tmp_path, world):
    run = write_fake_run(tmp_path, world, "proposed", 1)
    (run / "summary.json").write_text("{not json")
    with pytest.raises(RunError, match=r"summary\.json is not valid JSON"):
        load_run(run)
    (run / "summary.json").write_text(json.dumps({"status": "weird"}))
    with pytest.raises(RunError, match="field status = 'weird'"):
        load_run(run)


def test_interrupted_left_out_unless_asked(tmp_path, world, capsys):
    write_fake_run(tmp_path, world, "proposed", 1, metrics={"answer_rate_pct": 80.0})
    write_fake_run(tmp_path, world, "proposed", 2, status="interrupted",
                   metrics={"answer_rate_pct": 60.0})
    found = find_runs([tmp_path])
    assert [r.seed for r in found.runs] == [1]
    assert "interrupted" in found.skipped[0][1] and "--include-interrupted" in found.skipped[0][1]
    assert build_table(found.runs)[0].values["answer_rate_pct"].mean == 80.0
    both = find_runs([tmp_path], include_interrupted=True)
    row = build_table(both.runs)[0]
    assert row.values["answer_rate_pct"].mean == 70.0 and row.includes_interrupted
    assert main(["table", str(tmp_path)]) == 0
    captured = capsys.readouterr()
    assert "left out" in captured.err and "interrupted" in captured.err
    assert main(["table", str(tmp_path), "--include-interrupted"]) == 0
    out = capsys.readouterr().out
    assert "2*" in out and "interrupted runs" in out


def test_running_failed_and_check_failed(tmp_path, world):
    write_fake_run(tmp_path, world, "proposed", 1, status="running")
    write_fake_run(tmp_path, world, "proposed", 2, status="failed")
    write_fake_run(tmp_path, world, "proposed", 3, status="check_failed")
    found = find_runs([tmp_path])
    assert not found.runs and len(found.skipped) == 3
    assert any("--include-check-failed" in why for _, why in found.skipped)
    with_cf = find_runs([tmp_path], include_check_failed=True)
    assert [r.seed for r in with_cf.runs] == [3]
    assert build_table(with_cf.runs)[0].marks == "!"


def test_latest_comparison_is_the_newest_set(tmp_path, world):
    old = write_fake_comparison(tmp_path, world, seeds=(1,), duration_s=3600.0)
    new = write_fake_comparison(tmp_path, world, seeds=(1, 2), duration_s=7200.0)
    for k, p in enumerate(old):
        os.utime(p / "summary.json", (1_000_000 + k, 1_000_000 + k))
    latest = latest_comparison(find_runs([tmp_path]).runs)
    assert sorted(r.path for r in latest) == sorted(new)


def _handmade_errors(run: Path) -> None:
    req = pd.read_csv(run / "requests.csv").head(3).copy()
    req["status"] = ["completed", "completed", "cancelled"]
    req["match_time_s"] = [0.0, 0.0, float("nan")]
    req["pickup_time_s"] = [100.0, 400.0, float("nan")]
    req["dropoff_time_s"] = [200.0, 490.0, float("nan")]
    req["predicted_ride_m"] = [1100.0, 900.0, float("nan")]
    req["ride_distance_m"] = [1000.0, 1000.0, float("nan")]
    req.to_csv(run / "requests.csv", index=False)
    net = pd.read_csv(run / "network.csv").head(3).copy()
    net["time_s"] = [60, 120, 180]  # integers, as real runs write them
    net["planner_speed_mps"] = 10.0
    net["space_mean_speed_mps"] = 9.0
    net.to_csv(run / "network.csv", index=False)


def test_prediction_errors_by_hand(tmp_path, world):
    run = write_fake_run(tmp_path, world, "proposed", 1, mode="mfd")
    _handmade_errors(run)
    e = prediction_errors(load_run(run))
    assert e["ride_distance_error_m"] == pytest.approx(0.0)
    assert e["ride_distance_abs_error_pct"] == pytest.approx(10.0)
    # predicted 1100 m / 10 m/s = 110 s vs 100 s; 900 m / 10 m/s = 90 s vs 90 s
    assert e["ride_time_error_pct"] == pytest.approx(5.0)
    assert e["ride_time_abs_error_pct"] == pytest.approx(5.0)
    assert e["network_time_error_pct"] == pytest.approx(-10.0)
    assert e["match_to_pickup_s"] == pytest.approx(250.0)
    assert e["pickup_over_tw_pct"] == pytest.approx(50.0)


def test_mfd_compare_paired_difference(tmp_path, world, capsys):
    for seed, (meas, mfd) in {1: (80.0, 75.0), 2: (82.0, 79.0)}.items():
        write_fake_run(tmp_path, world, "proposed", seed, metrics={"answer_rate_pct": meas})
        write_fake_run(tmp_path, world, "proposed", seed, mode="mfd",  # a fitted MFD
                       metrics={"answer_rate_pct": mfd}, travel_time__mfd_free_speed_mps=13.0,
                       travel_time__mfd_jam_accumulation=9500.0)
    write_fake_run(tmp_path, world, "shortest", 1)  # no mfd partner: not compared
    (cmp,) = compare_modes(find_runs([tmp_path]).runs)
    assert cmp.paired_seeds == (1, 2) and "v_free = 13 m/s" in cmp.label
    ans = next(v for v in cmp.paper_metrics if v.heading == "answer rate %")
    assert ans.measured.mean == 81.0 and ans.mfd.mean == 77.0
    assert ans.difference.mean == pytest.approx(-4.0)  # differences −5 and −3
    assert ans.difference.half_width == pytest.approx(T_975_DF1 * 1.0)
    assert main(["mfd-compare", str(tmp_path)]) == 0
    assert "mfd − measured" in capsys.readouterr().out
    only = tmp_path / "only"
    write_fake_run(only, world, "proposed", 1)
    assert main(["mfd-compare", str(only)]) == 2
    assert "differ only in travel_time.mode" in capsys.readouterr().err


def test_report_is_offline_html(tmp_path, world):
    runs = tmp_path / "runs"
    write_fake_comparison(runs, world, seeds=(1,))
    index = build_report(runs, tmp_path / "report", world.network_dir, world.demand_dir,
                         world.observed_csv)
    html = index.read_text()
    assert "<table" in html and "Table I" in html and "numpy" in html and "eclipse-sumo" in html
    assert "http://" not in html and "https://" not in html and "<script" not in html
    srcs = [s.split('"')[0] for s in html.split('src="')[1:]]
    assert len(srcs) == 6
    for src in srcs:
        assert not Path(src).is_absolute() and (index.parent / src).is_file()
    assert (index.parent / "table.csv").is_file() and "4 run(s)" in html


def test_report_escapes_what_it_shows(tmp_path, world):
    """A left-out run's reason and the scenario text go through the template escaped."""
    runs = tmp_path / "runs"
    write_fake_comparison(runs, world, seeds=(1,))
    bad = runs / "zz-bad"
    bad.mkdir()
    (bad / "summary.json").write_text('{"status": "<b>odd</b>"}')
    index = build_report(runs, tmp_path / "report", world.network_dir, world.demand_dir,
                         world.observed_csv)
    html = index.read_text()
    assert "<b>odd</b>" not in html and "&lt;b&gt;odd&lt;/b&gt;" in html
    assert "<code>zz-bad</code>" in html and html.count("<table") >= 3


def test_report_cli_without_runs(tmp_path, capsys):
    (tmp_path / "runs").mkdir()
    assert main(["report", "--runs", str(tmp_path / "runs")]) == 2
    assert "error:" in capsys.readouterr().err


def test_analysis_never_imports_sumo_or_cosim(tmp_path):
    """Loading every module and drawing the route map (which uses planner) pulls in no SUMO, and
    of cosim only its plain run-file schema."""
    code = (
        "import sys\n"
        "import analysis.__main__, analysis.report, analysis.mfdcompare\n"
        "from analysis import fakeruns, figures\n"
        f"w = fakeruns.write_fake_world({str(tmp_path)!r})\n"
        f"run = fakeruns.write_fake_run({str(tmp_path / 'runs')!r}, w, 'proposed', 1)\n"
        f"figures.plot_route_map(run, {str(tmp_path / 'fig')!r}, w.network_dir, w.demand_dir)\n"
        "assert 'planner' in sys.modules\n"
        "bad = sorted(m for m in sys.modules if m.split('.')[0] in "
        "{'cosim', 'libsumo', 'sumolib', 'traci'} and m not in {'cosim', 'cosim.schema'})\n"
        "assert 'cosim.schema' in sys.modules\n"
        "assert not bad, bad\n")
    subprocess.run([sys.executable, "-c", code], check=True, cwd=Path(__file__).parent.parent)


def test_detours_by_hand(tmp_path, world):
    from analysis.detours import detour_table, run_detours
    from analysis.network import load_network

    run = write_fake_run(tmp_path, world, "proposed", 1)
    req = pd.read_csv(run / "requests.csv").head(6).copy()
    req["status"] = ["completed"] * 5 + ["cancelled"]
    req["shared"] = [False, False, False, False, True, False]
    req["direct_distance_m"] = 1000.0
    req["ride_distance_m"] = [1000.0, 1100.0, 1300.0, 1500.0, 3000.0, float("nan")]
    nan = float("nan")
    req["partial_stage_steps"] = [0, 2, 1, 0, 3, 5]
    req["partial_taxis"] = [nan, 2, 0, nan, 3, 1]
    req["partial_failed_a_alpha"] = [nan, 1, 0, nan, 3, 1]
    req["partial_failed_b_alpha"] = [nan, 1, 0, nan, 0, 0]
    req["partial_best_a_slack_m"] = [nan, 40.0, nan, nan, -10.0, -30.0]
    req.to_csv(run / "requests.csv", index=False)
    plans = pd.read_csv(run / "plans.csv")
    got = run_detours(load_run(run), load_network(world.network_dir))
    # over α × direct + 100 m = 1300 m: only the 1500 m ride
    assert got["alone_over_alpha_tol_pct"] == pytest.approx(25.0)
    # 4 of 6 reached the partial stage, finding 2, 0, 3, 1 partial taxis; of the 6 taxis of
    # the three that found some, 5 failed A's α and 1 B's; A's best slacks 40, −10, −30 m
    assert got["partial_stage_pct"] == pytest.approx(100 * 4 / 6)
    assert got["partial_taxis_mean"] == pytest.approx(1.5)
    assert got["partial_failed_a_pct"] == pytest.approx(100 * 5 / 6)
    assert got["partial_failed_b_pct"] == pytest.approx(100 * 1 / 6)
    assert got["partial_best_a_slack_m_median"] == pytest.approx(-10.0)
    assert got["planned_ride_over_direct"] == pytest.approx(plans.planned_ride_m.sum()
                                                            / plans.direct_distance_m.sum())
    assert got["plan_slack_m_median"] == pytest.approx(plans.ride_slack_m.median())
    assert got["plans_no_simple_fit_pct"] == 0.0
    # riders alone: 1.0, 1.1, 1.3, 1.5 (the shared and the cancelled rider do not count)
    assert got["alone_ride_over_direct_mean"] == pytest.approx(1.225)
    assert got["alone_ride_over_direct_p90"] == pytest.approx(1.3 + 0.7 * 0.2)
    assert got["alone_over_alpha_pct"] == pytest.approx(50.0)
    # the fake plans' shortest is the shortest walk on a grid where every turn is allowed
    assert got["walk_not_simple_pct"] == 0.0
    assert got["simple_over_walk"] == pytest.approx(1.0)
    assert got["planned_over_walk"] == pytest.approx(plans.length_m.sum()
                                                     / plans.shortest_length_m.sum())
    # a policy without plans has only the riders' figures
    write_fake_run(tmp_path, world, "shortest", 1)
    rows = detour_table(find_runs([tmp_path]).runs, world.network_dir)
    assert [r.policy for r in rows] == ["proposed", "shortest"]
    assert math.isnan(rows[1].values["planned_over_walk"].mean)
    assert not math.isnan(rows[1].values["planned_ride_over_direct"].mean)
    assert main(["detours", str(tmp_path), "--network-dir", str(world.network_dir)]) == 0
    # a second proposed variant is its own column, named by the field that tells it apart
    write_fake_run(tmp_path, world, "proposed", 1, matching__alpha=1.3)
    rows = detour_table(find_runs([tmp_path]).runs, world.network_dir)
    assert [(r.policy, r.variant) for r in rows] == [
        ("proposed", "matching.alpha=1.2"), ("proposed", "matching.alpha=1.3"),
        ("shortest", "matching.alpha=1.2")]


def test_a_run_older_than_a_field_groups_with_runs_at_its_default(tmp_path, world):
    """Three shortest runs: one made before demand.min_ride_m existed (its scenario lacks it),
    one at the default 0, one at 3000 m: the first two are one group, the third its own."""
    from cosim.scenario import Scenario
    from cosim.schema import ADDED_FIELD_DEFAULTS

    for dotted, default in ADDED_FIELD_DEFAULTS.items():  # the schema's defaults are the code's
        section, name = dotted.split(".")
        assert getattr(getattr(Scenario(), section), name) == default
    old = write_fake_run(tmp_path, world, "shortest", 1)
    write_fake_run(tmp_path, world, "shortest", 2, demand__min_ride_m=0.0)
    write_fake_run(tmp_path, world, "shortest", 3, demand__min_ride_m=3000.0)
    assert "min_ride_m" not in (old / "scenario.toml").read_text()
    rows = build_table(find_runs([tmp_path]).runs)
    assert sorted((r.seeds, r.variant) for r in rows) == [
        ((1, 2), "demand.min_ride_m=0"), ((3,), "demand.min_ride_m=3000")]


def test_runs_of_two_model_versions_are_flagged(tmp_path, world, caplog):
    """A run without model_version is version 1; mixing versions warns, one version does not."""
    _two_by_two(tmp_path, world)
    caplog.set_level("WARNING", logger="analysis.runs")
    runs = find_runs([tmp_path]).runs
    assert {r.model_version for r in runs} == {1} and "model versions" not in caplog.text
    path = runs[0].path / "summary.json"
    path.write_text(json.dumps({**json.loads(path.read_text()), "model_version": 2}))
    assert sorted(r.model_version for r in find_runs([tmp_path]).runs) == [1, 1, 1, 2]
    assert "2 model versions (1, 2;" in caplog.text
