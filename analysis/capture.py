"""The share of the headroom a policy captures (issue 33), from run outputs only.

::

  python -m analysis.capture RUN_OR_STUDY... [--seed-use tuning|evaluation]
  python -m analysis.capture --tuning STUDY... --evaluation STUDY...
        [--csv headroom_capture.csv] [--metrics metrics.csv] [--reference shortest]

Runs are grouped by scenario (every field but the policy, its settings and the seed); in each
scenario every other policy (with its settings) is paired by seed with the reference policy
(default ``shortest``). For each it gives the paired difference of ``served_pct`` (the riders
delivered, wind-down included: the headroom bound counts requests never served, so this is the
metric it bounds) and of the paper's ``answer_rate_pct``, mean and 95 % Student-t interval over
the shared seeds, and the share of the reference's headroom captured, ``share = diff /
headroom``, for both headroom figures of :mod:`analysis.headroom`: the clairvoyant first-order
bound (``headroom_points``) and the freed-taxi chain bound (``headroom_chain_points``), each the
mean over the reference's runs on the same seeds. The share's interval is the difference's
divided by that mean (the headroom taken as known).

``--csv`` writes one row per scenario × policy × metric × headroom figure with the columns
``world, scenario, policy, seeds, seed_use, diff_points, ci_low, ci_high, headroom_points,
share, metric, headroom_kind, share_low, share_high``. ``--metrics`` writes, per scenario and
policy (``seeds``: how many it shares with the reference; ``seed_range``: the first and last
of its own, which its means are over), the mean and 95 % half-width of Table I's metrics,
served_pct, km per served rider, the planner's CPU time per plan (p50, p95) and the route
figures of :mod:`analysis.detours`, and each one's paired difference with the reference.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import math
import sys
from collections.abc import Sequence
from pathlib import Path

from analysis.detours import route_figures
from analysis.headroom import run_headroom
from analysis.runs import Run, RunError, find_runs, flat_scenario
from analysis.table import mean_ci

#: summary.json / timing.json fields reported per policy
SUMMARY_FIELDS = ("answer_rate_pct", "served_pct", "avg_wait_s", "shared_orders", "shared_km",
                  "empty_km", "vehicle_km_per_served")
TIMING_FIELDS = ("plan_cpu_ms_p50", "plan_cpu_ms_p95")
ROUTE_FIELDS = ("route_differs_pct", "route_ratio_mean", "route_ratio_p95")
#: the metrics whose differences are read against the headroom
CAPTURE_METRICS = ("served_pct", "answer_rate_pct")
HEADROOMS = (("first_order", "headroom_points"), ("chain", "headroom_chain_points"))
CSV_COLUMNS = ("world", "scenario", "policy", "seeds", "seed_use", "diff_points", "ci_low",
               "ci_high", "headroom_points", "share", "metric", "headroom_kind", "share_low",
               "share_high")
#: fields that name the policy (not the scenario)
POLICY_KEYS = ("policy", "seed", "name")


def policy_name(run: Run) -> str:
    """The policy's label with its own settings: ``SlackGate(gain_per_km=0.1, reserve=0.1)``."""
    name = run.policy
    label = name.rpartition(":")[2] if ":" in name else name
    settings = run.scenario.get("policy_settings") or {}
    if settings:
        label += "(" + ", ".join(f"{k}={settings[k]}" for k in sorted(settings)) + ")"
    return label


def scenario_fields(run: Run) -> dict:
    """The run's scenario without its policy, the policy's settings and the seed."""
    flat = flat_scenario(run)
    return {k: v for k, v in flat.items()
            if k not in POLICY_KEYS and not k.startswith("policy_settings")}


def scenario_label(fields: dict, differ: Sequence[str]) -> str:
    """The scenario's name by the fields that vary between the scenarios of the input."""
    short = {"fleet.size": "fleet", "demand.min_ride_m": "min_ride_m"}
    return ", ".join(f"{short.get(k, k)}={fields.get(k)}" for k in differ) or "default"


def run_values(run: Run, headroom: bool) -> dict[str, float]:
    """The figures of one run (its headroom only when asked: it costs a few seconds)."""
    out: dict[str, float] = {}
    for k in SUMMARY_FIELDS:
        v = run.summary.get(k)
        out[k] = float(v) if isinstance(v, int | float) and not isinstance(v, bool) else math.nan
    for k in TIMING_FIELDS:
        v = run.timing.get(k)
        out[k] = float(v) if isinstance(v, int | float) else math.nan
    if (run.path / "plans.csv").is_file():
        plans = run.read_csv("plans.csv", "the route figures")
        figures = route_figures(plans) if len(plans) else {}
        out.update({k: float(figures.get(k, math.nan)) for k in ROUTE_FIELDS})
    if headroom:
        h = run_headroom(run)
        out.update({key: float(h[key]) for _, key in HEADROOMS})
    return out


def capture(runs: Sequence[Run], seed_use: str, reference: str = "shortest"
            ) -> tuple[list[dict], list[dict]]:
    """(rows of the capture CSV, rows of the metrics CSV) for ``runs``."""
    fields = {r.path: scenario_fields(r) for r in runs}
    keys = {r.path: json.dumps(fields[r.path], sort_keys=True, default=str) for r in runs}
    distinct = {k: json.loads(k) for k in set(keys.values())}
    names = sorted({n for f in distinct.values() for n in f})
    differ = [n for n in names
              if len({json.dumps(f.get(n), default=str) for f in distinct.values()}) > 1]
    groups: dict[str, dict[str, dict[int, Run]]] = {}
    for r in runs:
        groups.setdefault(keys[r.path], {}).setdefault(policy_name(r), {})[r.seed] = r
    capture_rows: list[dict] = []
    metric_rows: list[dict] = []
    for key in sorted(groups, key=lambda k: scenario_label(distinct[k], differ)):
        scen = scenario_label(distinct[key], differ)
        by_policy = groups[key]
        if reference not in by_policy:
            raise RunError(f"scenario {scen}: no {reference} runs to pair with")
        ref_runs = by_policy[reference]
        values = {p: {s: run_values(r, headroom=p == reference) for s, r in members.items()}
                  for p, members in by_policy.items()}
        world = next(iter(ref_runs.values())).world
        for policy in sorted(by_policy, key=lambda p: (p != reference, p)):
            own, ref = values[policy], values[reference]
            seeds = sorted(set(own) & set(ref))
            mine = sorted(own)
            row: dict = {"world": world, "scenario": scen, "policy": policy,
                         "seeds": len(seeds), "seed_range": f"{mine[0]}-{mine[-1]}",
                         "seed_use": seed_use}
            for k in SUMMARY_FIELDS + TIMING_FIELDS + ROUTE_FIELDS:
                m = mean_ci([own[s].get(k, math.nan) for s in mine])
                row[k], row[k + "_ci"] = m.mean, m.half_width
                if policy != reference:
                    d = mean_ci([own[s].get(k, math.nan) - ref[s].get(k, math.nan)
                                 for s in seeds])
                    row["diff_" + k], row["diff_" + k + "_ci"] = d.mean, d.half_width
            if policy == reference:
                for _, hk in HEADROOMS:
                    m = mean_ci([ref[s][hk] for s in sorted(ref)])
                    row[hk], row[hk + "_ci"] = m.mean, m.half_width
            metric_rows.append(row)
            if policy == reference:
                continue
            for metric in CAPTURE_METRICS:
                d = mean_ci([own[s][metric] - ref[s][metric] for s in seeds])
                for kind, hk in HEADROOMS:
                    head = mean_ci([ref[s][hk] for s in seeds]).mean
                    ok = math.isfinite(head) and head > 0
                    capture_rows.append({
                        "world": world, "scenario": scen, "policy": policy,
                        "seeds": f"{seeds[0]}-{seeds[-1]}" if seeds else "",
                        "seed_use": seed_use, "diff_points": d.mean,
                        "ci_low": d.mean - d.half_width, "ci_high": d.mean + d.half_width,
                        "headroom_points": head,
                        "share": d.mean / head if ok else math.nan, "metric": metric,
                        "headroom_kind": kind,
                        "share_low": (d.mean - d.half_width) / head if ok else math.nan,
                        "share_high": (d.mean + d.half_width) / head if ok else math.nan})
    return capture_rows, metric_rows


def _fmt(v) -> str:
    if isinstance(v, float):
        return "" if not math.isfinite(v) else f"{v:.4f}"
    return str(v)


def to_csv(rows: Sequence[dict], columns: Sequence[str] | None = None) -> str:
    cols = list(columns or dict.fromkeys(k for r in rows for k in r))
    out = io.StringIO()
    w = csv.writer(out, lineterminator="\n")
    w.writerow(cols)
    for r in rows:
        w.writerow([_fmt(r.get(c, "")) for c in cols])
    return out.getvalue()


def format_text(rows: Sequence[dict]) -> str:
    lines = []
    for r in rows:
        if r["metric"] != "served_pct":
            continue
        lines.append(f"{r['seed_use']:<10} {r['scenario']:<28} {r['policy']:<58} "
                     f"{r['headroom_kind']:<11} "
                     f"diff {r['diff_points']:+.2f} [{r['ci_low']:+.2f}, {r['ci_high']:+.2f}] "
                     f"headroom {r['headroom_points']:.2f} share {r['share']:+.2f} "
                     f"[{r['share_low']:+.2f}, {r['share_high']:+.2f}] (seeds {r['seeds']})")
    return "\n".join(lines)


def _pm(row: dict, key: str, fmt: str, signed: bool = False) -> str:
    v, h = row.get(key, math.nan), row.get(key + "_ci", math.nan)
    if not isinstance(v, float) or not math.isfinite(v):
        return "–"
    text = f"{v:+{fmt}}" if signed else f"{v:{fmt}}"
    return text + (f" ± {h:{fmt}}" if isinstance(h, float) and math.isfinite(h) else "")


def format_markdown(capture_rows: Sequence[dict], metric_rows: Sequence[dict]) -> str:
    """Two markdown tables: the policies' figures (mean ± 95 % over seeds; differences with
    the reference paired by seed) and the shares of the headroom (served_pct)."""
    lines = ["| seeds | scenario | policy | served % | Δ served pts | Δ answer rate pts | wait s "
             "| shared orders | shared km | empty km | veh-km / served | routes ≠ shortest % "
             "| route / shortest | plan CPU p50 / p95 ms |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- "
             "| --- |"]
    for r in metric_rows:
        lines.append(" | ".join([
            f"| {r['seed_use']} ({r['seeds']})", r["scenario"], r["policy"],
            _pm(r, "served_pct", ".2f"), _pm(r, "diff_served_pct", ".2f", True),
            _pm(r, "diff_answer_rate_pct", ".2f", True), _pm(r, "avg_wait_s", ".1f"),
            _pm(r, "shared_orders", ".0f"), _pm(r, "shared_km", ".0f"), _pm(r, "empty_km", ".0f"),
            _pm(r, "vehicle_km_per_served", ".3f"), _pm(r, "route_differs_pct", ".1f"),
            _pm(r, "route_ratio_mean", ".4f"),
            f"{r.get('plan_cpu_ms_p50', math.nan):.2f} / {r.get('plan_cpu_ms_p95', math.nan):.2f}"
        ]) + " |")
    lines += ["", "| seeds | scenario | policy | headroom | Δ served pts [95 %] | headroom pts "
              "| share [95 %] |", "| --- | --- | --- | --- | --- | --- | --- |"]
    for r in capture_rows:
        if r["metric"] != "served_pct":
            continue
        lines.append(f"| {r['seed_use']} ({r['seeds']}) | {r['scenario']} | {r['policy']} | "
                     f"{r['headroom_kind']} | {r['diff_points']:+.2f} [{r['ci_low']:+.2f}, "
                     f"{r['ci_high']:+.2f}] | {r['headroom_points']:.2f} | {r['share']:+.2f} "
                     f"[{r['share_low']:+.2f}, {r['share_high']:+.2f}] |")
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m analysis.capture", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("paths", nargs="*", help="run or study folders (their seeds: --seed-use)")
    ap.add_argument("--seed-use", choices=("tuning", "evaluation"), default="evaluation")
    ap.add_argument("--tuning", nargs="+", default=[], help="folders of tuning-seed runs")
    ap.add_argument("--evaluation", nargs="+", default=[],
                    help="folders of evaluation-seed runs")
    ap.add_argument("--reference", default="shortest")
    ap.add_argument("--csv", help="write the capture rows here")
    ap.add_argument("--metrics", help="write the per-policy metrics here")
    ap.add_argument("--markdown", help="write both as markdown tables here")
    args = ap.parse_args(argv)
    sets = [(use, paths) for use, paths in ((args.seed_use, args.paths),
                                            ("tuning", args.tuning),
                                            ("evaluation", args.evaluation)) if paths]
    if not sets:
        ap.error("give run or study folders (positional, --tuning or --evaluation)")
    rows: list[dict] = []
    metrics: list[dict] = []
    try:
        for use, paths in sets:
            runs = find_runs(paths).runs
            if not runs:
                raise RunError("no complete runs under " + ", ".join(paths))
            r, m = capture(runs, use, args.reference)
            rows += r
            metrics += m
    except RunError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.csv:
        Path(args.csv).write_text(to_csv(rows, CSV_COLUMNS), encoding="utf-8")
    if args.metrics:
        Path(args.metrics).write_text(to_csv(metrics), encoding="utf-8")
    if args.markdown:
        Path(args.markdown).write_text(format_markdown(rows, metrics), encoding="utf-8")
    print(format_text(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
