"""SUMO's own taxi dispatchers as baselines (policies ``sumo-greedy``, ``sumo-greedyShared``,
``sumo-routeExtension``).

SUMO's taxi device dispatches by itself (``--device.taxi.dispatch-algorithm``, every
``sumo_dispatch.period_s``); the controller only injects the requests as persons, cancels the
unserved ones after T_m and records, with the same records, metrics and end-of-run checks as
our policies. How SUMO's dispatchers differ from ours (SUMO 1.28, ``MSDispatch_*.cpp``):

- **greedy**: reservations in time order, each to the empty taxi with the shortest travel time
  to its pickup, with no limit T_w on that time (its ``maximumWaitingTime`` is about pre-booked
  pickups, not the wait); a taxi with a rider never takes another.
- **greedyShared**: as greedy, but a reservation may take one more reservation pending in the
  same dispatch round along, if neither rider loses more than ``absLossThreshold`` seconds and
  ``relLossThreshold`` × their direct travel time. We set relLossThreshold = α − 1 (the
  nearest SUMO has to our distance budget α) and absLossThreshold =
  ``sumo_dispatch.abs_loss_threshold_s``; the bound is on time, not on distance, so our
  detour checks do not apply. Partially occupied taxis are never pooled en route.
- **routeExtension**: as greedy, but pending reservations whose pickup and drop-off lie on
  the taxi's route (or whose route passes the taxi's first pickup and last drop-off) join,
  up to the capacity; no detour bound at all.

Pooling thus only happens between reservations pending in the same round: a longer
``period_s`` pools more and makes riders wait longer (SUMO's default is 60 s).

**Cancellation after T_m.** SUMO's persons wait for a taxi forever. A request whose
reservation is still unassigned (state new or retrieved) T_m after it was made is removed
from the simulation (``person.remove``), as under our policies; an assigned one is left to
its taxi. Routing is SUMO's (the dispatchers' travel-time router); T̂ is measured as usual but
decides nothing.

Checks that do not apply: ``detour`` and ``detour_alone`` (no α bound, see above); the ride /
direct ratios are still written into ``summary.json``. The others (final states, capacity,
distances by occupancy against the odometers, no taxi vanished) do.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from cosim.actions import Action, AddPassenger, RemovePassenger, apply_actions
from cosim.controller import Controller
from cosim.observe import StepSnapshot
from cosim.state import TripStatus
from cosim.world import SumoWorld

ASSIGNED, PICKED_UP = 4, 8  #: SUMO reservation states (``Reservation::state``)


class NativeDispatchController(Controller):
    """A :class:`Controller` whose taxis SUMO dispatches: read state, inject (with
    ``sumo_dispatch.max_wait``: offer to SUMO only the requests an empty taxi is within T_w
    of), cancel after T_m, apply, advance SUMO, record."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.held: dict[int, AddPassenger] = {}  #: issued, not yet offered to SUMO (T_w gate)

    def step(self) -> None:
        now = self.world.time_s
        snap = self._read_native(now)
        actions = self.inject(now)
        if self.s.sumo_dispatch.max_wait:
            actions = self._within_max_wait(actions, snap)
        actions += self._cancel_unassigned(now)
        apply_actions(self.world, actions, self.taxis, self.graph, self.counters)
        self.world.step()
        self.recorder.after_step(self.world.time_s, self.world, self.taxis, self.trips,
                                 len(self.pool), self.issued, self.eta.value)

    def _within_max_wait(self, issued: list[Action], snap: StepSnapshot) -> list[Action]:
        """The persons to add now: of the requests issued and held (oldest first), those for
        which some empty taxi's ETA (on T̂, × the learnt factor) is within T_w, each taxi
        counted for one of them a step (as our matcher's empty stage); the others are held."""
        for a in issued:
            assert isinstance(a, AddPassenger)
            self.held[self.by_person[a.person]] = a
        if not self.held:
            return []
        self.routes.refresh()
        fleet = snap.fleet(self.taxis, self.trips)
        free = np.array(fleet.empty, dtype=int)
        out: list[Action] = []
        for t in sorted(self.held, key=lambda t: self.trips[t].request.time_s):
            if not len(free):
                break
            etas = self.routes.etas(self._waiting(t), fleet.edge[free], fleet.pos_m[free],
                                    fleet.brake_gap_m[free]) * self.eta.value
            i = int(np.argmin(etas))
            if etas[i] <= self.s.matching.max_wait_s:
                out.append(self.held.pop(t))
                free = np.delete(free, i)
        return out

    def _read_native(self, now: float) -> StepSnapshot:
        snap, changed, arrived = self.read_world(now)
        odometer = snap.taxis.odometer_m
        index = {tx.id: k for k, tx in enumerate(self.taxis)}
        assert isinstance(self.world, SumoWorld)  # SUMO's own dispatchers run only there
        states = self.world.reservation_states()
        newly = [t for p, st in states.items() if st in (ASSIGNED, PICKED_UP)
                 and (t := self.by_person.get(p)) is not None
                 and self.trips[t].status is TripStatus.WAITING]
        if newly or changed:
            owner = self.world.taxi_customers()
            for t in newly:  # matched since the last step
                trip = self.trips[t]
                trip.status, trip.match_time_s = TripStatus.ASSIGNED, now
                trip.taxi = index.get(owner.get(trip.request.id, ""), -1)
                if trip.taxi >= 0:
                    self.taxis[trip.taxi].to_pick.append(t)
            self.pool = type(self.pool)(t for t in self.pool
                                        if self.trips[t].status is TripStatus.WAITING)
        for k in sorted(changed):
            taxi = self.taxis[k]
            riders = set(self.world.riders(taxi.id))
            boarded = [t for p in sorted(riders) if (t := self.by_person.get(p)) is not None
                       and t not in taxi.aboard]
            # picked up and dropped off within one step: only in `arrived`
            boarded += [t for t in taxi.to_pick if self.trips[t].request.id in arrived
                        and t not in boarded]
            for t in boarded:
                self._board(k, t, now, odometer[k])
            for t in list(taxi.aboard):
                if self.trips[t].request.id not in riders:
                    self.dropped_off(k, t, now, odometer[k])
        return snap

    def _board(self, k: int, t: int, now: float, odometer: float) -> None:
        taxi, trip = self.taxis[k], self.trips[t]
        if t in taxi.to_pick:
            taxi.to_pick.remove(t)
        if trip.status is TripStatus.WAITING:  # picked up within the round it was assigned
            trip.match_time_s = now
            self.pool = type(self.pool)(x for x in self.pool if x != t)
        trip.taxi = k
        taxi.aboard.append(t)
        trip.status = TripStatus.RIDING
        trip.pickup_time_s = now
        trip.odometer_pickup_m = odometer
        if len(taxi.aboard) >= 2:
            for other in taxi.aboard:
                self.trips[other].shared = True

    def _cancel_unassigned(self, now: float) -> list[RemovePassenger]:
        """Remove the riders nobody took within T_m (their reservation is still unassigned;
        one still held by the T_w gate was never added to SUMO)."""
        keep, gone = [], []
        for t in self.pool:
            trip = self.trips[t]
            if now - trip.request.time_s >= self.s.matching.max_pool_s:
                trip.status = TripStatus.CANCELLED
                if self.held.pop(t, None) is None:
                    gone.append(RemovePassenger(trip.request.id))
                self.recorder.request(trip, self.taxis, now)
            else:
                keep.append(t)
        self.pool = type(self.pool)(keep)
        return gone
