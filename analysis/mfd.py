"""The MFD fit: a straight line through a run's (accumulation, space-mean speed) samples, whose
free speed and jam accumulation the scenario's ``mfd_*`` fields take (``python -m cosim
fit-mfd RUN_DIR...``)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class MfdFit:
    """A linear MFD v = v_free · (1 − n / n_jam) fitted by least squares."""

    free_speed_mps: float
    jam_accumulation: float
    r2: float
    samples: int


def fit_mfd(accumulation: np.ndarray, speed_mps: np.ndarray) -> MfdFit:
    """Least-squares line through (accumulation, space-mean speed) samples."""
    n = np.asarray(accumulation, float)
    v = np.asarray(speed_mps, float)
    ok = np.isfinite(n) & np.isfinite(v) & (n > 0)
    n, v = n[ok], v[ok]
    if len(n) < 3 or np.ptp(n) == 0:
        raise ValueError("an MFD fit needs at least 3 samples with different accumulations")
    slope, intercept = np.polyfit(n, v, 1)
    pred = intercept + slope * n
    ss = float(np.sum((v - v.mean()) ** 2))
    r2 = 1 - float(np.sum((v - pred) ** 2)) / ss if ss > 0 else 0.0
    jam = -intercept / slope if slope < 0 else float("inf")
    return MfdFit(float(intercept), float(jam), r2, int(len(n)))
