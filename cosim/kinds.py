"""The named choices that the deciding modules and the scenario share, as small enums.

A plain module: it imports nothing of cosim, so matching, planning and the policies can use the
names without importing the scenario or the controller."""

from __future__ import annotations

from enum import StrEnum


class Policy(StrEnum):
    """The built-in policies (:mod:`cosim.policy` registers one implementation per name; a
    user's own policy is named ``path/to/file.py:Name`` or ``module:Name`` instead)."""

    PROPOSED = "proposed"  #: the planner's route (max probability of a second pickup)
    #: the planner with a detour price, budget-aware attraction and rolling re-planning
    #: (``planner.detour_price_per_km``, ``aware_attraction``, ``replan_interval_s``)
    PROPOSED_AWARE = "proposed-aware"
    SHORTEST = "shortest"  #: the shortest path by length; pooling allowed
    NOSHARE = "noshare"  #: the shortest path; never pools
    #: SUMO's own taxi dispatchers (``--device.taxi.dispatch-algorithm``): SUMO matches, pools
    #: and routes; the controller only injects the requests, cancels after T_m and records
    SUMO_GREEDY = "sumo-greedy"
    SUMO_GREEDY_SHARED = "sumo-greedyShared"
    SUMO_ROUTE_EXTENSION = "sumo-routeExtension"
    SUMO_GREEDY_CLOSEST = "sumo-greedyClosest"

    @property
    def sumo_dispatch(self) -> str | None:
        """SUMO's dispatch algorithm for a ``sumo-*`` baseline, else None (ours: ``traci``)."""
        return self.value.removeprefix("sumo-") if self.value.startswith("sumo-") else None


#: the built-in policies that call the route planner (they read ``planner.*``)
PLANNING_POLICIES = frozenset({Policy.PROPOSED, Policy.PROPOSED_AWARE})


def sumo_dispatch(policy: str) -> str | None:
    """SUMO's dispatch algorithm for a ``sumo-*`` baseline, else None (every other policy,
    a user's own included, is dispatched by the controller through ``traci``)."""
    return policy.sumo_dispatch if isinstance(policy, Policy) else None


class DetourRule(StrEnum):
    """What the pooling check bounds for rider A (aboard) when B would join; B always has
    ride ≤ α × B's direct distance."""

    CUMULATIVE = "cumulative"  #: A's whole ride, what A has ridden included, ≤ α × A's direct
    REMAINING = "remaining"  #: A's ride from here ≤ α × A's shortest distance from here


class MatchOrder(StrEnum):
    """Which taxis a sharing request tries first (``matching.order``)."""

    EMPTY_FIRST = "empty-first"  #: the paper's FCFS: an empty taxi within T_w, else a partial one
    POOL_FIRST = "pool-first"  #: beyond the paper: a partial taxi within T_w, else an empty one


class PartialSearch(StrEnum):
    """Which partially occupied taxis the matcher's partial stage checks
    (``matching.partial_search``)."""

    NEAREST_FEASIBLE = "nearest-feasible"  #: ours: the nearest one that passes the pooling check
    NEAREST = "nearest"  #: the paper's text: only the nearest one is checked


class PartialRadius(StrEnum):
    """How far a partially occupied taxi may be for the partial stage (``matching.partial_radius``)."""

    NONE = "none"  #: ours: any distance
    D_M = "d_m"  #: the paper's text: within d_m = T_w · v, i.e. an ETA on T̂ within T_w


class WorldKind(StrEnum):
    """What moves the taxis (see :mod:`cosim.world` and :mod:`cosim.paper_world`)."""

    SUMO = "sumo"  #: SUMO's microscopic model through libsumo (the default)
    SUMO_MESO = "sumo-meso"  #: SUMO's mesoscopic model (``--mesosim``), same inputs
    PAPER = "paper"  #: the paper's macroscopic world: node graph, one network speed v^t


class TravelTimeMode(StrEnum):
    """Where edge travel times T̂ and the matching radius come from."""

    MEASURED = "measured"  #: per-edge times measured in SUMO, smoothed
    MFD = "mfd"  #: one network speed v^t from the MFD of the current accumulation
