"""Background-traffic calibration against the observed Shenzhen speeds, and the bare-SUMO baseline.

The observed figure is the mean over the 618 simplified edges of their mean 05–08 h speed
(three days averaged; 10.29 m/s). SUMO's figure is computed the same way: each original link's
vehicle-weighted mean speed over the run (both directions pooled), combined per simplified edge
as length over travel time (Σ L / Σ L/v over its links that saw traffic), then the mean over
simplified edges. ``python -m cosim calibrate`` runs the scenario bare (taxis cruising, no
controller decisions) at several background volumes and reports that mean, its ratio to the
observed one, teleports, and the per-edge correlation with the observed speeds.
``python -m cosim calibrate --fit`` calibrates per-edge speed limits on a seeded two thirds of
the edges and two days and validates them on the rest (see ``fit``).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from analysis.edge_speeds import link_lengths, link_speeds, read_observed, simplified_speeds
from cosim.records import CsvLog
from cosim.scenario import PROJECT_ROOT, Scenario
from sumo_net.data import data_dir, verified_file
from sumo_net.network import Network, load_network

OBSERVED_CSV = "sz_smoothed_edge_speeds_5to8h.csv"


def observed_speeds(directory: Path | None = None) -> pd.DataFrame:
    """smoothed_edge, links (list of 1-based LINKS.mat rows), observed_mps (mean of 3 days)."""
    return read_observed(verified_file(OBSERVED_CSV, data_dir(directory)))


def simplified_edge_speeds(net: Network, vehicles: np.ndarray, vehicle_speed: np.ndarray,
                           observed: pd.DataFrame) -> pd.DataFrame:
    """SUMO speed per simplified edge beside the observed one (:mod:`analysis.edge_speeds`).

    ``vehicles[e]`` and ``vehicle_speed[e]`` are Σ n and Σ n·v over the samples of edge e.
    """
    return simplified_speeds(observed, link_speeds(net.edge_ids, vehicles, vehicle_speed),
                             link_lengths(net.edge_ids, net.edge_data_length_m))


@dataclass(frozen=True)
class BareResult:
    """What one bare run gives."""

    volume_veh_h: float
    wall_s: float
    steps: int
    vehicles_inserted: int
    teleports: int
    mean_edge_speed_mps: float
    observed_mean_mps: float
    correlation: float
    edges_compared: int
    per_edge: pd.DataFrame


def bare_run(scenario: Scenario, run_dir: Path, sample: bool = True,
             warmup_s: float = 0.0) -> BareResult:
    """The scenario's SUMO simulation with its taxis cruising and no controller decisions.

    Edge speeds are averaged over the samples from ``warmup_s`` on (the network fills first)."""
    from cosim.demand.source import prepare_demand
    from cosim.world import SumoWorld
    from cosim.worlds import resolve_net, routable_network, sumo_setup

    net_path = resolve_net(scenario)
    # the build's tables (beside the net) carry the data lengths; any other network is read as is
    tables = net_path.parent / "edges.csv"
    net = load_network(net_path.parent if tables.is_file() else net_path)
    run_dir.mkdir(parents=True, exist_ok=True)
    net_path, net, _ = routable_network(net_path, net, run_dir)  # as a controlled run drives
    rng = np.random.default_rng(scenario.seed)
    demand = prepare_demand(scenario, net, net_path, run_dir)
    import dataclasses

    from cosim.scenario import OutputSettings

    # no SUMO outputs (and no run.sumocfg, whose fleet file only a controlled run writes)
    bare = dataclasses.replace(scenario, outputs=OutputSettings(tripinfo=False, sumocfg=False))
    world = SumoWorld(sumo_setup(bare, net_path, demand, run_dir), list(net.edge_ids))
    candidates = np.flatnonzero(net.edge_length_m >= 20.0)
    for k, e in enumerate(rng.choice(candidates, size=scenario.fleet.size, replace=True)):
        world.add_taxi(f"taxi{k}", str(net.edge_ids[e]))
    n_sum = np.zeros(net.n_edges)
    nv_sum = np.zeros(net.n_edges)
    steps = int(round(scenario.duration_s / scenario.step_length_s))
    every = max(1, int(round(scenario.travel_time.sample_period_s / scenario.step_length_s)))
    inserted = 0
    record_every = max(1, int(round(scenario.record_interval_s / scenario.step_length_s)))
    mfd_log = CsvLog(run_dir / "network.csv", ["time_s", "accumulation_veh",
                                               "space_mean_speed_mps"]) if sample else None
    t0 = time.perf_counter()
    try:
        for i in range(steps):
            world.step()
            inserted += world.departed()
            if sample and i % every == 0:
                s = world.sample_edges()
                if i * scenario.step_length_s >= warmup_s:
                    n_sum += s.vehicles
                    nv_sum += s.vehicles * s.mean_speed_mps
                if mfd_log is not None and i % record_every == 0 and s.vehicles.sum() > 0:
                    mfd_log.write({"time_s": s.time_s,
                                   "accumulation_veh": world.vehicles_in_network(),
                                   "space_mean_speed_mps": float(
                                       (s.vehicles * s.mean_speed_mps).sum() / s.vehicles.sum())})
    finally:
        wall = time.perf_counter() - t0
        world.close()
        if mfd_log is not None:
            mfd_log.close()
    teleports = world.teleports
    obs = observed_speeds() if sample else None
    per_edge = (simplified_edge_speeds(net, n_sum, nv_sum, obs) if sample
                else pd.DataFrame(columns=["smoothed_edge", "observed_mps", "sumo_mps"]))
    both = per_edge.dropna()
    corr = float(np.corrcoef(both.observed_mps, both.sumo_mps)[0, 1]) if len(both) > 2 else np.nan
    return BareResult(scenario.background.vehicles_per_hour, wall, steps, inserted, teleports,
                      float(both.sumo_mps.mean()) if len(both) else np.nan,
                      float(per_edge.observed_mps.mean()) if len(per_edge) else np.nan,
                      corr, len(both), per_edge)


# -- per-edge calibration with held-out validation ---------------------------------------------
#
# ``python -m cosim calibrate --fit`` gives each simplified edge a speed-limit factor so that
# SUMO's mean edge speed matches a target: on the training edges their observed mean over the
# training days, on the held-out edges a prediction from the training edges only (inverse-
# distance-weighted mean of the k nearest training edges of the same road class). The factors
# are refined by a few bare runs (factor ← factor × target / simulated), and every run is
# scored against the held-out day on the held-out edges.

DAYS = ("D7", "D8", "D9")
DEFAULT_CALIBRATION_DIR = PROJECT_ROOT / "build" / "calibration"
KNN_CHOICES = (3, 5, 8, 12)
KNN_OFFSET_M = 50.0  # inverse-distance weights 1 / (d + offset): a neighbour at 0 m is not infinite
FACTOR_BOUNDS = (0.25, 2.0)
LIMIT_BOUNDS_MPS = (3.0, 80 / 3.6)
LEVEL_BOUNDS = (0.8, 1.5)


def observed_by_day(directory: Path | None = None) -> pd.DataFrame:
    """smoothed_edge, links and one column per day (D7, D8, D9: mean 05–08 h speed, m/s)."""
    path = verified_file(OBSERVED_CSV, data_dir(directory))
    df = pd.read_csv(path)
    df["links"] = df["orig_link_ids"].astype(str).str.split().apply(lambda xs: [int(x) for x in xs])
    return df[["smoothed_edge", "links"]].assign(
        **{d: df[f"{d}_mps"].to_numpy(float) for d in DAYS})


@dataclass(frozen=True)
class Split:
    """Which simplified edges and days calibrate, and which validate."""

    seed: int
    train_edges: np.ndarray
    heldout_edges: np.ndarray
    train_days: tuple[str, ...]
    heldout_day: str


def split_edges(edge_ids, seed: int, train_fraction: float = 2 / 3) -> tuple[np.ndarray, np.ndarray]:
    """(training, held-out) edge ids, each sorted: a seeded random ``train_fraction`` of the ids
    trains. The split depends only on the seed and the set of ids, not on their order."""
    ids = np.sort(np.asarray(edge_ids))
    if len(np.unique(ids)) != len(ids):
        raise ValueError("edge ids are not unique")
    if not 0 < train_fraction < 1:
        raise ValueError(f"train_fraction = {train_fraction}; expected between 0 and 1")
    order = np.random.default_rng(seed).permutation(len(ids))
    n_train = int(round(train_fraction * len(ids)))
    return np.sort(ids[order[:n_train]]), np.sort(ids[order[n_train:]])


def make_split(observed: pd.DataFrame, seed: int, heldout_day: str) -> Split:
    if heldout_day not in DAYS:
        raise ValueError(f"held-out day {heldout_day!r}; expected one of {', '.join(DAYS)}")
    train, held = split_edges(observed["smoothed_edge"].to_numpy(), seed)
    return Split(seed, train, held, tuple(d for d in DAYS if d != heldout_day), heldout_day)


def edge_geometry(net: Network, observed: pd.DataFrame) -> pd.DataFrame:
    """Per simplified edge: x_m, y_m (length-weighted mean of its links' midpoints), class_code
    (the class of most of its length) and length_m, from the network alone."""
    index = net.edge_index
    rows = []
    for se, links in observed[["smoothed_edge", "links"]].itertuples(index=False):
        e = np.array([index[f"l{k}f"] for k in links])
        mid = (net.junction_xy[net.edge_from[e]] + net.junction_xy[net.edge_to[e]]) / 2
        length = (net.edge_data_length_m[e] if net.edge_data_length_m is not None
                  else net.edge_length_m[e])
        codes = net.edge_class[e] if net.edge_class is not None else np.zeros(len(e), int)
        by_class = pd.Series(length).groupby(codes).sum()
        x, y = (mid * length[:, None]).sum(axis=0) / length.sum()
        rows.append((se, x, y, int(by_class.idxmax()), float(length.sum())))
    return pd.DataFrame(rows, columns=["smoothed_edge", "x_m", "y_m", "class_code", "length_m"])


def knn_predict(fit_xy: np.ndarray, fit_class: np.ndarray, fit_value: np.ndarray,
                query_xy: np.ndarray, query_class: np.ndarray, k: int,
                offset_m: float = KNN_OFFSET_M) -> np.ndarray:
    """Inverse-distance-weighted mean of the ``k`` nearest fit points of the query's class
    (all fit points when the class has none), weights 1 / (distance + offset_m)."""
    from scipy.spatial import cKDTree

    fit_xy, query_xy = np.asarray(fit_xy, float), np.asarray(query_xy, float)
    fit_class, query_class = np.asarray(fit_class), np.asarray(query_class)
    fit_value = np.asarray(fit_value, float)
    out = np.full(len(query_xy), np.nan)
    for cls in np.unique(query_class):
        q = np.flatnonzero(query_class == cls)
        pool = np.flatnonzero(fit_class == cls)
        if len(pool) == 0:
            pool = np.arange(len(fit_xy))
        kk = min(k, len(pool))
        dist, nn = cKDTree(fit_xy[pool]).query(query_xy[q], k=kk)
        dist, nn = dist.reshape(len(q), kk), nn.reshape(len(q), kk)
        w = 1.0 / (dist + offset_m)
        out[q] = (fit_value[pool][nn] * w).sum(axis=1) / w.sum(axis=1)
    return out


def choose_k(xy: np.ndarray, cls: np.ndarray, value: np.ndarray, seed: int,
             choices=KNN_CHOICES, folds: int = 5) -> tuple[int, dict[int, float]]:
    """The k with the best mean Pearson r in a seeded ``folds``-fold cross-validation (on the
    points given, i.e. the training edges), and each choice's r."""
    parts = np.array_split(np.random.default_rng(seed).permutation(len(value)), folds)
    scores = {}
    for k in choices:
        rs = []
        for part in parts:
            fit = np.setdiff1d(np.arange(len(value)), part)
            pred = knn_predict(xy[fit], cls[fit], value[fit], xy[part], cls[part], k)
            rs.append(np.corrcoef(pred, value[part])[0, 1])
        scores[k] = float(np.mean(rs))
    return max(scores, key=scores.__getitem__), scores


def edge_targets(observed: pd.DataFrame, geometry: pd.DataFrame, split: Split,
                 k: int | None = None) -> tuple[pd.DataFrame, int, dict[int, float]]:
    """Target speed per simplified edge: training edges their mean over the training days,
    held-out edges the k-nearest prediction from the training targets (never their own data).
    Returns the table (smoothed_edge, set, target_mps), k and the cross-validation scores."""
    df = observed[["smoothed_edge", *DAYS]].merge(geometry, on="smoothed_edge")
    train = df["smoothed_edge"].isin(split.train_edges).to_numpy()
    held = df["smoothed_edge"].isin(split.heldout_edges).to_numpy()
    value = df.loc[train, list(split.train_days)].mean(axis=1).to_numpy()
    xy = df[["x_m", "y_m"]].to_numpy()
    cls = df["class_code"].to_numpy()
    scores: dict[int, float] = {}
    if k is None:
        k, scores = choose_k(xy[train], cls[train], value, split.seed)
    target = np.full(len(df), np.nan)
    target[train] = value
    target[held] = knn_predict(xy[train], cls[train], value, xy[held], cls[held], k)
    out = pd.DataFrame({"smoothed_edge": df["smoothed_edge"],
                        "set": np.where(train, "train", "heldout"), "target_mps": target})
    return out, k, scores


def update_factors(factor: np.ndarray, simulated: np.ndarray, target: np.ndarray,
                   damping: float = 1.0, bounds: tuple[float, float] = FACTOR_BOUNDS) -> np.ndarray:
    """One fixed-point step: factor × (target / simulated)^damping, within ``bounds``. Edges
    SUMO saw no traffic on (simulated NaN or 0) keep their factor."""
    factor = np.asarray(factor, float)
    sim = np.asarray(simulated, float)
    ratio = np.ones_like(factor)
    ok = np.isfinite(sim) & (sim > 0) & np.isfinite(target)
    ratio[ok] = np.asarray(target, float)[ok] / sim[ok]
    return np.clip(factor * ratio ** damping, *bounds)


def link_speed_limits(base: Network, observed: pd.DataFrame, factor: np.ndarray,
                      bounds: tuple[float, float] = LIMIT_BOUNDS_MPS) -> dict[str, float]:
    """SUMO edge id → speed limit: the base limit of each link (both directions) times its
    simplified edge's factor, within ``bounds`` (as the calibrated build applies them)."""
    from sumo_net.calibrated import link_speed_limits as limits

    return limits(base, observed["links"], factor, bounds)


def agreement(simulated, observed) -> dict:
    """Pearson r, RMSE and means over the edges with a simulated speed."""
    sim, obs = np.asarray(simulated, float), np.asarray(observed, float)
    ok = np.isfinite(sim) & np.isfinite(obs)
    sim, obs = sim[ok], obs[ok]
    return {"edges": int(ok.sum()),
            "r": float(np.corrcoef(sim, obs)[0, 1]) if ok.sum() > 2 else float("nan"),
            "rmse_mps": float(np.sqrt(np.mean((sim - obs) ** 2))) if ok.any() else float("nan"),
            "sim_mean_mps": float(sim.mean()) if ok.any() else float("nan"),
            "obs_mean_mps": float(obs.mean()) if ok.any() else float("nan")}


def validation(simulated: pd.Series, observed: pd.DataFrame, split: Split) -> dict:
    """Agreement of simulated speeds (by smoothed_edge) with the observed ones: held-out edges on
    the held-out day (the headline), held-out edges on the training days, training edges on the
    held-out day, and the network mean (all edges) against the held-out day and all days."""
    df = observed.set_index("smoothed_edge")
    sim = simulated.reindex(df.index)
    held = df.index.isin(split.heldout_edges)
    train_days = df[list(split.train_days)].mean(axis=1)
    everything = agreement(sim, df[split.heldout_day])
    return {
        "heldout_edges_heldout_day": agreement(sim[held], df.loc[held, split.heldout_day]),
        "heldout_edges_train_days": agreement(sim[held], train_days[held]),
        "train_edges_heldout_day": agreement(sim[~held], df.loc[~held, split.heldout_day]),
        "train_edges_train_days": agreement(sim[~held], train_days[~held]),
        "all_edges_heldout_day": everything,
        "network_mean_ratio_heldout_day": everything["sim_mean_mps"] / everything["obs_mean_mps"],
        "network_mean_ratio_all_days": everything["sim_mean_mps"] / float(
            df.loc[np.isfinite(sim.to_numpy()), list(DAYS)].mean(axis=1).mean()),
    }


def _speeds_digest(speeds: dict[str, float] | None) -> str:
    import hashlib

    blob = "" if speeds is None else "\n".join(f"{e}:{v:.4f}" for e, v in sorted(speeds.items()))
    return hashlib.sha256(blob.encode()).hexdigest()[:10]


def _cached_bare_run(scenario: Scenario, runs_dir: Path, speeds: dict[str, float] | None,
                     warmup_s: float, label: str) -> dict:
    """A bare run's per-edge speeds and counts, read back when this exact run was done before
    (same scenario, speed table and warm-up), so an interrupted fit resumes where it stopped."""
    import hashlib
    import json

    key = hashlib.sha256(f"{scenario.run_id()}|{_speeds_digest(speeds)}|{warmup_s}".encode())
    run_dir = runs_dir / f"calibrate-fit-{key.hexdigest()[:12]}"
    done = run_dir / "fit_run.json"
    if done.is_file():
        info = json.loads(done.read_text())
        info["per_edge"] = pd.read_csv(run_dir / "per_edge.csv")
        return info
    r = bare_run(scenario, run_dir, warmup_s=warmup_s)
    r.per_edge.to_csv(run_dir / "per_edge.csv", index=False, float_format="%.4f")
    info = {"label": label, "run_dir": str(run_dir), "net": scenario.net or "(default)",
            "duration_s": scenario.duration_s, "warmup_s": warmup_s,
            "vehicles_per_hour": r.volume_veh_h, "vehicles_inserted": r.vehicles_inserted,
            "teleports": r.teleports, "wall_s": r.wall_s}
    done.write_text(json.dumps(info, indent=2))
    info["per_edge"] = r.per_edge
    return info


def update_level(level: float, simulated: np.ndarray, target: np.ndarray,
                 damping: float = 1.0, bounds: tuple[float, float] = LEVEL_BOUNDS) -> float:
    """One step of the network level: level × (mean target / mean simulated)^damping over the
    edges with a simulated speed, within ``bounds``. The per-edge targets are multiplied by it,
    so that the edges SUMO can follow make up for those it cannot (their speed set by junction
    and signal delays, not by their limit) and the network mean lands on the targets' mean."""
    sim, tgt = np.asarray(simulated, float), np.asarray(target, float)
    ok = np.isfinite(sim) & (sim > 0) & np.isfinite(tgt)
    if not ok.any():
        return float(level)
    return float(np.clip(level * (tgt[ok].mean() / sim[ok].mean()) ** damping, *bounds))


def _seeded_bare_runs(scenario: Scenario, runs_dir: Path, speeds: dict[str, float] | None,
                      warmup_s: float, label: str, seeds: tuple[int, ...]) -> tuple[dict, pd.Series]:
    """One bare run per seed (cached); the per-edge speeds averaged over the seeds that saw
    traffic on the edge, and the runs' figures summed (``run_dirs`` lists them)."""
    infos, sims = [], []
    for seed in seeds:
        info = _cached_bare_run(dataclasses.replace(scenario, seed=seed), runs_dir, speeds,
                                warmup_s, label)
        infos.append(info)
        sims.append(info["per_edge"].set_index("smoothed_edge")["sumo_mps"])
    info = {**{k: v for k, v in infos[0].items() if k != "per_edge"},
            "seeds": list(seeds), "run_dirs": [i["run_dir"] for i in infos]}
    for key in ("vehicles_inserted", "teleports", "wall_s"):
        info[key] = sum(i[key] for i in infos)
    return info, pd.concat(sims, axis=1).mean(axis=1, skipna=True)


def refine_factors(simulate: Callable[[np.ndarray, float, int], np.ndarray], target: np.ndarray,
                   iterations: int, damping: float = 1.0, level: bool = True,
                   bounds: tuple[float, float] = FACTOR_BOUNDS) -> tuple[np.ndarray, float]:
    """The fit's fixed-point loop: ``simulate(factor, level, iteration)`` gives the simulated
    speed per edge (NaN where none) on the network with those factors; iteration 0 runs all
    factors at 1. From iteration 2 on (when the run has calibrated limits) the network level
    (:func:`update_level`) scales the targets when ``level``. Returns the factors of the last
    run and its level."""
    target = np.asarray(target, float)
    factor = np.ones(len(target))
    net_level = 1.0
    simulated = simulate(factor, net_level, 0)
    for it in range(1, iterations + 1):
        if level and it > 1:  # the baseline's mean says nothing about the edges that follow
            net_level = update_level(net_level, simulated, target, damping)
        factor = update_factors(factor, simulated, net_level * target, damping, bounds)
        simulated = simulate(factor, net_level, it)
    return factor, net_level


def fit(scenario: Scenario, runs_dir: Path, calibration_dir: Path = DEFAULT_CALIBRATION_DIR,
        split_seed: int = 1, heldout_day: str = "D9", iterations: int = 3, warmup_s: float = 900.0,
        k: int | None = None, damping: float = 1.0, level: bool = True,
        publish: Path | None = None, command: str = "", factor_max: float = FACTOR_BOUNDS[1],
        seeds: tuple[int, ...] = (1,), report=print) -> dict:
    """Calibrate per-edge speed limits (see the comment above) and validate every run.

    Writes into ``calibration_dir``: ``split.csv`` (edge, set, target), ``edge_speeds.csv`` (SUMO
    edge id → calibrated speed limit), ``net/`` (the network with those limits, for ``--net``),
    ``iter-<n>/`` (each iteration's network) and ``report.json`` (every run's figures)."""
    import json

    from cosim.run import resolve_net
    from sumo_net.build import build_speed_patched

    calibration_dir = Path(calibration_dir)
    # the fit starts from the uncalibrated build (class limits), whatever the default world is
    scenario = dataclasses.replace(scenario, background=dataclasses.replace(
        scenario.background, calibrated=False))
    base_dir = resolve_net(scenario).parent
    base = load_network(base_dir)
    if base.edge_data_length_m is None or not (base_dir / "edges.csv").is_file():
        raise ValueError(f"{base_dir}: the fit needs the Shenzhen build with its tables "
                         "(python -m sumo_net build)")
    observed = observed_by_day()
    split = make_split(observed, split_seed, heldout_day)
    targets, k, cv = edge_targets(observed, edge_geometry(base, observed), split, k)
    calibration_dir.mkdir(parents=True, exist_ok=True)
    targets.to_csv(calibration_dir / "split.csv", index=False, float_format="%.4f")
    held = targets["set"] == "heldout"
    prediction = agreement(targets.loc[held, "target_mps"],
                           observed.loc[held.to_numpy(), heldout_day])
    report(f"split seed {split_seed}: {len(split.train_edges)} training / "
           f"{len(split.heldout_edges)} held-out edges; training days {', '.join(split.train_days)},"
           f" held-out day {heldout_day}")
    report(f"held-out targets: {k} nearest training edges of the same class (cv r by k: "
           + ", ".join(f"{kk}: {v:.3f}" for kk, v in cv.items())
           + f"); target vs held-out day r = {prediction['r']:.3f}, RMSE "
           f"{prediction['rmse_mps']:.2f} m/s")
    report(f"{'run':<10} {'held r':>7} {'held RMSE':>9} {'train r':>7} {'train RMSE':>10} "
           f"{'mean m/s':>8} {'vs obs':>7} {'level':>6} {'teleport %':>10} {'wall s':>7}")
    order = targets["smoothed_edge"].to_numpy()
    target = targets["target_mps"].to_numpy()
    speeds: dict[str, float] | None = None
    history = []

    def simulate(factor: np.ndarray, net_level: float, it: int) -> np.ndarray:
        nonlocal speeds
        sc = scenario
        if it > 0:
            speeds = link_speed_limits(base, observed, factor)
            net = build_speed_patched(speeds, base_dir, calibration_dir / f"iter-{it}")
            sc = dataclasses.replace(scenario, net=net.source)
        label = "before" if it == 0 else f"iter {it}"
        info, sim_by_edge = _seeded_bare_runs(sc, runs_dir, speeds, warmup_s, label, seeds)
        v = validation(sim_by_edge, observed, split)
        tele = 100.0 * info["teleports"] / max(info["vehicles_inserted"], 1)
        h = v["heldout_edges_heldout_day"]
        report(f"{label:<10} {h['r']:7.3f} {h['rmse_mps']:9.2f} "
               f"{v['train_edges_heldout_day']['r']:7.3f} "
               f"{v['train_edges_heldout_day']['rmse_mps']:10.2f} "
               f"{v['all_edges_heldout_day']['sim_mean_mps']:8.2f} "
               f"{v['network_mean_ratio_heldout_day']:7.3f} {net_level:6.3f} {tele:10.2f} "
               f"{info['wall_s']:7.0f}")
        history.append({**{key: val for key, val in info.items() if key != "per_edge"},
                        "label": label, "teleport_pct": tele, "validation": v,
                        "mean_factor": float(factor.mean()), "level": net_level})
        pd.DataFrame({"smoothed_edge": order, "factor": factor}).to_csv(
            calibration_dir / f"factors-{it}.csv", index=False, float_format="%.5f")
        return sim_by_edge.reindex(order).to_numpy()

    factor, _ = refine_factors(simulate, target, iterations, damping, level,
                               (FACTOR_BOUNDS[0], factor_max))
    if speeds is not None:
        pd.DataFrame({"edge_id": list(speeds), "speed_mps": list(speeds.values())}).to_csv(
            calibration_dir / "edge_speeds.csv", index=False, float_format="%.4f")
        import shutil

        final = calibration_dir / "net"
        if final.exists():
            shutil.rmtree(final)
        shutil.copytree(calibration_dir / f"iter-{iterations}", final)
    result = {"split_seed": split_seed, "train_days": list(split.train_days),
              "heldout_day": heldout_day, "train_edges": split.train_edges.tolist(),
              "heldout_edges": split.heldout_edges.tolist(), "k": k, "cv_r_by_k": cv,
              "target_prediction_heldout": prediction, "damping": damping, "level": level,
              "factor_max": factor_max, "seeds": list(seeds),
              "warmup_s": warmup_s, "runs": history}
    (calibration_dir / "report.json").write_text(json.dumps(result, indent=2))
    if publish is not None:
        from sumo_net.calibrated import write_calibration

        last = history[-1]["validation"]
        h, t = last["heldout_edges_heldout_day"], last["train_edges_heldout_day"]
        write_calibration(publish, order, observed.set_index("smoothed_edge").loc[order, "links"],
                          targets["set"], factor, header=[
            "Per-edge speed factors of the calibrated Shenzhen world: limit = class limit x",
            "factor on both directions of each link (3 m/s to 80 km/h); fitted on observed",
            "speeds only (days " + "+".join(split.train_days) + f", split seed {split_seed}) by",
            command or "python -m cosim calibrate --fit",
            f"{scenario.background.vehicles_per_hour:g} veh/h background, level "
            f"{history[-1]['level']:.4f}; against {heldout_day}: held-out edges r = {h['r']:.3f}, "
            f"RMSE {h['rmse_mps']:.2f} m/s; training edges r = {t['r']:.3f}; network mean x "
            f"{last['network_mean_ratio_heldout_day']:.3f}"])
    return result
