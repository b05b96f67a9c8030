"""Snapping lon/lat points and OD-grid cells to network junctions.

Points go to the nearest junction by a k-d tree over the network's projected metres, if it is
within ``max_snap_m``. A grid cell's trips are spread evenly over the junctions inside the
cell; a cell without junctions goes to the junction nearest its centre if that is within
``max_snap_m``, and is off the network otherwise.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd
import scipy.sparse as sp
from scipy.spatial import cKDTree

from cosim.demand.config import DemandError, GridSpec
from sumo_net.network import Network

OFF_NETWORK = -1


class JunctionSnapper:
    """Nearest network junction to lon/lat points, within ``max_snap_m`` metres."""

    def __init__(self, net: Network, max_snap_m: float, projected: bool = False) -> None:
        self.projected = projected  #: points are network x/y metres, not lon/lat
        if not projected and not net.has_georef:
            raise DemandError(f"network {net.source} has no geo-reference; lon/lat demand data "
                              "cannot be placed on it")
        self.net = net
        self.max_snap_m = float(max_snap_m)
        self._tree = cKDTree(net.junction_xy)

    def snap(self, lon, lat) -> np.ndarray:
        """Junction index of each point, or ``OFF_NETWORK`` (−1) beyond ``max_snap_m``."""
        lon, lat = np.asarray(lon, float), np.asarray(lat, float)
        if lon.size == 0:
            return np.zeros(0, dtype=int)
        x, y = (lon, lat) if self.projected else self.net.lonlat_to_xy(lon, lat)
        x, y = np.asarray(x, float), np.asarray(y, float)
        finite = np.isfinite(x) & np.isfinite(y)  # beyond the projection's domain: off it
        dist = np.full(len(x), np.inf)
        idx = np.full(len(x), OFF_NETWORK)
        if finite.any():
            dist[finite], idx[finite] = self._tree.query(np.column_stack([x[finite],
                                                                          y[finite]]))
        return np.where(dist <= self.max_snap_m, idx, OFF_NETWORK).astype(int)


@dataclass(frozen=True)
class CellWeights:
    """How each OD-grid cell's trips spread over junctions.

    ``matrix[c, j]`` is the share of cell ``cells[c]``'s trips placed at junction j (each row
    sums to 1, or is empty for a cell off the network). ``cells`` holds (column, row) pairs.
    """

    cells: np.ndarray  # shape (n_cells, 2)
    matrix: sp.csr_matrix  # shape (n_cells, n_junctions)

    @property
    def on_network(self) -> np.ndarray:
        return np.diff(self.matrix.indptr) > 0


def cell_weights(cells: np.ndarray, snapper: JunctionSnapper, grid: GridSpec) -> CellWeights:
    """Spread of each cell (column, row) over the network's junctions (see module docstring)."""
    net = snapper.net
    cells = np.asarray(cells, dtype=int).reshape(-1, 2)
    jcol, jrow = grid.cell_of(net.junction_lonlat[:, 0], net.junction_lonlat[:, 1])
    junction_cells = pd.DataFrame({"col": jcol, "row": jrow, "j": np.arange(net.n_junctions)})
    wanted = pd.DataFrame({"col": cells[:, 0], "row": cells[:, 1], "c": np.arange(len(cells))})
    inside = wanted.merge(junction_cells, on=["col", "row"])
    inside["w"] = 1.0 / inside.groupby("c").j.transform("size")
    empty = np.setdiff1d(np.arange(len(cells)), inside.c.to_numpy())
    lon, lat = grid.centre_of(cells[empty, 0], cells[empty, 1])
    nearest = snapper.snap(lon, lat)
    near = nearest != OFF_NETWORK
    rows = np.concatenate([inside.c.to_numpy(), empty[near]])
    cols = np.concatenate([inside.j.to_numpy(), nearest[near]])
    vals = np.concatenate([inside.w.to_numpy(), np.ones(near.sum())])
    matrix = sp.csr_matrix((vals, (rows, cols)), shape=(len(cells), net.n_junctions))
    return CellWeights(cells, matrix)
