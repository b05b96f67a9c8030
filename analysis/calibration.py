"""Is the match model calibrated? ``python -m analysis calibration RUNS``.

Every plan of ``proposed`` and ``proposed-aware`` (``plans.csv``) predicts J, the probability
that its taxi picks up a second rider before the planned rider's drop-off. What happened is in
``requests.csv``: the planned rider's ``shared`` (a plan is made only while its taxi is
partially occupied and unpooled, and a second rider assigned to it is always picked up before
the first one is dropped, so ``shared`` is exactly "pooled before the drop-off"). Plans are
joined to their rider's row by ``request_id``; riders not completed are left out.

Per policy (and scenario variant), plans made at pick-up and re-plans (``kind``, from
``proposed-aware``) apart, in bins of predicted J: the plans, their mean J, the share pooled
with its 95 % Wilson interval; over all of them the mean J, the share pooled and the Brier
score (mean of (J − pooled)²).

The fitted match model (``--fit``): the logs hold one predicted J per plan and whether the
taxi was pooled, not the model's inputs (λ_Att, n(i), T̂ per junction), so ζ and η cannot be
told apart from them; what they identify is a correction of J on the hazard scale,
P(pooled) = 1 − exp(−a)·(1 − J)^c, i.e. the cumulative hazard H = −log(1 − J) becomes
a + c·H (c scales every edge's log(1 − P_ij), a is a hazard no route changes). Both keep
the planner's objective a sum of fixed edge weights, so the planner stays exact with them
(``planner.hazard_scale`` = c, ``planner.base_hazard`` = a). They are fitted by maximum
likelihood (Bernoulli outcomes, scipy's L-BFGS-B) on calibration runs, stored as a small JSON
file (``--save``) and applied to other runs' J with ``--model FILE``: the calibration table
then shows the paper's J and the fitted J side by side (Brier scores of both).
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import pandas as pd
from scipy.optimize import minimize

from analysis.runs import Run, RunError, flatten, scenario_key, varying_fields
from analysis.table import POLICY_ORDER

PLANNING = ("proposed", "proposed-aware")
#: settings only proposed-aware reads (cosim.scenario.AWARE_FIELDS; analysis never imports cosim)
AWARE_FIELDS = tuple(f"planner.{k}" for k in ("detour_price_per_km", "aware_attraction",
                                               "replan_interval_s"))
BIN_EDGES = (0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 0.95, 1.0)


@dataclass(frozen=True)
class CalibrationBin:
    low: float
    high: float
    plans: int
    mean_j: float
    pooled_share: float
    ci_low: float
    ci_high: float


@dataclass(frozen=True)
class CalibrationRow:
    label: str  # policy, variant and plan kind
    runs: int
    plans: int
    mean_j: float
    pooled_share: float
    brier: float
    bins: tuple[CalibrationBin, ...]


def wilson(k: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """95 % Wilson score interval of a share k / n (NaN when n = 0)."""
    if n == 0:
        return math.nan, math.nan
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(centre - half, 0.0), min(centre + half, 1.0)


def plan_outcomes(run: Run) -> pd.DataFrame:
    """The run's plans with a J: columns J, pooled (bool), kind ("pickup" or "replan"),
    backend, time_s and shortest_length_m."""
    plans = run.read_csv("plans.csv", "the calibration")
    req = run.read_csv("requests.csv", "the calibration")
    plans = plans[pd.to_numeric(plans["J"], errors="coerce").notna()].copy()
    plans["J"] = plans["J"].astype(float)
    kind = plans["kind"] if "kind" in plans else pd.Series("pickup", index=plans.index)
    plans["kind"] = np.where(kind.astype(str).str.startswith("replan"), "replan", "pickup")
    done = req[req.status == "completed"].set_index("request_id")["shared"].astype(bool)
    plans = plans[plans.request_id.isin(done.index)]
    plans["pooled"] = done.loc[plans.request_id].to_numpy()
    for column in ("time_s", "shortest_length_m"):
        plans[column] = pd.to_numeric(plans[column], errors="coerce") if column in plans \
            else np.nan
    if "backend" not in plans:
        plans["backend"] = ""
    return plans[["J", "pooled", "kind", "backend", "time_s", "shortest_length_m"]]


def calibration_table(runs: Sequence[Run], model: MatchFit | None = None
                      ) -> list[CalibrationRow]:
    """One row per policy × scenario variant × plan kind, over all the group's runs; with a
    fitted ``model`` each row is followed by the same plans' fitted J (:meth:`MatchFit.apply`)
    for runs planned with the paper's model (their own J is already fitted otherwise)."""
    mine = [r for r in runs if r.policy in PLANNING]

    def ignored(r: Run) -> tuple[str, ...]:  # proposed does not read the aware settings
        return ("policy", "seed", *(() if r.policy == "proposed-aware" else AWARE_FIELDS))

    names = varying_fields(mine, ignore=("policy", "seed"))
    groups: dict[tuple, list[Run]] = {}
    for r in mine:
        groups.setdefault((r.policy, scenario_key(r, ignored(r))), []).append(r)
    rows = []
    for (policy, _), members in sorted(groups.items(),
                                       key=lambda kv: (POLICY_ORDER.get(kv[0][0], 9), kv[0][1])):
        flat = flatten(members[0].scenario)
        variant = ", ".join(f"{n}={flat.get(n)}" for n in names
                            if n not in ignored(members[0]))
        data = pd.concat([plan_outcomes(r) for r in members], ignore_index=True)
        label = " ".join(x for x in (policy, f"[{variant}]" if variant else "") if x)
        fitted = model is not None and not uses_fitted_model(members[0])
        for kind in ("pickup", "replan"):
            d = data[data.kind == kind]
            if not len(d):
                continue
            j, pooled = d.J.to_numpy(float), d.pooled.to_numpy(bool)
            rows.append(calibration_row(f"{label} ({kind} plans)", len(members), j, pooled))
            if fitted:
                assert model is not None
                rows.append(calibration_row(f"{label} ({kind} plans, fitted J: {model.label})",
                                            len(members), model.apply(j), pooled))
    return rows


def calibration_row(label: str, runs: int, j: np.ndarray, pooled: np.ndarray) -> CalibrationRow:
    """Summary and bins of predicted J against the outcomes (module docstring)."""
    bins = []
    for lo, hi in zip(BIN_EDGES, BIN_EDGES[1:], strict=False):
        inside = (j >= lo) & ((j < hi) if hi < 1.0 else (j <= hi))
        n, k = int(inside.sum()), int(pooled[inside].sum())
        if n:
            bins.append(CalibrationBin(lo, hi, n, float(j[inside].mean()), k / n,
                                       *wilson(k, n)))
    return CalibrationRow(label, runs, len(j), float(j.mean()), float(pooled.mean()),
                          brier(j, pooled), tuple(bins))


def brier(j: np.ndarray, pooled: np.ndarray) -> float:
    """Mean of (J − pooled)²."""
    return float(np.mean((np.asarray(j, float) - np.asarray(pooled, float)) ** 2))


# -- the fitted match model ----------------------------------------------------------------------
@dataclass(frozen=True)
class MatchFit:
    """P(pooled) = 1 − exp(−base_hazard)·(1 − J)^hazard_scale, fitted to ``plans`` plans of
    ``runs`` runs (module docstring); ``log_likelihood`` at the optimum."""

    hazard_scale: float
    base_hazard: float
    plans: int
    runs: int
    log_likelihood: float
    brier_paper: float
    brier_fitted: float
    source: str = ""

    @property
    def label(self) -> str:
        return f"c = {self.hazard_scale:.4g}, a = {self.base_hazard:.4g}"

    def apply(self, j: np.ndarray) -> np.ndarray:
        """The fitted J of the paper's J."""
        return -np.expm1(self.log_no_match(j))

    def log_no_match(self, j: np.ndarray) -> np.ndarray:
        """log(1 − fitted J) = −a + c·log(1 − J)."""
        return -self.base_hazard + self.hazard_scale * np.log1p(-np.minimum(j, _J_MAX))

    def overrides(self) -> list[str]:
        """The scenario overrides that plan with this model."""
        return [f"planner.hazard_scale={self.hazard_scale:.6g}",
                f"planner.base_hazard={self.base_hazard:.6g}"]

    def write(self, path: Path) -> None:
        path.write_text(json.dumps({**asdict(self), "overrides": self.overrides()}, indent=2)
                        + "\n")

    @classmethod
    def read(cls, path: Path) -> MatchFit:
        try:
            data = json.loads(Path(path).read_text())
            return cls(**{k: data[k] for k in cls.__dataclass_fields__ if k in data})
        except (OSError, ValueError, TypeError, KeyError) as exc:
            raise RunError(f"match model file {path}: not a fit written by --fit ({exc})") \
                from None


_J_MAX = 1.0 - 1e-12  # J = 1 would be an infinite hazard
#: the fewest plans ``--fit`` fits on, and the fewest of each outcome (pooled, not) among them:
#: below, c and a are at the mercy of a handful of outcomes (their standard errors exceed them)
MIN_FIT_PLANS, MIN_FIT_OUTCOME = 50, 5


def fit_match_model(j: np.ndarray, pooled: np.ndarray) -> tuple[float, float, float]:
    """(c, a, log-likelihood) maximising Σ log P(outcome) with P(pooled) = 1 − e^(−a − c·H),
    H = −log(1 − J); c in [1e-6, 1e3], a in [0, 100]."""
    hazard = -np.log1p(-np.minimum(np.asarray(j, float), _J_MAX))
    y = np.asarray(pooled, bool)
    if len(y) < 2 or y.all() or not y.any():
        raise RunError(f"--fit needs plans both pooled and not ({int(y.sum())} of {len(y)} "
                       "pooled)")

    def negative(theta: np.ndarray) -> tuple[float, np.ndarray]:
        c, a = math.exp(theta[0]), theta[1]
        lam = a + c * hazard                         # −log P(not pooled)
        log_p = np.log(-np.expm1(-np.maximum(lam, 1e-300)))  # log P(pooled)
        ll = np.where(y, log_p, -lam).sum()
        # d/dλ: pooled e^−λ / (1 − e^−λ), not pooled −1
        with np.errstate(over="ignore"):  # e^λ − 1 = ∞ for a huge hazard: the term is 0
            dl = np.where(y, 1.0 / np.expm1(np.maximum(lam, 1e-300)), -1.0)
        return -float(ll), -np.array([float((dl * c * hazard).sum()), float(dl.sum())])

    best = None
    for c0, a0 in ((1.0, 0.0), (0.1, 0.1), (0.01, 0.5)):
        res = minimize(negative, np.array([math.log(c0), a0]), jac=True, method="L-BFGS-B",
                       bounds=[(math.log(1e-6), math.log(1e3)), (0.0, 100.0)])
        if best is None or res.fun < best.fun:
            best = res
    assert best is not None
    return math.exp(best.x[0]), float(best.x[1]), -float(best.fun)


def uses_fitted_model(run: Run) -> bool:
    """Was the run planned with a fitted match model (its J is already corrected)?"""
    planner = run.scenario.get("planner", {})
    return planner.get("hazard_scale", 1.0) != 1.0 or planner.get("base_hazard", 0.0) != 0.0


def fit_runs(runs: Sequence[Run], kind: str = "all") -> MatchFit:
    """The fit over every plan of the planning runs (``kind``: pickup, replan or all)."""
    mine = [r for r in runs if r.policy in PLANNING]
    if not mine:
        raise RunError("--fit found no run of proposed or proposed-aware")
    fitted = [r.path.name for r in mine if uses_fitted_model(r)]
    if fitted:
        raise RunError(f"--fit needs runs planned with the paper's match model "
                       f"(planner.hazard_scale = 1, base_hazard = 0); {fitted[0]} is not")
    data = pd.concat([plan_outcomes(r) for r in mine], ignore_index=True)
    if kind != "all":
        data = data[data.kind == kind]
    j, pooled = data.J.to_numpy(float), data.pooled.to_numpy(bool)
    n_pooled = int(pooled.sum())
    if len(j) < MIN_FIT_PLANS or min(n_pooled, len(j) - n_pooled) < MIN_FIT_OUTCOME:
        raise RunError(f"--fit on {len(j)} {'' if kind == 'all' else kind + ' '}plans of "
                       f"{len(mine)} runs ({n_pooled} pooled): a fit needs at least "
                       f"{MIN_FIT_PLANS} plans, at least {MIN_FIT_OUTCOME} of them pooled and "
                       f"{MIN_FIT_OUTCOME} not (give longer runs or more seeds)")
    c, a, ll = fit_match_model(j, pooled)
    fit = MatchFit(c, a, len(j), len(mine), ll, brier(j, pooled), 0.0,
                   ", ".join(sorted(r.path.name for r in mine)))
    return MatchFit(**{**asdict(fit), "brier_fitted": brier(fit.apply(j), pooled)})


def format_fit(fit: MatchFit) -> str:
    return (f"fitted match model on {fit.plans} plans of {fit.runs} runs: P(pooled) = "
            f"1 − exp(−{fit.base_hazard:.4g})·(1 − J)^{fit.hazard_scale:.4g}; log-likelihood "
            f"{fit.log_likelihood:.1f}; Brier {fit.brier_paper:.4f} (paper's J) → "
            f"{fit.brier_fitted:.4f} (fitted)\n"
            f"plan with it: --set {' --set '.join(fit.overrides())}\n")


def format_calibration(rows: Sequence[CalibrationRow]) -> str:
    """Fixed-width text: per group a summary line and one line per bin of predicted J."""
    out = []
    for r in rows:
        out.append(f"{r.label}: {r.runs} runs, {r.plans} plans; mean predicted J {r.mean_j:.3f}, "
                   f"pooled {r.pooled_share:.3f}, Brier {r.brier:.3f}")
        out.append(f"  {'predicted J':>12}  {'plans':>6}  {'mean J':>7}  {'pooled':>7}  "
                   f"{'95 % CI':>15}")
        for b in r.bins:
            out.append(f"  {b.low:5.2f}–{b.high:4.2f}  {b.plans:6d}  {b.mean_j:7.3f}  "
                       f"{b.pooled_share:7.3f}  [{b.ci_low:.3f}, {b.ci_high:.3f}]")
        out.append("")
    if not rows:
        out.append("no plans with a predicted J (policies proposed, proposed-aware)")
    return "\n".join(out).rstrip() + "\n"
