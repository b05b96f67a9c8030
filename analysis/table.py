"""The paper's Table I per policy and fleet size: mean and 95 % confidence interval over seeds.

Every number comes from a run's ``summary.json`` (the planner times from ``timing.json``).
The interval is Student's t: mean ± t(0.975, n − 1) · s / √n with s the sample standard
deviation over the n seeds; with one seed there is no interval (n = 1 is shown). Runs are
grouped by policy, fleet size and every other scenario field except the seed, so runs of
different scenarios are never averaged together; a group's *variant* names the fields in
which it differs from the other groups.
"""

from __future__ import annotations

import io
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from itertools import pairwise

import numpy as np
from scipy import stats

from analysis.runs import (
    Run,
    RunError,
    check_inputs,
    flat_scenario,
    is_recording_field,
    later_fields,
)
from cosim.schema import RunStatus, baseline_label

#: Table I of the paper (one run each; copied from SPEC.md): answer rate %, average waiting
#: time s, shared orders, total shared distance km, total empty distance km.
PAPER_TABLE: dict[str, tuple[float, float, float, float | None, float]] = {
    "proposed": (81.4, 151.3, 656, 865.6, 1772.8),
    "shortest": (80.0, 153.8, 614, 771.9, 1845.1),
    "noshare": (72.2, 162.3, 0, None, 1917.0),
    "noshare +20%": (80.4, 148.8, 0, None, 3026.3),
}
PAPER_SETUP = ("paper: one run per policy, 3 h from 05:00, 400/800/400 requests per hour, "
               "fleet 100 (noshare +20 %: 120), α = 1.2, T_w = 5 min, T_m = 1 min")
PAPER_DURATION_S = 10800.0
PAPER_FLEET = 100


@dataclass(frozen=True)
class Metric:
    """One column: key in summary.json / timing.json, heading, number format."""

    key: str
    heading: str
    fmt: str
    source: str = "summary"
    paper: bool = False


METRICS: tuple[Metric, ...] = (
    Metric("answer_rate_pct", "answer rate %", ".1f", paper=True),
    Metric("avg_wait_s", "avg wait s", ".1f", paper=True),
    Metric("shared_orders", "shared orders", ".0f", paper=True),
    Metric("shared_km", "shared km", ".1f", paper=True),
    Metric("empty_km", "empty km", ".1f", paper=True),
    # beside the paper's answer rate (riders delivered by the end of the demand window): those
    # delivered by the end of the run's wind-down (demand.wind_down_s; the same without one)
    # and the riders still aboard when the window closed
    Metric("served_pct", "served %", ".1f"),
    Metric("riding_at_end", "aboard at end", ".0f"),
    Metric("cancelled", "cancelled", ".0f"),
    Metric("mean_detour_ratio_shared", "detour ratio (shared)", ".3f"),
    Metric("vehicle_km_per_served", "veh-km / served", ".2f"),
    Metric("plan_ms_p50", "plan p50 ms", ".1f", source="timing"),
    Metric("plan_ms_p95", "plan p95 ms", ".1f", source="timing"),
    Metric("plan_cpu_ms_p50", "plan CPU p50 ms", ".1f", source="timing"),
    Metric("plan_cpu_ms_p95", "plan CPU p95 ms", ".1f", source="timing"),
)
PAPER_METRICS = tuple(m for m in METRICS if m.paper)
DIFFERENCE_METRICS = tuple(m for m in METRICS if m.key in (
    "answer_rate_pct", "served_pct", "avg_wait_s", "empty_km", "vehicle_km_per_served"))
EXTRA_METRICS = tuple(m for m in METRICS if not m.paper)
POLICY_ORDER = {"proposed": 0, "proposed-aware": 0.5, "shortest": 1, "noshare": 2}


@dataclass(frozen=True)
class MeanCI:
    """Mean of n values and the half-width of its 95 % Student-t interval (nan when n < 2)."""

    n: int
    mean: float
    half_width: float
    sd: float

    @property
    def low(self) -> float:
        return self.mean - self.half_width

    @property
    def high(self) -> float:
        return self.mean + self.half_width

    def format(self, fmt: str) -> str:
        if self.n == 0:
            return "–"
        if self.n == 1 or not math.isfinite(self.half_width):
            return f"{self.mean:{fmt}}"
        return f"{self.mean:{fmt}} ± {self.half_width:{fmt}}"


def mean_ci(values: Sequence[float | None], level: float = 0.95) -> MeanCI:
    """Mean and Student-t confidence interval of the finite ``values`` (None: skipped)."""
    x = np.asarray([v for v in values if v is not None], dtype=float)
    x = x[np.isfinite(x)]
    n = len(x)
    if n == 0:
        return MeanCI(0, math.nan, math.nan, math.nan)
    if n == 1:
        return MeanCI(1, float(x[0]), math.nan, math.nan)
    sd = float(np.std(x, ddof=1))
    t = float(stats.t.ppf(0.5 + level / 2, n - 1))
    return MeanCI(n, float(x.mean()), t * sd / math.sqrt(n), sd)


def crossing(xs: Sequence[float], ys: Sequence[float], target: float) -> float | None:
    """The first x at which the piecewise-linear curve (xs, ys) reaches ``target`` going up;
    xs[0] if it starts there already, None if it never does."""
    if not len(xs) or not math.isfinite(target):
        return None
    if ys[0] >= target:
        return float(xs[0])
    for (x0, y0), (x1, y1) in pairwise(zip(xs, ys, strict=True)):
        if y0 < target <= y1:
            return float(x0 + (target - y0) * (x1 - x0) / (y1 - y0))
    return None


def metric_value(run: Run, metric: Metric) -> float:
    """A run's value of ``metric`` (nan when absent or null)."""
    src = run.timing if metric.source == "timing" else run.summary
    v = src.get(metric.key)
    if v is None:
        return math.nan
    if isinstance(v, int | float) and not isinstance(v, bool):
        return float(v)
    name = "timing.json" if metric.source == "timing" else "summary.json"
    raise RunError(f"{run.path / name}: field {metric.key} = {v!r}: expected a number or null")


@dataclass(frozen=True)
class TableRow:
    """One policy × fleet size × scenario variant, over its seeds."""

    label: str  # "proposed", ..., "noshare +20%"
    policy: str
    fleet: int
    variant: str  # "" when all groups share the other scenario fields
    seeds: tuple[int, ...]
    run_ids: tuple[str, ...]
    values: dict[str, MeanCI]
    paper: tuple[float | None, ...] | None
    includes_interrupted: bool = False
    includes_check_failed: bool = False
    by_seed: dict[str, dict[int, float]] = field(default_factory=dict)  # metric → seed → value
    #: the variant's fields and values, only those the policy reads (for pairing)
    variant_fields: dict[str, str] = field(default_factory=dict)

    @property
    def name(self) -> str:
        return self.label + (f" [{self.variant}]" if self.variant else "")

    @property
    def marks(self) -> str:
        return ("*" if self.includes_interrupted else "") + ("!" if self.includes_check_failed else "")


def _paper_label(policy: str, fleet: int, base_fleet: int | None) -> str:
    if policy == "noshare" and base_fleet and fleet > base_fleet \
            and fleet == math.ceil(base_fleet * 1.2):
        return "noshare +20%"
    return policy


#: ``[planner]`` fields only ``proposed-aware`` reads (cosim.scenario.AWARE_FIELDS)
AWARE_FIELDS = ("planner.detour_price_per_km", "planner.aware_attraction",
                "planner.replan_interval_s")


def read_fields(run: Run, ignore: Sequence[str] = ()) -> dict:
    """The run's flattened scenario without ``ignore`` and the fields its policy never reads
    (as its run id leaves them out): ``planner.*`` for ``shortest`` and ``noshare``,
    :data:`AWARE_FIELDS` for ``proposed``, ``matching.detour_rule`` for ``noshare``."""
    flat = flat_scenario(run)
    unread = set(ignore)
    if run.policy in ("shortest", "noshare"):
        unread |= {k for k in flat if k.startswith("planner.")}
    elif run.policy == "proposed":
        unread |= set(AWARE_FIELDS)
    if run.policy == "noshare":
        unread.add("matching.detour_rule")
    return {k: v for k, v in flat.items() if k not in unread and not is_recording_field(k)}


def build_table(runs: Sequence[Run], by_variant: bool = True) -> list[TableRow]:
    """Group ``runs`` by policy, fleet size and scenario variant; mean and CI over seeds.

    A variant is told apart only by fields its policy reads, so ``shortest`` runs group
    together whatever their ``planner.*`` says, and pair with every planner variant; fields
    some runs lack (added to the code after them) and recording-only fields never split a
    group. ``by_variant=False`` groups by policy and fleet alone (an ablation rung).
    Runs that read one input file by the same path but with other contents are refused
    (:class:`RunError` naming them: :func:`analysis.runs.input_conflicts`); the paper's
    numbers stand beside a row only for the paper's scenario (:func:`paper_scenario`)."""
    import json

    check_inputs(runs)
    ignore = ("policy", "fleet.size", "seed", *later_fields(runs))
    read = {id(r): read_fields(r, ignore) for r in runs}
    groups: dict[tuple[str, int, str], list[Run]] = {}
    for r in runs:
        key = json.dumps(read[id(r)], sort_keys=True, default=str) if by_variant else ""
        groups.setdefault((r.policy, r.fleet, key), []).append(r)
    names = sorted(set().union(*read.values())) if runs and by_variant else []
    variant_names = [n for n in names if len({json.dumps(f[n], default=str)
                                               for f in read.values() if n in f}) > 1]
    rows = []
    for (policy, fleet, _), members in groups.items():
        mine = read[id(members[0])]
        same_variant = [r for r in runs if all(read[id(r)].get(n, mine[n]) == mine[n]
                                               for n in variant_names if n in mine)]
        pooled = [r.fleet for r in same_variant if r.policy != "noshare"]
        base = min(pooled) if pooled else min(r.fleet for r in same_variant)
        fields = {n: _short(mine[n]) for n in variant_names if n in mine}
        variant = ", ".join(f"{n}={v}" for n, v in fields.items())
        label = _paper_label(policy, fleet, base)
        rows.append(TableRow(
            label=label, policy=policy, fleet=fleet, variant=variant,
            seeds=tuple(sorted(r.seed for r in members)),
            run_ids=tuple(sorted(r.run_id for r in members)),
            values={m.key: mean_ci([metric_value(r, m) for r in members]) for m in METRICS},
            # the paper ran each policy at fleet 100, and noshare also at +20 %; no other fleet
            paper=PAPER_TABLE.get(label) if (fleet == base or label != policy)
            and all(paper_scenario(r) for r in members) else None,
            includes_interrupted=any(r.status == RunStatus.INTERRUPTED for r in members),
            includes_check_failed=any(r.status == RunStatus.CHECK_FAILED for r in members),
            by_seed={m.key: _by_seed(members, m) for m in DIFFERENCE_METRICS},
            variant_fields=fields))
    rows.sort(key=lambda t: (t.variant, POLICY_ORDER.get(t.policy, 9), t.fleet))
    return rows


def _by_seed(members: Sequence[Run], m: Metric) -> dict[int, float]:
    per: dict[int, list[float]] = {}
    for r in members:
        per.setdefault(r.seed, []).append(metric_value(r, m))
    return {seed: float(np.mean(v)) for seed, v in per.items()}


@dataclass(frozen=True)
class PairedDifference:
    """``row`` minus ``reference`` seed by seed, over the seeds both have."""

    row: TableRow
    reference: TableRow
    seeds: tuple[int, ...]
    values: dict[str, MeanCI]


def paired_differences(rows: Sequence[TableRow], reference: str = "proposed") -> list[PairedDifference]:
    """Every row against the ``reference`` policy's row of the same variant, paired by seed.

    A seed fixes the requests (times, origins, destinations, willingness to share) whatever the
    policy, so the per-seed difference removes the demand's variation from the comparison and
    its interval is much narrower than the two rows' intervals side by side. Rows with fewer
    than two seeds in common with the reference are left out. Where the reference was run at
    several fleet sizes, a row pairs with the reference of its own fleet (a fleet sweep of
    every policy); else with the reference's one fleet (noshare's extra fleets against
    proposed's).
    """
    out = []
    refs = [ref for ref in rows if ref.policy == reference]
    for ref in refs:
        for r in rows:
            if r is ref or not _same_variant(r, ref):
                continue
            own_fleet = any(x.fleet == r.fleet and _same_variant(r, x) for x in refs)
            if own_fleet and ref.fleet != r.fleet:
                continue
            common = tuple(sorted(set(r.seeds) & set(ref.seeds)))
            if len(common) < 2:
                continue
            values = {m.key: mean_ci([r.by_seed[m.key][s] - ref.by_seed[m.key][s] for s in common])
                      for m in DIFFERENCE_METRICS}
            out.append(PairedDifference(r, ref, common, values))
    return out


def _same_variant(a: TableRow, b: TableRow) -> bool:
    """Whether two rows' scenarios agree on every variant field both policies read."""
    fa, fb = a.variant_fields, b.variant_fields
    return all(fa[n] == fb[n] for n in fa.keys() & fb.keys())


def _short(v) -> str:
    if isinstance(v, tuple):
        return "/".join(f"{x:g}" if isinstance(x, float) else str(x) for x in v)
    if isinstance(v, float):
        return f"{v:g}"
    return str(v)


#: scenario fields that make a run another scenario than the paper's (its network or its
#: requests are not the paper's): set, the paper's numbers are not shown beside the run's
NOT_PAPER_FIELDS = ("net", "demand.trips_csv", "demand.persons_file",
                    "demand.synthetic_uniform", "sumo.route_files", "sumo.additional_files")


def paper_scenario(run: Run) -> bool:
    """Whether the run simulates the paper's scenario: the Shenzhen network and the Shenzhen
    demand model (its schedule, duration and fleet may differ: the notes say so)."""
    from analysis.runs import flatten

    flat = flatten(run.scenario)
    return not any(flat.get(name) for name in NOT_PAPER_FIELDS)


#: riders aboard at the end of a run, from summary.json's status_counts
ABOARD_AT_END = "riding_at_end"
#: a run is flagged when more of its requests than this were still aboard at its end (the
#: default 3 h scenario, whose demand falls off in its last hour, ends with about 4 %)
ABOARD_FLAG_SHARE = 0.05


def aboard_share(run: Run) -> float:
    """The share of the run's requests still riding when it ended (0 when it has none)."""
    n = int((run.summary.get("status_counts") or {}).get(ABOARD_AT_END, 0) or 0)
    requests = int(run.summary.get("requests") or 0)
    return n / requests if requests else 0.0


def run_flags(runs: Sequence[Run]) -> list[str]:
    """Flags beside a table: runs shorter than the paper's 3 h, runs that ended with more than
    :data:`ABOARD_FLAG_SHARE` of their requests still aboard (rides neither answered nor
    cancelled: the answer rate is low by them); one line each kind."""
    out = []
    short = [r for r in runs if r.duration_s < PAPER_DURATION_S]
    if short:
        hours = sorted({r.duration_s / 3600 for r in short})
        out.append(f"SHORT RUN: {len(short)} of {len(runs)} run(s) simulate "
                   + ", ".join(f"{h:.3g} h" for h in hours) + " (the paper: 3 h): the demand "
                   "peak is not reached and rides still under way are not answered, so answer "
                   "rates and totals are not comparable with the paper's")
    aboard = [(r, aboard_share(r)) for r in runs]
    aboard = [(r, x) for r, x in aboard if x > ABOARD_FLAG_SHARE]
    if aboard:
        worst = max(aboard, key=lambda x: x[1])
        out.append(f"RIDERS ABOARD AT THE END: in {len(aboard)} of {len(runs)} run(s) more than "
                   f"{ABOARD_FLAG_SHARE:.0%} of the requests were still riding when the run "
                   f"ended (most: {worst[1]:.0%} in {worst[0].run_id}); they count as not "
                   "answered, so the answer rate is low by them")
    return out


def comparability_notes(runs: Sequence[Run]) -> list[str]:
    """Where the runs' setup differs from the paper's (so the numbers are not comparable),
    and the flags of :func:`run_flags`."""
    paper = [r for r in runs if paper_scenario(r)]
    notes = [PAPER_SETUP] if paper else []
    if len(paper) < len(runs):
        notes.append(f"{len(runs) - len(paper)} run(s) simulate another scenario than the "
                     "paper's (their own network, requests or SUMO files): the paper's numbers "
                     "are not shown beside them")
    notes += run_flags(runs)
    labels = {r.policy: baseline_label(r.scenario) for r in runs}
    notes += [f"{policy}: {label}" for policy, label in sorted(labels.items()) if label]
    durations = sorted({r.duration_s for r in runs})
    if paper and any(d != PAPER_DURATION_S for d in durations):
        notes.append("these runs simulate " + ", ".join(f"{d / 3600:.3g} h" for d in durations)
                     + " (paper 3 h): totals (shared orders, km) scale with the duration")
    demands = sorted({r.requests_per_hour for r in paper})
    if any(d != (400.0, 800.0, 400.0) for d in demands):
        notes.append("demand " + "; ".join("/".join(f"{x:g}" for x in d) for d in demands)
                     + " requests per hour (paper 400/800/400)")
    if any(r.status == RunStatus.INTERRUPTED for r in runs):
        notes.append("* the row includes interrupted runs (partial durations)")
    for r in runs:
        if r.status == RunStatus.CHECK_FAILED:
            checks = "; ".join(f"{k}: {v}" for k, v in (r.summary.get("failed_checks") or {}).items())
            notes.append(f"! the row includes {r.run_id}, which failed an end-of-run check "
                         f"({checks or 'no detail'})")
    return notes


# -- formatting ----------------------------------------------------------------------------------
def _cell(v: MeanCI, m: Metric) -> str:
    return v.format(m.fmt)


def _paper_cell(x, m: Metric) -> str:
    return "–" if x is None else f"{x:{m.fmt}}"


def _n(row: TableRow) -> str:
    return str(len(row.seeds)) + row.marks


def _blocks(rows: Sequence[TableRow],
            reference: str = "proposed") -> list[tuple[str, list[str], list[list[str]]]]:
    """(title, headings, body rows) of the two blocks: the paper's metrics, the extra ones."""
    head1 = ["policy", "fleet", "n seeds", "source"] + [m.heading for m in PAPER_METRICS]
    body1 = []
    for r in rows:
        body1.append([r.name, str(r.fleet), _n(r), "ours"]
                     + [_cell(r.values[m.key], m) for m in PAPER_METRICS])
        if r.paper is not None:
            body1.append(["", "", "", "paper"]
                         + [_paper_cell(x, m) for x, m in zip(r.paper, PAPER_METRICS, strict=True)])
    head2 = ["policy", "fleet", "n seeds"] + [m.heading for m in EXTRA_METRICS]
    body2 = [[r.name, str(r.fleet), _n(r)] + [_cell(r.values[m.key], m) for m in EXTRA_METRICS]
             for r in rows]
    blocks = [("The paper's metrics (mean ± 95 % CI half-width over seeds; paper: one run)",
               head1, body1),
              ("More metrics (mean ± 95 % CI half-width over seeds)", head2, body2)]
    diffs = paired_differences(rows, reference)
    if diffs:
        head3 = ["policy", "fleet", "n seeds", "minus"] + [f"Δ {m.heading}" for m in DIFFERENCE_METRICS]
        body3 = [[d.row.name, str(d.row.fleet), str(len(d.seeds)),
                  f"{d.reference.name} (fleet {d.reference.fleet})"]
                 + [_signed(d.values[m.key], m) for m in DIFFERENCE_METRICS] for d in diffs]
        blocks.append(("Paired by seed (same requests): difference from the reference, "
                       "mean ± 95 % CI half-width", head3, body3))
    return blocks


def _signed(v: MeanCI, m: Metric) -> str:
    s = v.format(m.fmt)
    return s if s == "–" or s.startswith("-") else "+" + s


def format_text(rows: Sequence[TableRow], notes: Sequence[str] = (),
                reference: str = "proposed") -> str:
    """Fixed-width text, one block for the paper's metrics and one for the others."""
    out = []
    for title, head, body in _blocks(rows, reference):
        widths = [max(len(h), *(len(b[i]) for b in body)) if body else len(h)
                  for i, h in enumerate(head)]
        line = "  ".join(h.ljust(w) if i == 0 else h.rjust(w)
                         for i, (h, w) in enumerate(zip(head, widths, strict=True)))
        out += [title, line, "-" * len(line)]
        for b in body:
            out.append("  ".join(c.ljust(w) if i == 0 else c.rjust(w)
                                 for i, (c, w) in enumerate(zip(b, widths, strict=True))))
        out.append("")
    out += [f"note: {n}" for n in notes]
    return "\n".join(out).rstrip() + "\n"


def format_markdown(rows: Sequence[TableRow], notes: Sequence[str] = (),
                    reference: str = "proposed") -> str:
    """GitHub-flavoured Markdown tables."""
    out = []
    for title, head, body in _blocks(rows, reference):
        out += [f"**{title}**", "", "| " + " | ".join(head) + " |",
                "| " + " | ".join("---" if i == 0 else "---:" for i in range(len(head))) + " |"]
        out += ["| " + " | ".join(b) + " |" for b in body]
        out.append("")
    out += [f"- {n}" for n in notes]
    return "\n".join(out).rstrip() + "\n"


def format_csv(rows: Sequence[TableRow]) -> str:
    """One line per row: for each metric its mean, 95 % CI bounds, n, and the paper's value."""
    import csv

    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    head = ["policy", "label", "fleet", "variant", "n_seeds", "seeds", "includes_interrupted",
            "includes_check_failed"]
    for m in METRICS:
        head += [f"{m.key}_mean", f"{m.key}_ci95_low", f"{m.key}_ci95_high", f"{m.key}_n"]
    head += [f"paper_{m.key}" for m in PAPER_METRICS]
    w.writerow(head)
    for r in rows:
        line = [r.policy, r.label, r.fleet, r.variant, len(r.seeds), " ".join(map(str, r.seeds)),
                r.includes_interrupted, r.includes_check_failed]
        for m in METRICS:
            v = r.values[m.key]
            line += [_num(v.mean), _num(v.low), _num(v.high), v.n]
        line += ["" if x is None else x for x in (r.paper or (None,) * len(PAPER_METRICS))]
        w.writerow(line)
    return buf.getvalue()


def _num(x: float) -> str:
    return "" if not math.isfinite(x) else f"{x:.6g}"


def format_html(rows: Sequence[TableRow], notes: Sequence[str] = ()) -> str:
    """HTML tables (for the report)."""
    from html import escape

    out = []
    for title, head, body in _blocks(rows):
        out.append(f"<h3>{escape(title)}</h3>\n<table>\n<thead><tr>"
                   + "".join(f"<th>{escape(h)}</th>" for h in head) + "</tr></thead>\n<tbody>")
        for b in body:
            cls = ' class="paper"' if len(b) > 3 and b[3] == "paper" else ""
            out.append(f"<tr{cls}>" + "".join(f"<td>{escape(c)}</td>" for c in b) + "</tr>")
        out.append("</tbody>\n</table>")
    if notes:
        out.append("<ul class=\"notes\">" + "".join(f"<li>{escape(n)}</li>" for n in notes)
                   + "</ul>")
    return "\n".join(out)


def format_table(rows: Sequence[TableRow], fmt: str = "text", notes: Sequence[str] = (),
                 reference: str = "proposed") -> str:
    """The table in ``fmt``; the paired block takes each row minus the ``reference`` policy."""
    if fmt == "text":
        return format_text(rows, notes, reference)
    if fmt == "markdown":
        return format_markdown(rows, notes, reference)
    if fmt == "csv":
        return format_csv(rows)
    if fmt == "html":
        return format_html(rows, notes)
    raise ValueError(f"table format {fmt!r}: expected text, markdown, csv or html")
