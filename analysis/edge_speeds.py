"""SUMO's speed per simplified Shenzhen edge beside the observed one (the speed calibration and
the edge-speed figure).

Per original link k both directions (``l<k>f``, ``l<k>r``) are pooled into a vehicle-weighted
mean speed; a simplified edge combines its links as length over travel time, Σ L / Σ (L / v),
with L the link's data length (1 m where unknown), over the links that saw traffic.
"""

from __future__ import annotations

import re
from collections.abc import Iterable
from pathlib import Path

import numpy as np
import pandas as pd

LINK_EDGE = re.compile(r"^l(\d+)[fr]$")  #: a SUMO edge built from one direction of a link
OBSERVED_COLUMNS = ["smoothed_edge", "orig_link_ids", "D7_mps", "D8_mps", "D9_mps"]


def link_of(edge_id: str) -> int | None:
    m = LINK_EDGE.match(str(edge_id))
    return int(m.group(1)) if m else None


def link_speeds(edge_ids: Iterable[str], vehicles: Iterable[float],
                vehicle_speed: Iterable[float]) -> dict[int, float]:
    """Per link, Σ n·v / Σ n over both directions; ``vehicles`` and ``vehicle_speed`` are Σ n
    and Σ n·v per edge. Links without traffic are left out."""
    n: dict[int, float] = {}
    nv: dict[int, float] = {}
    for eid, ne, nve in zip(edge_ids, vehicles, vehicle_speed, strict=True):
        k = link_of(eid)
        if k is not None:
            n[k] = n.get(k, 0.0) + ne
            nv[k] = nv.get(k, 0.0) + nve
    return {k: nv[k] / n[k] for k in n if n[k] > 0 and nv[k] > 0}


def link_lengths(edge_ids: Iterable[str], data_length_m) -> dict[int, float]:
    """Each link's data length (m), from either direction's edge."""
    if data_length_m is None:
        return {}
    return {k: float(length) for eid, length in zip(edge_ids, data_length_m, strict=True)
            if (k := link_of(eid)) is not None}


def read_observed(path: Path) -> pd.DataFrame:
    """smoothed_edge, links (1-based LINKS.mat rows), observed_mps (mean of D7..D9)."""
    df = pd.read_csv(path)
    df["links"] = df["orig_link_ids"].astype(str).str.split().apply(lambda xs: [int(x) for x in xs])
    df["observed_mps"] = df[["D7_mps", "D8_mps", "D9_mps"]].mean(axis=1)
    return df[["smoothed_edge", "links", "observed_mps"]]


def simplified_speeds(observed: pd.DataFrame, v_link: dict[int, float],
                      lengths: dict[int, float]) -> pd.DataFrame:
    """smoothed_edge, observed_mps, sumo_mps (NaN where none of its links saw traffic)."""
    rows = []
    for se, links, obs in observed[["smoothed_edge", "links", "observed_mps"]].itertuples(
            index=False):
        num = den = 0.0
        for k in links:
            if k in v_link:
                length = lengths.get(k, 1.0)
                num += length
                den += length / v_link[k]
        rows.append((se, obs, num / den if den > 0 else np.nan))
    return pd.DataFrame(rows, columns=["smoothed_edge", "observed_mps", "sumo_mps"])
