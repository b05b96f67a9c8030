"""En-route route planning for partially occupied taxis (Zhu, Ferrari-Trecate, Geroliminis).

Plain data in, plain data out; no SUMO import anywhere in this package.

- :mod:`planner.probability` — the match-probability model (λ_Att, n(i), p_node, P_ij).
- :mod:`planner.graph` — edge graph, trip ellipse, forced-chain contraction, route checks.
- :mod:`planner.search` — exact branch-and-bound over simple routes (the default solver).
- :mod:`planner.ilp` with :mod:`planner._gurobi`, :mod:`planner._highs` — the ILP backends.
- :mod:`planner.planner` — :class:`RoutePlanner`, :class:`Plan`, :class:`PlanStatus`.
- :mod:`planner.bench` — ``python -m planner.bench`` on the Shenzhen network.
"""

from planner.errors import InvalidInputError, InvalidParameterError, NoRouteError, PlannerError
from planner.params import Backend, Competition, Formulation, Objective, PlannerParams
from planner.planner import ModelSize, Plan, PlanStatus, PlanTimings, RoutePlanner
from planner.probability import FleetSnapshot

__all__ = [
    "Backend",
    "Competition",
    "FleetSnapshot",
    "Formulation",
    "InvalidInputError",
    "InvalidParameterError",
    "ModelSize",
    "NoRouteError",
    "Objective",
    "Plan",
    "PlanStatus",
    "PlanTimings",
    "PlannerError",
    "PlannerParams",
    "RoutePlanner",
]
