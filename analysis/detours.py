"""How much farther riders travel than they must, and why: ``python -m analysis detours RUNS``.

Per run:

- **riders alone**: completed requests that never shared the car, ``ride_distance_m`` (odometer
  from pick-up to drop-off) over ``direct_distance_m`` (the shortest drivable distance between
  the same two positions, loops and U-turns allowed, as the matching's α check measures it):
  the mean ratio, its 90th percentile, the share of riders over α and over α × direct + the
  scenario's ``matching.ride_tolerance_m`` (model version 3: 0 under ``proposed`` but for
  what SUMO adds beyond the plan).
- **plans** (``plans.csv``, policy ``proposed``): between a plan's first and last edge (whole
  edges, and from model version 3 the internal lanes between them), the shortest drivable walk,
  the shortest *simple* route (no junction twice, SPEC §planning 2–3; up to model version 2 the
  planner's budget was α times its length) and the planned route. Reported: how often the walk
  repeats a junction, so that the planner may not drive it, and the length ratios summed over
  the run's plans. From model version 3, every policy's plans also hold the planned ride and
  its budget: Σ planned ride / Σ direct distance, the median slack left (budget − planned ride,
  m) and the share of plans that got the shortest drivable route because no simple route fits
  the budget. Only plans made at pick-up count (``plans.csv`` ``kind``; ``proposed-aware``
  also re-plans mid-ride).
- **routes against the shortest** (``plans.csv``, every policy that plans): the share of the
  routes planned at pick-up that are longer than the shortest simple route between the same
  edges (by more than 0.1 m: a route of the shortest length is a shortest route), the mean and
  95th percentile of planned / shortest length over those plans, and the share of re-plans
  (``proposed-aware``'s ``kind`` ``replan`` and ``replan_kept``) that send a new route.
- **partial-taxi stage** (model version 3, ``requests.csv``): the share of requests that
  reached it (no empty taxi within T_w), the partial taxis they found (mean, at the last step
  with one), the share of those failing rider A's α check and B's, and the median of the best
  slack A's check left (m; negative: every partial taxi failed A).

Groups are policy × fleet × the other scenario fields, as in the table; mean ± 95 % CI over seeds.
"""

from __future__ import annotations

import csv
import io
import json
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from analysis.network import edge_indices, load_network, shortest_walk
from analysis.runs import Run, scenario_key
from analysis.table import POLICY_ORDER, MeanCI, Metric, mean_ci

DETOUR_METRICS: tuple[Metric, ...] = (
    Metric("alone_ride_over_direct_mean", "alone: ride / direct, mean", ".3f"),
    Metric("alone_ride_over_direct_p90", "alone: ride / direct, p90", ".3f"),
    Metric("alone_over_alpha_pct", "alone: riders over α (%)", ".1f"),
    Metric("alone_over_alpha_tol_pct", "alone: riders over α × direct + tolerance (%)", ".2f"),
    Metric("walk_not_simple_pct", "plans: shortest walk repeats a junction (%)", ".1f"),
    Metric("simple_over_walk", "plans: Σ shortest simple / Σ shortest walk", ".3f"),
    Metric("planned_over_walk", "plans: Σ planned / Σ shortest walk", ".3f"),
    Metric("planned_ride_over_direct", "plans: Σ planned ride / Σ direct", ".3f"),
    Metric("plan_slack_m_median", "plans: slack left, median (m)", ".0f"),
    Metric("plans_no_simple_fit_pct", "plans: no simple route fits (%)", ".1f"),
    *(ROUTE_METRICS := (
        Metric("route_differs_pct", "routes: planned longer than shortest (%)", ".1f"),
        Metric("route_ratio_mean", "routes: planned / shortest, mean", ".4f"),
        Metric("route_ratio_p95", "routes: planned / shortest, p95", ".4f"),
        Metric("replans_changing_pct", "routes: re-plans that change the route (%)", ".1f"),
    )),
    Metric("partial_stage_pct", "partial stage: requests reaching it (%)", ".1f"),
    Metric("partial_taxis_mean", "partial stage: partial taxis, mean", ".2f"),
    Metric("partial_failed_a_pct", "partial stage: taxis failing A's α (%)", ".1f"),
    Metric("partial_failed_b_pct", "partial stage: taxis failing B's α (%)", ".1f"),
    Metric("partial_best_a_slack_m_median", "partial stage: A's best slack, median (m)", ".0f"),
)


def run_detours(run: Run, net) -> dict[str, float]:
    """The run's figures of :data:`DETOUR_METRICS` (NaN where the run has none)."""
    from planner.graph import is_simple

    out = {m.key: math.nan for m in DETOUR_METRICS}
    req = run.read_csv("requests.csv", "the detour figures")
    alone = req[(req.status == "completed") & ~req.shared.astype(bool)]
    alone = alone[alone.direct_distance_m > 0]
    matching = run.scenario.get("matching", {})
    if len(alone):
        ratio = (alone.ride_distance_m / alone.direct_distance_m).to_numpy(float)
        alpha = float(matching.get("alpha", 1.2))
        tol = float(matching.get("ride_tolerance_m", 100.0))
        out["alone_ride_over_direct_mean"] = float(ratio.mean())
        out["alone_ride_over_direct_p90"] = float(np.percentile(ratio, 90))
        out["alone_over_alpha_pct"] = 100.0 * float(np.mean(ratio > alpha + 1e-9))
        over = alone.ride_distance_m > alpha * alone.direct_distance_m + tol
        out["alone_over_alpha_tol_pct"] = 100.0 * float(over.mean())
    out.update(_partial_stage(req))
    plans = run.read_csv("plans.csv", "the detour figures")
    out.update(route_figures(plans))
    if "kind" in plans:  # proposed-aware's re-plans start mid-ride: the pick-up plans only
        plans = plans[plans.kind.fillna("pickup") == "pickup"]
    if "planned_ride_m" in plans and len(plans):
        out["planned_ride_over_direct"] = float(plans.planned_ride_m.sum()
                                                / plans.direct_distance_m.sum())
        out["plan_slack_m_median"] = float(plans.ride_slack_m.median())
        out["plans_no_simple_fit_pct"] = 100.0 * float(
            (plans.status == "shortest_drivable_no_simple_fit").mean())
    if run.policy not in ("proposed", "proposed-aware"):
        return out
    walk_m, simple_m, planned_m, not_simple = [], [], [], []
    # from model version 3 the planner's lengths hold the internal lanes: so must the walk's
    conn = ({(int(a), int(b)): float(c) for a, b, c in
             zip(net.conn_from, net.conn_to, net.conn_length_m, strict=True)}
            if run.model_version >= 3 else None)
    for p in plans.itertuples():
        edges = edge_indices(net, str(p.edges).split(), f"{run.path / 'plans.csv'} ({p.request_id})")
        walk, length = shortest_walk(net, int(edges[0]), int(edges[-1]))
        if conn is not None:
            length += sum(conn[(int(a), int(b))] for a, b in zip(walk, walk[1:], strict=False))
        walk_m.append(length)
        simple_m.append(float(p.shortest_length_m))
        planned_m.append(float(p.length_m))
        not_simple.append(not is_simple(net, walk))
    if walk_m:
        total = sum(walk_m)
        out["walk_not_simple_pct"] = 100.0 * float(np.mean(not_simple))
        out["simple_over_walk"] = sum(simple_m) / total
        out["planned_over_walk"] = sum(planned_m) / total
    return out


#: a planned route longer than the shortest by more than this differs from it (m)
ROUTE_TOLERANCE_M = 0.1


def route_figures(plans) -> dict[str, float]:
    """The route figures of :data:`ROUTE_METRICS` from a run's ``plans.csv`` (NaN where there is
    nothing to count: no plan at pick-up, no re-plan)."""
    out = {m.key: math.nan for m in ROUTE_METRICS}
    kind = plans["kind"].fillna("pickup").astype(str) if "kind" in plans else None
    first = plans if kind is None else plans[kind == "pickup"]
    first = first[first.shortest_length_m > 0]
    if len(first):
        ratio = (first.length_m / first.shortest_length_m).to_numpy(float)
        longer = first.length_m > first.shortest_length_m + ROUTE_TOLERANCE_M
        out["route_differs_pct"] = 100.0 * float(longer.mean())
        out["route_ratio_mean"] = float(ratio.mean())
        out["route_ratio_p95"] = float(np.percentile(ratio, 95))
    if kind is not None:
        sent, kept = int((kind == "replan").sum()), int((kind == "replan_kept").sum())
        if sent + kept:
            out["replans_changing_pct"] = 100.0 * sent / (sent + kept)
    return out


def route_table(runs: Sequence[Run]) -> tuple[list[DetourRow], int]:
    """:data:`ROUTE_METRICS` per policy × fleet × scenario variant (mean, 95 % CI over seeds)
    from the runs that keep their ``plans.csv``, and how many runs did not (restored ones)."""
    have = [r for r in runs if (r.path / "plans.csv").is_file()]
    figures = {r.path: route_figures(r.read_csv("plans.csv", "the route figures")) for r in have}
    return _grouped(have, lambda r: figures[r.path], ROUTE_METRICS), len(runs) - len(have)


def format_routes_csv(rows: Sequence[DetourRow]) -> str:
    """The route table as CSV (``routes.csv`` of a published study)."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["policy", "fleet", "variant", "n_seeds",
                *[c for m in ROUTE_METRICS for c in (m.key, f"{m.key}_ci95")]])
    for r in rows:
        cells = []
        for m in ROUTE_METRICS:
            v = r.values[m.key]
            cells += [_num(v.mean), _num(v.half_width)]
        w.writerow([r.policy, r.fleet, r.variant, len(r.seeds), *cells])
    return buf.getvalue()


def _num(x: float) -> str:
    return "" if x is None or not math.isfinite(x) else f"{x:.6g}"


def _partial_stage(req) -> dict[str, float]:
    """The partial-taxi stage figures of :data:`DETOUR_METRICS` (none before model version 3)."""
    if "partial_stage_steps" not in req or not len(req):
        return {}
    reached = req[req.partial_stage_steps > 0]
    out = {"partial_stage_pct": 100.0 * len(reached) / len(req)}
    found = reached[reached.partial_taxis > 0]
    if len(reached):
        out["partial_taxis_mean"] = float(reached.partial_taxis.mean())
    if len(found):
        taxis = float(found.partial_taxis.sum())
        out["partial_failed_a_pct"] = 100.0 * float(found.partial_failed_a_alpha.sum()) / taxis
        out["partial_failed_b_pct"] = 100.0 * float(found.partial_failed_b_alpha.sum()) / taxis
        out["partial_best_a_slack_m_median"] = float(found.partial_best_a_slack_m.median())
    return out


@dataclass(frozen=True)
class DetourRow:
    policy: str
    fleet: int
    seeds: tuple[int, ...]
    values: dict[str, MeanCI]
    variant: str = ""  #: the scenario fields that tell this group from the others ("" if none)


def detour_table(runs: Sequence[Run], network_dir: str | Path | None = None) -> list[DetourRow]:
    """One row per policy × fleet × scenario variant: mean and CI over seeds."""
    net = load_network(network_dir, "the detour figures")
    return _grouped(runs, lambda r: run_detours(r, net), DETOUR_METRICS)


def _grouped(runs: Sequence[Run], figures: Callable[[Run], dict[str, float]],
             metrics: Sequence[Metric]) -> list[DetourRow]:
    """Each run's ``figures`` grouped by policy × fleet × the other scenario fields (mean and CI
    over seeds), a group's variant naming the fields that tell the groups apart."""
    groups: dict[tuple, list[tuple[Run, dict]]] = {}
    for r in runs:
        key = (r.policy, r.fleet, scenario_key(r, ("policy", "fleet.size", "seed")))
        groups.setdefault(key, []).append((r, figures(r)))
    fields = {key: json.loads(key[2]) for key in groups}
    differ = sorted({n for f in fields.values() for n in f
                     if len({json.dumps(g.get(n), default=str) for g in fields.values()}) > 1})
    rows = [DetourRow(policy, fleet, tuple(sorted(r.seed for r, _ in members)),
                      {m.key: mean_ci([v[m.key] for _, v in members]) for m in metrics},
                      ", ".join(f"{n}={fields[key].get(n, 'unset')}" for n in differ))
            for key, members in groups.items() for policy, fleet, _ in [key]]
    rows.sort(key=lambda t: (POLICY_ORDER.get(t.policy, 9), t.fleet, t.variant))
    return rows


def format_detours(rows: Sequence[DetourRow]) -> str:
    """Fixed-width text: one line per metric, one column per group."""
    heads = [f"{r.policy} {r.fleet}" + (f" [{r.variant}]" if r.variant else "")
             + f" (n={len(r.seeds)})" for r in rows]
    width = max(len(m.heading) for m in DETOUR_METRICS)
    cells = [[r.values[m.key].format(m.fmt) for r in rows] for m in DETOUR_METRICS]
    colw = [max(len(h), *(len(c[k]) for c in cells)) for k, h in enumerate(heads)]
    lines = ["  ".join([" " * width] + [h.rjust(w) for h, w in zip(heads, colw, strict=True)])]
    for m, row in zip(DETOUR_METRICS, cells, strict=True):
        lines.append("  ".join([m.heading.ljust(width)]
                               + [c.rjust(w) for c, w in zip(row, colw, strict=True)]))
    lines.append("mean ± 95 % CI half-width over seeds; – where the policy has no such figure")
    return "\n".join(lines) + "\n"
