"""One step's snapshot of the fleet, as the deciding functions see it.

:class:`StepSnapshot` wraps the world's :class:`~cosim.world.TaxiSnapshot` taken at the start
of the step: every taxi's (edge, position) and, for a taxi on a junction, the edge a new route
must start with; read once, before any decision of the step is applied. From it come the plain
views the decisions take: the matcher's :class:`~cosim.matching.Fleet` and the planner's
:class:`~planner.FleetSnapshot`, the latter with the routes planned earlier in the same step
passed in as values.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence

import numpy as np

from cosim.matching import Fleet, Rider
from cosim.planning import RouteAsk
from cosim.state import TaxiState, Trip
from cosim.world import TaxiSnapshot
from sumo_net.network import Network


def junction_links_by_index(net: Network, links: Mapping[str, tuple[str, str]]
                            ) -> dict[str, tuple[int, int]]:
    """The world's ``junction_links`` by edge index (links between edges of ``net`` only)."""
    index = net.edge_index
    return {j: (index[a], index[b]) for j, (a, b) in links.items()
            if a in index and b in index}


class StepSnapshot:
    """The fleet at the start of a step (module docstring). ``junction_links``: each junction
    edge → the indices of the edges before and after it (the world's, by index);
    ``route_of(k)`` reads taxi k's route from the world (for a taxi with no road, teleporting,
    or on a junction edge not in the links; and for a policy asked to replan)."""

    def __init__(self, snap: TaxiSnapshot, net: Network, start_edges: np.ndarray,
                 junction_links: Mapping[str, tuple[int, int]],
                 route_of: Callable[[int], Sequence[str]],
                 route_arrays: dict[int, tuple[list[int], np.ndarray]] | None = None):
        self.taxis = snap
        self.net = net
        self._start_edges = start_edges
        self._links = junction_links
        self._route_of = route_of
        # taxi k → (its planned route, as an array): kept by the caller across steps, so a
        # route is converted once, not every step (a new plan is a new list)
        self._route_arrays = {} if route_arrays is None else route_arrays
        self._where: tuple[np.ndarray, np.ndarray, dict[int, list[int]]] | None = None
        self._parts: tuple[list[int], list[tuple[int, int]],
                           list[tuple[int, np.ndarray | None]]] | None = None

    def where(self) -> tuple[np.ndarray, np.ndarray, dict[int, list[int]]]:
        """Every taxi's (edge, position) and, for taxis on a junction, its route prefix. A taxi
        not yet inserted is at the start of its start edge (it is never a candidate)."""
        if self._where is None:
            snap, index = self.taxis, self.net.edge_index
            n = len(snap.road)
            edges = np.fromiter((index.get(road, -1) for road in snap.road), dtype=int, count=n)
            pos = snap.lane_pos_m.astype(float)
            prefixes: dict[int, list[int]] = {}
            outside = ~snap.in_network
            edges[outside] = self._start_edges[outside]
            pos[outside] = 0.0
            for k in np.flatnonzero(edges < 0).tolist():  # on a junction: the edge it enters
                pos[k] = 0.0
                link = self._links.get(snap.road[k])
                if link is not None:
                    prefixes[k] = [link[0]]
                    edges[k] = link[1]
                    continue
                route = self._route_of(k)  # no road (a teleport), or not linked: its route says
                ri = int(snap.route_index[k])
                edges[k] = index[route[min(ri + 1, len(route) - 1)]]
                if ri + 1 < len(route):
                    prefixes[k] = [index[route[ri]]]
            self._where = (edges, pos, prefixes)
        return self._where

    def position(self, k: int) -> tuple[int, float]:
        """(edge index, position) of taxi k; on a junction, the start of the edge it enters."""
        edges, pos, _ = self.where()
        return int(edges[k]), float(pos[k])

    def route_prefix(self, k: int) -> list[int]:
        """Edges a new route must start with: the edge behind the junction the taxi is on."""
        return self.where()[2].get(k, [])

    def route_ahead(self, k: int) -> list[int]:
        """The route taxi k is driving, from the edge it is on (as :meth:`position` names it);
        SUMO keeps the edges already driven in a vehicle's route."""
        index = self.net.edge_index
        route = self._route_of(k)
        ahead = [index[r] for r in route[int(self.taxis.route_index[k]):]]
        e, _ = self.position(k)
        return ahead[ahead.index(e):] if e in ahead else []

    def route_ask(self, k: int, rider: Trip, replan: bool) -> RouteAsk:
        """Taxi k with its one rider aboard, as a policy is asked to route it."""
        e, pos = self.position(k)
        return RouteAsk(taxi=k, request_id=rider.request.id, edge=e, pos_m=pos,
                        brake_gap_m=float(self.taxis.brake_gap_m[k]),
                        dest_edge=rider.request.destination_edge,
                        dropoff_pos_m=rider.arrival_pos_m, direct_m=rider.direct_m,
                        ridden_m=float(self.taxis.odometer_m[k] - rider.odometer_pickup_m),
                        replan=replan,
                        route_ahead=tuple(self.route_ahead(k)) if replan else None)

    def fleet(self, taxis: list[TaxiState], trips: list[Trip]) -> Fleet:
        """The matcher's view: where every taxi is, the empty ones in the network and the
        partial ones whose rider shares, with that rider."""
        edges, pos, _ = self.where()
        snap = self.taxis
        in_network = snap.in_network.tolist()
        empty = []
        partial = {}
        for k, tx in enumerate(taxis):
            if tx.is_empty:
                if in_network[k]:
                    empty.append(k)
            elif tx.is_partial and (a := trips[tx.aboard[0]]).request.shares:
                partial[k] = Rider(destination_edge=a.request.destination_edge,
                                   dropoff_pos_m=a.arrival_pos_m,
                                   ridden_m=snap.odometer_m[k] - a.odometer_pickup_m,
                                   direct_m=a.direct_m)
        groups = tuple(tx.group for tx in taxis) if any(tx.group for tx in taxis) else ()
        return Fleet(edge=edges, pos_m=pos, brake_gap_m=snap.brake_gap_m, empty=tuple(empty),
                     partial=partial, group=groups)

    def planner_fleet(self, k_self: int, taxis: list[TaxiState], trips: list[Trip],
                      eta_factor: float, planned: dict[int, list[int]],
                      keeps_driven_edges: bool):
        """The planner's view of the other taxis: empty ones, ones dropping their last rider,
        and the remaining planned routes of partial ones. ``planned`` holds the routes planned
        earlier in this step (not yet applied), which count as those taxis' plans; they are cut
        from the route index as the world will count it once applied (``keeps_driven_edges``:
        SUMO keeps the edges driven in front of a replaced route, the paper world does not)."""
        from planner import FleetSnapshot

        edges, pos, _ = self.where()
        all_empty, drops, partial = self._planner_parts(taxis, trips)
        route_index = self.taxis.route_index
        empty_k = [k for k in all_empty if k != k_self]  # whose ETAs the fcfs competition takes
        drop_edges = [e for k, e in drops if k != k_self]
        routes = []
        for k, rest in partial:
            if k == k_self:
                continue
            if k in planned:
                route = planned[k]
                start = int(route_index[k]) if keeps_driven_edges else 0
                idx = min(max(int(route_index[k]) - start, 0), len(route) - 1)
                rest = np.asarray(route[idx:], dtype=int) if route else None
            if rest is not None:
                routes.append(rest)
        xy = self.net.junction_xy
        empty_edges = edges[empty_k]
        return FleetSnapshot(empty_xy=xy[self.net.edge_to[empty_edges]].reshape(-1, 2),
                             drop_xy=xy[self.net.edge_from[np.array(drop_edges, dtype=int)]]
                             .reshape(-1, 2), partial_routes=tuple(routes),
                             empty_edges=empty_edges, empty_pos_m=pos[empty_k],
                             eta_factor=eta_factor)

    def _planner_parts(self, taxis: list[TaxiState], trips: list[Trip]):
        """The taxis in the network as every plan of this step sees them (their states do not
        change between the step's plans): the empty ones, the ones dropping their last rider
        (with its drop-off edge), and the partial ones with the rest of their own planned
        route from the route index (None: no plan), all in taxi order."""
        if self._parts is None:
            in_network = self.taxis.in_network.tolist()
            route_index = self.taxis.route_index.tolist()
            empty: list[int] = []
            drops: list[tuple[int, int]] = []
            partial: list[tuple[int, np.ndarray | None]] = []
            for k, taxi in enumerate(taxis):
                if not in_network[k]:
                    continue
                if taxi.is_empty:
                    empty.append(k)
                elif taxi.is_dropping_last:
                    drops.append((k, trips[taxi.aboard[0]].request.destination_edge))
                elif taxi.is_partial:
                    partial.append((k, self._rest_of_plan(k, taxi, route_index[k])))
            self._parts = (empty, drops, partial)
        return self._parts

    def _rest_of_plan(self, k: int, taxi: TaxiState, route_index: int) -> np.ndarray | None:
        """Taxi k's planned route from its route index on (None: no plan), a view of the
        route's array, converted once per plan (a new plan is a new list)."""
        route = taxi.planned_route
        if not route:
            return None
        cached = self._route_arrays.get(k)
        if cached is None or cached[0] is not route:
            cached = self._route_arrays[k] = (route, np.asarray(route, dtype=int))
        idx = min(max(route_index - taxi.planned_route_start, 0), len(route) - 1)
        return cached[1][idx:]
