"""The edge graph (SUMO edges linked by connections) and the pruned, contracted graph of one trip.

A route is a sequence of edges ``origin_edge = e0, e1, …, ek = dest_edge``, each consecutive
pair a connection, that visits no junction twice unless the network forces it to:

- its *forced start* — the origin edge and, while the last edge has a single successor, that
  successor (e.g. into a dead end and back out) — and its *forced end* — the destination edge
  and, while the first has a single predecessor, that predecessor — are on every route and may
  repeat junctions (:class:`ForcedEnds`);
- the free middle between them is the paper's simple path: the junctions it enters are
  distinct and none of them is one the forced start or end visits (the one where it hands
  over to the forced end excepted).

A route without forced parts thus visits ``to[e0] = O^A, to[e1], …, to[e(k−1)] = D^A`` once
each. The taxi starts part-way along the origin edge and the passenger leaves part-way along
the destination edge, so ``from[e0]`` (behind the taxi) and ``to[ek]`` (after the drop-off) are
not visits of the ride. A route's length is what a car drives from the start of its first edge
to the end of its last: all its edges and, between them, the connections' internal (junction)
lanes (``Network.conn_length_m``), as :class:`cosim.routing.RoadGraph` measures rides.

Per trip, :func:`build_trip_graph` keeps only edges that can lie on a route within the budget —
the SPEC's ellipse ``L(O,u) + ω(u,v) + L(v,D) ≤ budget`` with edge-graph distances (turn
restrictions respected, internal lanes included) — and contracts forced chains into
*segments*: an edge whose only usable successor has it as its only usable predecessor is merged
with that successor. Every route is a
path of whole segments; a solver branches only where a driver has a choice.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import dijkstra

from planner.errors import NoRouteError
from sumo_net.network import Network

#: relative slack on the budget comparison (floating-point sums of lengths)
BUDGET_RTOL = 1e-9


@dataclass(frozen=True, eq=False)
class EdgeGraph:
    """A network's connection arcs (sorted by tail, then head), built once per network, with
    the arcs' positions in the reversed graph's CSR so that a trip only masks weights."""

    net: Network
    arc_tail: np.ndarray
    arc_head: np.ndarray
    reverse_order: np.ndarray  # arc index of each entry of the reversed CSR
    forward_indptr: np.ndarray
    reverse_indptr: np.ndarray
    to_list: list[int]  # edge_to and edge_from as Python lists, for the per-segment loops
    from_list: list[int]
    arc_conn_m: np.ndarray  # internal-lane length of each arc's connection
    arc_length_m: np.ndarray  # what taking the arc adds to a route: connection + head edge
    arc_key: np.ndarray  # tail × n_edges + head, ascending: :meth:`arcs` looks arcs up in it

    @classmethod
    def of(cls, net: Network) -> EdgeGraph:
        s = net.successors.tocoo()
        order = np.lexsort((s.col, s.row))
        tail, head = s.row[order].astype(np.int64), s.col[order].astype(np.int64)
        reverse_order = np.lexsort((tail, head))
        n = net.n_edges
        conn_key = net.conn_from.astype(np.int64) * n + net.conn_to
        by_key = np.argsort(conn_key, kind="stable")
        found = by_key[np.searchsorted(conn_key[by_key], tail * n + head)]
        conn_m = np.asarray(net.conn_length_m, dtype=float)[found]
        return cls(net, tail, head, reverse_order,
                   np.searchsorted(tail, np.arange(n + 1)),
                   np.searchsorted(head[reverse_order], np.arange(n + 1)),
                   net.edge_to.tolist(), net.edge_from.tolist(),
                   conn_m, conn_m + net.edge_length_m[head], tail * n + head)

    def arcs(self, tails, heads) -> np.ndarray:
        """Arc indices of the connections ``tails[i] → heads[i]`` (they must exist)."""
        n = self.net.n_edges
        tails, heads = np.asarray(tails, dtype=np.int64), np.asarray(heads, dtype=np.int64)
        k = np.searchsorted(self.arc_key, tails * n + heads)
        if len(k) and ((k >= len(self.arc_tail)).any()
                       or (self.arc_tail[np.minimum(k, len(self.arc_tail) - 1)] != tails).any()
                       or (self.arc_head[np.minimum(k, len(self.arc_head) - 1)] != heads).any()):
            raise ValueError("not a connection of the network")
        return k

    def route_length_m(self, route) -> float:
        """Metres from the start of the route's first edge to the end of its last: its edges
        and the internal lanes of the connections between them."""
        route = np.asarray(route, dtype=np.int64)
        if len(route) == 0:
            return 0.0
        return float(self.net.edge_length_m[route[0]]
                     + self.arc_length_m[self.arcs(route[:-1], route[1:])].sum())

    def successors_of(self, edge: int) -> np.ndarray:
        return self.arc_head[self.forward_indptr[edge]:self.forward_indptr[edge + 1]]

    def predecessors_of(self, edge: int) -> np.ndarray:
        return self.arc_tail[self.reverse_order[
            self.reverse_indptr[edge]:self.reverse_indptr[edge + 1]]]

    def distances(self, arc_weight: np.ndarray, source: int, reverse: bool = False,
                  predecessors: bool = False):
        """Dijkstra over the arcs (weight ∞ = closed), forwards from or backwards to ``source``."""
        m = self._csr(reverse)
        m.data[:] = arc_weight[self.reverse_order] if reverse else arc_weight
        return dijkstra(m, indices=source, return_predecessors=predecessors)

    def _csr(self, reverse: bool) -> sp.csr_matrix:
        """The forward or reversed arc matrix, built once; :meth:`distances` only overwrites
        its weights (building a matrix per call cost more than many a Dijkstra)."""
        key = "_reverse_csr" if reverse else "_forward_csr"
        m = self.__dict__.get(key)
        if m is None:
            n = self.net.n_edges
            if reverse:
                m = sp.csr_matrix((np.zeros(len(self.arc_tail)), self.arc_tail[self.reverse_order],
                                   self.reverse_indptr), shape=(n, n))
            else:
                m = sp.csr_matrix((np.zeros(len(self.arc_tail)), self.arc_head,
                                   self.forward_indptr), shape=(n, n))
            object.__setattr__(self, key, m)
        return m

    def segment_lengths_m(self, segments: list[list[int]]) -> np.ndarray:
        """:meth:`route_length_m` of many routes at once (each sum in order, edge by edge)."""
        first = np.array([s[0] for s in segments], dtype=np.int64)
        n_arcs = np.array([len(s) - 1 for s in segments], dtype=np.int64)
        out = self.net.edge_length_m[first].astype(float)
        long = [s for s in segments if len(s) > 1]
        if long:
            tails = np.concatenate([s[:-1] for s in long])
            heads = np.concatenate([s[1:] for s in long])
            arc_m = self.arc_length_m[self.arcs(tails, heads)]
            counts = n_arcs[n_arcs > 0]
            out[n_arcs > 0] += np.add.reduceat(arc_m, np.cumsum(counts) - counts)
        return out


@dataclass(frozen=True, eq=False)
class TripGraph:
    """The pruned, contracted graph of one trip; segment 0 is the route's first segment.

    seg_edges[s]      edges of segment s, in driving order.
    seg_length[s]     its length: its edges and the internal lanes between them.
    seg_junctions[s]  junctions segment s visits: ``to`` of each of its edges but the
                      destination edge.
    arc_tail/head     segment s may be followed by segment t.
    arc_length[a]     what arc a adds to a route: the connection's internal lanes into the head
                      segment, and that whole segment.
    to_sink_m[s]      shortest length after segment s up to the end of the route (0 at the sink).
    from_source_m[s]  shortest length from the start of the route to the end of segment s.
    """

    origin_edge: int
    dest_edge: int
    budget_m: float
    seg_edges: tuple[np.ndarray, ...]
    seg_length: np.ndarray
    seg_junctions: tuple[np.ndarray, ...]
    arc_tail: np.ndarray
    arc_head: np.ndarray
    arc_length: np.ndarray
    source: int
    sink: int
    to_sink_m: np.ndarray
    from_source_m: np.ndarray

    @property
    def n_segments(self) -> int:
        return len(self.seg_edges)

    @property
    def n_arcs(self) -> int:
        return len(self.arc_tail)

    @property
    def edges(self) -> np.ndarray:
        """All edges of all segments."""
        return np.concatenate(self.seg_edges)

    def segment_sums(self, edge_values: np.ndarray) -> np.ndarray:
        """Per segment, the sum of a per-network-edge array over the segment's edges."""
        edges = self.edges
        starts = np.cumsum([0] + [len(e) for e in self.seg_edges[:-1]])
        return np.add.reduceat(edge_values[edges], starts)

    def route_edges(self, segments) -> tuple[int, ...]:
        """The edge route of a sequence of segments."""
        return tuple(int(e) for s in segments for e in self.seg_edges[s])

    def successors(self) -> list[list[int]]:
        succ: list[list[int]] = [[] for _ in range(self.n_segments)]
        for s, t in zip(self.arc_tail.tolist(), self.arc_head.tolist(), strict=True):
            succ[s].append(t)
        return succ


@dataclass(frozen=True)
class ForcedEnds:
    """The forced start and end every route of a trip holds (see the module docstring).

    ``prefix`` starts with the origin edge, ``suffix`` ends with the destination edge; when
    ``complete`` the prefix reaches the destination and is the only route. The free middle runs
    from ``prefix[-1]`` to ``suffix[0]`` and may not enter the junctions of ``avoid``.
    """

    prefix: tuple[int, ...]
    suffix: tuple[int, ...]
    complete: bool
    avoid: frozenset[int]

    def route(self, middle) -> tuple[int, ...]:
        """The whole route around a middle route ``prefix[-1], …, suffix[0]``."""
        return (*self.prefix[:-1], *(int(e) for e in middle), *self.suffix[1:])

    def fixed_length(self, eg: EdgeGraph) -> float:
        """Length of the forced parts outside the middle route (their connections included)."""
        return (eg.route_length_m(self.prefix) - float(eg.net.edge_length_m[self.prefix[-1]])
                + eg.route_length_m(self.suffix) - float(eg.net.edge_length_m[self.suffix[0]]))


def forced_ends(eg: EdgeGraph, origin: int, dest: int) -> ForcedEnds:
    """The trip's forced start and end (chains of single successors / single predecessors)."""
    net = eg.net
    prefix, seen = [origin], {origin}
    while len(nxt := eg.successors_of(prefix[-1])) == 1 and int(nxt[0]) not in seen:
        prefix.append(int(nxt[0]))
        seen.add(prefix[-1])
        if prefix[-1] == dest:
            return ForcedEnds(tuple(prefix), (dest,), True, frozenset())
    suffix = [dest]
    while (len(prev := eg.predecessors_of(suffix[-1])) == 1 and int(prev[0]) not in seen
           and int(prev[0]) not in suffix):
        suffix.append(int(prev[0]))
    suffix.reverse()
    visited = set(net.edge_to[prefix].tolist()) | set(net.edge_to[suffix[:-1]].tolist())
    visited.discard(int(net.edge_from[suffix[0]]))
    return ForcedEnds(tuple(prefix), tuple(suffix), False, frozenset(visited))


def forbidden_edges(net: Network, origin: int, dest: int, avoid=()) -> np.ndarray:
    """Edges no route from ``origin`` to ``dest`` may use: those entering O^A = to[origin]
    (every route starts there) or a junction of ``avoid``, except the origin and destination
    edges themselves (the destination edge's end is no visit)."""
    bad = np.isin(net.edge_to, [int(net.edge_to[origin]), *avoid])
    bad[[origin, dest]] = False
    return bad


def _csr(tail, head, weight, n) -> sp.csr_matrix:
    return sp.csr_matrix((weight, (tail, head)), shape=(n, n))


@dataclass(frozen=True, eq=False)
class TripWalks:
    """Shortest connection-valid walks of one trip (junction repeats allowed), forbidden edges
    left out: ``from_origin[e]`` is the length driven after the origin edge up to the end of e,
    ``to_dest[e]`` after e up to the end of the destination (edges and internal lanes)."""

    origin: int
    dest: int
    keep_arc: np.ndarray
    from_origin: np.ndarray
    to_dest: np.ndarray
    predecessor: np.ndarray

    @property
    def reachable(self) -> bool:
        return bool(np.isfinite(self.from_origin[self.dest]))

    def shortest_walk(self) -> tuple[int, ...]:
        """The shortest walk's edges, origin to destination (the destination must be reachable)."""
        route = [self.dest]
        while route[-1] != self.origin:
            route.append(int(self.predecessor[route[-1]]))
        return tuple(reversed(route))


def walk_distances(eg: EdgeGraph, origin: int, dest: int, restricted: bool = True,
                   avoid=(), to_dest: bool = True) -> TripWalks:
    """Dijkstra from the origin and back from the destination over the allowed arcs (all arcs
    if not ``restricted``; see :func:`forbidden_edges` for ``avoid``); without ``to_dest``
    only the first (``TripWalks.to_dest`` is then NaN)."""
    net = eg.net
    bad = (forbidden_edges(net, origin, dest, avoid) if restricted
           else np.zeros(net.n_edges, bool))
    t, h = eg.arc_tail, eg.arc_head
    keep = ~bad[t] & ~bad[h] & (t != dest) & (h != origin)
    w = np.where(keep, eg.arc_length_m, np.inf)
    a, pred = eg.distances(w, origin, predecessors=True)
    b = eg.distances(w, dest, reverse=True) if to_dest else np.full(net.n_edges, np.nan)
    return TripWalks(origin, dest, keep, a, b, pred)


def route_junctions(net: Network, route) -> np.ndarray:
    """The junctions a route without forced parts visits: to[e0] = O^A, …, to[e(k−1)] = D^A."""
    route = np.asarray(route, dtype=np.int64)
    return net.edge_to[route[:-1]]


def is_simple(net: Network, route) -> bool:
    """No junction in :func:`route_junctions` twice."""
    j = route_junctions(net, route)
    return len(np.unique(j)) == len(j)


def route_problems(net: Network, route, origin: int, dest: int, budget_m: float = np.inf,
                   edge_graph: EdgeGraph | None = None) -> list[str]:
    """Why ``route`` is not a valid route (empty list: it is valid; module docstring)."""
    route = [int(e) for e in route]
    problems = []
    if not route or route[0] != origin:
        problems.append("does not start with the origin edge")
    if not route or route[-1] != dest:
        problems.append("does not end with the destination edge")
    if problems:
        return problems
    for e, f in zip(route, route[1:], strict=False):
        if f not in net.successors_of(e):
            problems.append(f"edge {net.edge_ids[f]} may not follow {net.edge_ids[e]}")
    ends = forced_ends(edge_graph or EdgeGraph.of(net), origin, dest)
    n_p, n_s = len(ends.prefix), len(ends.suffix)
    if ends.complete:
        if tuple(route) != ends.prefix:
            problems.append("leaves the forced route")
    elif (len(route) < n_p + n_s or tuple(route[:n_p]) != ends.prefix
          or tuple(route[-n_s:]) != ends.suffix):
        problems.append("does not hold the forced start and end")
    else:
        middle = route[n_p - 1:len(route) - n_s + 1]
        entered = net.edge_to[middle[1:-1]].tolist()  # junctions the free middle enters
        if not is_simple(net, middle) or ends.avoid.intersection(entered[:-1]):
            problems.append("visits a junction twice")
    length = (edge_graph or EdgeGraph.of(net)).route_length_m(route)
    if length > budget_m * (1 + 1e-6):
        problems.append(f"length {length:.1f} m exceeds the budget {budget_m:.1f} m")
    return problems


def build_trip_graph(eg: EdgeGraph, walks: TripWalks, budget_m: float,
                     drop_uturns: bool = True) -> TripGraph:
    """The trip's graph over the ellipse of ``budget_m``, contracted into segments.

    ``drop_uturns`` removes arcs into a segment that re-enters a junction of the segment before
    (U-turns): no simple route uses them, but the paper's ILP may close a detached cycle with
    them, so its formulation keeps them.
    """
    net = eg.net
    origin, dest = walks.origin, walks.dest
    length = net.edge_length_m
    a, b = walks.from_origin, walks.to_dest
    limit = budget_m * (1 + BUDGET_RTOL)
    t, h = eg.arc_tail[walks.keep_arc], eg.arc_head[walks.keep_arc]
    arc_m = eg.arc_length_m[walks.keep_arc]
    base = length[origin]
    ok = (base + a[t] + arc_m + b[h] <= limit) & (base + a[t] + b[t] <= limit)
    t, h = t[ok], h[ok]
    segs = _contract(t, h, origin, dest)
    seg_of = {}
    for s, edges in enumerate(segs):
        for e in edges:
            seg_of[e] = s
    source, sink = seg_of[origin], seg_of[dest]
    # arcs between segments: usable arcs that leave a segment's last edge
    last = {edges[-1]: s for s, edges in enumerate(segs)}
    first = {edges[0]: s for s, edges in enumerate(segs)}
    # (an arc that is not inside a chain always joins a segment's last edge to one's first)
    pairs = {(last[e], first[f]) for e, f in zip(t.tolist(), h.tolist(), strict=True)
             if e in last and f in first}
    pairs = {(s, q) for s, q in pairs if s != q}
    # the junctions each segment visits (not the destination edge's end)
    to_of, from_of = eg.to_list, eg.from_list
    jun = [[to_of[e] for e in (edges[:-1] if s == sink else edges)]
           for s, edges in enumerate(segs)]
    # every route holds the source and sink segments whole: they must be simple and disjoint
    fixed = set(jun[source]) | set(jun[sink])
    if len(fixed) < len(jun[source]) + (len(jun[sink]) if source != sink else 0):
        raise NoRouteError(f"no simple route from {net.edge_ids[origin]} to {net.edge_ids[dest]} "
                           f"within {budget_m:.1f} m")
    # a segment that repeats a junction, returns to its entry or shares a junction with the
    # source or the sink is unusable; an arc into a segment that re-enters a junction of the
    # one before (a U-turn) is unusable
    alive = [True] * len(segs)
    entered = []
    for s, edges in enumerate(segs):
        visits = set(jun[s])
        entry = from_of[edges[0]]
        if s not in (source, sink) and (len(visits) < len(jun[s]) or entry in visits
                                         or not fixed.isdisjoint(visits)):
            alive[s] = False
        entered.append(visits if s == source else visits | {entry})
    kept = [(s, q) for s, q in pairs if alive[s] and alive[q]
            and (not drop_uturns or entered[s].isdisjoint(jun[q]))]
    return _finish(eg, segs, jun, kept, source, sink, budget_m, origin, dest)


def _contract(t: np.ndarray, h: np.ndarray, origin: int, dest: int) -> list[list[int]]:
    """Split the usable edges into maximal forced chains."""
    nodes = np.unique(np.concatenate([t, h, [origin, dest]]))
    out_deg = dict(zip(*np.unique(t, return_counts=True), strict=True))
    in_deg = dict(zip(*np.unique(h, return_counts=True), strict=True))
    nxt = {}
    for e, f in zip(t.tolist(), h.tolist(), strict=True):
        if out_deg.get(e, 0) == 1 and in_deg.get(f, 0) == 1 and e != dest and f != origin:
            nxt[e] = f
    has_prev = set(nxt.values())
    segs = []
    for e in nodes.tolist():
        if e in has_prev:
            continue
        chain = [e]
        while chain[-1] in nxt:
            chain.append(nxt[chain[-1]])
        segs.append(chain)
    return segs


def _finish(eg, segs, jun, pairs, source, sink, budget_m, origin, dest) -> TripGraph:
    """Re-prune by segment-graph distances, renumber (source first), build the arrays."""
    net = eg.net
    n = len(segs)
    seg_len = eg.segment_lengths_m(segs)
    tail = np.array([p[0] for p in pairs], dtype=np.int64)
    head = np.array([p[1] for p in pairs], dtype=np.int64)
    last = np.array([segs[s][-1] for s in tail.tolist()], dtype=np.int64)
    first = np.array([segs[s][0] for s in head.tolist()], dtype=np.int64)
    arc_len = eg.arc_conn_m[eg.arcs(last, first)] + seg_len[head]
    fwd = dijkstra(_csr(tail, head, arc_len, n), indices=source) + seg_len[source]
    bwd = dijkstra(_csr(head, tail, arc_len, n), indices=sink)
    limit = budget_m * (1 + BUDGET_RTOL)
    alive = fwd + bwd <= limit
    if not alive[sink]:
        raise NoRouteError(f"no simple route from {net.edge_ids[origin]} to {net.edge_ids[dest]} "
                           f"within {budget_m:.1f} m")
    ok = alive[tail] & alive[head] & (fwd[tail] + arc_len + bwd[head] <= limit)
    tail, head, arc_len = tail[ok], head[ok], arc_len[ok]
    order = [source] + [s for s in np.flatnonzero(alive).tolist() if s != source]
    new = np.full(n, -1, dtype=np.int64)
    new[order] = np.arange(len(order))
    arc_order = np.lexsort((new[head], new[tail]))
    return TripGraph(
        origin_edge=origin, dest_edge=dest, budget_m=float(budget_m),
        seg_edges=tuple(np.asarray(segs[s], dtype=np.int64) for s in order),
        seg_length=seg_len[order],
        seg_junctions=tuple(np.array(jun[s], dtype=np.int64) for s in order),
        arc_tail=new[tail][arc_order], arc_head=new[head][arc_order],
        arc_length=arc_len[arc_order], source=0, sink=int(new[sink]),
        to_sink_m=bwd[order], from_source_m=fwd[order],
    )

