"""A hostile user: bad values, bad files, signals, a full disk, concurrent runs, path escapes.

Every case asserts its exact outcome: a one-line ``error: …`` on stderr with exit code 2 (no
traceback), a consistent ``interrupted`` or ``failed`` summary, or a refusal; and that nothing
outside the run's own folder changed (a snapshot of the parent folder before and after). Most
cases call a command in-process and never start SUMO; the SUMO ones use the 5×5 test grid and a
minute or two of simulated time.
"""

from __future__ import annotations

import hashlib
import json
import os
import resource
import signal
import subprocess
import sys
import time
from pathlib import Path

import psutil
import pytest

from analysis.__main__ import main as analysis_main
from cosim import MODEL_VERSION
from cosim.__main__ import main as cosim_main
from cosim.scenario import DEFAULT_SCENARIO, Scenario, load_scenario
from planner.bench import main as bench_main
from sumo_net.__main__ import main as sumo_net_main

GRID_SET = ["--set", "demand.synthetic_uniform=true", "--set", "background.vehicles_per_hour=0",
            "--set", "demand.requests_per_hour=[600]"]
SHORT = ["--fleet", "2", "--policy", "shortest", "--no-progress", *GRID_SET]


# ----------------------------------------------------------------------------- helpers

def snapshot(root: Path, skip: Path | None = None) -> dict[str, tuple]:
    """Every file and folder under ``root`` (except ``skip`` and below): kind, size, mtime, hash."""
    out = {}
    for dirpath, dirnames, filenames in os.walk(root):
        d = Path(dirpath)
        if skip is not None and (d == skip or skip in d.parents):
            dirnames[:] = []
            continue
        for name in dirnames:
            p = d / name
            if skip is None or p != skip:
                out[str(p.relative_to(root))] = ("dir",)
        for name in filenames:
            p = d / name
            st = p.stat()
            out[str(p.relative_to(root))] = ("file", st.st_size, st.st_mtime_ns,
                                             hashlib.sha256(p.read_bytes()).hexdigest())
    return out


def call(main, argv, capsys) -> tuple[int, str, str]:
    """Run a command's ``main`` in-process: exit code, stdout, stderr."""
    capsys.readouterr()
    try:
        rc = main([str(a) for a in argv])
    except SystemExit as exc:  # argparse
        rc = exc.code
    out, err = capsys.readouterr()
    return rc, out, err


def assert_one_line_error(rc: int, err: str, *needles: str) -> str:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert rc == 2, (rc, err)
    assert len(lines) == 1 and lines[0].startswith("error:"), err
    assert "Traceback" not in err
    for n in needles:
        assert n in lines[0], (n, lines[0])
    return lines[0]


def summary_of(run_dir: Path) -> dict:
    return json.loads((run_dir / "summary.json").read_text())


def only_run_dir(out: Path) -> Path:
    dirs = [p for p in out.iterdir() if p.is_dir()]
    assert len(dirs) == 1, dirs
    return dirs[0]


@pytest.fixture
def world(tmp_path):
    """A parent folder with a bystander file and folder, the runs folder inside it."""
    (tmp_path / "bystander.txt").write_text("do not touch\n")
    (tmp_path / "keep").mkdir()
    (tmp_path / "keep" / "data.csv").write_text("a,b\n1,2\n")
    return tmp_path


# ----------------------------------------------------------------------------- bad values

BAD_VALUES = [
    # wrong type
    ("duration_s=abc", "duration_s = 'abc'"),
    ("fleet.size=2.5", "fleet.size = 2.5: expected a whole number"),
    ("fleet.size=many", "fleet.size = 'many'"),
    ("demand.synthetic_uniform=maybe", "demand.synthetic_uniform = 'maybe': expected true or false"),
    ("demand.requests_per_hour=[a]", "demand.requests_per_hour[0] = 'a'"),
    ("fleet=3", "fleet = '3': expected a table"),
    # negative
    ("fleet.size=-1", "fleet.size = -1"),
    ("duration_s=-10", "duration_s = -10.0"),
    ("matching.max_pool_s=-1", "matching.max_pool_s = -1.0"),
    ("fleet.pickup_duration_s=-1", "fleet.pickup_duration_s = -1.0"),
    ("seed=-1", "seed = -1"),
    ("demand.requests_per_hour=[-5]", "demand.requests_per_hour"),
    # zero
    ("fleet.size=0", "fleet.size = 0: expected at least 1 taxi"),
    ("duration_s=0", "duration_s = 0.0"),
    ("step_length_s=0", "step_length_s = 0.0"),
    ("matching.max_wait_s=0", "matching.max_wait_s = 0.0"),
    ("planner.eta=0", "planner.eta = 0.0"),
    ("planner.time_limit_s=0", "planner.time_limit_s = 0.0"),
    # infinite
    ("matching.alpha=inf", "matching.alpha = inf: expected a finite number"),
    ("matching.max_wait_s=inf", "matching.max_wait_s = inf: expected a finite number"),
    ("duration_s=inf", "duration_s = inf"),
    ("record_interval_s=inf", "record_interval_s = inf"),
    ("travel_time.sample_period_s=inf", "travel_time.sample_period_s = inf"),
    ("fleet.dropoff_duration_s=-inf", "fleet.dropoff_duration_s = -inf"),
    ("background.vehicles_per_hour=inf", "background.vehicles_per_hour = inf"),
    # not a number
    ("matching.alpha=nan", "matching.alpha = nan: expected a finite number"),
    ("matching.max_pool_s=nan", "matching.max_pool_s = nan"),
    ("record_interval_s=nan", "record_interval_s = nan"),
    ("travel_time.smoothing_window_s=nan", "travel_time.smoothing_window_s = nan"),
    ("demand.requests_per_hour=[nan]", "demand.requests_per_hour[0] = nan"),
    ("fleet.pickup_duration_s=nan", "fleet.pickup_duration_s = nan"),
    ("demand.start_hour=nan", "demand.start_hour = nan"),
    # out of range
    ("seed=99999999999", "seed = 99999999999: expected an integer in [0, 2147483647]"),
    ("matching.alpha=0.9", "matching.alpha = 0.9"),
    ("matching.alpha=11", "matching.alpha = 11.0"),
    ("demand.share_probability=1.5", "demand.share_probability = 1.5"),
    ("demand.start_hour=24", "demand.start_hour = 24.0"),
    ("demand.slot_minutes=7", "demand.slot_minutes = 7: expected 15, 30 or 60"),
    ("fleet.capacity=3", "fleet.capacity = 3"),
    ("planner.zeta=2", "planner.zeta = 2.0"),
    ("demand.requests_per_hour=[1e9]", "demand.requests_per_hour"),
    ("step_length_s=10", "step_length_s = 10.0"),
    ("duration_s=1e9", "duration_s = 1000000000.0"),
    ("record_interval_s=0.5", "record_interval_s = 0.5: expected at least one step"),
    ("background.vehicles_per_hour=5", "background.vehicles_per_hour = 5.0: expected 0 with "
                                       "demand.synthetic_uniform"),
    # unknown field, unknown policy or mode
    ("fleet.seats=3", "unknown scenario field fleet.seats"),
    ("foo=1", "unknown scenario field foo"),
    ("nosuch.x=1", "unknown scenario field nosuch"),
    ("policy=greedy", "policy = 'greedy': expected one of proposed, proposed-aware, shortest, "
                       "noshare"),
    ("travel_time.mode=fast", "travel_time.mode = 'fast'"),
    ("fleet.idle=park", "fleet.idle = 'park'"),
    ("planner.backend=cplex", "planner.backend = 'cplex'"),
    ("planner.objective=best", "planner.objective = 'best'"),
    ("fleet.size", "override 'fleet.size': expected FIELD=VALUE"),
    # names that would leave --out, and other paths SUMO cannot take
    ("name=../x", "name = '../x': expected a folder name matching"),
    ("name=/tmp/abs", "name = '/tmp/abs'"),
    ("name=a/b", "name = 'a/b'"),
    ("name=.hidden", "name = '.hidden'"),
    ("name=", "name = ''"),
    ("name=a b", "name = 'a b'"),
    ("name=" + "x" * 65, "name = 'xxxx"),
    ("net=/tmp/a,b.net.xml", "net = '/tmp/a,b.net.xml': expected a path without ','"),
]


@pytest.mark.parametrize("override, message", BAD_VALUES, ids=[o for o, _ in BAD_VALUES])
def test_bad_scenario_value_is_one_line_error(override, message, world, capsys):
    before = snapshot(world)
    # a missing network: should a bad value get through, the run still cannot start
    safe = ["--set", f"net={world / 'missing.net.xml'}", "--set", "demand.synthetic_uniform=true",
            "--set", "background.vehicles_per_hour=0"]
    rc, _, err = call(cosim_main, ["run", "--out", world / "runs", *safe, "--set", override],
                      capsys)
    assert_one_line_error(rc, err, message)
    assert snapshot(world) == before  # nothing written, not even the runs folder


@pytest.mark.parametrize("argv, message", [
    (["run", "--policy", "greedy"], "scenario field policy = 'greedy': expected one of proposed"),
    (["run", "--fleet", "abc"], "argument --fleet: invalid int value: 'abc'"),
    (["run", "--seed", "1.5"], "argument --seed: invalid int value: '1.5'"),
    (["run", "--duration", "nan"], "duration_s = nan: expected a finite number"),
    (["nosuch"], "invalid choice: 'nosuch'"),
    (["compare", "--workers", "0"], "--workers 0: expected at least 1 process"),
    (["bench", "--repeat", "0"], "--repeat 0: expected at least 1"),
    (["bench", "--scale", "--scale-fleets", "100,x"], "--scale-fleets 100,x: expected fleet"),
    (["bench", "--scale", "--scale-fleets", "0"], "--scale-fleets 0: expected fleet sizes"),
    (["bench", "--world", "paper"], "bench --world paper: the paper world has no bare SUMO"),
    (["calibrate", "--volumes", "nan,1"], "--volumes 'nan,1': expected volumes in [0, 1e6]"),
    (["calibrate", "--volumes", "-5"], "--volumes '-5'"),
    (["sweep", "--config", DEFAULT_SCENARIO, "--workers", "0"], "--workers 0"),
], ids=lambda v: "_".join(map(str, v)) if isinstance(v, list) else None)
def test_bad_command_line_value_is_one_line_error(argv, message, world, capsys):
    before = snapshot(world)
    rc, _, err = call(cosim_main, [*argv[:1], "--out", world / "runs", *argv[1:]]
                      if argv[0] in ("run", "compare", "calibrate") else argv, capsys)
    assert_one_line_error(rc, err, message)
    assert snapshot(world) == before


@pytest.mark.parametrize("main, argv, message", [
    (bench_main, ["--alpha", "nan"], "--alpha nan: expected a detour factor in [1, 10]"),
    (bench_main, ["--time-limit", "inf"], "--time-limit inf"),
    (bench_main, ["--trips", "0"], "--trips 0"),
    (bench_main, ["--seed", "-1"], "--seed -1"),
    (sumo_net_main, ["nosuch"], "invalid choice: 'nosuch'"),
    (analysis_main, ["table"], "the following arguments are required: RUN_DIR"),
], ids=["bench-alpha-nan", "bench-time-limit-inf", "bench-trips-0", "bench-seed-negative",
        "sumo_net-unknown-command", "analysis-no-run-dir"])
def test_bad_values_of_the_other_commands(main, argv, message, world, capsys):
    before = snapshot(world)
    rc, _, err = call(main, argv, capsys)
    assert_one_line_error(rc, err, message)
    assert snapshot(world) == before


@pytest.mark.parametrize("argv, message", [
    (["requests", "--seed", "-5", "--out", "x.csv"], "argument --seed: '-5' is not a finite int"),
    (["requests", "--seed", "1", "--share-probability", "2", "--out", "x.csv"],
     "argument --share-probability: '2'"),
    (["background", "--vehicles-per-hour", "nan", "--seed", "1"],
     "argument --vehicles-per-hour: 'nan' is not a finite float"),
    (["build", "--requests-per-hour", "inf"], "argument --requests-per-hour: 'inf'"),
], ids=["seed-negative", "share-2", "vph-nan", "rph-inf"])
def test_bad_values_of_the_demand_command(argv, message, world, capsys, monkeypatch):
    from cosim.demand.__main__ import main as demand_main

    monkeypatch.chdir(world)
    before = snapshot(world)
    rc, _, err = call(demand_main, argv, capsys)
    assert_one_line_error(rc, err, message)
    assert snapshot(world) == before


def test_empty_scenario_file_means_the_documented_defaults(tmp_path):
    (tmp_path / "empty.toml").write_text("")
    assert load_scenario(tmp_path / "empty.toml") == Scenario() == load_scenario(DEFAULT_SCENARIO)


# ----------------------------------------------------------------------------- bad files

def _bad_file(tmp_path: Path, kind: str) -> Path:
    p = tmp_path / f"input-{kind}"
    if kind == "missing":
        return p
    if kind == "directory":
        p.mkdir()
    elif kind == "empty":
        p.write_bytes(b"")
    elif kind == "garbage":
        p.write_bytes(bytes(range(256)) * 4)
    elif kind == "truncated-toml":
        p.write_text('name = "x"\n[fleet\nsize = ')
    elif kind == "truncated-xml":
        p.write_text('<?xml version="1.0"?>\n<net version="1.20"><edge id="a" from="')
    elif kind == "wrong-columns":
        p.write_text("a,b\n1,2\n")
    return p


@pytest.mark.parametrize("kind, message", [
    ("missing", "not found"), ("directory", "is a directory"),
    ("garbage", "is not valid TOML"), ("truncated-toml", "is not valid TOML"),
])
def test_bad_scenario_file(kind, message, world, capsys):
    path = _bad_file(world, kind)
    before = snapshot(world)
    rc, _, err = call(cosim_main, ["run", "--config", path, "--out", world / "runs"], capsys)
    assert_one_line_error(rc, err, f"scenario file {path}", message)
    assert snapshot(world) == before


@pytest.mark.parametrize("kind, message", [
    ("missing", "not found (scenario field net)"), ("directory", "is a directory"),
    ("empty", "cannot read SUMO network"), ("garbage", "cannot read SUMO network"),
    ("truncated-xml", "cannot read SUMO network"),
])
def test_bad_network_file(kind, message, world, capsys):
    path = _bad_file(world, kind)
    before = snapshot(world)
    rc, _, err = call(cosim_main, ["run", "--net", path, "--out", world / "runs", *SHORT],
                      capsys)
    assert_one_line_error(rc, err, str(path), message)
    assert snapshot(world) == before


@pytest.mark.parametrize("kind, message", [
    ("missing", "not found"), ("directory", "is a directory"), ("empty", "is empty"),
    ("garbage", "is not a readable CSV file"), ("wrong-columns", "has no column 'Stime'"),
])
def test_bad_trip_file_fails_the_run_in_one_line(kind, message, grid_net, world, capsys):
    """Found during set-up, after the run folder exists: one line, and the summary says failed."""
    path = _bad_file(world, kind)
    out = world / "runs"
    before = snapshot(world)
    rc, _, err = call(cosim_main, ["run", "--net", grid_net, "--out", out, "--fleet", "2",
                                   "--no-progress", "--set", f"demand.trips_csv={path}",
                                   "--set", "background.vehicles_per_hour=0"], capsys)
    assert_one_line_error(rc, err, message)
    run_dir = only_run_dir(out)
    s = summary_of(run_dir)
    assert s["status"] == "failed" and s["phase"] == "setup" and message in s["error"]
    assert snapshot(world, skip=out) == {k: v for k, v in before.items()}


@pytest.mark.parametrize("kind, message", [
    ("directory", "PROVENANCE.md not found"), ("missing", "not found"),
])
def test_bad_data_folder(kind, message, world, capsys):
    data = _bad_file(world, kind)
    before = snapshot(world)
    rc, _, err = call(sumo_net_main, ["build", "--data-dir", data, "--out", world / "net"],
                      capsys)
    assert_one_line_error(rc, err, message)
    assert snapshot(world) == before


def test_garbage_data_file(tiny_data, world, capsys):
    from tests.conftest import write_provenance

    (tiny_data / "NODES.mat").write_bytes(b"\x00garbage" * 100)
    write_provenance(tiny_data, ["NODES.mat", "LINKS.mat"])
    before = snapshot(world)
    rc, _, err = call(sumo_net_main, ["build", "--data-dir", tiny_data, "--out", world / "net"],
                      capsys)
    assert_one_line_error(rc, err, "NODES.mat")
    assert snapshot(world) == before


STUDY_BASE = """
[set]
duration_s = 60
"background.vehicles_per_hour" = 0
"demand.synthetic_uniform" = true
"""


@pytest.mark.parametrize("body, message", [
    ('name = "../x"\n' + STUDY_BASE + "[grid]\nseed = [1]\n", "study field name = '../x'"),
    ('name = "/tmp/x"\n' + STUDY_BASE + "[grid]\nseed = [1]\n", "study field name = '/tmp/x'"),
    ('name = ".."\n' + STUDY_BASE + "[grid]\nseed = [1]\n", "study field name = '..'"),
    ("timeout_s = inf\n" + STUDY_BASE + "[grid]\nseed = [1]\n", "study field timeout_s = inf"),
    ("timeout_s = nan\n" + STUDY_BASE + "[grid]\nseed = [1]\n", "study field timeout_s = nan"),
    ("retries = -1\n" + STUDY_BASE + "[grid]\nseed = [1]\n", "study field retries = -1"),
    ("retries = 1.5\n" + STUDY_BASE + "[grid]\nseed = [1]\n", "study field retries = 1.5"),
    (STUDY_BASE + "[grid]\n\"matching.alpha\" = [nan]\n",
     "matching.alpha = nan: expected a finite number"),
    (STUDY_BASE + "[grid]\nseed = [1, -3]\n", "grid key seed value -3"),
    (STUDY_BASE + "[grid]\n\"fleet.seats\" = [1]\n", "unknown scenario field fleet.seats"),
    (STUDY_BASE + "[grid]\nseed = [1]\n[tune]\nmetric = \"nosuch\"\n", "metric = 'nosuch'"),
    (STUDY_BASE + '[grid]\nnet = ["missing.net.xml"]\n', "file not found"),
    ('scenario = "missing.toml"\n' + STUDY_BASE + "[grid]\nseed = [1]\n", "not found"),
    ("", "no [grid] table"),
    (STUDY_BASE + "[grid\nseed = [1]\n", "is not valid TOML"),
], ids=["name-dotdot-x", "name-absolute", "name-dotdot", "timeout-inf", "timeout-nan",
        "retries-negative", "retries-float", "grid-nan", "grid-negative-seed",
        "grid-unknown-field", "tune-unknown-metric", "grid-missing-net", "missing-scenario",
        "empty-study", "truncated-study"])
def test_bad_study_file(body, message, world, capsys):
    path = world / "study.toml"
    path.write_text(body)
    before = snapshot(world)
    rc, _, err = call(cosim_main, ["sweep", "--config", path, "--out", world / "out",
                                   "--no-progress"], capsys)
    assert_one_line_error(rc, err, message)
    assert snapshot(world) == before


@pytest.mark.parametrize("kind", ["missing", "directory", "garbage"])
def test_bad_study_path(kind, world, capsys):
    path = _bad_file(world, kind)
    before = snapshot(world)
    rc, _, err = call(cosim_main, ["tune", "--config", path, "--dry-run"], capsys)
    assert_one_line_error(rc, err, f"study {path}")
    assert snapshot(world) == before


# ------------------------------------------------------------------- analysis of broken runs

@pytest.fixture(scope="module")
def fake_runs(tmp_path_factory):
    """A measured and an mfd run of one seed (what mfd-compare pairs), and their world."""
    from analysis import fakeruns

    root = tmp_path_factory.mktemp("fake")
    w = fakeruns.write_fake_world(root)
    return w, [fakeruns.write_fake_run(root / "runs", w, "proposed", 1, mode=m)
               for m in ("measured", "mfd")]


def _copy_runs(runs: list[Path], dest: Path) -> list[Path]:
    import shutil

    return [Path(shutil.copytree(r, dest / "runs" / r.name)) for r in runs]


@pytest.mark.parametrize("damage, command, message", [
    ("truncate network.csv", "mfd-compare", "network.csv is truncated"),
    ("text in network.csv", "mfd-compare", "column space_mean_speed_mps row 2 = 'fast'"),
    ("empty requests.csv", "detours", "requests.csv is empty"),
    ("text in requests.csv", "detours", "column ride_distance_m row 2 = 'far'"),
    ("text in summary", "table", "field answer_rate_pct = 'high': expected a number"),
    ("bool in summary", "table", "field avg_wait_s = True: expected a number"),
    ("drop a column", "mfd-compare", "lacks the column(s) planner_speed_mps"),
], ids=["truncated", "non-numeric", "empty", "non-numeric-requests", "summary-text",
        "summary-bool", "missing-column"])
def test_analysis_refuses_broken_records(damage, command, message, fake_runs, tmp_path,
                                         capsys):
    w, originals = fake_runs
    runs = _copy_runs(originals, tmp_path)
    run = runs[0]
    net = run / "network.csv"
    if damage == "truncate network.csv":
        net.write_bytes(net.read_bytes()[:-7])
    elif damage in ("text in network.csv", "text in requests.csv"):
        path, col, text = ((net, "space_mean_speed_mps", "fast") if "network" in damage
                           else (run / "requests.csv", "ride_distance_m", "far"))
        lines = path.read_text().splitlines()
        head = lines[0].split(",")
        row = lines[2].split(",")
        row[head.index(col)] = text
        lines[2] = ",".join(row)
        path.write_text("\n".join(lines) + "\n")
    elif damage == "empty requests.csv":
        (run / "requests.csv").write_text("")
    elif damage in ("text in summary", "bool in summary"):
        s = summary_of(run)
        s.update({"answer_rate_pct": "high"} if damage == "text in summary"
                 else {"avg_wait_s": True})
        (run / "summary.json").write_text(json.dumps(s))
    elif damage == "drop a column":
        import pandas as pd

        pd.read_csv(net).drop(columns="planner_speed_mps").to_csv(net, index=False)
    before = snapshot(tmp_path)
    argv = [command, *runs] + (["--network-dir", w.network_dir] if command == "detours" else [])
    rc, _, err = call(analysis_main, argv, capsys)
    assert_one_line_error(rc, err, message)
    assert snapshot(tmp_path) == before


@pytest.mark.parametrize("damage, message", [
    ("truncate", "network.csv is truncated"),
    ("text", "column accumulation_veh row 1 = 'lots'"),
    ("missing", "network.csv not found"),
])
def test_fit_mfd_refuses_broken_records(damage, message, fake_runs, tmp_path, capsys):
    run = _copy_runs(fake_runs[1], tmp_path)[0]
    net = run / "network.csv"
    if damage == "truncate":
        net.write_bytes(net.read_bytes()[:-3])
    elif damage == "text":
        lines = net.read_text().splitlines()
        head = lines[0].split(",")
        row = lines[1].split(",")
        row[head.index("accumulation_veh")] = "lots"
        lines[1] = ",".join(row)
        net.write_text("\n".join(lines) + "\n")
    else:
        net.unlink()
    rc, _, err = call(cosim_main, ["fit-mfd", run], capsys)
    assert_one_line_error(rc, err, message)


# ----------------------------------------------------------------------------- output folders

def test_out_is_a_file(world, grid_net, capsys):
    target = world / "bystander.txt"
    before = snapshot(world)
    rc, _, err = call(cosim_main, ["run", "--net", grid_net, "--out", target, *SHORT], capsys)
    assert_one_line_error(rc, err, f"output folder {target} is a file")
    rc, _, err = call(cosim_main, ["sweep", "--config", DEFAULT_SCENARIO.parent.parent
                                   / "studies" / "tune.toml", "--out", target, "--dry-run"],
                      capsys)
    assert_one_line_error(rc, err, f"output folder {target} is a file")
    rc, _, err = call(sumo_net_main, ["build", "--out", target], capsys)
    assert_one_line_error(rc, err, f"output folder {target} is a file")
    assert snapshot(world) == before


def test_out_with_a_comma(world, grid_net, capsys):
    before = snapshot(world)
    rc, _, err = call(cosim_main, ["run", "--net", grid_net, "--out", world / "a,b", *SHORT],
                      capsys)
    assert_one_line_error(rc, err, "contains ','")
    assert snapshot(world) == before


def test_network_build_never_empties_a_foreign_folder(world, capsys):
    """`sumo_net build --out DIR` and `planner.bench --net DIR` used to delete DIR's contents."""
    before = snapshot(world)
    rc, _, err = call(sumo_net_main, ["build", "--out", world / "keep"], capsys)
    assert_one_line_error(rc, err, "is not empty and holds no earlier build")
    rc, _, err = call(bench_main, ["--net", world / "keep", "--trips", "1"], capsys)
    assert_one_line_error(rc, err, "is not empty and holds no earlier build")
    assert snapshot(world) == before


def test_make_clean_keeps_the_runs(tmp_path):
    """`make clean` used to delete runs/ with the build: hours of studies in one command."""
    import shutil

    root = Path(__file__).resolve().parent.parent
    shutil.copy(root / "Makefile", tmp_path / "Makefile")
    for path in ("runs/study/run1/summary.json", "build/cache/x.npy", "cosim/__pycache__/a.pyc"):
        (tmp_path / path).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / path).write_text("x")
    subprocess.run(["make", "clean"], cwd=tmp_path, check=True, capture_output=True)
    assert (tmp_path / "runs/study/run1/summary.json").read_text() == "x"
    assert not (tmp_path / "build").exists() and not (tmp_path / "cosim/__pycache__").exists()


def test_rebuild_replaces_only_the_builds_own_files(tiny_data, tmp_path, capsys):
    out = tmp_path / "net"
    assert call(sumo_net_main, ["build", "--data-dir", tiny_data, "--out", out], capsys)[0] == 0
    (out / "notes.txt").write_text("mine\n")
    assert call(sumo_net_main, ["build", "--data-dir", tiny_data, "--out", out], capsys)[0] == 0
    assert (out / "notes.txt").read_text() == "mine\n"
    assert (out / "shenzhen.net.xml.gz").is_file() and (out / "edges.csv").is_file()


def test_name_traversal_in_a_scenario_file_writes_nothing(world, grid_net, capsys):
    config = world / "evil.toml"
    config.write_text(f'name = "../../escaped"\nnet = "{grid_net}"\n')
    before = snapshot(world)
    rc, _, err = call(cosim_main, ["run", "--config", config, "--out", world / "runs"], capsys)
    assert_one_line_error(rc, err, "name = '../../escaped'")
    assert snapshot(world) == before
    assert not (world.parent / "escaped").exists()


def test_sweep_leaves_a_foreign_folder_at_a_runs_place_alone(tmp_path):
    from cosim.experiments.sweep_child import execute_run

    run_dir = tmp_path / "out" / "t-shortest-s1-0123456789"
    run_dir.mkdir(parents=True)
    (run_dir / "precious.txt").write_text("mine\n")
    before = snapshot(tmp_path / "out" / run_dir.name)
    res = execute_run({"run_id": run_dir.name, "run_dir": str(run_dir),
                       "scenario_toml": "", "timeout_s": 0})
    assert res["status"] == "failed" and "is not a run folder" in res["error"]
    assert snapshot(tmp_path / "out" / run_dir.name) == before


# ------------------------------------------------------------- the sweep's redo of a run

#: a version older than 4, the last that changed every world: its runs are outdated whatever
#: they hold
OUTDATED_VERSION = 3


def _fake_run_folder(path: Path, status: str, version: int = MODEL_VERSION) -> Path:
    path.mkdir(parents=True)
    (path / "scenario.toml").write_text('name = "t"\n')
    (path / "summary.json").write_text(json.dumps({"status": status, "model_version": version}))
    return path


@pytest.mark.parametrize("old, new, kept", [
    ("outdated", "failed", "old"), ("outdated", "interrupted", "old"),
    ("outdated", "complete", "new"), ("failed", "failed", "new"), (None, "failed", "new"),
    ("running", "complete", "new"),
])
def test_sweep_installs_a_redo_without_losing_a_complete_run(old, new, kept, tmp_path):
    from cosim.experiments.sweep_child import _install, read_status

    out = tmp_path / "out"
    run_dir = out / "t-shortest-s1-0123456789"
    if old == "outdated":
        _fake_run_folder(run_dir, "complete", OUTDATED_VERSION)
    elif old is not None:
        _fake_run_folder(run_dir, old)
    work = _fake_run_folder(out / ".sweep" / "new" / run_dir.name, new)
    status, note_first, note_last = _install(run_dir, work, new, None)
    assert status == new and not note_last
    if kept == "old":
        assert read_status(run_dir) == "outdated"
        assert "was kept" in note_first
        assert summary_of(out / ".sweep" / "failed" / run_dir.name)["status"] == new
    else:
        assert summary_of(run_dir)["status"] == new and not note_first
    assert not work.exists() and not (out / ".sweep" / "old" / run_dir.name).exists()


def test_a_redo_of_a_run_linked_in_from_another_study_replaces_the_link_only(tmp_path):
    """A study may link a run of another study into its folder (same run id, as the ladder's
    "sumo as today" rung does): redoing it there replaces the link with the new run and leaves
    the other study's folder as it was (it used to fail the install: rmtree on a link)."""
    from cosim.experiments.sweep_child import _install

    other = _fake_run_folder(tmp_path / "other" / "t-shortest-s1-0123456789", "complete",
                             OUTDATED_VERSION)
    before = snapshot(other)
    out = tmp_path / "out"
    out.mkdir()
    run_dir = out / other.name
    run_dir.symlink_to(Path("..") / "other" / other.name)
    work = _fake_run_folder(out / ".sweep" / "new" / run_dir.name, "complete")
    assert _install(run_dir, work, "complete", None) == ("complete", "", "")
    assert not run_dir.is_symlink() and summary_of(run_dir)["model_version"] == MODEL_VERSION
    after = snapshot(other)
    after.pop("run.lock")  # the install holds the old run's lock while it replaces the link
    assert after == before and not work.exists()
    assert not (out / ".sweep" / "old" / run_dir.name).exists() \
        and not (out / ".sweep" / "old" / run_dir.name).is_symlink()


def test_sweep_does_not_take_a_folder_a_live_run_holds(tmp_path):
    import fcntl

    from cosim.experiments.sweep_child import execute_run
    from cosim.run import LOCK_FILE

    run_dir = _fake_run_folder(tmp_path / "out" / "t-shortest-s1-0123456789", "failed")
    fd = os.open(run_dir / LOCK_FILE, os.O_RDWR | os.O_CREAT)
    fcntl.flock(fd, fcntl.LOCK_EX)
    try:
        res = execute_run({"run_id": run_dir.name, "run_dir": str(run_dir),
                           "scenario_toml": "", "timeout_s": 0})
    finally:
        os.close(fd)
    assert res["status"] == "failed" and "is in use by another run" in res["error"]
    assert summary_of(run_dir)["status"] == "failed"


# ----------------------------------------------------------------- SUMO runs on the grid

def _run_cli(capsys, out, grid_net, *extra):
    return call(cosim_main, ["run", "--net", grid_net, "--out", out, *SHORT, *extra], capsys)


def test_complete_run_is_never_downgraded(grid_net, world, capsys, monkeypatch):
    out = world / "runs"
    rc, _, _ = _run_cli(capsys, out, grid_net, "--duration", "60")
    assert rc == 0
    run_dir = only_run_dir(out)
    before = snapshot(world)
    rc, _, err = _run_cli(capsys, out, grid_net, "--duration", "60")
    assert_one_line_error(rc, err, "holds a complete run", "refused")

    # and a signal during the refused rerun's set-up cannot touch it either
    import cosim.worlds

    def interrupted_load(path):
        os.kill(os.getpid(), signal.SIGINT)
        return real_load(path)

    real_load = cosim.worlds.load_network
    monkeypatch.setattr(cosim.worlds, "load_network", interrupted_load)
    rc, _, err = _run_cli(capsys, out, grid_net, "--duration", "60")
    assert rc == 130 and err.strip().startswith("error: interrupted before the run started")
    assert snapshot(world) == before
    assert summary_of(run_dir)["status"] == "complete"


def test_rerun_of_a_failed_run_redoes_it_in_its_folder(grid_net, world, capsys):
    out = world / "runs"
    sc = ["--duration", "60"]
    rc, _, _ = _run_cli(capsys, out, grid_net, *sc)
    run_dir = only_run_dir(out)
    s = summary_of(run_dir)
    s["status"] = "failed"
    (run_dir / "summary.json").write_text(json.dumps(s))
    before = snapshot(world, skip=run_dir)
    rc, _, _ = _run_cli(capsys, out, grid_net, *sc)
    assert rc == 0 and summary_of(run_dir)["status"] == "complete"
    assert snapshot(world, skip=run_dir) == before


@pytest.mark.parametrize("phase, sig", [
    ("setup", signal.SIGINT), ("setup", signal.SIGTERM),
    # inside SUMO's start, whose errors are caught as Exception (a stop used to end "failed")
    ("sumo-start", signal.SIGINT), ("sumo-start", signal.SIGTERM),
    ("stepping", signal.SIGINT), ("stepping", signal.SIGTERM),
    ("writing", signal.SIGINT), ("writing", signal.SIGTERM),
])
def test_signal_at_every_phase_leaves_a_consistent_run(phase, sig, grid_net, world, capsys,
                                                       monkeypatch):
    import cosim.demand.source
    import cosim.run
    from cosim.controller import Controller

    if phase == "setup":
        real = cosim.demand.source.prepare_demand

        def hit(*a, **k):
            os.kill(os.getpid(), sig)
            return real(*a, **k)

        monkeypatch.setattr(cosim.demand.source, "prepare_demand", hit)
    elif phase == "sumo-start":
        import libsumo

        real_start = libsumo.start

        def hit(*a, **k):
            os.kill(os.getpid(), sig)
            return real_start(*a, **k)

        monkeypatch.setattr(libsumo, "start", hit)
    elif phase == "stepping":
        real_step = Controller.step

        def hit(self):
            if self.world.time_s == 30:
                os.kill(os.getpid(), sig)
            real_step(self)

        monkeypatch.setattr(Controller, "step", hit)
    else:
        real_write = cosim.run._write_taxi_distance

        def hit(*a):
            os.kill(os.getpid(), sig)
            real_write(*a)

        monkeypatch.setattr(cosim.run, "_write_taxi_distance", hit)
    out = world / "runs"
    before = snapshot(world)
    rc, stdout, err = _run_cli(capsys, out, grid_net, "--duration", "90")
    run_dir = only_run_dir(out)
    s = summary_of(run_dir)
    assert snapshot(world, skip=out) == {k: v for k, v in before.items()}
    assert "Traceback" not in err
    if phase in ("setup", "sumo-start"):
        assert rc == 1 and s["status"] == "interrupted" and s["phase"] == "setup"
        assert stdout.startswith("interrupted:")
        return
    rows = (run_dir / "requests.csv").read_text().splitlines()
    assert all(len(r.split(",")) == len(rows[0].split(",")) for r in rows)
    assert len(rows) - 1 == s["requests"]
    if phase == "stepping":
        assert rc == 1 and s["status"] == "interrupted" and s["simulated_s"] == 31
    else:  # the outputs were being written: the run is complete and says so
        assert rc == 0 and s["status"] == "complete" and s["simulated_s"] == 90
        assert (run_dir / "taxi_distance.csv").is_file()


def test_signal_after_the_run_restores_the_handlers(grid_net, world, capsys):
    before = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    _run_cli(capsys, world / "runs", grid_net, "--duration", "30")
    assert {s: signal.getsignal(s) for s in before} == before


def test_internal_fault_during_setup_keeps_the_traceback_and_fails_the_run(
        grid_net, world, capsys, monkeypatch):
    import cosim.run

    def broken(*a, **k):
        raise ZeroDivisionError("an internal fault")

    monkeypatch.setattr(cosim.run, "open_run", broken)
    with pytest.raises(ZeroDivisionError):
        _run_cli(capsys, world / "runs", grid_net, "--duration", "30")
    s = summary_of(only_run_dir(world / "runs"))
    assert s["status"] == "failed" and "Traceback" in s["error"] and "ZeroDivisionError" in \
        s["error"]


def test_summary_that_cannot_be_written_is_marked_failed_in_place(grid_net, world, capsys,
                                                                  monkeypatch):
    """A full disk at the end: the final summary.json cannot be written as a new file, so the
    "running" one (written with room to spare) is overwritten in place."""
    import errno

    import cosim.run

    real = cosim.run._write_json

    def disk_full(path, obj):
        if obj.get("status") != "running":
            raise OSError(errno.ENOSPC, "No space left on device", str(path))
        real(path, obj)

    monkeypatch.setattr(cosim.run, "_write_json", disk_full)
    rc, _, err = _run_cli(capsys, world / "runs", grid_net, "--duration", "30")
    run_dir = only_run_dir(world / "runs")
    s = summary_of(run_dir)
    assert s["status"] == "failed" and s["phase"] == "writing"
    assert "No space left on device" in s["error"]
    assert rc == 1 and err.strip().splitlines()[-1].startswith("error: the run failed")
    assert not (run_dir / "summary.json.tmp").exists()


def _limit_file_size(limit: int):
    def preexec():
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
    return preexec


def test_disk_full_mid_run_fails_the_run(grid_net, world):
    """ulimit -f: requests.csv reaches the limit mid-run; the run ends failed, not running."""
    out = world / "runs"
    before = snapshot(world)
    proc = subprocess.run([sys.executable, "-m", "cosim", "run", "--net", str(grid_net),
                           "--out", str(out), "--duration", "600", "--fleet", "3",
                           "--policy", "shortest", "--no-progress", *GRID_SET],
                          preexec_fn=_limit_file_size(5000), capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 1, proc.stderr
    last = proc.stderr.strip().splitlines()[-1]
    assert last.startswith("error: the run failed: OSError: [Errno 27] File too large")
    assert "Traceback" not in proc.stderr
    s = summary_of(only_run_dir(out))
    assert s["status"] == "failed" and "File too large" in s["error"]
    assert snapshot(world, skip=out) == before


def test_disk_full_at_the_start_writes_nothing_running(grid_net, world):
    """So small a limit that not even the first summary.json fits: one line, no summary left
    saying running."""
    out = world / "runs"
    proc = subprocess.run([sys.executable, "-m", "cosim", "run", "--net", str(grid_net),
                           "--out", str(out), "--duration", "60", *SHORT],
                          preexec_fn=_limit_file_size(1000), capture_output=True, text=True,
                          timeout=120)
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert proc.returncode == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert lines[-1].startswith("error: writing") and "File too large" in lines[-1]
    run_dir = only_run_dir(out)
    assert not (run_dir / "summary.json").exists() or \
        summary_of(run_dir)["status"] != "running"


def _wait_for_rows(out: Path, n: int, proc, timeout: float = 60) -> Path:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        found = list(out.glob("*/requests.csv"))
        if found and len(found[0].read_text().splitlines()) > n:
            return found[0].parent
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.1)
    raise AssertionError("the run never got going")


def test_concurrent_runs_on_one_folder(grid_net, world, capsys):
    out = world / "runs"
    argv = ["--net", str(grid_net), "--out", str(out), "--duration", "200000", *SHORT]
    first = subprocess.Popen([sys.executable, "-m", "cosim", "run", *argv],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        run_dir = _wait_for_rows(out, 3, first)
        rc, _, err = call(cosim_main, ["run", *argv], capsys)
        assert_one_line_error(rc, err, "is in use by another run", "run.lock")
        assert summary_of(run_dir)["status"] == "running"  # the second run changed nothing
    finally:
        first.send_signal(signal.SIGTERM)
        first.wait(timeout=60)
    assert first.returncode == 1
    assert summary_of(run_dir)["status"] == "interrupted"


def test_duarouter_dies_with_its_parent(grid_net, tmp_path):
    """A run killed while duarouter routes its background traffic takes duarouter with it."""
    trips = tmp_path / "bg.trips.xml"
    edges = ["A0B0", "B0C0", "C0D0", "D0E0", "E0E1", "E1E2", "E2E3", "E3E4"]
    with trips.open("w") as fh:
        fh.write('<routes>\n<vType id="bg"/>\n')
        for k in range(300000):
            fh.write(f'<trip id="t{k}" type="bg" depart="{k * 0.01:.2f}" from="A0B0" '
                     f'to="{edges[k % 8]}"/>\n')
        fh.write("</routes>\n")
    script = ("import sys; from pathlib import Path; from cosim.demand.background import "
              "route_trips; route_trips(Path(sys.argv[1]), Path(sys.argv[2]), Path(sys.argv[3]))")
    parent = subprocess.Popen([sys.executable, "-c", script, str(trips), str(grid_net),
                               str(tmp_path / "bg.rou.xml")])
    child = None
    deadline = time.monotonic() + 60
    while child is None and time.monotonic() < deadline:
        kids = [p for p in psutil.Process(parent.pid).children() if "duarouter" in p.name()]
        child = kids[0] if kids else None
        time.sleep(0.05)
    assert child is not None, "duarouter never started"
    parent.send_signal(signal.SIGTERM)
    parent.wait(timeout=30)
    try:
        child.wait(timeout=10)  # psutil: returns once the process is gone
    except psutil.TimeoutExpired:
        child.kill()
        raise AssertionError("duarouter outlived its parent") from None


def test_compare_reuses_a_complete_run_and_runs_the_rest(grid_net, world, capsys):
    out = world / "runs"
    base = ["--net", grid_net, "--out", out, "--duration", "30", "--fleet", "2", "--no-progress",
            *GRID_SET]
    assert call(cosim_main, ["run", "--policy", "shortest", *base], capsys)[0] == 0
    done = only_run_dir(out)
    kept = (done / "summary.json").read_bytes()
    rc, stdout, _ = call(cosim_main, ["compare", *[a for a in base if a != "--no-progress"]],
                         capsys)
    assert rc == 0, stdout
    assert f"shortest: complete already, reused {done}" in stdout
    assert (done / "summary.json").read_bytes() == kept
    assert sorted(summary_of(d)["status"] for d in out.iterdir()) == ["complete"] * 4


@pytest.mark.parametrize("argv", [
    ["figures", "RUN", "--out", "FILE"], ["report", "--runs", "RUNS", "--out", "FILE"],
], ids=["figures", "report"])
def test_analysis_out_is_a_file(argv, fake_runs, tmp_path, capsys):
    runs = _copy_runs(fake_runs[1], tmp_path)
    target = tmp_path / "bystander.txt"
    target.write_text("keep\n")
    subst = {"RUN": runs[0], "RUNS": runs[0].parent, "FILE": target}
    before = snapshot(tmp_path)
    rc, _, err = call(analysis_main, [subst.get(a, a) for a in argv], capsys)
    assert_one_line_error(rc, err, f"output folder {target} is a file")
    assert snapshot(tmp_path) == before


@pytest.mark.parametrize("argv, message", [
    (["requests", "--seed", "1", "--replay", "x.csv", "--out", "."], "is a folder"),
    (["build", "--out", "bystander.txt"], "output folder bystander.txt is a file"),
    (["background", "--vehicles-per-hour", "10", "--seed", "1", "--out", "bystander.txt"],
     "output folder bystander.txt is a file"),
], ids=["requests-out-folder", "build-out-file", "background-out-file"])
def test_demand_output_location(argv, message, world, capsys, monkeypatch):
    from cosim.demand.__main__ import main as demand_main

    monkeypatch.chdir(world)
    before = snapshot(world)
    rc, _, err = call(demand_main, argv, capsys)
    assert_one_line_error(rc, err, message)
    assert snapshot(world) == before


# ------------------------------------------------------- input files in odd encodings or shapes

EXAMPLES = Path(__file__).resolve().parent.parent / "examples" / "tiny"
NO_SUMO_OUTPUTS = ["--set", "outputs.fcd=false", "--set", "outputs.tripinfo=false",
                   "--set", "outputs.edgedata=false", "--set", "outputs.sumocfg=false"]


@pytest.fixture(scope="session")
def example_net(tmp_path_factory) -> Path:
    """The examples' tiny network (geo-referenced), built by netconvert."""
    from sumo_net.binaries import sumo_binary, sumo_env

    path = tmp_path_factory.mktemp("example") / "tiny.net.xml"
    subprocess.run([sumo_binary("netconvert"), "--node-files", str(EXAMPLES / "tiny.nod.xml"),
                    "--edge-files", str(EXAMPLES / "tiny.edg.xml"), "--proj.utm", "true",
                    "--output-file", str(path)], check=True, capture_output=True, env=sumo_env())
    return path


def _replay(capsys, net: Path, out: Path, kind: str, path: Path, *extra, world: str = "paper"):
    """A 300-s run of the example scenario ``kind`` (persons or csv) on the file ``path``."""
    field = "persons_file" if kind == "persons" else "trips_csv"
    return call(cosim_main, ["run", "--config", EXAMPLES / f"{kind}.toml", "--set", f"net={net}",
                             "--set", f"demand.{field}={path}", "--world", world,
                             "--duration", "300", "--out", out, "--no-progress",
                             *NO_SUMO_OUTPUTS, *extra], capsys)


PERSONS = (EXAMPLES / "persons.rou.xml").read_text()
ACCENTED = PERSONS.replace("taxi requests", "taxi r\u00e9quests")
LATIN1_DECL = '<?xml version="1.0" encoding="ISO-8859-1"?>\n'


def _bad_persons(kind: str) -> bytes:
    import re

    return {
        "latin1-undeclared": lambda: ACCENTED.encode("latin-1"),
        "latin1-declared-utf8": lambda: ('<?xml version="1.0" encoding="UTF-8"?>\n'
                                         + ACCENTED).encode("latin-1"),
        "unknown-encoding": lambda: ('<?xml version="1.0" encoding="x-nosuch"?>\n'
                                     + PERSONS).encode(),
        "no-id": lambda: PERSONS.replace('<person id="p3" ', "<person ").encode(),
        "empty-id": lambda: PERSONS.replace('<person id="p3" ', '<person id="" ').encode(),
        "duplicate-id": lambda: PERSONS.replace('id="p4"', 'id="p1"').encode(),
        "unknown-edges": lambda: re.sub(r'from="\w+" to="\w+"', 'from="Q1" to="Q2"',
                                        PERSONS).encode(),
        "no-person": lambda: b"<routes>\n</routes>\n",
        "gzip-truncated": lambda: __import__("gzip").compress(PERSONS.encode())[:40],
    }[kind]()


@pytest.mark.parametrize("kind, message", [
    ("latin1-undeclared", "is not UTF-8 and the file declares no other encoding"),
    ("latin1-declared-utf8", "is not readable XML: not well-formed"),
    ("unknown-encoding", "is not readable XML"),
    ("no-id", "<person> number 4 (depart='98.7') has no id"),
    ("empty-id", "<person> number 4 (depart='98.7') has no id"),
    ("duplicate-id", "id 'p1' appears 2 times (expected unique ids)"),
    ("unknown-edges", "2 edge ids are not edges of the network: 'Q1', 'Q2'"),
    ("no-person", "holds no <person> or <personFlow> with one taxi ride"),
    ("gzip-truncated", "is not a readable gzip file"),
], ids=lambda v: v if " " not in v else "")
def test_bad_person_file_is_one_line_error(kind, message, example_net, world, capsys):
    path = world / "persons.rou.xml"
    path.write_bytes(_bad_persons(kind))
    before = snapshot(world)
    rc, _, err = _replay(capsys, example_net, world / "runs", "persons", path)
    assert_one_line_error(rc, err, str(path) if kind != "duplicate-id" else path.name, message)
    s = summary_of(only_run_dir(world / "runs"))
    assert s["status"] == "failed" and s["phase"] == "setup"
    assert snapshot(world, skip=world / "runs") == before


@pytest.mark.parametrize("encoding", ["latin1-declared", "utf-16", "utf-8-bom", "gzip"])
def test_person_file_in_another_encoding_gives_the_same_requests(encoding, example_net, world,
                                                                 capsys):
    """An XML file that declares its encoding (or has a BOM, or is gzipped) is read as what it
    says: the same requests as the UTF-8 file."""
    import gzip

    plain = world / "plain.rou.xml"
    plain.write_text(ACCENTED, encoding="utf-8")
    other = world / "other.rou.xml"
    other.write_bytes({"latin1-declared": lambda: (LATIN1_DECL + ACCENTED).encode("latin-1"),
                       "utf-16": lambda: ACCENTED.encode("utf-16"),
                       "utf-8-bom": lambda: ACCENTED.encode("utf-8-sig"),
                       "gzip": lambda: gzip.compress(ACCENTED.encode())}[encoding]())
    outs = []
    for path, name in ((plain, "plain"), (other, "other")):
        rc, _, err = _replay(capsys, example_net, world / name, "persons", path)
        assert rc == 0, err
        outs.append(only_run_dir(world / name) / "requests.csv")
    assert outs[0].read_bytes() == outs[1].read_bytes()
    assert len(outs[0].read_text().splitlines()) > 5


TRIPS = (EXAMPLES / "trips.csv").read_text()


def _swap_lonlat(text: str) -> str:
    lines = text.splitlines()
    out = [lines[0]]
    for line in lines[1:]:
        c = line.split(",")
        out.append(",".join([c[0], c[2], c[1], c[4], c[3], *c[5:]]))
    return "\n".join(out) + "\n"


@pytest.mark.parametrize("kind, message", [
    ("semicolon", "(the header is one column holding ';': a ';'-separated file; expected ',' "
                  "between columns)"),
    ("tab", "a '\\t'-separated file"),
    ("latin1", "is not UTF-8 text (byte 0xe9 at offset"),
    ("utf-16", "is not UTF-8 text (byte 0xff at offset 0)"),
    ("swapped", "column 'from_lat' (trips_columns.origin_lat), data row 1: 114.052 is not a "
                "latitude (expected a number in [-90, 90]); are the longitude and latitude "
                "columns swapped?"),
    ("latitude-100", "column 'to_lat' (trips_columns.destination_lat), data row 2: 100 is not a "
                     "latitude"),
    ("longitude-200", "column 'from_lng' (trips_columns.origin_lon), data row 1: 200 is not a "
                      "longitude (expected a number in [-180, 180])"),
    ("duplicate-id", "column 'passenger': id 'c0' appears 2 times"),
    ("all-late", "every pickup is outside the scenario's hours"),
    ("far-away", "none of the 24 records"),
], ids=lambda v: v if " " not in v else "")
def test_bad_trip_csv_is_one_line_error(kind, message, example_net, world, capsys):
    import re

    path = world / "trips.csv"
    body = {
        "semicolon": lambda: TRIPS.replace(",", ";").encode(),
        "tab": lambda: TRIPS.replace(",", "\t").encode(),
        "latin1": lambda: TRIPS.replace("c2,", "c\u00e92,").encode("latin-1"),
        "utf-16": lambda: TRIPS.encode("utf-16"),
        "swapped": lambda: _swap_lonlat(TRIPS).encode(),
        "latitude-100": lambda: TRIPS.replace("114.055728,22.545479", "114.055728,100").encode(),
        "longitude-200": lambda: TRIPS.replace("35.4,114.052125", "35.4,200").encode(),
        "duplicate-id": lambda: TRIPS.replace(",c1,", ",c0,").encode(),
        "all-late": lambda: re.sub(r"^\d+\.\d", "5000", TRIPS, flags=re.M).encode(),
        "far-away": lambda: TRIPS.replace("114.05", "113.05").encode(),
    }[kind]()
    path.write_bytes(body)
    before = snapshot(world)
    rc, _, err = _replay(capsys, example_net, world / "runs", "csv", path)
    assert_one_line_error(rc, err, path.name, message)
    assert snapshot(world, skip=world / "runs") == before


def test_trip_csv_with_unknown_edges_names_them(example_net, world, capsys):
    path = world / "edges.csv"
    path.write_text("when,a,b\n10,B2A2,NOPE1\n20,NOPE2,B3B2\n30,NOPE1,NOPE3\n")
    rc, _, err = _replay(capsys, example_net, world / "runs", "csv", path,
                         "--set", "trips_columns.time=when", "--set",
                         "trips_columns.location=edge", "--set", "trips_columns.origin_edge=a",
                         "--set", "trips_columns.destination_edge=b", "--set",
                         "trips_columns.id=", "--set", "trips_columns.shares=")
    assert_one_line_error(rc, err, "3 edge ids are not edges of the network: 'NOPE2', "
                          "'NOPE1', 'NOPE3'")


def test_trip_csv_with_a_bom_is_read(example_net, world, capsys):
    path = world / "bom.csv"
    path.write_text("\ufeff" + TRIPS, encoding="utf-8")
    rc, _, err = _replay(capsys, example_net, world / "runs", "csv", path)
    assert rc == 0, err


# ------------------------------------------------------- request accounting at the edges of time

def _persons_at(times) -> str:
    return "<routes>\n" + "".join(
        f'<person id="q{i}" depart="{t}"><ride from="B2A2" to="B3B2" lines="taxi"/></person>\n'
        for i, t in enumerate(times)) + "</routes>\n"


@pytest.mark.parametrize("world_kind", ["paper", "sumo"])
@pytest.mark.parametrize("times, issued, late, outside", [
    ([10, 298.5, 299], 3, 0, 0),
    ([10, 299, 299.5, 299.9], 2, 2, 0),  # due in the last step, after it began
    ([10, 300, 300.5, 1e6], 1, 0, 3),  # at or after the duration's end
], ids=["in-time", "last-step", "after-duration"])
def test_requests_at_the_end_are_issued_or_counted(times, issued, late, outside, world_kind,
                                                   example_net, world, capsys):
    """A request is either in requests.csv or counted as dropped, and the replay's count of
    requests is the run's (requests due after the last step began used to vanish from both)."""
    path = world / "p.rou.xml"
    path.write_text(_persons_at(times))
    rc, stdout, err = _replay(capsys, example_net, world / "runs", "persons", path,
                              world=world_kind)
    assert rc == 0, err
    run_dir = only_run_dir(world / "runs")
    s = summary_of(run_dir)
    rows = (run_dir / "requests.csv").read_text().splitlines()[1:]
    replay = s["replay"]
    assert s["requests"] == len(rows) == replay["requests"] == issued
    assert replay["dropped"].get("after_last_step", 0) == late
    assert replay["dropped"]["outside_time_window"] == outside
    assert replay["requests"] + sum(replay["dropped"].values()) == replay["rows_read"] \
        == len(times)
    if late:
        assert f"dropped      {late}  pickup after the last step began" in stdout


def test_a_sampled_request_due_in_the_last_step_is_issued_or_counted(grid_net, world, capsys,
                                                                     monkeypatch):
    import dataclasses

    import cosim.demand.source

    real = cosim.demand.source.prepare_demand
    seen = {}

    def one_late(*a, **k):
        demand = real(*a, **k)
        last = dataclasses.replace(demand.requests[0], time_s=59.5, id="late")
        seen["n"] = len(demand.requests) + 1
        return dataclasses.replace(demand, requests=[*demand.requests, last])

    monkeypatch.setattr(cosim.demand.source, "prepare_demand", one_late)
    rc, _, err = _run_cli(capsys, world / "runs", grid_net, "--duration", "60")
    assert rc == 0, err
    run_dir = only_run_dir(world / "runs")
    s = summary_of(run_dir)
    ids = (run_dir / "requests.csv").read_text()
    assert "late," in ids or s.get("requests_after_last_step") == 1
    assert s["requests"] + s.get("requests_after_last_step", 0) == seen["n"]


# ------------------------------------------------------------------------------- folders

@pytest.mark.parametrize("where", ["the-run", "below-the-run", "a-restored-run"])
@pytest.mark.parametrize("command", ["run", "compare", "sweep"])
def test_out_inside_a_run_folder_is_refused(where, command, grid_net, world, capsys):
    """Runs go beside a run, never into its folder (it used to take runs/<id>/ as a runs
    folder and write a run inside a complete one)."""
    run_dir = _fake_run_folder(world / "runs" / "t-shortest-s1-0123456789", "complete")
    if where == "a-restored-run":
        (run_dir / "scenario.toml").unlink()
        (run_dir / "restored.json").write_text("{}")
    out = run_dir / "sub" if where == "below-the-run" else run_dir
    before = snapshot(world)
    if command == "sweep":
        argv = ["sweep", "--config", DEFAULT_SCENARIO.parent.parent / "studies" / "tune.toml",
                "--out", out, "--dry-run"]
    else:
        argv = [command, "--net", grid_net, "--out", out, "--duration", "30", "--fleet", "2",
                *GRID_SET] + (["--no-progress", "--policy", "shortest"] if command == "run"
                              else [])
    rc, _, err = call(cosim_main, argv, capsys)
    assert_one_line_error(rc, err, f"is inside the folder of run {run_dir.name}",
                          ", complete)", "expected a runs folder beside it")
    assert snapshot(world) == before


@pytest.fixture
def fake_run(fake_runs, tmp_path):
    w, originals = fake_runs
    return w, _copy_runs(originals[:1], tmp_path)[0]


@pytest.mark.parametrize("where, message", [
    ("existing-folder", "is a folder: expected the path of the HTML page to write"),
    ("proc", "cannot write the page /proc/nosuch/view.html: No such file or directory"),
    ("full-disk", "cannot write the page"),
    ("read-only", "Read-only file system (--out)"),
])
def test_view_out_that_cannot_take_the_page(where, message, fake_run, tmp_path, capsys,
                                            monkeypatch):
    import errno

    w, run = fake_run
    out = {"existing-folder": tmp_path / "keep", "proc": Path("/proc/nosuch/view.html"),
           "full-disk": tmp_path / "new" / "deeper" / "view.html",
           "read-only": tmp_path / "ro" / "view.html"}[where]
    (tmp_path / "keep").mkdir()
    (tmp_path / "ro").mkdir()
    code = {"full-disk": errno.ENOSPC, "read-only": errno.EROFS}.get(where)
    if code is not None:
        real = Path.write_text

        def refused(self, text, *a, **k):
            real(self, text[:100], *a, **k)  # a part is written, then the disk says no
            raise OSError(code, os.strerror(code), str(self))

        monkeypatch.setattr(Path, "write_text", refused)
    before = snapshot(tmp_path)
    rc, _, err = call(analysis_main, ["view", run, "--out", out, "--network-dir",
                                      w.network_dir], capsys)
    monkeypatch.undo()
    assert_one_line_error(rc, err, message)
    assert snapshot(tmp_path) == before  # no partial page, no folder made for it


def _jsonl(tmp_path: Path, lines: list[bytes]) -> Path:
    pub = tmp_path / "pub"
    pub.mkdir(exist_ok=True)
    (pub / "runs.jsonl").write_bytes(b"".join(line + b"\n" for line in lines))
    return pub


RESTORE_SUMMARY = {"status": "complete", "scenario": {"name": "t"}}


def _entry(run_id: str) -> bytes:
    return json.dumps({"run_id": run_id, "summary": RESTORE_SUMMARY}).encode()


@pytest.mark.parametrize("lines, message", [
    ([_entry("a\x00b")], "field run_id = 'a\\x00b' holds a NUL"),
    ([_entry("a\nb")], "field run_id = 'a\\nb' holds a NUL, a control character or a blank"),
    ([_entry("a b")], "field run_id = 'a b' holds"),
    ([_entry("x" * 300)], "is 300 bytes long: expected a run folder name of at most 244 bytes"),
    ([_entry("\u00e9" * 130)], "is 260 bytes long"),
    ([_entry("r1"), _entry("r2"), _entry("r1")], "line 3: field run_id = 'r1' is also on line 1"),
    ([b'{"run_id": "r\xe9", "summary": {}}'], "runs.jsonl line 1 is not UTF-8 (byte 0xe9)"),
    ([_entry("r1"), b'\xff\xfe'], "runs.jsonl line 2 is not UTF-8 (byte 0xff)"),
], ids=["nul", "newline", "blank", "too-long", "too-long-in-bytes", "duplicate", "latin1",
        "latin1-line-2"])
def test_restore_refuses_bad_ids_and_leaves_no_into(lines, message, tmp_path, capsys):
    pub = _jsonl(tmp_path, lines)
    into = tmp_path / "runs" / "study"
    before = snapshot(tmp_path)
    rc, _, err = call(analysis_main, ["restore", pub, "--into", into], capsys)
    assert_one_line_error(rc, err, message)
    assert snapshot(tmp_path) == before and not (tmp_path / "runs").exists()


@pytest.mark.parametrize("damage, message", [
    ("source-json", "source.json is not valid UTF-8 JSON"),
    ("into-proc", "cannot restore into /proc/nosuch/study: No such file or directory"),
    ("full-disk", "cannot restore into"),
])
def test_restore_that_cannot_write_leaves_no_empty_into(damage, message, tmp_path, capsys,
                                                        monkeypatch):
    import errno

    pub = _jsonl(tmp_path, [_entry("r1"), _entry("r2")])
    into = Path("/proc/nosuch/study") if damage == "into-proc" else tmp_path / "runs" / "study"
    if damage == "source-json":
        (pub / "source.json").write_text("{not json")
    elif damage == "full-disk":
        real = Path.write_text
        calls = []

        def full(self, *a, **k):
            calls.append(self)
            if len(calls) > 4:  # the first run restored, then the disk fills
                raise OSError(errno.ENOSPC, "No space left on device", str(self))
            return real(self, *a, **k)

        monkeypatch.setattr(Path, "write_text", full)
    before = snapshot(tmp_path)
    rc, _, err = call(analysis_main, ["restore", pub, "--into", into], capsys)
    monkeypatch.undo()
    assert_one_line_error(rc, err, message)
    if damage == "full-disk":  # the run restored whole stays; the half-written one does not
        assert sorted(p.name for p in into.iterdir()) == ["r1"]
        assert summary_of(into / "r1")["status"] == "complete"
    else:
        assert snapshot(tmp_path) == before and not (tmp_path / "runs").exists()


# ----------------------------------------------------------------- analysis on damaged runs

def _damage_record(path: Path, damage: str) -> None:
    lines = path.read_text().splitlines(True)
    if damage == "cut-at-a-line":  # what a full disk or a copy cut short leaves
        path.write_text("".join(lines[:len(lines) // 2]))
    elif damage == "header-only":
        path.write_text(lines[0])
    elif damage == "empty":
        path.write_text("")
    elif damage == "extra-rows":  # rows of another run appended
        path.write_text("".join(lines + lines[1:4]))
    elif damage == "cut-mid-line":
        path.write_bytes(path.read_bytes()[:-5])


DAMAGES = ["cut-at-a-line", "header-only", "empty", "extra-rows", "cut-mid-line"]


@pytest.mark.parametrize("command, damage, record", [
    *[(c, d, r) for c in ("table", "view") for d in DAMAGES
      for r in ("requests.csv", "plans.csv")],
    ("report", "cut-at-a-line", "requests.csv"), ("report", "header-only", "plans.csv"),
])  # the report draws every figure (3 s): two cases
def test_analysis_says_when_a_runs_records_do_not_match_its_summary(
        command, damage, record, fake_run, tmp_path, capsys):
    """The table reads summary.json and the page and report draw from the CSVs: either way a
    record that is empty, cut short or holds another number of rows than summary.json counts
    is named (it used to be drawn from, or passed over, in silence)."""
    w, run = fake_run
    path = run / record
    rows = len(path.read_text().splitlines()) - 1
    _damage_record(path, damage)
    argv = {"table": ["table", run],
            "view": ["view", run, "--out", tmp_path / "v.html", "--network-dir", w.network_dir],
            "report": ["report", "--runs", run.parent, "--out", tmp_path / "rep",
                       "--network-dir", w.network_dir, "--demand-dir", w.demand_dir,
                       "--observed-csv", w.observed_csv]}[command]
    rc, _, err = call(analysis_main, argv, capsys)
    assert "Traceback" not in err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    if rc == 2:  # a reader that needs the file refuses it in one line, naming it
        assert command != "table" and damage in ("empty", "cut-mid-line")
        assert_one_line_error(rc, err, str(path))
        return
    assert rc == 0, err
    field = record.split(".")[0]
    expected = {"cut-at-a-line": f"holds {(rows + 1) // 2 - 1} rows but summary.json counts "
                                 f"{rows} {field}",
                "header-only": f"holds 0 rows but summary.json counts {rows} {field}",
                "empty": "is empty (not even a header line)",
                "extra-rows": f"holds {rows + 3} rows but summary.json counts {rows}",
                "cut-mid-line": "is truncated: its last line is cut short"}[damage]
    warned = [ln for ln in lines if ln.startswith(f"warning: run {run.name}: {path}")]
    assert len(warned) == 1 and expected in warned[0], err


def test_analysis_of_clean_runs_warns_of_nothing(fake_run, tmp_path, capsys):
    w, run = fake_run
    for argv in (["table", run], ["view", run, "--out", tmp_path / "v.html", "--network-dir",
                                  w.network_dir]):
        rc, _, err = call(analysis_main, argv, capsys)
        assert rc == 0 and "warning" not in err, err


# ------------------------------------------------------------------- too little data to fit

def _keep_rows(path: Path, n: int, speed_rises: bool = False) -> None:
    lines = path.read_text().splitlines(True)
    rows = lines[1:n + 1]
    if speed_rises:  # the speed grows with the accumulation: no MFD
        head = lines[0].strip().split(",")
        ia, iv = head.index("accumulation_veh"), head.index("space_mean_speed_mps")
        out = []
        for k, row in enumerate(rows):
            cells = row.strip().split(",")
            cells[ia], cells[iv] = str(100 + 10 * k), str(5 + 0.1 * k)
            out.append(",".join(cells) + "\n")
        rows = out
    path.write_text(lines[0] + "".join(rows))


@pytest.mark.parametrize("rows, rises, message", [
    (0, False, "0 network.csv samples with vehicles on the network: an MFD fit needs at least 30"),
    (2, False, "2 network.csv samples"),
    (29, False, "29 network.csv samples with vehicles on the network: an MFD fit needs at least "
                "30 (e.g. 30 min at record_interval_s = 60"),
    (40, True, "the speed does not fall with the accumulation over these 40 samples"),
], ids=["none", "two", "29", "rising-speed"])
def test_fit_mfd_on_too_little_data_is_refused(rows, rises, message, fake_runs, tmp_path, capsys):
    run = _copy_runs(fake_runs[1], tmp_path)[0]
    _keep_rows(run / "network.csv", rows, rises)
    rc, out, err = call(cosim_main, ["fit-mfd", run], capsys)
    assert_one_line_error(rc, err, str(run), message)
    assert out == ""  # no fit to paste


def test_fit_mfd_on_enough_data_fits(fake_runs, tmp_path, capsys):
    run = _copy_runs(fake_runs[1], tmp_path)[0]
    _keep_rows(run / "network.csv", 30)
    rc, out, err = call(cosim_main, ["fit-mfd", run], capsys)
    assert rc == 0 and json.loads(out.splitlines()[0])["samples"] == 30, err


@pytest.mark.parametrize("kind", ["all", "pickup", "replan"])
def test_match_model_fit_on_too_few_plans_is_refused(kind, fake_runs, tmp_path, capsys):
    run = _copy_runs(fake_runs[1][:1], tmp_path)[0]
    rc, out, err = call(analysis_main, ["calibration", run, "--fit", "--kind", kind,
                                        "--save", tmp_path / "fit.json"], capsys)
    assert_one_line_error(rc, err, "a fit needs at least 50 plans, at least 5 of them pooled "
                          "and 5 not")
    assert not (tmp_path / "fit.json").exists()


# ------------------------------------------------------------------------------ environment

@pytest.mark.parametrize("display, message", [
    (None, "--gui needs a display: DISPLAY is not set"),
    (":987", "--gui needs a display: DISPLAY = ':987' names no running X server (no "
             "/tmp/.X11-unix/X987)"),
    ("unix:986.0", "DISPLAY = 'unix:986.0' names no running X server"),
], ids=["unset", "no-server", "no-server-screen"])
def test_gui_without_a_display_fails_at_once(display, message, grid_net, world, capsys,
                                             monkeypatch):
    """sumo-gui used to die unseen and traci to wait a minute for it, then a traceback."""
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    if display is None:
        monkeypatch.delenv("DISPLAY", raising=False)
    else:
        monkeypatch.setenv("DISPLAY", display)
    before = snapshot(world)
    t0 = time.monotonic()
    rc, _, err = _run_cli(capsys, world / "runs", grid_net, "--duration", "30", "--gui")
    assert time.monotonic() - t0 < 10
    assert_one_line_error(rc, err, message, "xvfb-run")
    assert snapshot(world) == before


@pytest.mark.parametrize("address, message", [
    ("tcp://127.0.0.1:1", "--scheduler tcp://127.0.0.1:1: no dask scheduler answered within 1 s"),
    ("nosuch://host:1", "--scheduler nosuch://host:1: no dask scheduler answered"),
], ids=["refused", "unknown-protocol"])
def test_sweep_on_a_scheduler_that_cannot_be_reached(address, message, world, capsys,
                                                     monkeypatch):
    from cosim.experiments import sweep

    monkeypatch.setattr(sweep, "SCHEDULER_TIMEOUT_S", 1.0)
    study = world / "study.toml"
    study.write_text('name = "probe"\n' + STUDY_BASE + '"world" = "paper"\n[grid]\nseed = [1, 2]\n')
    rc, _, err = call(cosim_main, ["sweep", "--config", study, "--out", world / "out",
                                   "--scheduler", address, "--no-progress"], capsys)
    assert_one_line_error(rc, err, message, "expected the address of a running `dask scheduler`")
    rows = (world / "out" / "study.csv").read_text().splitlines()[1:]
    assert [r.split(",")[1] for r in rows] == ["pending", "pending"]  # nothing ran, and it says so


@pytest.mark.parametrize("overrides, message", [
    (["demand.start_hour=5.1"], "scenario field demand.start_hour = 5.1: expected a whole number "
                                "of demand.slot_minutes = 15 min after midnight, e.g. 5 or 5.25"),
    (["demand.slot_minutes=60", "demand.start_hour=5.5"], "demand.start_hour = 5.5: expected a "
                                                          "whole number of demand.slot_minutes = 60"),
    (["demand.start_hour=5.5", "demand.slot_minutes=60"], "scenario field demand.slot_minutes = "
                                                          "60: expected a slot length that divides "
                                                          "demand.start_hour = 5.5 h (15 or 30 min)"),
    (["demand.start_hour=5.1", "demand.slot_minutes=30"], "demand.slot_minutes = 30: expected a "
                                                          "slot length that divides"
                                                          " demand.start_hour = 5.1 h (none of"),
    (["demand.start_hour=7.75", "demand.slot_minutes=30"], "divides demand.start_hour = 7.75 h "
                                                           "(15 min)"),
], ids=["start", "start-set-last", "slot-set-last", "no-slot-fits", "only-15"])
def test_start_hour_and_slot_that_do_not_fit_together(overrides, message, world, capsys):
    """Each value is valid alone; together the demand's slots would not begin at its start (it
    used to fail during set-up, naming start_time_s and slot_length_s, fields of no scenario)."""
    before = snapshot(world)
    argv = ["run", "--world", "paper", "--duration", "60", "--out", world / "runs",
            "--no-progress", "--set", f"net={world / 'missing.net.xml'}"]
    for o in overrides:
        argv += ["--set", o]
    rc, _, err = call(cosim_main, argv, capsys)
    assert_one_line_error(rc, err, message)
    assert snapshot(world) == before  # refused before the run folder


def test_start_hour_off_the_slots_is_fine_for_uniform_demand():
    s = load_scenario(None, ["demand.start_hour=5.1", "demand.synthetic_uniform=true",
                             "background.vehicles_per_hour=0"])
    assert s.demand.start_hour == 5.1


def test_netconvert_under_a_file_size_limit_is_one_line(tiny_data, world):
    out = world / "net"
    before = snapshot(world)
    proc = subprocess.run([sys.executable, "-m", "sumo_net", "build", "--data-dir", str(tiny_data),
                           "--out", str(out)], preexec_fn=_limit_file_size(2000),
                          capture_output=True, text=True, timeout=120)
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert proc.returncode == 1 and len(lines) == 1, proc.stderr
    assert lines[0].startswith(f"error: writing {out}/") and "File too large (netconvert was " \
        "stopped by the file-size limit, ulimit -f) (errno EFBIG)" in lines[0]
    assert snapshot(world) == before  # no half-built network, no temporary folder


def test_duarouter_under_a_file_size_limit_says_so(grid_net, tmp_path):
    trips = tmp_path / "bg.trips.xml"
    trips.write_text('<routes>\n<vType id="bg"/>\n' + "".join(
        f'<trip id="t{k}" type="bg" depart="{k}" from="A0B0" to="E3E4"/>\n'
        for k in range(2000)) + "</routes>\n")
    script = ("import sys; from pathlib import Path; from cosim.demand.background import "
              "route_trips\ntry:\n    route_trips(*map(Path, sys.argv[1:4]))\nexcept OSError as e:"
              "\n    print(e.errno, e.strerror, e.filename)")
    proc = subprocess.run([sys.executable, "-c", script, str(trips), str(grid_net),
                           str(tmp_path / "bg.rou.xml")], preexec_fn=_limit_file_size(200_000),
                          capture_output=True, text=True, timeout=120)
    import errno

    assert proc.stdout.startswith(f"{errno.EFBIG} File too large (duarouter was stopped by the "
                                  "file-size limit"), proc.stdout + proc.stderr
    assert proc.stdout.strip().endswith("bg.rou.xml")


# ------------------------------------------------------------------- sweep driver signals

def _summaries_under(out: Path) -> dict[str, str]:
    """Run folder name → status, of every summary.json under ``out`` (.sweep's too)."""
    found = {}
    for d, _, files in os.walk(out):
        if "summary.json" in files:
            try:
                found[Path(d).name] = json.loads((Path(d) / "summary.json").read_text())["status"]
            except (OSError, ValueError, KeyError):
                pass
    return found


def _signal_once(proc, ready, sig, group: bool, never) -> tuple[list, str]:
    """Wait (at most 120 s) until ``ready()``, then send ``sig`` to ``proc`` (to its whole
    process group if ``group``: a terminal's Ctrl-C); returns its processes as they were
    then and its stderr once it has exited. ``never()`` words the failure to get going."""
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            if ready():
                break
            assert proc.poll() is None, proc.communicate()
            time.sleep(0.2)
        else:
            raise AssertionError(never())
        children = psutil.Process(proc.pid).children(recursive=True)
        if group:
            os.killpg(proc.pid, sig)
        else:
            proc.send_signal(sig)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    return children, err


_REMOTE_CLUSTER = (
    "import sys, logging\nfrom distributed import LocalCluster\n"
    "c = LocalCluster(n_workers=1, threads_per_worker=1, processes=True, host='127.0.0.1', "
    "dashboard_address=None, memory_limit=0, silence_logs=logging.ERROR)\n"
    "print(c.scheduler_address, flush=True)\nsys.stdin.read()\nc.close()\n")


@pytest.mark.parametrize("sig, rc, name, remote, group", [
    (signal.SIGTERM, 143, "SIGTERM", False, False),
    (signal.SIGINT, 130, "Ctrl-C", False, False),
    # Ctrl-C typed in a terminal: every process of the group gets it, the workers too
    (signal.SIGINT, 130, "Ctrl-C", False, True),
    (signal.SIGTERM, 143, "SIGTERM", True, False)],
    ids=["SIGTERM", "SIGINT", "SIGINT-group", "SIGTERM-scheduler"])
def test_sweep_driver_signal_leaves_a_truthful_study_csv(sig, rc, name, remote, group, grid_net,
                                                         tmp_path):
    """One run complete, one running, one never started when the driver is signalled: study.csv
    says complete, interrupted, pending (SIGTERM used to kill the driver with study.csv still
    saying queued, or not there at all), the running run is stopped and its folder installed
    before the driver exits (a worker killed by the terminal's Ctrl-C used to leave it in
    .sweep/new/; on a scheduler of its own, whose workers outlive the sweep, it used to run on
    and end "complete" while study.csv said interrupted) and no process of the sweep is left."""
    scheduler: list[str] = []
    if remote:
        cluster = subprocess.Popen([sys.executable, "-c", _REMOTE_CLUSTER], stdin=subprocess.PIPE,
                                   stdout=subprocess.PIPE, text=True)
        scheduler = ["--scheduler", cluster.stdout.readline().strip()]
    try:
        _signal_a_sweep(sig, rc, name, scheduler, group, grid_net, tmp_path)
    finally:
        if remote:
            cluster.communicate("", timeout=60)


def _signal_a_sweep(sig, rc, name, scheduler, group, grid_net, tmp_path):
    import csv as csv_module

    study = tmp_path / "study.toml"
    study.write_text(f'name = "sig"\n[set]\nnet = "{grid_net}"\n"fleet.size" = 3\n'
                     '"background.vehicles_per_hour" = 0\n"demand.synthetic_uniform" = true\n'
                     '"demand.requests_per_hour" = [600]\n[grid]\n'
                     'duration_s = [300, 200000, 200001]\n')
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "cosim", "sweep", "--config", str(study),
                             "--out", str(out), "--workers", "1", "--no-progress", *scheduler],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=group)
    children, err = _signal_once(
        proc, lambda: sorted(_summaries_under(out).values()) == ["complete", "running"], sig,
        group, lambda: f"the sweep never got going: {_summaries_under(out)}")
    assert proc.returncode == rc, err
    assert "Traceback" not in err
    assert err.strip().splitlines()[-1].startswith(f"interrupted{' (SIGTERM)' if rc == 143 else ''}"
                                                   f"; what finished is in {out}")
    with open(out / "study.csv", newline="") as fh:
        rows = {r["duration_s"]: r for r in csv_module.DictReader(fh)}
    assert [rows[d]["status"] for d in ("300.0", "200000.0", "200001.0")] == \
        ["complete", "interrupted", "pending"], rows
    assert rows["200000.0"]["attempts"] == "1" and rows["200001.0"]["attempts"] == "0"
    assert rows["200000.0"]["error"] == f"sweep interrupted ({name})"
    # the run's own folder agrees: it was stopped, not failed, and wrote its end
    run_dir = Path(rows["200000.0"]["run_dir"])
    if scheduler:  # a remote worker may install it after the driver has gone
        deadline = time.monotonic() + 60
        while not (run_dir / "summary.json").is_file() and time.monotonic() < deadline:
            time.sleep(0.2)
    else:  # installed before the driver exits, nothing left half-way in .sweep/new/
        assert not (out / ".sweep" / "new" / run_dir.name).exists()
    assert summary_of(run_dir)["status"] == "interrupted"
    assert json.loads((out / "study.json").read_text())["counts"] == \
        {"complete": 1, "interrupted": 1, "pending": 1}
    gone, alive = psutil.wait_procs(children, timeout=30)
    assert not alive, alive


@pytest.mark.parametrize("sig, rc, group", [(signal.SIGTERM, 143, False),
                                            (signal.SIGINT, 130, True)],
                         ids=["SIGTERM", "SIGINT-group"])
def test_compare_stopped_stops_its_runs_and_says_so(sig, rc, group, grid_net, tmp_path):
    """`cosim compare` (make cosim's job) signalled while two runs are running: they stop and
    say interrupted, the command says so and exits 130/143, and no worker is left (SIGTERM
    used to kill the parent at once and leave its workers running the runs to the end)."""
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "cosim", "compare", "--net", str(grid_net),
                             "--out", str(out), "--duration", "200000", "--fleet", "3",
                             "--set", "demand.synthetic_uniform=true",
                             "--set", "background.vehicles_per_hour=0",
                             "--set", "demand.requests_per_hour=[600]"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=group)
    children, err = _signal_once(
        proc, lambda: [summary_of(d)["status"] for d in out.glob("*")
                       if (d / "summary.json").is_file()].count("running") == 2, sig, group,
        lambda: "the comparison never got going")
    assert proc.returncode == rc, err
    assert "Traceback" not in err
    assert err.strip().splitlines()[-1].startswith(
        f"interrupted ({'SIGTERM' if rc == 143 else 'Ctrl-C'}): the runs stopped keep")
    states = sorted(summary_of(d)["status"] for d in out.glob("*") if (d / "summary.json").is_file())
    assert states == ["interrupted", "interrupted"], states
    gone, alive = psutil.wait_procs(children, timeout=30)
    assert not alive, alive


def test_compare_worker_stopped_in_set_up_reports_it_and_starts_no_more(monkeypatch, tmp_path):
    """A compare worker whose run was stopped before its folder existed (RunInterrupted, which
    used to escape as a traceback) says interrupted, and the tasks it was handed after that
    are not started."""
    import cosim.experiments.compare as compare_module
    import cosim.run
    from cosim.scenario import Scenario

    def stopped(*a, **k):
        raise cosim.run.RunInterrupted("SIGTERM during set-up")

    monkeypatch.setattr(cosim.run, "run", stopped)
    monkeypatch.setattr(compare_module, "_STOPPING", False)
    assert compare_module._run_one(Scenario(), tmp_path) == (None, "interrupted", {})
    assert compare_module._run_one(Scenario(), tmp_path) == (None, "not started", {})


def test_stop_runs_stops_only_its_own_sweep_and_starts_nothing_after(tmp_path):
    """Two sweeps on one worker with the same run id (the same scenario in two studies): a stop
    of one SIGTERMs its run only, and a task of the stopped sweep that comes later does not
    start its run (nor count an attempt)."""
    from cosim.experiments import sweep_child as sc

    sleep = [sys.executable, "-c", "import time; time.sleep(60)"]
    a, b = subprocess.Popen(sleep), subprocess.Popen(sleep)
    try:
        sc._RUNNING[("sweep-a", str(tmp_path / "a" / "r1"))] = a
        sc._RUNNING[("sweep-b", str(tmp_path / "b" / "r1"))] = b
        assert sc.stop_runs("sweep-a") == [str(tmp_path / "a" / "r1")]
        assert a.wait(timeout=30) == -signal.SIGTERM
        assert b.poll() is None
        spec = {"run_id": "r1", "run_dir": str(tmp_path / "a" / "r1"), "scenario_toml": "",
                "timeout_s": 0, "sweep_token": "sweep-a"}
        res = sc.execute_run(spec)
        assert res["status"] == "interrupted" and res["attempts"] == 0
        assert "before this run started" in res["error"]
        assert not (tmp_path / "a" / "r1").exists()
    finally:
        for proc in (a, b):
            proc.kill()
            proc.wait()
        sc._RUNNING.clear()
        sc._STOPPED.discard("sweep-a")


def test_a_run_stopped_in_its_start_up_is_interrupted_not_failed(tmp_path, monkeypatch):
    """SIGTERM before the run process has its handler kills it outright (exit -15, nothing
    written): stopped by its sweep, the run is interrupted (it used to be recorded failed)."""
    import threading

    from cosim.experiments import sweep_child as sc

    real = subprocess.Popen
    monkeypatch.setattr(sc.subprocess, "Popen", lambda cmd, **kw: real(
        [sys.executable, "-c", "import time; time.sleep(60)"], **kw))  # no handler, as at start
    spec = {"run_id": "r1", "run_dir": str(tmp_path / "r1"), "scenario_toml": "x = 1\n",
            "timeout_s": 0, "sweep_token": "sweep-c"}
    timer = threading.Timer(1.0, sc.stop_runs, args=("sweep-c",))
    timer.start()
    try:
        res = sc.execute_run(spec)
    finally:
        timer.cancel()
        sc._STOPPED.discard("sweep-c")
    assert res["status"] == "interrupted", res
    assert "start-up" in res["error"] and res["attempts"] == 1
    assert summary_of(tmp_path / "r1")["status"] == "interrupted"


# ------------------------------------------------------------------------ disk cache integrity

def _run_outputs(run_dir: Path) -> dict[str, bytes]:
    """The run's CSVs and summary.json (plans.csv without its wall-clock columns)."""
    import pandas as pd

    out = {"summary.json": (run_dir / "summary.json").read_bytes()}
    for f in sorted(run_dir.glob("*.csv")):
        out[f.name] = (pd.read_csv(f).drop(columns=["plan_time_ms", "probabilities_ms",
                                                    "solve_ms", "plan_cpu_ms"]).to_csv().encode()
                       if f.name == "plans.csv" else f.read_bytes())
    return out


@pytest.fixture
def kept_example(example_net, tmp_path, monkeypatch):
    """The person example in the paper world with every all-pairs table kept on disk (the
    example's graphs are small: the threshold is lowered), and a run on a clean cache."""
    from sumo_net import cache, shortest

    monkeypatch.setattr(shortest, "CACHED_ABOVE_NODES", 5)
    folder = tmp_path / "cache"
    monkeypatch.setenv(cache.CACHE_DIR_ENV, str(folder))
    argv = ["run", "--config", EXAMPLES / "persons.toml", "--set", f"net={example_net}",
            "--set", f"demand.persons_file={EXAMPLES / 'persons.rou.xml'}", "--world", "paper",
            "--policy", "proposed", "--duration", "600", "--no-progress", *NO_SUMO_OUTPUTS,
            "--set", "planner.time_limit_s=3600"]  # what the planner finds: not the load
    return folder, argv


@pytest.mark.parametrize("damage", ["body", "header", "manifest", "truncated", "swapped"])
def test_a_damaged_cache_entry_is_recomputed_not_used(damage, kept_example, tmp_path, capsys,
                                                      caplog):
    """Every entry damaged (a bit flipped in its body under an intact header, its header, its
    manifest, cut short, or one entry's file in another's place): the run's outputs equal a
    clean run's and the log says which entries were damaged (a damaged body used to be read
    as is: a complete run with another answer rate)."""
    folder, argv = kept_example
    assert call(cosim_main, [*argv, "--out", tmp_path / "clean"], capsys)[0] == 0
    clean = _run_outputs(only_run_dir(tmp_path / "clean"))
    arrays = sorted(folder.glob("all-pairs-*.npy"))
    assert len(arrays) >= 3  # the edge graph's matrix and predecessors, the junctions' matrix
    entries = {f.name.split(".")[0] for f in arrays}
    for f in arrays:
        data = bytearray(f.read_bytes())
        if damage == "body":
            data[-1 - len(data) // 3] ^= 0x04
        elif damage == "header":
            data[20] ^= 0x01  # inside the header's dict text
        elif damage == "truncated":
            data = data[:len(data) - 8]
        if damage in ("body", "header", "truncated"):
            f.write_bytes(bytes(data))
    if damage == "manifest":
        for m in folder.glob("all-pairs-*.sha256.json"):
            m.write_text(m.read_text().replace('": "', '": "f', 1))
    elif damage == "swapped":  # a matrix of one entry under the other's name (same shape?)
        matrices = sorted(folder.glob("all-pairs-*.matrix.npy"))
        a, b = matrices[0].read_bytes(), matrices[1].read_bytes()
        matrices[0].write_bytes(b)
        matrices[1].write_bytes(a)
        entries = {m.name.split(".")[0] for m in matrices}
    caplog.clear()
    rc, _, err = call(cosim_main, [*argv, "--out", tmp_path / "damaged"], capsys)
    assert rc == 0, err
    assert _run_outputs(only_run_dir(tmp_path / "damaged")) == clean
    assert {e for e in entries if f"cache entry {e} is damaged" in caplog.text} == entries


@pytest.mark.parametrize("place", ["read-only", "full", "a-file"])
def test_a_cache_that_cannot_be_written_leaves_the_run_as_it_was(place, kept_example, tmp_path,
                                                                 capsys, caplog, monkeypatch):
    import errno

    from sumo_net import cache

    folder, argv = kept_example
    assert call(cosim_main, [*argv, "--out", tmp_path / "clean"], capsys)[0] == 0
    clean = _run_outputs(only_run_dir(tmp_path / "clean"))
    other = tmp_path / "other-cache"
    if place == "a-file":
        other.write_text("not a folder\n")
    else:
        code = errno.EROFS if place == "read-only" else errno.ENOSPC

        def refused(*a, **k):
            raise OSError(code, os.strerror(code))

        monkeypatch.setattr(cache.tempfile, "mkstemp", refused)
    monkeypatch.setenv(cache.CACHE_DIR_ENV, str(other))
    caplog.clear()
    rc, _, err = call(cosim_main, [*argv, "--out", tmp_path / "again"], capsys)
    assert rc == 0, err
    assert _run_outputs(only_run_dir(tmp_path / "again")) == clean
    assert "could not keep all-pairs-" in caplog.text
    assert (other.read_text() == "not a folder\n") if place == "a-file" else \
        not [p for p in other.rglob("*") if p.is_file()]
