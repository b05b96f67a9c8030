"""Reading trip records and the OD grid, and the filters that clean the records."""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from cosim.demand.config import SECONDS_PER_DAY, DemandError, TripFilters
from cosim.demand.spatial import OFF_NETWORK, JunctionSnapper

TRIPS_FILE = "taxi-price.csv"
OD_GRID_FILE = "taxi_od_grid.csv"

# taxi-price.csv column → our name
TRIP_COLUMNS = {"Stime": "pickup", "Etime": "dropoff", "Lng": "origin_lon", "Lat": "origin_lat",
                "ELng": "destination_lon", "ELat": "destination_lat", "distance": "distance_m"}
OD_GRID_COLUMNS = ("SLONCOL", "SLATCOL", "ELONCOL", "ELATCOL", "VehicleNum")

QUALITY_REASONS = ("distance_below_min", "distance_above_max", "duration_below_min",
                   "duration_above_max", "speed_below_min", "speed_above_max")
AREA_REASONS = ("origin_outside_network", "destination_outside_network", "same_junction")


def read_columns(path: Path, columns) -> pd.DataFrame:
    """The named columns of a CSV file; a clear error for a missing file or column."""
    path = Path(path)
    if path.is_dir():
        raise DemandError(f"CSV file {path} is a directory: expected a CSV file")
    if not path.is_file():
        raise DemandError(f"CSV file {path} not found")
    try:
        frame = pd.read_csv(path, dtype=str, keep_default_na=False)
    except pd.errors.EmptyDataError:
        raise DemandError(f"CSV file {path} is empty: expected a header line with the columns "
                          f"{', '.join(columns)}") from None
    except UnicodeDecodeError as exc:
        raise DemandError(f"CSV file {path} is not UTF-8 text ({_first_non_utf8(path, exc)}): "
                          "expected a UTF-8 CSV file (convert it, e.g. iconv -f LATIN1 -t "
                          "UTF-8)") from None
    except pd.errors.ParserError as exc:
        raise DemandError(f"{path} is not a readable CSV file: {exc}") from exc
    missing = [c for c in columns if c not in frame.columns]
    if missing:
        found = ", ".join(frame.columns)
        hint = ""
        if len(frame.columns) == 1:
            sep = next((s for s in (";", "\t", "|") if s in frame.columns[0]), None)
            if sep is not None:
                hint = (f" (the header is one column holding {sep!r}: a {sep!r}-separated "
                        "file; expected ',' between columns)")
        raise DemandError(f"{path.name} has no column {missing[0]!r}; expected columns "
                          f"{', '.join(columns)}; found {found}{hint}")
    return frame[list(columns)]


def _first_non_utf8(path: Path, exc: UnicodeDecodeError) -> str:
    """Where a file stops being UTF-8 (pandas reads in chunks: its offset is the chunk's)."""
    try:
        path.read_bytes().decode("utf-8")
    except UnicodeDecodeError as whole:
        exc = whole
    except OSError:
        pass
    return f"byte 0x{exc.object[exc.start]:02x} at offset {exc.start}"


def _first_bad(values: pd.Series, bad: np.ndarray, column: str, path: Path, expected: str):
    row = int(np.flatnonzero(bad)[0])
    return DemandError(f"{path.name} column {column!r}, data row {row + 1}: "
                       f"{values.iloc[row]!r} is not {expected}")


def parse_numbers(values: pd.Series, column: str, path: Path) -> np.ndarray:
    """A text column as floats; an error names the first cell that is not a number."""
    out = pd.to_numeric(values.str.strip(), errors="coerce").to_numpy(float)
    bad = ~np.isfinite(out)
    if bad.any():
        raise _first_bad(values, bad, column, path, "a number")
    return out


def parse_times(values: pd.Series, column: str, path: Path) -> pd.Series:
    """A text column of date-times (or clock times) as datetime64; an error names a bad cell."""
    with warnings.catch_warnings():  # "could not infer format" for clock times: harmless
        warnings.simplefilter("ignore", UserWarning)
        out = pd.to_datetime(values.str.strip(), errors="coerce")
    bad = out.isna().to_numpy()
    if bad.any():
        raise _first_bad(values, bad, column, path,
                         "a date-time (expected e.g. '2020-01-20 08:15:00' or '08:15:00')")
    return out


def time_of_day_s(times: pd.Series) -> np.ndarray:
    """Seconds after midnight of each date-time."""
    return ((times - times.dt.normalize()).dt.total_seconds().to_numpy() % SECONDS_PER_DAY)


def read_trip_records(path: Path) -> pd.DataFrame:
    """``taxi-price.csv`` as pickup_s (time of day), duration_s, distance_m and the two ends."""
    raw = read_columns(path, TRIP_COLUMNS)
    pickup = parse_times(raw["Stime"], "Stime", path)
    dropoff = parse_times(raw["Etime"], "Etime", path)
    out = pd.DataFrame({"pickup_s": time_of_day_s(pickup),
                        "duration_s": (dropoff - pickup).dt.total_seconds().to_numpy()})
    for col in ("Lng", "Lat", "ELng", "ELat", "distance"):
        out[TRIP_COLUMNS[col]] = parse_numbers(raw[col], col, path)
    return out


def read_od_grid(path: Path) -> pd.DataFrame:
    """``taxi_od_grid.csv``: integer cell columns/rows of both ends and a trip count ≥ 0."""
    raw = read_columns(path, OD_GRID_COLUMNS)
    out = pd.DataFrame({c: parse_numbers(raw[c], c, path) for c in OD_GRID_COLUMNS})
    for c in OD_GRID_COLUMNS:
        bad = (out[c] != np.round(out[c])).to_numpy() | (out[c] < 0).to_numpy()
        if bad.any():
            raise _first_bad(raw[c], bad, c, path, "a whole number ≥ 0")
    return out.astype(int)


@dataclass(frozen=True)
class FilterReport:
    """How many records were read and kept, and how many each test dropped (in test order)."""

    trips_read: int
    dropped: dict[str, int]
    profile_trips: int  # passed the distance, duration and speed tests
    trips_kept: int  # ... and start and end on distinct junctions of the network

    def to_dict(self) -> dict:
        return {"trips_read": self.trips_read, "trips_dropped": dict(self.dropped),
                "profile_trips": self.profile_trips, "trips_kept": self.trips_kept}


def reason_labels(filters: TripFilters) -> dict[str, str]:
    """A readable label for each drop reason, with its threshold."""
    f = filters
    return {
        "distance_below_min": f"distance < {f.min_distance_m:g} m",
        "distance_above_max": f"distance > {f.max_distance_m / 1000:g} km",
        "duration_below_min": f"duration < {f.min_duration_s:g} s",
        "duration_above_max": f"duration > {f.max_duration_s / 3600:g} h",
        "speed_below_min": f"speed < {f.min_speed_mps:g} m/s",
        "speed_above_max": f"speed > {f.max_speed_mps:.1f} m/s",
        "origin_outside_network": f"pickup > {f.max_snap_m:g} m from a junction",
        "destination_outside_network": f"drop-off > {f.max_snap_m:g} m from a junction",
        "same_junction": "pickup and drop-off snap to one junction",
        "outside_time_window": "pickup outside the scenario's hours",
        "origin_edge_not_on_network": "pickup edge not on the network",
        "destination_edge_not_on_network": "drop-off edge not on the network",
        "same_edge": "pickup and drop-off on one edge",
        "not_one_taxi_ride": "person whose plan is not one taxi ride",
        "origin_no_taxi_edge_within_max_snap_m": f"pickup > {f.max_snap_m:g} m from an edge a "
                                                 "taxi can use",
        "destination_no_taxi_edge_within_max_snap_m": f"drop-off > {f.max_snap_m:g} m from an "
                                                      "edge a taxi can use",
        "after_last_step": "pickup after the last step began (within the duration)",
    }


def drop_lines(dropped: dict[str, int], filters: TripFilters) -> list[str]:
    """One line per drop reason: count and readable label."""
    labels = reason_labels(filters)
    return [f"dropped {n:>6,}  {labels.get(reason, reason)}" for reason, n in dropped.items()]


def drop_cascade(tests: list[tuple[str, np.ndarray]], alive: np.ndarray) -> dict[str, int]:
    """Apply the tests in order to ``alive`` (in place); count the trips each one drops."""
    dropped = {}
    for reason, fails in tests:
        hit = alive & fails
        dropped[reason] = int(hit.sum())
        alive &= ~hit
    return dropped


def snap_ends(frame: pd.DataFrame, snapper: JunctionSnapper,
              alive: np.ndarray) -> tuple[np.ndarray, np.ndarray, dict[str, int]]:
    """Origin and destination junctions of ``frame``'s trips; drops off-network and O = D trips."""
    origin = snapper.snap(frame.origin_lon, frame.origin_lat)
    destination = snapper.snap(frame.destination_lon, frame.destination_lat)
    dropped = drop_cascade([("origin_outside_network", origin == OFF_NETWORK),
                        ("destination_outside_network", destination == OFF_NETWORK),
                        ("same_junction", origin == destination)], alive)
    return origin, destination, dropped


def clean_trips(trips: pd.DataFrame, filters: TripFilters,
                snapper: JunctionSnapper) -> tuple[pd.DataFrame, pd.DataFrame, FilterReport]:
    """(profile trips, kept trips with origin/destination junctions, report).

    Profile trips pass the distance, duration and speed tests wherever they are; kept trips
    also start and end on two distinct network junctions.
    """
    f = filters
    d, t = trips.distance_m.to_numpy(), trips.duration_s.to_numpy()
    with np.errstate(divide="ignore", invalid="ignore"):
        v = np.where(t > 0, d / np.where(t > 0, t, 1.0), np.inf)
    alive = np.ones(len(trips), dtype=bool)
    dropped = drop_cascade([
        ("distance_below_min", d < f.min_distance_m),
        ("distance_above_max", d > f.max_distance_m),
        ("duration_below_min", t < f.min_duration_s),
        ("duration_above_max", t > f.max_duration_s),
        ("speed_below_min", v < f.min_speed_mps),
        ("speed_above_max", v > f.max_speed_mps),
    ], alive)
    profile = trips[alive]
    if profile.empty:
        raise DemandError(f"none of the {len(trips)} trip records passes the distance, duration "
                          f"and speed filters ({f})")
    origin, destination, area = snap_ends(trips, snapper, alive)
    dropped.update(area)
    if not alive.any():
        raise DemandError(
            f"all {len(profile)} trips that pass the distance/duration/speed filters start or "
            f"end outside the network (farther than max_snap_m = {f.max_snap_m:g} m from a "
            f"junction of {snapper.net.source}) or on one junction; do the records and the "
            "network cover the same area?")
    kept = trips[alive].assign(origin=origin[alive], destination=destination[alive])
    report = FilterReport(len(trips), dropped, len(profile), len(kept))
    return profile, kept, report
