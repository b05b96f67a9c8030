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


DAYS = ("D7", "D8", "D9")
EDGE_SETS = ("all", "heldout", "train")  #: the calibration's split (sumo_net/shenzhen_calibration.csv)


def read_observed(path: Path, day: str | None = None) -> pd.DataFrame:
    """smoothed_edge, links (1-based LINKS.mat rows), observed_mps (mean of D7..D9, or the
    speed of ``day``)."""
    if day is not None and day not in DAYS:
        raise ValueError(f"day {day!r}: expected one of {', '.join(DAYS)}")
    df = pd.read_csv(path)
    df["links"] = df["orig_link_ids"].astype(str).str.split().apply(lambda xs: [int(x) for x in xs])
    df["observed_mps"] = (df[[f"{d}_mps" for d in DAYS]].mean(axis=1) if day is None
                          else df[f"{day}_mps"].astype(float))
    return df[["smoothed_edge", "links", "observed_mps"]]


def calibration_edges(which: str, table: Path | None = None) -> set[int] | None:
    """The simplified edges of the calibration's ``which`` set (``heldout``: never fitted on;
    ``train``), from the committed calibration table; None for ``all``."""
    if which not in EDGE_SETS:
        raise ValueError(f"edges {which!r}: expected one of {', '.join(EDGE_SETS)}")
    if which == "all":
        return None
    from sumo_net.calibrated import CALIBRATION_CSV, read_calibration

    cal = read_calibration(table or CALIBRATION_CSV)
    return set(cal.loc[cal["set"] == which, "smoothed_edge"].astype(int))


def agreement(per_edge: pd.DataFrame, edges: set[int] | None = None) -> dict:
    """SUMO against observed over the simplified edges (of ``edges``, all when None) that saw
    traffic: Pearson r, RMSE (m/s), mean ratio (mean SUMO / mean observed over those edges),
    their number, and how many edges were asked for."""
    df = per_edge if edges is None else per_edge[per_edge["smoothed_edge"].isin(edges)]
    both = df.dropna(subset=["observed_mps", "sumo_mps"])
    sim, obs = both["sumo_mps"].to_numpy(float), both["observed_mps"].to_numpy(float)
    n = len(both)
    return {"pearson_r": float(np.corrcoef(sim, obs)[0, 1]) if n > 2 else float("nan"),
            "rmse_mps": float(np.sqrt(np.mean((sim - obs) ** 2))) if n else float("nan"),
            "mean_ratio": float(sim.mean() / obs.mean()) if n else float("nan"),
            "edges": n, "edges_asked": len(df),
            "sumo_mean_mps": float(sim.mean()) if n else float("nan"),
            "observed_mean_mps": float(obs.mean()) if n else float("nan")}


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
