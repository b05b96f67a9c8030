"""Demand: Poisson OD rates λ^t(i, j) from the Shenzhen taxi data, request streams and
background traffic.

- :func:`estimate_demand` → :class:`DemandModel` (spatial pattern from ``taxi_od_grid.csv``,
  time profile from ``taxi-price.csv``); ``model.rates(scenario)`` → :class:`RateTable`.
- :meth:`RateTable.matrix` gives λ of a slot as a CSR matrix over Network junction indices.
- :func:`sample_requests` / :func:`replay_requests` → :class:`RequestStream`.
- :func:`write_background_routes` writes duarouter-routed private-car trips for SUMO.
"""

from cosim.demand.background import BackgroundRoutes, background_trips, write_background_routes
from cosim.demand.config import DemandConfig, DemandError, GridSpec, Scenario, TripFilters
from cosim.demand.rates import (
    DemandModel,
    RateTable,
    estimate_demand,
    load_rates,
    without_short_rides,
)
from cosim.demand.requests import RequestStream, TripColumns, replay_requests, sample_requests

__all__ = [
    "BackgroundRoutes", "DemandConfig", "DemandError", "DemandModel", "GridSpec", "RateTable",
    "RequestStream", "Scenario", "TripColumns", "TripFilters", "background_trips",
    "estimate_demand", "load_rates", "replay_requests", "sample_requests",
    "without_short_rides", "write_background_routes",
]
