"""A learned detour rule (issue 33): the chance that a partially occupied taxi is pooled, given
its route's poolable demand, the ride left and the clock, fitted on logged runs.

``Reach`` (examples/policies/beyond2.py) logs with every plan ``J = 1 − exp(−V)`` of the route it
took, V the expected number of requests that appear while the taxi could still pool them and that
FCFS would offer a partial taxi (λ × P(no empty taxi within T_w): the local demand and supply
along the route). What happened is the rider's ``shared`` in requests.csv
(:func:`analysis.calibration.plan_outcomes`). The model is a logistic regression on the first
plan of each ride (kind ``pickup``):

    P(pooled) = σ(b_const + b_log_reach · log(V + V0) + b_ride_km · ride_km + b_time_h · time_h)

``ride_km`` the shortest ride left from where the taxi plans (km), ``time_h`` the run's clock
(hours). It is fitted by maximum likelihood (Newton's method; standard errors from the inverse
information matrix). ``examples/policies/beyond2.py:Learned`` plans with it: the route of the
Reach family with the highest fitted P(pooled) minus ``cost_per_km`` per km of detour, i.e. it
detours only where the fitted gain pays for the busy time. The fit is observational: V varies
across the logged plans with where and when they start, and the rule reads the fitted slope of
log V as what a detour that raises V buys.

::

  python -m analysis detour-model RUN_OR_STUDY... [--save FILE] [--json]
  python -m analysis detour-model HELD_OUT_RUNS... --model FILE    the fit on other runs
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from analysis.calibration import plan_outcomes
from analysis.runs import Run, RunError

#: the model's terms, in the order of its coefficients (the policy's settings ``policy.b_*``)
FEATURES = ("b_const", "b_log_reach", "b_ride_km", "b_time_h")
#: the floor added to V inside the logarithm (expected requests; a route with no poolable demand)
V0 = 0.01
#: the fewest plans a fit takes, and the fewest of each outcome among them
MIN_PLANS, MIN_OUTCOME = 200, 20


def features(reach: np.ndarray, ride_km: np.ndarray | float, time_h: np.ndarray | float
             ) -> np.ndarray:
    """The design matrix (one row per route, the columns of :data:`FEATURES`) of V = ``reach``,
    the shortest ride left (km) and the clock (h)."""
    v = np.atleast_1d(np.asarray(reach, float))
    n = len(v)
    return np.column_stack([np.ones(n), np.log(np.maximum(v, 0.0) + V0),
                            np.broadcast_to(np.asarray(ride_km, float), n),
                            np.broadcast_to(np.asarray(time_h, float), n)])


def features_at(data: pd.DataFrame) -> np.ndarray:
    """:func:`features` of a table of :func:`reach_outcomes`."""
    return features(data.reach.to_numpy(float), data.ride_km.to_numpy(float),
                    data.time_h.to_numpy(float))


def sigmoid(z: np.ndarray) -> np.ndarray:
    return 0.5 * (1.0 + np.tanh(0.5 * np.asarray(z, float)))


def fit_logistic(x: np.ndarray, y: np.ndarray, iterations: int = 100
                 ) -> tuple[np.ndarray, np.ndarray, float]:
    """(coefficients, standard errors, log-likelihood) of the logistic regression of the 0/1
    ``y`` on the columns of ``x``, by Newton's method with step halving."""
    x, y = np.asarray(x, float), np.asarray(y, float)

    def loglik(beta: np.ndarray) -> float:
        z = x @ beta
        return float((y * z - np.logaddexp(0.0, z)).sum())

    beta = np.zeros(x.shape[1])
    ll = loglik(beta)
    for _ in range(iterations):
        p = sigmoid(x @ beta)
        grad = x.T @ (y - p)
        info = (x * (p * (1 - p))[:, None]).T @ x
        step = np.linalg.solve(info, grad)
        t = 1.0
        while t > 1e-8:
            new = beta + t * step
            new_ll = loglik(new)
            if new_ll >= ll - 1e-12:
                break
            t /= 2
        beta, gain, ll = new, new_ll - ll, new_ll
        if abs(gain) < 1e-10 and np.max(np.abs(t * step)) < 1e-8:
            break
    p = sigmoid(x @ beta)
    info = (x * (p * (1 - p))[:, None]).T @ x
    se = np.sqrt(np.diag(np.linalg.inv(info)))
    return beta, se, ll


@dataclass(frozen=True)
class DetourModel:
    """P(pooled) = σ(coefficients · :func:`features`), fitted on ``plans`` first plans of
    ``runs`` runs, ``pooled`` of them pooled (module docstring)."""

    coefficients: tuple[float, ...]
    standard_errors: tuple[float, ...]
    plans: int
    runs: int
    pooled: int
    log_likelihood: float
    source: str = ""

    def overrides(self) -> list[str]:
        """The ``--set`` overrides that plan with this model (``Learned``'s settings)."""
        return [f"policy.{name}={value:.6g}"
                for name, value in zip(FEATURES, self.coefficients, strict=True)]

    def write(self, path: Path) -> None:
        path.write_text(json.dumps({**asdict(self), "features": FEATURES,
                                    "overrides": self.overrides()}, indent=2) + "\n")

    @classmethod
    def read(cls, path: Path) -> DetourModel:
        try:
            data = json.loads(Path(path).read_text())
            fields: dict[str, Any] = {k: data[k] for k in cls.__dataclass_fields__ if k in data}
            for k in ("coefficients", "standard_errors"):
                fields[k] = tuple(float(x) for x in fields[k])
            return cls(**fields)
        except (OSError, ValueError, TypeError, KeyError) as exc:
            raise RunError(f"detour model file {path}: not a fit written by detour-model "
                           f"--save ({exc})") from None


def reach_outcomes(run: Run) -> pd.DataFrame:
    """The run's first plans made by Reach's value (backend ``reach``): V, ride_km, time_h and
    pooled (riders not completed left out)."""
    plans = plan_outcomes(run)
    plans = plans[(plans.kind == "pickup") & (plans.backend.astype(str) == "reach")]
    j = np.minimum(plans.J.to_numpy(float), 1.0 - 1e-12)
    return pd.DataFrame({"reach": -np.log1p(-j),
                         "ride_km": plans.shortest_length_m.to_numpy(float) / 1000.0,
                         "time_h": plans.time_s.to_numpy(float) / 3600.0,
                         "pooled": plans.pooled.to_numpy(bool)})


def runs_outcomes(runs: Sequence[Run], what: str) -> tuple[pd.DataFrame, list[Run]]:
    """:func:`reach_outcomes` of every run, together, and the runs that had such plans."""
    tables = [(r, reach_outcomes(r)) for r in runs]
    used = [(r, t) for r, t in tables if len(t)]
    if not used:
        raise RunError(f"{what} found no plan of Reach (plans.csv backend 'reach') in the "
                       "runs given")
    return pd.concat([t for _, t in used], ignore_index=True), [r for r, _ in used]


def fit_runs(runs: Sequence[Run]) -> DetourModel:
    """The model fitted on the first plans of ``runs`` (those with Reach's plans)."""
    data, used = runs_outcomes(runs, "detour-model")
    y = data.pooled.to_numpy(bool)
    k = int(y.sum())
    if len(y) < MIN_PLANS or min(k, len(y) - k) < MIN_OUTCOME:
        raise RunError(f"detour-model on {len(y)} plans of {len(used)} runs ({k} pooled): a fit "
                       f"needs at least {MIN_PLANS} plans, at least {MIN_OUTCOME} of them pooled "
                       f"and {MIN_OUTCOME} not (give more seeds)")
    beta, se, ll = fit_logistic(features_at(data), y)
    return DetourModel(tuple(float(b) for b in beta), tuple(float(s) for s in se), len(y),
                       len(used), k, ll, ", ".join(sorted(r.path.name for r in used)))


@dataclass(frozen=True)
class HeldOut:
    """How well a fitted model predicts the first plans of other runs: per plan, the mean
    log-likelihood and Brier score of the model and of Reach's own 1 − exp(−V), the mean
    predicted chance and the share pooled."""

    plans: int
    runs: int
    pooled_share: float
    mean_model: float
    mean_reach: float
    loglik_model: float
    loglik_reach: float
    brier_model: float
    brier_reach: float


def held_out(model: DetourModel, runs: Sequence[Run]) -> HeldOut:
    """The ``model`` on the first plans of ``runs`` (Reach's or Learned's plans)."""
    data, used = runs_outcomes(runs, "detour-model --model")
    y = data.pooled.to_numpy(float)
    eps = 1e-12
    p_model = np.clip(sigmoid(features_at(data) @ np.asarray(model.coefficients)), eps, 1 - eps)
    p_reach = np.clip(-np.expm1(-data.reach.to_numpy(float)), eps, 1 - eps)

    def loglik(p: np.ndarray) -> float:
        return float(np.mean(y * np.log(p) + (1 - y) * np.log1p(-p)))

    return HeldOut(len(y), len(used), float(y.mean()), float(p_model.mean()),
                   float(p_reach.mean()), loglik(p_model), loglik(p_reach),
                   float(np.mean((p_model - y) ** 2)), float(np.mean((p_reach - y) ** 2)))


def format_held_out(h: HeldOut) -> str:
    return (f"held out: {h.plans} first plans of {h.runs} runs, pooled {h.pooled_share:.3f}\n"
            f"  {'':<22} {'mean P':>7} {'log-lik/plan':>13} {'Brier':>7}\n"
            f"  {'fitted model':<22} {h.mean_model:7.3f} {h.loglik_model:13.4f} "
            f"{h.brier_model:7.4f}\n"
            f"  {'Reach, 1 − exp(−V)':<22} {h.mean_reach:7.3f} {h.loglik_reach:13.4f} "
            f"{h.brier_reach:7.4f}\n")


def format_model(model: DetourModel) -> str:
    lines = [f"detour model on {model.plans} first plans of {model.runs} runs "
             f"({model.pooled} pooled, {model.pooled / model.plans:.1%}); log-likelihood "
             f"{model.log_likelihood:.1f}",
             f"P(pooled) = σ(b_const + b_log_reach·log(V + {V0:g}) + b_ride_km·ride_km + "
             "b_time_h·time_h)",
             f"  {'term':<12} {'coefficient':>12} {'std error':>10} {'z':>7}"]
    for name, b, s in zip(FEATURES, model.coefficients, model.standard_errors, strict=True):
        z = b / s if s > 0 else math.nan
        lines.append(f"  {name:<12} {b:12.4f} {s:10.4f} {z:7.2f}")
    lines.append(f"plan with it: --policy examples/policies/beyond2.py:Learned "
                 f"--set {' --set '.join(model.overrides())}")
    return "\n".join(lines) + "\n"
