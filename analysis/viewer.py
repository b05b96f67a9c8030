"""The run viewer: one self-contained HTML page per call (``python -m analysis view RUN_DIR...``).

The page holds everything it shows (its script, its style and the runs' data as one JSON
block) and loads nothing: no map tiles, no remote script, no request of any kind. It draws the
network from its plain tables (straight edges between junctions, as the network is built), the
taxis of ``positions.csv`` at the slider's time coloured by riders aboard, every request's
pick-up (filled square at the middle of its origin edge, where the rider waits) and drop-off
(open square, middle of the destination edge) coloured by its state at that time, and the
``network.csv`` curves with a cursor at the slider's time. A selected request shows its planned
route (``plans.csv`` edges, from the taxi's edge at the pick-up) and the shortest drivable walk
between the same two edges (:func:`analysis.network.shortest_walks`); a request without a plan
shows the shortest walk from its origin to its destination edge.

A request's state at time t comes from its recorded times: waiting from ``request_time_s``,
assigned from ``match_time_s``, riding from ``pickup_time_s``, completed from
``dropoff_time_s``; a cancelled, zero-length or lost request (its taxi taken out by SUMO) ends at
``end_time_s`` (older runs lack it: a cancelled one then ends at ``request_time_s +
max_pool_s``, the controller's rule) and is drawn as cancelled.
"""

from __future__ import annotations

import json
import logging
from importlib import resources
from pathlib import Path

import numpy as np

from analysis.network import edge_indices, edge_shapes, load_run_network, shortest_walks
from analysis.runs import Run, RunError, as_runs, run_clock_hour
from sumo_net.network import Network

log = logging.getLogger(__name__)

#: request states in the page (index = code); the recorded final ones map onto these
PHASES = ("waiting", "assigned", "riding", "completed", "cancelled")
CURVES = {  # network.csv column -> label, chart
    "taxis_empty": ("empty", "taxis"), "taxis_one_aboard": ("1 aboard", "taxis"),
    "taxis_two_aboard": ("2 aboard", "taxis"),
    "space_mean_speed_mps": ("space-mean (SUMO)", "speed"),
    "planner_speed_mps": ("planner", "speed"),
    "requests_waiting": ("waiting", "requests"), "cancelled_total": ("cancelled (total)", "requests"),
}
POSITION_COLUMNS = ["time_s", "taxi", "x_m", "y_m", "aboard"]


def _nums(values, digits: int | None = None) -> list:
    """A JSON-ready list: NaN → null, rounded to ``digits`` (integers when 0)."""
    a = np.asarray(values, dtype=float)
    if digits is not None:
        a = np.round(a, digits)
    ok = np.isfinite(a)
    if digits == 0:
        return [int(v) if k else None for v, k in zip(a.tolist(), ok.tolist(), strict=True)]
    return [v if k else None for v, k in zip(a.tolist(), ok.tolist(), strict=True)]


def network_data(net: Network, shapes: list[list[float]] | None = None) -> dict:
    """Junction coordinates (m, to 0.1 m), each edge's end junctions, id and the point halfway
    along it (where a rider waits), and, from the SUMO file, each edge's shape (``shape``: flat
    x, y lists; absent: straight edges between the junctions)."""
    if shapes is None:
        xy = net.junction_xy
        mid = (xy[net.edge_from] + xy[net.edge_to]) / 2
    else:
        mid = np.array([_halfway(s) for s in shapes]).reshape(-1, 2)
    out = {"jx": _nums(net.junction_xy[:, 0], 1), "jy": _nums(net.junction_xy[:, 1], 1),
           "ef": net.edge_from.tolist(), "et": net.edge_to.tolist(),
           "mx": _nums(mid[:, 0], 1), "my": _nums(mid[:, 1], 1),
           "ids": [str(e) for e in net.edge_ids], "source": str(net.source)}
    if shapes is not None:
        out["shape"] = shapes
    return out


def _halfway(flat: list[float]) -> tuple[float, float]:
    """The point halfway along a flat x, y polyline."""
    pts = np.asarray(flat, dtype=float).reshape(-1, 2)
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    if len(seg) == 0 or seg.sum() == 0:
        return float(pts[0, 0]), float(pts[0, 1])
    half = seg.sum() / 2
    k = int(np.searchsorted(np.cumsum(seg), half))
    before = float(np.cumsum(seg)[k - 1]) if k > 0 else 0.0
    f = (half - before) / seg[k] if seg[k] > 0 else 0.0
    p = pts[k] + f * (pts[k + 1] - pts[k])
    return float(p[0]), float(p[1])




def positions_data(run: Run) -> dict | None:
    """Taxi positions as frames × taxis arrays (x, y in whole metres; riders aboard), or None
    when the run has no positions.csv (recorded from record_positions_s on)."""
    if not (run.path / "positions.csv").is_file():
        return None
    df = run.read_csv("positions.csv", "the viewer")
    missing = [c for c in POSITION_COLUMNS if c not in df.columns]
    if missing:
        raise RunError(f"{run.path / 'positions.csv'} lacks the column(s) {', '.join(missing)}")
    times = np.sort(df.time_s.unique())
    taxis = sorted(df.taxi.astype(str).unique(), key=lambda t: (len(t), t))
    grid = df.assign(taxi=df.taxi.astype(str)).pivot_table(
        index="time_s", columns="taxi", values=["x_m", "y_m", "aboard"], aggfunc="last")
    grid = grid.reindex(index=times)

    def flat(col: str, digits: int) -> list:
        return _nums(grid[col].reindex(columns=taxis).to_numpy().ravel(), digits)

    return {"t": _nums(times, 3), "taxis": taxis, "x": flat("x_m", 0), "y": flat("y_m", 0),
            "occ": flat("aboard", 0)}


def requests_data(run: Run, net: Network) -> dict:
    """Every recorded request: times, edges, final status, state code timeline inputs, and its
    planned and shortest routes (edge indices)."""
    req = run.read_csv("requests.csv", "the viewer")
    for col in ("origin_edge", "destination_edge", "taxi"):
        if col not in req.columns:
            raise RunError(f"{run.path / 'requests.csv'} lacks the column {col}")
    req = req.sort_values(["request_time_s", "request_id"], kind="stable").reset_index(drop=True)
    plans = run.read_csv("plans.csv", "the viewer")
    plans = plans.assign(request_id=plans.request_id.astype(str)).drop_duplicates(
        "request_id", keep="last").set_index("request_id")
    origin = edge_indices(net, req.origin_edge.astype(str), f"{run.path / 'requests.csv'}")
    dest = edge_indices(net, req.destination_edge.astype(str), f"{run.path / 'requests.csv'}")
    planned: list[list[int] | None] = []
    pairs = []
    for k, rid in enumerate(req.request_id.astype(str)):
        edges = plans.edges.get(rid) if rid in plans.index else None
        if isinstance(edges, str) and edges.strip():
            route = edge_indices(net, edges.split(), f"{run.path / 'plans.csv'} ({rid})").tolist()
            planned.append(route)
            pairs.append((route[0], route[-1]))
        else:
            planned.append(None)
            pairs.append((int(origin[k]), int(dest[k])))
    shortest = shortest_walks(net, pairs)
    max_pool = float(run.scenario.get("matching", {}).get("max_pool_s", float("nan")))
    status = req.status.astype(str)
    if "end_time_s" in req.columns:  # when each request ended unserved (runs since 2026-12-25)
        cancel_s = np.where(np.isin(status, ["cancelled", "zero_length", "lost"]),
                            req.end_time_s, np.nan)
    else:  # a cancelled request leaves the pool after T_m; a zero_length one was never in it
        cancel_s = np.where(status == "cancelled", req.request_time_s + max_pool,
                            np.where(status == "zero_length", req.request_time_s, np.nan))

    def plan_col(col: str) -> list:
        return _nums([plans[col].get(r, np.nan) if col in plans.columns else np.nan
                      for r in req.request_id.astype(str)], 1)

    return {
        "id": req.request_id.astype(str).tolist(), "t": _nums(req.request_time_s, 1),
        "o": origin.tolist(), "d": dest.tolist(), "status": req.status.astype(str).tolist(),
        "taxi": req.taxi.fillna("").astype(str).tolist(),
        "match": _nums(req.match_time_s, 1), "pickup": _nums(req.pickup_time_s, 1),
        "dropoff": _nums(req.dropoff_time_s, 1),
        "cancel": _nums(cancel_s, 1),
        "shared": req.shared.astype(str).str.lower().eq("true").tolist(),
        "planned": planned, "shortest": shortest,
        "planned_m": plan_col("length_m"), "shortest_plan_m": plan_col("shortest_length_m"),
        "shortest_m": [float(np.round(net.edge_length_m[r].sum(), 1)) if r else None
                       for r in shortest],
    }


def curves_data(run: Run) -> dict:
    """The network.csv columns the charts draw."""
    df = run.read_csv("network.csv", "the viewer")
    out = {"t": _nums(df.time_s, 3)}
    for col in CURVES:
        if col in df.columns:
            out[col] = _nums(df[col], 3)
    return out


def run_data(run: Run, net: Network) -> dict:
    """Everything the page shows of one run."""
    s = run.summary
    return {
        "id": run.run_id, "status": run.status, "policy": run.policy, "fleet": run.fleet,
        "seed": run.seed, "duration_s": run.duration_s, "model_version": run.model_version,
        "start_hour": run_clock_hour(run),
        "metrics": {k: s.get(k) for k in ("answer_rate_pct", "avg_wait_s", "shared_orders",
                                          "shared_km", "empty_km", "requests", "completed")},
        "positions": positions_data(run), "requests": requests_data(run, net),
        "curves": curves_data(run),
    }


def _asset(name: str) -> str:
    return resources.files("analysis").joinpath("viewer_assets", name).read_text(encoding="utf-8")


def render_html(data: dict) -> str:
    """The page: style, data and script inline (``</`` escaped inside the JSON block)."""
    blob = json.dumps(data, separators=(",", ":"), allow_nan=False).replace("</", "<\\/")
    return (_asset("viewer.html")
            .replace("/*STYLE*/", _asset("viewer.css"))
            .replace("/*DATA*/", blob)
            .replace("/*SCRIPT*/", _asset("viewer.js")))


def build_view(run_dirs, out: str | Path, network_dir: str | Path | None = None) -> Path:
    """Write the viewer page of the runs in ``run_dirs`` (run directories or folders of them,
    any status) to ``out``; every run must be on one network: the one the runs keep
    (:func:`analysis.network.load_run_network`), or ``network_dir`` when given, drawn with
    its edges' shapes where a SUMO file is there."""
    out = Path(out)
    if out.is_dir():
        raise RunError(f"--out {out} is a folder: expected the path of the HTML page to write "
                       f"(e.g. {out / 'view.html'})")
    runs = as_runs(run_dirs)
    net, net_file = load_run_network(runs, network_dir, "the viewer")
    data = {"network": network_data(net, edge_shapes(net, net_file)),
            "runs": [run_data(r, net) for r in runs],
            "phases": list(PHASES), "curves": {k: list(v) for k, v in CURVES.items()}}
    for r in data["runs"]:
        if r["positions"] is None:
            log.warning("run %s has no positions.csv: the page shows no taxis for it", r["id"])
    _write_page(out, render_html(data))
    return out


def _write_page(out: Path, text: str) -> None:
    """Write the page whole or not at all (a temporary file renamed); a place that cannot be
    written is a one-line error, and folders made for it are removed again."""
    made = [p for p in [out.parent, *out.parent.parents] if not p.exists()]
    tmp = out.with_name(f".{out.name}.tmp")
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp.write_text(text, encoding="utf-8")
        tmp.replace(out)
    except OSError as exc:
        tmp.unlink(missing_ok=True) if tmp.parent.is_dir() else None
        for p in made:  # innermost first
            try:
                p.rmdir()
            except OSError:
                pass
        raise RunError(f"cannot write the page {out}: {exc.strerror or exc} (--out)") from None


def section_sizes(out: Path) -> dict[str, int]:
    """Bytes of the page's parts (for the size estimate of long runs)."""
    text = out.read_text(encoding="utf-8")
    start = text.index('id="viewer-data"')
    blob = text[text.index(">", start) + 1:text.index("</script>", start)]
    data = json.loads(blob)
    sizes = {"page": len(text.encode()), "network": len(json.dumps(data["network"],
                                                                    separators=(",", ":")))}
    for part in ("positions", "requests", "curves"):
        sizes[part] = sum(len(json.dumps(r[part], separators=(",", ":"))) for r in data["runs"])
    return sizes

