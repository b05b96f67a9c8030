"""Booking a match: the state it changes (the trip, the taxi) and what it asks of the world, as
actions (:mod:`cosim.actions`). Plain functions over the step's snapshot; no world."""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Callable

from cosim.actions import Action, AddPassenger, Dispatch, SetRoute
from cosim.eta import PickupRoutes
from cosim.matching import Pool, Waiting
from cosim.observe import StepSnapshot
from cosim.state import TaxiState, Trip, TripStatus
from sumo_net.shortest import RoadGraph

log = logging.getLogger(__name__)


def book_empty(taxi: TaxiState, k: int, trip: Trip, t: int, now: float, snap: StepSnapshot,
               routes: PickupRoutes, graph: RoadGraph) -> list[Action]:
    """Book request ``t`` on empty taxi ``k``: to the pickup along the fastest route (what the
    ETA assumed), then the shortest ride."""
    trip.status, trip.taxi, trip.match_time_s = TripStatus.ASSIGNED, k, now
    taxi.to_pick.append(t)
    taxi.dispatch_order = [trip.reservation, trip.reservation]
    e, pos = snap.position(k)
    gap = float(snap.taxis.brake_gap_m[k])
    o = trip.request.origin_edge
    to_pickup = routes.times_to(o).path_from(e, behind=e == o and trip.depart_pos_m - pos < gap)
    pickup = (o, trip.depart_pos_m)
    dropoff = (trip.request.destination_edge, trip.arrival_pos_m)
    ride = graph.path_through([pickup, dropoff])
    return [Dispatch(k, tuple(taxi.dispatch_order)),
            SetRoute(taxi=k, edges=tuple(to_pickup + ride[1:]),
                     prefix=tuple(snap.route_prefix(k)), stop_gap_m=gap,
                     fallback=((e, pos), pickup, dropoff))]


def book_pool(d: Pool, taxi: TaxiState, trips: list[Trip], now: float, snap: StepSnapshot,
              graph: RoadGraph, eta_factor: float) -> list[Action]:
    """Book request B (``d.trip``) on the partial taxi ``d.taxi``: B's pickup, then the
    drop-offs in the order matching chose."""
    trip, k = trips[d.trip], d.taxi
    a = trips[taxi.aboard[0]]
    a.predicted_ride_m, trip.predicted_ride_m = d.ride_a_m, d.ride_b_m
    a.ride_bound_m = d.bound_a_m
    trip.predicted_pickup_s = now + d.eta_s * eta_factor
    trip.status, trip.taxi, trip.match_time_s = TripStatus.ASSIGNED, k, now
    taxi.to_pick.append(d.trip)
    taxi.pooled = True
    first, second = (a, trip) if d.a_first else (trip, a)
    taxi.dispatch_order = [trip.reservation, first.reservation, second.reservation]
    gap = float(snap.taxis.brake_gap_m[k])
    route = graph.path_through(
        [snap.position(k), (trip.request.origin_edge, trip.depart_pos_m),
         (first.request.destination_edge, first.arrival_pos_m),
         (second.request.destination_edge, second.arrival_pos_m)], stop_gap_m=gap)
    return [Dispatch(k, tuple(taxi.dispatch_order)),
            SetRoute(taxi=k, edges=tuple(route), prefix=tuple(snap.route_prefix(k)),
                     stop_gap_m=gap)]


def issue_request(trip: Trip, pickup_fraction: float, dropoff_fraction: float,
                  graph: RoadGraph, alpha: float) -> AddPassenger | None:
    """Issue a request: its stop positions (the world's fractions of its edges), direct
    distance and ride bound; the person to add, or None for a request from a point to itself,
    which is ``zero_length`` and never offered to a taxi."""
    r = trip.request
    o, d = r.origin_edge, r.destination_edge
    length = graph.net.edge_length_m
    trip.depart_pos_m = pickup_fraction * length[o]
    trip.arrival_pos_m = dropoff_fraction * length[d]
    trip.direct_m = graph.direct_distance_m(o, trip.depart_pos_m, d, trip.arrival_pos_m)
    trip.ride_bound_m = alpha * trip.direct_m
    if o == d and trip.arrival_pos_m == trip.depart_pos_m:
        trip.status = TripStatus.ZERO_LENGTH
        return None
    trip.status = TripStatus.WAITING
    ids = graph.net.edge_ids
    return AddPassenger(person=r.id, from_edge=str(ids[o]), from_pos_m=trip.depart_pos_m,
                        to_edge=str(ids[d]), to_pos_m=trip.arrival_pos_m)


def waiting_of(trip: Trip, t: int) -> Waiting:
    """The matcher's view of request ``t`` in the pool."""
    r = trip.request
    return Waiting(trip=t, request_time_s=r.time_s, booked=bool(trip.reservation),
                   shares=r.shares, origin_edge=r.origin_edge, pickup_pos_m=trip.depart_pos_m,
                   destination_edge=r.destination_edge, dropoff_pos_m=trip.arrival_pos_m,
                   direct_m=trip.direct_m, group=r.group)


def board(taxi: TaxiState, trip: Trip, t: int, trips: list[Trip], now: float,
          odometer_m: float) -> bool:
    """Request ``t`` is aboard the taxi that fetched it; whether it is the taxi's first rider."""
    taxi.to_pick.remove(t)
    taxi.dispatch_order.remove(trip.reservation)  # its first occurrence: the pickup
    first = not taxi.aboard
    taxi.aboard.append(t)
    trip.status = TripStatus.RIDING
    trip.pickup_time_s = now
    trip.odometer_pickup_m = odometer_m
    if len(taxi.aboard) == 2:
        for other in taxi.aboard:
            trips[other].shared = True
    return first


def alight(taxi: TaxiState, trip: Trip, t: int, now: float, odometer_m: float) -> None:
    """Request ``t`` has left its taxi at its destination."""
    taxi.aboard.remove(t)
    if trip.reservation in taxi.dispatch_order:
        taxi.dispatch_order.remove(trip.reservation)
    trip.status = TripStatus.COMPLETED
    trip.dropoff_time_s = now
    trip.odometer_dropoff_m = odometer_m
    if taxi.is_empty:
        taxi.pooled = False
        taxi.planned_route = []


def lose_taxis(removed: tuple[str, ...], taxis: list[TaxiState], trips: list[Trip],
               record: Callable[[Trip], None], now: float) -> int:
    """The world took the taxis ``removed`` out and put them back empty: the trips of their
    riders and of the requests matched to them end ``lost`` (each given to ``record``), and
    the taxis start afresh; how many. A rider still waiting for such a taxi stays in SUMO,
    waiting: its reservation names the taxi SUMO deleted, and removing the person then
    crashes SUMO 1.28 (a stale pointer; seen under glibc's MALLOC_PERTURB_,
    tests/test_worlds.py)."""
    if not removed:  # every step but a rare one: no scan of the fleet
        return 0
    for taxi in (tx for tx in taxis if tx.id in removed):
        lost = taxi.aboard + taxi.to_pick
        for t in lost:
            trips[t].status = TripStatus.LOST
            record(trips[t])
        fresh = TaxiState(taxi.id, group=taxi.group, km_by_occupancy=taxi.km_by_occupancy)
        for f in dataclasses.fields(TaxiState):
            setattr(taxi, f.name, getattr(fresh, f.name))
        log.warning("taxi %s put back at t=%.0f s; trips lost with it: %s", taxi.id, now,
                    ", ".join(trips[t].request.id for t in lost) or "none")
    return len(removed)
