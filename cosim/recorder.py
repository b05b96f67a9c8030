"""What a run records as it goes: distances by occupancy every step, edge samples (which also
feed the measured travel times), network.csv and edge_speeds.csv every interval, and the rows
of requests.csv and plans.csv."""

from __future__ import annotations

import numpy as np

from cosim.planning import RouteAsk, RoutePlan
from cosim.records import CsvLog, NetworkRow, PlanRow, PositionLog, RequestRow
from cosim.state import TaxiState, Trip, TripStatus
from cosim.traveltime import TravelTimes
from cosim.world import TaxiSnapshot, World
from sumo_net.network import Network


class Recorder:
    """The run's records (module docstring); ``logs`` are the open CSV logs by name."""

    def __init__(self, net: Network, logs: dict[str, CsvLog], tt: TravelTimes,
                 sample_period_s: float, record_interval_s: float, policy_name: str):
        self.net = net
        self.logs = logs
        self.tt = tt
        self.sample_period_s = sample_period_s
        self.record_interval_s = record_interval_s
        self.policy_name = policy_name
        self.last_odometer = np.zeros(0)
        self.km = np.zeros((0, 3))
        self._interval_n = np.zeros(net.n_edges)
        self._interval_nv = np.zeros(net.n_edges)
        self._interval_samples = 0
        self._last_sample: tuple[float, float] = (0.0, float("nan"))  # accumulation, speed
        self._next_sample_s = 0.0
        self._next_record_s = record_interval_s

    def add_fleet(self, taxis: list[TaxiState]) -> None:
        """One row of distances by occupancy per taxi; each taxi holds its row."""
        self.last_odometer = np.zeros(len(taxis))
        self.km = np.zeros((len(taxis), 3))
        for k, taxi in enumerate(taxis):
            taxi.km_by_occupancy = self.km[k]

    def account_distance(self, snap: TaxiSnapshot, aboard: np.ndarray) -> None:
        """Distance since the last step, booked to the occupancy the taxi had during it; a taxi
        the world has not inserted yet has driven nothing."""
        delta = np.where(snap.in_network, snap.odometer_m - self.last_odometer, 0.0)
        self.last_odometer = np.where(snap.in_network, snap.odometer_m, self.last_odometer)
        self.km[np.arange(len(aboard)), np.minimum(aboard, 2)] += delta / 1000.0

    def after_step(self, now: float, world: World, taxis: list[TaxiState], trips: list[Trip],
                   waiting: int, issued: int, eta_factor: float) -> None:
        """Sample the edges (and update T̂) every sample period, write an interval's rows when
        it is due, and the taxi positions when asked for."""
        if now + 1e-9 >= self._next_sample_s:
            self._next_sample_s += self.sample_period_s
            sample = world.sample_edges()
            acc = world.vehicles_in_network()
            self.tt.update(now, sample.vehicles, sample.mean_speed_mps, acc)
            self._interval_n += sample.vehicles
            self._interval_nv += sample.vehicles * sample.mean_speed_mps
            self._interval_samples += 1
            total = sample.vehicles.sum()
            speed = float((sample.vehicles * sample.mean_speed_mps).sum() / total) if total \
                else float("nan")
            self._last_sample = (acc, speed)
        if now + 1e-9 >= self._next_record_s:
            self._next_record_s += self.record_interval_s
            self.write_interval(now, world, taxis, trips, waiting, issued, eta_factor)
        positions = self.logs.get("positions")  # a PositionLog when record_positions_s > 0
        if isinstance(positions, PositionLog) and positions.due(now):
            positions.record(now, world.taxis(), world.positions_xy(), taxis)

    def write_interval(self, now: float, world: World, taxis: list[TaxiState],
                       trips: list[Trip], waiting: int, issued: int, eta_factor: float) -> None:
        """One row of network.csv and the interval's per-edge speeds."""
        n, nv, m = self._interval_n, self._interval_nv, max(self._interval_samples, 1)
        seen = np.flatnonzero(n > 0)
        self.logs["edge_speeds"].write_lists(  # EdgeSpeedRow's columns
            (now, e, vm, v)
            for e, vm, v in zip(self.net.edge_ids[seen].tolist(), (n[seen] / m).tolist(),
                                (nv[seen] / n[seen]).tolist(), strict=True))
        total_n = n.sum()
        km = np.sum([tx.km_by_occupancy for tx in taxis], axis=0)
        occ = [sum(1 for tx in taxis if len(tx.aboard) == i) for i in (0, 1, 2)]
        done = sum(1 for tr in trips if tr.status is TripStatus.COMPLETED)
        cancelled = sum(1 for tr in trips if tr.status is TripStatus.CANCELLED)
        self.logs["network"].write(NetworkRow(
            time_s=now, accumulation_veh=self._last_sample[0],
            space_mean_speed_mps=float(nv.sum() / total_n) if total_n else float("nan"),
            planner_speed_mps=self.tt.network_speed_mps,
            mfd_speed_mps=self.tt.mfd_speed(self._last_sample[0]),
            teleports_total=world.teleports,
            taxis_empty=occ[0], taxis_one_aboard=occ[1], taxis_two_aboard=occ[2],
            requests_waiting=waiting, requests_total=issued,
            completed_total=done, cancelled_total=cancelled,
            taxi_km_empty=km[0], taxi_km_one=km[1], taxi_km_two=km[2],
            eta_factor=eta_factor))
        self._interval_n = np.zeros(self.net.n_edges)
        self._interval_nv = np.zeros(self.net.n_edges)
        self._interval_samples = 0

    def request(self, trip: Trip, taxis: list[TaxiState], now: float) -> None:
        """The request's row of requests.csv, written at ``now``, the time it took its final
        state."""
        r = trip.request
        ride = trip.odometer_dropoff_m - trip.odometer_pickup_m
        p = trip.partial
        net = self.net
        self.logs["requests"].write(RequestRow(
            request_id=r.id, request_time_s=r.time_s,
            origin_junction=net.junction_ids[r.origin],
            destination_junction=net.junction_ids[r.destination],
            origin_edge=net.edge_ids[r.origin_edge],
            destination_edge=net.edge_ids[r.destination_edge],
            shares=r.shares, status=trip.status.value,
            taxi=taxis[trip.taxi].id if trip.taxi >= 0 else "",
            match_time_s=trip.match_time_s, predicted_pickup_s=trip.predicted_pickup_s,
            pickup_time_s=trip.pickup_time_s, dropoff_time_s=trip.dropoff_time_s,
            end_time_s=now,
            wait_s=trip.pickup_time_s - r.time_s, shared=trip.shared,
            ride_distance_m=ride, predicted_ride_m=trip.predicted_ride_m,
            direct_distance_m=trip.direct_m, ride_bound_m=trip.ride_bound_m,
            detour_ratio=ride / trip.direct_m if trip.direct_m > 0 else float("nan"),
            partial_stage_steps=trip.partial_stage_steps,
            partial_taxis=p.taxis if p else None,
            partial_failed_a_alpha=p.failed_a if p else None,
            partial_failed_b_alpha=p.failed_b if p else None,
            partial_best_a_slack_m=p.best_a_slack_m if p else None))

    def plan(self, now: float, d: RoutePlan, ask: RouteAsk, taxi: TaxiState,
             refusal: str | None) -> None:
        """The plan's row of plans.csv."""
        assert d.edges is not None
        self.logs["plans"].write(PlanRow(
            time_s=now, taxi=taxi.id, request_id=ask.request_id, policy=self.policy_name,
            plan_time_ms=d.plan_ms, **d.row, edges=" ".join(self.net.edge_ids[d.edges]),
            applied=refusal is None, refusal=refusal or "", kind=d.kind,
            plan_cpu_ms=d.plan_cpu_ms))
