"""Per-edge speed calibration: the fitting steps on hand-made cases, the split, the patched net."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from cosim.experiments.calibrate import (
    Split,
    agreement,
    edge_targets,
    knn_predict,
    link_speed_limits,
    make_split,
    split_edges,
    update_factors,
    validation,
)
from sumo_net.network import Network


def three_link_network(limits=(18.0, 15.0, 18.0)) -> Network:
    """Links 1, 2, 3 (edges l<k>f / l<k>r) along a line of junctions a-b-c-d, 100 m apart."""
    speeds = np.repeat(np.asarray(limits, float), 2)
    return Network(
        junction_ids=np.array(["a", "b", "c", "d"], dtype=object),
        junction_xy=np.array([[0.0, 0.0], [100.0, 0.0], [200.0, 0.0], [300.0, 0.0]]),
        edge_ids=np.array(["l1f", "l1r", "l2f", "l2r", "l3f", "l3r"], dtype=object),
        edge_from=np.array([0, 1, 1, 2, 2, 3]), edge_to=np.array([1, 0, 2, 1, 3, 2]),
        edge_length_m=np.full(6, 100.0), edge_speed_mps=speeds, edge_lanes=np.ones(6, int),
        conn_from=np.array([0, 2]), conn_to=np.array([2, 4]), conn_length_m=np.zeros(2),
        edge_data_length_m=np.full(6, 100.0),
        edge_class=np.array([49001, 49001, 49002, 49002, 49001, 49001]))


def test_one_update_hits_targets_of_a_linear_three_edge_case():
    # SUMO's speed on edge e is g_e × its limit (a fixed fraction lost at junctions), so one
    # full step gives factor = target / (g × base limit) exactly; the third edge would need
    # 30 / (0.6 × 18) = 2.78 and stops at the upper bound 2.0.
    net = three_link_network()
    observed = pd.DataFrame({"smoothed_edge": [1, 2, 3], "links": [[1], [2], [3]]})
    g = np.array([0.5, 0.8, 0.6])
    target = np.array([6.0, 12.0, 30.0])
    base = np.array([18.0, 15.0, 18.0])
    factor = update_factors(np.ones(3), g * base, target)
    np.testing.assert_allclose(factor, [6 / 9, 1.0, 2.0])
    limits = link_speed_limits(net, observed, factor, bounds=(3.0, 40.0))
    assert limits == pytest.approx({"l1f": 12.0, "l1r": 12.0, "l2f": 15.0, "l2r": 15.0,
                                    "l3f": 36.0, "l3r": 36.0})
    simulated_after = g * np.array([limits["l1f"], limits["l2f"], limits["l3f"]])
    np.testing.assert_allclose(simulated_after[:2], target[:2])
    assert simulated_after[2] == pytest.approx(21.6)  # as close as the bound allows


def test_updates_converge_on_a_nonlinear_response_and_skip_untravelled_edges():
    # speed = 0.7 × limit − 2 (a fixed stop delay): the fixed point is limit = (target + 2) / 0.7
    base = np.array([18.0, 15.0, 18.0])
    target = np.array([8.0, 10.0, 11.0])
    factor = np.ones(3)
    for _ in range(60):
        factor = update_factors(factor, 0.7 * base * factor - 2.0, target, damping=0.8)
    np.testing.assert_allclose(base * factor, (target + 2.0) / 0.7, rtol=1e-6)
    kept = update_factors(np.array([1.3, 0.9, 1.0]), np.array([np.nan, 0.0, 5.0]),
                          np.array([9.0, 9.0, 10.0]))
    np.testing.assert_allclose(kept, [1.3, 0.9, 2.0])


def test_knn_prediction_by_hand():
    fit_xy = np.array([[0.0, 0.0], [150.0, 0.0], [1000.0, 0.0], [50.0, 0.0]])
    fit_class = np.array([1, 1, 1, 2])
    fit_value = np.array([10.0, 16.0, 40.0, 99.0])
    # query at x = 50, class 1, k = 2: neighbours at 50 m (10) and 100 m (16), weights 1/100, 1/150
    got = knn_predict(fit_xy, fit_class, fit_value, np.array([[50.0, 0.0]]), np.array([1]), k=2)
    assert got[0] == pytest.approx((10 / 100 + 16 / 150) / (1 / 100 + 1 / 150))
    # a class with no fit points falls back to all of them; k larger than the pool uses the pool
    got = knn_predict(fit_xy, fit_class, fit_value, np.array([[50.0, 0.0]]), np.array([3]), k=1)
    assert got[0] == pytest.approx(99.0)
    got = knn_predict(fit_xy, fit_class, fit_value, np.array([[60.0, 0.0]]), np.array([2]), k=5)
    assert got[0] == pytest.approx(99.0)


def test_heldout_targets_never_use_their_own_observations():
    observed = pd.DataFrame({"smoothed_edge": [1, 2, 3], "links": [[1], [2], [3]],
                             "D7": [8.0, 12.0, 5.0], "D8": [10.0, 14.0, 6.0],
                             "D9": [30.0, 30.0, 30.0]})
    geometry = pd.DataFrame({"smoothed_edge": [1, 2, 3], "x_m": [0.0, 200.0, 100.0],
                             "y_m": [0.0, 0.0, 0.0], "class_code": [1, 1, 1],
                             "length_m": [100.0, 100.0, 100.0]})
    split = Split(1, np.array([1, 2]), np.array([3]), ("D7", "D8"), "D9")
    targets, k, _ = edge_targets(observed, geometry, split, k=2)
    assert targets["set"].tolist() == ["train", "train", "heldout"]
    # training: mean of D7 and D8; held-out edge 3 sits midway: the mean of 9 and 13
    np.testing.assert_allclose(targets["target_mps"], [9.0, 13.0, 11.0])
    changed = observed.assign(D7=[8.0, 12.0, 50.0], D8=[10.0, 14.0, 60.0])
    again, _, _ = edge_targets(changed, geometry, split, k=2)
    np.testing.assert_allclose(again["target_mps"], targets["target_mps"])


def test_split_is_disjoint_seeded_and_stable():
    ids = np.arange(1, 619)
    train, held = split_edges(ids, seed=1)
    assert len(train) == 412 and len(held) == 206
    assert not set(train) & set(held) and set(train) | set(held) == set(ids)
    assert (np.diff(train) > 0).all() and (np.diff(held) > 0).all()
    shuffled = np.random.default_rng(5).permutation(ids)
    for again in (split_edges(ids, seed=1), split_edges(shuffled, seed=1)):
        np.testing.assert_array_equal(again[0], train)
    assert not np.array_equal(split_edges(ids, seed=2)[1], held)
    # the recorded split of the report (seed 1): pinned, so a change of it cannot go unnoticed
    assert held[:8].tolist() == PINNED_HELDOUT_SEED1
    with pytest.raises(ValueError, match="not unique"):
        split_edges([1, 2, 2], seed=1)


PINNED_HELDOUT_SEED1 = [3, 4, 13, 20, 21, 27, 34, 35]


def test_make_split_days():
    observed = pd.DataFrame({"smoothed_edge": np.arange(1, 10)})
    split = make_split(observed, 3, "D8")
    assert split.train_days == ("D7", "D9") and split.heldout_day == "D8"
    with pytest.raises(ValueError, match="D10"):
        make_split(observed, 3, "D10")


def test_validation_scores_by_hand():
    observed = pd.DataFrame({"smoothed_edge": [1, 2, 3, 4, 5],
                             "D7": [8.0, 10.0, 7.0, 12.0, 9.0],
                             "D8": [8.0, 10.0, 7.0, 12.0, 11.0],
                             "D9": [9.0, 11.0, 8.0, 13.0, 10.0]})
    split = Split(1, np.array([1, 2, 3]), np.array([4, 5]), ("D7", "D8"), "D9")
    simulated = pd.Series([10.0, 12.0, 9.0, 14.0, np.nan], index=[1, 2, 3, 4, 5])
    v = validation(simulated, observed, split)
    held = v["heldout_edges_heldout_day"]
    assert held["edges"] == 1 and held["rmse_mps"] == pytest.approx(1.0)
    assert np.isnan(held["r"])  # no correlation from fewer than three edges
    train = v["train_edges_heldout_day"]
    assert train["r"] == pytest.approx(1.0) and train["rmse_mps"] == pytest.approx(1.0)
    # network mean over the edges with a simulated speed (1-4): 45/4 against 41/4 on D9 and
    # (25/3 + 31/3 + 22/3 + 37/3) / 4 = 115/12 over all days
    assert v["network_mean_ratio_heldout_day"] == pytest.approx(45 / 41)
    assert v["network_mean_ratio_all_days"] == pytest.approx(135 / 115)
    a = agreement([1.0, 2.0, 3.0], [2.0, 4.0, 6.0])
    assert a["r"] == pytest.approx(1.0) and a["rmse_mps"] == pytest.approx(np.sqrt(14 / 3))


def test_speed_patched_network_changes_only_the_given_speeds(tiny_data, tmp_path):
    from sumo_net.build import build_network, build_speed_patched
    from sumo_net.data import DataError
    from sumo_net.network import load_network

    base = build_network(tiny_data, tmp_path / "base")
    patched = build_speed_patched({"l2f": 7.5, "l5r": 21.0}, tmp_path / "base", tmp_path / "cal")
    tables = load_network(tmp_path / "cal")
    for net in (patched, tables):
        speed = dict(zip(net.edge_ids, net.edge_speed_mps, strict=True))
        want = dict(zip(base.edge_ids, base.edge_speed_mps, strict=True))
        want.update({"l2f": 7.5, "l5r": 21.0})
        assert speed == pytest.approx(want, abs=0.01)
    assert dict(zip(tables.junction_ids, tables.junction_type, strict=True)) == dict(
        zip(base.junction_ids, base.junction_type, strict=True))
    index = [base.edge_index[e] for e in tables.edge_ids]
    np.testing.assert_allclose(tables.edge_data_length_m, base.edge_data_length_m[index])
    np.testing.assert_array_equal(tables.edge_class, base.edge_class[index])
    with pytest.raises(DataError, match="l9f"):
        build_speed_patched({"l9f": 7.5}, tmp_path / "base", tmp_path / "bad")
    with pytest.raises(DataError, match="l1f"):
        build_speed_patched({"l1f": -1.0}, tmp_path / "base", tmp_path / "bad")


@pytest.mark.parametrize("args, field", [(["--heldout-day", "D10"], "--heldout-day"),
                                         (["--damping", "0"], "--damping"),
                                         (["--warmup", "900", "--duration", "600"], "--warmup"),
                                         (["--seeds", "1,1"], "--seeds"),
                                         (["--seeds", "one"], "--seeds"),
                                         (["--factor-max", "3"], "--factor-max")])
def test_fit_command_refuses_bad_options(args, field, capsys):
    from cosim.__main__ import main

    assert main(["calibrate", "--fit", *args]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: {field} ") and err.count("\n") == 1


# -- the fit's loop, the calibrated build and the default world (issue 32) --------------------

def test_refine_recovers_known_factors_and_the_level_makes_up_for_capped_edges():
    from cosim.experiments.calibrate import refine_factors

    base = np.array([18.0, 15.0, 18.0, 15.0])
    g = np.array([0.6, 0.7, 0.8, 0.5])  # SUMO's speed: g x limit (a fixed fraction lost)
    truth = np.array([0.8, 1.2, 0.6, 1.0])
    target = g * base * truth
    seen = []

    def linear(factor, level, it):
        seen.append((it, level))
        return g * base * factor

    factor, level = refine_factors(linear, target, iterations=3)
    np.testing.assert_allclose(factor, truth)
    assert level == pytest.approx(1.0) and [it for it, _ in seen] == [0, 1, 2, 3]
    # edge 3 cannot go above 6 m/s (junction delays, whatever its limit): its shortfall of
    # 10.8 - 6 = 4.8 m/s is made up on the other three, each 1.6 m/s above its target
    target = np.array([8.64, 12.6, 10.8, 7.5])

    def capped(factor, level, it):
        return np.minimum(g * base * factor, [99.0, 99.0, 6.0, 99.0])

    factor, level = refine_factors(capped, target, iterations=40, damping=0.7)
    sim = capped(factor, level, 0)
    assert sim.mean() == pytest.approx(target.mean(), rel=1e-3)
    np.testing.assert_allclose(sim[[0, 1, 3]], level * target[[0, 1, 3]], rtol=1e-3)
    assert level == pytest.approx(1 + 4.8 / (target[[0, 1, 3]].sum()), rel=1e-3)
    unlevelled, _ = refine_factors(capped, target, iterations=10, level=False)
    np.testing.assert_allclose(capped(unlevelled, 1.0, 0)[[0, 1, 3]], target[[0, 1, 3]])


TINY_ROUTES = {"loop": "l1f l2f l3f l4f", "back": "l4r l3r l2r l1r",
               "spur": "l1f l2f l5f l5r l3f l4f"}


def _tiny_sumo_speeds(net_dir, work, factor):
    """SUMO's speed per tiny link (both directions pooled, time-weighted) with the class limits
    times ``factor`` (one per link): a few flows round the square and down the spur."""
    import subprocess
    import xml.etree.ElementTree as ET

    from analysis.edge_speeds import link_speeds
    from sumo_net.binaries import sumo_binary, sumo_env
    from sumo_net.build import build_speed_patched
    from sumo_net.calibrated import link_speed_limits
    from sumo_net.network import load_network

    work.mkdir(parents=True, exist_ok=True)
    base = load_network(net_dir)
    links = [[1], [2], [3], [4], [5]]
    patched = build_speed_patched(link_speed_limits(base, links, factor, (3.0, 30.0)), net_dir,
                                  work / "net")
    routes = work / "routes.rou.xml"
    routes.write_text("<routes>\n" + "".join(
        f'  <route id="{k}" edges="{e}"/>\n  <flow id="f{k}" route="{k}" begin="0" end="900" '
        f'period="23"/>\n' for k, e in TINY_ROUTES.items()) + "</routes>\n")
    add = work / "edgedata.add.xml"
    out = work / "edgedata.xml"
    add.write_text(f'<additional><edgeData id="d" file="{out}" begin="200" end="900"/>'
                   "</additional>\n")
    subprocess.run([sumo_binary("sumo"), "-n", patched.source, "-r", str(routes),
                    "-a", str(add), "--seed", "1", "--end", "900", "--no-step-log", "true",
                    "--no-warnings", "true"], check=True, env=sumo_env(), capture_output=True)
    ids, n, nv = [], [], []
    for e in ET.parse(out).getroot().iter("edge"):
        if e.get("sampledSeconds") and e.get("speed"):
            ids.append(e.get("id"))
            n.append(float(e.get("sampledSeconds")))
            nv.append(float(e.get("sampledSeconds")) * float(e.get("speed")))
    v = link_speeds(ids, n, nv)
    return np.array([v.get(k, np.nan) for k in range(1, 6)])


def test_the_fit_recovers_known_speed_factors_in_sumo_on_a_tiny_network(tiny_data, tmp_path):
    """The "observed" speeds are SUMO's own on the tiny network with known factors; the fit's
    loop, started at factor 1, finds those factors again from the speeds alone."""
    from cosim.experiments.calibrate import refine_factors
    from sumo_net.build import build_network

    build_network(tiny_data, tmp_path / "base")
    truth = np.array([0.55, 0.9, 0.7, 0.45, 0.8])
    observed = _tiny_sumo_speeds(tmp_path / "base", tmp_path / "truth", truth)
    assert np.isfinite(observed).all()
    baseline = _tiny_sumo_speeds(tmp_path / "base", tmp_path / "one", np.ones(5))
    assert (baseline > observed * 1.05).all()  # the factors matter: uncalibrated is faster

    def simulate(factor, level, it):
        return _tiny_sumo_speeds(tmp_path / "base", tmp_path / f"it{it}", factor)

    factor, level = refine_factors(simulate, observed, iterations=6)
    np.testing.assert_allclose(factor, truth, rtol=0.05)
    assert level == pytest.approx(1.0, abs=0.03)
