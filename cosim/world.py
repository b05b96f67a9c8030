"""The :class:`World` the controller drives, and its SUMO implementations (the one module that
owns ``libsumo``).

Nothing else in the project imports libsumo. The controller talks to a world in plain values
(edge ids, person ids, numpy arrays). Three worlds implement :class:`World`: :class:`SumoWorld`
(SUMO's microscopic model, ``world = "sumo"``), :class:`SumoMesoWorld` (SUMO's mesoscopic
model, ``"sumo-meso"``) and :class:`cosim.paper_world.PaperWorld` (the paper's macroscopic
world, ``"paper"``). SUMO's own errors come back as :class:`SumoError` with SUMO's message.

SUMO's mesoscopic model (``--mesosim``; sumo.dlr.de/docs/Simulation/Meso.html) moves vehicles
through queues: each edge is cut into segments of about ``--meso-edgelength`` (98 m) and a
vehicle leaves a segment at a time computed from the speed limit, the state of the next
segment (free/jammed headways tauff/taufj/taujf/taujj) and, at the last segment of an edge,
the junction. What it lacks against the microscopic model, and what that means here:

- no lanes and no lane changing (a queue stands for all lanes of an edge; turning lanes get
  separate queues), no sublane model, no opposite-direction driving;
- no positions within a segment: SUMO reports a vehicle at its segment's start, and at
  position 0 of the edge it is leaving while it crosses a junction (SUMO 1.28 gives junctions
  their own segment, ``:<junction edge>:0``); :class:`SumoMesoWorld` interpolates (below);
- no speed dynamics: no acceleration or braking (the speed is the segment's length over the
  computed time to leave it), so taxis drive at their speed limit and stop without slowing;
- stops are served when a vehicle enters the stop's segment: a stop on the vehicle's own
  segment is passed, which :class:`SumoMesoWorld` turns into the brake gap;
- ``setRoute`` drops the stops ahead and ``getDistance`` counts each edge twice (SUMO 1.28):
  made up in :class:`SumoMesoWorld`;
- junctions: with ``--meso-junction-control`` (set here) right of way and traffic lights work
  as in the microscopic model without internal links; actuated traffic lights are not
  supported (ours are static);
- boarding durations of passengers are not supported (our pick-up/drop-off durations are 0
  by default);
- no lane-level outputs (edge-level ones only), no E2/E3 detectors.
Taxis (the taxi device, ``dispatchTaxi`` and its reservations), persons with a taxi ride
stage, stops and teleports work.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import logging
import operator
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np

from cosim.sumo_options import (
    _BOOL_WORDS,
    DEFAULT_OPTIONS,
    FILE_LISTS,
    OWNED_OPTIONS,
    extra_args_problem,
    parse_sumo_args,
    sumo_options,
)
from sumo_net.binaries import sumo_binary, sumo_home

__all__ = ["DEFAULT_OPTIONS", "OWNED_OPTIONS", "extra_args_problem", "parse_sumo_args"]

log = logging.getLogger(__name__)

TAXI_TYPE = "taxi"


class SumoError(RuntimeError):
    """SUMO refused a command or failed while stepping."""


@dataclass(frozen=True)
class TaxiSnapshot:
    """Where every taxi is after the last step (arrays aligned with ``ids``).

    A taxi SUMO has not inserted yet (its start lane was full) has ``in_network`` False, road
    "", odometer, position, route index, riders and brake gap 0: never SUMO's invalid values.
    """

    ids: tuple[str, ...]
    road: tuple[str, ...]  #: current edge id (internal edges start with ':')
    lane_pos_m: np.ndarray
    odometer_m: np.ndarray
    persons: np.ndarray  #: riders aboard
    route_index: np.ndarray  #: index of the current edge in the taxi's route
    brake_gap_m: np.ndarray  #: metres the taxi needs to stop: a stop on its edge nearer is behind it
    #: inserted (departed) in SUMO; left out (empty): all of them
    in_network: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))

    def __post_init__(self) -> None:
        if len(self.in_network) != len(self.ids):
            object.__setattr__(self, "in_network", np.ones(len(self.ids), dtype=bool))


@dataclass(frozen=True)
class EdgeSample:
    """Per-edge vehicle count and mean speed in the last step (edges in network order)."""

    time_s: float
    vehicles: np.ndarray
    mean_speed_mps: np.ndarray


class World(Protocol):
    """What the controller and the run code need from a world; SUMO's taxi-device semantics.

    Ids are strings: edge ids of the run's :class:`~sumo_net.network.Network`, taxi ids as the
    controller names them, person ids = request ids. Contracts the controller relies on:

    - **Time.** ``time_s`` is the simulated time; ``step()`` advances one step of the
      scenario's ``step_length_s``. Everything read between two steps describes the state
      after the last step.
    - **Taxis.** ``add_taxi`` inserts an empty taxi; while it has no stops ahead it behaves as
      the scenario's ``fleet.idle`` says (``randomCircling``: keeps driving on random routes;
      ``stop``: stands). ``taxis()`` is one snapshot of every taxi in insertion order: its
      edge (an id starting with ':' is a junction of SUMO micro, which the controller maps to
      the edge the taxi enters), position on it, odometer (metres driven since insertion,
      never decreasing), riders aboard, index of its edge in ``route(taxi)`` and brake gap
      (a stop on the taxi's own edge less than this far ahead cannot be made: it is behind
      the taxi; 0 where the world has no braking). ``junction_links`` maps each junction
      edge to the edges before and after it (empty where there are none), so the edge a
      taxi on a junction enters is known without reading its route; ``positions_xy()``
      reads every taxi's x/y when asked (positions.csv). A taxi's ``group`` (``fleet.groups``) is
      its SUMO line ``taxi:GROUP``; the paper world, which has no dispatcher, ignores it.
    - **Taxis put back.** A taxi the world took out by itself (SUMO does, at heavy load,
      after a jam teleport that skips a stop or carries the taxi past its route's end, with
      its riders) is put back empty at once, under its id, on the edge it was last seen on,
      as a taxi not yet inserted; its odometer goes on from where it was.
      ``removed_taxis()`` names the taxis put back since it was last called (once each), so
      that the controller ends their riders' trips; the paper world removes none.
    - **Passengers.** ``add_passenger`` makes a person wait at a position for a taxi ride to
      another; its reservation id shows in ``new_reservations()`` from the next step on
      (each reservation once). ``remove_passenger`` takes a waiting person out (a cancel).
      A person is picked up when it is in ``riders(taxi)``; it is dropped off — and its ride
      is over — when it is no longer aboard, and it is then listed by
      ``arrived_passengers()`` for the step in which it alighted (a person picked up and
      dropped off within one step shows only there). A person rides on any taxi's line:
      the controller's matcher keeps a rider to its taxi group.
    - **Dispatch.** ``dispatch(taxi, reservations)``: the taxi serves the reservations in
      the listed order; the first mention of a reservation not yet aboard is its pick-up, the
      next its drop-off; a reservation already aboard is listed once (its drop-off). The list
      replaces the taxi's previous stops, and the world gives the taxi its own route through
      them (SUMO: its router's fastest). Pick-ups and drop-offs are stops at the persons'
      positions, dwelling ``fleet.pickup_duration_s`` / ``dropoff_duration_s``.
    - **Routes.** ``set_route(taxi, edges)`` replaces the taxi's route; ``edges`` starts with
      the taxi's current edge (on a SUMO junction: the edge behind it). The world keeps the
      stops of the dispatch that the new route passes, in order; it returns its reason when
      it refuses the route, else None — and ``stop_count(taxi)`` (stops still ahead) tells
      whether a stop was lost. After its last stop a taxi is idle again.
    - **Traffic.** ``sample_edges()``: vehicles on each edge (in network order) and their mean
      speed in the last step; ``vehicles_in_network()`` the accumulation the MFD reads;
      ``teleports`` the vehicles SUMO teleported so far (0 where nothing teleports);
      ``uniform_speed_mps``: the one speed every vehicle moves at, where there is one (the
      paper world; None in SUMO).
    - **Stop positions.** ``pickup_fraction`` / ``dropoff_fraction``: where on its pick-up
      (drop-off) edge a rider waits (alights), as a fraction of the edge's length.
    """

    uniform_speed_mps: float | None
    #: a replaced route keeps the edges already driven in front (SUMO), so the route index goes
    #: on counting from them; False: a new route starts at index 0 (the paper world)
    keeps_driven_edges: bool
    pickup_fraction: float
    dropoff_fraction: float

    @property
    def junction_links(self) -> dict[str, tuple[str, str]]: ...

    @property
    def teleports(self) -> int: ...

    @property
    def time_s(self) -> float: ...

    def step(self) -> None: ...

    def close(self) -> None: ...

    def screenshot(self, path: Path) -> None:
        """Save the view of a world with a GUI into ``path`` (refused where there is none)."""
        ...

    def add_taxi(self, taxi_id: str, edge_id: str, depart_pos: str = "random",
                 group: str = "") -> None: ...

    def taxis(self) -> TaxiSnapshot: ...

    def removed_taxis(self) -> tuple[str, ...]: ...

    def positions_xy(self) -> np.ndarray:
        """(n, 2) network x/y (m) of every taxi, read now; after ``taxis()`` in the same step
        (which puts back a taxi SUMO took out)."""
        ...

    def route(self, taxi_id: str) -> tuple[str, ...]: ...

    def riders(self, taxi_id: str) -> tuple[str, ...]: ...

    def dispatch(self, taxi_id: str, reservation_ids: list[str]) -> None: ...

    def stop_count(self, taxi_id: str) -> int: ...

    def set_route(self, taxi_id: str, edges: list[str]) -> str | None: ...

    def add_passenger(self, person_id: str, from_edge: str, from_pos_m: float,
                      to_edge: str, to_pos_m: float) -> None: ...

    def new_reservations(self) -> dict[str, str]: ...

    def remove_passenger(self, person_id: str) -> None: ...

    def arrived_passengers(self) -> tuple[str, ...]: ...

    def sample_edges(self) -> EdgeSample: ...

    def vehicles_in_network(self) -> float: ...


def brake_gap_m(speed_mps: np.ndarray, decel_mps2: float, step_s: float) -> np.ndarray:
    """Metres a vehicle at ``speed_mps`` covers while braking at ``decel_mps2`` under SUMO's
    default (semi-implicit Euler) update: SUMO's ``brakeGap`` with no headway, the distance it
    checks a new stop against ("too close to brake")."""
    v = np.asarray(speed_mps, dtype=float)
    reduction = decel_mps2 * step_s
    steps = np.floor(v / reduction)
    return step_s * (steps * v - reduction * steps * (steps + 1) / 2)


def taxi_line(group: str = "") -> str:
    """SUMO's line of a taxi of ``group``, and the lines of a ride asking for it: ``taxi:GROUP``
    (``taxi`` with no group; a ride on ``taxi`` may take a taxi of any group)."""
    return f"taxi:{group}" if group else "taxi"


#: SUMO's taxi device ends a taxi's service at ``device.taxi.end``, 8 h by default: the taxi
#: then leaves the network ("taxi vanished" in a longer run)
TAXI_SERVICE_END_DEFAULT_S = 28800.0


def taxi_additional_xml(capacity: int, pickup_s: float, dropoff_s: float,
                        params: tuple[str, ...] | list[str] = (),
                        run_end_s: float = 0.0) -> str:
    """The taxi vehicle type: SUMO's taxi device, ``capacity`` seats, stop dwell times, and the
    user's ``device.taxi.*`` parameters (``KEY=VALUE``, ``sumo.taxi_params``). A run that lasts
    past SUMO's default end of taxi service (``run_end_s``, s) keeps its taxis in service to
    its end (``device.taxi.end``); a shorter one writes the type as it always was."""
    import xml.etree.ElementTree as ET

    keys = {p.partition("=")[0] for p in params}
    if run_end_s >= TAXI_SERVICE_END_DEFAULT_S and "device.taxi.end" not in keys:
        params = (*params, f"device.taxi.end={run_end_s + 3600.0:g}")
    root = ET.Element("additional")
    vtype = ET.SubElement(root, "vType", id=TAXI_TYPE, vClass="taxi",
                          personCapacity=str(capacity), color="yellow")
    for key, value in (("has.taxi.device", "true"), ("device.taxi.pickUpDuration",
                       str(pickup_s)), ("device.taxi.dropOffDuration", str(dropoff_s)),
                       *(p.partition("=")[::2] for p in params)):
        ET.SubElement(vtype, "param", key=key, value=value)
    return xml_text(root)


def xml_text(root) -> str:
    """An ElementTree element as the text of a SUMO input file (indented 4 spaces)."""
    import xml.etree.ElementTree as ET

    ET.indent(root, space="    ")
    return ET.tostring(root, encoding="unicode") + "\n"


#: elements of additional files whose ``file`` attribute SUMO writes (detectors, mean data,
#: probes), and the ``output`` attribute of calibrators
OUTPUT_ELEMENTS = frozenset({
    "e1Detector", "inductionLoop", "e2Detector", "laneAreaDetector", "e3Detector",
    "entryExitDetector", "instantInductionLoop", "edgeData", "laneData", "edgeRelations",
    "tazRelations", "routeProbe", "vTypeProbe"})
CALIBRATOR_ELEMENTS = frozenset({"calibrator", "routeProbe"})
#: attributes of additional files that name files SUMO reads (kept pointing at them)
INPUT_ATTRIBUTES = {"include": "href", "rerouter": "file", "variableSpeedSign": "file"}
#: where a run keeps copies of the user's additional files that write outputs
USER_INPUTS_DIR = "sumo_inputs"
#: where a run's SUMO outputs asked for by the user's files or options go
USER_OUTPUTS_DIR = "sumo_outputs"


def _writes_outputs(path: Path) -> bool:
    import xml.etree.ElementTree as ET

    for _, el in ET.iterparse(path):
        if (el.tag in OUTPUT_ELEMENTS and el.get("file")) or \
                (el.tag in CALIBRATOR_ELEMENTS and el.get("output")):
            return True
    return False


def _redirected_copy(path: Path, run_dir: Path) -> Path:
    """A copy of the additional file ``path`` in the run folder whose outputs go into
    ``run_dir/sumo_outputs`` (by their file names) and whose inputs still name the user's
    files (absolute paths); SUMO would otherwise write them beside the user's file."""
    import xml.etree.ElementTree as ET

    tree = ET.parse(path)
    outputs = run_dir / USER_OUTPUTS_DIR
    outputs.mkdir(exist_ok=True)
    for el in tree.getroot().iter():
        for attr in (["file"] if el.tag in OUTPUT_ELEMENTS else []) + \
                (["output"] if el.tag in CALIBRATOR_ELEMENTS else []):
            if el.get(attr):
                el.set(attr, str(outputs / Path(el.get(attr, "")).name))
        attr = INPUT_ATTRIBUTES.get(el.tag, "")
        if attr and el.get(attr):
            el.set(attr, str((path.parent / el.get(attr, "")).resolve()))
    target = run_dir / USER_INPUTS_DIR / path.name
    target.parent.mkdir(exist_ok=True)
    tree.write(target, encoding="UTF-8", xml_declaration=True)
    return target


#: attributes that name edges (lists: space-separated), lanes, and stopping places
EDGE_ATTRIBUTES = ("edge", "from", "to", "edges", "via", "lane", "lanes")
STOP_ATTRIBUTES = ("busStop", "trainStop", "containerStop", "chargingStation", "parkingArea")
ID_REFERENCES = ("route", "type")


def _outside(el, edges: set[str], gone: set[str]) -> bool:
    """Whether the element (or one inside it) names an edge not in ``edges`` or an id in
    ``gone`` (a stop or route left out before)."""
    for node in el.iter():
        for attr in EDGE_ATTRIBUTES:
            for ref in (node.get(attr) or "").split():
                edge = ref.rpartition("_")[0] if attr.startswith("lane") else ref
                if edge and not edge.startswith(":") and edge not in edges:
                    return True
        for attr in (*STOP_ATTRIBUTES, *ID_REFERENCES):
            if node.get(attr) in gone:
                return True
    return False


def keep_to_component(paths: list[Path], component_net: Path, run_dir: Path) -> list[Path]:
    """The user's route and additional files for a run that drives on the largest strongly
    connected part of their network (``network.net.xml``): elements on edges outside it
    (stops, detectors, POIs on lanes, routes, vehicles and their stops there) are left out, in
    copies in ``run_dir/sumo_inputs`` (files without such elements are used as they are), and
    counted in the log; SUMO would refuse the run otherwise."""
    import xml.etree.ElementTree as ET

    edges = {el.get("id", "") for _, el in ET.iterparse(component_net)
             if el.tag == "edge" and el.get("function") != "internal"}
    gone: set[str] = set()
    out = []
    for path in paths:
        tree = ET.parse(path)
        root = tree.getroot()
        dropped = [el for el in list(root) if _outside(el, edges, gone)]
        if not dropped:
            out.append(path)
            continue
        for el in dropped:
            root.remove(el)
            if el.get("id"):
                gone.add(el.get("id", ""))
        log.warning("%s: %d element(s) on edges outside the part of the network the run "
                    "drives on left out (%s)", path, len(dropped),
                    ", ".join(sorted({el.tag for el in dropped})))
        target = run_dir / USER_INPUTS_DIR / path.name
        target.parent.mkdir(exist_ok=True)
        tree.write(target, encoding="UTF-8", xml_declaration=True)
        out.append(target)
    return out


def user_sumo_args(settings, run_dir: Path | None = None) -> list[str]:
    """The scenario's ``[sumo]`` section (:class:`cosim.scenario.SumoSettings`: its route and
    additional files and extra options) as command-line tokens for :func:`sumo_command`.

    Nothing is written outside ``run_dir``: an additional file with detectors, mean data or
    calibrators that write files is used through a copy in ``run_dir/sumo_inputs`` whose
    outputs go into ``run_dir/sumo_outputs``, and so do the files of output and report
    options in ``extra_args`` (``--summary-output x.xml`` → ``sumo_outputs/x.xml``). On a
    run that drives on part of the network, the files keep to it (:func:`keep_to_component`)."""
    out: list[str] = []
    adds = [Path(p).resolve() for p in settings.additional_files]
    routes = [Path(p).resolve() for p in settings.route_files]
    component = run_dir / "network.net.xml" if run_dir is not None else None
    if run_dir is not None and component is not None and component.is_file():
        kept = keep_to_component([*adds, *routes], component, run_dir)
        adds, routes = kept[:len(adds)], kept[len(adds):]
    if routes:
        out += ["--route-files", ",".join(str(p) for p in routes)]
    if run_dir is not None:
        adds = [_redirected_copy(p, run_dir) if _writes_outputs(p) else p for p in adds]
    if adds:
        out += ["--additional-files", ",".join(str(p) for p in adds)]
    args = list(settings.extra_args)
    if run_dir is not None and args:
        options = sumo_options()
        i = 0
        while i < len(args):
            name, eq, value = args[i].lstrip("-").partition("=")
            opt = options.get(name)
            if opt is not None and opt.type == "FILE" and (
                    opt.section in ("output", "report") or opt.name.endswith("output")
                    or opt.name.startswith("save-state")):
                (run_dir / USER_OUTPUTS_DIR).mkdir(exist_ok=True)
                if eq:
                    args[i] = f"--{opt.name}={run_dir / USER_OUTPUTS_DIR / Path(value).name}"
                elif i + 1 < len(args):
                    args[i + 1] = str(run_dir / USER_OUTPUTS_DIR / Path(args[i + 1]).name)
                    i += 1
            i += 1
    return out + args


def sumo_command(net: Path, additional: list[Path], routes: list[Path], seed: int,
                 step_length_s: float, idle: str, extra: list[str] | None = None,
                 dispatch: str = "traci") -> list[str]:
    """SUMO's command line, one token per element; ``dispatch`` is the taxi device's dispatch
    algorithm (``traci``: the controller dispatches). In ``extra``, ``--route-files`` and
    ``--additional-files`` add their files to the run's own (the user's files after ours: SUMO
    reads them in order), and an option of :data:`DEFAULT_OPTIONS` replaces our value."""
    files: dict[str, list[str]] = {"additional-files": [str(p) for p in additional],
                                   "route-files": [str(p) for p in routes]}
    defaults = dict(DEFAULT_OPTIONS)
    rest: list[str] = []
    tokens = list(extra or [])
    i = 0
    while i < len(tokens):
        name, eq, value = tokens[i].lstrip("-").partition("=")
        if tokens[i].startswith("--") and name in (*FILE_LISTS, *DEFAULT_OPTIONS):
            nxt = tokens[i + 1] if i + 1 < len(tokens) else ""
            if not eq and (DEFAULT_OPTIONS.get(name) != "true" or nxt.lower() in _BOOL_WORDS):
                i += 1
                value = nxt
            elif not eq:  # a bare boolean
                value = "true"
            if name in FILE_LISTS:
                files[name] += [v for v in value.split(",") if v]
            else:
                defaults[name] = value
        else:
            rest.append(tokens[i])
        i += 1
    cmd = [
        sumo_binary("sumo"),
        "--net-file", str(net),
        "--seed", str(seed),
        "--step-length", str(step_length_s),
        "--device.taxi.dispatch-algorithm", dispatch,
        "--device.taxi.idle-algorithm", idle,
    ]
    for name, value in defaults.items():
        cmd += [f"--{name}", value]
    for name in FILE_LISTS:
        if files[name]:
            cmd += [f"--{name}", ",".join(files[name])]
    return cmd + rest


#: sumo-gui starts at once, closes at the end and opens large enough to see the taxis
GUI_OPTIONS = ["--start", "true", "--quit-on-end", "true", "--window-size", "1200,900"]


def gui_command(command: list[str]) -> list[str]:
    """The same command line for ``sumo-gui``: its binary, started at once, closed at the end."""
    return [sumo_binary("sumo-gui"), *command[1:], *GUI_OPTIONS]


@contextlib.contextmanager
def _proj_environment():
    """PROJ_LIB/PROJ_DATA of the wheel's PROJ database while a SUMO child starts (as the
    wheel's own launchers set them; without them sumo-gui prints "Cannot find proj.db" and
    shows no geo-coordinates); the process's own environment is restored after."""
    import os

    from sumo_net.binaries import sumo_env

    saved = {k: os.environ.get(k) for k in ("PROJ_LIB", "PROJ_DATA")}
    env = sumo_env()
    os.environ.update({k: env[k] for k in saved if k in env})
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


class SumoWorld:
    """A running SUMO simulation driven through libsumo (one per process), or, with ``gui``,
    through traci in a ``sumo-gui`` window (libsumo and traci share their API; only the
    module and the binary differ)."""

    pickup_fraction = 0.5  # mid-edge kerbside stops
    keeps_driven_edges = True
    uniform_speed_mps: float | None = None  # traffic sets each vehicle's speed
    dropoff_fraction = 0.5

    def __init__(self, command: list[str], edge_ids: list[str], gui: bool = False):
        import os

        os.environ.setdefault("SUMO_HOME", str(sumo_home()))
        if gui:
            import traci as ts

            self._stage = ts.simulation.Stage
            command = gui_command(command)
        else:
            import libsumo as ts

            self._stage = ts.TraCIStage
        self._ts = ts
        self._edge_ids = list(edge_ids)
        self._edge_index = {e: k for k, e in enumerate(self._edge_ids)}
        self._taxis: list[str] = []
        self._taxi_start: list[tuple[str, str]] = []  # each taxi's (start edge, group)
        self._odometer_base = np.zeros(0)  # metres driven by a taxi's earlier lives
        self._rows: list[tuple] = []  # the taxis' variables as last read
        self._removed: list[str] = []  # taxis put back, not yet told (removed_taxis)
        self._lives = 0  # taxis put back so far (names their new start routes)
        self._teleports = 0
        try:
            if gui:  # sumo-gui is a child process: it finds PROJ's data through the environment
                with _proj_environment():
                    ts.start(command)
            else:
                ts.start(command)
        except ts.TraCIException as exc:
            raise SumoError(f"SUMO did not start: {exc}") from exc
        except Exception as exc:  # libsumo raises a plain error for bad command lines
            raise SumoError(f"SUMO did not start: {exc}") from exc
        c = ts.constants
        self._taxi_vars = [c.VAR_ROAD_ID, c.VAR_LANEPOSITION, c.VAR_DISTANCE,
                           c.VAR_PERSON_NUMBER, c.VAR_ROUTE_INDEX, c.VAR_SPEED]
        self._taxi_decel = float(ts.vehicletype.getDecel(TAXI_TYPE))
        self._step_s = float(ts.simulation.getDeltaT())
        self._taxi_row = operator.itemgetter(*self._taxi_vars)
        # libsumo's module functions wrap the compiled ones; calling those directly saves a
        # Python frame per edge per sample (traci, for the gui, has no compiled module)
        native = getattr(ts, "_libsumo", None)
        self._edge_count = getattr(native, "edge_getLastStepVehicleNumber",
                                   ts.edge.getLastStepVehicleNumber)
        self._edge_speed = getattr(native, "edge_getLastStepMeanSpeed",
                                   ts.edge.getLastStepMeanSpeed)
        self._taxi_results = getattr(native, "vehicle_getSubscriptionResults",
                                     ts.vehicle.getSubscriptionResults)
        self._vehicle_road = getattr(native, "vehicle_getRoadID", ts.vehicle.getRoadID)
        self.step_wall_s = 0.0  #: wall time spent inside SUMO's steps
        self.step_cpu_s = 0.0  #: CPU time of this process spent inside them
        self.steps = 0  #: steps taken

    # -- time ------------------------------------------------------------------------------
    @property
    def time_s(self) -> float:
        return float(self._ts.simulation.getTime())

    def step(self) -> None:
        """Advance SUMO by one step."""
        t0, c0 = time.perf_counter(), time.process_time()
        try:
            self._ts.simulationStep()
        except self._ts.TraCIException as exc:
            raise SumoError(f"SUMO failed at t={self.time_s:.0f} s: {exc}") from exc
        finally:
            self.step_wall_s += time.perf_counter() - t0
            self.step_cpu_s += time.process_time() - c0
            self.steps += 1

    @property
    def teleports(self) -> int:
        """Vehicles SUMO teleported so far, of every kind. Read from SUMO's statistics, which
        count meso's teleports too (``getStartingTeleportNumber`` misses every one of them);
        after the simulation closed, the last count read."""
        try:
            self._teleports = int(self._ts.simulation.getParameter("", "stats.teleports.total"))
        except Exception:  # closed
            pass
        return self._teleports

    def close(self) -> None:
        _ = self.teleports  # the count at the end, kept for the summary read after the close
        try:
            self._ts.close()
        except Exception:  # already closed
            pass

    # -- taxis -----------------------------------------------------------------------------
    def add_taxi(self, taxi_id: str, edge_id: str, depart_pos: str = "random",
                 group: str = "") -> None:
        """Insert an empty taxi on ``edge_id`` now; it cruises by the idle algorithm. A taxi of
        a group has SUMO's line ``taxi:GROUP`` (:func:`taxi_line`)."""
        self._insert_taxi(taxi_id, f"start_{taxi_id}", edge_id, depart_pos, group)
        self._taxis.append(taxi_id)
        self._taxi_start.append((edge_id, group))
        self._odometer_base = np.append(self._odometer_base, 0.0)

    def _insert_taxi(self, taxi_id: str, route_id: str, edge_id: str, depart_pos: str,
                     group: str) -> None:
        self._ts.route.add(route_id, [edge_id])
        self._ts.vehicle.add(taxi_id, route_id, typeID=TAXI_TYPE, depart="now",
                             line=taxi_line(group), departPos=depart_pos, departSpeed="0")
        self._ts.vehicle.subscribe(taxi_id, self._taxi_vars)

    def removed_taxis(self) -> tuple[str, ...]:
        out, self._removed = tuple(self._removed), []
        return out

    def _taxi_columns(self) -> list[tuple]:
        """The subscribed variables of every taxi after the last step: one tuple per
        variable, in the order of ``self._taxi_vars``; a taxi SUMO took out is put back first."""
        results = self._taxi_results  # one taxi at a time: 2-3× cheaper than all at once
        try:
            rows = [self._taxi_row(results(t)) for t in self._taxis]
        except (KeyError, TypeError):  # libsumo answers {} for a vanished taxi, traci None
            for k, t in enumerate(self._taxis):
                if not results(t):
                    self._put_back(k)
            rows = [self._taxi_row(results(t)) for t in self._taxis]
        self._rows = rows
        return list(zip(*rows, strict=True)) if rows else [()] * len(self._taxi_vars)

    def _put_back(self, k: int) -> None:
        """Put taxi ``k``, which SUMO took out of the simulation, back: empty, on the edge
        it was last seen on (its start edge if that was a junction), its odometer going on."""
        taxi_id = self._taxis[k]
        end = self._ts.vehicletype.getParameter(TAXI_TYPE, "device.taxi.end")
        end_s = float(end) if end else TAXI_SERVICE_END_DEFAULT_S
        if self.time_s >= end_s:
            raise SumoError(f"taxi {taxi_id} left the simulation at t={self.time_s:.0f} s, "
                            f"after its service ended (device.taxi.end = {end_s:g} s)")
        start_edge, group = self._taxi_start[k]
        edge = start_edge
        if k < len(self._rows):
            c = self._ts.constants
            last = dict(zip(self._taxi_vars, self._rows[k], strict=True))
            if last[c.VAR_ROAD_ID] in self._edge_index:
                edge = last[c.VAR_ROAD_ID]
            if last[c.VAR_ROUTE_INDEX] != c.INVALID_INT_VALUE:
                self._odometer_base[k] += last[c.VAR_DISTANCE]
        self._lives += 1
        log.warning("SUMO took taxi %s out of the simulation at t=%.0f s (its riders with "
                    "it; a jam teleport at heavy load does: sumo.extra_args = "
                    "['--no-warnings', 'false'] writes SUMO's reason to sumo_outputs/sumo.log); "
                    "put back, empty, on edge %s", taxi_id, self.time_s, edge)
        self._insert_taxi(taxi_id, f"start_{taxi_id}_{self._lives}", edge, "0", group)
        self._forget(k)
        self._removed.append(taxi_id)

    def _forget(self, k: int) -> None:
        """Drop what the world kept of taxi ``k``'s last life (meso: its segment)."""

    def _columns_now(self) -> list[tuple]:
        return self._taxi_columns()

    def taxis(self) -> TaxiSnapshot:
        """Positions, odometers and occupancy of every taxi after the last step."""
        c = self._ts.constants
        road, lane_pos, distance, persons, ri, speed = self._columns_now()[:6]
        route_index = np.array(ri, dtype=int)
        # before insertion SUMO answers INVALID_INT/INVALID_DOUBLE (about -1.07e9); a teleporting
        # taxi has departed (valid route index and odometer) but no road
        inserted = route_index != c.INVALID_INT_VALUE

        def valid(values: np.ndarray) -> np.ndarray:
            return np.where(inserted, values, 0)

        return TaxiSnapshot(
            ids=tuple(self._taxis),
            road=tuple(road),
            lane_pos_m=valid(np.array(lane_pos, dtype=float)),
            odometer_m=valid(np.array(distance, dtype=float)) + self._odometer_base,
            persons=valid(np.array(persons, dtype=int)),
            route_index=valid(route_index),
            # SUMO checks the gap only against stops on the vehicle's current (normal) edge; on a
            # junction a stop anywhere on the next edge is accepted (and braked for hard)
            brake_gap_m=np.where([r.startswith(":") for r in road], 0.0,
                                 brake_gap_m(valid(np.array(speed, dtype=float)),
                                             self._taxi_decel, self._step_s)),
            in_network=inserted,
        )

    def past_stops(self) -> int:
        """How many stops SUMO keeps of its taxis' pasts (two a served rider, about 2 KB each:
        a SUMO vehicle keeps every stop it has made, for ``getStops(id, -n)``)."""
        get, n = self._ts.vehicle.getStops, 0
        for t in self._taxis:
            try:
                n += len(get(t, -2**30))
            except self._ts.TraCIException:  # taken out by SUMO in the last step, not yet put back
                pass
        return n

    def positions_xy(self) -> np.ndarray:
        """(n, 2) network x/y (m) of every taxi's front, read now (only positions.csv needs
        them, so they are not read with every step's variables)."""
        get = self._ts.vehicle.getPosition
        return np.array([get(t) for t in self._taxis], dtype=float).reshape(-1, 2)

    @functools.cached_property
    def junction_links(self) -> dict[str, tuple[str, str]]:
        """Each junction (internal) edge → the edges before and after it. A junction edge
        lies between exactly one pair of edges (a pair may have two: a left turn with an
        internal stop line), so a taxi on one is between these two edges of its route."""
        lane = self._ts.lane
        links: dict[str, tuple[str, str]] = {}
        for lane_id in lane.getIDList():
            if lane_id.startswith(":"):
                continue
            before = lane.getEdgeID(lane_id)
            for link in lane.getLinks(lane_id):
                after, via = lane.getEdgeID(link[0]), link[4]
                while via:  # a turn with an internal stop line has two internal lanes
                    links[lane.getEdgeID(via)] = (before, after)
                    nxt = lane.getLinks(via)
                    via = nxt[0][4] if nxt else ""
        return links

    def route(self, taxi_id: str) -> tuple[str, ...]:
        return tuple(self._ts.vehicle.getRoute(taxi_id))

    def riders(self, taxi_id: str) -> tuple[str, ...]:
        return tuple(self._ts.vehicle.getPersonIDList(taxi_id))

    def dispatch(self, taxi_id: str, reservation_ids: list[str]) -> None:
        """``vehicle.dispatchTaxi``: reservations in stop order (riders aboard appear once)."""
        try:
            self._ts.vehicle.dispatchTaxi(taxi_id, reservation_ids)
        except self._ts.TraCIException as exc:
            raise SumoError(f"dispatch of {taxi_id} to {reservation_ids} refused: {exc}") from exc

    def stop_count(self, taxi_id: str) -> int:
        """Stops still ahead of the taxi."""
        return len(self._ts.vehicle.getStops(taxi_id))

    def set_route(self, taxi_id: str, edges: list[str]) -> str | None:
        """Replace the taxi's route; returns SUMO's reason when it refuses, else None."""
        try:
            self._ts.vehicle.setRoute(taxi_id, edges)
        except self._ts.TraCIException as exc:
            return str(exc)
        return None

    # -- passengers ------------------------------------------------------------------------
    def add_passenger(self, person_id: str, from_edge: str, from_pos_m: float,
                      to_edge: str, to_pos_m: float) -> None:
        """Insert a person now, waiting at ``from_pos_m`` for a taxi ride to ``to_pos_m`` on
        line ``taxi`` (any taxi: the controller keeps to a rider's group itself, and SUMO 1.28
        would keep the reservation of a removed ``taxi:GROUP`` rider and crash). A ride from a
        point to itself is refused: SUMO's taxi device would merge its pick-up and drop-off
        into one stop where the rider boards and never alights."""
        if from_edge == to_edge and from_pos_m == to_pos_m:
            raise SumoError(f"could not add passenger {person_id}: pick-up and drop-off are one "
                            f"point ({from_edge} at {from_pos_m:.2f} m); expected a ride "
                            "between two points")
        ts = self._ts
        try:
            ts.person.add(person_id, from_edge, from_pos_m, depart=-3)  # -3: now
            stage = self._stage()
            stage.type = ts.constants.STAGE_DRIVING
            stage.line = "taxi"
            stage.edges = [from_edge, to_edge]
            stage.arrivalPos = to_pos_m
            stage.destStop = ""
            ts.person.appendStage(person_id, stage)
        except ts.TraCIException as exc:
            raise SumoError(f"could not add passenger {person_id}: {exc}") from exc

    def new_reservations(self) -> dict[str, str]:
        """Reservations made since the last call: person id → reservation id."""
        out = {}
        for r in self._ts.person.getTaxiReservations(1):
            for p in r.persons:
                out[p] = r.id
        return out

    def remove_passenger(self, person_id: str) -> None:
        """Take a person who gave up out of the simulation."""
        try:
            self._ts.person.remove(person_id)
        except self._ts.TraCIException as exc:
            log.warning("could not remove person %s: %s", person_id, exc)

    def arrived_passengers(self) -> tuple[str, ...]:
        return tuple(self._ts.simulation.getArrivedPersonIDList())

    def reservation_states(self) -> dict[str, int]:
        """Every open reservation's state, by person: 1 new, 2 retrieved (seen through the
        API), 4 assigned to a taxi, 8 picked up (SUMO's ``Reservation::state``)."""
        return {p: int(r.state) for r in self._ts.person.getTaxiReservations(0)
                for p in r.persons}

    def taxi_customers(self) -> dict[str, str]:
        """Person → taxi, for every person a taxi is to fetch or carries
        (``device.taxi.currentCustomers`` of the taxis with customers)."""
        out = {}
        for state in (1, 2, 3):  # pickup, occupied, pickup + occupied
            for taxi in self._ts.vehicle.getTaxiFleet(state):
                for p in self._ts.vehicle.getParameter(taxi, "device.taxi.currentCustomers") \
                        .split():
                    out[p] = taxi
        return out

    def screenshot(self, path: Path) -> None:
        """sumo-gui only: save the view as an image (written at the next step)."""
        self._ts.gui.screenshot("View #0", str(path))

    # -- traffic ---------------------------------------------------------------------------
    def sample_edges(self) -> EdgeSample:
        """Vehicle count and mean speed on every edge in the last step. An edge counts the
        vehicles on its lanes (meso: in its segments), each of which is on that road, so only
        the edges some vehicle is on are asked (in the default scenario a few hundred of
        Shenzhen's 4,026; every edge when vehicles outnumber edges); the others count 0."""
        ids, index = self._edge_ids, self._edge_index
        vehicles = self._ts.vehicle.getIDList()
        if len(vehicles) < len(ids):
            n = np.zeros(len(ids))
            for road in set(map(self._vehicle_road, vehicles)):
                k = index.get(road)
                if k is not None:
                    n[k] = self._edge_count(road)
        else:  # more vehicles than edges: asking every edge is fewer calls
            n = np.fromiter(map(self._edge_count, ids), dtype=float, count=len(ids))
        v = np.zeros(len(ids))
        busy = np.flatnonzero(n > 0)
        v[busy] = np.fromiter(map(self._edge_speed, (ids[k] for k in busy)), dtype=float,
                              count=len(busy))
        return EdgeSample(self.time_s, n, v)

    def departed(self) -> int:
        """Vehicles inserted in the last step."""
        return int(self._ts.simulation.getDepartedNumber())

    def vehicles_in_network(self) -> int:
        return int(self._ts.vehicle.getIDCount())

    def pending_vehicles(self) -> int:
        return len(self._ts.simulation.getPendingVehicles())


MESO_EDGE_LENGTH_M = 98.0  #: meso's segment length (SUMO's default, set explicitly: positions use it)
MESO_OPTIONS = ["--mesosim", "true", "--meso-junction-control", "true",
                "--meso-edgelength", str(MESO_EDGE_LENGTH_M)]
#: a stop this far past the end of the taxi's segment is on the next one (meso puts a stop at a
#: segment boundary on the segment before it)
MESO_BOUNDARY_M = 0.01


def meso_segments(length_m: float, segment_m: float = MESO_EDGE_LENGTH_M) -> int:
    """How many queues meso cuts an edge of ``length_m`` into (SUMO's ``MELoop::numSegmentsFor``:
    the nearest whole number of ``segment_m``, at least one); they are of equal length."""
    return max(1, int(np.floor(length_m / segment_m + 0.5)))


class SumoMesoWorld(SumoWorld):
    """SUMO's mesoscopic model (start it with :data:`MESO_OPTIONS` on the command line): the
    same taxis, persons and dispatch, with what meso lacks made up here.

    - **Positions.** Meso reports a vehicle at the start of its segment until it jumps to the
      next, and at position 0 of the edge it leaves while it crosses a junction. Here a taxi on
      a junction is on that junction (road ``:<junction edge>``, as in micro) and a taxi on a
      segment is ``speed × time since it entered`` into it, short of its end (meso's speed is
      the segment's length over the taxi's computed time to leave it).
    - **Stops.** Meso serves a stop only when the taxi enters the stop's segment: a stop on
      the taxi's own segment (or behind it) is passed. The brake gap is therefore the rest of
      the taxi's segment: a stop less than that ahead is behind the taxi, as for micro's
      braking distance.
    - **Routes.** Meso's ``setRoute`` (SUMO 1.28) drops every stop ahead when the new route
      differs from the old one, even when it passes them all. The stops are then inserted
      again as they were (edge, position, flags, duration and the taxi device's ``actType``,
      which ties a stop to its reservation): the riders board and alight there as under a
      dispatch. SUMO binds a stop on the taxi's own edge to this pass of the edge whenever
      it lies past the segment's start, so a stop that is behind the taxi (the route goes
      round the block to it) is held here and inserted once the taxi has left the edge;
      ``stop_count`` counts the held stops.
    - **Odometer.** Meso's own (``getDistance``) counts every edge left behind twice; it is
      counted here from the positions along the route.
    - **Route index.** Meso's ``setRoute`` replaces the whole route (micro keeps the edges
      already driven in front of it): a new route starts at index 0."""

    keeps_driven_edges = False

    def __init__(self, command: list[str], edge_ids: list[str]):
        super().__init__(command, edge_ids)
        self._length = {e: float(self._ts.lane.getLength(f"{e}_0")) for e in edge_ids}
        self._edge_index = {e: i for i, e in enumerate(edge_ids)}
        # Per taxi (aligned with self._taxis), so that a step's bookkeeping is array work and
        # only the taxis that changed segment or edge are visited one by one:
        self._index: dict[str, int] = {}  # taxi -> its position in self._taxis
        self._seg_id: list[str | None] = []  # segment last seen on (None: none yet)
        self._seg_edge: list[str] = []  # its edge (a junction's id on a junction)
        self._seg_start = np.zeros(0)  # metres from the edge's start to it (NaN: no segment)
        self._seg_len = np.zeros(0)  # the segment's length (NaN: a junction or no segment)
        self._seg_entered = np.zeros(0)  # when the taxi entered it (s)
        self._seg_pos = np.zeros(0)  # the last position reported on it (never goes back)
        self._last_edge = np.zeros(0, dtype=int)  # edge index last seen on (-1: none yet)
        self._last_pos = np.zeros(0)  # and the position there
        self._odometer = np.zeros(0)
        #: taxi -> (edge the taxi must leave first, stops to insert then)
        self._held: dict[str, tuple[str, list]] = {}
        # the segment is read with the other variables, once a step (it is needed every step)
        c = self._ts.constants
        self._taxi_vars.append(c.VAR_SEGMENT_ID)
        self._taxi_row = operator.itemgetter(*self._taxi_vars)
        self._speed_column = self._taxi_vars.index(c.VAR_SPEED)
        self._columns: tuple[int, list[tuple]] = (-1, [])  # (step, columns) read after it
        self._places: dict[str, tuple[str, float, float | None]] = {}  # see _place

    def _columns_now(self) -> list[tuple]:
        if self._columns[0] != self.steps:
            self._columns = (self.steps, self._taxi_columns())
        return self._columns[1]

    def add_taxi(self, taxi_id: str, edge_id: str, depart_pos: str = "random",
                 group: str = "") -> None:
        super().add_taxi(taxi_id, edge_id, depart_pos, group)
        self._index[taxi_id] = len(self._taxis) - 1
        self._seg_id.append(None)
        self._seg_edge.append("")
        self._seg_entered, self._seg_pos, self._last_pos, self._odometer = (
            np.append(a, 0.0) for a in (self._seg_entered, self._seg_pos, self._last_pos,
                                        self._odometer))
        self._seg_start = np.append(self._seg_start, np.nan)
        self._seg_len = np.append(self._seg_len, np.nan)
        self._last_edge = np.append(self._last_edge, -1)

    def _forget(self, k: int) -> None:
        self._held.pop(self._taxis[k], None)
        self._seg_id[k] = None  # entered anew at the next step: no segment yet
        self._last_edge[k] = -1  # the odometer counts nothing from the old life's edge

    def step(self) -> None:
        super().step()
        now = self.time_s
        veh = self._ts.vehicle
        # a taxi not inserted yet is on segment "" until it is
        segments = self._columns_now()[-1]  # VAR_SEGMENT_ID, the last variable
        for k in [k for k, (was, seg) in enumerate(zip(self._seg_id, segments, strict=True))
                  if was != seg]:
            self._enter(k, segments[k], now)
        for taxi in list(self._held):
            if veh.getRoadID(taxi) != self._held[taxi][0]:  # SUMO's edge: none on a junction
                self._insert_held(taxi)

    def dispatch(self, taxi_id: str, reservation_ids: list[str]) -> None:
        self._held.pop(taxi_id, None)
        super().dispatch(taxi_id, reservation_ids)

    def stop_count(self, taxi_id: str) -> int:
        held = self._held.get(taxi_id)
        return super().stop_count(taxi_id) + (len(held[1]) if held else 0)

    def set_route(self, taxi_id: str, edges: list[str]) -> str | None:
        veh = self._ts.vehicle
        held = self._held.pop(taxi_id, None)
        before = list(veh.getStops(taxi_id)) + (held[1] if held else [])
        refusal = super().set_route(taxi_id, edges)
        if refusal is not None:
            if held:
                self._held[taxi_id] = held
            return refusal
        if len(veh.getStops(taxi_id)) >= len(before):
            return None
        try:
            for _stop in veh.getStops(taxi_id):
                veh.removeStop(taxi_id, 0)  # none expected: a partial loss is put back whole
        except self._ts.TraCIException as exc:
            return f"meso lost the stops of {taxi_id} and could not put them back: {exc}"
        edge = veh.getRoadID(taxi_id)
        if before[0].lane.rsplit("_", 1)[0] == edge and self._behind(taxi_id, before[0].endPos):
            if edges.count(edge) < 2:
                self._insert(taxi_id, before)  # as they were, though this pass misses the first
                return f"the route misses the stop behind {taxi_id} on {edge}"
            self._held[taxi_id] = (edge, before)
            return None
        return self._insert(taxi_id, before)

    def _behind(self, taxi_id: str, pos_m: float) -> bool:
        """Whether a stop at ``pos_m`` on the edge SUMO has the taxi on lies on the taxi's
        segment or behind it (always, while it crosses the junction at the edge's end)."""
        segment_id = self._seg_id[self._index[taxi_id]]
        if segment_id is None:  # not inserted yet: at the start of its edge
            return False
        edge, index = segment_id.rsplit(":", 1)
        if edge not in self._length:
            return True
        length = self._length[edge]
        return pos_m <= (int(index) + 1) * length / meso_segments(length) + MESO_BOUNDARY_M

    def _insert_held(self, taxi_id: str) -> None:
        _edge, stops = self._held.pop(taxi_id)
        refusal = self._insert(taxi_id, stops)
        if refusal is not None:
            log.warning(refusal)

    def _insert(self, taxi_id: str, stops: list) -> str | None:
        veh = self._ts.vehicle
        try:
            for i, stop in enumerate(stops):
                # on its own lane: lane 0 of an edge with a sidewalk is no taxi's
                edge, _, lane = stop.lane.rpartition("_")
                veh.insertStop(taxi_id, i, edge, stop.endPos, int(lane or 0),
                               stop.duration, stop.stopFlags, stop.startPos)
                veh.setStopParameter(taxi_id, i, "actType", stop.actType)
        except self._ts.TraCIException as exc:
            return f"meso lost the stops of {taxi_id} and could not put them back: {exc}"
        return None

    def taxis(self) -> TaxiSnapshot:
        """As micro, with the positions, brake gaps and odometer above."""
        snap = super().taxis()
        n = len(snap.ids)
        speeds = np.array(self._columns_now()[self._speed_column], dtype=float)
        # a taxi with a segment, inserted: on its segment's edge, or on a junction
        placed = ~np.isnan(self._seg_start[:n]) & snap.in_network
        on_edge = placed & ~np.isnan(self._seg_len[:n])
        road = [e if p else r for e, p, r in zip(self._seg_edge, placed.tolist(), snap.road,
                                                 strict=True)]
        start, length = self._seg_start[on_edge], self._seg_len[on_edge]
        driven = speeds[on_edge] * (self.time_s - self._seg_entered[on_edge])
        self._seg_pos[on_edge] = np.maximum(self._seg_pos[on_edge],
                                            start + np.minimum(driven, 0.99 * length))
        pos = snap.lane_pos_m.copy()
        pos[placed] = 0.0
        pos[on_edge] = self._seg_pos[on_edge]
        gap = np.zeros(n)
        gap[on_edge] = start + length - self._seg_pos[on_edge] + MESO_BOUNDARY_M
        odometer = self._drive(snap.ids, road, pos, snap.route_index)
        return dataclasses.replace(snap, road=tuple(road), lane_pos_m=pos, odometer_m=odometer,
                                   brake_gap_m=gap)

    def _enter(self, k: int, segment_id: str, now: float) -> None:
        """Taxi ``k`` is on ``segment_id`` (``""``: not inserted) since ``now``."""
        self._seg_id[k] = segment_id
        self._seg_entered[k] = now
        self._seg_pos[k] = 0.0
        if ":" not in segment_id:  # no segment (not inserted): no place
            self._seg_start[k] = self._seg_len[k] = np.nan
            return
        edge, start, length = self._places.get(segment_id) or self._place(segment_id)
        self._seg_edge[k] = edge
        self._seg_start[k] = start
        self._seg_len[k] = np.nan if length is None else length

    def _place(self, segment_id: str) -> tuple[str, float, float | None]:
        """A segment's edge, start (m) and length (m; None on a junction), kept by id."""
        edge, index = segment_id.rsplit(":", 1)
        edge_m = self._length.get(edge)
        length = None if edge_m is None else edge_m / meso_segments(edge_m)
        place = (edge, 0.0 if length is None else int(index) * length, length)
        self._places[segment_id] = place
        return place

    def _drive(self, ids: tuple[str, ...], road: list[str], pos: np.ndarray,
               route_index: np.ndarray) -> np.ndarray:
        """Every taxi's odometer: the metres from where it was last seen on an edge to ``pos``
        on ``road`` (on a junction, or not inserted: nothing yet) added to it."""
        edge = np.array([self._edge_index.get(r, -1) for r in road], dtype=int)
        last = self._last_edge[:len(ids)]
        known = edge >= 0
        same = known & (edge == last)
        d = np.zeros(len(ids))
        d[same] = np.maximum(pos[same] - self._last_pos[same], 0.0)
        for k in np.flatnonzero(known & (last >= 0) & (edge != last)):
            d[k] = self._route_gap_m(ids[k], self._edge_ids[last[k]], float(self._last_pos[k]),
                                     road[k], float(pos[k]), int(route_index[k]))
        self._odometer[:len(ids)] += d
        self._last_edge[:len(ids)][known] = edge[known]
        self._last_pos[:len(ids)][known] = pos[known]
        return self._odometer[:len(ids)].copy()

    def _route_gap_m(self, taxi_id: str, e0: str, p0: float, edge: str, pos: float,
                     route_index: int) -> float:
        """Metres along the taxi's route from ``p0`` on ``e0`` to ``pos`` on ``edge`` (the edges
        it passed within the step included). ``route_index`` (SUMO's, of the taxi's current
        edge) says which pass of an edge the route is on: a route round the block holds some
        edges twice."""
        route = self.route(taxi_id)
        if 0 <= route_index < len(route) and route[route_index] == edge:
            i = route_index
        else:
            i = route.index(edge) if edge in route else -1
        j = max((k for k in range(i) if route[k] == e0), default=-1) if i > 0 else -1
        between = route[j + 1:i] if j >= 0 else ()
        return self._length[e0] - p0 + sum(self._length[x] for x in between) + pos


def close_stray_simulation() -> None:
    """Close a simulation a failed set-up may have left open (libsumo: one per process)."""
    try:
        import libsumo

        libsumo.close()
    except Exception:  # none was running
        pass
