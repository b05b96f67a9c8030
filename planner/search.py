"""Exact depth-first branch-and-bound over the simple routes of a trip graph.

The search extends a route segment by segment from the source, keeping the set of junctions
already entered (a Python int used as a bit set), and cuts a branch when

- it repeats a junction (the route would not be simple);
- its length so far plus the shortest remaining distance to the sink exceeds the budget;
- its weight so far plus an upper bound on what the rest can collect is no better than the
  best route found.

The upper bound is Lagrangian. For a multiplier μ ≥ 0 let V_μ(t) be the largest
Σ (w_u − μ·ℓ_u) over *walks* from segment t to the sink. Every route from t with remaining
length r then collects at most μ·r + V_μ(t), because a simple route is a walk and its length is
at most r. V_μ is finite only when no cycle has weight density Σw/Σℓ above μ; it is computed by
Bellman–Ford for a ladder of multipliers (from just above the densest segment's weight per
metre down, then bisection towards the densest cycle's), and the bound at each segment is the
minimum over the few lines μ·r + V_μ(t) that matter on its range of r. U-turn
arcs are already gone from the trip graph, so the densest cycles go round a block and the bound
is tight enough for the search to prove optimality in milliseconds on typical trips.

Priced arcs (the detour price of ``proposed-aware``, and −length for the shortest route): a
weight per arc, ``arc_weight``, is added to the head segment's weight, so an arc's gain
g_a = w_head + c_a may be negative. The bound needs no sign: for any μ ≥ 0 with V_μ finite and
any simple route P from t to the sink of length ℓ(P) ≤ r,
Σ_P g_a = Σ_P (g_a − μ·ℓ_a) + μ·ℓ(P) ≤ V_μ(t) + μ·r, since P is one of the walks V_μ(t)
maximises over and μ·ℓ(P) ≤ μ·r. When no arc has a positive gain (a price high enough) the
ladder is the single line μ = 0, V_0 the best walk's gain, finite because no cycle can then be
positive. The length cut and the repeat cut do not read weights. So the search stays exact
for Σ w − μ·length; ``tests/test_aware.py`` checks it against brute force.

Optimality is exact up to a relative tolerance of 1e-12 on the objective.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import NegativeCycleError, bellman_ford

from planner.graph import BUDGET_RTOL, TripGraph

#: multipliers tried, as fractions of the densest segment's weight per metre
MULTIPLIER_LADDER = (1.0, 0.5, 0.25, 0.12, 0.06)
#: bisection steps towards the densest cycle's weight per metre once the ladder fails
BISECTION_STEPS = 4
#: a route must beat the best by this relative margin to replace it (float noise)
RELATIVE_TOLERANCE = 1e-12
#: how many search nodes between two looks at the clock
NODES_PER_CLOCK_CHECK = 512


@dataclass(frozen=True)
class SearchOutcome:
    """The best route found (segment sequence, None if none), its weight, whether the search
    finished (then it is optimal), and how many nodes it expanded."""

    segments: tuple[int, ...] | None
    value: float
    proven_optimal: bool
    nodes: int


def lagrangian_tables(g: TripGraph, weight: np.ndarray,
                      arc_weight: np.ndarray | None = None) -> list[tuple[float, np.ndarray]]:
    """[(μ, V_μ)] for the multipliers of the ladder that leave no positive cycle."""
    gain = weight[g.arc_head] + (arc_weight if arc_weight is not None else 0.0)
    values_at = _longest_walk_values(g, gain)
    # every cycle is made of arcs, so none is denser than the densest arc
    density = gain / g.arc_length
    top = float(density.max()) if len(density) else 0.0
    if top <= 0.0:
        return [(0.0, values_at(0.0))]
    tables, previous = [], None
    for frac in MULTIPLIER_LADDER:
        mu = top * frac * (1.0 + 1e-9)
        values = values_at(mu)
        if values is None:
            # μ* (the densest cycle) lies in (mu, previous): close in on it by bisection; the
            # first rung (μ above the densest arc's density) never has a positive cycle
            assert previous is not None
            lo, hi = mu, previous
            for _ in range(BISECTION_STEPS):
                mid = 0.5 * (lo + hi)
                values = values_at(mid)
                if values is None:
                    lo = mid
                else:
                    hi = mid
                    tables.append((mid, values))
            break
        tables.append((mu, values))
        previous = mu
    return sorted(tables, key=lambda x: -x[0])


def _longest_walk_values(g: TripGraph, gain: np.ndarray):
    """μ ↦ V_μ(t) for every segment (−∞ if the sink is unreachable), None if a cycle is
    positive. Bellman–Ford on the reversed graph: from the sink back along the arcs, arc a
    costing μ·ℓ_a − gain_a (ℓ_a: the arc's length, gain_a: the head's weight and the arc's)."""
    n = g.n_segments
    order = np.lexsort((g.arc_tail, g.arc_head))
    indices = g.arc_tail[order]
    indptr = np.searchsorted(g.arc_head[order], np.arange(n + 1))
    length, value = g.arc_length[order], gain[order]

    def values_at(mu: float) -> np.ndarray | None:
        rev = sp.csr_matrix((mu * length - value, indices, indptr), shape=(n, n))
        try:
            return -bellman_ford(rev, directed=True, indices=g.sink)
        except NegativeCycleError:
            return None

    return values_at


def _envelopes(tables, r_lo: np.ndarray, r_hi: np.ndarray) -> list[tuple[tuple[float, float], ...]]:
    """Per segment t, the lines μ·r + V_μ(t) lowest somewhere on a grid of [r_lo, r_hi]."""
    mus = np.array([mu for mu, _ in tables])
    values = np.array([v for _, v in tables])  # (lines, segments)
    grid = r_lo[:, None] + (r_hi - r_lo)[:, None] * np.linspace(0.0, 1.0, 9)[None, :]
    with np.errstate(invalid="ignore"):
        lowest = np.argmin(mus[:, None, None] * grid[None] + values[:, :, None], axis=0)
    return [tuple((float(mus[k]), float(values[k, t])) for k in sorted(set(row.tolist())))
            for t, row in enumerate(lowest)]


def search(g: TripGraph, weight: np.ndarray, time_limit_s: float,
           arc_weight: np.ndarray | None = None, node_limit: int | None = None) -> SearchOutcome:
    """The maximum-weight simple route of ``g`` within its budget (segment weights given, and
    optionally a weight per arc on top, e.g. −arc_length for the shortest route). The search
    stops unproven after ``node_limit`` nodes (deterministic) or ``time_limit_s`` (a safety
    net, which makes the outcome depend on the machine's speed)."""
    deadline = time.perf_counter() + time_limit_s
    n = g.n_segments
    budget = g.budget_m * (1 + BUDGET_RTOL)
    sink = g.sink
    if g.source == sink:
        return SearchOutcome((g.source,), float(weight[g.source]), True, 1)
    tables = lagrangian_tables(g, weight, arc_weight)
    gain = weight[g.arc_head] + (arc_weight if arc_weight is not None else 0.0)
    to_sink = g.to_sink_m.tolist()
    bit = {j: k for k, j in enumerate(np.unique(np.concatenate(g.seg_junctions)).tolist())}
    mask = [sum(1 << bit[j] for j in set(js.tolist())) for js in g.seg_junctions]
    most_left = budget - g.from_source_m  # the most budget left after segment t
    lines = _envelopes(tables, g.to_sink_m, np.maximum(g.to_sink_m, most_left))
    mu_order, v_order = tables[-1]
    # children as tuples of everything the inner loop needs: (segment, arc length, to sink,
    # arc gain, junction mask, bound lines), best-looking first
    kids: list[list[tuple]] = [[] for _ in range(n)]
    for t, h, la, wa in zip(g.arc_tail.tolist(), g.arc_head.tolist(), g.arc_length.tolist(),
                            gain.tolist(), strict=True):
        kids[t].append((h, la, to_sink[h], wa, mask[h], lines[h]))
    for s in range(n):
        kids[s].sort(key=lambda c: -(c[3] - mu_order * c[1] + v_order[c[0]]))

    best_value, best_path = -np.inf, None
    threshold = -np.inf  # a branch must beat this to be explored
    path = [g.source]
    stack = [(kids[g.source], 0, float(g.seg_length[g.source]), float(weight[g.source]),
              mask[g.source])]
    nodes = 0
    finished = True
    while stack:
        children, i, used, value, visited = stack[-1]
        if i == len(children):
            stack.pop()
            path.pop()
            continue
        stack[-1] = (children, i + 1, used, value, visited)
        t, lt, bt, wt, mt, lt_lines = children[i]
        if mt & visited:
            continue
        new_used = used + lt
        remaining = budget - new_used
        if bt > remaining:
            continue
        new_value = value + wt
        if t == sink:
            if new_value > threshold:
                best_value, best_path = new_value, (*path, t)
                threshold = best_value + RELATIVE_TOLERANCE * abs(best_value)
            continue
        bound = np.inf
        for mu, v in lt_lines:
            line = mu * remaining + v
            if line < bound:
                bound = line
        if new_value + bound <= threshold:
            continue
        nodes += 1
        if nodes == node_limit:
            finished = False
            break
        if nodes % NODES_PER_CLOCK_CHECK == 0 and time.perf_counter() > deadline:
            finished = False
            break
        path.append(t)
        stack.append((kids[t], 0, new_used, new_value, visited | mt))
    return SearchOutcome(best_path, float(best_value), finished, nodes)
