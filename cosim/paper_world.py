"""The paper's own kind of simulator (§IV) as a :class:`~cosim.world.World`: ``world = "paper"``.

- **Network**: the paper's node graph — every junction of ``NODES.mat`` that a link of
  ``LINKS.mat`` uses (1,858) and every link in both directions (4,026 edges, the data's
  straight-line lengths) — with no turn restrictions: at a junction every edge in may be
  followed by every edge out, the U-turn back along the same link included
  (:func:`paper_network`). A user's network (scenario ``net``) gets the same treatment
  (:func:`as_paper_network`). It is a plain :class:`~sumo_net.network.Network`, so routing,
  matching and the planner run on it unchanged.
- **Speed**: every taxi moves at one network speed ``v``: the MFD of the scenario's
  ``travel_time.mfd_*`` fields at the accumulation ``fleet.size + paper_world.
  background_accumulation`` (``paper_world.speed = "mfd"``), or ``paper_world.fixed_speed_mps``
  (``"fixed"``). No background vehicle is simulated; the taxis never leave the network, so the
  accumulation and ``v`` are constant over a run. Every edge's speed in the network is ``v``, so
  the controller's T̂ = ω / v in both travel-time modes (to the bit: the world tells the
  controller its speed, ``uniform_speed_mps``) and its ETAs are exact (to the step:
  a taxi that reaches a stop stands there for the rest of that step; reservations show one
  step after the request, as in SUMO).
- **Stops at junctions**: a rider waits at the start of the pick-up edge (its origin junction)
  and alights at the end of the drop-off edge (its destination junction). The controller's
  stops live on edges, so the pick-up edge is the first and the drop-off edge the last link of
  the shortest node path (:func:`junction_stop_edges`): the direct ride is the node graph's
  shortest path exactly. (A pooled or planned ride leaves the pick-up junction along that
  first link and reaches the drop-off junction through that last one, where a purely
  node-based simulator need not.)
- **Idle taxis**: ``fleet.idle = "randomCircling"``: a random walk at ``v`` (at each junction a
  successor drawn uniformly, U-turn included, from a generator seeded by the scenario seed);
  ``"stop"``: they stand where their last rider alighted.
- **Taxi-device semantics** as :class:`~cosim.world.World` documents them: reservations,
  dispatch lists (first mention = pick-up, next = drop-off, a rider aboard listed once),
  stops bound in order to the route, ``set_route`` refused when it misses a stop or is not
  connected, riders, arrivals, odometers, edge samples.

Movement is a fixed step (the scenario's ``step_length_s``): a taxi far from the end of its edge
and from its next stop moves in one numpy update; the few that reach a junction or a stop in
the step are advanced event by event.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field

import numpy as np

from cosim.scenario import Scenario
from cosim.world import EdgeSample, TaxiSnapshot
from sumo_net.network import Network
from sumo_net.shortest import RoadGraph, tree, walk

_EPS = 1e-9


class PaperWorldError(RuntimeError):
    """The controller asked the paper world for something the taxi device would refuse."""


# -- the network ---------------------------------------------------------------------------------
def paper_speed_mps(scenario: Scenario) -> float:
    """The one network speed v of the paper world under ``scenario``."""
    w, t = scenario.paper_world, scenario.travel_time
    if w.speed == "fixed":
        return float(w.fixed_speed_mps)
    n = scenario.fleet.size + w.background_accumulation
    return float(max(t.mfd_min_speed_mps, t.mfd_free_speed_mps * (1.0 - n / t.mfd_jam_accumulation)))


def all_turns(edge_from: np.ndarray, edge_to: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Every (edge in, edge out) pair at every junction: no turn restriction, U-turns allowed."""
    out_by_junction: dict[int, list[int]] = {}
    for e, j in enumerate(edge_from.tolist()):
        out_by_junction.setdefault(j, []).append(e)
    cf, ct = [], []
    for e, j in enumerate(edge_to.tolist()):
        for o in out_by_junction.get(j, []):
            cf.append(e)
            ct.append(o)
    return np.array(cf, dtype=int), np.array(ct, dtype=int)


def as_paper_network(net: Network, speed_mps: float) -> Network:
    """``net`` with every turn allowed (U-turns included), connections of length 0 (stops and
    turns sit at junctions) and every edge's speed ``speed_mps``."""
    cf, ct = all_turns(net.edge_from, net.edge_to)
    return dataclasses.replace(net, conn_from=cf, conn_to=ct, conn_length_m=np.zeros(len(cf)),
                               edge_speed_mps=np.full(net.n_edges, float(speed_mps)),
                               source=f"paper world on {net.source}")


def paper_network(speed_mps: float, data: str | None = None) -> Network:
    """The paper's node graph from ``NODES.mat``/``LINKS.mat`` (sumo_net's loaders, checked
    against PROVENANCE.md): junctions ``n<node>`` and edges ``l<k>f``/``l<k>r`` named as in the
    SUMO build, junctions in the same order and place, so the demand model draws the same
    request stream on both; lengths are the data's."""
    import pyproj

    from sumo_net.build import NET_PROJ, ROAD_CLASSES, read_raw
    from sumo_net.data import data_dir, verified_file

    directory = data_dir(data)
    raw = read_raw(verified_file("NODES.mat", directory), verified_file("LINKS.mat", directory))
    names = np.array([f"n{i}" for i in raw.node_ids], dtype=object)
    order = np.argsort(names.astype(str), kind="stable")  # sumolib's order: by id string
    x, y = pyproj.Proj(NET_PROJ)(raw.lon[order], raw.lat[order])
    index = {int(nid): k for k, nid in enumerate(raw.node_ids[order])}
    f = np.array([index[int(a)] for a in raw.link_from])
    t = np.array([index[int(b)] for b in raw.link_to])
    n_links = len(f)
    edge_ids = np.array([f"l{k}{d}" for k in range(1, n_links + 1) for d in "fr"], dtype=object)
    edge_from = np.column_stack([f, t]).ravel()
    edge_to = np.column_stack([t, f]).ravel()
    length = np.repeat(raw.link_length_m, 2)
    codes = np.repeat(raw.link_class, 2).astype(int)
    lanes = np.array([ROAD_CLASSES[int(c)].lanes for c in codes], dtype=int)
    net = Network(
        junction_ids=names[order], junction_xy=np.column_stack([x, y]), edge_ids=edge_ids,
        edge_from=edge_from, edge_to=edge_to, edge_length_m=length,
        edge_speed_mps=np.full(len(edge_ids), float(speed_mps)), edge_lanes=lanes,
        conn_from=np.zeros(0, dtype=int), conn_to=np.zeros(0, dtype=int),
        conn_length_m=np.zeros(0), proj_params=NET_PROJ, offset_m=(0.0, 0.0),
        edge_data_length_m=length, edge_class=codes, source=str(directory))
    return as_paper_network(net, speed_mps)


def junction_stop_edges(net: Network, requests: list) -> list:
    """Requests whose pick-up edge is the first and drop-off edge the last link of the shortest
    node path from their origin to their destination junction (a request from a junction to
    itself keeps its edges)."""
    by_pair = {}
    for e in np.argsort(net.edge_length_m, kind="stable")[::-1]:  # the shortest parallel edge wins
        by_pair[(int(net.edge_from[e]), int(net.edge_to[e]))] = int(e)
    origins = sorted({r.origin for r in requests if r.origin != r.destination})
    if not origins:
        return list(requests)
    _, pred = tree(net.junction_graph, origins)
    row = {o: k for k, o in enumerate(origins)}
    out = []
    for r in requests:
        if r.origin == r.destination:
            out.append(r)
            continue
        nodes = walk(pred[row[r.origin]], r.origin, r.destination)
        if nodes is None:
            raise PaperWorldError(f"junction {net.junction_ids[r.destination]} cannot be reached "
                                  f"from {net.junction_ids[r.origin]}")
        first, last = by_pair[(r.origin, nodes[1])], by_pair[(nodes[-2], r.destination)]
        out.append(dataclasses.replace(r, origin_edge=first, destination_edge=last))
    return out


# -- the world -----------------------------------------------------------------------------------
@dataclass
class _Stop:
    person: str
    pickup: bool
    edge: int
    pos_m: float
    route_index: int = -1


@dataclass
class _Person:
    id: str
    reservation: str
    from_edge: int
    from_pos_m: float
    to_edge: int
    to_pos_m: float
    taxi: int = -1  # aboard this taxi (index), -1 while waiting


@dataclass
class _Taxi:
    id: str
    route: list[int]
    riders: list[str] = field(default_factory=list)
    stops: list[_Stop] = field(default_factory=list)
    standing: bool = False  # idle "stop": stands until dispatched


class PaperWorld:
    """The paper's macroscopic world: see the module docstring."""

    pickup_fraction = 0.0  # at the origin junction, the start of the pick-up edge
    keeps_driven_edges = False  # a new route starts anew at index 0
    dropoff_fraction = 1.0  # at the destination junction, the end of the drop-off edge
    junction_links: dict[str, tuple[str, str]] = {}  # a taxi is always on a link

    def __init__(self, net: Network, graph: RoadGraph, scenario: Scenario,
                 rng: np.random.Generator):
        self.net = net
        self.graph = graph
        self.speed_mps = paper_speed_mps(scenario)
        self.uniform_speed_mps: float | None = self.speed_mps
        self._dt = float(scenario.step_length_s)
        self._idle_walk = scenario.fleet.idle == "randomCircling"
        self._capacity = scenario.fleet.capacity
        self._pickup_s = float(scenario.fleet.pickup_duration_s)
        self._dropoff_s = float(scenario.fleet.dropoff_duration_s)
        self._accumulation = float(scenario.paper_world.background_accumulation)
        self._rng = rng
        self._length = net.edge_length_m.astype(float)
        self._edge_length = self._length.tolist()  # for the event-by-event moves
        s = net.successors
        self._succ = [s.indices[s.indptr[e]:s.indptr[e + 1]] for e in range(net.n_edges)]
        self._arcs = {(int(a), int(b)) for a, b in zip(net.conn_from, net.conn_to, strict=True)}
        self._time = 0.0
        self.step_wall_s = 0.0  #: wall time spent inside the steps
        self.step_cpu_s = 0.0  #: CPU time spent inside them
        self.steps = 0  #: steps taken
        self.teleports = 0
        self._taxis: list[_Taxi] = []
        self._index: dict[str, int] = {}
        # per-taxi arrays (grown by add_taxi)
        self._edge = np.zeros(0, dtype=int)
        self._pos = np.zeros(0)
        self._odo = np.zeros(0)
        self._ri = np.zeros(0, dtype=int)
        self._limit = np.zeros(0)  # position of the next event on the taxi's edge
        self._busy_until = np.zeros(0)  # dwelling at a stop until then
        self._moving = np.zeros(0, dtype=bool)
        self._aboard = np.zeros(0, dtype=int)  # riders aboard
        self._ids: tuple[str, ...] = ()
        # per edge, for the snapshot: its id, and its link's start, direction and length (x/y)
        self._edge_names = np.asarray(net.edge_ids, dtype=object)
        self._xy_from = net.junction_xy[net.edge_from]
        self._xy_along = net.junction_xy[net.edge_to] - self._xy_from
        self._xy_length = np.maximum(net.edge_length_m, 1e-9)
        self._persons: dict[str, _Person] = {}
        self._by_reservation: dict[str, str] = {}
        self._requested: list[str] = []  # added since the last step
        self._new: dict[str, str] = {}  # reservations not yet handed out
        self._arrived: list[str] = []
        self._next_reservation = 0

    # -- time ------------------------------------------------------------------------------------
    @property
    def time_s(self) -> float:
        return self._time

    def step(self) -> None:
        """Advance one step: reservations of the persons added before it appear; taxis move."""
        t_start, c_start = time.perf_counter(), time.process_time()
        for p in self._requested:
            if p in self._persons:
                self._new[p] = self._persons[p].reservation
        self._requested = []
        self._arrived = []
        t0, t1 = self._time, self._time + self._dt
        adv = self.speed_mps * self._dt
        ahead = self._pos + adv
        fast = self._moving & (self._busy_until <= t0) & (ahead < self._limit - _EPS)
        self._pos[fast] = ahead[fast]
        self._odo[fast] += adv
        for k in np.flatnonzero(self._moving & ~fast):
            self._advance(int(k), t0, t1)
        self._time = t1
        self.step_wall_s += time.perf_counter() - t_start
        self.step_cpu_s += time.process_time() - c_start
        self.steps += 1

    def screenshot(self, path) -> None:
        raise ValueError("the paper world has no view to save (screenshots need world sumo "
                         "with --gui)")

    def close(self) -> None:
        pass

    # -- taxis -----------------------------------------------------------------------------------
    def add_taxi(self, taxi_id: str, edge_id: str, depart_pos: str = "random",
                 group: str = "") -> None:
        e = self.net.edge(edge_id)
        pos = (float(self._rng.uniform(0.0, self._length[e])) if depart_pos == "random"
               else float(depart_pos))
        self._index[taxi_id] = len(self._taxis)
        self._taxis.append(_Taxi(taxi_id, [e], standing=not self._idle_walk))
        self._ids = (*self._ids, taxi_id)
        self._aboard = np.append(self._aboard, 0)
        self._edge = np.append(self._edge, e)
        self._pos = np.append(self._pos, pos)
        self._odo = np.append(self._odo, 0.0)
        self._ri = np.append(self._ri, 0)
        self._limit = np.append(self._limit, self._length[e])
        self._busy_until = np.append(self._busy_until, 0.0)
        self._moving = np.append(self._moving, self._idle_walk)

    def removed_taxis(self) -> tuple[str, ...]:
        """None: the paper world removes no taxi."""
        return ()

    def taxis(self) -> TaxiSnapshot:
        return TaxiSnapshot(
            ids=self._ids, road=tuple(self._edge_names[self._edge].tolist()),
            lane_pos_m=self._pos.copy(), odometer_m=self._odo.copy(),
            persons=self._aboard.copy(), route_index=self._ri.copy(),
            brake_gap_m=np.zeros(len(self._ids)))

    def positions_xy(self) -> np.ndarray:
        """(n, 2) network x/y of each taxi: its position along its link, junction to junction."""
        e = self._edge
        f = np.clip(self._pos / self._xy_length[e], 0.0, 1.0)[:, None]
        return self._xy_from[e] + f * self._xy_along[e]

    def route(self, taxi_id: str) -> tuple[str, ...]:
        return tuple(self.net.edge_ids[self._taxi(taxi_id).route].tolist())

    def riders(self, taxi_id: str) -> tuple[str, ...]:
        return tuple(self._taxi(taxi_id).riders)

    def stop_count(self, taxi_id: str) -> int:
        return len(self._taxi(taxi_id).stops)

    def dispatch(self, taxi_id: str, reservation_ids: list[str]) -> None:
        """Stops in the listed order (first mention of a rider not aboard: pick-up; the next,
        or the only one of a rider aboard: drop-off) and the shortest route through them."""
        k = self._index[taxi_id]
        taxi = self._taxis[k]
        stops, seen = [], set()
        for res in reservation_ids:
            person = self._by_reservation.get(res)
            if person is None or person not in self._persons:
                raise PaperWorldError(f"dispatch of {taxi_id} to {reservation_ids} refused: "
                                      f"no reservation {res!r}")
            p = self._persons[person]
            if p.taxi == k or res in seen:
                stops.append(_Stop(person, False, p.to_edge, p.to_pos_m))
            elif p.taxi >= 0:
                raise PaperWorldError(f"dispatch of {taxi_id} to {reservation_ids} refused: "
                                      f"{person} rides in another taxi")
            else:
                stops.append(_Stop(person, True, p.from_edge, p.from_pos_m))
                seen.add(res)
        points = [(int(self._edge[k]), float(self._pos[k]))] + [(s.edge, s.pos_m) for s in stops]
        route = self.graph.path_through(points)
        if not self._bind(k, route, stops):
            raise PaperWorldError(f"dispatch of {taxi_id}: its stops do not fit its route")
        taxi.stops = stops
        self._start_route(k, route)

    def set_route(self, taxi_id: str, edges: list[str]) -> str | None:
        """Replace the route (from the taxi's edge on); refused if it is not connected or does
        not pass the taxi's stops in order."""
        k = self._index[taxi_id]
        try:
            route = [self.net.edge(e) for e in edges]
        except ValueError as exc:
            return str(exc)
        if not route or route[0] != self._edge[k]:
            return (f"route of {taxi_id} must start on its edge "
                    f"{self.net.edge_ids[self._edge[k]]}")
        for a, b in zip(route, route[1:], strict=False):
            if (a, b) not in self._arcs:
                return (f"no connection from {self.net.edge_ids[a]} to {self.net.edge_ids[b]}")
        stops = self._taxis[k].stops
        if not self._bind(k, route, stops):
            return f"the route of {taxi_id} misses a stop"
        self._start_route(k, route)
        return None

    def _bind(self, k: int, route: list[int], stops: list[_Stop]) -> bool:
        """Give each stop its index on ``route`` (the first place after the previous stop, a
        stop on the taxi's own edge only ahead of it); False if one does not fit."""
        j, pos = 0, float(self._pos[k])
        found = []
        for s in stops:
            while j < len(route) and not (route[j] == s.edge and s.pos_m >= pos - _EPS):
                j += 1
                pos = -np.inf
            if j == len(route):
                return False
            found.append(j)
            pos = s.pos_m
        for s, j in zip(stops, found, strict=True):
            s.route_index = j
        return True

    def _start_route(self, k: int, route: list[int]) -> None:
        taxi = self._taxis[k]
        taxi.route = route
        taxi.standing = False
        self._ri[k] = 0
        self._moving[k] = True
        self._set_limit(k)

    def _set_limit(self, k: int) -> None:
        taxi = self._taxis[k]
        s = taxi.stops[0] if taxi.stops else None
        self._limit[k] = (s.pos_m if s is not None and s.route_index == self._ri[k]
                          else self._length[self._edge[k]])

    def _advance(self, k: int, t0: float, t1: float) -> None:
        """Move taxi k from t0 to t1 event by event (junctions, stops); on Python floats, the
        taxi's array entries read once and written back at the end."""
        taxi = self._taxis[k]
        v = self.speed_mps
        ri = int(self._ri[k])
        pos, odo = float(self._pos[k]), float(self._odo[k])
        t = max(t0, float(self._busy_until[k]))
        while t <= t1 + _EPS and not taxi.standing:  # events at t1 itself are made in this step
            edge = taxi.route[ri]
            stops = taxi.stops
            stop = stops[0] if stops and stops[0].route_index == ri else None
            target = stop.pos_m if stop is not None else self._edge_length[edge]
            reach = v * (t1 - t)
            if pos + reach < target - _EPS:
                pos += reach
                odo += reach
                break
            d = max(target - pos, 0.0)
            pos = target
            odo += d
            t += d / v
            if stop is not None:
                self._serve(k, stop)
                stops.pop(0)
                self._busy_until[k] = t + (self._pickup_s if stop.pickup else self._dropoff_s)
                if not stops and not self._idle_walk:
                    taxi.standing = True
                    self._moving[k] = False
                break  # a taxi that made a stop stands there for the rest of the step
            if ri + 1 < len(taxi.route):
                ri += 1
            elif stops:
                raise PaperWorldError(f"{taxi.id} reached the end of its route with stops ahead")
            elif self._idle_walk:
                succ = self._succ[edge]
                taxi.route = [edge, int(succ[self._rng.integers(len(succ))])]
                ri = 1
            else:
                taxi.standing = True
                self._moving[k] = False
                break
            pos = 0.0
        self._pos[k], self._odo[k], self._ri[k] = pos, odo, ri
        self._edge[k] = taxi.route[ri]
        self._set_limit(k)

    def _serve(self, k: int, stop: _Stop) -> None:
        taxi = self._taxis[k]
        p = self._persons.get(stop.person)
        if stop.pickup:
            if p is None:
                raise PaperWorldError(f"{taxi.id} came to fetch {stop.person}, who has left")
            if len(taxi.riders) >= self._capacity:
                raise PaperWorldError(f"{taxi.id} is full; cannot take {stop.person}")
            p.taxi = k
            taxi.riders.append(stop.person)
        else:
            taxi.riders.remove(stop.person)
            del self._by_reservation[self._persons.pop(stop.person).reservation]
            self._arrived.append(stop.person)
        self._aboard[k] = len(taxi.riders)

    def _taxi(self, taxi_id: str) -> _Taxi:
        return self._taxis[self._index[taxi_id]]

    # -- passengers ------------------------------------------------------------------------------
    def add_passenger(self, person_id: str, from_edge: str, from_pos_m: float,
                      to_edge: str, to_pos_m: float) -> None:
        res = str(self._next_reservation)
        self._next_reservation += 1
        self._persons[person_id] = _Person(person_id, res, self.net.edge(from_edge),
                                           float(from_pos_m), self.net.edge(to_edge),
                                           float(to_pos_m))
        self._by_reservation[res] = person_id
        self._requested.append(person_id)

    def new_reservations(self) -> dict[str, str]:
        out, self._new = self._new, {}
        return out

    def remove_passenger(self, person_id: str) -> None:
        p = self._persons.pop(person_id, None)
        if p is not None:
            self._by_reservation.pop(p.reservation, None)
            self._new.pop(person_id, None)

    def arrived_passengers(self) -> tuple[str, ...]:
        return tuple(self._arrived)

    # -- traffic ---------------------------------------------------------------------------------
    def sample_edges(self) -> EdgeSample:
        """Taxis on each edge; their speed is the network speed (the paper's T̂ = ω / v)."""
        n = np.bincount(self._edge, minlength=self.net.n_edges).astype(float)
        return EdgeSample(self._time, n, np.where(n > 0, self.speed_mps, 0.0))

    def vehicles_in_network(self) -> float:
        """The MFD's accumulation: the taxis plus the configured background."""
        return len(self._taxis) + self._accumulation
