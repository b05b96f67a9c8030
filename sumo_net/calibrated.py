"""The calibrated Shenzhen network: the build with per-edge speed limits fitted to the observed
05–08 h speeds (the default network of the SUMO worlds).

The fit (``python -m cosim calibrate --fit``, :mod:`cosim.experiments.calibrate`) takes many
SUMO runs; its product is small and committed: :data:`CALIBRATION_CSV`, one speed factor per
simplified edge of the observed-speed table with the original links it covers and whether the
fit trained on it or held it out (header lines ``#`` say which command made it). The build
applies it deterministically: every link's two edges get the class limit of the base build
times their simplified edge's factor, within :data:`LIMIT_BOUNDS_MPS`, patched into the base
network by netconvert (junctions, lanes and signals stay as built). Links outside the table
keep their class limit.

``build/shenzhen-calibrated/`` holds the result with its tables and ``calibration.json`` (the
sha256 of the table and of the base network it was made from): :func:`ensure_calibrated`
rebuilds it when either changed and refuses a missing or damaged table in one line that says
which command makes it.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from sumo_net.build import DEFAULT_BUILD_DIR, NET_FILE, build_speed_patched
from sumo_net.data import DataError
from sumo_net.network import Network, NetworkError, load_network

CALIBRATION_CSV = Path(__file__).resolve().parent / "shenzhen_calibration.csv"
CALIBRATED_DIR = DEFAULT_BUILD_DIR.parent / "shenzhen-calibrated"
STAMP_FILE = "calibration.json"
LIMIT_BOUNDS_MPS = (3.0, 80 / 3.6)  #: a calibrated limit stays within 3 m/s and 80 km/h
FACTOR_BOUNDS = (0.25, 2.0)
#: the command that makes the committed table (docs/design.md, "Calibration of background traffic")
FIT_COMMAND = ("python -m cosim calibrate --fit --duration 5400 --iterations 8 --damping 0.6 "
               "--seeds 1,2,3 --set background.vehicles_per_hour=1500 "
               "--publish sumo_net/shenzhen_calibration.csv")
COLUMNS = ["smoothed_edge", "links", "set", "factor"]
SETS = ("train", "heldout")  #: the fit's edge split: fitted on, or only validated on


class CalibrationError(DataError):
    """The calibration table is missing or damaged, or the calibrated build cannot be made."""


def _damaged(path: Path, why: str) -> CalibrationError:
    return CalibrationError(
        f"calibration table {path} {why}: restore the committed file (git checkout -- "
        f"{path.name}) or make it with `{FIT_COMMAND}`; or run the uncalibrated world "
        "(--set background.calibrated=false)")


def read_calibration(path: Path = CALIBRATION_CSV) -> pd.DataFrame:
    """smoothed_edge, links (list of 1-based LINKS.mat rows), set (train, heldout), factor;
    checked."""
    path = Path(path)
    if not path.is_file():
        raise _damaged(path, "is missing")
    try:
        df = pd.read_csv(path, comment="#", dtype={"links": str})
    except (OSError, ValueError, UnicodeDecodeError) as exc:
        raise _damaged(path, f"cannot be read ({type(exc).__name__})") from None
    if list(df.columns) != COLUMNS:
        raise _damaged(path, f"has columns {list(df.columns)}, expected {COLUMNS}")
    if df.empty:
        raise _damaged(path, "has no rows")
    try:
        links = df["links"].astype(str).str.split().apply(lambda xs: [int(x) for x in xs])
        factor = pd.to_numeric(df["factor"], errors="raise").to_numpy(float)
    except (ValueError, TypeError):
        raise _damaged(path, "holds a link id or factor that is not a number") from None
    lo, hi = FACTOR_BOUNDS
    bad = np.flatnonzero(~np.isfinite(factor) | (factor < lo) | (factor > hi))
    if len(bad):
        raise _damaged(path, f"row {bad[0] + 1}: factor {factor[bad[0]]!r} outside [{lo}, {hi}]")
    if not df["set"].isin(SETS).all():
        raise _damaged(path, f"has a set other than {' or '.join(SETS)}")
    flat = [k for ks in links for k in ks]
    if any(not ks for ks in links) or len(flat) != len(set(flat)):
        raise _damaged(path, "lists a simplified edge without links or a link twice")
    return pd.DataFrame({"smoothed_edge": df["smoothed_edge"].astype(int), "links": links,
                         "set": df["set"], "factor": factor})


def write_calibration(path: Path, smoothed_edge: Sequence[int], links: Sequence[Sequence[int]],
                      sets: Sequence[str], factor: Sequence[float] | np.ndarray,
                      header: Sequence[str] = ()) -> None:
    """The table in the format :func:`read_calibration` reads, ``header`` as ``#`` lines."""
    rows = [f"{se},{' '.join(str(k) for k in ks)},{st},{f:.5f}"
            for se, ks, st, f in zip(smoothed_edge, links, sets, factor, strict=True)]
    text = "".join(f"# {line}\n" for line in header) + ",".join(COLUMNS) + "\n"
    Path(path).write_text(text + "\n".join(rows) + "\n", encoding="utf-8")


def link_speed_limits(base: Network, links: Sequence[Sequence[int]],
                      factor: Sequence[float] | np.ndarray,
                      bounds: tuple[float, float] = LIMIT_BOUNDS_MPS) -> dict[str, float]:
    """SUMO edge id → speed limit: the base limit of each link (both directions, ``l<k>f`` and
    ``l<k>r``) times its simplified edge's factor, within ``bounds``."""
    index = base.edge_index
    out = {}
    for ks, f in zip(links, factor, strict=True):
        for k in ks:
            for eid in (f"l{k}f", f"l{k}r"):
                if eid not in index:
                    raise CalibrationError(f"calibration: link {k} ({eid}) is not in the "
                                           f"network {base.source}")
                out[eid] = float(np.clip(base.edge_speed_mps[index[eid]] * f, *bounds))
    return out


def _sha256(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def build_calibrated(base_dir: Path = DEFAULT_BUILD_DIR, out_dir: Path = CALIBRATED_DIR,
                     table: Path = CALIBRATION_CSV) -> Network:
    """The base build in ``base_dir`` with the table's limits, into ``out_dir`` (with its tables
    and the stamp)."""
    base_dir, out_dir = Path(base_dir), Path(out_dir)
    cal = read_calibration(table)
    base = load_network(base_dir)
    speeds = link_speed_limits(base, cal["links"], cal["factor"])
    net = build_speed_patched(speeds, base_dir, out_dir)
    stamp = {"table": str(table), "table_sha256": _sha256(table),
             "base_net_sha256": _sha256(base_dir / NET_FILE), "edges_patched": len(speeds)}
    (out_dir / STAMP_FILE).write_text(json.dumps(stamp, indent=2) + "\n")
    return net


def is_current(base_dir: Path = DEFAULT_BUILD_DIR, out_dir: Path = CALIBRATED_DIR,
               table: Path = CALIBRATION_CSV) -> bool:
    """Whether ``out_dir`` holds the calibrated build of this table and this base network."""
    try:
        stamp = json.loads((Path(out_dir) / STAMP_FILE).read_text())
        return ((Path(out_dir) / NET_FILE).is_file()
                and stamp["table_sha256"] == _sha256(table)
                and stamp["base_net_sha256"] == _sha256(Path(base_dir) / NET_FILE))
    except (OSError, ValueError, KeyError, TypeError):
        return False


def ensure_calibrated(base_dir: Path = DEFAULT_BUILD_DIR, out_dir: Path = CALIBRATED_DIR,
                      table: Path = CALIBRATION_CSV) -> Path:
    """The calibrated network file, (re)built first when missing or stale (a few seconds of
    netconvert); one process builds while the others wait (a lock beside ``out_dir``)."""
    base_dir, out_dir = Path(base_dir), Path(out_dir)
    read_calibration(table)  # a missing or damaged table: one line, whatever the build holds
    if is_current(base_dir, out_dir, table):
        return out_dir / NET_FILE
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    with open(out_dir.parent / f".{out_dir.name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not is_current(base_dir, out_dir, table):
            try:
                build_calibrated(base_dir, out_dir, table)
            except (NetworkError, RuntimeError) as exc:
                raise CalibrationError(
                    f"calibrated network {out_dir}: {str(exc).splitlines()[0]} (rebuild it with "
                    "`python -m sumo_net build`, or remove the folder)") from None
    return out_dir / NET_FILE
