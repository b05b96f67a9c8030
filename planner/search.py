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

A second bound, for trips the first does not settle within ``BUDGET_TABLE_AFTER_NODES``
nodes (big grids, where a walk can circle a dense block and μ·r + V_μ is loose): the best
walk to the sink *within the remaining budget*, relaxing only simplicity. With
δ_a = ℓ_a + L(head) − L(tail) ≥ 0 the length arc a takes out of the slack (L: ``to_sink_m``),
a route entered at t with e metres of slack left has Σ_P δ_a ≤ e, hence
Σ_P ⌊δ_a/Δ⌋ ≤ ⌊e/Δ⌋: the table U(t, j), the best walk gain from t with Σ ⌊δ_a/Δ⌋ ≤ j
(bins of Δ = ``BUDGET_TABLE_BIN_M`` metres), bounds every route of the search from t. Arcs
with ⌊δ/Δ⌋ = 0 stay in their bin; they form no cycle (else the table is skipped), so one pass
per bin over the segments in their topological order fills it. The search takes the smaller
bound; it only prunes more, so it returns the same route.

A third, for the same trips: the budget table with **junction prices**, a Lagrangian
relaxation of "each junction at most once" (the simplicity the walks of U ignore). For prices
π_v ≥ 0, let U_π(j, t) be the best Σ (g_a − π(head_a)) over the same walks (π(s): the sum of
π over the junctions of segment s). The rest of a simple route from t enters each junction
not yet visited at most once, so it collects at most U_π(j, t) + Σ_{v not visited} π_v. The
prices come from ``PRICE_STEPS`` projected subgradient steps on the root's bound (Polyak's
step towards the best route found so far; a junction the relaxed walk enters twice gets
dearer, one it never enters cheaper; on bins ``PRICE_BIN_FACTOR`` times as wide, which is
cheaper, as any prices give a valid bound); the prices of the lowest root bound fill a table
of the search's own bins, kept beside the unpriced one, and the search prunes with the
smaller of the two. On the 50,000-edge grid it proves most of the trips the unpriced bounds
leave (``docs/design.md``).

Optimality is exact up to a relative tolerance of 1e-12 on the objective.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from numba import njit

from planner.graph import BUDGET_RTOL, TripGraph

#: multipliers tried, as fractions of the densest segment's weight per metre
MULTIPLIER_LADDER = (1.0, 0.5, 0.25, 0.12, 0.06)
#: bisection steps towards the densest cycle's weight per metre once the ladder fails
BISECTION_STEPS = 4
#: a route must beat the best by this relative margin to replace it (float noise)
RELATIVE_TOLERANCE = 1e-12
#: how many search nodes between two looks at the clock
NODES_PER_CLOCK_CHECK = 512
#: the search computes the budget table (module docstring) once it has expanded this many nodes
BUDGET_TABLE_AFTER_NODES = 20_480
#: the budget table's bin, metres of slack, and the most entries it may have (bins × segments;
#: a bigger trip gets wider bins)
BUDGET_TABLE_BIN_M = 25.0
BUDGET_TABLE_MAX_ENTRIES = 4_000_000  # 32 MB
#: projected subgradient steps on the junction prices of the budget table (module docstring)
PRICE_STEPS = 10
#: the steps fill tables of bins this many times as wide (cheaper; any prices give a valid
#: bound), then one table of the search's own bins is filled with the prices found
PRICE_BIN_FACTOR = 3.0
#: the priced bound is widened by this share of its magnitude: the float error of sums along
#: walks of up to a million arcs is below 1e-10 of it
_PRICE_RTOL = 1e-9
#: metres added to a slack before binning it: float error of the lengths summed along a route
_SLACK_MARGIN_M = 1e-3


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
    rows = g.arc_head[order]
    length, value = g.arc_length[order], gain[order]

    def values_at(mu: float) -> np.ndarray | None:
        dist = np.empty(n)
        if not bellman_ford(indptr, indices, rows, mu * length - value, g.sink, dist):
            return None
        return -dist

    return values_at


#: scipy's Bellman–Ford reports a negative cycle when an arc still has d + w + 1e-15 < d'
_BF_EPS = 1e-15
_UNIT_ROUNDOFF = 2.0 ** -53


@njit(cache=True)
def bellman_ford(indptr, indices, rows, weight, source, dist) -> bool:
    """Shortest distances from ``source`` over a CSR graph (arc k: ``rows[k]`` →
    ``indices[k]``, ``weight[k]``) into ``dist``; False if scipy's ``bellman_ford`` would raise
    NegativeCycleError. The same floating-point numbers as scipy's, bit for bit.

    scipy relaxes every arc, node by node in index order, N − 1 times, then looks for an arc
    with d + w + 1e-15 < d'. This makes the same updates in the same order but skips a node
    whose distance has not changed since it was last scanned (its arcs can update nothing:
    distances only fall) and stops after a pass without updates (scipy's later passes and its
    check would change and find nothing). It also stops once the predecessors close a cycle
    so negative that scipy's check must find an arc of it, whatever distances up to the
    bound M it ends with (:func:`_surely_negative_cycle`; below 10⁵ nodes, where M holds)."""
    n = len(indptr) - 1
    dist[:] = np.inf
    dist[source] = 0.0
    changed = np.zeros(n, np.bool_)
    changed[source] = True
    pred = np.full(n, -1, np.int64)  # the arc that last lowered each distance
    seen = np.zeros(n, np.int64)
    w_max = 0.0
    for k in range(len(weight)):
        w_max = max(w_max, abs(weight[k]))
    # after p passes a distance is the float sum along a walk of ≤ p·N arcs, so |d| ≤ M
    # (rounding adds at most a factor (1 + u)^(N²) < 1 + 10⁻³)
    bound = (float(n) * n + n) * w_max * (1.0 + 1e-3)
    for _ in range(n - 1):
        updated = False
        for j in range(n):
            if not changed[j]:
                continue
            changed[j] = False
            d1 = dist[j]
            for k in range(indptr[j], indptr[j + 1]):
                i = indices[k]
                if d1 + weight[k] < dist[i]:
                    dist[i] = d1 + weight[k]
                    pred[i] = k
                    changed[i] = True
                    updated = True
        if not updated:
            return True
        if n < 100_000 and _surely_negative_cycle(rows, weight, pred, seen, bound, w_max):
            return False
    for j in range(n):
        d1 = dist[j]
        for k in range(indptr[j], indptr[j + 1]):
            if d1 + weight[k] + _BF_EPS < dist[indices[k]]:
                return False
    return True


@njit(cache=True)
def _surely_negative_cycle(rows, weight, pred, seen, bound, w_max) -> bool:
    """Whether the predecessor arcs close a cycle of weight c < −k·(ε + 3u·(M + W + ε)) (k
    arcs, ε = 1e-15, u the unit roundoff, W the largest |w|, M the bound on |d|). Were no arc
    of it to pass scipy's check, d_(i+1) ≤ fl(fl(d_i + w_i) + ε) ≤ d_i + w_i + ε + 2.0001u·(M + W
    + ε) round the cycle, and summing, 0 ≤ c + k·(ε + 2.0001u·(M + W + ε)). c is summed in
    floats, off by at most 2ku·Σ|w_i|."""
    n = len(pred)
    seen[:] = -1
    for start in range(n):
        v = start
        while v != -1 and seen[v] == -1:
            seen[v] = start
            v = rows[pred[v]] if pred[v] >= 0 else -1
        if v == -1 or seen[v] != start:
            continue
        total, size, k_arcs = 0.0, 0.0, 0
        u = v
        while True:
            k = pred[u]
            total += weight[k]
            size += abs(weight[k])
            k_arcs += 1
            u = rows[k]
            if u == v:
                break
        slack = k_arcs * (_BF_EPS + 3.0 * _UNIT_ROUNDOFF * (bound + w_max + _BF_EPS))
        if total + 2.0 * k_arcs * _UNIT_ROUNDOFF * size < -slack:
            return True
    return False


def _envelopes(tables, r_lo: np.ndarray, r_hi: np.ndarray):
    """Per segment t, the lines μ·r + V_μ(t) lowest somewhere on a grid of [r_lo, r_hi], by
    increasing table index: (start of each segment's lines, their μ, their V_μ(t))."""
    mus = np.array([mu for mu, _ in tables])
    values = np.array([v for _, v in tables])  # (lines, segments)
    grid = r_lo[:, None] + (r_hi - r_lo)[:, None] * np.linspace(0.0, 1.0, 9)[None, :]
    with np.errstate(invalid="ignore"):
        lowest = np.argmin(mus[:, None, None] * grid[None] + values[:, :, None], axis=0)
    n = len(r_lo)
    used = np.zeros((n, len(mus)), dtype=bool)
    used[np.arange(n)[:, None], lowest] = True
    seg, k = np.nonzero(used)
    return np.searchsorted(seg, np.arange(n + 1)), mus[k], values[k, seg]


def search(g: TripGraph, weight: np.ndarray, time_limit_s: float,
           arc_weight: np.ndarray | None = None, node_limit: int | None = None,
           table_after_nodes: int = BUDGET_TABLE_AFTER_NODES) -> SearchOutcome:
    """The maximum-weight simple route of ``g`` within its budget (segment weights given, and
    optionally a weight per arc on top, e.g. −arc_length for the shortest route). The search
    stops unproven after ``node_limit`` nodes (deterministic) or ``time_limit_s`` (a safety
    net, which makes the outcome depend on the machine's speed); it adds the budget table to
    its bounds after ``table_after_nodes`` nodes (rounded up to a clock check)."""
    deadline = time.perf_counter() + time_limit_s
    n = g.n_segments
    budget = g.budget_m * (1 + BUDGET_RTOL)
    if g.source == g.sink:
        return SearchOutcome((g.source,), float(weight[g.source]), True, 1)
    tables = lagrangian_tables(g, weight, arc_weight)
    gain = weight[g.arc_head] + (arc_weight if arc_weight is not None else 0.0)
    most_left = budget - g.from_source_m  # the most budget left after segment t
    line_ptr, line_mu, line_v = _envelopes(tables, g.to_sink_m,
                                           np.maximum(g.to_sink_m, most_left))
    # each segment's children, best-looking first (stable, among equals in arc order)
    mu_order, v_order = tables[-1]
    order = np.lexsort((-(gain - mu_order * g.arc_length + v_order[g.arc_head]), g.arc_tail))
    kid = g.arc_head[order]
    kid_ptr = np.searchsorted(g.arc_tail[order], np.arange(n + 1))
    # the junctions of each segment, numbered 0, 1, … over the trip
    jun_ptr, jun = g.jun_ptr, np.unique(g.jun, return_inverse=True)[1].astype(np.int64)

    path, child = np.zeros(n + 1, np.int64), np.zeros(n + 1, np.int64)
    used, value = np.zeros(n + 1), np.zeros(n + 1)
    path[0], child[0] = g.source, kid_ptr[g.source]
    used[0], value[0] = g.seg_length[g.source], weight[g.source]
    visited = np.zeros(int(jun.max(initial=-1)) + 1, dtype=bool)
    visited[jun[jun_ptr[g.source]:jun_ptr[g.source + 1]]] = True
    best = np.zeros(n + 1, np.int64)
    counts = np.zeros(3, np.int64)  # depth, nodes, length of the best route
    best_value = np.array([-np.inf, -np.inf])  # its value, and what a route must beat
    kid_length, kid_to_sink, kid_gain = g.arc_length[order], g.to_sink_m[kid], gain[order]
    # the budget table, its bin (0: not made yet, −1: none, arcs of less than a bin's slack
    # close a cycle) and the margin its slacks take
    table, bin_m, margin = np.zeros((0, 0)), 0.0, 0.0
    # the priced table (none yet), each segment's price, all prices, the prices of the route's
    # junctions by depth, and the priced bound's widening
    priced, price, price_all, pricing = np.zeros((0, 0)), np.zeros(n), 0.0, True
    price_used, price_margin = np.zeros(n + 1), 0.0
    while True:
        if bin_m == 0.0 and counts[1] >= table_after_nodes:
            table, bin_m, margin = budget_table(g, gain, budget)
            bin_m = bin_m if table.size else -1.0
        if bin_m > 0.0 and pricing and np.isfinite(best_value[0]):
            # the prices step towards a route found: made at the first clock check after one
            pricing = False
            priced, price, price_all = priced_budget_table(g, weight, gain, budget,
                                                           float(best_value[0]))
            if price_all == 0.0:  # no price set: the same table as the unpriced one
                priced = np.zeros((0, 0))
            if priced.size:
                finite = priced[np.isfinite(priced)]
                price_margin = _PRICE_RTOL * (1.0 + price_all + float(
                    np.abs(finite).max(initial=0.0)))
                price_used[:counts[0] + 1] = np.cumsum(price[path[:counts[0] + 1]])
        status = _dfs(kid_ptr, kid, kid_length, kid_to_sink, kid_gain, jun_ptr, jun, line_ptr,
                      line_mu, line_v, table, bin_m, margin, g.sink, budget,
                      -1 if node_limit is None else node_limit, path, child, used, value,
                      visited, best, counts, best_value, priced, price, price_all, price_used,
                      price_margin)
        if status != _CLOCK_CHECK or time.perf_counter() > deadline:
            break
    route = tuple(best[:counts[2]].tolist()) if counts[2] else None
    return SearchOutcome(route, float(best_value[0]), status == _DONE, int(counts[1]))


#: how :func:`_dfs` returned: the search is over, it hit the node limit, or it expanded
#: another ``NODES_PER_CLOCK_CHECK`` nodes and the caller should look at the clock
_DONE, _NODE_LIMIT, _CLOCK_CHECK = 0, 1, 2


@njit(cache=True)
def _dfs(kid_ptr, kid, kid_length, kid_to_sink, kid_gain, jun_ptr, jun, line_ptr, line_mu,
         line_v, table, bin_m, margin, sink, budget, node_limit, path, child, used, value, visited,
         best, counts, best_value, priced, price, price_all, price_used, price_margin) -> int:
    """The depth-first search of :func:`search`, resumed from and saved into its state:
    per depth the segment, its next child, length and weight so far; the junctions on the
    route; the best route. Children of segment s are ``kid_ptr[s]:kid_ptr[s + 1]``. The budget
    table ``table[j, t]`` (bins of ``bin_m`` metres, slacks widened by ``margin``) bounds too
    when ``bin_m > 0``, and the priced table when it has rows: ``priced[j, t]`` plus the prices
    of the junctions not yet visited (``price_all`` less ``price_used`` by depth and t's own
    ``price``), widened by ``price_margin``."""
    depth, nodes, best_len = counts[0], counts[1], counts[2]
    found, threshold = best_value[0], best_value[1]
    status = _DONE
    while depth >= 0:
        s, c = path[depth], child[depth]
        if c == kid_ptr[s + 1]:  # all children tried: back up
            visited[jun[jun_ptr[s]:jun_ptr[s + 1]]] = False
            depth -= 1
            continue
        child[depth] = c + 1
        t = kid[c]
        if visited[jun[jun_ptr[t]:jun_ptr[t + 1]]].any():
            continue
        new_used = used[depth] + kid_length[c]
        remaining = budget - new_used
        if kid_to_sink[c] > remaining:
            continue
        new_value = value[depth] + kid_gain[c]
        if t == sink:
            if new_value > threshold:
                found = new_value
                best[:depth + 1] = path[:depth + 1]
                best[depth + 1] = t
                best_len = depth + 2
                threshold = found + RELATIVE_TOLERANCE * abs(found)
            continue
        bound = np.inf
        for q in range(line_ptr[t], line_ptr[t + 1]):
            line = line_mu[q] * remaining + line_v[q]
            if line < bound:
                bound = line
        if new_value + bound <= threshold:
            continue
        if bin_m > 0.0:
            j = min(int((remaining - kid_to_sink[c] + margin) / bin_m),
                    table.shape[0] - 1)
            if new_value + table[j, t] <= threshold:
                continue
            if priced.shape[0] and new_value + priced[j, t] + (
                    price_all - price_used[depth] - price[t]) + price_margin <= threshold:
                continue
        nodes += 1
        if nodes == node_limit:
            status = _NODE_LIMIT
            break
        depth += 1
        path[depth], child[depth] = t, kid_ptr[t]
        used[depth], value[depth] = new_used, new_value
        price_used[depth] = price_used[depth - 1] + price[t]
        visited[jun[jun_ptr[t]:jun_ptr[t + 1]]] = True
        if nodes % NODES_PER_CLOCK_CHECK == 0:
            status = _CLOCK_CHECK
            break
    counts[0], counts[1], counts[2] = depth, nodes, best_len
    best_value[0], best_value[1] = found, threshold
    return status


@dataclass(frozen=True)
class _TableInputs:
    """What a budget table is filled from: the segments children first, the arcs by tail
    (``ptr``, their heads, binned slacks and gains), the bin and margin (m), the bins."""

    order: np.ndarray
    ptr: np.ndarray
    head: np.ndarray
    bins: np.ndarray
    gain: np.ndarray
    bin_m: float
    margin: float
    n_bins: int


def _table_inputs(g: TripGraph, gain: np.ndarray, budget: float,
                  bin_factor: float = 1.0) -> _TableInputs:
    """The inputs of :func:`budget_table` (with bins ``bin_factor`` times as wide); ``order``
    is empty where arcs of less than a bin's slack close a cycle (no table then)."""
    n = g.n_segments
    slack_used = g.arc_length + g.to_sink_m[g.arc_head] - g.to_sink_m[g.arc_tail]
    # δ ≥ 0 up to float error; a negative δ taken as 0 costs a route at most its |δ|
    margin = _SLACK_MARGIN_M - n * min(float(slack_used.min(initial=0.0)), 0.0)
    slack = budget - g.seg_length[g.source] - g.to_sink_m[g.source] + margin
    bin_m = max(BUDGET_TABLE_BIN_M, slack * n / BUDGET_TABLE_MAX_ENTRIES) * bin_factor
    bins = np.floor(np.maximum(slack_used, 0.0) / bin_m).astype(np.int64)
    n_bins = int(max(slack, 0.0) / bin_m) + 1
    order, placed = _children_first(n, g.arc_tail, g.arc_head, bins == 0)
    if placed < n:
        order = order[:0]
    by_tail = np.argsort(g.arc_tail, kind="stable")
    ptr = np.searchsorted(g.arc_tail[by_tail], np.arange(n + 1))
    return _TableInputs(order, ptr, g.arc_head[by_tail], bins[by_tail], gain[by_tail], bin_m,
                        margin, n_bins)


def budget_table(g: TripGraph, gain: np.ndarray,
                 budget: float) -> tuple[np.ndarray, float, float]:
    """U[j, t], the best gain of a walk from segment t to the sink (ending there) whose arcs'
    binned slack ⌊δ_a/Δ⌋ sums to at most j; the bin Δ and the margin m, in metres: a route
    entered at t with e metres of slack is bounded by U[⌊(e + m)/Δ⌋, t] (module docstring). An
    empty table if arcs of less than a bin's slack close a cycle. ``gain``: per arc, the head's
    weight and the arc's own."""
    x = _table_inputs(g, gain, budget)
    if not len(x.order):
        return np.zeros((0, 0)), x.bin_m, x.margin
    return (_fill_budget_table(x.order, x.ptr, x.head, x.bins, x.gain, np.zeros(g.n_segments),
                               g.sink, g.n_segments, x.n_bins), x.bin_m, x.margin)


def priced_budget_table(g: TripGraph, weight: np.ndarray, gain: np.ndarray, budget: float,
                        lower: float,
                        steps: int | None = None) -> tuple[np.ndarray, np.ndarray, float]:
    """The budget table with junction prices (module docstring): U_π[j, t], the price of
    entering each segment (the π of its junctions) and Σ π, for the prices of the lowest
    bound at the source found in ``steps`` subgradient steps towards ``lower`` (the value of
    a route found; the steps on bins ``PRICE_BIN_FACTOR`` times as wide where those leave no
    cycle in a bin, the table returned on the bins of :func:`budget_table`, which must have a
    table; ``steps`` defaults to ``PRICE_STEPS``)."""
    steps = PRICE_STEPS if steps is None else steps
    x = _table_inputs(g, gain, budget)
    assert len(x.order), "no budget table for this trip"
    fine = x
    if PRICE_BIN_FACTOR > 1.0:
        coarse = _table_inputs(g, gain, budget, PRICE_BIN_FACTOR)
        x = coarse if len(coarse.order) else x
    n = g.n_segments
    jun = np.unique(g.jun, return_inverse=True)[1].astype(np.int64)
    seg_of = np.repeat(np.arange(n), np.diff(g.jun_ptr))  # the segment of each jun entry
    at_source = jun[g.jun_ptr[g.source]:g.jun_ptr[g.source + 1]]
    pi = np.zeros(int(jun.max(initial=-1)) + 1)
    best: tuple[float, np.ndarray, np.ndarray, float] = (np.inf, np.zeros((0, 0)), np.zeros(n),
                                                         0.0)
    step = 1.0
    for _ in range(steps):
        price = np.bincount(seg_of, weights=pi[jun], minlength=n)
        table = _fill_budget_table(x.order, x.ptr, x.head, x.bins, x.gain, price, g.sink, n,
                                   x.n_bins)
        bound = float(weight[g.source] + table[-1, g.source] + pi.sum() - price[g.source])
        if bound < best[0]:
            best = (bound, table, price, float(pi.sum()))
        else:
            step *= 0.5
        entered = _walk_visits(table, x.ptr, x.head, x.bins, x.gain, price, g.source,
                               x.n_bins - 1, g.sink, n)
        visits = np.bincount(jun, weights=entered[seg_of], minlength=len(pi))
        slope = 1.0 - visits  # ∂ bound / ∂ π_v; the source's junctions are not in the rest
        slope[at_source] = -visits[at_source]
        slope[(pi <= 0.0) & (slope > 0.0)] = 0.0  # projected: π stays ≥ 0
        norm = float(slope @ slope)
        if norm == 0.0 or not np.isfinite(bound) or bound <= lower:
            break
        pi = np.maximum(pi - step * (bound - lower) / norm * slope, 0.0)
    if x is not fine and best[1].size:
        table = _fill_budget_table(fine.order, fine.ptr, fine.head, fine.bins, fine.gain,
                                   best[2], g.sink, n, fine.n_bins)
        return table, best[2], best[3]
    return best[1], best[2], best[3]


@njit(cache=True)
def _fill_budget_table(order, ptr, head, bins, gain, price, sink, n, n_bins):
    table = np.full((n_bins, n), -np.inf)
    for j in range(n_bins):
        table[j, sink] = 0.0
        for t in order:
            if t == sink:
                continue
            top = -np.inf
            for k in range(ptr[t], ptr[t + 1]):
                if bins[k] <= j:
                    v = (gain[k] - price[head[k]]) + table[j - bins[k], head[k]]
                    if v > top:
                        top = v
            table[j, t] = top
    return table


@njit(cache=True)
def _walk_visits(table, ptr, head, bins, gain, price, source, j, sink, n):
    """How often a best walk of ``table`` from ``source`` with ``j`` bins enters each
    segment (the first arc that attains each step's value; none if the sink is out of reach)."""
    visits = np.zeros(n)
    t = source
    if not np.isfinite(table[j, t]):
        return visits
    while t != sink:
        nxt = -1
        for k in range(ptr[t], ptr[t + 1]):
            if bins[k] <= j and (gain[k] - price[head[k]]) + table[j - bins[k], head[k]] \
                    == table[j, t]:
                nxt, j = head[k], j - bins[k]
                break
        if nxt < 0:
            break
        visits[nxt] += 1.0
        t = nxt
    return visits


@njit(cache=True)
def _children_first(n, tail, head, keep):
    """A topological order of the arcs ``keep``, each head before its tail, and how many
    segments it places (fewer than n: the arcs close a cycle)."""
    waiting = np.zeros(n, np.int64)  # kept arcs out of each segment not yet placed
    into_ptr = np.zeros(n + 1, np.int64)
    for a in range(len(tail)):
        if keep[a]:
            waiting[tail[a]] += 1
            into_ptr[head[a] + 1] += 1
    into_ptr = np.cumsum(into_ptr)
    fill = into_ptr[:-1].copy()
    into = np.empty(into_ptr[-1], np.int64)  # the tails of the kept arcs into each segment
    for a in range(len(tail)):
        if keep[a]:
            into[fill[head[a]]] = tail[a]
            fill[head[a]] += 1
    stack = np.empty(n, np.int64)
    top = 0
    for v in range(n):
        if waiting[v] == 0:
            stack[top] = v
            top += 1
    order = np.empty(n, np.int64)
    placed = 0
    while top > 0:
        top -= 1
        v = stack[top]
        order[placed] = v
        placed += 1
        for q in range(into_ptr[v], into_ptr[v + 1]):
            u = into[q]
            waiting[u] -= 1
            if waiting[u] == 0:
                stack[top] = u
                top += 1
    return order, placed
