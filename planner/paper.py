"""The paper's ILP literally, on the junction graph — for the benchmark's comparison only.

Variables x_ij for the network's edges inside the junction-distance ellipse
L_s(O,i) + ω_ij + L_s(j,D) ≤ α·L_s(O,D); flow balance (out − in = 1 at O^A, −1 at D^A, 0
elsewhere), in-degree ≤ 1 and out-degree ≤ 1 at every junction, Σ ω·x ≤ α·L_s(O,D), objective
max Σ P_ij·x_ij. Turn restrictions are ignored and nothing eliminates subtours, as in the paper;
:func:`detached_cycles` counts what the solver adds besides the O → D path.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from planner.errors import InvalidParameterError
from planner.ilp import BackendMissing, LicenceRefused, PathModel
from planner.params import Formulation
from planner.planner import RoutePlanner
from planner.probability import edge_log_no_match


@dataclass(frozen=True)
class PaperSolution:
    """Edges chosen by the paper's ILP, and how many detached cycles they hold."""

    edges: tuple[int, ...]
    cycles: int
    optimal: bool
    backend: str


def solve_paper_ilp(planner: RoutePlanner, origin_edge: int, dest_edge: int, rates, fleet,
                    edge_time_s, speed_mps: float) -> PaperSolution | None:
    """The paper's ILP for the trip O^A = to[origin], D^A = from[dest]; None if O^A = D^A.

    ``planner`` must have ``formulation='paper'`` (no subtour elimination)."""
    if planner.params.formulation is not Formulation.PAPER:
        raise InvalidParameterError("solve_paper_ilp needs a planner with formulation='paper'")
    net, dist = planner.net, planner.model.distance
    o, d = int(net.edge_to[origin_edge]), int(net.edge_from[dest_edge])
    if o == d:
        return None
    budget = planner.params.alpha * dist[o, d]
    u, v, length = net.edge_from, net.edge_to, net.edge_length_m
    edges = np.flatnonzero(dist[o, u] + length + dist[v, d] <= budget * (1 + 1e-9))
    junctions = np.unique(np.concatenate([u[edges], v[edges]]))
    nodes = planner.model.node_probabilities(o, d, planner.model.check_rates(rates), fleet,
                                             junctions, speed_mps)
    p = np.zeros(net.n_junctions)
    p[junctions] = nodes.probability
    weight = -np.expm1(edge_log_no_match(p[u[edges]], p[v[edges]],
                                         np.asarray(edge_time_s, float)[edges]))
    local = np.full(net.n_junctions, -1)
    local[junctions] = np.arange(len(junctions))
    n, cols = len(junctions), np.arange(len(edges))
    out_m = sp.csr_matrix((np.ones(len(edges)), (local[u[edges]], cols)), shape=(n, len(edges)))
    in_m = sp.csr_matrix((np.ones(len(edges)), (local[v[edges]], cols)), shape=(n, len(edges)))
    rhs = np.zeros(n)
    rhs[local[o]], rhs[local[d]] = 1.0, -1.0
    A = sp.vstack([out_m - in_m, out_m, in_m, sp.csr_matrix(length[edges][None, :])], "csr")
    lo = np.concatenate([rhs, np.full(2 * n + 1, -np.inf)])
    hi = np.concatenate([rhs, np.ones(2 * n), [budget * (1 + 1e-9)]])
    model = PathModel(None, weight, 0.0, A, lo, hi, ())
    outcome, used = None, ""
    for name in ("gurobi", "highs"):
        try:
            outcome = planner._run_ilp(name, model, planner.params.time_limit_s, None)
            used = name
            break
        except (LicenceRefused, BackendMissing):
            continue
    if outcome is None or outcome.arcs is None:
        return None
    chosen = edges[outcome.arcs]
    return PaperSolution(tuple(int(e) for e in chosen), detached_cycles(net, chosen, o, d),
                         outcome.proven_optimal, used)


def detached_cycles(net, chosen: np.ndarray, origin_junction: int, dest_junction: int) -> int:
    """Cycles among ``chosen`` edges once the path from O^A to D^A is taken out."""
    nxt = {int(net.edge_from[e]): int(net.edge_to[e]) for e in chosen}
    on_path, j = {origin_junction}, origin_junction
    while j != dest_junction and j in nxt:
        j = nxt[j]
        on_path.add(j)
    rest = {j for j in nxt if j not in on_path}
    cycles = 0
    while rest:
        j = rest.pop()
        cycles += 1
        while nxt.get(j) in rest:
            j = nxt[j]
            rest.discard(j)
    return cycles
