"""The learned detour rule (analysis/detour_model.py, issue 33): a known rule recovered from
synthetic logs (coefficients within their standard errors, and the detours it would drive),
the logistic fit against a general-purpose optimiser, and the CLI on planted run folders."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from scipy.optimize import minimize

from analysis.detour_model import DetourModel, features, fit_logistic, sigmoid
from analysis.runs import RunError

BEYOND2 = Path(__file__).resolve().parent.parent / "examples" / "policies" / "beyond2.py"
KNOWN = np.array([-0.7, 0.8, 0.2, -0.3])  # b_const, b_log_reach, b_ride_km, b_time_h


def synthetic_logs(rng, n, beta=KNOWN):
    """Plans with V, ride left and clock spread like Reach's, pooled drawn from the known rule."""
    reach = rng.lognormal(-2.0, 1.2, n) * (rng.random(n) > 0.1)  # a tenth with no demand
    ride_km = rng.gamma(3.0, 1.6, n)
    time_h = rng.uniform(0.0, 4.0, n)
    pooled = rng.random(n) < sigmoid(features(reach, ride_km, time_h) @ beta)
    return reach, ride_km, time_h, pooled


def test_fit_recovers_a_known_rule():
    rng = np.random.default_rng(7)
    reach, ride_km, time_h, pooled = synthetic_logs(rng, 30_000)
    beta, se, ll = fit_logistic(features(reach, ride_km, time_h), pooled)
    assert np.all(np.abs(beta - KNOWN) < 4 * se), (beta, se)
    assert np.all(se < 0.06)
    # the decision it learns: which of a plan's candidate routes to take (V rises with the
    # detour, a price per km), against the decision of the known rule
    agree = 0
    for _ in range(2000):
        values = np.sort(rng.lognormal(-2.0, 1.2, 6))
        extra_km = np.concatenate([[0.0], np.sort(rng.uniform(0, 1.5, 5))])
        ride, t = rng.gamma(3.0, 1.6), rng.uniform(0, 4)
        x = features(values, ride, t)
        pick = [int(np.argmax(sigmoid(x @ b) - 0.15 * extra_km)) for b in (KNOWN, beta)]
        agree += pick[0] == pick[1]
    assert agree >= 0.97 * 2000


def test_the_fit_is_the_maximum_of_the_likelihood():
    rng = np.random.default_rng(3)
    reach, ride_km, time_h, pooled = synthetic_logs(rng, 4000)
    x = features(reach, ride_km, time_h)
    beta, se, ll = fit_logistic(x, pooled)

    def negative(b):
        z = x @ b
        return float((np.logaddexp(0.0, z) - pooled * z).sum())

    other = minimize(negative, np.zeros(4), method="BFGS")
    assert beta == pytest.approx(other.x, abs=2e-3)
    assert ll == pytest.approx(-other.fun, abs=1e-6) and ll >= -other.fun - 1e-9
    # standard errors: the spread of the coefficients over fresh synthetic logs
    logs = [synthetic_logs(np.random.default_rng(s), 4000) for s in range(100, 140)]
    draws = np.array([fit_logistic(features(*log[:3]), log[3])[0] for log in logs])
    assert draws.std(axis=0, ddof=1) == pytest.approx(se, rel=0.35)


def test_features_by_hand():
    x = features(np.array([0.0, 0.99]), 4.0, 1.5)
    assert x == pytest.approx(np.array([[1.0, np.log(0.01), 4.0, 1.5], [1.0, 0.0, 4.0, 1.5]]))


def _planted_run(root, world, seed, rng, n=1500, backend="reach"):
    """A fake run whose first plans carry Reach's J = 1 − exp(−V) and outcomes drawn from the
    known rule (plus re-plans and plans of other riders that the fit must leave out)."""
    from analysis.fakeruns import write_fake_run

    run = write_fake_run(root, world, policy="shortest", seed=seed)
    reach, ride_km, time_h, pooled = synthetic_logs(rng, n)
    ids = [f"r{i}" for i in range(n)]
    req = pd.read_csv(run / "requests.csv")
    req = pd.concat([req.iloc[[0]]] * (n + 1), ignore_index=True)
    req["request_id"] = ids + ["cancelled"]
    req["status"] = ["completed"] * n + ["cancelled"]
    req["shared"] = list(pooled) + [False]
    req.to_csv(run / "requests.csv", index=False)
    plans = pd.read_csv(run / "plans.csv")
    plans = pd.concat([plans.iloc[[0]]] * (n + 2), ignore_index=True)
    plans["request_id"] = ids + ["r0", "cancelled"]
    plans["J"] = list(-np.expm1(-reach)) + [0.9, 0.9]
    plans["kind"] = ["pickup"] * n + ["replan", "pickup"]
    plans["backend"] = backend
    plans["time_s"] = list(time_h * 3600.0) + [10.0, 10.0]
    plans["shortest_length_m"] = list(ride_km * 1000.0) + [1000.0, 1000.0]
    plans.to_csv(run / "plans.csv", index=False)
    return run, pooled


def test_cli_fits_the_planted_rule_and_saves_it(tmp_path, capsys):
    from analysis.__main__ import main
    from analysis.fakeruns import write_fake_world

    world = write_fake_world(tmp_path / "world")
    rng = np.random.default_rng(11)
    pooled = [_planted_run(tmp_path / "logs", world, seed, rng, 6000)[1] for seed in (1, 2)]
    out_file = tmp_path / "model.json"
    assert main(["detour-model", str(tmp_path / "logs"), "--save", str(out_file)]) == 0
    out = capsys.readouterr().out
    assert "12000 first plans of 2 runs" in out and "policy.b_log_reach=" in out
    model = DetourModel.read(out_file)
    assert model.plans == 12000 and model.pooled == int(sum(p.sum() for p in pooled))
    assert np.all(np.abs(np.array(model.coefficients) - KNOWN)
                  < 4 * np.array(model.standard_errors))
    saved = json.loads(out_file.read_text())
    assert saved["features"] == ["b_const", "b_log_reach", "b_ride_km", "b_time_h"]
    assert saved["overrides"][1].startswith("policy.b_log_reach=")
    # held out: fresh runs from the same rule; the fit predicts them better than Reach's guess,
    # and its mean chance is the share pooled (the rule is what generated them)
    rng = np.random.default_rng(12)
    _, fresh = _planted_run(tmp_path / "held", world, 3, rng, 6000)
    assert main(["detour-model", str(tmp_path / "held"), "--model", str(out_file), "--json"]) == 0
    held = json.loads(capsys.readouterr().out)
    assert held["plans"] == 6000 and held["pooled_share"] == pytest.approx(fresh.mean())
    assert held["loglik_model"] > held["loglik_reach"] and held["brier_model"] < held["brier_reach"]
    assert held["mean_model"] == pytest.approx(held["pooled_share"], abs=0.02)
    assert main(["detour-model", str(tmp_path / "held"), "--model", str(out_file),
                 "--save", str(tmp_path / "x.json")]) == 2
    # the overrides plan with the fitted rule: Learned's settings take them as they are
    from cosim.policy import settings_class

    settings = settings_class(f"{BEYOND2}:Learned")(**{
        o.split("=")[0].removeprefix("policy."): float(o.split("=")[1])
        for o in saved["overrides"]})
    assert settings.b_log_reach == pytest.approx(model.coefficients[1], rel=1e-5)


def test_runs_without_reach_plans_are_refused(tmp_path, capsys):
    from analysis.__main__ import main
    from analysis.fakeruns import write_fake_world

    world = write_fake_world(tmp_path / "world")
    _planted_run(tmp_path / "other", world, 1, np.random.default_rng(1), 300, backend="ilp")
    assert main(["detour-model", str(tmp_path / "other")]) == 2
    assert "no plan of Reach" in capsys.readouterr().err
    _planted_run(tmp_path / "few", world, 1, np.random.default_rng(1), 50)
    with pytest.raises(RunError, match="at least 200 plans"):
        from analysis.detour_model import fit_runs
        from analysis.runs import find_runs

        fit_runs(find_runs([tmp_path / "few"]).runs)
