"""Candidates of issue 33 ("what is left of en-route planning"), behind the public protocol.

The headroom analysis (docs/design.md, "Headroom") puts most of the room not in routing but in
*which* taxi takes a request: a partially occupied taxi taking a request an empty taxi answered
frees that empty taxi. These policies combine the two levers a routing policy has, the match
order (``match_order``) and the route of a partially occupied taxi:

- :class:`PoolFirst`: the shortest route, with ``MatchOrder.POOL_FIRST`` (a sharing request
  tries the feasible partial taxis within T_w before the empty ones).
- :class:`SlackGate`: the paper's planner inside a budget that keeps ``reserve`` × the rider's
  direct distance free for the detour a second pickup needs (budget factor α − reserve), and
  the planned route only where it pays: its gain in match probability J over the shortest
  route's must be at least ``gain_per_km`` per km of extra length (an expected-value rule:
  probability of a second pickup against the busy time of the detour); else the shortest
  route. ``pool_first`` adds the pool-first order; ``aware`` uses the budget-aware planner of
  ``proposed-aware`` (its attraction counts only riders the pooling check would accept).

    python -m cosim run --world paper --policy examples/policies/beyond.py:SlackGate \\
        --set policy.reserve=0.1 --set policy.gain_per_km=0.05 --set policy.pool_first=true

Evaluated in docs/studies/beyond/ (studies/beyond_tune.toml, studies/beyond_eval.toml).
"""

import dataclasses
from dataclasses import dataclass
from typing import Any

from cosim.kinds import MatchOrder
from cosim.planning import PlanView, Route, RouteAsk, planned_route, pool_slack_m, shortest_route
from cosim.policy import BasePolicy, PolicyEnv


class PoolFirst(BasePolicy):
    """The shortest route; a sharing request tries the partial taxis within T_w first."""

    match_order = MatchOrder.POOL_FIRST

    def route(self, ask: RouteAsk, view: PlanView) -> Route:
        return shortest_route(ask, view)


def gated(planned: Route, shortest: Route, gain_per_km: float) -> Route:
    """``planned`` if its J gain over the shortest route pays ``gain_per_km`` per km of extra
    length (a route no longer than the shortest always pays), else ``shortest``."""
    if planned.edges is None or planned.J is None or planned.length_m is None:
        return shortest
    extra_km = max(0.0, planned.length_m - (shortest.length_m or 0.0)) / 1000.0
    gain = planned.J - (planned.J_shortest if planned.J_shortest is not None else 0.0)
    if extra_km <= 0.0 or gain >= gain_per_km * extra_km:
        return planned
    return dataclasses.replace(shortest, status="gated_shortest", J=planned.J_shortest,
                               probabilities_ms=planned.probabilities_ms,
                               solve_ms=planned.solve_ms)


class SlackGate(BasePolicy):
    """The planner within α − ``reserve``, taken only where its J gain pays (module doc)."""

    @dataclass(frozen=True)
    class Settings:
        reserve: float = 0.1  #: share of the direct distance kept free for a pickup detour
        gain_per_km: float = 0.0  #: J gain needed per km of extra route (0: any gain)
        pool_first: bool = False  #: the pool-first match order
        aware: bool = False  #: the budget-aware planner (proposed-aware's objective)

    def __init__(self, settings: Settings) -> None:
        if not 0.0 <= settings.reserve < 1.0:
            raise ValueError(f"reserve = {settings.reserve}: expected 0 <= reserve < 1")
        if settings.gain_per_km < 0.0:
            raise ValueError(f"gain_per_km = {settings.gain_per_km}: expected >= 0")
        self.settings = settings
        self.match_order = MatchOrder.POOL_FIRST if settings.pool_first else None
        self.planner: Any = None

    def bind(self, env: PolicyEnv) -> None:
        self.planner = env.make_planner(self.settings.aware)

    def route(self, ask: RouteAsk, view: PlanView) -> Route:
        shortest = shortest_route(ask, view)
        factor = max(1.0, view.budget_factor - self.settings.reserve)
        if factor <= 1.0:
            return shortest
        narrow = dataclasses.replace(view, budget_factor=factor)
        options: dict[str, Any] = {}
        if self.settings.aware and self.planner.params.budget_aware:
            options["pool_slack_m"] = pool_slack_m(ask, view)
        planned = planned_route(ask, narrow, self.planner, **options)
        if planned.planner_error:
            return shortest
        route = gated(planned, shortest, self.settings.gain_per_km)
        return dataclasses.replace(route, ride_bound_m=None)
