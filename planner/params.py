"""Planner settings: one frozen, validated dataclass and the Enums it uses.

Units are fixed here once: rates in requests per second, times in seconds, lengths in metres.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum

from planner.errors import InvalidParameterError
from sumo_net.shortest import PathSettings


class Objective(StrEnum):
    """Which edge weights the route maximises the sum of."""

    EXACT = "exact"
    """w = −T̂·log(1 − p_edge) = −log(1 − P_ij): the sum is −log(1 − J), so maximising it
    maximises J exactly (SPEC, "Exact objective")."""
    PAPER = "paper"
    """w = P_ij, the paper's small-probability approximation of the same objective."""


class Competition(StrEnum):
    """How p_node discounts a junction's demand λ_Att for the other taxis near it."""

    PAPER = "paper"
    """The paper's smooth share: λ_Att / n(i), n(i) every taxi within d_m."""
    FCFS = "fcfs"
    """First come, first served: a request goes to a partially occupied taxi only when no
    empty taxi reaches it within T_w, so λ_Att is weighted by the probability of that
    (:meth:`planner.probability.MatchProbabilityModel.free_probability`) and shared among
    the partially occupied taxis near it only."""


class Formulation(StrEnum):
    """Which set of routes the optimum is taken over."""

    SIMPLE_PATH = "simple_path"
    """Simple, connection-valid routes from origin to destination within the budget."""
    PAPER = "paper"
    """The paper's ILP as written — flow balance, in/out degree ≤ 1 per junction, budget — on
    our edge graph (turn restrictions kept), without subtour elimination: the solver may add
    directed cycles detached from the route. ILP backends only; for the benchmark."""


class Backend(StrEnum):
    """Who solves the route problem."""

    AUTO = "auto"
    """The exact branch-and-bound search; if it has not proven optimality after
    ``search_nodes`` nodes, the ILP (Gurobi when it can take the model, else HiGHS), warm-started
    with the search's best route. ``formulation='paper'`` goes to the ILP directly."""
    BNB = "bnb"
    """Exact depth-first branch-and-bound over simple routes (:mod:`planner.search`)."""
    GUROBI = "gurobi"
    """Gurobi ILP with lazy subtour cuts; falls back to HiGHS if gurobipy is missing or its
    licence refuses the model (logged once, not an error)."""
    HIGHS = "highs"
    """HiGHS ILP with a subtour cut loop, warm-started from the previous round's route."""


def _enum(cls: type[StrEnum], value, field: str):
    if isinstance(value, cls):
        return value
    try:
        return cls(value)
    except ValueError:
        allowed = ", ".join(repr(m.value) for m in cls)
        raise InvalidParameterError(f"unknown {field} {value!r}; expected one of {allowed}") from None


@dataclass(frozen=True)
class PlannerParams:
    """Everything the planner can be told; validated on construction (errors name the field).

    zeta, eta            ζ ∈ (0, 1] and η > 0 of p_node = 1 − ζ·exp(−λ_Att / (η·n)).
    alpha                default budget: route length ≤ alpha × the shortest drivable route
                         (≥ 1), when :meth:`RoutePlanner.plan` is given no ``budget_m``.
    wait_s               T_w; the competition radius is d_m = radius_factor × wait_s × speed_mps.
    radius_factor        scales d_m (paper: 1); the matcher's real reach, by travel time on the
                         network, is shorter than T_w·v in a straight line.
    partial_taxi_weight  weight of a partially occupied taxi in n(i) (paper: 0.5).
    min_taxis            floor of n(i) in p_node, so that n(i) = 0 is not a division by zero.
                         0.5 = the planning taxi itself, counted as the partial taxi it is.
    max_node_probability cap of p_node below 1, so that −log(1 − p_edge) stays finite.
    objective            :class:`Objective` (default exact).
    formulation          :class:`Formulation` (default simple_path).
    backend              :class:`Backend` (default auto).
    time_limit_s         wall-clock limit of one plan's solve; at the limit the best simple
                         route found is returned, else the shortest route (status says which).
    search_nodes         how many branch-and-bound nodes the ``auto`` backend explores before
                         it hands over to the ILP. A count, not a time, so that the same plan
                         goes the same way on a loaded machine (a time limit made ``proposed``
                         runs depend on the load); 100,000 nodes ≈ 0.3 s here, and a Shenzhen
                         plan needs at most ~10,000 (``python -m planner.bench``).
    mip_rel_gap          relative optimality gap at which an ILP solve counts as optimal.
    threads              solver threads for the ILP backends.
    detour_price_per_m   μ ≥ 0: the route maximises Σ w − μ × its length (m), so it detours
                         only where the weight gained outweighs μ per metre (0: the paper's
                         objective; large: the shortest route). ``proposed-aware``.
    budget_aware         λ_Att(i) counts only second riders i → j whom the pooling check would
                         accept at i (:meth:`MatchProbabilityModel.attraction_aware`); needs the
                         rider's pooling slack in :meth:`RoutePlanner.plan`. ``proposed-aware``.
    competition          :class:`Competition` (default paper).
    competition_spread_s fcfs only: s ≥ 0 of the probability that an empty taxi with ETA t
                         reaches a junction within T_w, 1 / (1 + exp((t − T_w) / s)) (the
                         ETA's error taken as logistic of scale s; 0: the matcher's hard test).
    hazard_scale         c > 0: the fitted match model (``python -m analysis calibration
                         --fit``) scales every edge's log(1 − P) by c (paper: 1).
    base_hazard          a ≥ 0: a route-independent hazard of the fitted model:
                         J = 1 − exp(−a)·Π(1 − P_ij)^c (paper: 0). Changes J, not the route.
    paths                when the junction distances L_s are an all-pairs matrix and when rows
                         computed on demand (:class:`sumo_net.shortest.PathSettings`).
    """

    zeta: float = 1.0
    eta: float = 0.001
    alpha: float = 1.2
    wait_s: float = 300.0
    radius_factor: float = 1.0
    partial_taxi_weight: float = 0.5
    min_taxis: float = 0.5
    max_node_probability: float = 1.0 - 1e-9
    objective: Objective = Objective.EXACT
    formulation: Formulation = Formulation.SIMPLE_PATH
    backend: Backend = Backend.AUTO
    time_limit_s: float = 2.0
    search_nodes: int = 100_000
    mip_rel_gap: float = 1e-7
    threads: int = 1
    detour_price_per_m: float = 0.0
    budget_aware: bool = False
    competition: Competition = Competition.PAPER
    competition_spread_s: float = 60.0
    hazard_scale: float = 1.0
    base_hazard: float = 0.0
    paths: PathSettings = field(default_factory=PathSettings)

    def __post_init__(self) -> None:
        object.__setattr__(self, "competition",
                           _enum(Competition, self.competition, "competition"))
        object.__setattr__(self, "objective", _enum(Objective, self.objective, "objective"))
        object.__setattr__(self, "formulation",
                           _enum(Formulation, self.formulation, "formulation"))
        object.__setattr__(self, "backend", _enum(Backend, self.backend, "backend"))
        checks = [
            ("zeta", 0.0 < self.zeta <= 1.0, "must be in (0, 1]"),
            ("eta", self.eta > 0.0, "must be > 0"),
            ("alpha", self.alpha >= 1.0, "must be ≥ 1 (the budget is alpha × drivable length)"),
            ("wait_s", self.wait_s >= 0.0, "must be ≥ 0"),
            ("radius_factor", 0.0 < self.radius_factor <= 10.0, "must be in (0, 10]"),
            ("partial_taxi_weight", self.partial_taxi_weight >= 0.0, "must be ≥ 0"),
            ("min_taxis", self.min_taxis > 0.0, "must be > 0"),
            ("max_node_probability", 0.0 < self.max_node_probability < 1.0,
             "must be in (0, 1)"),
            ("time_limit_s", self.time_limit_s > 0.0, "must be > 0"),
            ("search_nodes", self.search_nodes >= 1, "must be ≥ 1"),
            ("mip_rel_gap", 0.0 <= self.mip_rel_gap < 1.0, "must be in [0, 1)"),
            ("threads", isinstance(self.threads, int) and self.threads >= 1,
             "must be an integer ≥ 1"),
            ("detour_price_per_m", 0.0 <= self.detour_price_per_m < float("inf"),
             "must be finite and ≥ 0"),
            ("budget_aware", isinstance(self.budget_aware, bool), "must be true or false"),
            ("competition_spread_s", 0.0 <= self.competition_spread_s < float("inf"),
             "must be finite and ≥ 0"),
            ("hazard_scale", 0.0 < self.hazard_scale < float("inf"), "must be finite and > 0"),
            ("base_hazard", 0.0 <= self.base_hazard < float("inf"), "must be finite and ≥ 0"),
        ]
        for name, ok, why in checks:
            if not ok:  # (NaN fails every comparison, so it lands here too)
                raise InvalidParameterError(f"PlannerParams.{name} = {getattr(self, name)!r} {why}")
        if self.formulation is Formulation.PAPER and self.backend is Backend.BNB:
            raise InvalidParameterError(
                "PlannerParams.formulation = 'paper' needs an ILP backend "
                "('auto', 'gurobi' or 'highs'), not 'bnb'")
