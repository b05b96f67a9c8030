"""The run files' schema, shared by the simulation and :mod:`analysis`: a plain module that
imports nothing of cosim (``analysis`` may import it and nothing else of cosim)."""

from __future__ import annotations

import math

#: the paper's five metrics, as summary.json names them
METRICS = ("answer_rate_pct", "avg_wait_s", "shared_orders", "shared_km", "empty_km")


def jsonable(o):
    """NaN/inf → None, so the JSON files are strict JSON."""
    if isinstance(o, dict):
        return {k: jsonable(v) for k, v in o.items()}
    if isinstance(o, list | tuple):
        return [jsonable(v) for v in o]
    if isinstance(o, float) and not math.isfinite(o):
        return None
    return o
