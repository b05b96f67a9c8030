"""Studies on the 5×5 test grid with a two-worker LocalCluster: run, skip, retry, redo, tune."""

from __future__ import annotations

import csv
import json
import time
from pathlib import Path

import psutil
import pytest

from analysis.sweep_report import report
from analysis.table import crossing
from cosim import MODEL_VERSION, current_version, is_current
from cosim.__main__ import main as cli
from cosim.experiments.sweep import (
    StudyError,
    StudyRun,
    check_tunable,
    field_value,
    load_study,
    run_study,
)
from cosim.experiments.sweep_child import FAULT_ENV


@pytest.fixture(autouse=True)
def no_leaked_processes():
    """Every cluster, worker and run process a test starts has ended when it returns."""
    before = {p.pid for p in psutil.Process().children(recursive=True)}
    yield
    deadline = time.monotonic() + 15
    while True:
        extra = [p for p in psutil.Process().children(recursive=True) if p.pid not in before
                 and "resource_tracker" not in " ".join(_cmdline(p))]
        if not extra or time.monotonic() > deadline:
            break
        time.sleep(0.2)
    assert not extra, [" ".join(_cmdline(p)) for p in extra]


def _cmdline(p: psutil.Process) -> list[str]:
    try:
        return p.cmdline()
    except psutil.Error:
        return []


def write_study(tmp_path, net, grid: str, extra: str = "", name: str = "t") -> object:
    path = tmp_path / f"{name}.toml"
    path.write_text(f"""
name = "{name}"
{extra}
[set]
net = "{net}"
duration_s = 150
"demand.requests_per_hour" = [240]
"background.vehicles_per_hour" = 0
"fleet.size" = 3

{grid}
""")
    return path


UNIFORM_GRID = """
[grid]
"demand.synthetic_uniform" = [true]
policy = ["shortest", "noshare"]
seed = [1, 2]
"""


def rows(out) -> dict[str, dict]:
    with open(out / "study.csv") as fh:
        return {r["run_id"]: r for r in csv.DictReader(fh)}


def mtimes(out) -> dict[str, int]:
    return {p.parent.name: p.stat().st_mtime_ns for p in out.glob("*/summary.json")}


def test_study_runs_every_point_then_a_rerun_skips_them(grid_net, tmp_path, capsys):
    path = write_study(tmp_path, grid_net, UNIFORM_GRID)
    out = tmp_path / "out"
    result = run_study(load_study(path), out, workers=2, progress=False)
    assert result.all_complete and result.executed == 4
    table = rows(out)
    assert len(table) == 4 and {r["status"] for r in table.values()} == {"complete"}
    assert {r["attempts"] for r in table.values()} == {"1"}
    assert {(r["policy"], r["seed"]) for r in table.values()} == {
        ("shortest", "1"), ("shortest", "2"), ("noshare", "1"), ("noshare", "2")}
    for run_id in table:  # each folder is its resolved scenario's run id, as `cosim run` names it
        summary = json.loads((out / run_id / "summary.json").read_text())
        assert summary["status"] == "complete" and summary["requests"] > 0
    doc = json.loads((out / "study.json").read_text())
    assert doc["counts"] == {"complete": 4} and len(doc["points"]) == 4
    # never more runs at once than workers, and both workers took runs
    spans = [json.loads((out / run_id / "sweep.json").read_text()) for run_id in table]
    starts = sorted(s["started_at"] for s in spans)
    assert all(sum(s["started_at"] <= t < s["ended_at"] for s in spans) <= 2 for t in starts)
    assert len({s["worker_pid"] for s in spans}) == 2
    before = mtimes(out)

    assert cli(["sweep", "--config", str(path), "--out", str(out), "--no-progress"]) == 0
    assert mtimes(out) == before  # nothing ran again
    assert {r["attempts"] for r in rows(out).values()} == {"0"}
    printed = capsys.readouterr().out
    assert "4/4 runs complete; 0 executed" in printed and "| shortest | 2/2 |" in printed
    assert (out / "groups.csv").is_file()

    assert cli(["sweep", "--config", str(path), "--out", str(out), "--dry-run"]) == 0
    printed = capsys.readouterr().out
    assert "complete 4 of 4; to run 0" in printed
    assert all(run_id in printed for run_id in table)


def test_a_model_version_outdates_only_the_runs_it_changed(tmp_path):
    """Version 5 changed sumo-meso alone; version 6 both SUMO worlds, but only their runs with a
    request within one edge (a ride from a point to itself); version 7 (the calibrated default
    world) every run of both SUMO worlds. A version-4 paper run stays current, every SUMO run
    before version 7 is outdated; version 6's test on the run folder still says which runs it
    changed (a request within one edge, or no readable requests.csv); nothing is current from
    before version 4 or after today."""
    from cosim import CHANGED_RUNS
    from cosim.experiments.sweep_child import read_status

    assert MODEL_VERSION == 7 and current_version("sumo-meso") == current_version("sumo") == 7
    assert current_version("paper") == 4
    assert not is_current(3, "paper") and not is_current(MODEL_VERSION + 1, "paper")
    header = "request_id,origin_edge,destination_edge,status\n"
    cases = (("sumo-meso", 4, "r1,a,b,completed\n", "outdated", None),
             ("paper", 4, "r1,a,a,completed\n", "complete", None),
             ("sumo", 5, "r1,a,b,completed\nr2,b,c,cancelled\n", "outdated", False),
             ("sumo-meso", 5, "r1,a,b,completed\n", "outdated", False),
             ("sumo", 5, "r1,a,b,completed\nr2,c,c,completed\n", "outdated", True),
             ("sumo-meso", 5, "r1,a,b,completed\nr2,c,c,riding_at_end\n", "outdated", True),
             ("sumo", 5, None, "outdated", True),
             ("sumo", 6, "r1,c,c,zero_length\n", "outdated", True),
             ("sumo", 7, "r1,c,c,zero_length\n", "complete", None),
             ("sumo-meso", 7, "r1,a,b,completed\n", "complete", None))
    for k, (world, version, rows, status, changed_by_6) in enumerate(cases):
        run = tmp_path / f"run{k}"
        run.mkdir()
        (run / "summary.json").write_text(json.dumps(
            {"status": "complete", "model_version": version, "scenario": {"world": world}}))
        if rows is not None:
            (run / "requests.csv").write_text(header + rows)
        assert read_status(run) == status, (world, version, rows)
        assert is_current(version, world) == (status == "complete")
        if changed_by_6 is not None:
            assert CHANGED_RUNS[6](run) is changed_by_6, (world, version, rows)


@pytest.mark.parametrize("path", sorted((Path(__file__).resolve().parent.parent / "studies")
                                         .glob("*.toml")), ids=lambda p: p.stem)
def test_every_committed_study_file_loads(path):
    """The studies the docs cite load (every override a scenario field with a valid value);
    in a ladder every point belongs to a rung, and the rides rungs say what they vary."""
    study = load_study(path)
    assert study.points and study.name == path.stem
    if study.rung_order:
        assert all(study.rungs.get(p.run_id) for p in study.points)
    if path.stem == "rides":
        ride = {p.scenario.demand.min_ride_m for p in study.points}
        assert ride == {0.0, 3000.0, 4500.0, 6000.0} and len(study.rung_order) == 4


def test_the_dry_run_estimate_counts_each_world_at_its_own_cost(grid_net, tmp_path, capsys):
    """Two 3-h points in SUMO and two in the paper world: 2 × (5.5 + 0.4) min."""
    grid = UNIFORM_GRID.replace("seed = [1, 2]", 'seed = [1]\nworld = ["sumo", "paper"]')
    path = write_study(tmp_path, grid_net, grid)
    path.write_text(path.read_text().replace("duration_s = 150", "duration_s = 10800"))
    assert cli(["sweep", "--config", str(path), "--out", str(tmp_path / "out"), "--dry-run"]) == 0
    assert "estimate: 4 runs ≈ 11.8 core-min" in capsys.readouterr().out


def test_a_failing_run_is_retried_once_and_its_error_recorded(grid_net, tmp_path):
    grid = UNIFORM_GRID.replace('["shortest", "noshare"]', '["shortest"]').replace(
        "[1, 2]", "[1]") + """
[[grid]]
"demand.synthetic_uniform" = [false]
"demand.trips_csv" = ["bad/trips.csv"]
policy = ["shortest"]
seed = [1]
"""
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "trips.csv").write_text("a,b\n1,2\n")  # no trip-record columns
    path = write_study(tmp_path, grid_net, grid.replace("[grid]", "[[grid]]", 1))
    out = tmp_path / "out"
    assert cli(["sweep", "--config", str(path), "--out", str(out), "--no-progress"]) == 1
    table = rows(out)
    bad = [r for r in table.values() if r["status"] != "complete"]
    good = [r for r in table.values() if r["status"] == "complete"]
    assert len(bad) == 1 and len(good) == 1 and good[0]["attempts"] == "1"
    assert bad[0]["status"] == "failed" and bad[0]["attempts"] == "2"
    assert "trips.csv has no column 'Stime'" in bad[0]["error"]
    assert "Traceback" not in bad[0]["error"]
    summary = json.loads((out / bad[0]["run_id"] / "summary.json").read_text())
    assert summary["status"] == "failed"
    assert summary["error"].startswith("Traceback") and "has no column" in summary["error"]
    # the relative path was read relative to the study file
    assert summary["scenario"]["demand"]["trips_csv"] == str(tmp_path / "bad/trips.csv")


def test_runs_killed_or_interrupted_are_redone_on_rerun(grid_net, tmp_path, monkeypatch, capsys):
    path = write_study(tmp_path, grid_net, UNIFORM_GRID, extra="retries = 0")
    out = tmp_path / "out"
    monkeypatch.setenv(FAULT_ENV, f"kill-run:{tmp_path / 'fault-marker'}")
    first = run_study(load_study(path), out, workers=2, progress=False)
    monkeypatch.delenv(FAULT_ENV)
    killed = [r for r in first.records.values() if r["status"] != "complete"]
    assert len(killed) == 1 and killed[0]["status"] == "failed"
    assert killed[0]["attempts"] == 1 and "SIGKILL" in killed[0]["error"]  # retries = 0
    assert json.loads((out / killed[0]["run_id"] / "summary.json").read_text())["status"] \
        == "failed"
    # two more runs left as a dead sweep leaves them: "running" (process gone) and "interrupted";
    # the third complete, but by an older model (code that simulated it differently)
    done = sorted(r["run_id"] for r in first.records.values() if r["status"] == "complete")
    assert len(done) == 3
    changes = ({"status": "running"}, {"status": "interrupted"},
               {"model_version": 3})  # version 4 changed every world
    for run_id, change in zip(done, changes, strict=True):
        p = out / run_id / "summary.json"
        summary = json.loads(p.read_text())
        assert summary["model_version"] == MODEL_VERSION
        p.write_text(json.dumps({**summary, **change}))
    before = mtimes(out)
    capsys.readouterr()
    assert cli(["sweep", "--config", str(path), "--out", str(out), "--dry-run"]) == 0
    assert "on disk: dead 1, failed 1, interrupted 1, outdated 1" in capsys.readouterr().out
    cli(["sweep", "--config", str(path), "--out", str(out), "--report"])
    printed = capsys.readouterr().out
    assert f"outdated     {done[2]}" in printed and "older model version" in printed
    assert mtimes(out) == before  # a report runs nothing
    doc = json.loads((out / "study.json").read_text())  # but writes the study's own files
    assert {p["run_id"] for p in doc["points"]} == {p.run_id for p in load_study(path).points}

    second = run_study(load_study(path), out, workers=2, progress=False)
    assert second.all_complete and second.executed == 4
    after = mtimes(out)
    redone = {killed[0]["run_id"], *done}
    assert json.loads((out / done[2] / "summary.json").read_text())["model_version"] \
        == MODEL_VERSION
    for run_id, rec in second.records.items():
        if run_id in redone:
            assert rec["attempts"] == 1 and after[run_id] != before[run_id]
        else:
            assert rec["attempts"] == 0 and after[run_id] == before[run_id]


def test_a_lost_worker_loses_only_its_own_run(grid_net, tmp_path, monkeypatch):
    path = write_study(tmp_path, grid_net, UNIFORM_GRID)
    monkeypatch.setenv(FAULT_ENV, f"kill-worker:{tmp_path / 'fault-marker'}")
    result = run_study(load_study(path), tmp_path / "out", workers=2, progress=False)
    assert result.all_complete
    attempts = sorted(r["attempts"] for r in result.records.values())
    assert attempts == [1, 1, 1, 2]  # the killed worker's run was launched again


TUNE_GRID = """
[grid]
"demand.synthetic_uniform" = [true]
policy = ["proposed"]
"planner.zeta" = [0.5, 1.0]
"planner.eta" = [0.001, 0.01]
seed = [1, 2]
"""


def test_tune_writes_the_grid_the_best_values_and_a_heat_map(grid_net, tmp_path):
    path = write_study(tmp_path, grid_net, TUNE_GRID, extra="[tune]\nmetric = \"answer_rate_pct\"")
    path.write_text(path.read_text().replace("duration_s = 150", "duration_s = 120"))
    out = tmp_path / "out"
    assert cli(["tune", "--config", str(path), "--out", str(out), "--no-progress"]) == 0
    with open(out / "tune.csv") as fh:
        grid_rows = list(csv.DictReader(fh))
    assert [(r["zeta"], r["eta"]) for r in grid_rows] == [
        ("0.5", "0.001"), ("0.5", "0.01"), ("1.0", "0.001"), ("1.0", "0.01")]
    assert {r["complete"] for r in grid_rows} == {"2"}
    assert set(grid_rows[0]) >= {"zeta", "eta", "answer_rate_pct", "ci95"}
    best = json.loads((out / "tune_best.json").read_text())
    assert best["best"]["answer_rate_pct"] == max(float(r["answer_rate_pct"]) for r in grid_rows)
    # each point minus the paper's ζ = 1, η = 0.001, paired by seed, from study.csv by hand
    with open(out / "study.csv") as fh:
        runs = {(r["planner.zeta"], r["planner.eta"], r["seed"]): float(r["answer_rate_pct"])
                for r in csv.DictReader(fh)}
    for r in grid_rows:
        diffs = [runs[r["zeta"], r["eta"], s] - runs["1.0", "0.001", s] for s in ("1", "2")]
        assert float(r["minus_paper_default"]) == pytest.approx(sum(diffs) / 2, abs=1e-9)
    assert float(grid_rows[2]["minus_paper_default"]) == 0.0
    # --report rebuilds the same grid from the runs on disk, running nothing
    (out / "tune.csv").unlink()
    assert cli(["tune", "--config", str(path), "--out", str(out), "--report"]) == 0
    with open(out / "tune.csv") as fh:
        assert list(csv.DictReader(fh)) == grid_rows
    assert (out / "tune_heatmap.png").read_bytes()[:4] == b"\x89PNG"


def test_tune_screen_plans_every_grid_point_without_simulating(grid_net, tmp_path, capsys):
    from cosim.experiments.tune_screen import screen

    grid = TUNE_GRID.replace("seed = [1, 2]", "seed = [1]")
    path = write_study(tmp_path, grid_net, grid)
    path.write_text(path.read_text().replace("duration_s = 150", "duration_s = 3600"))
    df = screen(load_study(path), n_trips=15, hour=0, empty_taxis=2, min_length_m=0.0)
    assert [(r.zeta, r.eta) for r in df.itertuples()] == [(0.5, 0.001), (0.5, 0.01),
                                                          (1.0, 0.001), (1.0, 0.01)]
    assert df.attrs["reference"] == (1.0, 0.001) and (df.trips == 15).all()
    row = df.set_index(["zeta", "eta"])
    assert row.loc[(1.0, 0.001), "same_route_as_reference_pct"] == 100.0
    # p_node = 1 − ζ·exp(−λ/(η n)) grows as η or ζ shrinks, on the same shortest routes
    assert row.loc[(1.0, 0.01), "J_shortest_median"] < row.loc[(1.0, 0.001), "J_shortest_median"]
    assert row.loc[(0.5, 0.01), "J_shortest_median"] >= row.loc[(1.0, 0.01), "J_shortest_median"]
    # the plan is optimal, so never worse than the shortest route, and within α = 1.2
    assert (df.J_median >= df.J_shortest_median).all()
    assert ((df.length_ratio_mean >= 1.0) & (df.length_ratio_mean <= 1.2 + 1e-9)).all()
    # the default screen (second hour, trips of 1 km) finds nothing on 150 s of a tiny grid
    short = write_study(tmp_path, grid_net, grid, name="short")
    assert cli(["tune", "--config", str(short), "--screen", "5"]) == 2
    assert "no request of at least 1000 m in hour 2" in capsys.readouterr().err


def test_tuning_a_study_that_varies_other_fields_is_refused(grid_net, tmp_path):
    path = write_study(tmp_path, grid_net, UNIFORM_GRID.replace(
        "seed = [1, 2]", 'seed = [1]\n"planner.zeta" = [1.0]\n"planner.eta" = [0.001]'))
    with pytest.raises(StudyError, match="tuning varies only planner.zeta, planner.eta and seed"):
        check_tunable(load_study(path))
    assert cli(["tune", "--config", str(path), "--dry-run"]) == 2


@pytest.mark.parametrize("body, message", [
    ('nmae = "x"\n[grid]\nseed = [1]', r"unknown study field nmae"),
    ("[grid]", r"\[grid\] is empty"),
    ('name = "x"', r"no \[grid\] table"),
    ("[grid]\nseed = []", r"grid key seed is an empty list"),
    ("[grid]\nseed = 1", r"grid key seed = 1: expected a list of values"),
    ('[grid]\n"fleet.size" = [3, "many"]',
     r"grid key fleet.size value 'many': scenario field fleet.size = 'many': expected a number"),
    ('[grid]\n"fleet.size" = ["3"]', r"grid key fleet.size = '3': expected a number"),
    ('[grid]\n"fleet.size" = [0]',
     r"grid key fleet.size value 0: scenario field fleet.size = 0: expected at least 1 taxi"),
    ('[grid]\n"demand.synthetic_uniform" = ["yes"]',
     r"grid key demand.synthetic_uniform = 'yes': expected true or false"),
    ('[grid]\npolicy = ["greedy"]', r"grid key policy value 'greedy'.*expected one of proposed"),
    ('[grid]\n"fleet.seats" = [2]', r"unknown scenario field fleet.seats"),
    ('[set]\nseed = 1\n[grid]\nseed = [1, 2]', r"grid key seed is also in \[set\]"),
    ('[set]\n"matching.alpha" = 0.5\n[grid]\nseed = [1]',
     r"\[set\]: scenario field matching.alpha = 0.5: expected a detour factor >= 1"),
    ('scenario = "nope.toml"\n[grid]\nseed = [1]', r"scenario file .*nope.toml not found"),
    ('retries = -1\n[grid]\nseed = [1]', r"study field retries = -1: expected a whole number"),
    ("[grid\nseed = [1]", r"is not valid TOML"),
])
def test_bad_study_files_are_refused_clearly(tmp_path, body, message):
    path = tmp_path / "bad.toml"
    path.write_text(body)
    with pytest.raises(StudyError, match=message):
        load_study(path)


def test_bad_study_at_the_command_line_exits_2(tmp_path, capsys):
    path = tmp_path / "bad.toml"
    path.write_text("[grid]\nseed = []")
    assert cli(["sweep", "--config", str(path)]) == 2
    assert "grid key seed is an empty list" in capsys.readouterr().err


def test_grid_tables_are_a_union_and_duplicates_run_once(tmp_path):
    path = tmp_path / "u.toml"
    path.write_text("""
[[grid]]
policy = ["proposed", "noshare"]
seed = [1, 2]
[[grid]]
policy = ["noshare"]
fleet.size = [100, 120]
seed = [1, 2]
""")
    study = load_study(path)
    assert len(study.points) == 6 and study.duplicates == 2  # noshare at fleet 100 twice
    assert study.keys == ("policy", "seed", "fleet.size")
    assert set(study.varied()) == {"policy", "seed", "fleet.size"}
    assert len({p.run_id for p in study.points}) == 6


def test_fleet_report_finds_the_fleet_that_matches(tmp_path):
    path = tmp_path / "f.toml"
    path.write_text("""
[[grid]]
policy = ["proposed"]
seed = [1, 2, 3]
[[grid]]
policy = ["noshare"]
"fleet.size" = [100, 110, 120, 130]
seed = [1, 2, 3]
""")
    study = load_study(path)
    result = StudyRun(study, tmp_path / "out")
    result.out.mkdir()
    rates = {("proposed", 100): 81.0, ("noshare", 100): 72.0, ("noshare", 110): 76.0,
             ("noshare", 120): 80.0, ("noshare", 130): 84.0}
    for k, p in enumerate(study.points):
        v = {key: field_value(p.scenario, key) for key in study.keys}
        rate = rates[(v["policy"], v["fleet.size"])] + (k % 3 - 1) * 0.5
        result.records[p.run_id] = {"run_id": p.run_id, "status": "complete", "values": v,
                                    "overrides": p.label(), "error": "", "attempts": 1,
                                    "answer_rate_pct": rate, "run_dir": str(tmp_path)}
    text = report(result)
    match = json.loads((result.out / "fleet_match.json").read_text())["matches"][0]
    assert match["policy"] == "noshare" and match["matches"] == "proposed"
    assert match["fleet"] == pytest.approx(122.5) and match["increase_pct"] == pytest.approx(22.5)
    assert "noshare reaches proposed's answer rate" in text and not match["at_or_below_smallest"]
    assert (result.out / "fleet.png").read_bytes()[:4] == b"\x89PNG"
    # noshare already above proposed at its smallest fleet: a bound, not a crossing
    for r in result.records.values():
        if r["values"]["policy"] == "noshare":
            r["answer_rate_pct"] += 20.0
    text = report(result)
    match = json.loads((result.out / "fleet_match.json").read_text())["matches"][0]
    assert match["at_or_below_smallest"] and match["fleet"] == 100
    assert "already at its smallest fleet, 100 taxis" in text


def test_crossing():
    assert crossing([100, 110], [70.0, 80.0], 75.0) == pytest.approx(105.0)
    assert crossing([100, 110], [70.0, 80.0], 90.0) is None
    assert crossing([100, 110], [70.0, 80.0], 60.0) == 100.0


def test_rung_labels_follow_their_grids_and_a_shared_point_is_on_both(tmp_path):
    path = tmp_path / "a.toml"
    path.write_text("""
[[grid]]
rung = "fixed speed"
policy = ["proposed", "shortest"]
seed = [1, 2]
[[grid]]
rung = "fixed speed"
policy = ["noshare"]
"fleet.size" = [90, 110]
seed = [1, 2]
[[grid]]
rung = "alpha 1.3"
policy = ["proposed"]
"matching.alpha" = [1.2, 1.3]
seed = [1]
""")
    study = load_study(path)
    assert study.rung_order == ("fixed speed", "alpha 1.3")
    by_rungs = {}
    for p in study.points:
        by_rungs.setdefault(study.rungs[p.run_id], []).append(p)
    assert len(by_rungs[("fixed speed",)]) == 4 + 4 - 1  # proposed α 1.2 seed 1 is shared
    assert len(by_rungs[("fixed speed", "alpha 1.3")]) == 1
    assert len(by_rungs[("alpha 1.3",)]) == 1
    for bad in ('rung = ["x"]', 'rung = "../x"', 'rung = ""  \nrung2 = 1'):
        path.write_text(f"[[grid]]\n{bad}\nseed = [1]\n")
        with pytest.raises(StudyError, match="rung|rung2"):
            load_study(path)


def test_settings_a_policy_never_reads_do_not_make_another_run(tmp_path):
    path = tmp_path / "p.toml"
    path.write_text("""
[grid]
policy = ["proposed", "shortest", "noshare"]
"planner.budget_factor" = [1.1, 1.2]
"matching.detour_rule" = ["cumulative", "remaining"]
seed = [1]
""")
    study = load_study(path)
    by_policy = {}
    for p in study.points:
        by_policy[field_value(p.scenario, "policy")] = by_policy.get(
            field_value(p.scenario, "policy"), 0) + 1
    # proposed reads both, shortest only the detour rule, noshare neither
    assert by_policy == {"proposed": 4, "shortest": 2, "noshare": 1}
    assert study.duplicates == 12 - 7
