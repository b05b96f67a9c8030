"""λ^t(i, j): Poisson request rates between network junctions per time slot.

The spatial pattern comes from the OD grid (whole fleet, one day, no times), the time-of-day
profile from the pickup times of the trip records; λ is their product, so the pattern is the
same in every slot: λ^t(i, j) = r_t · s(i, j), with Σ s = 1 and r_t the slot's total rate.
"""

from __future__ import annotations

import dataclasses
import json
import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd
import scipy
import scipy.sparse as sp

from cosim.demand.config import (
    SECONDS_PER_DAY,
    SECONDS_PER_HOUR,
    DemandConfig,
    DemandError,
    GridSpec,
    Scenario,
    clock,
)
from cosim.demand.records import (
    OD_GRID_FILE,
    TRIPS_FILE,
    clean_trips,
    read_od_grid,
    read_trip_records,
)
from cosim.demand.spatial import JunctionSnapper, cell_weights
from sumo_net import cache
from sumo_net.data import data_dir, read_provenance, verified_file
from sumo_net.network import Network
from sumo_net.shortest import DistanceTable, PathSettings

log = logging.getLogger(__name__)

SHARE_CSV = "od_share.csv"
SLOTS_CSV = "slots.csv"
PROVENANCE_JSON = "rates.json"
DEFAULT_CONFIG = DemandConfig()
SPREADING = ("a grid cell's trips are spread evenly over the junctions inside it; a cell with "
             "no junction goes to the junction nearest its centre if within max_snap_m, "
             "else it is off the network")


# what a kept demand model is computed by: a change to any of them is a new cache key
_MODEL_SOURCES = (*(Path(__file__).resolve().parent / name
                    for name in ("rates.py", "records.py", "spatial.py", "config.py")),
                  *(Path(__file__).resolve().parents[2] / "sumo_net" / name
                    for name in ("network.py", "data.py")))
_MODEL_ARRAYS = ("junction_ids", "share_data", "share_indices", "share_indptr", "pickup_s",
                 "provenance")


def _canonical(share) -> sp.csr_matrix:
    m = sp.csr_matrix(share, dtype=float)
    m.sum_duplicates()  # also sorts the indices: a fixed order for sampling
    return m


@dataclass(frozen=True, eq=False)
class RateTable:
    """λ^t(i, j) in requests per second for the slots of one scenario.

    ``share`` (n_junctions × n_junctions, Network junction indices, zero diagonal) sums to 1;
    ``slot_rate_per_s[t]`` is the total rate of slot t. Simulation time 0 is ``start_time_s``
    seconds after midnight; slot t covers [t·slot_length_s, (t + 1)·slot_length_s).
    """

    junction_ids: np.ndarray
    share: sp.csr_matrix
    slot_rate_per_s: np.ndarray
    slot_length_s: float
    start_time_s: float = 0.0
    provenance: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        share = _canonical(self.share)
        rates = np.asarray(self.slot_rate_per_s, dtype=float)
        object.__setattr__(self, "share", share)
        object.__setattr__(self, "slot_rate_per_s", rates)
        n = len(self.junction_ids)
        if share.shape != (n, n):
            raise DemandError(f"share has shape {share.shape}; expected ({n}, {n}), one row and "
                              "column per junction")
        if rates.ndim != 1 or len(rates) == 0:
            raise DemandError(f"slot_rate_per_s has shape {rates.shape}; expected one rate per "
                              "slot, at least one slot")
        bad = np.flatnonzero(~np.isfinite(rates) | (rates < 0))
        if len(bad):
            raise DemandError(f"slot_rate_per_s[{bad[0]}] = {rates[bad[0]]:g}; rates are "
                              "requests per second, finite and ≥ 0")
        if not (np.isfinite(share.data).all() and (share.data >= 0).all()):
            raise DemandError("share has a negative or non-finite entry; expected shares ≥ 0")
        if share.diagonal().any():
            raise DemandError("share has trips from a junction to itself; expected a zero "
                              "diagonal")
        if abs(share.sum() - 1) > 1e-6:
            raise DemandError(f"share sums to {share.sum():.9g}; expected 1")
        if not self.slot_length_s > 0:
            raise DemandError(f"slot_length_s = {self.slot_length_s:g}; expected > 0")

    @property
    def n_junctions(self) -> int:
        return len(self.junction_ids)

    @property
    def n_slots(self) -> int:
        return len(self.slot_rate_per_s)

    @property
    def duration_s(self) -> float:
        return self.n_slots * self.slot_length_s

    def slot_of(self, time_s: float) -> int:
        """The slot holding simulation time ``time_s``."""
        if not 0 <= time_s < self.duration_s:
            raise DemandError(f"time_s = {time_s:g} is outside the rate table's slots; expected "
                              f"0 ≤ time_s < {self.duration_s:g}")
        return int(time_s // self.slot_length_s)

    def _check_slot(self, slot: int) -> None:
        if not 0 <= slot < self.n_slots:
            raise DemandError(f"slot = {slot}; expected 0 ≤ slot < {self.n_slots}")

    def matrix(self, slot: int) -> sp.csr_matrix:
        """λ of one slot: CSR (n_junctions × n_junctions), requests per second.

        A new data array each call; the index arrays are shared with ``share`` (cheap for the
        ~2 million Shenzhen pairs), so do not modify them in place.
        """
        self._check_slot(slot)
        s = self.share
        return sp.csr_matrix((s.data * self.slot_rate_per_s[slot], s.indices, s.indptr),
                             shape=s.shape, copy=False)

    def total_rate_per_s(self, slot: int) -> float:
        self._check_slot(slot)
        return float(self.slot_rate_per_s[slot])

    def requests_per_hour(self) -> np.ndarray:
        """Expected requests in each (whole or partial) hour of the table."""
        per_slot = self.slot_rate_per_s * self.slot_length_s
        hour = (np.arange(self.n_slots) * self.slot_length_s // SECONDS_PER_HOUR).astype(int)
        return np.bincount(hour, weights=per_slot)

    def slot_frame(self) -> pd.DataFrame:
        """One row per slot: start (simulation s), clock time, total rate."""
        start = np.arange(self.n_slots) * self.slot_length_s
        return pd.DataFrame({
            "slot": np.arange(self.n_slots),
            "start_s": start,
            "time_of_day": [clock(self.start_time_s + s) for s in start],
            "rate_per_s": self.slot_rate_per_s,
        })

    def write(self, directory: Path) -> None:
        """Write od_share.csv, slots.csv and rates.json (provenance) into ``directory``."""
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        coo = self.share.tocoo()
        pd.DataFrame({"origin": self.junction_ids[coo.row],
                      "destination": self.junction_ids[coo.col],
                      "share": coo.data}).to_csv(directory / SHARE_CSV, index=False,
                                                 float_format="%.9e")
        self.slot_frame().to_csv(directory / SLOTS_CSV, index=False, float_format="%.9e")
        meta = {"slot_length_s": self.slot_length_s, "start_time_s": self.start_time_s,
                "rate_definition": "lambda_t(i,j) = slots.rate_per_s[t] * od_share.share(i,j)",
                **self.provenance}
        (directory / PROVENANCE_JSON).write_text(json.dumps(meta, indent=2) + "\n")

    @classmethod
    def read(cls, directory: Path, net: Network) -> RateTable:
        """A table written by :meth:`write`, indexed by ``net``'s junctions."""
        directory = Path(directory)
        for name in (SHARE_CSV, SLOTS_CSV, PROVENANCE_JSON):
            if not (directory / name).is_file():
                raise DemandError(f"rate table file {name} not found in {directory} "
                                  "(run `python -m cosim.demand build`)")
        meta = json.loads((directory / PROVENANCE_JSON).read_text())
        shares = pd.read_csv(directory / SHARE_CSV, dtype={"origin": str, "destination": str})
        slots = pd.read_csv(directory / SLOTS_CSV)
        idx = {}
        for col in ("origin", "destination"):
            idx[col] = shares[col].map(net.junction_index)
            if idx[col].isna().any():
                row = int(np.flatnonzero(idx[col].isna())[0])
                raise DemandError(f"{SHARE_CSV} data row {row + 1}: {col} junction "
                                  f"{shares[col].iloc[row]!r} is not in network {net.source}")
        bad = np.flatnonzero(slots["rate_per_s"].to_numpy(float) < 0)
        if len(bad):
            raise DemandError(f"{SLOTS_CSV} slot {bad[0]}: rate_per_s = "
                              f"{slots['rate_per_s'].iloc[bad[0]]:g}; rates must be ≥ 0")
        n = net.n_junctions
        share = sp.csr_matrix((shares["share"].to_numpy(float),
                               (idx["origin"].to_numpy(int), idx["destination"].to_numpy(int))),
                              shape=(n, n))
        provenance = {k: v for k, v in meta.items()
                      if k not in ("slot_length_s", "start_time_s", "rate_definition")}
        return cls(net.junction_ids, share, slots["rate_per_s"].to_numpy(float),
                   float(meta["slot_length_s"]), float(meta["start_time_s"]), provenance)


@dataclass(frozen=True, eq=False)
class DemandModel:
    """Where trips go (``share`` over junction pairs) and when (pickup times of day)."""

    junction_ids: np.ndarray
    share: sp.csr_matrix
    profile_pickup_s: np.ndarray
    provenance: dict = field(default_factory=dict)

    def slot_profile(self, scenario: Scenario) -> np.ndarray:
        """Trip records starting in each of the scenario's slots (by time of day)."""
        length = scenario.slot_length_s
        n_bins = round(SECONDS_PER_DAY / length)
        counts = np.bincount((self.profile_pickup_s // length).astype(int) % n_bins,
                             minlength=n_bins)
        first = round(scenario.start_time_s / length)
        return counts[(first + np.arange(scenario.n_slots)) % n_bins]

    def _table(self, scenario: Scenario, rates: np.ndarray, kind: str, **extra) -> RateTable:
        prov = {**self.provenance, "kind": kind, "scenario": dataclasses.asdict(scenario), **extra}
        return RateTable(self.junction_ids, self.share, rates, scenario.slot_length_s,
                         scenario.start_time_s, prov)

    def rates(self, scenario: Scenario) -> RateTable:
        """λ for a scenario: each hour's total from the schedule, its slots shaped like the
        records' pickups within that hour."""
        counts = self.slot_profile(scenario).reshape(scenario.n_hours, -1).astype(float)
        per_hour = counts.sum(axis=1)
        fractions = np.ones_like(counts)
        if scenario.slots_per_hour > 1:
            for h, (n, r) in enumerate(zip(per_hour, scenario.hourly_requests, strict=True)):
                if n == 0 and r > 0:
                    start = scenario.start_time_s + h * SECONDS_PER_HOUR
                    raise DemandError(
                        f"no trip record starts between {clock(start)} and "
                        f"{clock(start + SECONDS_PER_HOUR)}, so hour {h} of the schedule "
                        f"({r:g} requests) cannot be spread over its slots; use 60-min slots")
            fractions = np.divide(counts, per_hour[:, None], out=np.zeros_like(counts),
                                  where=per_hour[:, None] > 0)
        hourly = np.asarray(scenario.hourly_requests)[:, None]
        rates = (hourly * fractions / scenario.slot_length_s).ravel()
        return self._table(scenario, rates, "requests")

    def background_rates(self, scenario: Scenario, vehicles_per_hour: float) -> RateTable:
        """Private-car trip rates: mean ``vehicles_per_hour`` over the scenario, shaped slot by
        slot like the records' pickups (the schedule's request numbers play no part)."""
        if not (np.isfinite(vehicles_per_hour) and vehicles_per_hour >= 0):
            raise DemandError(f"vehicles_per_hour = {vehicles_per_hour:g}; expected ≥ 0")
        counts = self.slot_profile(scenario).astype(float)
        if counts.sum() == 0:
            raise DemandError(f"no trip record starts within the scenario's hours (from "
                              f"{clock(scenario.start_time_s)}); no time profile to follow")
        rates = vehicles_per_hour / SECONDS_PER_HOUR * counts / counts.mean()
        return self._table(scenario, rates, "background", vehicles_per_hour=vehicles_per_hour)


def _unique_cells(ends: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``np.unique(ends, axis=0, return_inverse=True)`` of (column, row) pairs; for whole
    numbers ≥ 0 as a 1-D unique of one key per pair (col · (max row + 1) + row sorts as the
    pairs do), which is many times faster than unique over rows."""
    if len(ends) and np.issubdtype(ends.dtype, np.integer) and ends.min() >= 0:
        span = int(ends[:, 1].max()) + 1
        if int(ends[:, 0].max()) < np.iinfo(np.int64).max // span:
            keys, inverse = np.unique(ends[:, 0].astype(np.int64) * span + ends[:, 1],
                                      return_inverse=True)
            cells = np.column_stack([keys // span, keys % span]).astype(ends.dtype)
            return cells, inverse
    return np.unique(ends, axis=0, return_inverse=True)


def od_share(od: pd.DataFrame, snapper: JunctionSnapper,
             grid: GridSpec) -> tuple[sp.csr_matrix, dict]:
    """Junction-pair share of the OD grid's trips inside the network, and a report."""
    ends = np.vstack([od[["SLONCOL", "SLATCOL"]].to_numpy(), od[["ELONCOL", "ELATCOL"]].to_numpy()])
    cells, inverse = _unique_cells(ends)
    o_cell, d_cell = np.split(inverse.ravel(), 2)
    weights = cell_weights(cells, snapper, grid)
    on = weights.on_network
    count = od["VehicleNum"].to_numpy(float)
    keep = on[o_cell] & on[d_cell]
    n_cells = len(cells)
    cell_od = sp.csr_matrix((count[keep], (o_cell[keep], d_cell[keep])), shape=(n_cells, n_cells))
    pairs = (weights.matrix.T @ cell_od @ weights.matrix).tocoo()
    off_diag = pairs.row != pairs.col
    same = float(pairs.data[~off_diag].sum())
    n = snapper.net.n_junctions
    share = sp.csr_matrix((pairs.data[off_diag], (pairs.row[off_diag], pairs.col[off_diag])),
                          shape=(n, n))
    used = float(share.sum())
    total = float(count.sum())
    if used <= 0:
        raise DemandError(f"none of the OD grid's {total:,.0f} trips starts and ends on two "
                          f"junctions of network {snapper.net.source} (cells farther than "
                          f"max_snap_m = {snapper.max_snap_m:g} m from it are off the network)")
    report = {
        "grid_cell_pairs": len(od),
        "grid_trips": total,
        "grid_trips_dropped": {
            "origin_cell_off_network": float(count[~on[o_cell]].sum()),
            "destination_cell_off_network": float(count[on[o_cell] & ~on[d_cell]].sum()),
            "same_junction": same,
        },
        "grid_trips_used": used,
        "grid_share_inside_network": used / total if total else 0.0,
        "grid_cells_on_network": int(on.sum()),
        "od_pairs": int(share.nnz),
    }
    return share / used, report


def _file_provenance(directory: Path, names: tuple[str, ...]) -> list[dict]:
    entries = read_provenance(directory)
    return [{"file": n, "sha256": entries[n].sha256, "origin": entries[n].origin} for n in names]


def estimate_demand(net: Network, data: Path | None = None,
                    config: DemandConfig = DEFAULT_CONFIG) -> DemandModel:
    """The demand model from ``taxi-price.csv`` and ``taxi_od_grid.csv`` (checked by sha256),
    kept on disk (:mod:`sumo_net.cache`) for the next run on the same data, network and
    configuration."""
    directory = data_dir(data)
    trips_path = verified_file(TRIPS_FILE, directory)
    od_path = verified_file(OD_GRID_FILE, directory)
    # PROVENANCE.md names the sha256 that verified_file has just checked both files against
    entry = cache.key(directory / "PROVENANCE.md", net.junction_ids,
                      net.junction_xy, net.proj_params, tuple(net.offset_m),
                      repr(config.filters), repr(config.grid), *_MODEL_SOURCES, _library_versions(),
                      str(directory), net.source)
    found = cache.load("demand-model", entry, _MODEL_ARRAYS)
    if found is not None:
        try:
            return _kept_model(net, found)
        except Exception as exc:  # a damaged entry: estimate again (and keep it whole)
            log.warning("kept demand model %s unreadable (%s); estimating it again", entry, exc)
    model = _estimate(net, directory, trips_path, od_path, config)
    cache.save("demand-model", entry, {
        "junction_ids": net.junction_ids.astype(str), "share_data": model.share.data,
        "share_indices": model.share.indices, "share_indptr": model.share.indptr,
        "pickup_s": model.profile_pickup_s, "provenance": np.array(json.dumps(model.provenance))})
    return model


def _kept_model(net: Network, found: dict[str, np.ndarray]) -> DemandModel:
    if not np.array_equal(found["junction_ids"], net.junction_ids.astype(str)):
        raise ValueError("its junctions are not the network's")
    provenance = json.loads(str(found["provenance"]))
    share = sp.csr_matrix((np.array(found["share_data"]), np.array(found["share_indices"]),
                           np.array(found["share_indptr"])),
                          shape=(net.n_junctions, net.n_junctions))
    report = provenance["trip_records"]
    log.info("demand: %d of %d trip records kept, %d OD pairs (kept from an earlier run)",
             report["trips_kept"], report["trips_read"], provenance["od_grid"]["od_pairs"])
    return DemandModel(net.junction_ids, share, np.array(found["pickup_s"]), provenance)


def _library_versions() -> tuple[str, ...]:
    """The libraries the estimate runs on (projection included)."""
    import pyproj

    return (np.__version__, pd.__version__, scipy.__version__, pyproj.__version__,
            pyproj.proj_version_str)


def _estimate(net: Network, directory: Path, trips_path: Path, od_path: Path,
              config: DemandConfig) -> DemandModel:
    snapper = JunctionSnapper(net, config.filters.max_snap_m)
    profile, _kept, trip_report = clean_trips(read_trip_records(trips_path), config.filters,
                                              snapper)
    share, grid_report = od_share(read_od_grid(od_path), snapper, config.grid)
    log.info("demand: %d of %d trip records kept, %d OD pairs", trip_report.trips_kept,
             trip_report.trips_read, grid_report["od_pairs"])
    provenance = {
        "data_dir": str(directory),
        "files": _file_provenance(directory, (TRIPS_FILE, OD_GRID_FILE)),
        "network": net.source,
        "filters": dataclasses.asdict(config.filters),
        "grid": dataclasses.asdict(config.grid),
        "spreading": SPREADING,
        "time_profile": "pickup times of day of the trip records that pass the distance, "
                        "duration and speed filters (whole city, not only the network area)",
        "trip_records": trip_report.to_dict(),
        "od_grid": grid_report,
    }
    # as JSON reads it back from the cache (lists, not tuples), so both ways give the same model
    provenance = json.loads(json.dumps(provenance))
    return DemandModel(net.junction_ids, share, profile.pickup_s.to_numpy(), provenance)


def _junction_table(net: Network) -> DistanceTable:
    return DistanceTable(net.junction_graph, PathSettings().on_demand(net.n_edges))


def _pair_distances_km(table: DistanceTable, share: sp.csr_matrix) -> np.ndarray:
    """Shortest distance (km, from a junction-graph ``table``) of each stored pair of
    ``share``, in CSR order."""
    share = _canonical(share)
    rows = np.repeat(np.arange(share.shape[0]), np.diff(share.indptr))
    return np.asarray(table[rows, share.indices], dtype=float) / 1000.0


def without_short_rides(rates: RateTable, net: Network, min_ride_m: float) -> RateTable:
    """``rates`` with no requests between junctions closer than ``min_ride_m`` on the junction
    graph (or unreachable), the other pairs scaled up so every slot keeps its total rate: rides
    get longer, the number of requests stays. An ablation, not an estimate."""
    km = _pair_distances_km(_junction_table(net), rates.share)
    keep = np.isfinite(km) & (km * 1000.0 >= min_ride_m)
    s = rates.share
    kept = float(s.data[keep].sum())
    if kept == 0:
        raise DemandError(f"demand.min_ride_m = {min_ride_m:g} m leaves no OD pair with demand; "
                          "expected a distance shorter than the network's longest rides")
    share = sp.csr_matrix((np.where(keep, s.data, 0.0) / kept, s.indices, s.indptr),
                          shape=s.shape, copy=True)
    share.eliminate_zeros()  # in place: hence the copy, ``rates`` keeps its index arrays
    w = s.data[keep]
    prov = {**rates.provenance, "min_ride_m": min_ride_m, "kept_share": kept,
            "mean_ride_km": float(np.sum(w * km[keep]) / np.sum(w))}
    return RateTable(rates.junction_ids, share, rates.slot_rate_per_s, rates.slot_length_s,
                     rates.start_time_s, prov)


def trip_lengths(net: Network, share: sp.csr_matrix, data: Path | None = None,
                 config: DemandConfig = DEFAULT_CONFIG) -> dict:
    """How long the rides are, which decides how busy a fleet is: the shortest network
    distance (junction graph, km) of the model's OD pairs weighted by their share (mean and
    median), and of the trip records that start and end on the network, with those records'
    metered mean."""
    table = _junction_table(net)  # one table for the model's pairs and the records'
    model_km = _pair_distances_km(table, share)
    kept = clean_trips(read_trip_records(verified_file(TRIPS_FILE, data_dir(data))),
                       config.filters, JunctionSnapper(net, config.filters.max_snap_m))[1]
    records_km = np.asarray(table[kept.origin.to_numpy(), kept.destination.to_numpy()],
                            dtype=float) / 1000.0
    reached = np.isfinite(records_km)

    def weighted_median(x: np.ndarray, w: np.ndarray) -> float:
        order = np.argsort(x, kind="stable")
        cum = np.cumsum(w[order])
        return float(x[order][np.searchsorted(cum, 0.5 * cum[-1])])

    on = np.isfinite(model_km)
    w = _canonical(share).data[on]
    return {"model_mean_km": float(np.sum(w * model_km[on]) / np.sum(w)),
            "model_median_km": weighted_median(model_km[on], w),
            "records": int(reached.sum()),
            "records_mean_km": float(records_km[reached].mean()),
            "records_median_km": float(np.median(records_km[reached])),
            "records_metered_mean_km": float(kept.distance_m.to_numpy()[reached].mean() / 1000.0)}


def load_rates(net: Network, config: DemandConfig = DEFAULT_CONFIG,
               data: Path | None = None) -> RateTable:
    """λ for ``config.scenario``, estimated from the data directory (a few seconds)."""
    return estimate_demand(net, data, config).rates(config.scenario)
