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
from xml.sax.saxutils import quoteattr

import numpy as np

from cosim.controller import TripStatus
from cosim.scenario import Policy, Scenario
from cosim.world import TAXI_TYPE
from sumo_net.binaries import sumo_env, tool_failure

TRIPINFO = "tripinfo.xml"
FCD = "fcd.xml.gz"
EDGEDATA = "edgedata.xml"
EDGEDATA_ADD = "edgedata.add.xml"
SUMOCFG = "run.sumocfg"
TAXI_ROUTES = "taxis.rou.xml"
REQUEST_ROUTES = "requests.rou.xml"


def dispatch_options(scenario: Scenario) -> list[str]:
    """The taxi device's options for a ``sumo-*`` baseline (none for our own dispatch)."""
    if scenario.policy.sumo_dispatch is None:
        return []
    sd = scenario.sumo_dispatch
    out = ["--device.taxi.dispatch-period", f"{sd.period_s:g}"]
    if scenario.policy is Policy.SUMO_GREEDY_SHARED:
        # SUMO's pooling bound is a travel-time loss; α - 1 is the nearest to our distance α
        out += ["--device.taxi.dispatch-algorithm.params",
                f"relLossThreshold:{scenario.matching.alpha - 1:g},"
                f"absLossThreshold:{sd.abs_loss_threshold_s:g}"]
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
        (run_dir / EDGEDATA_ADD).write_text(
            f'<additional>\n    <edgeData id="edge_speeds" file="{EDGEDATA}" '
            f'period="{scenario.record_interval_s:g}" excludeEmpty="true"/>\n</additional>\n')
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
    lines = ["<routes>"]
    for k, taxi in enumerate(controller.taxis):
        edge = net.edge_ids[controller._start_edges[k]] if k < len(controller._start_edges) \
            else ""
        if not edge:
            continue
        lines.append(f'    <vehicle id={quoteattr(taxi.id)} type="{TAXI_TYPE}" depart="0" '
                     f'departPos="random" departSpeed="0" line="taxi">\n'
                     f'        <route edges={quoteattr(str(edge))}/>\n    </vehicle>')
    lines.append("</routes>")
    (run_dir / TAXI_ROUTES).write_text("\n".join(lines) + "\n")
    lines = ["<routes>"]
    for trip in controller.trips[:controller._next_trip]:
        if trip.status is TripStatus.ZERO_LENGTH:
            continue
        r = trip.request
        lines.append(
            f'    <person id={quoteattr(r.id)} depart="{r.time_s:.2f}" '
            f'departPos="{trip.depart_pos_m:.2f}">\n'
            f'        <ride from={quoteattr(str(net.edge_ids[r.origin_edge]))} '
            f'to={quoteattr(str(net.edge_ids[r.destination_edge]))} '
            f'arrivalPos="{trip.arrival_pos_m:.2f}" lines="taxi"/>\n    </person>')
    lines.append("</routes>")
    (run_dir / REQUEST_ROUTES).write_text("\n".join(lines) + "\n")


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
    occupiedDistance (m) and occupiedTime (s)."""
    out: dict[str, dict[str, float]] = {}
    for trip in ET.parse(path).getroot().iter("tripinfo"):
        taxi = trip.find("taxi")
        if taxi is not None:
            out[trip.attrib["id"]] = {"route_length_m": float(trip.attrib["routeLength"]),
                                      **{k: float(taxi.attrib[k]) for k in
                                      ("customers", "occupiedDistance", "occupiedTime")}}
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
