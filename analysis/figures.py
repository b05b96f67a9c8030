"""The figures, each written as PNG and SVG, from run outputs only.

Every function takes run directories (or :class:`~analysis.runs.Run` objects) and an output
directory, returns the paths it wrote ``(png, svg)``, and raises
:class:`~analysis.runs.MissingInputError` naming the file when a run lacks an input.
Figures are drawn on :class:`matplotlib.figure.Figure` objects (no pyplot state, Agg/SVG
renderers), sized for print: 10 pt text, colour-blind-safe colours that also differ by line
style or marker.
"""

from __future__ import annotations

import functools
import logging
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Literal

import numpy as np
import pandas as pd
from matplotlib.collections import LineCollection
from matplotlib.colors import LogNorm
from matplotlib.figure import Figure

from analysis import edge_speeds, mfd
from analysis.network import (
    OBSERVED_CSV,
    attraction_per_s,
    edge_indices,
    edge_shapes,
    load_network,
    load_od_share,
    load_run_network,
    shortest_walk,
)
from analysis.runs import MissingInputError, Run, RunError, as_runs, run_clock_hour
from analysis.table import POLICY_ORDER, build_table

log = logging.getLogger(__name__)

RunsLike = Run | str | Path | Sequence[Run | str | Path]

#: Okabe–Ito colours, with a marker and line style each so print in grey still tells them apart.
STYLE = {
    "proposed": ("#D55E00", "o", "-"),
    "proposed-aware": ("#E69F00", "v", "-"),
    "shortest": ("#0072B2", "s", "--"),
    "noshare": ("#009E73", "^", ":"),
    "noshare +20%": ("#CC79A7", "D", "-."),
}
RC = {"font.size": 10, "axes.titlesize": 10, "axes.labelsize": 10, "legend.fontsize": 9,
      "xtick.labelsize": 9, "ytick.labelsize": 9, "lines.linewidth": 1.6,
      "svg.fonttype": "none", "axes.grid": True, "grid.alpha": 0.3}


def _style(name: str) -> tuple[str, str, str]:
    return STYLE.get(name, STYLE.get(name.split()[0], ("#444444", "x", "-")))


def _print_style(func):
    """Run a plotting function under the print style (``RC``) without changing global state."""

    @functools.wraps(func)
    def wrapper(*args, **kwargs):
        import matplotlib

        with matplotlib.rc_context(RC):
            return func(*args, **kwargs)

    return wrapper


def _figure(width_in: float, height_in: float,
            layout: Literal["constrained", "compressed", "tight"] | None = "constrained") -> Figure:
    return Figure(figsize=(width_in, height_in), layout=layout)


def _save(fig: Figure, out_dir: str | Path, name: str) -> tuple[Path, Path]:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    png, svg = out / f"{name}.png", out / f"{name}.svg"
    fig.savefig(png, dpi=200, bbox_inches="tight", pad_inches=0.08)
    fig.savefig(svg, bbox_inches="tight", pad_inches=0.08)
    log.info("wrote %s and %s", png, svg)
    return png, svg


def _run_label(r: Run) -> str:
    return f"{r.policy}, fleet {r.fleet}, seed {r.seed}" + (
        f", {r.mode}" if r.mode != "measured" else "")


# -- MFD fit --------------------------------------------------------------------------------------
def fit_mfd(accumulation, speed_mps):
    """The least-squares MFD (:func:`analysis.mfd.fit_mfd`), failing as a :class:`RunError`."""
    try:
        return mfd.fit_mfd(accumulation, speed_mps)
    except ValueError as exc:
        raise RunError(str(exc)) from None


# -- route map (the paper's Fig. 3) ---------------------------------------------------------------
def _hours(run: Run) -> tuple[int, int]:
    rph = run.requests_per_hour
    if not rph:
        return 0, 1
    low, high = int(np.argmin(rph)), int(np.argmax(rph))
    if low == high:
        high = low + 1 if low + 1 < len(rph) else low
    return low, high


def _pick_plan(plans: pd.DataFrame, hour: int, request_id: str | None) -> pd.Series | None:
    """The plan to draw in ``hour``: ``request_id`` if given, else the optimal plan whose route
    differs from the shortest with the largest gain J − J_shortest, among trips of at least 6 km
    (else 3 km, else all)."""
    if request_id is not None:
        hit = plans[plans.request_id.astype(str) == str(request_id)]
        return hit.iloc[0] if len(hit) else None
    p = plans[(plans.time_s // 3600 == hour) & plans.J.notna()]
    if not len(p):
        return None
    ok = p[(p.status == "optimal") & (p.applied.astype(str) == "True")]
    p = ok if len(ok) else p
    differs = p[p.length_m > p.shortest_length_m + 1.0]
    p = differs if len(differs) else p
    for min_m in (6000.0, 3000.0):
        if (p.shortest_length_m >= min_m).any():
            p = p[p.shortest_length_m >= min_m]
            break
    gain = (p.J - p.J_shortest).fillna(0.0)
    return p.loc[gain.idxmax()]


def _polyline(net, edges: np.ndarray, shapes: list[list[float]] | None = None) -> np.ndarray:
    """A route's points: the edges' SUMO shapes one after another, else their junctions."""
    if shapes is not None:
        return np.concatenate([np.asarray(shapes[int(e)], dtype=float).reshape(-1, 2)
                               for e in edges])
    j = np.concatenate([[net.edge_from[edges[0]]], net.edge_to[edges]])
    return net.junction_xy[j]


@_print_style
def plot_route_map(runs: RunsLike, out_dir: str | Path, network_dir: str | Path | None = None,
                   demand_dir: str | Path | None = None,
                   request_ids: tuple[str | None, str | None] = (None, None),
                   name: str = "route_map") -> tuple[Path, Path]:
    """Planned vs shortest route of one trip in a low- and a high-demand hour (paper Fig. 3).

    The trip per hour is taken from ``plans.csv`` of the first ``proposed`` run (the optimal
    plan that gains most match probability over the shortest route, trips ≥ 6 km first, else
    ≥ 3 km; ``request_ids`` chooses them instead). Each panel is zoomed on its trip. The
    planned route is the plan's ``edges``. The shortest route is recomputed (plans.csv keeps
    only its length) with :meth:`planner.RoutePlanner.shortest` on the same network tables —
    the planner's definition, a simple route, whose J is ``J_shortest`` — or, if that fails,
    by Dijkstra over ``edges.csv`` + ``connections.csv`` (a walk that may U-turn; then said in
    the legend).

    Colour: the *demand attraction* λ_Att of the paper's §II-B per edge (mean of its two
    junctions, requests per hour) for that trip's O → D and the hour's request rate, from
    ``build/demand/od_share.csv``. It is what p_edge depends on besides n(i), the number of
    taxis near each junction; n(i) needs the other taxis' positions and routes at that
    moment, which no output records, so p_edge itself cannot be recomputed and those taxis are
    not drawn. With a uniform taxi density p_edge would be a monotone function of λ_Att.
    """
    candidates = [r for r in as_runs(runs) if r.policy == "proposed"]
    if not candidates:
        raise RunError("the route map needs a run of policy proposed (its plans.csv holds the "
                       "planned routes)")
    run = candidates[0]
    plans = run.read_csv("plans.csv", "the route map")
    net, net_file = load_run_network([run], network_dir, "the route map")
    shapes = edge_shapes(net, net_file)
    demand = run.scenario.get("demand", {})
    od = None
    if not (demand.get("trips_csv") or demand.get("synthetic_uniform")
            or demand.get("persons_file")):
        od = load_od_share(net, demand_dir, "the route map", demand.get("max_snap_m"))
    rph = run.requests_per_hour or (0.0,)
    hours = _hours(run)
    picks = [_pick_plan(plans, h, rid) for h, rid in zip(hours, request_ids, strict=True)]
    if all(p is None for p in picks):
        raise RunError(f"{run.path / 'plans.csv'} holds no planned route in hours "
                       f"{hours[0] + 1} and {hours[1] + 1}")
    # fixed layout: two square map panels, legends below them, the colour bar at the right
    fig = _figure(11.0, 6.6, layout=None)
    axes = [fig.add_axes((0.06, 0.25, 0.40, 0.62)), fig.add_axes((0.51, 0.25, 0.40, 0.62))]
    # undirected segments once
    pair = np.sort(np.stack([net.edge_from, net.edge_to], axis=1), axis=1)
    _, first = np.unique(pair, axis=0, return_index=True)
    seg_xy = (np.stack([net.junction_xy[net.edge_from[first]],
                        net.junction_xy[net.edge_to[first]]], axis=1) / 1000.0
              if shapes is None else
              [np.asarray(shapes[int(e)], dtype=float).reshape(-1, 2) / 1000.0 for e in first])
    values: list[np.ndarray | None] = []
    for h, p in zip(hours, picks, strict=True):
        if p is None or od is None:
            values.append(None)
            continue
        e = edge_indices(net, str(p.edges).split(), f"{run.path / 'plans.csv'} ({p.request_id})")
        rate = rph[h] / 3600.0 if h < len(rph) else rph[-1] / 3600.0
        att = attraction_per_s(net, od, rate, int(net.edge_to[e[0]]), int(net.edge_from[e[-1]]))
        values.append(3600.0 * 0.5 * (att[net.edge_from[first]] + att[net.edge_to[first]]))
    finite = np.concatenate([v[v > 0] for v in values if v is not None] or [np.array([])])
    norm = LogNorm(vmin=float(np.percentile(finite, 2)), vmax=float(finite.max())) \
        if len(finite) else None
    mappable = None
    for ax, h, p, val in zip(axes, hours, picks, values, strict=True):
        rate_txt = f"{rph[h]:g} requests/h" if h < len(rph) else ""
        ax.set_title(f"hour {h + 1} ({rate_txt})" if p is None else
                     f"hour {h + 1} ({rate_txt}): {p.request_id} planned at "
                     f"{_clock(run_clock_hour(run), p.time_s)}")
        # LineCollection's stub wants a Sequence of lines, which seg_xy as one (lines, points, 2)
        # array is not to the type checker; matplotlib iterates it line by line all the same
        if val is None or norm is None:  # no positive λ_Att anywhere: no colour scale
            lc = LineCollection(seg_xy, colors="#bbbbbb", linewidths=0.6)  # type: ignore[arg-type]
        else:
            lc = LineCollection(seg_xy, cmap="GnBu", norm=norm, linewidths=1.1)  # type: ignore[arg-type]
            lc.set_array(np.clip(val, norm.vmin, None))
            mappable = lc
        ax.add_collection(lc)
        ax.set_aspect("equal")
        ax.grid(False)
        ax.set_xlabel("x (km)")
        if p is None:
            ax.text(0.5, 0.5, f"no planned trip in hour {h + 1}\n(run ends at "
                    f"{run.duration_s / 3600:g} h)", transform=ax.transAxes, ha="center",
                    va="center", fontsize=11, bbox={"fc": "white", "ec": "0.5"})
            ax.autoscale_view()
            continue
        planned = edge_indices(net, str(p.edges).split(), f"{run.path / 'plans.csv'} ({p.request_id})")
        shortest, short_len, how = _shortest(net, int(planned[0]), int(planned[-1]))
        if abs(short_len - float(p.shortest_length_m)) > 1.0:
            log.warning("%s: drawn shortest route %.0f m (%s), plans.csv shortest_length_m %.0f m",
                        p.request_id, short_len, how, p.shortest_length_m)
        pxy = _polyline(net, planned, shapes) / 1000.0
        sxy = _polyline(net, shortest, shapes) / 1000.0
        ax.plot(pxy[:, 0], pxy[:, 1], color="black", lw=5.2, solid_capstyle="round")
        ax.plot(pxy[:, 0], pxy[:, 1], color="#E69F00", lw=3.2, solid_capstyle="round",
                label=f"planned {p.length_m / 1000:.2f} km, J = {p.J:.3f}")
        ax.plot(sxy[:, 0], sxy[:, 1], color="white", lw=4.0)
        ax.plot(sxy[:, 0], sxy[:, 1], color="#CC0066", lw=2.4, ls=(0, (3, 1.5)),
                label=f"shortest {short_len / 1000:.2f} km, J = {p.J_shortest:.3f}"
                      + ("" if how == "planner" else f" ({how})"))
        ax.plot(*pxy[0], "o", ms=10, mfc="white", mec="black", mew=2, label="O: where planned")
        ax.plot(*pxy[-1], "s", ms=10, mfc="black", mec="white", mew=1.5, label="D: destination")
        ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.1), ncols=2, framealpha=1.0)
        _zoom(ax, np.vstack([pxy, sxy]))
    for ax in axes:
        ax.set_ylabel("y (km)")
    if mappable is not None:
        cb = fig.colorbar(mappable, cax=fig.add_axes((0.93, 0.3, 0.013, 0.52)))
        cb.set_label("demand attraction λ_Att per edge (requests/h, log scale)")
    fig.suptitle(f"Planned vs shortest route of one trip per hour (run {run.run_id})",
                 fontsize=11, y=0.975)
    fig.supxlabel("Network colour: demand attraction λ_Att for the trip's O → D at the hour's "
                  "request rate. p_edge also needs the other taxis' positions,\nwhich no output "
                  "records, so it is not drawn; nor are the other taxis.", fontsize=9, y=0.015)
    return _save(fig, out_dir, name)


def _shortest(net, origin: int, dest: int) -> tuple[np.ndarray, float, str]:
    """The shortest route as the planner defines it (simple: no junction twice, so no U-turn),
    from :class:`planner.RoutePlanner` on the same network; else the shortest drivable walk."""
    from planner import PlannerError, RoutePlanner

    try:
        if _PLANNERS.get("net") is not net:
            _PLANNERS.update(net=net, planner=RoutePlanner(net))
        plan = _PLANNERS["planner"].shortest(str(net.edge_ids[origin]), str(net.edge_ids[dest]))
        route = np.asarray(plan.edges, dtype=np.int64)
        return route, float(net.edge_length_m[route].sum()), "planner"
    except (PlannerError, ValueError) as exc:
        log.warning("planner's shortest route unavailable (%s); drawing the shortest walk", exc)
        route, length = shortest_walk(net, origin, dest)
        return route, length, "shortest walk, U-turns allowed"


_PLANNERS: dict = {}


def _zoom(ax, xy: np.ndarray, min_span_km: float = 3.0) -> None:
    """Centre ``ax`` on the points with a margin, at least ``min_span_km`` wide and high."""
    lo, hi = xy.min(axis=0), xy.max(axis=0)
    span = max(float((hi - lo).max()) * 1.4, min_span_km)
    mid = (lo + hi) / 2
    ax.set_xlim(mid[0] - span / 2, mid[0] + span / 2)
    ax.set_ylim(mid[1] - span / 2, mid[1] + span / 2)


def _clock(start_hour: float | None, time_s: float) -> str:
    """A time of day, or SUMO's time (t = … s) for a run whose requests carry none."""
    if start_hour is None:
        return f"t = {time_s:.0f} s"
    minutes = int(round(start_hour * 60 + time_s / 60.0))
    return f"{minutes // 60 % 24:02d}:{minutes % 60:02d}"


# -- occupancy over time --------------------------------------------------------------------------
@_print_style
def plot_occupancy(runs: RunsLike, out_dir: str | Path, name: str = "occupancy") -> tuple[Path, Path]:
    """Taxis with 0, 1 and 2 passengers aboard over time (``network.csv``), one panel a run."""
    rs = sorted(as_runs(runs), key=lambda r: (POLICY_ORDER.get(r.policy, 9), r.fleet, r.seed,
                                               r.mode))
    frames = [(r, r.read_csv("network.csv", "the occupancy figure")) for r in rs]
    n = len(frames)
    cols = 1 if n == 1 else 2
    rows = math.ceil(n / cols)
    fig = _figure(7.0 if cols == 1 else 10.0, 3.2 * rows + 0.4)
    axes = np.atleast_1d(fig.subplots(rows, cols, sharex=True, sharey=True, squeeze=False)).ravel()
    series = (("taxis_empty", "empty", "#999999", "-"),
              ("taxis_one_aboard", "1 aboard", "#0072B2", "--"),
              ("taxis_two_aboard", "2 aboard", "#D55E00", "-"))
    for ax, (r, df) in zip(axes, frames, strict=False):
        t = r.start_hour + df.time_s / 3600.0
        for col, label, color, ls in series:
            ax.plot(t, df[col], color=color, ls=ls, lw=2.0 if col == "taxis_two_aboard" else 1.6,
                    label=label)
        ax.set_title(_run_label(r))
        ax.set_ylabel("taxis")
    top = max(float((df.taxis_empty + df.taxis_one_aboard + df.taxis_two_aboard).max())
              for _, df in frames)
    axes[0].set_ylim(0, top * 1.05 if np.isfinite(top) and top > 0 else 1)
    for ax in axes[n:]:
        ax.set_visible(False)
    for ax in axes[max(0, n - cols):n]:
        ax.set_xlabel("time of day (h)")
        ax.xaxis.set_tick_params(labelbottom=True)
    axes[0].legend(loc="upper right", ncols=3)
    fig.suptitle("Taxis by occupancy (one sample per minute)")
    return _save(fig, out_dir, name)


# -- MFD ------------------------------------------------------------------------------------------
@_print_style
def plot_mfd(runs: RunsLike, out_dir: str | Path, name: str = "mfd") -> tuple[Path, Path]:
    """Space-mean speed vs accumulation measured in SUMO (``network.csv``), the least-squares
    line v = v_free·(1 − n/n_jam) through all samples, and the MFD the scenario configures
    for the ``mfd`` travel-time mode."""
    rs = as_runs(runs)
    frames = [(r, r.read_csv("network.csv", "the MFD figure")) for r in rs]
    fig = _figure(7.0, 4.6)
    ax = fig.subplots()
    markers = "os^Dv<>P"
    for k, (r, df) in enumerate(frames):
        ax.plot(df.accumulation_veh, df.space_mean_speed_mps, markers[k % len(markers)], ms=4,
                alpha=0.7, mfc="none", label=_run_label(r))
    n = np.concatenate([df.accumulation_veh.to_numpy(float) for _, df in frames])
    v = np.concatenate([df.space_mean_speed_mps.to_numpy(float) for _, df in frames])
    xmax = float(np.nanmax(n)) * 1.1 if np.isfinite(n).any() else 1.0
    x = np.linspace(0, xmax, 50)
    try:
        fit = fit_mfd(n, v)
        ax.plot(x, fit.free_speed_mps * (1 - x / fit.jam_accumulation), color="black", lw=2,
                label=f"least squares: v_free = {fit.free_speed_mps:.2f} m/s, "
                      f"n_jam = {fit.jam_accumulation:,.0f} veh, R² = {fit.r2:.2f}")
    except RunError as exc:
        log.warning("MFD not fitted: %s", exc)
        ax.text(0.5, 0.05, f"no fit: {exc}", transform=ax.transAxes, ha="center")
    tt = rs[0].scenario.get("travel_time", {})
    if "mfd_free_speed_mps" in tt and "mfd_jam_accumulation" in tt:
        vf, nj = float(tt["mfd_free_speed_mps"]), float(tt["mfd_jam_accumulation"])
        vmin = float(tt.get("mfd_min_speed_mps", 0.0))
        ax.plot(x, np.maximum(vmin, vf * (1 - x / nj)), color="#CC79A7", lw=2, ls="--",
                label=f"scenario's mfd mode: v_free = {vf:g} m/s, n_jam = {nj:,.0f} veh")
    ax.set_xlim(0, xmax)
    ax.set_ylim(bottom=0)
    ax.set_xlabel("accumulation n (vehicles in the network)")
    ax.set_ylabel("space-mean speed v (m/s)")
    ax.set_title("MFD measured in SUMO (one sample per minute)")
    ax.legend(loc="lower left")
    return _save(fig, out_dir, name)


# -- SUMO vs observed edge speeds -----------------------------------------------------------------
def observed_csv_path(observed_csv: str | Path | None = None) -> Path:
    if observed_csv:
        return Path(observed_csv)
    from sumo_net.data import data_dir

    return data_dir() / OBSERVED_CSV


def simplified_edge_speeds(runs: Sequence[Run], network_dir=None, observed_csv=None,
                           day: str | None = None) -> pd.DataFrame:
    """Per simplified edge: observed (mean of D7..D9, or ``day``'s) and SUMO speed (m/s).

    Per original link k both directions' ``edge_speeds.csv`` rows (``l<k>f``, ``l<k>r``, every
    interval of every run) are pooled into a vehicle-weighted mean speed; a simplified edge
    combines its links as length over travel time, Σ L / Σ (L / v), with L the link's
    ``data_length_m`` from ``edges.csv``, over the links that saw traffic."""
    other = [r for r in runs if r.scenario.get("net")]
    if other and network_dir is None:
        raise RunError(f"the edge-speed figure compares with the observed Shenzhen speeds; run "
                       f"{other[0].run_id} drove on its own network ({other[0].scenario['net']})")
    path = observed_csv_path(observed_csv)
    if not path.is_file():
        raise MissingInputError(f"{path} not found: the edge-speed figure needs the observed "
                                "Shenzhen speeds (set SHENZHEN_DATA_DIR)")
    need = edge_speeds.OBSERVED_COLUMNS
    if missing := [c for c in need if c not in pd.read_csv(path, nrows=0).columns]:
        raise RunError(f"{path} lacks the column(s) {', '.join(missing)}")
    net = load_network(network_dir, "the edge-speed figure")
    speeds = pd.concat([r.read_csv("edge_speeds.csv", "the edge-speed figure") for r in runs])
    per_edge = speeds.assign(nv=speeds.vehicles_mean * speeds.speed_mps).groupby(
        "edge", sort=False)[["vehicles_mean", "nv"]].sum()
    v_link = edge_speeds.link_speeds(per_edge.index.astype(str), per_edge.vehicles_mean,
                                     per_edge.nv)
    return edge_speeds.simplified_speeds(
        edge_speeds.read_observed(path, day), v_link,
        edge_speeds.link_lengths(net.edge_ids, net.edge_data_length_m))


@_print_style
def plot_edge_speeds(runs: RunsLike, out_dir: str | Path, network_dir: str | Path | None = None,
                     observed_csv: str | Path | None = None,
                     name: str = "edge_speeds", day: str | None = None,
                     edges: str = "all") -> tuple[Path, Path]:
    """SUMO's speed vs the observed 05–08 h Shenzhen speed per simplified edge (scatter),
    with the Pearson correlation, RMSE and mean ratio; every interval of every run pooled.
    ``day``: one observed day (default the mean of three); ``edges``: all, or the calibration's
    held-out or training edges (:func:`analysis.edge_speeds.calibration_edges`)."""
    rs = as_runs(runs)
    df = simplified_edge_speeds(rs, network_dir, observed_csv, day)
    chosen = edge_speeds.calibration_edges(edges)
    if chosen is not None:
        df = df[df["smoothed_edge"].isin(chosen)]
    fit = edge_speeds.agreement(df)
    both = df.dropna()
    fig = _figure(6.2, 6.2)
    ax = fig.subplots()
    ax.plot(both.observed_mps, both.sumo_mps, "o", ms=4, mfc="none", mec="#0072B2", alpha=0.8)
    top = float(np.nanmax(np.concatenate([both.observed_mps, both.sumo_mps, [1.0]]))) * 1.05
    ax.plot([0, top], [0, top], color="black", ls="--", lw=1.2, label="SUMO = observed")
    r = float(np.corrcoef(both.observed_mps, both.sumo_mps)[0, 1]) if len(both) > 2 else math.nan
    ax.set_xlim(0, top)
    ax.set_ylim(0, top)
    ax.set_aspect("equal")
    ax.set_xlabel(f"observed speed, {'mean of 3 days' if day is None else day} 05–08 h (m/s)")
    ax.set_ylabel("SUMO speed, vehicle-weighted (m/s)")
    span = ", ".join(sorted({f"{r_.duration_s / 3600:.3g} h" for r_ in rs}))
    which = "" if edges == "all" else f" {'held-out' if edges == 'heldout' else 'training'}"
    ax.set_title(f"SUMO vs observed speed per simplified edge\n{len(both)} of {len(df)}{which} "
                 f"edges with traffic, Pearson r = {r:.2f}, RMSE {fit['rmse_mps']:.2f} m/s\n"
                 f"mean SUMO {both.sumo_mps.mean():.2f} m/s, observed "
                 f"{both.observed_mps.mean():.2f} m/s (× {fit['mean_ratio']:.3f}); "
                 f"{len(rs)} run(s) pooled ({span})")
    ax.legend(loc="upper left")
    return _save(fig, out_dir, name)


# -- answer rate vs fleet size --------------------------------------------------------------------
@_print_style
def plot_answer_rate_vs_fleet(runs: RunsLike, out_dir: str | Path,
                              name: str = "answer_rate_vs_fleet") -> tuple[Path, Path]:
    """Answer rate (mean and 95 % CI over seeds) against fleet size, one line per policy
    (and scenario variant), with the paper's published points."""
    rs = as_runs(runs)
    rows = build_table(rs)
    curves: dict[tuple[str, str], list] = {}
    for row in rows:
        curves.setdefault((row.policy, row.variant), []).append(row)
    fig = _figure(7.0, 5.2 + 0.25 * len(curves))
    ax = fig.subplots()
    for (policy, variant), members in curves.items():
        members.sort(key=lambda t: t.fleet)
        color, marker, ls = _style(policy)
        x = [m.fleet for m in members]
        y = [m.values["answer_rate_pct"].mean for m in members]
        err = [0.0 if not math.isfinite(m.values["answer_rate_pct"].half_width)
               else m.values["answer_rate_pct"].half_width for m in members]
        counts = sorted({len(m.seeds) for m in members})
        seeds = (f"n = {counts[0]} seed{'s' if counts[0] > 1 else ''} per point"
                 if len(counts) == 1 else "n = " + "/".join(str(len(m.seeds)) for m in members)
                 + " seeds")
        ax.errorbar(x, y, yerr=err, color=color, marker=marker, ls=ls, capsize=4, ms=7,
                    label=f"{policy}{' [' + variant + ']' if variant else ''} ({seeds})")
    from analysis.table import PAPER_TABLE, paper_scenario

    for label, vals in (("proposed", 100), ("shortest", 100), ("noshare", 100),
                        ("noshare +20%", 120)):
        if any(r.policy == label.split()[0] and paper_scenario(r) for r in rs):
            color, marker, _ = _style(label.split()[0])
            ax.plot(vals, PAPER_TABLE[label][0], marker, ms=10, mfc="none", mec=color, mew=1.6)
    if any(paper_scenario(r) for r in rs):
        ax.plot([], [], "o", ms=10, mfc="none", mec="0.3", mew=1.6,
                label="open markers: the paper (one 3 h run each)")
    ax.set_xlabel("fleet size (taxis)")
    ax.set_ylabel("answer rate (%)")
    ax.set_title("Answer rate vs fleet size (error bars: 95 % CI over seeds)")
    ax.margins(x=0.15, y=0.15)
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.14), ncols=1)
    return _save(fig, out_dir, name)


# -- planner times --------------------------------------------------------------------------------
@_print_style
def plot_plan_times(runs: RunsLike, out_dir: str | Path, name: str = "plan_times") -> tuple[Path, Path]:
    """Distribution of the time to plan a route after a first pick-up (``plans.csv``
    ``plan_time_ms``: the planner for ``proposed``, a shortest-path query otherwise), log x."""
    rs = as_runs(runs)
    by_policy: dict[str, list[np.ndarray]] = {}
    for r in rs:
        df = r.read_csv("plans.csv", "the planner-time figure")
        by_policy.setdefault(r.policy, []).append(df.plan_time_ms.to_numpy(float))
    data = {k: np.concatenate(v) for k, v in by_policy.items()}
    data = {k: v[np.isfinite(v) & (v > 0)] for k, v in data.items()}
    allv = np.concatenate([v for v in data.values() if len(v)] or [np.array([])])
    if not len(allv):
        raise RunError("plans.csv of the runs " + ", ".join(r.run_id for r in rs)
                       + " hold no planner times")
    bins = np.logspace(np.log10(allv.min() * 0.9), np.log10(allv.max() * 1.1), 40)
    fig = _figure(7.0, 5.2)
    ax = fig.subplots()
    order = {"proposed": 0, "shortest": 1, "noshare": 2}
    for policy, v in sorted(data.items(), key=lambda kv: (order.get(kv[0], 9), kv[0])):
        if not len(v):
            continue
        color, _, ls = _style(policy)
        p50, p95 = np.percentile(v, [50, 95])
        # bins: matplotlib's stub says Sequence[float], which an ndarray of edges is not to the
        # type checker; hist documents and accepts any sequence (it hands bins to np.histogram)
        ax.hist(v, bins=bins, histtype="step", color=color, ls=ls, lw=2,  # type: ignore[arg-type]
                label=f"{policy}{'' if policy == 'proposed' else ' (shortest-path query)'}: "
                      f"{len(v)} plans, p50 {p50:.1f} ms, p95 {p95:.1f} ms, "
                      f"max {v.max():.0f} ms")
        ax.axvline(p50, color=color, lw=1, ls=":")
    ax.set_xscale("log")
    ax.set_xlabel("plan time per pick-up (ms, log scale)")
    ax.set_ylabel("plans")
    ax.set_title("Route planning time after the first pick-up (dotted: medians)")
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.15))
    return _save(fig, out_dir, name)


FIGURES = {
    "route_map": plot_route_map,
    "occupancy": plot_occupancy,
    "mfd": plot_mfd,
    "edge_speeds": plot_edge_speeds,
    "answer_rate_vs_fleet": plot_answer_rate_vs_fleet,
    "plan_times": plot_plan_times,
}


def all_figures(runs: RunsLike, out_dir: str | Path, network_dir=None, demand_dir=None,
                observed_csv=None) -> dict[str, tuple[Path, Path] | str]:
    """Every figure; a figure that cannot be drawn gives its reason instead of paths."""
    rs = as_runs(runs)
    done: dict[str, tuple[Path, Path] | str] = {}
    calls = {
        "route_map": lambda: plot_route_map(rs, out_dir, network_dir, demand_dir),
        "occupancy": lambda: plot_occupancy(rs, out_dir),
        "mfd": lambda: plot_mfd(rs, out_dir),
        "edge_speeds": lambda: plot_edge_speeds(rs, out_dir, network_dir, observed_csv),
        "answer_rate_vs_fleet": lambda: plot_answer_rate_vs_fleet(rs, out_dir),
        "plan_times": lambda: plot_plan_times(rs, out_dir),
    }
    for key, call in calls.items():
        try:
            done[key] = call()
        except RunError as exc:
            log.warning("figure %s not drawn: %s", key, exc)
            done[key] = str(exc)
    return done
