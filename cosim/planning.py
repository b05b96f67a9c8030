"""Planning a taxi's route to its one rider's drop-off, as a value: what to send, what to log.

:func:`plan_route` decides on plain data (where the taxi is, what its rider has ridden, the
route it is on) and a planner; it reads no world. The controller builds the ask, applies the
decision (the route to the world, a fallback when the world refuses it) and writes the plan's
row (:meth:`cosim.controller.Controller._plan_taxi`).

Policies ``proposed`` and ``proposed-aware`` call the planner with the budget that keeps the
rider's whole ride within ``budget_factor`` × the rider's direct distance
(:meth:`cosim.routing.RoadGraph.route_budget_m`); the others, or a planner error on a first
plan, take the shortest path. A re-plan that finds the route the taxi is on sends nothing
(kind ``replan_kept``); a re-plan whose planner fails keeps the route.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from cosim.routing import RoadGraph
from cosim.scenario import PLANNING_POLICIES, DetourRule, Policy
from planner.errors import PlannerError

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class PlanAsk:
    """One taxi with one rider aboard, as planning sees it (edges are indices, lengths in m)."""

    taxi: int
    request_id: str
    edge: int  #: where the taxi is (on a junction: the start of the edge it enters)
    pos_m: float
    brake_gap_m: float
    dest_edge: int  #: the rider's drop-off
    dropoff_pos_m: float
    direct_m: float  #: the rider's direct distance
    ridden_m: float  #: metres the rider has ridden so far (odometer)
    replan: bool = False
    route_ahead: tuple[int, ...] | None = None  #: re-plans: the route the taxi is on, from edge


@dataclass(frozen=True)
class PlanSettings:
    """The scenario's settings planning reads."""

    policy: Policy
    budget_factor: float  #: the planner's budget, × the rider's direct distance
    alpha: float  #: the matcher's detour factor (the pooling check's bound for rider A)
    detour_rule: DetourRule
    budget_aware: bool  #: the planner counts only second riders the pooling check accepts


#: (rates, fleet snapshot, edge times in s, network speed in m/s) for the planner, on demand
PlannerInputs = Callable[[], tuple[Any, Any, Any, float]]


@dataclass(frozen=True)
class RoutePlan:
    """A planning decision: give the taxi ``edges`` (from its edge on) as its planned route,
    falling back to the shortest path through ``fallback`` if the world refuses; ``send`` is
    False for a re-plan that kept the route the taxi is on. ``edges`` is None when a re-plan's
    planner failed: nothing changes. ``row`` holds the plan's fields of
    :class:`cosim.records.PlanRow` that the decision knows. ``plan_ms`` is wall-clock time,
    ``plan_cpu_ms`` the process's CPU time over the plan (a solver's threads included; a
    shared machine's load inflates it far less than the wall-clock time)."""

    taxi: int
    edges: list[int] | None
    kind: str  #: pickup | replan | replan_kept
    send: bool
    fallback: list[tuple[int, float]]
    plan_ms: float
    ride_bound_m: float | None  #: the rider's new ride bound (planning policies), else None
    planner_error: bool = False
    row: dict = field(default_factory=dict)
    plan_cpu_ms: float = 0.0


def plan_route(ask: PlanAsk, settings: PlanSettings, graph: RoadGraph, planner,
               inputs: PlannerInputs) -> RoutePlan | None:
    """The route for ``ask``'s taxi (module docstring); None when the drop-off is ahead on the
    taxi's own edge (a re-plan: also when it is only reached round the block)."""
    e, pos, dest = ask.edge, ask.pos_m, ask.dest_edge
    if e == dest and (ask.replan or ask.dropoff_pos_m - pos >= ask.brake_gap_m):
        return None
    t0, c0 = time.perf_counter(), time.process_time()
    plan = None
    factor = settings.budget_factor
    ridden = ask.ridden_m
    bound = None
    error = False
    dropoff = (dest, ask.dropoff_pos_m)
    if settings.policy in PLANNING_POLICIES:
        budget = graph.route_budget_m(factor, ask.direct_m, ridden, e, pos, dest,
                                      ask.dropoff_pos_m)
        bound = factor * ask.direct_m
        try:
            rates, fleet, edge_time_s, speed_mps = inputs()  # the snapshot may be refused too
            plan = planner.plan(e, dest, rates, fleet, edge_time_s, speed_mps, budget_m=budget,
                                **pool_slack(ask, settings, graph))
        except PlannerError as exc:  # never leave a taxi without a route
            log.warning("planner failed for %s (%s); %s", ask.request_id, exc,
                        "route kept" if ask.replan else "shortest path instead")
            error = True
            if ask.replan:
                return RoutePlan(ask.taxi, edges=None, kind="replan", send=False, fallback=[],
                                 plan_ms=0.0, ride_bound_m=bound, planner_error=True)
    if plan is not None:
        edges = list(plan.edges)
        row = {"backend": plan.backend, "status": plan.status.value, "J": plan.J,
               "J_shortest": plan.J_shortest,
               "objective": plan.objective, "length_m": plan.length_m,
               "shortest_length_m": plan.shortest_length_m,
               "probabilities_ms": plan.timings.probabilities_ms,
               "solve_ms": plan.timings.solve_ms}
    else:
        edges = graph.path_through([(e, pos), dropoff], stop_gap_m=ask.brake_gap_m)
        length = graph.route_ride_length(edges, 0.0, float(graph.net.edge_length_m[edges[-1]]))
        status = "shortest" if settings.policy not in PLANNING_POLICIES else "planner_error"
        row = {"backend": "shortest", "status": status, "J": None, "J_shortest": None,
               "objective": None,
               "length_m": length, "shortest_length_m": length,
               "probabilities_ms": 0.0, "solve_ms": 0.0}
    plan_ms = (time.perf_counter() - t0) * 1000.0
    plan_cpu_ms = (time.process_time() - c0) * 1000.0
    planned_ride = ridden + graph.route_ride_length(edges, pos, ask.dropoff_pos_m)
    row.update(direct_distance_m=ask.direct_m, ride_budget_m=factor * ask.direct_m,
               planned_ride_m=planned_ride,
               ride_slack_m=factor * ask.direct_m - planned_ride)
    kept = ask.replan and ask.route_ahead is not None and edges == list(ask.route_ahead)
    kind = "replan_kept" if kept else "replan" if ask.replan else "pickup"
    return RoutePlan(ask.taxi, edges=edges, kind=kind, send=not kept,
                     fallback=[(e, pos), dropoff], plan_ms=plan_ms, ride_bound_m=bound,
                     planner_error=error, row=row, plan_cpu_ms=plan_cpu_ms)


def pool_slack(ask: PlanAsk, settings: PlanSettings, graph: RoadGraph) -> dict:
    """``proposed-aware`` with budget-aware attraction: the planner's ``pool_slack_m``, the
    metres rider A may still ride between the junctions O^A (end of the taxi's edge) and D^A
    (start of the drop-off edge) under the cumulative rule (None: the remaining rule, which
    does not depend on what A has ridden)."""
    if not settings.budget_aware:
        return {}
    if settings.detour_rule is DetourRule.REMAINING:
        return {"pool_slack_m": None}
    slack = (settings.alpha * ask.direct_m - ask.ridden_m
             - (float(graph.net.edge_length_m[ask.edge]) - ask.pos_m) - ask.dropoff_pos_m)
    return {"pool_slack_m": slack}
