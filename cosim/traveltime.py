"""Edge travel times T̂ for matching and planning: measured in SUMO, or from an MFD.

``measured``: every sample period the controller passes SUMO's per-edge vehicle counts and mean
speeds; each edge keeps a vehicle-weighted mean speed with exponential forgetting (time constant
= the smoothing window). An edge nobody has driven on recently is not given free flow by fiat:
its speed is its limit scaled by the network-wide ratio of measured speed to limit (vehicle-
weighted over the same window), so a congested network makes unobserved edges slow too.

``mfd``: one network speed v^t = v_free · max(v_min / v_free, 1 − n / n_jam) of the current
accumulation n (vehicles in the network), T̂ = ω / v^t, as the paper does. Its parameters are
fitted from SUMO's own output (:func:`analysis.mfd.fit_mfd`, ``python -m cosim fit-mfd``).

A world in which every vehicle moves at one speed v (the paper world, ``uniform_speed_mps``)
measures v on every edge; ``measured`` then gives T̂ = ω / v exactly, not the same up to the
rounding of the running means, so T̂ and what the controller computes from it hold for the run.
"""

from __future__ import annotations

import numpy as np

from cosim.scenario import TravelTimeMode, TravelTimeSettings


class TravelTimes:
    """Current T̂ per edge (s) and network speed v^t (m/s) under the scenario's mode."""

    def __init__(self, settings: TravelTimeSettings, length_m: np.ndarray,
                 speed_limit_mps: np.ndarray, uniform_speed_mps: float | None = None):
        self.settings = settings
        self.uniform_speed_mps = uniform_speed_mps
        self.length_m = length_m
        self.limit = speed_limit_mps
        self._speed_sum = np.zeros(len(length_m))  # Σ decayed n·v
        self._count = np.zeros(len(length_m))  # Σ decayed n
        self._last_time: float | None = None
        self.accumulation = 0.0
        self.edge_speed_mps = speed_limit_mps.copy()
        self.network_speed_mps = float(np.median(speed_limit_mps))
        self.version = 0  # bumped whenever T̂ changes

    def mfd_speed(self, accumulation: float) -> float:
        s = self.settings
        return max(s.mfd_min_speed_mps,
                   s.mfd_free_speed_mps * (1.0 - accumulation / s.mfd_jam_accumulation))

    def update(self, time_s: float, vehicles: np.ndarray, mean_speed_mps: np.ndarray,
               accumulation: float) -> None:
        """Fold in one sample of SUMO's edges and recompute T̂."""
        dt = 0.0 if self._last_time is None else time_s - self._last_time
        self._last_time = time_s
        decay = np.exp(-dt / self.settings.smoothing_window_s)
        self._speed_sum = self._speed_sum * decay + vehicles * mean_speed_mps
        self._count = self._count * decay + vehicles
        self.accumulation = accumulation
        seen = self._count > 1e-3
        measured = np.divide(self._speed_sum, self._count, out=np.zeros_like(self._count),
                             where=seen)
        if seen.any():
            ratio = float(np.sum(self._count[seen] * measured[seen] / self.limit[seen])
                          / np.sum(self._count[seen]))
            space_mean = float(np.sum(self._speed_sum) / np.sum(self._count))
        else:
            ratio, space_mean = 1.0, float(np.median(self.limit))
        if self.settings.mode is TravelTimeMode.MFD:
            v = self.mfd_speed(accumulation)
            self.network_speed_mps = v
            speed = np.full(len(self.length_m), v)
        elif self.uniform_speed_mps is not None:
            self.network_speed_mps = self.uniform_speed_mps
            speed = np.full(len(self.length_m), max(self.uniform_speed_mps, 0.5))
        else:
            self.network_speed_mps = space_mean
            speed = np.maximum(np.where(seen, measured, self.limit * ratio), 0.5)
        # T̂ the same to the bit (the paper world's one speed): what was computed from it holds
        if not np.array_equal(speed, self.edge_speed_mps):
            self.edge_speed_mps = speed
            self.version += 1

    @property
    def edge_time_s(self) -> np.ndarray:
        return self.length_m / self.edge_speed_mps
