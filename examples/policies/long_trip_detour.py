"""Plan a detour for a second pickup only when the rider's trip is long.

A rider whose remaining shortest ride is shorter than ``threshold_km`` leaves little room for a
second pickup (the detour budget is a share of the ride), so the taxi takes the shortest route;
a longer ride gets the paper's planner (the ``proposed`` route):

    python -m cosim run --world paper \\
        --policy examples/policies/long_trip_detour.py:LongTripDetour --set policy.threshold_km=4
"""

from dataclasses import dataclass

from cosim.planning import PlanView, Route, RouteAsk, planned_route, shortest_route
from cosim.policy import BasePolicy, PolicyEnv


class LongTripDetour(BasePolicy):
    @dataclass(frozen=True)
    class Settings:
        threshold_km: float = 3.0  #: shorter remaining rides take the shortest route

    def __init__(self, settings: Settings):
        if settings.threshold_km < 0:
            raise ValueError(f"threshold_km = {settings.threshold_km}: expected >= 0")
        self.threshold_m = 1000.0 * settings.threshold_km
        self.planner = None

    def bind(self, env: PolicyEnv) -> None:
        self.planner = env.make_planner(False)  # the paper's planner, the scenario's settings

    def route(self, ask: RouteAsk, view: PlanView) -> Route:
        shortest = shortest_route(ask, view)
        if shortest.length_m is not None and shortest.length_m < self.threshold_m:
            return shortest
        return planned_route(ask, view, self.planner)
