"""The policy platform: a user's policy file behind the protocol (cosim.policy), in every world,
in a study and through the ablation ladder; bad policies refused in one line."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import pytest

from cosim.run import run
from cosim.scenario import ScenarioError, load_scenario

ROOT = Path(__file__).resolve().parent.parent
SHORTEST_AGAIN = ROOT / "examples" / "policies" / "shortest_again.py"
LONG_TRIP = ROOT / "examples" / "policies" / "long_trip_detour.py"
WALL_CLOCK = {"plan_time_ms", "plan_cpu_ms", "probabilities_ms", "solve_ms"}


def grid_scenario(grid_net, world, policy, *more):
    return load_scenario(None, [f"net={grid_net}", f"world={world}", f"policy={policy}",
                                "demand.synthetic_uniform=true", "demand.requests_per_hour=[900]",
                                "background.vehicles_per_hour=0", "fleet.size=6",
                                "duration_s=600", "outputs.sumocfg=false",
                                "outputs.tripinfo=false", *more])


def records(run_dir: Path) -> dict:
    """Every CSV without its wall-clock columns or the policy's name, and summary.json without
    the policy's name and the scenario (which names it)."""
    out = {}
    for f in sorted(run_dir.glob("*.csv")):
        with open(f, newline="") as fh:
            rows = list(csv.DictReader(fh))
        out[f.name] = [{k: v for k, v in r.items() if k not in WALL_CLOCK | {"policy"}}
                       for r in rows]
    summary = json.loads((run_dir / "summary.json").read_text())
    out["summary"] = {k: v for k, v in summary.items() if k not in ("policy", "scenario")}
    return out


@pytest.mark.sumo
@pytest.mark.parametrize("world", ["paper", "sumo-meso", "sumo"])
def test_shortest_again_gives_the_shortest_policys_outputs_byte_for_byte(grid_net, tmp_path,
                                                                          world):
    base = run(grid_scenario(grid_net, world, "shortest"), tmp_path)
    mine = run(grid_scenario(grid_net, world, f"{SHORTEST_AGAIN}:ShortestAgain"), tmp_path)
    assert base.status == mine.status == "complete"
    assert mine.run_dir.name.startswith("shenzhen-ShortestAgain-s1-")
    ours, theirs = records(base.run_dir), records(mine.run_dir)
    assert ours["summary"]["completed"] > 0 and len(ours["plans.csv"]) > 0
    assert ours == theirs


def test_a_user_policys_setting_is_validated_and_changes_its_run_id(tmp_path):
    ref = f"{LONG_TRIP}:LongTripDetour"
    a = load_scenario(None, [f"policy={ref}", "policy.threshold_km=4"])
    assert dict(a.policy_settings) == {"threshold_km": 4.0}
    b = load_scenario(None, [f"policy={ref}", "policy.threshold_km=5"])
    assert a.run_id() != b.run_id() and a.run_id().startswith("shenzhen-LongTripDetour-s1-")
    with pytest.raises(ScenarioError, match=r"unknown scenario field policy.threshold "
                                            r"for policy .*LongTripDetour \(known: threshold_km\)"):
        load_scenario(None, [f"policy={ref}", "policy.threshold=4"])
    with pytest.raises(ScenarioError, match=r"policy.threshold_km = 'far': expected a number"):
        load_scenario(None, [f"policy={ref}", "policy.threshold_km=far"])
    # editing the policy's file changes the run id: the id hashes the file's contents
    copy = tmp_path / "mine.py"
    copy.write_text(SHORTEST_AGAIN.read_text())
    before = load_scenario(None, [f"policy={copy}:ShortestAgain"]).run_id()
    copy.write_text(SHORTEST_AGAIN.read_text() + "\n# edited\n")
    assert load_scenario(None, [f"policy={copy}:ShortestAgain"]).run_id() != before


BAD = {
    "missing.py": (None, "policy file {f} not found"),
    "syntax.py": ("class A:\n    def route(self:\n", "policy file {f} has a syntax error at line 2"),
    "noname.py": ("class Other:\n    pass\n", "{f} has no 'Policy'"),
    "notaclass.py": ("Policy = 3\n", "Policy in {f} is a int, expected a class"),
    "noproto.py": ("class Policy:\n    pools = True\n",
                   "does not satisfy the policy protocol .* it lacks replan_interval_s, "
                   "match_order, bind, route"),
    "raises.py": ("raise RuntimeError('import-time')\n",
                  "policy file {f} failed to import: RuntimeError: import-time"),
}


@pytest.mark.parametrize("name", sorted(BAD))
def test_a_bad_policy_is_one_error_line_and_exit_2(tmp_path, name):
    source, message = BAD[name]
    f = tmp_path / name
    if source is not None:
        f.write_text(source)
    out = tmp_path / "runs"
    proc = subprocess.run([sys.executable, "-m", "cosim", "run", "--world", "paper",
                           "--duration", "60", "--policy", f"{f}:Policy", "--out", str(out),
                           "--no-progress"], capture_output=True, text=True, cwd=ROOT, timeout=300)
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert proc.returncode == 2, proc.stderr
    assert len(lines) == 1 and lines[0].startswith("error: ")
    import re
    assert re.search(message.format(f=re.escape(str(f))), lines[0]), lines[0]
    assert not out.exists()  # nothing written


def test_a_policy_that_raises_mid_run_ends_it_failed_with_its_message(tmp_path):
    f = tmp_path / "boom.py"
    f.write_text("from cosim.policy import BasePolicy\n\n"
                 "class Boom(BasePolicy):\n"
                 "    def route(self, ask, view):\n"
                 "        raise RuntimeError('boom at ' + ask.request_id)\n")
    result = run(load_scenario(None, ["world=paper", "duration_s=1200", f"policy={f}:Boom"]),
                 tmp_path / "runs")
    assert result.status == "failed"
    summary = json.loads((result.run_dir / "summary.json").read_text())
    assert "RuntimeError: boom at r" in summary["error"]
    with open(result.run_dir / "requests.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert rows and {r["status"] for r in rows} <= {
        "completed", "cancelled", "waiting_at_end", "assigned_at_end", "riding_at_end"}
    assert (result.run_dir / "taxi_distance.csv").is_file()


def _route_policy(tmp_path: Path, body: str) -> str:
    f = tmp_path / "routes.py"
    f.write_text("from cosim.planning import Route\nfrom cosim.policy import BasePolicy\n\n"
                 "class Odd(BasePolicy):\n    def route(self, ask, view):\n" + body)
    return f"{f}:Odd"


def test_a_route_that_is_not_connected_fails_the_run_naming_the_edges(tmp_path):
    ref = _route_policy(tmp_path, "        return Route(edges=(ask.edge, ask.dest_edge))\n")
    result = run(load_scenario(None, ["world=paper", "duration_s=1200", f"policy={ref}"]),
                 tmp_path / "runs")
    summary = json.loads((result.run_dir / "summary.json").read_text())
    assert result.status == "failed" and "is not connected: edge" in summary["error"]


def test_a_route_over_the_riders_budget_is_replaced_by_the_shortest(tmp_path):
    """A policy that loops round the block before the drop-off whatever the budget: the
    controller gives the rider the shortest route instead (status over_budget), so every
    ride stays within its bound."""
    body = ("        g = view.graph\n"
            "        loop = [ask.edge] + g.loop(ask.edge)[1:] * 40\n"
            "        rest = g.path_through([(ask.edge, 0.0), (ask.dest_edge, ask.dropoff_pos_m)])\n"
            "        return Route(edges=tuple(loop + rest[1:]))\n")
    result = run(load_scenario(None, ["world=paper", "duration_s=1800",
                                      f"policy={_route_policy(tmp_path, body)}"]),
                 tmp_path / "runs")
    assert result.status == "complete", result.summary.get("failed_checks")
    with open(result.run_dir / "plans.csv", newline="") as fh:
        plans = list(csv.DictReader(fh))
    over = [p for p in plans if p["status"] == "over_budget"]
    assert len(over) > 0.9 * len(plans) > 0
    assert all(float(p["planned_ride_m"]) <= float(p["ride_budget_m"]) + 1e-6 for p in plans)


def test_a_user_policys_run_id_is_its_class_and_contents_not_its_path(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    a.mkdir(), b.mkdir()
    for d in (a, b):
        (d / "mine.py").write_text(SHORTEST_AGAIN.read_text())
    ids = {load_scenario(None, [f"policy={d / 'mine.py'}:ShortestAgain"]).run_id() for d in (a, b)}
    assert len(ids) == 1
