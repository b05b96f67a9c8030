"""The rest of a SUMO user's scenario (issue 34, item 1): their route and additional files and
SUMO options, in micro and meso; nothing written outside the run folder."""

from __future__ import annotations

import subprocess
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

from cosim.scenario import load_scenario
from sumo_net.binaries import sumo_binary, sumo_env

EXAMPLES = Path(__file__).resolve().parent.parent / "examples" / "tiny"


@pytest.fixture(scope="module")
def user_files(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("user")
    subprocess.run([sumo_binary("netconvert"), "--node-files", str(EXAMPLES / "tiny.nod.xml"),
                    "--edge-files", str(EXAMPLES / "tiny.edg.xml"), "--proj.utm", "true",
                    "--output-file", str(d / "tiny.net.xml")], check=True, env=sumo_env(),
                   capture_output=True)
    (d / "bg.rou.xml").write_text(
        '<routes><vType id="car" vClass="passenger"/>'
        '<flow id="bg" type="car" begin="0" end="300" number="6" from="D1C1" to="B1A1"/>'
        "</routes>\n")
    (d / "adds").mkdir()
    (d / "adds" / "det.add.xml").write_text(
        '<additional><edgeData id="mine" file="mine.xml" period="300"/></additional>\n')
    return d


@pytest.mark.parametrize("world", ["sumo", "sumo-meso"])
def test_route_additional_files_and_options_reach_sumo(tmp_path, user_files, world):
    from cosim.run import run

    d = user_files
    scenario = load_scenario(EXAMPLES / "persons.toml", [
        f"net={d / 'tiny.net.xml'}", f"demand.persons_file={EXAMPLES / 'persons.rou.xml'}",
        f"world={world}", "duration_s=600", "outputs.fcd=false", "outputs.edgedata=false",
        f"sumo.route_files={d / 'bg.rou.xml'}",
        f"sumo.additional_files={d / 'adds' / 'det.add.xml'}",
        "sumo.extra_args=--summary-output summary.xml --time-to-teleport 200"])
    before = sorted(p.name for p in d.rglob("*"))
    res = run(scenario, tmp_path / "runs")
    assert res.status == "complete", res.summary.get("error")
    assert sorted(p.name for p in d.rglob("*")) == before  # nothing beside the user's files
    out = res.run_dir / "sumo_outputs"
    assert ET.parse(out / "mine.xml").getroot().find("interval") is not None
    steps = ET.parse(out / "summary.xml").getroot().findall("step")
    assert steps and max(int(s.get("inserted")) for s in steps) >= 6 + scenario.fleet.size
    ids = {t.get("id") for t in ET.parse(res.run_dir / "tripinfo.xml").getroot().iter("tripinfo")}
    assert {f"bg.{i}" for i in range(6)} <= ids  # the user's flow drove
    cfg = ET.parse(res.run_dir / "run.sumocfg").getroot()
    assert str(d / "bg.rou.xml") in cfg.find(".//route-files").get("value")
    assert cfg.find(".//time-to-teleport").get("value") == "200"
    assert set(res.summary["inputs"]) == {"net", "demand.persons_file", "sumo.route_files",
                                          "sumo.additional_files"}
    # a replay writes the user's outputs as replay-<name>: the run's own stay as they are
    mine = (out / "mine.xml").read_bytes()
    subprocess.run([sumo_binary("sumo"), "-c", str(res.run_dir / "replay.sumocfg"), "--end",
                    "60"], check=True, env=sumo_env(), capture_output=True, cwd=tmp_path)
    assert (out / "mine.xml").read_bytes() == mine
    assert (out / "replay-mine.xml").is_file() and (out / "replay-summary.xml").is_file()


def test_replay_sumocfg_serves_the_run_s_requests(tmp_path, user_files):
    """replay.sumocfg holds the requests and SUMO's greedy dispatcher: plain SUMO on it picks
    up and drops off the run's persons (what sumo-gui then shows)."""
    from cosim.run import run

    d = user_files
    scenario = load_scenario(EXAMPLES / "persons.toml", [
        f"net={d / 'tiny.net.xml'}", f"demand.persons_file={EXAMPLES / 'persons.rou.xml'}",
        "duration_s=900", "outputs.fcd=false", "outputs.edgedata=false"])
    res = run(scenario, tmp_path / "runs")
    assert res.status == "complete", res.summary.get("error")
    cfg = ET.parse(res.run_dir / "replay.sumocfg").getroot()
    assert cfg.find(".//route-files").get("value").endswith("requests.rou.xml")
    assert cfg.find(".//device.taxi.dispatch-algorithm").get("value") == "greedy"
    subprocess.run([sumo_binary("sumo"), "-c", str(res.run_dir / "replay.sumocfg"),
                    "--tripinfo-output", str(tmp_path / "tripinfo.xml")], check=True,
                   env=sumo_env(), capture_output=True, cwd=tmp_path)
    info = tmp_path / "replay-tripinfo.xml"  # a replay's outputs are called replay-<name>
    requests = {p.get("id") for p in ET.parse(res.run_dir / "requests.rou.xml").getroot()
                .iter("person")}
    rides = {p.get("id"): p.find("ride") for p in ET.parse(info).getroot().iter("personinfo")}
    served = {pid for pid, ride in rides.items() if ride is not None
              and ride.get("vehicle", "NULL").startswith("taxi")}
    assert len(requests) > 10 and served and served <= requests
    assert len(served) >= res.summary["completed"] // 2
    # SUMO's tripinfo read back against our records: they agree, and a record off by 2 m is told
    import pandas as pd

    from cosim.sumo_outputs import tripinfo_cross_check

    assert tripinfo_cross_check(res.run_dir) == []
    dist = pd.read_csv(res.run_dir / "taxi_distance.csv")
    dist.loc[1, "km_total"] += 0.002
    dist.to_csv(res.run_dir / "taxi_distance.csv", index=False)
    assert tripinfo_cross_check(res.run_dir) == [
        f"{dist.taxi[1]}: tripinfo routeLength {1000 * (dist.km_total[1] - 0.002):.1f} m, ours "
        f"{1000 * dist.km_total[1]:.1f} m"]


STANDS = """<additional>
    <parkingArea id="stand1" lane="B1C1_0" startPos="50" endPos="150" roadsideCapacity="10"/>
    <parkingArea id="stand2" lane="C2B2_0" startPos="50" endPos="150" roadsideCapacity="10"/>
    <rerouter id="stands" edges="B1C1">
        <interval begin="0" end="100000">
            <parkingAreaReroute id="stand1"/>
            <parkingAreaReroute id="stand2"/>
        </interval>
    </rerouter>
</additional>
"""


@pytest.mark.parametrize("policy", ["shortest", "sumo-greedyClosest"])
def test_taxistand_idling_and_greedy_closest(tmp_path, user_files, policy):
    """fleet.idle = taxistand with the user's stands: idle taxis park at them (SUMO's stop
    output says so), under our dispatch and under SUMO's greedyClosest."""
    from cosim.run import run

    d = user_files
    stands = tmp_path / "stands.add.xml"
    stands.write_text(STANDS)
    scenario = load_scenario(EXAMPLES / "persons.toml", [
        f"net={d / 'tiny.net.xml'}", f"demand.persons_file={EXAMPLES / 'persons.rou.xml'}",
        f"policy={policy}", "fleet.idle=taxistand", f"sumo.additional_files={stands}",
        "sumo.taxi_params=device.taxi.stands-rerouter=stands", "outputs.fcd=false",
        "outputs.edgedata=false", "sumo.extra_args=--stop-output stops.xml"])
    res = run(scenario, tmp_path / "runs")
    assert res.status == "complete", res.summary.get("error")
    assert 'key="device.taxi.stands-rerouter" value="stands"' in \
        (res.run_dir / "taxi.add.xml").read_text()
    parked = [s for s in ET.parse(res.run_dir / "sumo_outputs" / "stops.xml").getroot()
              .iter("stopinfo") if s.get("parkingArea") in ("stand1", "stand2")]
    assert {s.get("id") for s in parked} <= {f"taxi{i}" for i in range(scenario.fleet.size)}
    assert parked and res.summary["completed"] > 10


def test_dispatch_params_pass_through_and_are_refused_elsewhere():
    from cosim.scenario import ScenarioError, scenario_to_dict
    from cosim.schema import baseline_label
    from cosim.sumo_outputs import dispatch_options

    s = load_scenario(None, ["policy=sumo-greedyShared",
                             "sumo.dispatch_params=routingMode:1,relLossThreshold:0.5"])
    opts = dispatch_options(s)
    params = opts[opts.index("--device.taxi.dispatch-algorithm.params") + 1].split(",")
    # the user's routingMode passes; relLossThreshold comes from α (sumo_dispatch) and wins
    assert params == ["routingMode:1", "relLossThreshold:0.2", "absLossThreshold:300"]
    assert "params routingMode:1" in baseline_label(scenario_to_dict(s))
    with pytest.raises(ScenarioError, match="sumo.dispatch_params"):
        load_scenario(None, ["policy=shortest", "sumo.dispatch_params=routingMode:1"])
    with pytest.raises(ScenarioError, match="fleet.idle = 'taxistand'"):
        load_scenario(None, ["fleet.idle=taxistand"])
    with pytest.raises(ScenarioError, match=r"sumo.taxi_params\[0\]"):
        load_scenario(None, ["sumo.taxi_params=device.taxi.pickUpDuration=3"])


def test_output_options_of_extra_args_land_in_the_run_folder(tmp_path):
    from cosim.scenario import SumoSettings
    from cosim.world import user_sumo_args

    args = user_sumo_args(SumoSettings(extra_args=(
        "--device.taxi.idle-algorithm.output", "../idle.xml", "--log=/elsewhere/log.txt",
        "--weight-files", "w.xml", "--no-warnings")), tmp_path)
    out = tmp_path / "sumo_outputs"
    assert args == ["--device.taxi.idle-algorithm.output", str(out / "idle.xml"),
                    f"--log={out / 'log.txt'}", "--weight-files", "w.xml", "--no-warnings"]


def test_meso_on_a_network_with_sidewalks(tmp_path):
    """A network with sidewalks (lane 0 of every road is pedestrians' only): meso puts a taxi's
    stops back on their own lane after a route change (on lane 0 SUMO refused them and the
    taxi vanished at t = 109 s)."""
    from cosim.run import run

    net = tmp_path / "side.net.xml"
    subprocess.run([sumo_binary("netconvert"), "--node-files", str(EXAMPLES / "tiny.nod.xml"),
                    "--edge-files", str(EXAMPLES / "tiny.edg.xml"), "--proj.utm", "true",
                    "--sidewalks.guess", "true", "--output-file", str(net)], check=True,
                   env=sumo_env(), capture_output=True)
    scenario = load_scenario(EXAMPLES / "persons.toml", [
        f"net={net}", f"demand.persons_file={EXAMPLES / 'persons.rou.xml'}",
        "world=sumo-meso", "outputs.fcd=false", "outputs.edgedata=false"])
    res = run(scenario, tmp_path / "runs")
    assert res.status == "complete", res.summary.get("error")
    assert res.summary["completed"] > 10
