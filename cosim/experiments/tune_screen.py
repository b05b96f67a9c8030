"""Screen a ζ × η grid on the planner alone, before spending core-hours on simulations.

``python -m cosim tune --config studies/tune.toml --screen 60`` plans the same real trips for
every (ζ, η) of the study's grid and prints how the routes differ from those at the paper's
default ζ = 1, η = 0.001 (else at the grid's first point). Grid points whose routes are all
the same can only differ in a simulation by chance, so a grid worth running spans points whose
routes differ.

Why routes can coincide: per second, p_node = 1 − ζ·exp(−x) with x = λ_Att / (η·n). With
ζ = 1 and x ≪ 1, p_node ≈ x, so every edge weight −T̂·log(1 − p_edge) scales with 1/η and the
best route under the detour budget does not depend on η at all. ζ < 1 adds a floor 1 − ζ per
second to every p_node, which outweighs x ≈ 10⁻³ s⁻¹ unless 1 − ζ is of that order, and then
the planner simply maximises travel time within the budget.

The inputs are the scenario's own: the network, its λ of the hour and requests drawn from it
(by default the first 60 of the second hour whose shortest route is at least 1 km). What no
simulation has produced yet is stood in for: ``empty_taxis`` empty taxis at random junctions,
no partially occupied ones, and T̂ = length / min(speed limit, 10.3 m/s, the observed 05–08 h mean speed).
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np
import pandas as pd

OBSERVED_MEAN_SPEED_MPS = 10.3  #: mean observed Shenzhen edge speed, 05–08 h (SPEC)


def screen(study, n_trips: int = 60, hour: int = 1, empty_taxis: int = 40, seed: int = 1,
           min_length_m: float = 1000.0) -> pd.DataFrame:
    """One row per (ζ, η) of ``study``: how its planned routes compare with the reference's
    (``attrs["reference"]``), over the first ``n_trips`` requests of hour ``hour`` (0-based)
    whose shortest route is at least ``min_length_m``."""
    from cosim.demand.source import prepare_demand
    from cosim.run import resolve_net
    from cosim.scenario import PlannerSettings
    from planner import FleetSnapshot, PlannerParams, RoutePlanner
    from sumo_net.network import load_network

    base = study.points[0].scenario
    pairs = list(dict.fromkeys((p.scenario.planner.zeta, p.scenario.planner.eta)
                               for p in study.points))
    net_path = resolve_net(base)
    net = load_network(net_path)
    with tempfile.TemporaryDirectory() as tmp:
        demand = prepare_demand(base, net, net_path, Path(tmp))
    t0, t1 = 3600.0 * hour, 3600.0 * (hour + 1)
    rates = demand.rates_at(0.5 * (t0 + t1))
    rng = np.random.default_rng(seed)
    fleet = FleetSnapshot(net.junction_xy[rng.integers(net.n_junctions, size=empty_taxis)],
                          np.zeros((0, 2)), ())
    edge_time_s = net.edge_length_m / np.minimum(net.edge_speed_mps, OBSERVED_MEAN_SPEED_MPS)

    def planner(zeta: float, eta: float) -> RoutePlanner:
        p = base.planner
        return RoutePlanner(net, PlannerParams(
            zeta=zeta, eta=eta, alpha=base.matching.alpha, wait_s=base.matching.max_wait_s,
            objective=p.objective, backend=p.backend, time_limit_s=p.time_limit_s))

    first = planner(*pairs[0])
    trips: list[tuple[int, int]] = []
    for r in demand.requests:
        if len(trips) == n_trips:
            break
        if t0 <= r.time_s < t1 and r.origin_edge != r.destination_edge \
                and first.shortest(r.origin_edge, r.destination_edge).length_m >= min_length_m:
            trips.append((r.origin_edge, r.destination_edge))
    if not trips:
        raise ValueError(f"no request of at least {min_length_m:g} m in hour {hour + 1} of the "
                         "scenario")
    default = (PlannerSettings().zeta, PlannerSettings().eta)
    reference = default if default in pairs else pairs[0]
    routes: dict[tuple[float, float], list] = {}
    rows = []
    for zeta, eta in pairs:
        rp = first if (zeta, eta) == pairs[0] else planner(zeta, eta)
        plans = [rp.plan(o, d, rates, fleet, edge_time_s, OBSERVED_MEAN_SPEED_MPS)
                 for o, d in trips]
        routes[zeta, eta] = [p.edges for p in plans]
        ratio = np.array([p.length_m / p.shortest_length_m for p in plans])
        rows.append({"zeta": zeta, "eta": eta, "trips": len(plans),
                     "J_shortest_median": float(np.median([p.J_shortest for p in plans])),
                     "J_median": float(np.median([p.J for p in plans])),
                     "length_ratio_mean": float(ratio.mean()),
                     "deviating_pct": 100.0 * float(np.mean([p.edges != p.shortest_edges
                                                             for p in plans]))})
    ref = routes[reference]
    for row in rows:
        mine = routes[row["zeta"], row["eta"]]
        row["same_route_as_reference_pct"] = 100.0 * float(np.mean(
            [a == b for a, b in zip(mine, ref, strict=True)]))
    out = pd.DataFrame(rows)
    out.attrs["reference"] = reference
    return out


def format_screen(df: pd.DataFrame) -> str:
    """The screen as a fixed-width table with the reference named."""
    zeta, eta = df.attrs.get("reference", (df.zeta.iloc[0], df.eta.iloc[0]))
    head = (f"{len(df)} (ζ, η) points, {int(df.trips.iloc[0])} trips each; same route = "
            f"identical to the route at ζ = {zeta:g}, η = {eta:g}")
    cols = {"zeta": "ζ", "eta": "η", "J_shortest_median": "J shortest (median)",
            "J_median": "J planned (median)", "length_ratio_mean": "length / shortest (mean)",
            "deviating_pct": "deviating %", "same_route_as_reference_pct": "same route %"}
    table = df[list(cols)].rename(columns=cols).to_string(
        index=False, float_format=lambda v: f"{v:.4g}")
    return head + "\n" + table
