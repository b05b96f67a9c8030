"""Shortest-path distances of one network graph: an all-pairs matrix, or rows and columns
computed on demand and kept in a bounded LRU cache.

An all-pairs matrix is O(n²): 65 MB for Shenzhen's 4,026 edges, about 10 GB for a 50,000-edge
city. Above :attr:`PathSettings.on_demand_above_edges` edges a :class:`DistanceTable` computes
what is asked for instead:

- a row ``d(a, ·)`` is one Dijkstra from ``a`` (``scipy.sparse.csgraph.dijkstra`` with
  ``indices=a``), the very computation the all-pairs call repeats for every source, so its values
  are the matrix row bit for bit;
- a column ``d(·, b)`` is one Dijkstra on the reversed graph, which gives the shortest-path tree
  into ``b``. Its distances are sums taken from ``b`` backwards and differ from the forward sums
  in the last bits, so the values returned are the forward sums along the tree's paths, added in
  the order a forward Dijkstra adds them: they equal the matrix column wherever the shortest
  path is unique (checked on every pair of Shenzhen's edge and junction graphs,
  tests/test_bignet.py); where two paths tie, either sum is a shortest distance.

Both are cached together (least recently used out first) up to ``cache_mb``. An all-pairs
matrix of a graph of more than ``CACHED_ABOVE_NODES`` nodes is kept on disk
(:mod:`sumo_net.cache`, keyed by the graph's arcs and weights) and mapped by later runs.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import scipy
import scipy.sparse as sp
from scipy.sparse.csgraph import dijkstra

from sumo_net import cache

#: all-pairs matrices of larger graphs are kept on disk (Shenzhen's 4,026 edges: 2 s to compute)
CACHED_ABOVE_NODES = 1000


@dataclass(frozen=True)
class PathSettings:
    """When distance tables switch to on-demand rows, and how much they may cache."""

    on_demand_above_edges: int = 5000  #: networks with more edges use on-demand rows
    cache_mb: float = 256.0  #: per table: cached rows, columns and predecessor rows

    def on_demand(self, n_edges: int) -> bool:
        return n_edges > self.on_demand_above_edges


class DistanceTable:
    """Shortest distances ``d[a, b]`` over ``graph`` (CSR, weights > 0, no duplicate arcs).

    Indexed like the all-pairs matrix it replaces: ``t[a, b]``, ``t[a]``, ``t[a, cols]``,
    ``t[:, b]``, ``t[rows, b]`` and, element-wise, ``t[rows, cols]``; values in ``dtype``
    (the matrix is computed in float64 and cast, as are the rows). ``paths``: a matrix also
    keeps every source's predecessors, for :meth:`path` without a Dijkstra each."""

    def __init__(self, graph: sp.csr_matrix, on_demand: bool, cache_mb: float = 256.0,
                 dtype=np.float64, paths: bool = False):
        self.graph = graph
        self.n = self.graph.shape[0]
        self.on_demand = on_demand
        self.dtype = np.dtype(dtype)
        self.cache_bytes = int(cache_mb * 2**20)
        self._cache: OrderedDict[tuple[str, int], tuple[np.ndarray, ...]] = OrderedDict()
        self._cached_bytes = 0
        self._reverse: sp.csr_matrix | None = None
        self._arc_keys: tuple[np.ndarray, np.ndarray] | None = None
        self.matrix: np.ndarray | None = None
        # with ``paths``, the all-pairs predecessors too (n² int32): the one Dijkstra per source
        # that path() would run, made at once (its rows are those calls' predecessors)
        self._pred_matrix: np.ndarray | None = None
        if not on_demand:
            self._all_pairs(paths)

    def _all_pairs(self, paths: bool) -> None:
        kept = self.n > CACHED_ABOVE_NODES
        names = ("matrix", "pred") if paths else ("matrix",)
        if kept:
            g = self.graph
            entry = cache.key(g.format, g.shape, g.indptr, g.indices, g.data, self.dtype.str, paths,
                              Path(__file__), scipy.__version__)
            found = cache.load("all-pairs", entry, names, mmap=True)
            if found is not None:
                self.matrix = found["matrix"]
                self._pred_matrix = found.get("pred")
                return
        if paths:
            matrix, pred = dijkstra(self.graph, directed=True, return_predecessors=True)
            self._pred_matrix = pred.astype(np.int32, copy=False)
            self._pred_matrix.flags.writeable = False
        else:
            matrix = dijkstra(self.graph, directed=True)
        self.matrix = matrix.astype(self.dtype)
        self.matrix.flags.writeable = False
        if kept:
            arrays = {"matrix": self.matrix}
            if paths:
                arrays["pred"] = self._pred_matrix
            cache.save("all-pairs", entry, arrays)

    @property
    def shape(self) -> tuple[int, int]:
        return (self.n, self.n)

    # -- the cache -----------------------------------------------------------------------------
    def _cached(self, key: tuple[str, int], compute) -> tuple[np.ndarray, ...]:
        hit = self._cache.get(key)
        if hit is not None:
            self._cache.move_to_end(key)
            return hit
        value = compute()
        for arr in value:
            arr.flags.writeable = False
        self._cache[key] = value
        self._cached_bytes += sum(arr.nbytes for arr in value)
        while self._cached_bytes > self.cache_bytes and len(self._cache) > 1:
            _, old = self._cache.popitem(last=False)
            self._cached_bytes -= sum(arr.nbytes for arr in old)
        return value

    # -- rows, columns, paths --------------------------------------------------------------------
    def row(self, a: int) -> np.ndarray:
        """Distances from ``a`` to every node."""
        a = int(a)
        if self.matrix is not None:
            return self.matrix[a]
        return self._cached(("row", a), lambda: (dijkstra(
            self.graph, directed=True, indices=a).astype(self.dtype),))[0]

    def predecessors(self, a: int) -> np.ndarray:
        """The shortest-path tree from ``a``: each node's predecessor (-9999 at ``a`` and where
        unreachable), as ``dijkstra(..., return_predecessors=True)`` gives it."""
        a = int(a)
        if self._pred_matrix is not None:
            return self._pred_matrix[a]
        return self._cached(("pred", a), lambda: (dijkstra(
            self.graph, directed=True, indices=a, return_predecessors=True)[1].astype(np.int32),))[0]

    def path(self, a: int, b: int) -> list[int] | None:
        """Nodes of the shortest path ``a … b`` (both included); None when ``b`` is unreachable."""
        if a == b:
            return [int(a)]
        pred = self.predecessors(a)
        if pred[b] < 0:
            return None
        path = [int(b)]
        while path[-1] != a:
            path.append(int(pred[path[-1]]))
        return path[::-1]

    def column(self, b: int, sources=None) -> np.ndarray:
        """Distances from each of ``sources`` (every node if None) to ``b``."""
        b = int(b)
        src = np.arange(self.n) if sources is None else np.asarray(sources, dtype=np.int64)
        if self.matrix is not None:
            return self.matrix[src, b]
        nxt, step_w = self._tree_into(b)
        total = np.zeros(len(src))
        at = src.copy()
        active = np.flatnonzero((at != b) & (nxt[at] >= 0))
        while len(active):  # forward sums, first arc first, as a forward Dijkstra adds them
            here = at[active]
            total[active] += step_w[here]
            at[active] = nxt[here]
            active = active[at[active] != b]
        total[(src != b) & (nxt[src] < 0)] = np.inf
        return total.astype(self.dtype)

    def _tree_into(self, b: int) -> tuple[np.ndarray, np.ndarray]:
        """Next node on a shortest path to ``b`` (-1 at ``b``, unreachable) and that arc's weight."""
        def compute():
            if self._reverse is None:
                self._reverse = self.graph.T.tocsr()
            _, pred = dijkstra(self._reverse, directed=True, indices=b, return_predecessors=True)
            nxt = np.where(pred >= 0, pred, -1).astype(np.int32)
            has = nxt >= 0
            step_w = np.zeros(self.n)
            step_w[has] = self._arc_weight(np.flatnonzero(has), nxt[has])
            return nxt, step_w
        nxt, step_w = self._cached(("col", b), compute)
        return nxt, step_w

    def _arc_weight(self, tails: np.ndarray, heads: np.ndarray) -> np.ndarray:
        if self._arc_keys is None:
            g = self.graph
            keys = np.repeat(np.arange(self.n, dtype=np.int64), np.diff(g.indptr)) * self.n \
                + g.indices
            order = np.argsort(keys, kind="stable")
            self._arc_keys = keys[order], order
        keys, order = self._arc_keys
        k = np.searchsorted(keys, tails.astype(np.int64) * self.n + heads)
        return self.graph.data[order[k]]

    # -- matrix-style indexing -------------------------------------------------------------------
    def __getitem__(self, key):
        if self.matrix is not None:
            return self.matrix[key]
        a, b = key if isinstance(key, tuple) else (key, slice(None))
        if _is_scalar(a):
            return self.row(a)[b]
        if isinstance(a, slice) and a == slice(None) and _is_scalar(b):
            return self.column(b)
        if _is_scalar(b):
            return self.column(b, a)
        return self.pairs(a, b)

    def pairs(self, a, b) -> np.ndarray:
        """``d[a[i], b[i]]`` element-wise (arrays broadcast), from whichever of rows or columns
        needs fewer shortest-path trees."""
        a, b = np.broadcast_arrays(np.asarray(a, dtype=np.int64), np.asarray(b, dtype=np.int64))
        if self.matrix is not None:
            return self.matrix[a, b]
        out = np.empty(a.shape, dtype=self.dtype)
        ua, ub = np.unique(a), np.unique(b)
        if len(ua) <= len(ub):
            for s in ua.tolist():
                m = a == s
                out[m] = self.row(s)[b[m]]
        else:
            for t in ub.tolist():
                m = b == t
                out[m] = self.column(t, a[m])
        return out

    def __array__(self, dtype=None, copy=None):
        if self.matrix is None:
            raise TypeError("an on-demand DistanceTable is not a matrix; index it instead")
        return self.matrix if dtype is None else self.matrix.astype(dtype)


def _is_scalar(x) -> bool:
    return isinstance(x, int | np.integer)
