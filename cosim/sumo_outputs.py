"""SUMO's own outputs of a run, and the files that let ``sumo-gui`` replay it.

Switched in the scenario's ``[outputs]`` (none of them changes what is simulated, so none is
part of the run id):

- ``tripinfo`` → ``tripinfo.xml`` (``--tripinfo-output``, unfinished trips included): per
  vehicle its trip, per taxi a ``<taxi customers=.. occupiedDistance=.. occupiedTime=..>``
  element, per person a ``<personinfo>`` with its ``<ride waitingTime=.. vehicle=..>``
  (a cancelled rider rode ``vehicle="NULL"``).
- ``fcd`` → ``fcd.xml.gz`` every ``fcd_period_s``: lon/lat (``--fcd-output.geo``), speed,
  lane and, for taxis, ``device.taxi.state`` (0 empty, 1 on the way to a pickup, 2 occupied,
  3 both; ``--fcd-output.params``). Large: off by default.
- ``edgedata`` → ``edgedata.xml``: an ``<edgeData>`` mean-data file over the intervals of
  ``edge_speeds.csv`` (``record_interval_s``; SUMO's interval [t - Δ, t) against our
  samples at t - Δ + 10 s ... t, every ``travel_time.sample_period_s``).
- ``sumocfg`` → ``run.sumocfg`` (SUMO's own ``--save-configuration``, relative paths) with
  the run's command line (network, taxi type, background routes, seed, step length, taxi
  device options), its end time and ``taxis.rou.xml`` (the fleet as inserted at t = 0);
  beside it ``requests.rou.xml``, the run's requests as SUMO persons with a taxi ride. The
  configuration writes no outputs (a replay never overwrites the run's files).

What ``sumo-gui -c run.sumocfg`` replays: the network, the background traffic (same routes,
same seed) and the taxis' insertion; the idle taxis then cruise by SUMO's idle algorithm. It
does not replay our dispatch decisions: matching, pooling and routes come from the controller
at run time, so in a plain replay nobody dispatches the taxis (``traci`` dispatch without a
client), and the traffic diverges from the run as soon as the first taxi is dispatched.
``sumo-gui -c run.sumocfg -r <background routes>,taxis.rou.xml,requests.rou.xml
--device.taxi.dispatch-algorithm greedy`` lets SUMO's greedy dispatcher serve the same requests
instead (riders then never cancel). To watch our own decisions, run with ``--gui``.
"""

from __future__ import annotations

import subprocess
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from cosim.scenario import Policy, Scenario, sumo_dispatch
from cosim.state import TripStatus
from cosim.world import TAXI_TYPE, taxi_line, xml_text
from sumo_net.binaries import sumo_env, tool_failure

TRIPINFO = "tripinfo.xml"
FCD = "fcd.xml.gz"
EDGEDATA = "edgedata.xml"
EDGEDATA_ADD = "edgedata.add.xml"
SUMOCFG = "run.sumocfg"
REPLAY_SUMOCFG = "replay.sumocfg"
REPLAY_PREFIX = "replay-"  #: what a replay's outputs are called (SUMO's --output-prefix)
TAXI_ROUTES = "taxis.rou.xml"
REQUEST_ROUTES = "requests.rou.xml"


def dispatch_options(scenario: Scenario) -> list[str]:
    """The taxi device's options for a ``sumo-*`` baseline (none for our own dispatch)."""
    if sumo_dispatch(scenario.policy) is None:
        return []
    sd = scenario.sumo_dispatch
    out = ["--device.taxi.dispatch-period", f"{sd.period_s:g}"]
    params: dict[str, str] = {}
    for kv in filter(None, scenario.sumo.dispatch_params.split(",")):
        key, _, value = kv.partition(":")
        params[key.strip()] = value.strip()
    if scenario.policy is Policy.SUMO_GREEDY_SHARED:
        # SUMO's pooling bound is a travel-time loss; α - 1 is the nearest to our distance α
        params.update(relLossThreshold=f"{scenario.matching.alpha - 1:g}",
                      absLossThreshold=f"{sd.abs_loss_threshold_s:g}")
    if params:
        out += ["--device.taxi.dispatch-algorithm.params",
                ",".join(f"{k}:{v}" for k, v in params.items())]
    return out



def output_options(scenario: Scenario, run_dir: Path) -> tuple[list[Path], list[str]]:
    """(additional files, options) for the outputs ``[outputs]`` switches on."""
    o = scenario.outputs
    additional: list[Path] = []
    options: list[str] = []
    if o.tripinfo:
        options += ["--tripinfo-output", str(run_dir / TRIPINFO),
                    "--tripinfo-output.write-unfinished", "true"]
    if o.fcd:
        options += ["--fcd-output", str(run_dir / FCD), "--fcd-output.geo", "true",
                    "--fcd-output.params", "device.taxi.state",
                    "--device.fcd.period", f"{o.fcd_period_s:g}"]
    if o.edgedata:
        root = ET.Element("additional")
        ET.SubElement(root, "edgeData", id="edge_speeds", file=EDGEDATA,
                      period=f"{scenario.record_interval_s:g}", excludeEmpty="true")
        (run_dir / EDGEDATA_ADD).write_text(xml_text(root))
        additional.append(run_dir / EDGEDATA_ADD)
    return additional, options


def write_sumocfg(command: list[str], scenario: Scenario, run_dir: Path) -> Path:
    """``run.sumocfg`` from the run's command line (outputs left out), plus the fleet's route
    file and the run's end, saved by SUMO itself (it writes the file and exits)."""
    cmd = list(command)
    routes = [str(run_dir / TAXI_ROUTES)]
    if "--route-files" in cmd:
        i = cmd.index("--route-files")
        cmd[i + 1] = ",".join([cmd[i + 1], *routes])
    else:
        cmd += ["--route-files", *routes]
    path = run_dir / SUMOCFG
    cmd += ["--end", f"{scenario.duration_s:g}", "--save-configuration", str(path),
            "--save-configuration.relative", "true"]
    if scenario.sumo.additional_files or scenario.sumo.extra_args:
        # the user's detectors and output options: a replay writes replay-<name>, never the run's
        cmd += ["--output-prefix", REPLAY_PREFIX]
    done = subprocess.run(cmd, env=sumo_env(), capture_output=True, text=True, check=False)
    if done.returncode != 0:
        raise tool_failure("sumo", done.returncode, done.stderr, path)
    if not path.is_file():
        raise RuntimeError(f"SUMO could not write {path}: {done.stderr.strip()}")
    _absolute_outside(path, run_dir)
    return path


def _absolute_outside(cfg: Path, run_dir: Path) -> None:
    """Keep the configuration's paths into the run folder relative (the folder may move, as a
    sweep's does) and make those outside it (the network) absolute."""
    tree = ET.parse(cfg)
    inside = run_dir.resolve()
    for tag in ("net-file", "route-files", "additional-files"):
        for element in tree.getroot().iter(tag):
            files = [(cfg.parent / f).resolve() for f in element.get("value", "").split(",")]
            element.set("value", ",".join(
                str(f.relative_to(inside)) if f.is_relative_to(inside) else str(f)
                for f in files))
    tree.write(cfg, encoding="UTF-8", xml_declaration=True)


def write_replay_routes(controller, run_dir: Path) -> None:
    """``taxis.rou.xml`` (every taxi where the run inserted it, at t = 0) and
    ``requests.rou.xml`` (the requests offered to taxis as persons with one taxi ride; a
    ``zero_length`` one, from a point to itself, is left out: SUMO's taxi device cannot serve it)."""
    net = controller.net
    taxis = ET.Element("routes")
    for k, taxi in enumerate(controller.taxis):
        edge = net.edge_ids[controller.start_edges[k]] if k < len(controller.start_edges) \
            else ""
        if not edge:
            continue
        vehicle = ET.SubElement(taxis, "vehicle", id=taxi.id, type=TAXI_TYPE, depart="0",
                                departPos="random", departSpeed="0", line=taxi_line(taxi.group))
        ET.SubElement(vehicle, "route", edges=str(edge))
    (run_dir / TAXI_ROUTES).write_text(xml_text(taxis))
    persons = ET.Element("routes")
    for trip in controller.trips[:controller.issued]:
        if trip.status is TripStatus.ZERO_LENGTH:
            continue
        r = trip.request
        person = ET.SubElement(persons, "person", id=r.id, depart=f"{r.time_s:.2f}",
                               departPos=f"{trip.depart_pos_m:.2f}")
        ET.SubElement(person, "ride", attrib={
            "from": str(net.edge_ids[r.origin_edge]), "to": str(net.edge_ids[r.destination_edge]),
            "arrivalPos": f"{trip.arrival_pos_m:.2f}", "lines": taxi_line(r.group)})
    (run_dir / REQUEST_ROUTES).write_text(xml_text(persons))
    if (run_dir / SUMOCFG).is_file():
        write_replay_sumocfg(run_dir)


def write_replay_sumocfg(run_dir: Path) -> Path:
    """``replay.sumocfg``: ``run.sumocfg`` with the run's requests (``requests.rou.xml``) and
    SUMO's greedy dispatcher serving them (every 10 s) where the run's own controller
    dispatched (``traci``), so that ``sumo-gui -c replay.sumocfg`` shows the same persons
    being picked up and dropped off. It replays the network, the background traffic, the
    fleet's start and the requests; not our matching, pooling or routes (SUMO's greedy makes
    those), nor cancellations after T_m (SUMO's riders wait until served). Whatever it writes
    is called ``replay-<name>`` (``--output-prefix``), so it never overwrites the run's files."""
    tree = ET.parse(run_dir / SUMOCFG)
    root = tree.getroot()
    routes = root.find(".//route-files")
    if routes is not None:
        files = [f for f in routes.get("value", "").split(",") if f]
        routes.set("value", ",".join([*files, REQUEST_ROUTES]))
    algorithm = root.find(".//device.taxi.dispatch-algorithm")
    if algorithm is not None and algorithm.get("value") == "traci":
        algorithm.set("value", "greedy")
        parent = next(p for p in root.iter() if algorithm in list(p))
        if root.find(".//device.taxi.dispatch-period") is None:
            ET.SubElement(parent, "device.taxi.dispatch-period", value="10")
    if root.find(".//output-prefix") is None:
        output = root.find("output")
        if output is None:
            output = ET.SubElement(root, "output")
        ET.SubElement(output, "output-prefix", value=REPLAY_PREFIX)
    path = run_dir / REPLAY_SUMOCFG
    ET.indent(tree, space="    ")
    tree.write(path, encoding="UTF-8", xml_declaration=True)
    return path


def read_edgedata(path: Path) -> dict[tuple[float, str], tuple[float, float]]:
    """(interval end s, edge) → (mean vehicles on the edge, mean speed m/s) of an edgeData
    file (vehicles = sampledSeconds / interval length)."""
    out: dict[tuple[float, str], tuple[float, float]] = {}
    for interval in ET.parse(path).getroot().iter("interval"):
        begin, end = float(interval.attrib["begin"]), float(interval.attrib["end"])
        for edge in interval.iter("edge"):
            sampled = float(edge.get("sampledSeconds", 0))
            if sampled > 0 and "speed" in edge.attrib:
                out[(end, edge.attrib["id"])] = (sampled / (end - begin),
                                                 float(edge.attrib["speed"]))
    return out


def read_tripinfo_taxis(path: Path) -> dict[str, dict[str, float]]:
    """Per taxi of a tripinfo.xml: routeLength (m) and its taxi device's customers,
    occupiedDistance (m) and occupiedTime (s), summed over its ``lives`` (a taxi SUMO took
    out and the world put back has one tripinfo per life)."""
    out: dict[str, dict[str, float]] = {}
    for trip in ET.parse(path).getroot().iter("tripinfo"):
        taxi = trip.find("taxi")
        if taxi is not None:
            life = {"route_length_m": float(trip.attrib["routeLength"]),
                    **{k: float(taxi.attrib[k]) for k in
                       ("customers", "occupiedDistance", "occupiedTime")}, "lives": 1.0}
            before = out.get(trip.attrib["id"])
            out[trip.attrib["id"]] = life if before is None else \
                {k: before[k] + v for k, v in life.items()}
    return out


def tripinfo_cross_check(run_dir: Path, tolerance_m: float = 0.5) -> list[str]:
    """SUMO's ``tripinfo.xml`` read back against our records of a finished run: every taxi in
    both, its routeLength = our odometer (``taxi_distance.csv`` km_total) and its
    occupiedDistance = our one- plus two-aboard distance within ``tolerance_m`` (neither is
    compared for a taxi put back: the step in which SUMO took it out is in SUMO's figures
    only), its customers adding up to our completed rides. One line per disagreement (none:
    they agree)."""
    import pandas as pd

    taxis = read_tripinfo_taxis(run_dir / TRIPINFO)
    ours = pd.read_csv(run_dir / "taxi_distance.csv").set_index("taxi")
    out = []
    if sorted(taxis) != sorted(ours.index.astype(str)):
        out.append(f"taxis: tripinfo has {len(taxis)}, taxi_distance.csv {len(ours)}")
    for taxi, t in taxis.items():
        if taxi not in ours.index or t["lives"] > 1:
            continue
        row = ours.loc[taxi]
        occupied = 1000 * (row.km_one_aboard + row.km_two_aboard)
        for what, sumo, mine in (("routeLength", t["route_length_m"], 1000 * row.km_total),
                                 ("occupiedDistance", t["occupiedDistance"], occupied)):
            if abs(sumo - mine) > tolerance_m:
                out.append(f"{taxi}: tripinfo {what} {sumo:.1f} m, ours {mine:.1f} m")
                break
    requests = pd.read_csv(run_dir / "requests.csv", usecols=["status"])
    done = int((requests.status == "completed").sum())
    customers = int(sum(t["customers"] for t in taxis.values()))
    if customers != done:
        out.append(f"customers: tripinfo {customers}, our completed rides {done}")
    return out


def speeds_agreement(edge_speeds_csv: Path, edgedata_xml: Path) -> dict[str, float]:
    """How ``edge_speeds.csv`` and ``edgedata.xml`` agree on the (interval, edge) pairs both
    have: their count, those only one has, the median and 90th percentile of the relative
    speed difference and the correlation of the mean vehicle counts."""
    import pandas as pd

    ours = pd.read_csv(edge_speeds_csv)
    sumo = read_edgedata(edgedata_xml)
    ours_keys = {(float(t), str(e)): (n, v) for t, e, n, v in
                 ours[["time_s", "edge", "vehicles_mean", "speed_mps"]].itertuples(index=False)}
    both = sorted(set(ours_keys) & set(sumo))
    a = np.array([ours_keys[k] for k in both]).reshape(-1, 2)
    b = np.array([sumo[k] for k in both]).reshape(-1, 2)
    rel = np.abs(a[:, 1] - b[:, 1]) / np.maximum(b[:, 1], 0.1)
    return {"pairs": len(both), "only_ours": len(set(ours_keys) - set(sumo)),
            "only_sumo": len(set(sumo) - set(ours_keys)),
            "intervals_ours": len({k[0] for k in ours_keys}),
            "intervals_sumo": len({k[0] for k in sumo}),
            "speed_rel_diff_median": float(np.median(rel)) if len(rel) else float("nan"),
            "speed_rel_diff_p90": float(np.percentile(rel, 90)) if len(rel) else float("nan"),
            "vehicles_corr": float(np.corrcoef(a[:, 0], b[:, 0])[0, 1]) if len(a) > 2
            else float("nan")}
