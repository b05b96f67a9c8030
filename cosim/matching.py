"""Matching and pooling as a plain function: one snapshot in, a list of decisions out.

:func:`match` goes through the pool first come, first served (oldest first): a request waiting
T_m or longer is cancelled; one the world has not booked yet waits; otherwise the nearest empty
taxi (by ETA on T̂, scaled by the learnt ETA factor) takes it if within T_w; else, when the
request shares and the policy pools, the nearest partially occupied taxi for which both riders
stay within α in the shorter drop-off order (``matching.detour_rule``: rider A's whole ride ≤ α ×
A's direct distance, or A's ride from here ≤ α × A's shortest distance from here; B's ride ≤ α ×
B's direct distance); else it waits. It reads no world: the controller builds the snapshot and
applies the decisions (:meth:`cosim.controller.Controller.step`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple, Protocol

import numpy as np

from cosim.scenario import DetourRule


@dataclass(frozen=True)
class Waiting:
    """A request in the pool, as matching sees it (edges are indices, positions in m)."""

    trip: int
    request_time_s: float
    booked: bool  #: the world has its reservation (SUMO books a person a step after it is added)
    shares: bool
    origin_edge: int
    pickup_pos_m: float
    destination_edge: int
    dropoff_pos_m: float
    direct_m: float


@dataclass(frozen=True)
class Rider:
    """Rider A aboard a partially occupied taxi."""

    destination_edge: int
    dropoff_pos_m: float
    ridden_m: float  #: metres since the pickup (odometer)
    direct_m: float


@dataclass(frozen=True)
class Fleet:
    """Every taxi's edge, position and braking gap, which are empty (free and in the network)
    and which carry one sharing rider and can take a second (with that rider), in taxi order."""

    edge: np.ndarray
    pos_m: np.ndarray
    brake_gap_m: np.ndarray
    empty: tuple[int, ...]
    partial: dict[int, Rider]


@dataclass(frozen=True)
class MatchParams:
    now_s: float
    max_wait_s: float  #: T_w
    max_pool_s: float  #: T_m
    alpha: float
    detour_rule: DetourRule
    pooling: bool  #: the policy pools and taxis seat two
    eta_factor: float = 1.0  #: scales the ETAs on T̂ (learnt from the fleet's pickups)


class Routes(Protocol):
    """What matching asks of the road network under the current T̂."""

    def etas(self, w: Waiting, edge: np.ndarray, pos_m: np.ndarray,
             brake_gap_m: np.ndarray) -> np.ndarray:
        """Seconds (on T̂) for taxis at (edge, pos_m) to reach w's pickup."""
        ...

    def ride_lengths(self, from_edge, from_pos_m, to_edge, to_pos_m,
                     stop_gap_m=None) -> np.ndarray:
        """Metres of the shortest drivable rides between the points (element-wise)."""
        ...


@dataclass(frozen=True)
class PartialStage:
    """A request at the partial-taxi stage (no empty taxi within T_w): the partial taxis that
    could take it, how many of them fail rider A's α check and how many B's, and the largest
    slack A's check leaves over those taxis (m; negative: every one fails A)."""

    taxis: int
    failed_a: int
    failed_b: int
    best_a_slack_m: float


@dataclass(frozen=True)
class Cancel:
    """The request waited T_m: it leaves the pool unserved."""

    trip: int


@dataclass(frozen=True)
class AssignEmpty:
    """An empty taxi fetches the request; ``eta_s`` on T̂ alone (unscaled)."""

    trip: int
    taxi: int
    eta_s: float


@dataclass(frozen=True)
class PartialChecked:
    """The request reached the partial-taxi stage this step; ``stage`` is None when no partial
    taxi was there to check."""

    trip: int
    stage: PartialStage | None


@dataclass(frozen=True)
class Pool:
    """A partial taxi takes the request as its second rider: ``a_first`` drops rider A first;
    both predicted whole rides and A's bound under the detour rule (m)."""

    trip: int
    taxi: int
    eta_s: float
    a_first: bool
    ride_a_m: float
    ride_b_m: float
    bound_a_m: float


Decision = Cancel | AssignEmpty | PartialChecked | Pool


class PoolingCheck(NamedTuple):
    """Per partial taxi (rider A aboard) and a new request B: whether A is dropped first (the
    shorter order), both predicted whole rides (m), A's bound under the detour rule and its
    slack (m), and which checks hold."""

    order_a: np.ndarray
    ride_a: np.ndarray
    ride_b: np.ndarray
    bound_a: np.ndarray
    slack_a: np.ndarray
    ok_a: np.ndarray
    ok_b: np.ndarray

    @property
    def ok(self) -> np.ndarray:
        return self.ok_a & self.ok_b


def pooling_check(b: Waiting, taxis: list[int], fleet: Fleet, routes: Routes,
                  alpha: float, rule: DetourRule) -> PoolingCheck:
    """For each partial taxi (rider A aboard) and the new request B: the shorter drop-off order,
    both predicted rides and the α checks under ``rule``."""
    return _PartialTaxis.of(fleet, taxis).check(b, routes, alpha, rule)


class _PartialTaxis(NamedTuple):
    """Partial taxis (in the order given) and their riders A as arrays, built once per
    matching pass and shrunk as taxis take a second rider."""

    edge: np.ndarray
    pos_m: np.ndarray
    brake_gap_m: np.ndarray
    dest_a: np.ndarray
    dropoff_a: np.ndarray
    ridden_a: np.ndarray
    direct_a: np.ndarray

    @classmethod
    def of(cls, fleet: Fleet, taxis: list[int]) -> _PartialTaxis:
        riders = [fleet.partial[k] for k in taxis]
        return cls(fleet.edge[taxis], fleet.pos_m[taxis], fleet.brake_gap_m[taxis],
                   np.array([r.destination_edge for r in riders], dtype=int),
                   np.array([r.dropoff_pos_m for r in riders]),
                   np.array([r.ridden_m for r in riders]),
                   np.array([r.direct_m for r in riders]))

    def without(self, i: int) -> _PartialTaxis:
        return _PartialTaxis(*(np.delete(a, i) for a in self))

    def check(self, b: Waiting, routes: Routes, alpha: float, rule: DetourRule) -> PoolingCheck:
        """:func:`pooling_check` of request B against these taxis."""
        da, pa, done_a = self.dest_a, self.dropoff_a, self.ridden_a
        e, pos, gap = self.edge, self.pos_m, self.brake_gap_m
        ob, pb = b.origin_edge, b.pickup_pos_m
        db, pdb = b.destination_edge, b.dropoff_pos_m
        # every leg in one call (ride_lengths is element-wise): (from edge, position, to edge,
        # position, stop gap) per partial taxi, then B's own ride once
        n = len(e)
        b_origin, b_pickup = np.full(n, ob), np.full(n, pb)
        b_dest, b_dropoff, no_gap = np.full(n, db), np.full(n, pdb), np.zeros(n)
        legs = [(e, pos, b_origin, b_pickup, gap),  # the taxi to B's pickup
                (b_origin, b_pickup, da, pa, no_gap),  # B's pickup to A's drop-off
                (da, pa, b_dest, b_dropoff, no_gap),  # A's drop-off to B's
                (b_dest, b_dropoff, da, pa, no_gap)]  # B's drop-off to A's
        if rule is DetourRule.REMAINING:
            legs.append((e, pos, da, pa, gap))  # the taxi straight to A's drop-off
        legs.append((np.array([ob]), np.array([pb]), np.array([db]), np.array([pdb]),
                     np.zeros(1)))
        rides = routes.ride_lengths(*(np.concatenate(column)
                                      for column in zip(*legs, strict=True)))
        to_b, b_to_da, da_to_db, db_to_da = (rides[i * n:(i + 1) * n] for i in range(4))
        b_to_db = rides[-1]
        order_a = b_to_da + da_to_db <= b_to_db + db_to_da
        rest_a = np.where(order_a, to_b + b_to_da, to_b + b_to_db + db_to_da)
        ride_a = done_a + rest_a
        ride_b = np.where(order_a, b_to_da + da_to_db, b_to_db)
        if rule is DetourRule.REMAINING:
            bound_a = done_a + alpha * rides[4 * n:5 * n]
        else:
            bound_a = alpha * self.direct_a
        slack_a = bound_a - ride_a
        return PoolingCheck(order_a, ride_a, ride_b, bound_a, slack_a, slack_a >= 0,
                            ride_b <= alpha * b.direct_m)


def match(pool: Sequence[Waiting], fleet: Fleet, routes: Routes,
          params: MatchParams) -> list[Decision]:
    """The decisions of one matching pass over ``pool`` (oldest first); a request with no
    decision but :class:`PartialChecked` stays in the pool."""
    decisions: list[Decision] = []
    empty = list(fleet.empty)
    partial = list(fleet.partial)
    partial_taxis: _PartialTaxis | None = None  # built when a request first needs it
    for w in pool:
        if params.now_s - w.request_time_s >= params.max_pool_s:
            decisions.append(Cancel(w.trip))
            continue
        if not w.booked:
            continue
        if empty:
            etas = routes.etas(w, fleet.edge[empty], fleet.pos_m[empty], fleet.brake_gap_m[empty])
            i = int(np.argmin(etas))
            if etas[i] * params.eta_factor <= params.max_wait_s:
                decisions.append(AssignEmpty(w.trip, empty.pop(i), float(etas[i])))
                continue
        if not (w.shares and params.pooling):
            continue
        if not partial:
            decisions.append(PartialChecked(w.trip, None))
            continue
        if partial_taxis is None:
            partial_taxis = _PartialTaxis.of(fleet, partial)
        etas = routes.etas(w, partial_taxis.edge, partial_taxis.pos_m, partial_taxis.brake_gap_m)
        check = partial_taxis.check(w, routes, params.alpha, params.detour_rule)
        decisions.append(PartialChecked(w.trip, PartialStage(
            len(partial), int((~check.ok_a).sum()), int((~check.ok_b).sum()),
            float(check.slack_a.max()))))
        by_eta = np.argsort(etas)
        feasible = by_eta[check.ok[by_eta]]
        if len(feasible):
            i = int(feasible[0])
            decisions.append(Pool(w.trip, partial.pop(i), float(etas[i]), bool(check.order_a[i]),
                                  float(check.ride_a[i]), float(check.ride_b[i]),
                                  float(check.bound_a[i])))
            partial_taxis = partial_taxis.without(i)
    return decisions
