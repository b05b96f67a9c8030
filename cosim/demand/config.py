"""Configuration of the demand model: trip filters, the OD grid and a scenario's schedule."""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields

import numpy as np

SECONDS_PER_HOUR = 3600.0
SECONDS_PER_DAY = 86400.0


class DemandError(ValueError):
    """Demand data, configuration or a rate table is missing, malformed or inconsistent."""


def _check_range(obj, low: str, high: str) -> None:
    lo, hi = getattr(obj, low), getattr(obj, high)
    if not lo < hi:
        raise DemandError(f"{low} = {lo:g} must be smaller than {high} = {hi:g}")


@dataclass(frozen=True)
class TripFilters:
    """Which trip records are kept. A trip is dropped for the first test it fails, in this order.

    Distance is the record's ``distance`` column (metres driven, from the GPS track); duration is
    drop-off time minus pickup time; speed is distance / duration.
    """

    min_distance_m: float = field(default=200.0, metadata={
        "help": "drop trips shorter than this (m); 0 m trips are meter errors"})
    max_distance_m: float = field(default=100_000.0, metadata={
        "help": "drop trips longer than this (m); Shenzhen is about 80 km across"})
    min_duration_s: float = field(default=60.0, metadata={
        "help": "drop trips shorter than this (s)"})
    max_duration_s: float = field(default=3 * 3600.0, metadata={
        "help": "drop trips longer than this (s); catches the ~24 h midnight artefacts"})
    min_speed_mps: float = field(default=1.0, metadata={
        "help": "drop trips slower on average than this (m/s): a meter left running"})
    max_speed_mps: float = field(default=120 / 3.6, metadata={
        "help": "drop trips faster on average than this (m/s): GPS jumps"})
    max_snap_m: float = field(default=300.0, metadata={
        "help": "drop trips whose pickup or drop-off is farther than this from a junction (m); "
                "an OD-grid cell without junctions goes to the one nearest its centre if closer"})

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if not (math.isfinite(value) and value >= 0):
                raise DemandError(f"{f.name} = {value!r} must be a finite number ≥ 0")
        _check_range(self, "min_distance_m", "max_distance_m")
        _check_range(self, "min_duration_s", "max_duration_s")
        _check_range(self, "min_speed_mps", "max_speed_mps")
        if self.max_snap_m <= 0:
            raise DemandError(f"max_snap_m = {self.max_snap_m:g} must be > 0")


@dataclass(frozen=True)
class GridSpec:
    """The OD grid of ``taxi_od_grid.csv`` (SPEC): column k covers lon in
    [lon_start + (k − ½)·delta_lon, lon_start + (k + ½)·delta_lon), rows likewise in lat."""

    lon_start: float = 113.75194
    lat_start: float = 22.447837
    lat_end: float = 22.864748  # only used for the reference latitude of delta_lon
    size_m: float = 500.0
    earth_radius_m: float = 6371004.0

    @property
    def delta_lat(self) -> float:
        return self.size_m * 360 / (2 * math.pi * self.earth_radius_m)

    @property
    def delta_lon(self) -> float:
        ref = math.cos((self.lat_start + self.lat_end) * math.pi / 360)
        return self.size_m * 360 / (2 * math.pi * self.earth_radius_m * ref)

    def cell_of(self, lon, lat) -> tuple[np.ndarray, np.ndarray]:
        """(column, row) of the cells holding the points."""
        col = np.floor((np.asarray(lon) - self.lon_start) / self.delta_lon + 0.5).astype(int)
        row = np.floor((np.asarray(lat) - self.lat_start) / self.delta_lat + 0.5).astype(int)
        return col, row

    def centre_of(self, col, row) -> tuple[np.ndarray, np.ndarray]:
        """lon/lat of the centres of cells (column, row)."""
        return (self.lon_start + np.asarray(col) * self.delta_lon,
                self.lat_start + np.asarray(row) * self.delta_lat)


@dataclass(frozen=True)
class Scenario:
    """A schedule of requests per hour, starting at a time of day, cut into slots.

    Simulation time 0 is ``start_time_s`` seconds after midnight. The default starts at 05:00 so
    that the three hours are the 05–08 h window of the observed speeds that background traffic is
    calibrated against.
    """

    hourly_requests: tuple[float, ...] = (400.0, 800.0, 400.0)
    start_time_s: float = 5 * SECONDS_PER_HOUR
    slot_length_s: float = 900.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "hourly_requests", tuple(float(r) for r in self.hourly_requests))
        if not self.hourly_requests:
            raise DemandError("hourly_requests is empty; expected at least one hour, "
                              "e.g. (400, 800, 400)")
        for h, r in enumerate(self.hourly_requests):
            if not (math.isfinite(r) and r >= 0):
                raise DemandError(f"hourly_requests[{h}] = {r:g}; requests per hour must be "
                                  "finite and ≥ 0")
        if not (self.slot_length_s > 0 and SECONDS_PER_HOUR % self.slot_length_s == 0):
            raise DemandError(f"slot_length_s = {self.slot_length_s:g}; expected a divisor of "
                              "3600 s, e.g. 900 (15 min) or 3600 (1 h)")
        if not 0 <= self.start_time_s < SECONDS_PER_DAY:
            raise DemandError(f"start_time_s = {self.start_time_s:g}; expected a time of day "
                              "in [0, 86400) s")
        if self.start_time_s % self.slot_length_s:
            raise DemandError(f"start_time_s = {self.start_time_s:g} is not a multiple of "
                              f"slot_length_s = {self.slot_length_s:g}")

    @property
    def n_hours(self) -> int:
        return len(self.hourly_requests)

    @property
    def slots_per_hour(self) -> int:
        return round(SECONDS_PER_HOUR / self.slot_length_s)

    @property
    def n_slots(self) -> int:
        return self.n_hours * self.slots_per_hour

    @property
    def duration_s(self) -> float:
        return self.n_hours * SECONDS_PER_HOUR


@dataclass(frozen=True)
class DemandConfig:
    """Everything a demand build depends on besides the data files and the network."""

    filters: TripFilters = TripFilters()
    scenario: Scenario = Scenario()
    grid: GridSpec = GridSpec()


def clock(time_of_day_s: float) -> str:
    """'HH:MM' of a time of day in seconds (wrapping past midnight)."""
    minutes = int(round(time_of_day_s / 60)) % (24 * 60)
    return f"{minutes // 60:02d}:{minutes % 60:02d}"
