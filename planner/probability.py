"""The match-probability model of the paper (§II-B, II-C) with the SPEC's decisions, in numpy.

For a trip whose taxi has just picked up passenger A (O^A, D^A junctions):

- λ_Att(i) = Σ_j λ(i,j)·(L_s(O,D) + L_s(i,j)) / (2·L_p(O,D,i,j)),
  L_p = min(L_s(O,i) + L_s(i,j) + L_s(j,D), L_s(O,i) + L_s(i,D) + L_s(D,j));
- n(i) = n_empty(i) + n_drop(i) + w_partial·n_partial(i) within d_m of junction i;
- p_node(i) = min(1 − ζ·exp(−λ_Att(i) / (η·max(n(i), n_min))), p_max);
- p_edge = (p_node(from) + p_node(to)) / 2 and P = 1 − (1 − p_edge)^T̂.

Decisions (documented for the project's docs):

- L_s is the shortest junction-to-junction distance over the junction graph (the shortest of
  parallel edges, turn restrictions ignored), computed once per network — the paper's
  Floyd–Warshall distance. The route itself respects turn restrictions.
- Requests i → i (the diagonal of λ) are ignored; pairs with L_p = ∞ (unreachable) contribute 0.
- n(i) = 0 would make p_node degenerate (λ_Att / 0). n(i) is floored at ``min_taxis``
  (default 0.5: the planning taxi itself, a partially occupied taxi) and p_node is capped at
  ``max_node_probability`` so that log(1 − p_edge) stays finite.
- A taxi with a planned route counts once at i when the route's polyline (straight edges between
  junctions, its current edge included whole) passes within d_m of i.
- Units: λ in requests per second, T̂ in seconds, lengths and d_m in metres.

``competition = "fcfs"`` (beyond the paper) replaces λ_Att / n(i) by
λ_Att(i)·F(i) / (n_min + w_partial·n_partial(i)): the matcher serves a request first from
the nearest empty taxi if its ETA is within T_w, and only otherwise from a partially occupied
taxi, so the demand a partial taxi can win at i is the part no empty taxi reaches in time,
F(i) = P(no empty taxi reaches i within T_w) (:meth:`MatchProbabilityModel.free_probability`),
shared with the other partially occupied taxis near i (the planning taxi is the n_min = 0.5,
each other one w_partial = 0.5, as the paper counts them). Taxis dropping off their last
rider are not counted (the matcher takes nobody into them; they become empty only later).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from numba import njit
from scipy.special import expit

from planner.errors import InvalidInputError
from planner.params import Competition, PlannerParams
from sumo_net.network import Network
from sumo_net.shortest import DistanceTable, connection_graph, connection_times_s, distances


@dataclass(frozen=True, eq=False)
class FleetSnapshot:
    """Where the other taxis are, in network metres.

    empty_xy        (k, 2) positions of empty taxis.
    drop_xy         (m, 2) destinations of taxis dropping off their last passenger.
    partial_routes  remaining planned routes (edge-index arrays) of partially occupied taxis.
    empty_edges     (k,) the edge each empty taxi is on and ``empty_pos_m`` its position on
                    it (m from the edge's start), aligned with ``empty_xy``; needed by the
                    ``fcfs`` competition (None: not given).
    eta_factor      the matcher's ETA factor: it serves from an empty taxi when
                    eta_factor × ETA on T̂ ≤ T_w (``fcfs`` only).
    """

    empty_xy: np.ndarray
    drop_xy: np.ndarray
    partial_routes: tuple[np.ndarray, ...] = ()
    empty_edges: np.ndarray | None = None
    empty_pos_m: np.ndarray | None = None
    eta_factor: float = 1.0

    def __post_init__(self) -> None:
        for name in ("empty_xy", "drop_xy"):
            arr = np.asarray(getattr(self, name), dtype=float)
            if arr.size == 0:
                arr = arr.reshape(0, 2)
            if arr.ndim != 2 or arr.shape[1] != 2:
                raise InvalidInputError(f"FleetSnapshot.{name} must have shape (n, 2), "
                                        f"has {arr.shape}")
            if not np.isfinite(arr).all():
                raise InvalidInputError(f"FleetSnapshot.{name} holds a non-finite coordinate")
            object.__setattr__(self, name, arr)
        routes = tuple(np.asarray(r, dtype=np.int64).ravel() for r in self.partial_routes)
        object.__setattr__(self, "partial_routes", routes)
        if (self.empty_edges is None) != (self.empty_pos_m is None):
            raise InvalidInputError("FleetSnapshot.empty_edges and empty_pos_m go together")
        if self.empty_edges is not None:
            edges = np.asarray(self.empty_edges, dtype=np.int64).ravel()
            pos = np.asarray(self.empty_pos_m, dtype=float).ravel()
            if len(edges) != len(self.empty_xy) or len(pos) != len(edges):
                raise InvalidInputError("FleetSnapshot.empty_edges and empty_pos_m must hold one "
                                        f"entry per empty taxi ({len(self.empty_xy)})")
            if not np.isfinite(pos).all() or (pos < 0).any():
                raise InvalidInputError("FleetSnapshot.empty_pos_m must be finite and ≥ 0")
            object.__setattr__(self, "empty_edges", edges)
            object.__setattr__(self, "empty_pos_m", pos)
        if not (math.isfinite(self.eta_factor) and self.eta_factor >= 0):
            raise InvalidInputError(f"FleetSnapshot.eta_factor must be a number ≥ 0, "
                                    f"got {self.eta_factor!r}")

    @classmethod
    def empty(cls) -> FleetSnapshot:
        """No other taxis at all."""
        return cls(np.zeros((0, 2)), np.zeros((0, 2)), ())


@dataclass(frozen=True, eq=False)
class NodeProbabilities:
    """The model's quantities at a set of junctions (arrays aligned with ``junctions``)."""

    junctions: np.ndarray
    attraction: np.ndarray  # λ_Att, requests per second
    taxis: np.ndarray       # n(i) before the floor (fcfs: n_min + w_partial·n_partial(i))
    probability: np.ndarray  # p_node
    free: np.ndarray | None = None  # fcfs: F(i), P(no empty taxi reaches i within T_w)


@dataclass(frozen=True, eq=False)
class TripProbabilities:
    """The model on one trip's edges: node quantities, and per edge of ``edges`` log(1 − P)
    and the objective's weight (exact: −log(1 − P); paper: P)."""

    nodes: NodeProbabilities
    edges: np.ndarray
    log_no_match: np.ndarray
    weight: np.ndarray

    @property
    def match_probability(self) -> np.ndarray:
        """P_ij = 1 − (1 − p_edge)^T̂ per edge of ``edges``."""
        return -np.expm1(self.log_no_match)


class MatchProbabilityModel:
    """Holds what is computed once per network: all-pairs junction distances and a k-d tree."""

    def __init__(self, net: Network, params: PlannerParams):
        self.net = net
        self.params = params
        #: L_s: shortest junction-to-junction distance (m), ∞ when unreachable: the all-pairs
        #: matrix, or above ``params.paths.on_demand_above_edges`` edges a table of rows
        #: computed on demand (:mod:`sumo_net.shortest`; the same values)
        table = DistanceTable(net.junction_graph, params.paths.on_demand(net.n_edges),
                              params.paths.cache_mb)
        self.distance = table if table.matrix is None else table.matrix
        self._dist_finite: np.ndarray | None = None
        self.forget()
        self._edges_by_to = np.argsort(net.edge_to, kind="stable")
        counts = np.bincount(net.edge_to, minlength=net.n_junctions)
        self._group_starts = (np.cumsum(counts) - counts)[counts > 0]
        self._into_group = np.where(counts > 0, np.cumsum(counts > 0) - 1, -1)

    def forget(self) -> None:
        """Drop what is kept from the last inputs (the rates checked, λ made dense, the fcfs
        ETA rows): a fresh model's state."""
        self._last_rates_in = self._last_rates_out = None
        self._dense: np.ndarray | None = None
        self._dense_rates_of = None  # the matrix _dense was made from (kept: compared by id)
        # fcfs: fastest times from the end of an edge to the end of every edge, per source
        # edge, for one T̂ (its bytes' hash) and up to a limit (s)
        self._eta_rows: dict[int, np.ndarray] = {}
        self._eta_key: tuple[int, float] = (0, -1.0)

    # -- inputs -----------------------------------------------------------------------------
    def check_rates(self, rates) -> sp.csr_matrix:
        """``rates`` as CSR, after checking shape and that every rate is finite and ≥ 0.

        The matrix last checked is remembered: a caller that passes the same object for every
        plan of a time slot (the co-simulation does) pays for the check once."""
        if rates is self._last_rates_in:
            return self._last_rates_out
        checked = self._check_rates(rates)
        self._last_rates_in, self._last_rates_out = rates, checked
        return checked

    def _check_rates(self, rates) -> sp.csr_matrix:
        n = self.net.n_junctions
        if not sp.issparse(rates):
            rates = np.asarray(rates, dtype=float)
        if rates.shape != (n, n):
            raise InvalidInputError(f"rates must be an (n_junctions × n_junctions) = ({n} × {n}) "
                                    f"matrix of requests per second, has shape {rates.shape}")
        rates = sp.csr_matrix(rates, dtype=float)
        if rates.nnz:
            if not np.isfinite(rates.data).all():
                raise InvalidInputError("rates hold a non-finite value")
            if rates.data.min() < 0:
                raise InvalidInputError(f"rates must be ≥ 0 (requests per second); "
                                        f"found {rates.data.min():g}")
        return rates

    # -- λ_Att ---------------------------------------------------------------------------------
    def attraction(self, origin: int, dest: int, rates: sp.csr_matrix,
                   junctions: np.ndarray) -> np.ndarray:
        """λ_Att(i, O, D) for each junction i in ``junctions`` (requests per second).

        Exact: every term λ(i,j)·(L_s(O,D) + L_s(i,j)) / (2·L_p) is rounded as the formula
        reads and each λ_Att(i) is summed over j in increasing order, one term after the other
        (a pairwise sum, as ``np.sum`` does, would change the last bits and, rarely, a plan):
        the same bits as summing a canonical CSR's entries one by one. Costs one dense copy of
        λ per matrix (kept while the same matrix comes back) and of L_s.
        """
        junctions = np.asarray(junctions, dtype=np.intp)
        t = self._terms(origin, dest, rates, junctions, rated_columns_only=True)
        if t.lam.shape[1] == 0:  # no rate in any row: every sum is 0
            return np.zeros(len(junctions))
        return _attraction_rows(t.lam, t.dist, t.to_dest, t.from_dest, t.from_origin,
                                t.via_dest, float(t.whole), t.rows)

    def attraction_aware(self, origin: int, dest: int, rates: sp.csr_matrix,
                         junctions: np.ndarray, pool_slack_m: float | None) -> np.ndarray:
        """λ_Att(i) of :meth:`attraction`, counting only the requests i → j that the pooling
        check would accept from a taxi at i with rider A aboard (``budget_aware``).

        The matcher drops A first when L(i,D) + L(D,j) ≤ L(i,j) + L(j,D), else B first; then
        A's ride from i is L(i,D), resp. L(i,j) + L(j,D), and B's ride L(i,D) + L(D,j),
        resp. L(i,j). B is accepted when B's ride ≤ α × L(i,j). A is accepted:

        - ``pool_slack_m`` given (the cumulative rule; the metres A may still ride from O to
          D): when L(O,i) + A's ride from i ≤ ``pool_slack_m``. The route reaches i after at
          least L(O,i), so this counts every request the check could accept at i on *any*
          route, and more than it would on a route that reached i the long way: an upper
          bound on what the route meets, made independent of the route so that the objective
          stays a sum of fixed edge weights and the search exact;
        - ``None`` (the remaining rule): when A's ride from i ≤ α × L(i,D), whatever the route.

        Same L_s, α = ``params.alpha``; summed with numpy's own order (not bit-identical to
        :meth:`attraction` even when every request is accepted).
        """
        junctions = np.asarray(junctions, dtype=np.intp)
        t = self._terms(origin, dest, rates, junctions)
        out = np.zeros(len(junctions))
        if not np.isfinite(t.whole):
            return out
        slack = math.nan if pool_slack_m is None else float(pool_slack_m)
        step = max(1, _BLOCK_TERMS // t.lam.shape[1])
        terms = np.empty((min(step, len(junctions)), t.lam.shape[1]))
        for i0 in range(0, len(junctions), step):
            block = terms[:len(t.rows[i0:i0 + step])]
            _aware_terms(t.lam, t.dist, t.to_dest, t.from_dest, t.from_origin[i0:],
                         t.via_dest[i0:], t.rows[i0:], float(t.whole), self.params.alpha,
                         pool_slack_m is not None, slack, block)
            out[i0:i0 + step] = block.sum(axis=1)
        return out

    def _terms(self, origin: int, dest: int, rates: sp.csr_matrix, junctions: np.ndarray,
               rated_columns_only: bool = False) -> _Terms:
        """What the λ_Att kernels read for the trip O → D at ``junctions``: the whole matrices
        (rows = the junctions), or with on-demand distances only the junctions' rows of λ and
        L_s (rows = their positions) and L_s(j, D) wherever such a row has a rate.

        ``rated_columns_only`` (on demand): only the columns j where some row has a rate, in
        order; the others' terms are +0.0, which a sequential sum skips bit for bit (the
        ``budget_aware`` sum is numpy's pairwise one, which they would change)."""
        dist = self.distance
        if isinstance(dist, np.ndarray):
            return _Terms(self._dense_rates(rates), self._finite_distance(), junctions,
                          dist[:, dest], dist[dest], dist[origin, junctions],
                          dist[junctions, dest], dist[origin, dest])
        rated = rates[junctions]
        cols = np.unique(rated.indices) if rated_columns_only else np.arange(dist.n)
        # a junction without rates has λ = 0 in every term (each term 0): its row is not
        # computed, its L_s and L_s(i, D) left at ∞
        sends = np.diff(rated.indptr) > 0
        raw = np.full((len(junctions), len(cols)), np.inf)
        via_dest = np.full(len(junctions), np.inf)
        for k in np.flatnonzero(sends).tolist():
            row = dist.row(int(junctions[k]))
            raw[k], via_dest[k] = row[cols], row[dest]
        lam = rated[:, cols].toarray()
        lam[junctions[:, None] == cols[None, :]] = 0.0
        lam[~np.isfinite(raw)] = 0.0
        has_rate = lam.any(axis=0)
        if rated_columns_only:
            lam, raw, cols = lam[:, has_rate], raw[:, has_rate], cols[has_rate]
            has_rate = np.ones(len(cols), dtype=bool)
        from_origin, from_dest = dist.row(origin), dist.row(dest)
        to_dest = np.full(len(cols), np.inf)  # only read where a rate is > 0
        to_dest[has_rate] = dist.column(dest, cols[has_rate])
        return _Terms(lam, _finite(raw), np.arange(len(junctions)), to_dest,
                      from_dest[cols], from_origin[junctions], via_dest, from_origin[dest])

    def _finite_distance(self) -> np.ndarray:
        """L_s with ∞ replaced by 0: an unreachable pair carries no rate (:meth:`_dense_rates`),
        and 0 keeps its term 0 instead of NaN."""
        if self._dist_finite is None:
            assert isinstance(self.distance, np.ndarray)  # matrix mode only (:meth:`_terms`)
            self._dist_finite = _finite(self.distance)
        return self._dist_finite

    def _dense_rates(self, rates: sp.csr_matrix) -> np.ndarray:
        """λ as a dense matrix, 0 on the diagonal and where j cannot be reached from i (those
        pairs contribute nothing); kept for the last matrix, i.e. for every plan of a slot."""
        if rates is not self._dense_rates_of:
            lam = rates.toarray()
            np.fill_diagonal(lam, 0.0)
            lam[~np.isfinite(self.distance)] = 0.0
            self._dense, self._dense_rates_of = lam, rates
        assert self._dense is not None
        return self._dense

    # -- n(i) ------------------------------------------------------------------------------------
    def taxis_near(self, fleet: FleetSnapshot, junctions: np.ndarray,
                   radius_m: float) -> np.ndarray:
        """n(i) = n_empty + n_drop + w_partial·n_partial within ``radius_m`` of each junction."""
        xy = self.net.junction_xy[junctions]
        count = np.zeros(len(junctions))
        for points in (fleet.empty_xy, fleet.drop_xy):
            if len(points):
                count += _count_within(points, xy, float(radius_m))
        if fleet.partial_routes and self.params.partial_taxi_weight > 0:
            count += self.params.partial_taxi_weight * self._routes_near(
                fleet.partial_routes, xy, radius_m)
        return count

    def _routes_near(self, routes: tuple[np.ndarray, ...], xy: np.ndarray,
                     radius_m: float) -> np.ndarray:
        """How many routes pass within ``radius_m`` of each point (each route counts once).

        Exact: each route's polyline is sampled every ``spacing`` metres of its length, so a
        point within ``radius`` of a sample is within ``radius`` of the route, and a point
        farther than ``radius + spacing/2`` from every sample is not; the few in between are
        measured against the route's segments.
        """
        net = self.net
        kept = [r for r in routes if len(r)]
        if not kept or not len(xy):
            return np.zeros(len(xy))
        edges = np.concatenate(kept)
        if edges.min() < 0 or edges.max() >= net.n_edges:
            raise InvalidInputError("FleetSnapshot.partial_routes refer to an edge index outside "
                                    f"0..{net.n_edges - 1}")
        spacing = max(radius_m / 8.0, 25.0)
        n_seg = np.fromiter(map(len, kept), np.int64, len(kept))
        seg_route = np.repeat(np.arange(len(kept)), n_seg)
        seg_a = net.junction_xy[net.edge_from[edges]]
        seg_b = net.junction_xy[net.edge_to[edges]]
        # a route is sampled as connected pieces (a well-formed route is a single piece)
        new_piece = np.ones(len(edges), dtype=bool)
        new_piece[1:] = (seg_route[1:] != seg_route[:-1]) | (
            net.edge_from[edges[1:]] != net.edge_to[edges[:-1]])
        seg_piece = np.cumsum(new_piece) - 1
        samples, piece_of_sample = _sample_polylines(seg_a, seg_b, seg_piece,
                                                     int(seg_piece[-1]) + 1, spacing)
        route_of_sample = seg_route[new_piece][piece_of_sample]
        near, inside = _near_and_inside(np.ascontiguousarray(xy, dtype=float), samples,
                                        route_of_sample, len(kept), float(radius_m),
                                        radius_m + spacing / 2)
        _inside_by_segments(np.ascontiguousarray(xy, dtype=float), seg_a, seg_b,
                            np.cumsum(n_seg) - n_seg, n_seg, near, inside, float(radius_m))
        return inside.sum(axis=1).astype(float)

    # -- fcfs competition ------------------------------------------------------------------------
    def empty_taxi_etas(self, fleet: FleetSnapshot, junctions: np.ndarray,
                        edge_time_s: np.ndarray, limit_s: float = math.inf) -> np.ndarray:
        """(k, len(junctions)) seconds for each empty taxi to reach each junction on T̂, as the
        matcher reckons (``cosim.controller``: the rest of its own edge, then the fastest
        route through the connections, an arc e → f costing T̂(f) + f's internal lane at the
        limit speed, here to the end of the quickest edge into the junction; a taxi on an
        edge into i is there once it reaches the edge's end). ∞ beyond ``limit_s``."""
        net = self.net
        junctions = np.asarray(junctions, dtype=np.intp)
        edges, pos = fleet.empty_edges, fleet.empty_pos_m
        if edges is None or pos is None:
            if len(fleet.empty_xy):
                raise InvalidInputError("competition 'fcfs' needs FleetSnapshot.empty_edges and "
                                        "empty_pos_m (where each empty taxi is)")
            return np.zeros((0, len(junctions)))
        if len(edges) and (edges.min() < 0 or edges.max() >= net.n_edges):
            raise InvalidInputError("FleetSnapshot.empty_edges refer to an edge index outside "
                                    f"0..{net.n_edges - 1}")
        time_s = np.asarray(edge_time_s, dtype=float)
        lead = time_s[edges] * np.clip(1.0 - pos / np.maximum(net.edge_length_m[edges], 1e-9),
                                       0.0, 1.0)
        rows = self._eta_rows_for(np.unique(edges), time_s, limit_s)
        to_edge = np.stack([rows[int(e)] for e in edges]) if len(edges) else \
            np.zeros((0, net.n_edges))
        # to junction i: the quickest edge into i (edges sorted by their end junction, so
        # reduceat over the groups' starts takes each group's minimum exactly)
        out = np.full((len(edges), len(junctions)), np.inf)
        group = self._into_group[junctions]
        has_in = group >= 0
        if has_in.any() and len(edges):
            per_junction = np.minimum.reduceat(to_edge[:, self._edges_by_to],
                                               self._group_starts, axis=1)
            out[:, has_in] = per_junction[:, group[has_in]]
        return lead[:, None] + out

    def _eta_rows_for(self, sources: np.ndarray, time_s: np.ndarray,
                      limit_s: float) -> dict[int, np.ndarray]:
        """Times from the end of each source edge to the end of every edge (∞ beyond
        ``limit_s``), kept while T̂ and a limit at least as large last."""
        key = hash(time_s.tobytes())
        if key != self._eta_key[0] or limit_s > self._eta_key[1]:
            self._eta_rows = {}
            self._eta_key = (key, limit_s * 1.5)
        todo = [int(e) for e in sources if int(e) not in self._eta_rows]
        if todo:
            # ≥ 1 ms, as the matcher's graph: an explicit 0 would be no arc to csgraph
            graph = connection_graph(self.net, np.maximum(connection_times_s(self.net, time_s),
                                                          1e-3))
            found = distances(graph, todo, self._eta_key[1])
            for e, row in zip(todo, np.atleast_2d(found), strict=True):
                self._eta_rows[e] = row
        return self._eta_rows

    def free_probability(self, fleet: FleetSnapshot, junctions: np.ndarray,
                         edge_time_s: np.ndarray) -> np.ndarray:
        """F(i) = Π_k (1 − q_k(i)): the probability that no empty taxi reaches junction i
        within T_w, each taxi k independently with q_k(i) = 1 / (1 + exp((c·t_k(i) − T_w)
        / s)), t_k(i) its ETA (:meth:`empty_taxi_etas`), c the matcher's ETA factor and s
        ``competition_spread_s`` (s = 0: q_k = 1 when c·t_k(i) ≤ T_w, the matcher's own
        test). Taxis with q below 1e-12 are left out (their ETA is not even computed)."""
        p = self.params
        spread, factor = p.competition_spread_s, fleet.eta_factor
        limit = ((p.wait_s + 28.0 * spread) / factor * (1 + 1e-12)  # expit(−28) < 1e-12
                 if factor > 0 else math.inf)
        eta = self.empty_taxi_etas(fleet, junctions, edge_time_s, limit)
        late = factor * eta - p.wait_s
        if spread > 0:
            with np.errstate(over="ignore"):
                reach = expit(-late / spread)
        else:
            reach = (late <= 0).astype(float)
        return np.prod(1.0 - reach, axis=0)

    # -- p_node and the edge weights ---------------------------------------------------------------
    def node_probabilities(self, origin: int, dest: int, rates: sp.csr_matrix,
                           fleet: FleetSnapshot, junctions: np.ndarray,
                           speed_mps: float, pool_slack_m: float | None = None,
                           edge_time_s: np.ndarray | None = None) -> NodeProbabilities:
        """λ_Att, n(i) and p_node at ``junctions`` for the trip O → D (``budget_aware``:
        λ_Att of :meth:`attraction_aware` with ``pool_slack_m``; ``fcfs`` competition: needs
        ``edge_time_s``, T̂ per edge, module docstring)."""
        p = self.params
        if p.budget_aware:
            att = self.attraction_aware(origin, dest, rates, junctions, pool_slack_m)
        else:
            att = self.attraction(origin, dest, rates, junctions)
        radius = p.radius_factor * p.wait_s * speed_mps
        if p.competition is Competition.FCFS:
            if edge_time_s is None:
                raise InvalidInputError("competition 'fcfs' needs edge_time_s")
            free = self.free_probability(fleet, junctions, edge_time_s)
            partial = np.zeros(len(junctions))
            if fleet.partial_routes and p.partial_taxi_weight > 0:
                partial = p.partial_taxi_weight * self._routes_near(
                    fleet.partial_routes, self.net.junction_xy[junctions], radius)
            taxis = p.min_taxis + partial
            prob = node_probability(att * free, taxis, p)
            return NodeProbabilities(junctions, att, taxis, prob, free)
        taxis = self.taxis_near(fleet, junctions, radius)
        prob = node_probability(att, taxis, p)
        return NodeProbabilities(junctions, att, taxis, prob)


@dataclass(frozen=True, eq=False)
class _Terms:
    """Inputs of the λ_Att kernels (:meth:`MatchProbabilityModel._terms`)."""

    lam: np.ndarray        # λ rows, 0 on the diagonal and where j is unreachable from i
    dist: np.ndarray       # L_s rows, ∞ → 0
    rows: np.ndarray       # each junction's row in lam and dist
    to_dest: np.ndarray    # L_s(j, D) over all j
    from_dest: np.ndarray  # L_s(D, j) over all j
    from_origin: np.ndarray  # L_s(O, i) per junction
    via_dest: np.ndarray   # L_s(i, D) per junction
    whole: float           # L_s(O, D)


def _finite(a: np.ndarray) -> np.ndarray:
    return np.where(np.isfinite(a), a, 0.0)


def node_probability(attraction: np.ndarray, taxis: np.ndarray,
                     params: PlannerParams) -> np.ndarray:
    """p_node = min(1 − ζ·exp(−λ_Att / (η·max(n, n_min))), p_max)."""
    n = np.maximum(taxis, params.min_taxis)
    p = 1.0 - params.zeta * np.exp(-attraction / (params.eta * n))
    return np.minimum(p, params.max_node_probability)


def edge_log_no_match(p_from: np.ndarray, p_to: np.ndarray, time_s: np.ndarray) -> np.ndarray:
    """log(1 − P) = T̂·log(1 − p_edge) per edge (≤ 0); J = 1 − exp(Σ over the route)."""
    return time_s * np.log1p(-(p_from + p_to) / 2.0)


@njit(cache=True)
def _count_within(points, xy, radius) -> np.ndarray:
    """How many of ``points`` lie within ``radius`` of each row of ``xy``: the squared
    distance (dx² + dy², as scipy's k-d tree sums it) ≤ radius², pair by pair."""
    bound = radius * radius
    count = np.zeros(len(xy))
    for i in range(len(xy)):
        n = 0
        for k in range(len(points)):
            dx, dy = xy[i, 0] - points[k, 0], xy[i, 1] - points[k, 1]
            if dx * dx + dy * dy <= bound:
                n += 1
        count[i] = n
    return count


@njit(cache=True)
def _near_and_inside(xy, samples, route_of_sample, n_routes, radius,
                     reach) -> tuple[np.ndarray, np.ndarray]:
    """(point, route) pairs with some sample of the route within ``reach`` of the point: all
    of them, and those with one within ``radius``. Distances as scipy's k-d tree measures
    them (the square root of dx² + dy², compared squared with reach²). A route whose samples'
    box is farther than ``reach`` from a point is skipped whole, and a route's samples are
    read only until one is within ``radius`` (both answers are then known)."""
    near = np.zeros((len(xy), n_routes), np.bool_)
    inside = np.zeros((len(xy), n_routes), np.bool_)
    order = np.argsort(route_of_sample, kind="mergesort")
    first = np.searchsorted(route_of_sample[order], np.arange(n_routes + 1))
    box = np.empty((n_routes, 4))  # x min, x max, y min, y max of each route's samples
    for r in range(n_routes):
        box[r, 0] = box[r, 2] = np.inf
        box[r, 1] = box[r, 3] = -np.inf
        for q in range(first[r], first[r + 1]):
            k = order[q]
            box[r, 0] = min(box[r, 0], samples[k, 0])
            box[r, 1] = max(box[r, 1], samples[k, 0])
            box[r, 2] = min(box[r, 2], samples[k, 1])
            box[r, 3] = max(box[r, 3], samples[k, 1])
    bound = reach * reach
    # a sample's d² can round below its box's: skip a box only when clearly farther
    box_bound = bound * (1.0 + 1e-9) + 1e-9
    for i in range(len(xy)):
        x, y = xy[i, 0], xy[i, 1]
        for r in range(n_routes):
            bx = max(box[r, 0] - x, 0.0, x - box[r, 1])
            by = max(box[r, 2] - y, 0.0, y - box[r, 3])
            if bx * bx + by * by > box_bound:
                continue
            for q in range(first[r], first[r + 1]):
                k = order[q]
                dx, dy = x - samples[k, 0], y - samples[k, 1]
                d2 = dx * dx + dy * dy
                if d2 <= bound:
                    near[i, r] = True
                    if np.sqrt(d2) <= radius:
                        inside[i, r] = True
                        break
    return near, inside


@njit(cache=True)
def _inside_by_segments(xy, seg_a, seg_b, route_first, route_segments, near, inside,
                        radius) -> None:
    """Mark (point, route) pairs ``near`` but not yet ``inside`` as inside when the point is
    within ``radius`` of one of the route's segments (route r: segments ``route_first[r]``
    on, ``route_segments[r]`` of them); the distance to a segment is rounded as numpy's
    ``einsum`` and ``norm`` round it (projection clipped to the segment)."""
    for i in range(near.shape[0]):
        for r in range(near.shape[1]):
            if not near[i, r] or inside[i, r]:
                continue
            for s in range(route_first[r], route_first[r] + route_segments[r]):
                abx, aby = seg_b[s, 0] - seg_a[s, 0], seg_b[s, 1] - seg_a[s, 1]
                den = abx * abx + aby * aby
                t = (((xy[i, 0] - seg_a[s, 0]) * abx + (xy[i, 1] - seg_a[s, 1]) * aby)
                     / (den if den > 0 else 1.0))
                t = min(max(t, 0.0), 1.0)
                dx, dy = xy[i, 0] - (seg_a[s, 0] + t * abx), xy[i, 1] - (seg_a[s, 1] + t * aby)
                if np.sqrt(dx * dx + dy * dy) <= radius:
                    inside[i, r] = True
                    break


@njit(cache=True)
def _sample_polylines(seg_a: np.ndarray, seg_b: np.ndarray, seg_route: np.ndarray,
                      n_routes: int, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """Points every ``spacing`` metres along each connected polyline (segments a → b, grouped
    by polyline in order) and at its end, with the polyline of each point. (Each step is
    rounded as numpy rounds its vectorised form: lengths √(dx² + dy²), running sums from the
    first segment on.)"""
    m = len(seg_a)
    seg_len, end = np.empty(m), np.empty(m)
    last = np.zeros(n_routes, np.int64)  # each polyline's last segment
    own = np.zeros(n_routes)  # each polyline's length, summed segment by segment
    cum = 0.0
    for s in range(m):
        dx, dy = seg_b[s, 0] - seg_a[s, 0], seg_b[s, 1] - seg_a[s, 1]
        seg_len[s] = np.sqrt(dx * dx + dy * dy)
        cum += seg_len[s]
        end[s] = cum  # the running sum over all polylines, made relative below
        own[seg_route[s]] += seg_len[s]
        last[seg_route[s]] = s
    base = np.empty(n_routes)
    for r in range(n_routes):
        base[r] = end[last[r]] - own[r]
    for s in range(m):
        end[s] = end[s] - base[seg_route[s]]  # each segment's end, in metres along its route
    total = np.empty(n_routes)
    n_samples = np.empty(n_routes, np.int64)
    for r in range(n_routes):
        total[r] = end[last[r]]
        n_samples[r] = np.int64(np.ceil(total[r] / spacing)) + 1
    span = total.max() + 1.0  # route r's metres live in [r·span, r·span + total_r]
    keys = np.empty(m)
    for s in range(m):
        keys[s] = seg_route[s] * span + end[s]
    n = n_samples.sum()
    points, route = np.empty((n, 2)), np.empty(n, np.int64)
    q = 0
    for r in range(n_routes):
        for k in range(n_samples[r]):
            at = total[r] if k == n_samples[r] - 1 else min(k * spacing, total[r])
            seg = min(np.searchsorted(keys, r * span + at), last[r])
            length = seg_len[seg]
            start = end[seg] - length
            frac = min(max((at - start) / (length if length > 0 else 1.0), 0.0), 1.0)
            for c in range(2):
                points[q, c] = seg_a[seg, c] + frac * (seg_b[seg, c] - seg_a[seg, c])
            route[q] = r
            q += 1
    return points, route


#: terms (junctions × destinations) per block of the λ_Att kernel: a block's few arrays stay
#: in the CPU cache, and there are few enough blocks for numpy's per-call cost not to matter
_BLOCK_TERMS = 1 << 16


#: rows of λ whose sums :func:`_attraction_rows` runs side by side
_ATTRACTION_ROWS = 8


@njit(cache=True, error_model="numpy")
def _attraction_rows(lam, dist, to_dest, from_dest, from_origin, via_dest, whole,
                     rows) -> np.ndarray:
    """λ_Att at junctions ``rows``: per row, Σ_j λ(i,j)·(L_s(O,D) + L_s(i,j)) / (2·L_p) in
    increasing j, a term with λ = 0 or L_p ∞ or 0 left out (adding +0.0 would change nothing).

    lam, dist: λ and L_s (∞ → 0) from :meth:`MatchProbabilityModel._dense_rates` and
    ``_finite_distance``; to_dest, from_dest: L_s(·, D), L_s(D, ·) over all junctions;
    from_origin, via_dest: L_s(O, i), L_s(i, D) at ``rows``. A row's terms are computed
    without branches (so that they vectorise), and a few rows are summed side by side (each
    sum still in order), so that the sums run in parallel."""
    n, k = lam.shape[1], len(rows)
    out = np.empty(k)
    terms = np.zeros((_ATTRACTION_ROWS, n))
    for r0 in range(0, k, _ATTRACTION_ROWS):
        b = min(_ATTRACTION_ROWS, k - r0)
        for r in range(b):
            i = rows[r0 + r]
            lam_i, dist_i, terms_r = lam[i], dist[i], terms[r]
            l_oi, l_id = from_origin[r0 + r], via_dest[r0 + r]
            for j in range(n):
                l_p = l_oi + min(dist_i[j] + to_dest[j], l_id + from_dest[j])
                ok = (lam_i[j] > 0) & (0 < l_p) & (l_p < np.inf)
                terms_r[j] = lam_i[j] * ((whole + dist_i[j]) / (2.0 * l_p)) if ok else 0.0
        total = np.zeros(_ATTRACTION_ROWS)  # (rows past b, in the last block, are not read)
        for j in range(n):
            for r in range(_ATTRACTION_ROWS):
                total[r] += terms[r, j]
        out[r0:r0 + b] = total[:b]
    return out


@njit(cache=True, error_model="numpy")
def _aware_terms(lam, dist, to_dest, from_dest, from_origin, via_dest, rows, whole, alpha,
                 cumulative, slack, out) -> None:
    """The terms of :meth:`MatchProbabilityModel.attraction_aware` for the first
    ``len(out)`` junctions of ``rows`` into ``out`` (0 for a request not accepted), each
    rounded as its formula reads; the caller sums them with numpy, as it always did. (λ is 0
    where j cannot be reached from i: :class:`_Terms`.)"""
    for r in range(out.shape[0]):
        l_oi, l_id = from_origin[r], via_dest[r]
        lam_i, dist_i, out_r = lam[rows[r]], dist[rows[r]], out[r]
        limit_a = alpha * l_id
        for j in range(len(out_r)):  # without branches, so that it vectorises
            l_ij = dist_i[j]
            a_first = l_id + from_dest[j]  # A dropped first, or B
            b_first = l_ij + to_dest[j]
            first_a = a_first <= b_first
            ride_a = l_id if first_a else b_first
            ride_b = a_first if first_a else l_ij
            l_p = l_oi + (a_first if first_a else b_first)
            accept_a = (l_oi + ride_a <= slack) if cumulative else (ride_a <= limit_a)
            ok = ((lam_i[j] > 0) & (to_dest[j] < np.inf) & (from_dest[j] < np.inf)
                  & (0 < l_p) & (l_p < np.inf) & (ride_b <= alpha * l_ij) & accept_a)
            out_r[j] = lam_i[j] * (whole + l_ij) / (2.0 * l_p) if ok else 0.0
