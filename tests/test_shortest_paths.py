"""The planner's shortest-path kernels against scipy's: Bellman–Ford (the same bits, and a
negative cycle exactly when scipy reports one), Dijkstra (the same bits), and the shortest
walk scipy's Dijkstra predecessors give (the same walk, or none where its heap decides), on
random graphs with negative arcs and cycles, zero and nearly zero cycles, closed arcs, ties."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.sparse.csgraph import NegativeCycleError, dijkstra
from scipy.sparse.csgraph import bellman_ford as scipy_bellman_ford

from planner.search import bellman_ford
from sumo_net.shortest import settled_first_walk, shortest_distances, tree, walk


def random_arcs(rng: np.random.Generator):
    """A CSR graph's (indptr, columns, rows) on 1–40 nodes, no self-loops, columns ascending."""
    n = int(rng.integers(1, 40))
    dense = rng.random((n, n)) < rng.uniform(0.03, 0.3)
    np.fill_diagonal(dense, False)
    rows, cols = np.nonzero(dense)
    return np.searchsorted(rows, np.arange(n + 1)), cols.astype(np.int64), rows.astype(np.int64)


def signed_weights(rng: np.random.Generator, m: int) -> np.ndarray:
    kind = rng.integers(4)
    if kind == 0:  # costs μ·ℓ − w as the search makes them: cycles of either sign
        return rng.uniform(0.2, 1.0) * rng.uniform(10, 200, m) - rng.exponential(50.0, m)
    if kind == 1:  # small integers: zero cycles and ties
        return rng.integers(-2, 4, m).astype(float)
    if kind == 2:  # mostly nonnegative, a few negative arcs
        return rng.exponential(1.0, m) - (rng.random(m) < 0.1) * 2.0
    return rng.choice([0.1, 0.2, -0.3, 0.3, -1e-16, 1e-16, 0.0], m)  # cycles within rounding of 0


def scipy_matrix(indptr, indices, weight) -> sp.csr_matrix:
    n = len(indptr) - 1
    return sp.csr_matrix((weight, indices, indptr), shape=(n, n))


def same_bits(a: np.ndarray, b: np.ndarray) -> bool:
    return np.array_equal(a.view(np.int64), b.view(np.int64))


@pytest.mark.parametrize("seed", range(4))
def test_bellman_ford_gives_scipys_bits_and_negative_cycles(seed):
    rng = np.random.default_rng(seed)
    negative = finite = 0
    for _ in range(500):
        indptr, indices, rows = random_arcs(rng)
        weight = signed_weights(rng, len(indices))
        source = int(rng.integers(len(indptr) - 1))
        try:
            want = scipy_bellman_ford(scipy_matrix(indptr, indices, weight), indices=source)
        except NegativeCycleError:
            want = None
        dist = np.empty(len(indptr) - 1)
        ok = bellman_ford(indptr, indices, rows, weight, source, dist)
        assert ok == (want is not None)
        if ok:
            assert same_bits(dist, want)
            finite += 1
        else:
            negative += 1
    assert negative > 50 and finite > 50  # both outcomes exercised


@pytest.mark.parametrize("seed", range(3))
def test_dijkstra_and_the_shortest_walk_are_scipys(seed):
    rng = np.random.default_rng(100 + seed)
    unique = decided_by_heap = 0
    for _ in range(400):
        indptr, indices, rows = random_arcs(rng)
        m = len(indices)
        if rng.random() < 0.5:  # integer lengths: many equally short walks
            weight = rng.integers(0, 4, m).astype(float)
        else:
            weight = rng.uniform(0.0, 100.0, m)
        weight[rng.random(m) < 0.1] = np.inf  # closed arcs
        source = int(rng.integers(len(indptr) - 1))
        want, pred = dijkstra(scipy_matrix(indptr, indices, weight), indices=source,
                              return_predecessors=True)
        dist = shortest_distances(indptr, indices, weight, source)
        assert same_bits(dist, want)
        by_head = np.lexsort((rows, indices))
        rev_indptr = np.searchsorted(indices[by_head], np.arange(len(indptr)))
        for dest in np.flatnonzero(np.isfinite(dist) & (np.arange(len(dist)) != source)):
            found = settled_first_walk(rev_indptr, rows[by_head], weight[by_head], dist, source,
                                       int(dest))
            if len(found) == 0:
                decided_by_heap += 1
                continue
            scipys = [int(dest)]
            while scipys[-1] != source:
                scipys.append(int(pred[scipys[-1]]))
            assert found.tolist() == scipys[::-1]
            unique += 1
    assert unique > 1000 and decided_by_heap > 50



def test_tree_and_walk_on_a_graph_by_hand():
    """0 → 1 → 3 (1 + 1) beats 0 → 3 (5) and 0 → 2 → 3 (2 + 2); 4 is unreachable."""
    arcs = [(0, 1, 1.0), (1, 3, 1.0), (0, 3, 5.0), (0, 2, 2.0), (2, 3, 2.0), (3, 0, 1.0)]
    t, h, w = zip(*arcs, strict=True)
    graph = sp.csr_matrix((w, (t, h)), shape=(5, 5))
    dist, pred = tree(graph, 0)
    assert dist.tolist() == [0.0, 1.0, 2.0, 2.0, np.inf]
    assert walk(pred, 0, 3) == [0, 1, 3]
    assert walk(pred, 0, 2) == [0, 2]
    assert walk(pred, 0, 0) == [0]
    assert walk(pred, 0, 4) is None
    all_dist, all_pred = tree(graph)  # every source at once: row 3 goes round through 0
    assert all_dist[3].tolist() == [1.0, 2.0, 3.0, 0.0, np.inf]
    assert walk(all_pred[3], 3, 2) == [3, 0, 2]

WARM_UP_CHECK = """
import json
import sys
from sumo_net.network import load_network
import planner.graph as G, planner.probability as P, planner.search as S
import sumo_net.shortest as N
from planner import PlannerParams, RoutePlanner
aware = sys.argv[2] == "aware"
kernels = [S.bellman_ford, S._dfs, N.shortest_distances, N.settled_first_walk,
           G._follow_chains, P._near_and_inside, P._count_within, P._sample_polylines,
           P._inside_by_segments, S._fill_budget_table, S._children_first, S._walk_visits,
           P._aware_terms if aware else P._attraction_rows]
before = [len(k.signatures) for k in kernels]
RoutePlanner(load_network(sys.argv[1]), PlannerParams(budget_aware=aware))
print(json.dumps([before, [len(k.signatures) for k in kernels]]))
"""


@pytest.mark.parametrize("mode", ["paper", "aware"])
def test_constructing_a_planner_compiles_every_kernel_a_plan_uses(grid_net, mode):
    """In a fresh interpreter no kernel is compiled; once a RoutePlanner exists every kernel
    its plans call is, so no compile time falls inside a plan's time limit."""
    import json
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-c", WARM_UP_CHECK, str(grid_net), mode],
                         capture_output=True, text=True, check=True, timeout=600).stdout
    before, after = json.loads(out.strip().splitlines()[-1])
    assert before == [0] * 13
    assert all(n >= 1 for n in after), after
