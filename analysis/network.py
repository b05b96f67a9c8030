"""The network's plain tables (``build/shenzhen/*.csv``), shortest routes and the demand
attraction λ_Att of the paper's match-probability model, recomputed with numpy/scipy.

Nothing here reads a SUMO file: ``junctions.csv`` (id, x_m, y_m, ...), ``edges.csv`` (id,
from, to, length_m, data_length_m, ...), ``connections.csv`` (from_edge, to_edge, ...) and
the demand build's ``od_share.csv`` (origin, destination, share).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np
import pandas as pd
import scipy.sparse as sp
from scipy.sparse.csgraph import dijkstra

from analysis.runs import PROJECT_ROOT, MissingInputError, RunError

log = logging.getLogger(__name__)

DEFAULT_NETWORK_DIR = PROJECT_ROOT / "build" / "shenzhen"
DEFAULT_DEMAND_DIR = PROJECT_ROOT / "build" / "demand"
OBSERVED_CSV = "sz_smoothed_edge_speeds_5to8h.csv"

_COLUMNS = {
    "junctions.csv": ["id", "x_m", "y_m"],
    "edges.csv": ["id", "from", "to", "length_m", "data_length_m"],
    "connections.csv": ["from_edge", "to_edge"],
    "od_share.csv": ["origin", "destination", "share"],
}


def read_table(path: Path, purpose: str) -> pd.DataFrame:
    """A plain CSV table after checking it exists and has its columns."""
    if not path.is_file():
        raise MissingInputError(f"{path} not found: {purpose} needs it")
    df = pd.read_csv(path)
    missing = [c for c in _COLUMNS.get(path.name, []) if c not in df.columns]
    if missing:
        raise RunError(f"{path} lacks the column(s) {', '.join(missing)}")
    return df


@dataclass(frozen=True, eq=False)
class NetworkTables:
    """Junctions and directed edges with integer indices (positions in the arrays)."""

    junction_ids: np.ndarray
    junction_xy: np.ndarray
    edge_ids: np.ndarray
    edge_from: np.ndarray
    edge_to: np.ndarray
    edge_length_m: np.ndarray
    edge_data_length_m: np.ndarray
    conn_from: np.ndarray
    conn_to: np.ndarray
    source: str = ""

    @cached_property
    def edge_index(self) -> dict[str, int]:
        return {e: i for i, e in enumerate(self.edge_ids)}

    @cached_property
    def junction_index(self) -> dict[str, int]:
        return {j: i for i, j in enumerate(self.junction_ids)}

    def edges(self, ids, what: str = "route") -> np.ndarray:
        """Edge indices of ``ids``; :class:`RunError` naming the first unknown edge."""
        idx = self.edge_index
        try:
            return np.array([idx[e] for e in ids], dtype=np.int64)
        except KeyError as exc:
            raise RunError(f"{what}: edge {exc.args[0]} is not in {self.source}/edges.csv "
                           "(was the run made on another network?)") from None

    @property
    def n_junctions(self) -> int:
        return len(self.junction_ids)

    @cached_property
    def junction_distance_m(self) -> np.ndarray:
        """L_s: all-pairs shortest junction-to-junction distance (m), shortest parallel edge,
        turn restrictions ignored — as the planner's model."""
        n = self.n_junctions
        df = pd.DataFrame({"f": self.edge_from, "t": self.edge_to, "w": self.edge_length_m})
        df = df[df.f != df.t].groupby(["f", "t"], as_index=False)["w"].min()
        g = sp.csr_matrix((df.w.to_numpy(), (df.f.to_numpy(), df.t.to_numpy())), shape=(n, n))
        return dijkstra(g, directed=True)

    def shortest_route(self, origin_edge: int, dest_edge: int) -> tuple[np.ndarray, float]:
        """Shortest drivable walk from ``origin_edge`` to ``dest_edge`` over the connections
        (both edges included whole), and its length (m)."""
        n = len(self.edge_ids)
        g = sp.csr_matrix((self.edge_length_m[self.conn_to], (self.conn_from, self.conn_to)),
                          shape=(n, n))
        dist, pred = dijkstra(g, directed=True, indices=origin_edge, return_predecessors=True)
        if not np.isfinite(dist[dest_edge]):
            raise RunError(f"no drivable route from {self.edge_ids[origin_edge]} to "
                           f"{self.edge_ids[dest_edge]} in {self.source}")
        route = [dest_edge]
        while route[-1] != origin_edge:
            route.append(int(pred[route[-1]]))
        route.reverse()
        return np.array(route), float(self.edge_length_m[route].sum())


def load_network_tables(directory: str | Path | None = None,
                        purpose: str = "this figure") -> NetworkTables:
    """Read ``junctions.csv``, ``edges.csv`` and ``connections.csv`` from ``directory``
    (default ``build/shenzhen``)."""
    d = Path(directory) if directory else DEFAULT_NETWORK_DIR
    jun = read_table(d / "junctions.csv", purpose)
    edg = read_table(d / "edges.csv", purpose)
    con = read_table(d / "connections.csv", purpose)
    jidx = {j: i for i, j in enumerate(jun["id"].astype(str))}
    eidx = {e: i for i, e in enumerate(edg["id"].astype(str))}
    try:
        ef = np.array([jidx[j] for j in edg["from"].astype(str)])
        et = np.array([jidx[j] for j in edg["to"].astype(str)])
    except KeyError as exc:
        raise RunError(f"{d / 'edges.csv'}: junction {exc.args[0]} is not in junctions.csv") from None
    try:
        cf = np.array([eidx[e] for e in con["from_edge"].astype(str)], dtype=np.int64)
        ct = np.array([eidx[e] for e in con["to_edge"].astype(str)], dtype=np.int64)
    except KeyError as exc:
        raise RunError(f"{d / 'connections.csv'}: edge {exc.args[0]} is not in edges.csv") from None
    return NetworkTables(
        junction_ids=jun["id"].astype(str).to_numpy(),
        junction_xy=jun[["x_m", "y_m"]].to_numpy(float),
        edge_ids=edg["id"].astype(str).to_numpy(), edge_from=ef, edge_to=et,
        edge_length_m=edg["length_m"].to_numpy(float),
        edge_data_length_m=edg["data_length_m"].to_numpy(float),
        conn_from=cf, conn_to=ct, source=str(d))


@dataclass(frozen=True, eq=False)
class OdShare:
    """The spatial demand pattern: λ^t(i, j) = rate_per_s(t) · share(i, j)."""

    origin: np.ndarray  # junction indices
    destination: np.ndarray
    share: np.ndarray


def load_od_share(net: NetworkTables, directory: str | Path | None = None,
                  purpose: str = "the route map") -> OdShare:
    """``od_share.csv`` of the demand build (default ``build/demand``), on ``net``'s indices."""
    d = Path(directory) if directory else DEFAULT_DEMAND_DIR
    path = d / "od_share.csv"
    df = read_table(path, purpose)
    idx = net.junction_index
    o = df["origin"].astype(str).map(idx)
    t = df["destination"].astype(str).map(idx)
    bad = o.isna() | t.isna()
    if bad.all() and len(df):
        raise RunError(f"{path}: none of its junctions is in {net.source}/junctions.csv")
    if bad.any():
        log.warning("%s: %d OD pairs name junctions not in the network; ignored", path, bad.sum())
    return OdShare(o[~bad].to_numpy(np.int64), t[~bad].to_numpy(np.int64),
                   df["share"][~bad].to_numpy(float))


def attraction_per_s(net: NetworkTables, od: OdShare, rate_per_s: float, origin: int,
                     dest: int) -> np.ndarray:
    """λ_Att(i) for every junction i, trip O → D (requests per second), as the paper's §II-B:
    Σ_j λ(i,j)·(L_s(O,D) + L_s(i,j)) / (2·L_p), L_p = min(L_s(O,i)+L_s(i,j)+L_s(j,D),
    L_s(O,i)+L_s(i,D)+L_s(D,j)); pairs i → i and unreachable pairs contribute nothing."""
    dist = net.junction_distance_m
    i, j = od.origin, od.destination
    keep = (i != j) & (od.share > 0)
    i, j, lam = i[keep], j[keep], od.share[keep] * rate_per_s
    l_ij = dist[i, j]
    l_p = dist[origin, i] + np.minimum(l_ij + dist[j, dest], dist[i, dest] + dist[dest, j])
    ok = np.isfinite(l_p) & (l_p > 0) & np.isfinite(l_ij)
    ratio = np.zeros_like(l_p)
    ratio[ok] = (dist[origin, dest] + l_ij[ok]) / (2.0 * l_p[ok])
    return np.bincount(i, weights=lam * ratio, minlength=net.n_junctions)
