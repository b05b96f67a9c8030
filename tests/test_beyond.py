"""Issue 33's candidates (examples/policies/beyond.py) on a scripted grid run: every rider stays
inside their detour rule, SlackGate's routes keep their reserve and pay their gate, PoolFirst
pools first; and the capture figures (analysis/capture.py) against the runs' own numbers."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import pytest

from cosim.planning import Route
from cosim.policy import _module as policy_module
from cosim.run import run
from cosim.scenario import load_scenario

ROOT = Path(__file__).resolve().parent.parent
BEYOND = ROOT / "examples" / "policies" / "beyond.py"
ALPHA = 2.0  #: a wide rule, so that the grid's two-block detours fit in a budget


def _module():
    """The policy file, imported by the loader `--policy` uses."""
    return policy_module(str(BEYOND), str(BEYOND))


def grid_run(grid_net, out: Path, policy: str, *more: str):
    sc = load_scenario(None, [f"net={grid_net}", "world=paper", f"policy={policy}",
                              "demand.synthetic_uniform=true", "demand.requests_per_hour=[1500]",
                              "background.vehicles_per_hour=0", "fleet.size=6",
                              f"matching.alpha={ALPHA}", "duration_s=1500",
                              "demand.wind_down_s=600", *more])
    return run(sc, out)


def rows(path: Path) -> list[dict]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def test_gate_takes_the_planned_route_only_where_its_gain_pays():
    gated = _module().gated
    shortest = Route(edges=(1, 2), status="shortest", length_m=1000.0, shortest_length_m=1000.0)
    planned = Route(edges=(1, 3, 2), status="optimal", J=0.75, J_shortest=0.5, length_m=1500.0,
                    shortest_length_m=1000.0)
    # gain 0.25 for 0.5 km: pays 0.5 per km, not 0.51
    assert gated(planned, shortest, 0.5) is planned
    out = gated(planned, shortest, 0.51)
    assert out.edges == shortest.edges and out.status == "gated_shortest" and out.J == 0.5
    # a planned route no longer than the shortest always pays; a failed plan never does
    same = Route(edges=(1, 4, 2), J=0.1, J_shortest=0.2, length_m=1000.0)
    assert gated(same, shortest, 5.0) is same
    assert gated(Route(edges=None), shortest, 0.0) is shortest


@pytest.mark.sumo
@pytest.mark.parametrize("policy, settings", [
    ("PoolFirst", ()),
    ("SlackGate", ("policy.reserve=0.3",)),
    ("SlackGate", ("policy.reserve=0.3", "policy.gain_per_km=0.2", "policy.pool_first=true")),
    ("SlackGate", ("policy.reserve=0.5", "policy.aware=true")),
])
def test_every_candidate_keeps_both_riders_inside_their_detour_rule(grid_net, tmp_path, policy,
                                                                    settings):
    result = grid_run(grid_net, tmp_path, f"{BEYOND}:{policy}", *settings)
    summary = json.loads((result.run_dir / "summary.json").read_text())
    assert result.status == "complete", summary.get("failed_checks")
    assert summary["shared_completed"] > 0 and summary["served_pct"] >= summary["answer_rate_pct"]
    requests = [r for r in rows(result.run_dir / "requests.csv") if r["status"] == "completed"]
    assert requests
    for r in requests:  # the detour rule, as the matcher and the checks read it (odometer slack)
        ride, direct = float(r["ride_distance_m"]), float(r["direct_distance_m"])
        assert ride <= ALPHA * direct + 100.0, r
    reserve = dict(s.split("=") for s in settings).get("policy.reserve")
    gain = float(dict(s.split("=") for s in settings).get("policy.gain_per_km", 0.0))
    detours = 0
    for p in rows(result.run_dir / "plans.csv"):
        direct, planned = float(p["direct_distance_m"]), float(p["planned_ride_m"])
        length, short = float(p["length_m"]), float(p["shortest_length_m"])
        if reserve is None:  # PoolFirst: the shortest route, always
            assert abs(length - short) < 0.1
            continue
        if length > short + 0.1:  # a detour: inside the reserve and paying the gate
            detours += 1
            assert planned <= (ALPHA - float(reserve)) * direct + 1e-3, p
            assert float(p["J"]) - float(p["J_shortest"]) >= gain * (length - short) / 1000 - 1e-9
    if reserve is not None and gain == 0.0 and "policy.aware=true" not in settings:
        assert detours > 0  # the reserve is tested on real detours


@pytest.mark.sumo
def test_capture_pairs_by_seed_and_divides_by_the_references_headroom(grid_net, tmp_path):
    from analysis.capture import capture
    from analysis.headroom import run_headroom
    from analysis.runs import find_runs

    for seed in (1, 2):
        for policy in ("shortest", f"{BEYOND}:PoolFirst"):
            assert grid_run(grid_net, tmp_path, policy, f"seed={seed}").status == "complete"
    runs = find_runs([tmp_path]).runs
    cap, metrics = capture(runs, "tuning")
    by = {(r.policy.rpartition(":")[2], r.seed): r for r in runs}
    diffs = [by["PoolFirst", s].summary["served_pct"] - by["shortest", s].summary["served_pct"]
             for s in (1, 2)]
    for kind, key in (("first_order", "headroom_points"), ("chain", "headroom_chain_points")):
        row = next(r for r in cap if r["metric"] == "served_pct" and r["headroom_kind"] == kind)
        head = sum(run_headroom(by["shortest", s])[key] for s in (1, 2)) / 2
        assert row["policy"] == "PoolFirst" and row["seeds"] == "1-2"
        assert row["diff_points"] == pytest.approx(sum(diffs) / 2)
        assert row["headroom_points"] == pytest.approx(head)
        if head > 0:
            assert row["share"] == pytest.approx(row["diff_points"] / head)
        else:
            assert math.isnan(row["share"])
        assert row["ci_low"] <= row["diff_points"] <= row["ci_high"]
    assert {m["policy"] for m in metrics} == {"shortest", "PoolFirst"}
    assert all(m["seeds"] == 2 and m["seed_range"] == "1-2" for m in metrics)
