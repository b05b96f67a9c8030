"""The fitted match model: P(pooled) = 1 − exp(−a)·(1 − J)^c recovered from synthetic logs
generated with known c and a, and the CLI round trip (--fit --save, then --model)."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from analysis.calibration import MatchFit, brier, fit_match_model


def synthetic(rng, n, c, a):
    """Predicted J spread over (0, 1) and outcomes drawn from the model with (c, a)."""
    j = rng.beta(0.7, 1.2, n)
    p = 1.0 - np.exp(-a) * (1.0 - j) ** c
    return j, rng.random(n) < p


@pytest.mark.parametrize("c, a", [(0.3, 0.05), (1.0, 0.0), (2.0, 0.2)])
def test_fit_recovers_known_parameters(c, a):
    rng = np.random.default_rng(int(100 * c + 10 * a))
    j, pooled = synthetic(rng, 40_000, c, a)
    c_hat, a_hat, ll = fit_match_model(j, pooled)
    assert c_hat == pytest.approx(c, rel=0.06)
    assert a_hat == pytest.approx(a, abs=0.02)
    # the optimum beats the true parameters' likelihood (it is a maximum) and the paper's J
    lam = a + c * -np.log1p(-j)
    true_ll = np.where(pooled, np.log(-np.expm1(-np.maximum(lam, 1e-300))), -lam).sum()
    assert ll >= true_ll - 1e-6
    fit = MatchFit(c_hat, a_hat, len(j), 1, ll, brier(j, pooled), 0.0)
    assert brier(fit.apply(j), pooled) <= brier(j, pooled) + 1e-12
    if c != 1.0:
        assert brier(fit.apply(j), pooled) < brier(j, pooled)


def test_fit_needs_both_outcomes():
    from analysis.runs import RunError

    with pytest.raises(RunError, match="both pooled and not"):
        fit_match_model(np.array([0.5, 0.6]), np.array([True, True]))


def _planted_run(root, world, seed, rng, c, a, n=1500, **changes):
    from analysis.fakeruns import write_fake_run

    run = write_fake_run(root, world, policy="proposed-aware", seed=seed, **changes)
    j, pooled = synthetic(rng, n, c, a)
    ids = [f"r{i}" for i in range(n)]
    req = pd.read_csv(run / "requests.csv")
    req = pd.concat([req.iloc[[0]]] * n, ignore_index=True)
    req["request_id"], req["status"], req["shared"] = ids, "completed", pooled
    req.to_csv(run / "requests.csv", index=False)
    plans = pd.read_csv(run / "plans.csv")
    plans = pd.concat([plans.iloc[[0]]] * n, ignore_index=True)
    plans["request_id"], plans["J"], plans["kind"] = ids, j, "pickup"
    plans.to_csv(run / "plans.csv", index=False)
    return run


def test_cli_fit_save_and_model_on_held_out_runs(tmp_path, capsys):
    from analysis.__main__ import main
    from analysis.fakeruns import write_fake_world

    world = write_fake_world(tmp_path / "world")
    rng = np.random.default_rng(5)
    for seed in (11, 12):
        _planted_run(tmp_path / "calib", world, seed, rng, 0.4, 0.1)
    _planted_run(tmp_path / "held", world, 1, rng, 0.4, 0.1)
    fit_file = tmp_path / "fit.json"
    assert main(["calibration", str(tmp_path / "calib"), "--fit", "--save", str(fit_file)]) == 0
    out = capsys.readouterr().out
    assert "3000 plans of 2 runs" in out and "planner.hazard_scale=" in out
    saved = json.loads(fit_file.read_text())
    assert saved["hazard_scale"] == pytest.approx(0.4, rel=0.15)
    assert saved["base_hazard"] == pytest.approx(0.1, abs=0.05)
    assert saved["overrides"][0].startswith("planner.hazard_scale=")
    assert main(["calibration", str(tmp_path / "held"), "--model", str(fit_file)]) == 0
    out = capsys.readouterr().out
    paper, fitted = (line for line in out.splitlines() if "Brier" in line)
    assert "fitted J" in fitted and "fitted J" not in paper
    brier_of = [float(line.rsplit("Brier ", 1)[1]) for line in (paper, fitted)]
    assert brier_of[1] < brier_of[0]
    # runs already planned with a fitted model are refused for fitting
    _planted_run(tmp_path / "refit", world, 2, rng, 0.4, 0.1, planner__hazard_scale=0.4)
    assert main(["calibration", str(tmp_path / "refit"), "--fit"]) == 2
    assert "paper's match model" in capsys.readouterr().err
    assert main(["calibration", str(tmp_path / "held"), "--save", str(fit_file)]) == 2
    assert main(["calibration", str(tmp_path / "held"), "--model", str(tmp_path / "no.json")]) \
        == 2
