"""What a sweep prints and draws: means with 95 % confidence intervals over seeds.

Written into the study's output folder by :func:`report`: ``groups.csv`` (every group of the
varied keys other than ``seed``), ``fleet.png`` and ``fleet_match.json`` when ``fleet.size``
varies, and ``tune.csv``, ``tune_best.json``, ``tune_heatmap.png`` for the ζ × η grid search. The
confidence interval is Student's t: mean ± t(0.975, n − 1) · s / √n over the complete runs of a
group (none for n = 1). Reads only ``study.csv``-style records, never SUMO.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from analysis.table import crossing, mean_ci
from cosim.schema import METRICS, RunStatus, jsonable


class StudyResult(Protocol):
    """What a sweep did (:class:`cosim.experiments.sweep.StudyRun`): the study (its ``name``,
    ``tune`` and ``varied()`` keys), one record per grid point (as in study.csv), the folder."""

    study: Any
    out: Path
    records: dict[str, dict]
    wall_s: float
    executed: int

    def counts(self) -> dict[str, int]: ...


PAPER_FLEET_INCREASE_PCT = 20.0  #: the paper: noshare matches proposed with 20 % more taxis


def _state(rec: dict) -> str:
    """A record's status, or what is on disk for a point a report-only call found pending."""
    on_disk = rec.get("on_disk") or ""
    pending = rec["status"] == RunStatus.PENDING
    return on_disk if pending and on_disk not in ("", RunStatus.MISSING) else \
        rec["status"]


def _complete(result: StudyResult) -> list[dict]:
    return [r for r in result.records.values() if r["status"] == RunStatus.COMPLETE]


def group_keys(result: StudyResult) -> list[str]:
    return [k for k in result.study.varied() if k != "seed"]


def groups(result: StudyResult, metrics=METRICS) -> list[dict]:
    """One row per combination of the varied keys (seed excepted): counts, means, CIs."""
    keys = group_keys(result)
    by: dict[str, list[dict]] = {}
    for r in result.records.values():
        by.setdefault(json.dumps([r["values"][k] for k in keys]), []).append(r)
    rows = []
    for ident, recs in by.items():
        done = [r for r in recs if r["status"] == RunStatus.COMPLETE]
        row = {**dict(zip(keys, json.loads(ident), strict=True)), "runs": len(recs),
               "complete": len(done)}
        for m in metrics:
            ci = mean_ci([r.get(m) for r in done])
            row[m], row[f"{m}_ci95"] = ci.mean, ci.half_width
        rows.append(row)
    return rows


def _fmt(mean: float, half: float, digits: int = 1) -> str:
    if not math.isfinite(mean):
        return "–"
    return f"{mean:.{digits}f}" + (f" ± {half:.{digits}f}" if math.isfinite(half) else "")


def format_groups(rows: list[dict], keys: list[str]) -> str:
    """A Markdown table: the group's keys, runs complete/total, each metric as mean ± CI."""
    heads = [*keys, "runs", "answer rate %", "av. wait s", "shared orders", "shared km", "empty km"]
    lines = ["| " + " | ".join(heads) + " |", "|" + " --- |" * len(heads)]
    for r in rows:
        cells = [str(r[k]) for k in keys] + [f"{r['complete']}/{r['runs']}"]
        cells += [_fmt(r[m], r[f"{m}_ci95"], 0 if m == "shared_orders" else 1) for m in METRICS]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _write_csv(path: Path, rows: list[dict]) -> None:
    if not rows:
        return
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        for r in rows:
            w.writerow({k: "" if isinstance(v, float) and not math.isfinite(v) else v
                        for k, v in r.items()})


def fleet_report(result: StudyResult) -> tuple[list[dict], str] | None:
    """Answer rate vs fleet (fleet.png) and where each swept policy meets each fixed-fleet one."""
    recs = _complete(result)
    if "fleet.size" not in result.study.varied() or not recs:
        return None
    curves: dict[str, list[tuple[int, float, float, int]]] = {}
    for pol in sorted({r["values"].get("policy", "") for r in recs}):
        fleets = sorted({r["values"]["fleet.size"] for r in recs
                         if r["values"].get("policy", "") == pol})
        curves[pol] = []
        for f in fleets:
            ci = mean_ci([r["answer_rate_pct"] for r in recs
                          if r["values"].get("policy", "") == pol
                          and r["values"]["fleet.size"] == f])
            curves[pol].append((f, ci.mean, ci.half_width, ci.n))
    swept = {p: c for p, c in curves.items() if len(c) > 1}
    fixed = {p: c[0] for p, c in curves.items() if len(c) == 1}
    matches, lines = [], []
    for sp, curve in swept.items():
        xs, ys = [c[0] for c in curve], [c[1] for c in curve]
        for rp, (f_ref, m_ref, h_ref, _) in fixed.items():
            f_star = crossing(xs, ys, m_ref)
            half = h_ref if math.isfinite(h_ref) else 0.0
            lo, hi = crossing(xs, ys, m_ref - half), crossing(xs, ys, m_ref + half)
            row = {"policy": sp, "matches": rp, "reference_fleet": f_ref,
                   "reference_answer_rate_pct": m_ref, "reference_ci95": h_ref,
                   "fleet": f_star, "fleet_low": lo, "fleet_high": hi,
                   "increase_pct": 100.0 * (f_star / f_ref - 1) if f_star is not None else None}
            matches.append(row)
            row["at_or_below_smallest"] = f_star is not None and ys[0] >= m_ref
            if f_star is None:
                lines.append(f"{sp} does not reach {rp}'s answer rate ({_fmt(m_ref, h_ref)} %) "
                             f"within fleets {xs[0]}–{xs[-1]}")
            elif row["at_or_below_smallest"]:
                lines.append(f"{sp} is at or above {rp}'s answer rate ({_fmt(m_ref, h_ref)} %) "
                             f"already at its smallest fleet, {xs[0]} taxis (≤ "
                             f"{row['increase_pct']:+.0f} % over {f_ref}): sweep smaller fleets "
                             f"to find the match; paper: +{PAPER_FLEET_INCREASE_PCT:.0f} %")
            else:
                rng = "" if lo is None or hi is None else f", CI of {rp} → {lo:.0f}–{hi:.0f}"
                lines.append(f"{sp} reaches {rp}'s answer rate ({_fmt(m_ref, h_ref)} %) at ≈ "
                             f"{f_star:.0f} taxis ({row['increase_pct']:+.0f} % over {f_ref}{rng}; "
                             f"paper: +{PAPER_FLEET_INCREASE_PCT:.0f} % for noshare vs proposed)")
    _fleet_figure(result.out / "fleet.png", swept, fixed, result.study.name)
    (result.out / "fleet_match.json").write_text(json.dumps(jsonable(
        {"curves": {p: [dict(zip(("fleet", "answer_rate_pct", "ci95", "runs"), c, strict=True))
                        for c in curve] for p, curve in curves.items()},
         "matches": matches}), indent=2))
    return matches, "\n".join(lines)


def _fleet_figure(path: Path, swept: dict, fixed: dict, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.2), dpi=120)
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for k, (pol, curve) in enumerate(swept.items()):
        xs, ys = [c[0] for c in curve], [c[1] for c in curve]
        err = [c[2] if math.isfinite(c[2]) else 0.0 for c in curve]
        ax.errorbar(xs, ys, yerr=err, marker="o", capsize=3, color=colours[k % len(colours)],
                    label=f"{pol} (95 % CI over seeds)")
    for k, (pol, (f, m, h, n)) in enumerate(fixed.items(), start=len(swept)):
        c = colours[k % len(colours)]
        ax.axhline(m, color=c, ls="--", lw=1, label=f"{pol}, fleet {f} (n = {n})")
        if math.isfinite(h):
            ax.axhspan(m - h, m + h, color=c, alpha=0.15)
    ax.set_xlabel("fleet size (taxis)")
    ax.set_ylabel("answer rate (%)")
    ax.set_title(f"{title}: answer rate vs fleet size")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def tune_report(result: StudyResult, metric: str = "answer_rate_pct") -> str:
    """The ζ × η grid: tune.csv, tune_best.json, tune_heatmap.png; returns the printed lines."""
    zetas = sorted({r["values"]["planner.zeta"] for r in result.records.values()})
    etas = sorted({r["values"]["planner.eta"] for r in result.records.values()})
    summaries = {r["run_id"]: r for r in result.records.values()}
    values: dict[str, float | None] = {}
    for rid, r in summaries.items():  # any numeric summary.json field, not only the five metrics
        v = r.get(metric)
        if v is None and r["status"] == RunStatus.COMPLETE:
            v = _summary_field(Path(r["run_dir"]), metric)
        values[rid] = v
    rows = []
    for z in zetas:
        for e in etas:
            recs = [r for r in summaries.values() if r["values"]["planner.zeta"] == z
                    and r["values"]["planner.eta"] == e]
            done = [r for r in recs if r["status"] == RunStatus.COMPLETE]
            ci = mean_ci([values[r["run_id"]] for r in done])
            vals = [x for x in (values[r["run_id"]] for r in done) if x is not None]
            rows.append({"zeta": z, "eta": e, "runs": len(recs), "complete": ci.n,
                         metric: ci.mean, "ci95": ci.half_width, "std": ci.sd,
                         "min": min(vals) if vals else math.nan,
                         "max": max(vals) if vals else math.nan})
    _paired_with_default(rows, summaries, values, metric)
    _write_csv(result.out / "tune.csv", rows)
    ranked = sorted((r for r in rows if math.isfinite(r[metric])), key=lambda r: -r[metric])
    best = ranked[0] if ranked else None
    paper = next((r for r in rows if r["zeta"] == 1.0 and r["eta"] == 0.001), None)
    doc = {"metric": metric, "best": best, "runner_up": ranked[1] if len(ranked) > 1 else None,
           "best_separated": (best is not None and len(ranked) > 1 and math.isfinite(best["ci95"])
                              and best[metric] - best["ci95"] > ranked[1][metric]),
           "paper_default": paper, "grid": rows}
    (result.out / "tune_best.json").write_text(
        json.dumps(doc, indent=2))
    _heatmap(result.out / "tune_heatmap.png", rows, zetas, etas, metric, best)
    if best is None:
        return "tune: no complete run, no best value"
    lines = [f"tune: best {metric} {_fmt(best[metric], best['ci95'])} at zeta = {best['zeta']:g}, "
             f"eta = {best['eta']:g} ({best['complete']} seeds)"]
    if len(ranked) > 1:
        r2 = ranked[1]
        lines.append(f"      runner-up {_fmt(r2[metric], r2['ci95'])} at zeta = {r2['zeta']:g}, "
                     f"eta = {r2['eta']:g}; "
                     + ("the best is ahead beyond its CI" if doc["best_separated"]
                        else "not separated at 95 % (add seeds to tell them apart)"))
    if paper is not None:
        lines.append(f"      paper's zeta = 1, eta = 0.001: {_fmt(paper[metric], paper['ci95'])}")
        d, h = best["minus_paper_default"], best["minus_paper_default_ci95"]
        if best is not paper and math.isfinite(d):
            verdict = (" (one seed in common: no interval)" if not math.isfinite(h)
                       else " (beyond its CI)" if abs(d) > h
                       else " (within its CI: no better than the paper's values)")
            lines.append(f"      best minus the paper's values, paired by seed: {_fmt(d, h, 2)}"
                         + verdict)
    return "\n".join(lines)


def _paired_with_default(rows: list[dict], summaries: dict, values: dict, metric: str) -> None:
    """Add each grid point's ``metric`` minus the paper's ζ = 1, η = 0.001, paired by seed
    (a seed fixes the requests, so the pairing removes the demand's variation)."""
    def by_seed(z, e) -> dict:
        return {r["values"].get("seed", 0): values[r["run_id"]] for r in summaries.values()
                if r["status"] == RunStatus.COMPLETE and r["values"]["planner.zeta"] == z
                and r["values"]["planner.eta"] == e and values[r["run_id"]] is not None}

    ref = by_seed(1.0, 0.001)
    for row in rows:
        mine = by_seed(row["zeta"], row["eta"])
        ci = mean_ci([mine[k] - ref[k] for k in mine.keys() & ref.keys()])
        row["minus_paper_default"], row["minus_paper_default_ci95"] = ci.mean, ci.half_width


def _summary_field(run_dir: Path, name: str):
    try:
        v = json.loads((run_dir / "summary.json").read_text()).get(name)
    except (OSError, ValueError):
        return None
    return float(v) if isinstance(v, int | float) and not isinstance(v, bool) else None


def _heatmap(path: Path, rows: list[dict], zetas, etas, metric: str, best) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    grid = np.full((len(zetas), len(etas)), np.nan)
    half = np.full_like(grid, np.nan)
    for r in rows:
        i, j = zetas.index(r["zeta"]), etas.index(r["eta"])
        grid[i, j], half[i, j] = r[metric], r["ci95"]
    fig, ax = plt.subplots(figsize=(1.3 * len(etas) + 2.5, 0.9 * len(zetas) + 1.8), dpi=120)
    im = ax.imshow(np.ma.masked_invalid(grid), origin="lower", cmap="viridis", aspect="auto")
    ax.set_xticks(range(len(etas)), [f"{e:g}" for e in etas])
    ax.set_yticks(range(len(zetas)), [f"{z:g}" for z in zetas])
    ax.set_xlabel("η (planner.eta)")
    ax.set_ylabel("ζ (planner.zeta)")
    finite = grid[np.isfinite(grid)]
    mid = float(np.mean([finite.min(), finite.max()])) if finite.size else 0.0
    for i in range(len(zetas)):
        for j in range(len(etas)):
            if np.isfinite(grid[i, j]):
                ax.text(j, i, _fmt(grid[i, j], half[i, j]).replace(" ± ", "\n±"), ha="center",
                        va="center", fontsize=8, color="black" if grid[i, j] > mid else "white")
    if best is not None:
        i, j = zetas.index(best["zeta"]), etas.index(best["eta"])
        ax.add_patch(Rectangle((j - 0.5, i - 0.5), 1, 1, fill=False, ec="red", lw=2))
    fig.colorbar(im, ax=ax, label=f"{metric} (mean over seeds)")
    ax.set_title("proposed: grid search over ζ × η (red: best)")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def report(result: StudyResult, tune: bool = False) -> str:
    """Write groups.csv (and the fleet / tuning outputs); return the text to print."""
    c = result.counts()
    n = len(result.records)
    head = (f"study {result.study.name}: {c.get('complete', 0)}/{n} runs complete"
            + "".join(f", {k} {v}" for k, v in sorted(c.items()) if k != RunStatus.COMPLETE)
            + f"; {result.executed} executed in {result.wall_s:.0f} s; outputs in {result.out}")
    keys = group_keys(result)
    rows = groups(result)
    _write_csv(result.out / "groups.csv", rows)
    parts = [head, "", format_groups(rows, keys), "",
             "mean ± 95 % CI half-width over seeds (Student's t); groups.csv, study.csv"]
    bad = [r for r in result.records.values() if r["status"] != RunStatus.COMPLETE]
    for r in bad[:10]:
        parts.append(f"  {_state(r):<12} {r['run_id']}  {r['overrides']}  {r['error']}")
    if len(bad) > 10:
        parts.append(f"  … and {len(bad) - 10} more not complete (study.csv)")
    if any(_state(r) == RunStatus.OUTDATED for r in bad):
        parts.append("  outdated: complete, but simulated by an older model version "
                     "(cosim.MODEL_VERSION); running the study redoes them")
    fleet = fleet_report(result)
    if fleet is not None:
        parts += ["", fleet[1], f"figure: {result.out / 'fleet.png'}"]
    if tune:
        metric = (result.study.tune or {}).get("metric", "answer_rate_pct")
        parts += ["", tune_report(result, metric),
                  f"grid: {result.out / 'tune.csv'}, heat map: {result.out / 'tune_heatmap.png'}"]
    return "\n".join(parts)
